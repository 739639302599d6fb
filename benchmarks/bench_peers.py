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

With ``--compare SOURCE TARGET`` it instead runs notebook 06's 3D table on any pair (built-in names or mesh
files, loaded by the package as ``efis_nb.morph`` loads them, with its real-shape settings where a mesh file is
given): EFIS once, then NeuralFlow*, LipMLP and NISE (``--methods`` to change them), through
:func:`efis_nb.baselines.peers.compare_methods` (end Chamfer / Hausdorff, topology and volume over t, motion
share, E_group, the advected mesh's distortion) and :func:`~efis_nb.baselines.peers.format_comparison`; writes
benchmarks/results/peers_compare.json.

    python benchmarks/bench_peers.py --compare my_source.obj sphere --preset laptop --steps 600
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
    ap.add_argument("--methods", nargs="*", default=None,
                    help="methods of fit_peer; 'name@lr' trains it at that learning rate (default: all of them "
                         "and adadiv@5e-5; with --compare: NeuralFlow*, LipMLP, NISE)")
    ap.add_argument("--compare", nargs=2, metavar=("SOURCE", "TARGET"), default=None,
                    help="run notebook 06's 3D comparison table on this pair instead (names or mesh files)")
    ap.add_argument("--res", type=int, default=64, help="--compare: the meshing grid of the table")
    args = ap.parse_args()
    torch.set_num_threads(1)
    over = {"seed": args.seed}
    if args.steps is not None:
        over["steps"] = args.steps
    if args.batch is not None:
        over["batch_size"] = args.batch
    if args.compare is not None:
        methods = list(COMPARE_METHODS) if args.methods is None else args.methods
        return compare_pair(*args.compare, preset=args.preset, methods=methods, res=args.res, **over)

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
    # EFIS is trained again right before each method: same conditions
    for spec in (args.methods or [*PEERS, "adadiv@5e-5"]):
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


#: The methods of ``--compare``: notebook 06's 3D section (name -> fit_peer method).
COMPARE_METHODS = {"NeuralFlow*": "neural_flow", "LipMLP": "lipmlp", "NISE": "nise"}


def compare_pair(source, target, *, preset="laptop", methods=tuple(COMPARE_METHODS), res=64, **over):
    """EFIS and ``methods`` (names of COMPARE_METHODS or fit_peer methods, 'name@lr' for a learning rate) on one
    pair, measured by peers.compare_methods; prints the table and writes results/peers_compare.json."""
    from efis_nb.baselines.peers import compare_methods, format_comparison

    t_all = time.perf_counter()
    results = {"EFIS": morph(source, target, preset=preset, **over)}
    print(f"EFIS: {len(results['EFIS'].history)} steps in {results['EFIS'].elapsed_s:.1f} s "
          f"({results['EFIS'].stop_reason})", flush=True)
    for spec in methods:
        name, _, lr = spec.partition("@")
        method = COMPARE_METHODS.get(name, name)
        r = fit_peer(method, source, target, preset=preset, **{**over, **({"lr": float(lr)} if lr else {})})
        results[spec] = r
        print(f"{spec}: {len(r.history)} steps in {r.elapsed_s:.1f} s ({r.stop_reason})", flush=True)
    t_cmp = time.perf_counter()
    rows = compare_methods(results, res=res, topology_times=(0.0, 0.25, 0.5, 0.75, 1.0))
    cmp_s = time.perf_counter() - t_cmp
    cfg = results["EFIS"].config
    payload = {"machine": machine_info(), "preset": preset, "overrides": over, "pair": [str(source), str(target)],
               "res": res, "config": dataclass_dict(cfg), "compare_s": cmp_s, "wall_s": time.perf_counter() - t_all,
               "rows": rows}
    path = save("peers_compare", payload)
    print(f"\n{source} -> {target}, preset {preset}, overrides {over}, EFIS lr {cfg.lr:g}, batch {cfg.batch_size}; "
          f"meshes at res {res}; comparison {cmp_s:.0f} s, whole run {payload['wall_s']:.0f} s\n")
    print(format_comparison(rows))
    print(f"written to {path}")
    return rows


def dataclass_dict(cfg):
    return {k: v for k, v in cfg.to_dict().items()}


if __name__ == "__main__":
    main()
