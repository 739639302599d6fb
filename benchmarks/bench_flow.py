"""Flow speed side by side (issue: foundation). Run: ``make bench`` or ``python benchmarks/bench_flow.py``.

In one process: efis_nb.EFISFlow, the naive implementation of the same maths (benchmarks/naive_flow.py)
and the machine's floor (best measured matmul GFLOP/s and sine throughput, turned into the minimum time
for the flow's FLOPs and sines). Peak memory is measured in fresh child processes. Paper preset,
5000 points, float32 by default. Writes benchmarks/results/flow.json and prints a markdown table.
"""
from __future__ import annotations

import argparse

import torch

from _common import bmm_flops, floor_kernels, flow_cost, machine_floor, machine_info, peak_memory_mb, save, timeit_interleaved
from naive_flow import NaiveFlow

from efis_nb import EFISFlow


def build(kind, task, n, dim, seed=0):
    """A zero-argument function doing ``task`` with the ``kind`` implementation (for timing and memory)."""
    torch.manual_seed(seed)
    flow = EFISFlow(dim=dim, preset="paper").perturb_(0.1, torch.Generator().manual_seed(seed))
    model = flow if kind == "efis" else NaiveFlow.like(flow)
    x = torch.rand(n, dim) * 2 - 1
    t0, t = torch.full((n, 1), 0.2), torch.full((n, 1), 0.5)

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
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--no-memory", action="store_true")
    args = ap.parse_args()
    n, dim = args.n, args.dim
    flow = EFISFlow(dim=dim, preset="paper")
    gflops, ns_sin = machine_floor(flow.config.width, n)
    flops, sines = flow_cost(flow.config, n)
    floor_phi = 2 * (flops / (gflops * 1e9) + sines * ns_sin * 1e-9)   # phi = psi_inv + psi
    rows = {}
    for task in ("phi", "phi_fwd_bwd", "jac_dt"):
        r = {}
        fns = {kind: build(kind, task, n, dim) for kind in ("efis", "naive")}
        if task == "phi":      # the floor's two kernels, timed in the same turns
            fns.update(floor_kernels(flow.config.width, n))
        timed = timeit_interleaved(fns, repeats=args.repeats)
        for kind in ("efis", "naive"):
            med, tmin = timed[kind]
            r[kind] = dict(median_ms=med * 1e3, min_ms=tmin * 1e3)
            if not args.no_memory:
                r[kind]["peak_mb"] = peak_memory_mb(build, kind, task, n, dim)
        r["speedup_vs_naive"] = r["naive"]["median_ms"] / r["efis"]["median_ms"]
        if task == "phi":
            # the same-run floor: phi's FLOPs at the bmm kernel's median speed, its sines at sin's
            (t_bmm, _), (t_sin, _) = timed["bmm"], timed["sin"]
            r["floor_ms"] = 2 * (flops / bmm_flops(flow.config.width, n) * t_bmm
                                 + sines / (2 * n * flow.config.width) * t_sin) * 1e3
            r["floor_min_ms"] = 2 * (flops / bmm_flops(flow.config.width, n) * timed["bmm"][1]
                                     + sines / (2 * n * flow.config.width) * timed["sin"][1]) * 1e3
            r["efis_min_over_floor_min"] = r["efis"]["min_ms"] / r["floor_min_ms"]
            r["naive_min_over_floor_min"] = r["naive"]["min_ms"] / r["floor_min_ms"]
            r["floor_ms_separate_best"] = floor_phi * 1e3
            r["efis_over_floor"] = r["efis"]["median_ms"] / r["floor_ms"]
            r["naive_over_floor"] = r["naive"]["median_ms"] / r["floor_ms"]
        if not args.no_memory:
            r["memory_ratio_efis_over_naive"] = r["efis"]["peak_mb"] / max(r["naive"]["peak_mb"], 1e-9)
        rows[task] = r
    payload = dict(machine=machine_info(), n=n, dim=dim, dtype="float32", preset="paper",
                   parameters=flow.num_parameters(), floor=dict(gflops=gflops, ns_per_sine=ns_sin,
                                                                flops_psi=flops, sines_psi=sines),
                   results=rows)
    path = save(f"flow_{dim}d_n{n}", payload)
    print(f"machine floor: {gflops:.1f} GFLOP/s (bmm), {ns_sin:.2f} ns/sine (best of separate runs); "
          f"phi = {2 * flops / 1e9:.2f} GFLOP + {2 * sines / 1e6:.1f} M sines -> floor {floor_phi * 1e3:.1f} ms "
          f"(best), {rows['phi']['floor_ms']:.1f} ms (medians, timed in turns with phi: the ratio's floor)")
    print("| task | EFIS (ms) | naive (ms) | naive / EFIS | EFIS / floor | peak MB EFIS / naive |")
    print("|---|---|---|---|---|---|")
    for task, r in rows.items():
        fl = f"{r['efis_over_floor']:.2f}" if "efis_over_floor" in r else "-"
        mem = (f"{r['efis']['peak_mb']:.0f} / {r['naive']['peak_mb']:.0f}" if "peak_mb" in r["efis"] else "-")
        print(f"| {task} | {r['efis']['median_ms']:.1f} | {r['naive']['median_ms']:.1f} | "
              f"{r['speedup_vs_naive']:.2f}x | {fl} | {mem} |")
    print(f"written to {path}")


if __name__ == "__main__":
    main()
