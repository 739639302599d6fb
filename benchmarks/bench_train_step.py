"""One training step of the full morphing loss, side by side (issue: morphing end to end).

Paper network (EFISFlow preset "paper"), sphere -> rounded box, batch 5000 and 20000, float32:
efis_nb.losses.morph_losses (shared passes, forward-mode Jacobians) against the naive step of
naive_step.py (naive flow, autograd Jacobians, Dirichlet through a mid time, no shared work). A step is
loss + backward + Adam update, the two implementations timed in turns (same machine conditions for
both). Peak memory in fresh child processes. Writes
benchmarks/results/train_step.json and prints a markdown table.
"""
from __future__ import annotations

import argparse
import time

import torch

from _common import machine_info, peak_memory_mb, save, summary, timeit_interleaved, turn_ratio
from naive_flow import NaiveFlow
from naive_step import naive_losses

from efis_nb import EFISFlow, shapes
from efis_nb.losses import LossWeights, morph_losses, sample_morph_batch


def build(kind, n, seed=0):
    torch.manual_seed(seed)
    flow = EFISFlow(dim=3, preset="paper").perturb_(0.05, torch.Generator().manual_seed(seed))
    s0, s1 = shapes.get("sphere"), shapes.get("rounded_box")
    g0, g1 = s0.implicit, s1.implicit
    batch = sample_morph_batch(s0, s1, n, seed=seed)
    w = LossWeights()
    if kind == "efis_compiled":
        flow.compile()                       # the layers' MLPs through torch.compile (compiled below)
    model = NaiveFlow.like(flow) if kind == "naive" else flow
    opt = torch.optim.Adam(model.parameters(), lr=5e-5)

    def step():
        opt.zero_grad(set_to_none=True)
        if kind != "naive":
            total, _ = morph_losses(model, g0, g1, batch, w)
        else:
            total = naive_losses(model, g0, g1, batch, w)
        total.backward()
        opt.step()
        return float(total.detach())
    return step


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batches", type=int, nargs="+", default=[5000, 20000])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--no-compile", action="store_true", help="skip the flow.compile() row (a minute or two)")
    args = ap.parse_args()
    rows = {}
    for n in args.batches:
        r = {}
        for kind in ("efis", "naive"):   # peak memory first, in fresh children, before this process grows
            r[kind] = {} if args.no_memory else dict(peak_mb=peak_memory_mb(build, kind, n))
        steps = {kind: build(kind, n) for kind in ("efis", "naive")}
        if not args.no_compile:
            steps["efis_compiled"] = build("efis_compiled", n)
            t_start = time.perf_counter()
            steps["efis_compiled"]()                                  # compiles here (once per process)
            r["efis_compiled"] = dict(first_step_s=time.perf_counter() - t_start)
        timed = timeit_interleaved(steps, repeats=args.repeats, warmup=1)
        for kind, ts in timed.items():
            med, tmin = summary(ts)
            r[kind].update(median_s=med, min_s=tmin)
        r["speedup"] = r["naive"]["median_s"] / r["efis"]["median_s"]
        r["speedup_per_turn"] = turn_ratio(timed["naive"], timed["efis"])
        if "efis_compiled" in timed:
            r["compiled_speedup"] = r["naive"]["median_s"] / r["efis_compiled"]["median_s"]
            r["compiled_speedup_per_turn"] = turn_ratio(timed["naive"], timed["efis_compiled"])
        if not args.no_memory:
            r["memory_ratio"] = r["efis"]["peak_mb"] / r["naive"]["peak_mb"]
        rows[str(n)] = r
    path = save("train_step", dict(machine=machine_info(), preset="paper", dtype="float32", results=rows))
    print("| batch | EFIS step (s) | naive step (s) | naive / EFIS (medians, per turn) | peak MB EFIS / naive (ratio) |")
    print("|---|---|---|---|---|")
    for n, r in rows.items():
        mem = (f"{r['efis']['peak_mb']:.0f} / {r['naive']['peak_mb']:.0f} ({r['memory_ratio']:.2f})"
               if "memory_ratio" in r else "-")
        print(f"| {n} | {r['efis']['median_s']:.3f} | {r['naive']['median_s']:.3f} | {r['speedup']:.2f}x, {r['speedup_per_turn']:.2f}x | {mem} |")
    for n, r in rows.items():
        if "compiled_speedup" in r:
            print(f"batch {n}, flow.compile(): {r['efis_compiled']['median_s']:.3f} s a step, "
                  f"{r['compiled_speedup']:.2f}x / {r['compiled_speedup_per_turn']:.2f}x faster than naive "
                  f"(first step, compiling: {r['efis_compiled']['first_step_s']:.0f} s)")
    print(f"written to {path}")


if __name__ == "__main__":
    main()
