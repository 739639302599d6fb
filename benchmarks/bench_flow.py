"""Flow speed side by side (issue: foundation). Run: ``make bench`` or ``python benchmarks/bench_flow.py``.

In one process, timed in turns (a, b, c, a, b, c, ...: this virtual machine's speed drifts within
minutes, so each ratio compares calls made under the same conditions): efis_nb.EFISFlow, the naive
implementation of the same maths (benchmarks/naive_flow.py) and the machine's floor. The floor is the
flow's FLOPs at the speed of one large (2, N, W) x (2, W, W) matmul and its sines at the speed of one
large ``sin``, both kernels timed in the same turns as phi; the best of separate back-to-back runs
(``machine_floor``, hot caches) is recorded too. For phi without gradients, ``torch.compile`` of the
same module (opt-in for users: ``flow.compile()``) is timed as well. Peak memory is measured in fresh
child processes. Paper preset, 5000 points, float32. Writes benchmarks/results/flow_3d_n5000.json and
prints a markdown table.
"""
from __future__ import annotations

import argparse
import time

import torch
from _common import (
    bmm_flops,
    floor_kernels,
    flow_cost,
    machine_floor,
    machine_info,
    peak_memory_mb,
    save,
    summary,
    timeit_interleaved,
    turn_ratio,
)
from naive_flow import NaiveFlow

from efis_nb import EFISFlow


def build(kind, task, n, dim, seed=0):
    """A zero-argument function doing ``task`` with the ``kind`` implementation (for timing and memory).

    kind: ``"efis"``, ``"naive"`` or ``"efis_compiled"`` (torch.compile of the EFISFlow, phi only).
    """
    torch.manual_seed(seed)
    flow = EFISFlow(dim=dim, preset="paper").perturb_(0.1, torch.Generator().manual_seed(seed))
    model = NaiveFlow.like(flow) if kind == "naive" else flow
    x = torch.rand(n, dim) * 2 - 1
    t0, t = torch.full((n, 1), 0.2), torch.full((n, 1), 0.5)
    if kind == "efis_compiled":
        if task != "phi":
            raise ValueError("the compiled flow is benchmarked for phi only")
        compiled = torch.compile(flow, dynamic=False)
        with torch.no_grad():
            ref, out = flow(x, t0, t), compiled(x, t0, t)          # compiles here
        # same function: float32 round-off, amplified by Jacobians of up to ~1e3 at w0 = 60 (the eager
        # float32 phi itself differs from float64 by ~7e-2 on this perturbed flow)
        assert (out - ref).abs().max() < 0.5, "compiled phi differs from eager phi"
        model = compiled

    if task == "phi":
        def fn():
            with torch.no_grad():
                return model(x, t0, t)
    elif task == "phi_fwd_bwd":
        def fn():
            model.zero_grad(set_to_none=True)
            model(x, t0, t).square().sum().backward()
    elif task == "jac_dt":
        # Jacobian + d/dt of psi_t with the graph kept, then a backward to the parameters, as in training.
        def fn():
            model.zero_grad(set_to_none=True)
            _, ld, J, dt = model.psi_derivatives(x, t)
            (J.square().sum() + dt.square().sum()).backward()
    else:
        raise ValueError(task)
    return fn


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--dim", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile row (about 20 s)")
    args = ap.parse_args()
    n, dim = args.n, args.dim
    flow = EFISFlow(dim=dim, preset="paper")
    W = flow.config.width
    gflops, ns_sin = machine_floor(W, n)
    flops, sines = flow_cost(flow.config, n)
    floor_best = 2 * (flops / (gflops * 1e9) + sines * ns_sin * 1e-9)   # phi = psi_inv + psi
    rows, compile_s = {}, None
    tasks = ("phi", "phi_fwd_bwd", "jac_dt")
    # peak memory first, in fresh children, before this process compiles or grows (measured after the
    # timings, the children's figures came out inflated and equal for both implementations)
    peaks = {} if args.no_memory else {(kind, task): peak_memory_mb(build, kind, task, n, dim)
                                       for task in tasks for kind in ("efis", "naive")}
    for task in tasks:
        kinds = ["efis", "naive"]
        fns = {}
        if task == "phi" and not args.no_compile:
            t_start = time.perf_counter()
            fns["efis_compiled"] = build("efis_compiled", task, n, dim)
            compile_s = time.perf_counter() - t_start
            kinds.append("efis_compiled")
        fns.update({kind: build(kind, task, n, dim) for kind in ("efis", "naive")})
        if task == "phi":      # the floor's two kernels, timed in the same turns (once each, and hot)
            fns.update(floor_kernels(W, n))
        timed = timeit_interleaved(fns, repeats=args.repeats, self_timed=("bmm_hot", "sin_hot"))
        r = {}
        for kind in kinds:
            med, tmin = summary(timed[kind])
            r[kind] = dict(median_ms=med * 1e3, min_ms=tmin * 1e3)
            if (kind, task) in peaks:
                r[kind]["peak_mb"] = peaks[kind, task]
        r["speedup_vs_naive"] = r["naive"]["median_ms"] / r["efis"]["median_ms"]
        r["speedup_vs_naive_per_turn"] = turn_ratio(timed["naive"], timed["efis"])
        if task == "phi":
            # phi's FLOPs at the bmm kernel's speed and its sines at sin's, turn by turn: "cold" with the
            # kernels run once per turn (operands not in cache, as the flows' own kernels find theirs),
            # "hot" with each kernel's fastest of five back-to-back runs (operands in cache: the strict one)
            for floor, (kb, ks) in (("floor", ("bmm", "sin")), ("floor_hot", ("bmm_hot", "sin_hot"))):
                per_turn = [2 * (flops / bmm_flops(W, n) * tb + sines / (2 * n * W) * tsn)
                            for tb, tsn in zip(timed[kb], timed[ks])]
                med, tmin = summary(per_turn)
                r[f"{floor}_median_ms"], r[f"{floor}_min_ms"] = med * 1e3, tmin * 1e3
                for kind in kinds:
                    r[f"{kind}_over_{floor}_per_turn"] = turn_ratio(timed[kind], per_turn)
                    r[f"{kind}_over_{floor}_min"] = r[kind]["min_ms"] / r[f"{floor}_min_ms"]
            r["floor_best_separate_ms"] = floor_best * 1e3
            for kind in kinds:
                r[f"{kind}_over_floor_best_separate"] = r[kind]["median_ms"] / r["floor_best_separate_ms"]
            if compile_s is not None:
                r["compile_s"] = compile_s
        if not args.no_memory:
            r["memory_ratio_efis_over_naive"] = r["efis"]["peak_mb"] / max(r["naive"]["peak_mb"], 1e-9)
        rows[task] = r
    payload = dict(machine=machine_info(), n=n, dim=dim, dtype="float32", preset="paper",
                   parameters=flow.num_parameters(), floor=dict(gflops=gflops, ns_per_sine=ns_sin,
                                                                flops_psi=flops, sines_psi=sines),
                   results=rows)
    path = save(f"flow_{dim}d_n{n}", payload)
    p = rows["phi"]
    print(f"phi = {2 * flops / 1e9:.2f} GFLOP + {2 * sines / 1e6:.1f} M sines. Floor, timed in turns with phi "
          f"(medians): {p['floor_median_ms']:.1f} ms with the kernels run once per turn, "
          f"{p['floor_hot_median_ms']:.1f} ms hot (operands in cache); best of separate runs "
          f"{p['floor_best_separate_ms']:.1f} ms ({gflops:.0f} GFLOP/s, {ns_sin:.2f} ns/sine)")
    print("| task | EFIS (ms) | naive (ms) | naive / EFIS (medians, per turn) | EFIS / floor (per turn: once, hot; "
          "best separate) | peak MB EFIS / naive |")
    print("|---|---|---|---|---|---|")
    for task, r in rows.items():
        mem = (f"{r['efis']['peak_mb']:.0f} / {r['naive']['peak_mb']:.0f}" if "peak_mb" in r["efis"] else "-")
        fl = "-"
        if task == "phi":
            fl = (f"{r['efis_over_floor_per_turn']:.2f} / {r['efis_over_floor_hot_per_turn']:.2f} / "
                  f"{r['efis_over_floor_best_separate']:.2f}")
        print(f"| {task} | {r['efis']['median_ms']:.1f} | {r['naive']['median_ms']:.1f} | "
              f"{r['speedup_vs_naive']:.2f}x, {r['speedup_vs_naive_per_turn']:.2f}x | {fl} | {mem} |")
    if "efis_compiled" in p:
        print(f"phi, flow.compile(): {p['efis_compiled']['median_ms']:.1f} ms, "
              f"{p['efis_compiled_over_floor_per_turn']:.2f} / {p['efis_compiled_over_floor_hot_per_turn']:.2f} "
              f"of the floors (compile {p.get('compile_s', float('nan')):.0f} s)")
    print(f"written to {path}")


if __name__ == "__main__":
    main()
