"""Quality of the laptop preset, sphere -> rounded box, within a 30 s training budget (issue: morphing).

Trains with ``efis_nb.morph(..., preset="laptop", time_budget_s=30)`` and measures, on meshes extracted
at res 96 over [-1.2, 1.2]^3:

* Chamfer at t = 1 both ways: the forward field f0(., 1) (S0 pushed to t = 1) against the target mesh,
  and the backward field f1(., 0) against the source mesh. Chamfer = mean of squared nearest distances,
  both directions summed, shapes in [-1, 1]^3 (efis_nb.surfaces.distances.chamfer_distance);
* the same for the identity flow (untrained) and for the target against a remeshing of itself (the
  measure's own floor at this resolution and sample count), in the same run;
* topology (components, genus) of the blended field's meshes (res 48) at 11 times: constant (Sec. 3.2).

Writes benchmarks/results/morph_quality.json and prints a markdown table.
"""
from __future__ import annotations

import time

import numpy as np
import torch
from _common import machine_info, save

from efis_nb import EFISFlow, MorphField, morph
from efis_nb.surfaces import shapes
from efis_nb.surfaces.distances import chamfer_distance
from efis_nb.surfaces.meshing import extract_mesh
from efis_nb.surfaces.topology import topology_over_time

RES = 96


def chamfers(flow, s0, s1):
    fw = MorphField(flow, s0.implicit, s1.implicit, mode="forw")
    bw = MorphField(flow, s0.implicit, s1.implicit, mode="backw")
    m1 = extract_mesh(fw.at(1.0), res=RES)
    m0 = extract_mesh(bw.at(0.0), res=RES)
    return chamfer_distance(m1, s1.mesh), chamfer_distance(m0, s0.mesh)


def main():
    torch.manual_seed(0)
    s0, s1 = shapes.get("sphere"), shapes.get("rounded_box")
    floor = chamfer_distance(extract_mesh(s1.implicit, res=RES), s1.mesh)
    ident = chamfers(EFISFlow(dim=3, preset="laptop"), s0, s1)
    t = time.perf_counter()
    result = morph("sphere", "rounded_box", preset="laptop", time_budget_s=30.0, seed=0)
    wall = time.perf_counter() - t
    fwd, bwd = chamfers(result.flow, s0, s1)
    times = np.linspace(0, 1, 11)
    field = result.field("meanw")
    topo = topology_over_time([extract_mesh(field.at(float(ti)), res=48) for ti in times])
    payload = dict(machine=machine_info(), preset="laptop", steps_run=len(result.history),
                   stop_reason=result.stop_reason, train_wall_s=wall, elapsed_s=result.elapsed_s,
                   chamfer_forward_t1=fwd, chamfer_backward_t0=bwd, chamfer_identity=ident,
                   chamfer_floor=floor, topology=topo, topology_constant=len(set(topo)) == 1)
    path = save("morph_quality", payload)
    print("| measure | value |\n|---|---|")
    print(f"| training (budget 30 s) | {len(result.history)} steps, {result.elapsed_s:.1f} s, stop: {result.stop_reason} |")
    print(f"| Chamfer forward f0(., 1) vs target | {fwd:.2e} |")
    print(f"| Chamfer backward f1(., 0) vs source | {bwd:.2e} |")
    print(f"| Chamfer, identity flow (untrained) | {ident[0]:.2e} / {ident[1]:.2e} |")
    print(f"| Chamfer floor (target remeshed at res {RES}) | {floor:.2e} |")
    print(f"| topology (components, genus) over 11 times | {sorted(set(topo))} |")
    print(f"written to {path}")


if __name__ == "__main__":
    main()
