"""One training step of the full morphing loss, side by side (issue: morphing end to end).

Paper network (EFISFlow preset "paper"), sphere -> rounded box, batch 5000 and 20000, float32:
efis_nb.losses.terms.morph_losses (shared passes, forward-mode Jacobians) against the naive step of
naive_step.py (naive flow, autograd Jacobians, Dirichlet through a mid time, no shared work). A step is
loss + backward + Adam update, the two implementations timed in turns (same machine conditions for
both). Peak memory in fresh child processes. Writes
benchmarks/results/train_step.json and prints a markdown table.
"""
from __future__ import annotations

import argparse

import torch
from _common import machine_info, peak_memory_mb, save, summary, timeit_interleaved, turn_ratio
from naive_flow import NaiveFlow
from naive_step import naive_losses

from efis_nb import EFISFlow
from efis_nb.losses.terms import LossWeights, morph_losses, sample_morph_batch
from efis_nb.surfaces import shapes


def build(kind, n, seed=0):
    torch.manual_seed(seed)
    flow = EFISFlow(dim=3, preset="paper").perturb_(0.05, torch.Generator().manual_seed(seed))
    s0, s1 = shapes.get("sphere"), shapes.get("rounded_box")
    g0, g1 = s0.implicit, s1.implicit
    batch = sample_morph_batch(s0, s1, n, seed=seed)
    w = LossWeights()
    model = flow if kind == "efis" else NaiveFlow.like(flow)
    opt = torch.optim.Adam(model.parameters(), lr=5e-5)

    def step():
        opt.zero_grad(set_to_none=True)
        if kind == "efis":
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
    args = ap.parse_args()
    rows = {}
    for n in args.batches:
        r = {}
        for kind in ("efis", "naive"):   # peak memory first, in fresh children, before this process grows
            r[kind] = {} if args.no_memory else dict(peak_mb=peak_memory_mb(build, kind, n))
        timed = timeit_interleaved({kind: build(kind, n) for kind in ("efis", "naive")},
                                   repeats=args.repeats, warmup=1)
        for kind, ts in timed.items():
            med, tmin = summary(ts)
            r[kind].update(median_s=med, min_s=tmin)
        r["speedup"] = r["naive"]["median_s"] / r["efis"]["median_s"]
        r["speedup_per_turn"] = turn_ratio(timed["naive"], timed["efis"])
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
    print(f"written to {path}")


if __name__ == "__main__":
    main()
