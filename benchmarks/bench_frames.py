"""The frames a morph run meshes and checks (its verdict): every grid node evaluated, against the grid
seeded by the flow (efis_nb.surfaces.meshing.seeded_grid), side by side.

For a trained run folder (``RUN``, a 3D morph; default: a laptop-size flow with random weights between the
built-in torus and rounded box, which deforms space as a trained flow does), the forward field f0 is meshed
at 11 times at ``--res`` (96) both ways, and each frame's topology is checked
(efis_nb.surfaces.topology.field_topology with the verdict's settings, efis_nb.morphing.verdict.FRAME_VERIFY
and FRAME_MAX_SEPARATE) on the grid made:

* ``full``: the field at all res^3 nodes (``meshing.evaluate_grid``, chunks of 8192): what runs did before;
* ``seeded``: samples of S0 carried by the flow to t (``fields.frame_seeds``) seed the band where the field
  is evaluated (``meshing.seeded_grid``); the rest of the grid gets its region's sign.

Reported per method: seconds for the 11 frames (grid + marching cubes + topology check), field evaluations,
and whether the two give the same signs at every node and the same mesh. The floor is the flow's own cost
for the seeded method's evaluations (f0 at that many points, timed alone). Writes
benchmarks/results/frames.json and prints a markdown table.

    python benchmarks/bench_frames.py [RUN] [--res 96]
"""
from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from _common import machine_info, save

from efis_nb.flow.efis_flow import EFISFlow
from efis_nb.morphing import fields, verdict
from efis_nb.surfaces import meshing, shapes
from efis_nb.surfaces.topology import field_topology

TIMES = [round(0.1 * k, 1) for k in range(11)]


def load(run):
    if run is None:
        s0, s1 = shapes.get("torus", res=96), shapes.get("rounded_box", res=96)
        torch.manual_seed(0)
        flow = EFISFlow(dim=3, preset="laptop").perturb_(0.15, torch.Generator().manual_seed(0)).eval()
        return flow, s0, s1, "built-in torus -> rounded box, laptop flow with random weights (scale 0.15)"
    from efis_nb.runs.config import RunConfig, read_yaml
    from efis_nb.runs.outputs import _run_shape
    from efis_nb.training.checkpoint import load_flow
    run = Path(run)
    rc = RunConfig.from_dict(read_yaml(run / "config.yaml"), base_dir=run, where=str(run))
    flow = load_flow(run / "checkpoint.pt").eval()
    s0 = _run_shape(rc.shape_args()[0], rc.sdf, run / "sdf_source.pt")
    s1 = _run_shape(rc.shape_args()[1], rc.sdf, run / "sdf_target.pt")
    return flow, s0, s1, f"run folder {run.name} ({rc.source.get('path', rc.source)} -> {rc.target.get('path', rc.target)})"


def frame(at, grid, res):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mesh = meshing.extract_mesh(grid, bound=1.2, allow_empty=True)
    topo = field_topology(at, grid, bound=1.2, verify=verdict.FRAME_VERIFY, max_separate=verdict.FRAME_MAX_SEPARATE)
    return mesh, (topo["components_checked"], topo["genus_checked"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="?")
    ap.add_argument("--res", type=int, default=96)
    args = ap.parse_args()
    flow, s0, s1, what = load(args.run)
    field = fields.MorphField(flow, s0.implicit, s1.implicit, "forw")
    p0, p1 = verdict.seed_points(s0.mesh), verdict.seed_points(s1.mesh)
    res, rows = args.res, []
    tot = {"full": 0.0, "seeded": 0.0, "floor": 0.0, "evals_full": 0, "evals_seeded": 0}
    same_signs = same_mesh = same_topo = True
    with torch.no_grad():
        for t in TIMES:
            at = field.at(t)
            a = time.perf_counter()
            full = meshing.evaluate_grid(at, res, 1.2, chunk=8192, progress=False)
            m_full, topo_full = frame(at, full, res)
            b = time.perf_counter()
            grid, st = meshing.seeded_grid(at, fields.frame_seeds(field, t, p0, p1), res, 1.2)
            m_seed, topo_seed = frame(at, grid, res)
            c = time.perf_counter()
            x = torch.rand(st["evaluated"], 3, generator=torch.Generator().manual_seed(0)) * 2.4 - 1.2
            for s in range(0, len(x), 8192):
                at(x[s:s + 8192])
            d = time.perf_counter()
            tot["full"] += b - a
            tot["seeded"] += c - b
            tot["floor"] += d - c
            tot["evals_full"] += res ** 3
            tot["evals_seeded"] += st["evaluated"]
            same_signs &= bool(np.array_equal(full >= 0, grid >= 0))
            same_mesh &= bool(len(m_full.faces) == len(m_seed.faces) and np.allclose(m_full.vertices, m_seed.vertices))
            same_topo &= topo_full == topo_seed
            rows.append({"t": t, "full_s": b - a, "seeded_s": c - b, "fraction": st["fraction"], "rounds": st["rounds"],
                         "topology": topo_seed})
    payload = {"what": what, "res": res, "times": TIMES, "frames": rows, "totals": tot, "same_signs": same_signs,
               "same_mesh": same_mesh, "same_topology": same_topo, "threads": torch.get_num_threads(),
               "machine": machine_info()}
    save("frames", payload)
    print(f"{what}, res {res}, 11 frames, {torch.get_num_threads()} thread(s)\n")
    print("| method | 11 frames (s) | field evaluations | ratio to seeded |")
    print("|---|---|---|---|")
    print(f"| every node (before) | {tot['full']:.1f} | {tot['evals_full']:,} | {tot['full'] / tot['seeded']:.1f} |")
    print(f"| seeded by the flow | {tot['seeded']:.1f} | {tot['evals_seeded']:,} | 1.0 |")
    print(f"| floor: f0 at the seeded count | {tot['floor']:.1f} | {tot['evals_seeded']:,} | "
          f"{tot['floor'] / tot['seeded']:.2f} |")
    print(f"\nsame signs at every node: {same_signs}; same meshes: {same_mesh}; same checked topology: {same_topo}")


if __name__ == "__main__":
    main()
