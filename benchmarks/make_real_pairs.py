"""Write the real-mesh morph pairs of BENCHMARKS.md ("Real meshes end to end") into a folder, with their
run configs, from a genus-0 mesh you have (the figures used cheburashka.obj of the public collection
alecjacobson/common-3d-test-models; no third-party mesh ships with this repo):

* ``twist.ply``: the mesh twisted about its y axis (up to 0.5 rad over its height), stretched by 1.15
  along x and bent along z by 0.15 sin(pi y'): a smooth deformation, same faces, same topology;
* ``fat.ply``: the twisted copy offset outwards by 0.008 (mesh units; marching cubes of its exact SDF
  on a 46^3 grid: 13.6k faces for cheburashka), so that thin parts (cheburashka's ears, 0.019 thick
  after normalisation) are thicker at the far end of the morph;
* ``ring.obj``: a genus-1 ring of varying radius, thickness and height (marching cubes of an SDF on a
  72^3 grid, 13k faces), to morph into the built-in torus;
* ``twist.yaml``, ``fat.yaml``, ``ring.yaml``: laptop-preset runs, the forward field meshed at 11 times
  at res 64 (the metrics add the backward field at t = 0), its topology in metrics.json taken at res 253
  in a narrow band with every extra small piece sampled 8x finer (``reconstruction.topology_refine: 2``,
  :func:`efis_nb.surfaces.topology.field_topology`): cheburashka's ears are 0.019 thick after normalisation, half
  a cell of res 64, and marching cubes at res 64 sees them at lone nodes.

    python benchmarks/make_real_pairs.py MESH OUT_DIR
    python -m efis_nb morph OUT_DIR/twist.yaml --out OUT_DIR/twist      # and fat.yaml, ring.yaml
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
import trimesh
import yaml
from skimage import measure

from efis_nb.surfaces import implicit, mesh_io

TIMES = [round(0.1 * k, 1) for k in range(11)]


def twisted(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    v = np.asarray(mesh.vertices)
    c = (v.max(0) + v.min(0)) / 2
    v = v - c
    y = (v[:, 1] - v[:, 1].min()) / np.ptp(v[:, 1])
    a = 0.5 * y
    x, z = v[:, 0] * np.cos(a) - v[:, 2] * np.sin(a), v[:, 0] * np.sin(a) + v[:, 2] * np.cos(a)
    w = np.column_stack([1.15 * x, v[:, 1], z + 0.15 * np.sin(np.pi * y)])
    return trimesh.Trimesh(w + c, mesh.faces, process=False)


def offset(mesh: trimesh.Trimesh, d: float, res: int = 46, pad: float = 0.05) -> trimesh.Trimesh:
    lo, hi = mesh.bounds
    axes = [np.linspace(lo[i] - pad, hi[i] + pad, res) for i in range(3)]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sdf = implicit.exact_sdf(mesh, p).reshape(res, res, res)
    v, f, _, _ = measure.marching_cubes(sdf, d, spacing=tuple(a[1] - a[0] for a in axes))
    return trimesh.Trimesh(v + lo - pad, f, process=False)


def ring(res: int = 72) -> trimesh.Trimesh:
    ax = np.linspace(-1, 1, res)
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    th = np.arctan2(Y, X)
    R, r, zc = 0.5 + 0.08 * np.cos(2 * th), 0.17 + 0.05 * np.sin(3 * th), 0.12 * np.sin(th)
    sdf = np.sqrt((np.sqrt(X ** 2 + Y ** 2) - R) ** 2 + (Z - zc) ** 2) - r
    v, f, _, _ = measure.marching_cubes(sdf, 0.0, spacing=(ax[1] - ax[0],) * 3)
    return trimesh.Trimesh(v - 1.0, f, process=False)


def config(name, source, target):
    return {"name": name, "source": source, "target": target, "preset": "laptop",
            "reconstruction": {"times": TIMES, "res": 64, "modes": ["forw"], "topology_refine": 2}}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mesh")
    ap.add_argument("out")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = out / ("source" + Path(args.mesh).suffix)
    shutil.copyfile(args.mesh, src)
    mesh = mesh_io.load_mesh(src)
    mesh_io.check_mesh(mesh)
    tw = twisted(mesh)
    tw.export(out / "twist.ply")
    offset(mesh_io.load_mesh(out / "twist.ply"), 0.008).export(out / "fat.ply")   # from the file, as a user would
    ring().export(out / "ring.obj")
    for name, a, b in (("twist", src.name, "twist.ply"), ("fat", src.name, "fat.ply"), ("ring", "ring.obj", "torus")):
        (out / f"{name}.yaml").write_text(yaml.safe_dump(config(name, a, b), sort_keys=False))
        if b != "torus":
            print(f"{name}: {mesh_io.check_mesh(mesh_io.load_mesh(out / b)).summary()}")
    print(f"ring: {mesh_io.check_mesh(mesh_io.load_mesh(out / 'ring.obj')).summary()}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
