"""EFIS against its morphing peers on one pair, in one run (issue 28): training time and end quality.

Trains EFIS (``efis_nb.morph``) and every method of :func:`efis_nb.baselines.peers.fit_peer` on the same pair
(default circle -> star) at the same preset, steps, batch and seed, and measures for each:

* training time (``elapsed_s``), as a ratio to EFIS's: EFIS is trained again right before each method
  (the same deterministic run) and the ratio is taken to that run's time, so that each ratio compares two
  runs made minutes apart (this machine's speed drifts by up to 4x within minutes; every EFIS time is kept);
* end quality (:func:`efis_nb.baselines.peers.end_chamfer`, contours at res 128): Chamfer and Hausdorff of the
  method's own t = 0 and t = 1 shapes against S0 and S1 (for flows the shapes they carry, f1(., 0) and
  f0(., 1); for LipMLP and NISE their field's zero sets);
* for the methods with trajectories, the share of the final displacement of S0's points reached at
  t = 0.5 (:func:`efis_nb.viz.view2d.motion_profile`; constant speed gives 0.5, Sec. 6.1's inertia less);
* the identity (untrained) flow's end Chamfer, the scale the others are read against.

INSD needs correspondences; this pair has none, so it gets
:func:`efis_nb.morphing.correspondence.radial_correspondences` (64 points of the target and the source's on
the same rays), information the other methods do not have.

Writes benchmarks/results/peers.json and prints a markdown table.

    python benchmarks/bench_peers.py --preset ci --steps 150
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from _common import machine_info, save

from efis_nb.baselines.peers import PEERS, end_chamfer, fit_peer
from efis_nb.morphing import fields
from efis_nb.morphing.correspondence import radial_correspondences
from efis_nb.morphing.task import morph


def motion_half(result):
    from efis_nb.viz import view2d
    curve = result.source.polyline[0][:-1]
    times = np.linspace(0.0, 1.0, 21)
    flow = result.flow
    traj = fields.trajectories(curve, flow, times)
    return float(np.interp(0.5, times, view2d.motion_profile(traj)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="ci")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pair", nargs=2, default=("circle", "star"))
    ap.add_argument("--methods", nargs="*", default=[*PEERS, "adadiv@5e-5"],
                    help="methods of fit_peer; 'name@lr' trains it at that learning rate")
    args = ap.parse_args()
    torch.set_num_threads(1)
    over = {"seed": args.seed}
    if args.steps is not None:
        over["steps"] = args.steps
    if args.batch is not None:
        over["batch_size"] = args.batch

    rows = {}

    def efis_run(tag):
        t = time.perf_counter()
        r = morph(*args.pair, preset=args.preset, **over)
        wall = time.perf_counter() - t
        rows[tag] = dict(elapsed_s=r.elapsed_s, wall_s=wall, steps=len(r.history), stop=r.stop_reason,
                         **end_chamfer(r), motion_half=motion_half(r))
        print(tag, rows[tag], flush=True)
        return r

    ident = fit_peer("neural_flow", *args.pair, preset=args.preset, **{**over, "steps": 1, "lr": 1e-12})
    rows["identity flow"] = dict(end_chamfer(ident))
    first = None
    for spec in args.methods:               # EFIS is trained again right before each method: same conditions
        m, _, lr = spec.partition("@")
        first = efis_run(f"EFIS (before {spec})")
        kw = {**over, **({"lr": float(lr)} if lr else {})}
        if m == "insd":                     # INSD needs correspondences: made up along rays
            kw["landmarks"] = radial_correspondences(*args.pair)
        t = time.perf_counter()
        r = fit_peer(m, *args.pair, preset=args.preset, **kw)
        wall = time.perf_counter() - t
        efis_s = rows[f"EFIS (before {spec})"]["elapsed_s"]
        rows[spec] = dict(elapsed_s=r.elapsed_s, wall_s=wall, steps=len(r.history), stop=r.stop_reason,
                          **end_chamfer(r), motion_half=motion_half(r) if r.is_flow else None,
                          time_ratio=r.elapsed_s / efis_s, lr=r.config.lr)
        print(spec, rows[spec], flush=True)
    for k, row in rows.items():
        if k.startswith("EFIS"):
            row["time_ratio"] = 1.0
    payload = {"machine": machine_info(), "preset": args.preset, "overrides": over, "pair": list(args.pair),
                   "config": dataclass_dict(first.config), "rows": rows}
    path = save("peers", payload)
    print(f"\n{args.pair[0]} -> {args.pair[1]}, preset {args.preset}, overrides {over}\n")
    print("| method | steps | training time | x EFIS | Chamfer t=0 | Chamfer t=1 | Hausdorff t=0 | Hausdorff t=1 "
          "| motion share at t=0.5 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for k, row in rows.items():
        if "elapsed_s" not in row:
            print(f"| {k} | - | - | - | {row['chamfer0']:.2e} | {row['chamfer1']:.2e} | {row['hausdorff0']:.3f} "
                  f"| {row['hausdorff1']:.3f} | - |")
            continue
        mh = "-" if row["motion_half"] is None else f"{row['motion_half']:.2f}"
        print(f"| {k} | {row['steps']} | {row['elapsed_s']:.1f} s | {row['time_ratio']:.2f} | {row['chamfer0']:.2e} "
              f"| {row['chamfer1']:.2e} | {row['hausdorff0']:.3f} | {row['hausdorff1']:.3f} | {mh} |")
    print(f"written to {path}")


def dataclass_dict(cfg):
    return {k: v for k, v in cfg.to_dict().items()}


if __name__ == "__main__":
    main()
