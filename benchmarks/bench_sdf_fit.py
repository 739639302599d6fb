"""Fitting g to a real mesh, the options side by side: grid SDF at several resolutions, SIRENs.

For one mesh (a path; default: the package's own articulated figure at res 128, about 15k faces,
since no third-party mesh ships with the repo), normalised into [-0.9, 0.9]^3, each option is fitted by
``efis_nb.surfaces.fitting.fit_mesh_sdf`` (no cache) and checked by ``fit_report``:

* ``grid-R``: the exact SDF (point-cloud-utils) on an R^3 grid, tricubic B-spline (ci / laptop presets);
* ``siren-paper``: the paper's SIREN (6 x 128, w0 = 60, lr 1e-4, batch 4096, sign-supervised) with a
  step budget (``--siren-steps``, default 300: the 3000 default takes tens of minutes on this CPU);
* ``siren-small``: 4 x 64, w0 = 30, lr 5e-4 with the same budget.

Per option: fitting time, surface error (mean |g| on 20k surface samples, normalised units; target
1e-3), normal error, sign accuracy on 100k uniform points of [-1.2, 1.2]^3, and the zero set's
components / genus over that box against the mesh's. Writes benchmarks/results/sdf_fit.json and prints
a markdown table.

    python benchmarks/bench_sdf_fit.py [MESH] [--siren-steps N] [--only grid]     # --only grid-128: one option
"""
from __future__ import annotations

import argparse
import os
import warnings

import torch
from _common import machine_info, save

from efis_nb.surfaces import fitting, mesh_io, shapes


def options(siren_steps: int) -> dict:
    return {
        "grid-96": {"method": "grid", "res": 96},
        "grid-128": {"method": "grid", "res": 128},
        "grid-160": {"method": "grid", "res": 160},
        "siren-paper": {"method": "siren", "steps": siren_steps},
        "siren-small": {"method": "siren", "steps": siren_steps, "hidden": 64, "layers": 4, "w0": 30.0,
                        "lr": 5e-4},
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mesh", nargs="?", help="mesh file (default: the built-in figure, res 128)")
    ap.add_argument("--siren-steps", type=int, default=300)
    ap.add_argument("--only", help="options whose name starts with this (grid, siren, grid-128...)")
    args = ap.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    if args.mesh:
        mesh, name = mesh_io.load_mesh(args.mesh), args.mesh
    else:
        mesh, name = shapes.get("figure_rest", res=128).mesh, "figure_rest (res 128)"
    mesh_io.check_mesh(mesh)
    mesh, _ = mesh_io.normalise(mesh)
    rows = {}
    for key, opts in options(args.siren_steps).items():
        if args.only and not key.startswith(args.only):
            continue
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", fitting.FitWarning)
            _, rep = fitting.fit_mesh_sdf(mesh, opts, progress=True, name=key)
        rep["warnings"] = [str(w.message) for w in caught if issubclass(w.category, fitting.FitWarning)]
        rows[key] = rep
    load = os.getloadavg()
    payload = dict(machine=machine_info(), mesh=name, faces=len(mesh.faces), results=rows, load_average=load)
    path = save("sdf_fit", payload)
    print(f"mesh: {name}, {len(mesh.faces)} faces; load average at the end {load[0]:.1f} / {load[1]:.1f} / "
          f"{load[2]:.1f} (1 / 5 / 15 min)\n")
    print("| option | fit time (s) | check (s) | steps | surface error | normal error | sign accuracy | zero set (components, genus) | mesh |")
    print("|---|---|---|---|---|---|---|---|---|")
    for key, r in rows.items():
        zs = r["zero_set"]
        print(f"| {key} | {r['time_s']:.1f} | {r['check_time_s']:.1f} | {r['steps'] or '-'} | {r['surface_error']:.2e} | {r['normal_error']:.2e} "
              f"| {r['sign_accuracy']:.5f} | {zs.get('components_checked', zs['components'])}, "
              f"{zs.get('genus_checked', zs['genus'])}{'' if zs['closed'] else ' (open)'} "
              f"| {r['mesh_topology']['components']}, {r['mesh_topology']['genus']} |")
    print(f"written to {path}")


if __name__ == "__main__":
    main()
