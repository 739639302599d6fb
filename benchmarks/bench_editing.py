"""Thin-shell editing energies (App. C) side by side with plain double autograd (issue 15).

Run: ``python benchmarks/bench_editing.py`` (options: --n, --preset, --repeats, --no-memory).

Both compute the same bending (Eq. A7) and stretching (Eq. A8) with the weight of Eq. (A9) at x = D^{-1}(y)
for N samples y of a torus, on the same perturbed EFISFlow, float32:

* ``efis``: efis_nb.losses.thin_shell.editing_energies (J_D from the flow's forward-mode Jacobians, its second
  derivatives by d forward-mode JVPs of that Jacobian, H_g~ by the chain rule);
* ``naive``: D(x) = flow(x, 1, -1) by autograd: d reverse passes for J_D, one for grad g~, d more through
  that gradient for H_g~ (double backward through the flow), d + 1 through g for H_g.

Tasks: ``energies`` (the two means, graph kept as in training) and ``step`` (then a backward of
bend + 10 * stretch to the parameters: one editing step without the optimiser). Timed in turns
(efis, naive, efis, ...: the shared machine's speed drifts), peak memory in fresh child processes.
Writes benchmarks/results/editing_<preset>_n<N>.json and prints a markdown table.
"""
from __future__ import annotations

import argparse
import math

import torch
from _common import machine_info, peak_memory_mb, save, summary, timeit_interleaved, turn_ratio

from efis_nb import EFISFlow
from efis_nb.losses import thin_shell
from efis_nb.surfaces import implicit


def naive_energies(flow, g, y, t=1.0):
    """Bending and stretching means (weighting "paper"), every derivative by plain autograd."""
    x = flow(y, 0.0, t)
    D = flow(x, t, -t)
    d = y.shape[1]
    J = torch.stack([torch.autograd.grad(D[:, k].sum(), x, create_graph=True)[0] for k in range(d)], 1)
    gt = g(D)
    ggt = torch.autograd.grad(gt.sum(), x, create_graph=True)[0]
    H_gt = torch.stack([torch.autograd.grad(ggt[:, i].sum(), x, create_graph=True)[0] for i in range(d)], 1)
    gg = torch.autograd.grad(gt.sum(), D, create_graph=True)[0]
    H_g = torch.stack([torch.autograd.grad(gg[:, i].sum(), D, create_graph=True)[0] for i in range(d)], 1)
    n = ggt / ggt.norm(dim=1, keepdim=True)
    ng = gg / gg.norm(dim=1, keepdim=True)
    eye = torch.eye(d, dtype=y.dtype, device=y.device)
    P = eye - n[:, :, None] * n[:, None, :]
    Jt = J.transpose(1, 2)
    w = torch.linalg.det(J @ P + ng[:, :, None] * n[:, None, :]).abs() ** -2
    bend = ((P @ (H_gt - Jt @ H_g @ J) @ P) ** 2).sum((1, 2))
    stretch = ((P @ (eye - Jt @ J) @ P) ** 2).sum((1, 2))
    return (w * bend).mean(), (w * stretch).mean()


def efis_energies(flow, g, y, t=1.0):
    e = thin_shell.editing_energies(flow, g, y, t)
    return e["bending_mean"], e["stretching_mean"]


def _setup(n, preset, dtype=torch.float32, seed=0):
    torch.manual_seed(seed)
    flow = EFISFlow(dim=3, preset=preset).to(dtype).perturb_(0.05, torch.Generator().manual_seed(seed))
    g = implicit.Torus(0.5, 0.2)
    gen = torch.Generator().manual_seed(seed)
    u, v = 2 * math.pi * torch.rand(2, n, generator=gen, dtype=dtype)
    y = torch.stack([(0.5 + 0.2 * v.cos()) * u.cos(), (0.5 + 0.2 * v.cos()) * u.sin(), 0.2 * v.sin()], 1)
    return flow, g, y


def build(kind, task, n, preset):
    """A zero-argument function doing ``task`` with the ``kind`` implementation (timing and memory)."""
    flow, g, y = _setup(n, preset)
    energies = {"efis": efis_energies, "naive": naive_energies}[kind]

    def fn():
        flow.zero_grad(set_to_none=True)
        b, s = energies(flow, g, y)
        if task == "step":
            (b + 10 * s).backward()
        return None
    return fn


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--preset", default="laptop")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--no-memory", action="store_true")
    args = ap.parse_args()

    # the two compute the same numbers (float64, a few points): else the timings would mean nothing
    flow, g, y = _setup(16, args.preset, torch.float64)
    for a, b in zip(efis_energies(flow, g, y), naive_energies(flow, g, y)):
        assert torch.allclose(a, b, rtol=1e-7), (a, b)

    rows = {}
    for task in ("energies", "step"):
        peaks = {} if args.no_memory else {k: peak_memory_mb(build, k, task, args.n, args.preset)
                                           for k in ("efis", "naive")}
        timed = timeit_interleaved({k: build(k, task, args.n, args.preset) for k in ("efis", "naive")},
                                   repeats=args.repeats, warmup=1)
        r = {}
        for k in ("efis", "naive"):
            med, tmin = summary(timed[k])
            r[k] = dict(median_ms=med * 1e3, min_ms=tmin * 1e3, **({"peak_mb": peaks[k]} if peaks else {}))
        r["speedup_vs_naive_per_turn"] = turn_ratio(timed["naive"], timed["efis"])
        rows[task] = r
    path = save(f"editing_{args.preset}_n{args.n}",
                dict(n=args.n, preset=args.preset, dtype="float32", machine=machine_info(), rows=rows))
    print(f"| editing, {args.preset} preset, N = {args.n}, float32 | efis ms (median) | naive ms (median) | "
          f"speed-up (median per turn) | efis peak MB | naive peak MB |")
    print("|---|---|---|---|---|---|")
    for task, r in rows.items():
        pe, pn = (f"{r[k].get('peak_mb', float('nan')):.0f}" for k in ("efis", "naive"))
        print(f"| {task} | {r['efis']['median_ms']:.0f} | {r['naive']['median_ms']:.0f} | "
              f"{r['speedup_vs_naive_per_turn']:.2f}x | {pe} | {pn} |")
    print(f"written to {path}")


if __name__ == "__main__":
    main()
