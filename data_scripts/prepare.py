"""Prepare real meshes for the notebooks: check, normalise into [-1, 1]^3, fit a SIREN SDF (Sec. 6).

Nothing here is needed by the notebooks' built-in shapes; this is for users who have meshes of their own
or a dataset. Each prepared shape is a folder ``data/prepared/NAME/`` with

    mesh.ply      the normalised mesh (binary PLY, opens in MeshLab / Blender)
    sdf.pt        the fitted SDF (efis_nb.surfaces.fitting.save_sdf: the grid SDF, or the paper's SIREN with
                  --method siren), CPU-loadable, valid in all of R^3 (clipped to the training box)
    report.json   mesh checks (watertight, components, genus), cleaning and repair, the normalisation,
                  the fit report (time, surface error, sign accuracy, topology of the zero set)

A run config uses it as ``source: prepared:NAME`` (or the folder's path), reusing the fitted SDF.

which ``efis_nb.surfaces.shapes.load_prepared(NAME)`` turns back into a Shape, and notebook 02 picks up.

Commands
--------
  python data_scripts/prepare.py mesh INPUT.ply --name NAME [--pair OTHER.ply --pair-name NAME2]
  python data_scripts/prepare.py faust FAUST_DIR [--ids 80 81 ...]   # MPI-FAUST training registrations
  python data_scripts/prepare.py fetch URL --name NAME [--sha256 HASH] # download with pooch, then `mesh`

FAUST needs a (free) registration at its website, so it cannot be downloaded by a script: download and
extract it yourself and pass the folder holding ``training/registrations/tr_reg_0XX.ply``. As in the
paper (App. D) the default pairs are Faust1 with Faust2..Faust9, i.e. tr_reg_080 with 081, 084, 087, 085,
083, 088, 089, 086 (:data:`FAUST_PAPER_IDS`: the paper's names, so Table 3's row "faust 1-3" is 080 -> 084),
normalised jointly with feet aligned; the
registered meshes share their vertex order, so vertex i of one corresponds to vertex i of the other
(landmarks and held-out correspondences for Table 3).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from efis_nb.runs.folder import safe_name
from efis_nb.surfaces import fitting, mesh_io, shapes
from efis_nb.surfaces.meshing import export_ply
from efis_nb.util.atomic import atomic_write

DEFAULT_OUT = Path("data/prepared")


def prepare_one(mesh, name, out=DEFAULT_OUT, *, transform=None, method="grid", res=128, steps=3000,
                tol=1e-3, seed=0, hidden=128, layers=6, w0=60.0, check_res=128, progress=True, repair=None):
    """Check a (normalised) mesh, fit its SDF and write the prepared folder. Returns its path.

    The fit is :func:`efis_nb.surfaces.fitting.cached_fit` (the cache is reused across runs): ``method="grid"``
    samples the exact SDF on a res^3 grid (seconds), ``"siren"`` fits the paper's SIREN, sign-supervised
    by the exact SDF, so the SDF is negative inside away from the surface too, which the
    interior/exterior loss (Eq. 13) needs. ``repair`` is what was done to the mesh before (recorded).
    """
    safe_name(name, "--name (the prepared folder's name under --out)")
    report = shapes.check_mesh(mesh, name=name)
    options = {"method": method, "res": res, "steps": steps, "tol": tol, "seed": seed, "hidden": hidden,
               "layers": layers, "w0": w0, "check_res": check_res}
    sdf, fit = fitting.cached_fit(mesh, options, progress=progress, name=name)
    folder = Path(out) / name
    folder.mkdir(parents=True, exist_ok=True)
    export_ply(mesh, folder / "mesh.ply")
    fitting.save_sdf(sdf, fit, folder / "sdf.pt")
    info = dict(name=name, check=dict(vars(report)), fit={k: _plain(v) for k, v in fit.items()}, repair=repair)
    if transform is not None:
        info["normalisation"] = dict(scale=float(transform.scale),
                                     translation=np.asarray(transform.translation).tolist())
    atomic_write(folder / "report.json", lambda f: f.write(json.dumps(info, indent=2, default=_plain)),
                 binary=False)
    return folder


def _fit_args(args) -> dict:
    return dict(method=args.method, res=args.res, steps=args.steps, seed=args.seed, hidden=args.hidden,
                layers=args.layers, check_res=args.check_res)


def _load(path, repair):
    """Load (cleaned) and, when asked, repair a mesh: ``(mesh, repair info or None)``."""
    mesh = shapes.load_mesh(path)
    if repair:
        mesh, info = mesh_io.repair_mesh(mesh, repair)
        print(f"repaired {path} ({repair}): Hausdorff {info['hausdorff']:.3g}, Chamfer {info['chamfer']:.3g} "
              f"from the original (bounding-box diagonal {info['bbox_diagonal']:.3g})")
        return mesh, info
    return mesh, None


def _plain(v):
    if isinstance(v, (np.generic,)):
        return v.item()
    if hasattr(v, "tolist"):
        return v.tolist()
    return v


def cmd_mesh(args):
    for n in (args.name, getattr(args, "pair_name", None)):
        if n is not None:
            safe_name(n, "--name / --pair-name (the prepared folder's name under --out)")
    repair = getattr(args, "repair", None)
    a, ra = _load(args.input, repair)
    if args.pair:
        b, rb = _load(args.pair, repair)
        shapes.check_pair(a, b)                     # genus mismatch: no flow can morph them (Sec. 10)
        a, b, ta, tb = shapes.normalise_pair(a, b, align_feet=args.align_feet)
        out = [prepare_one(a, args.name, args.out, transform=ta, repair=ra, **_fit_args(args)),
               prepare_one(b, args.pair_name or args.name + "_pair", args.out, transform=tb, repair=rb,
                           **_fit_args(args))]
    else:
        a, ta = shapes.normalise(a)
        out = [prepare_one(a, args.name, args.out, transform=ta, repair=ra, **_fit_args(args))]
    for p in out:
        print(f"prepared {p}")


#: App. D of the paper: its Faust1 .. Faust9 are these FAUST training registrations (tr_reg_0XX), in this
#: order, so "faust 1-3" in Table 3 is tr_reg_080 -> tr_reg_084, not the third file by number.
FAUST_PAPER_IDS = (80, 81, 84, 87, 85, 83, 88, 89, 86)


def faust_paper_name(i: int) -> str | None:
    """The paper's name of FAUST registration ``i`` (App. D), e.g. 84 -> "Faust3"; None if it has none."""
    return f"Faust{FAUST_PAPER_IDS.index(i) + 1}" if i in FAUST_PAPER_IDS else None


def cmd_faust(args):
    reg = Path(args.faust_dir) / "training" / "registrations"
    if not reg.is_dir():
        raise FileNotFoundError(f"expected the FAUST folder holding training/registrations/, "
                                f"got {args.faust_dir!r} (no {reg})")
    src_id, *dst_ids = args.ids
    src = shapes.load_mesh(reg / f"tr_reg_{src_id:03d}.ply")
    for i in dst_ids:
        dst = shapes.load_mesh(reg / f"tr_reg_{i:03d}.ply")
        if len(dst.vertices) != len(src.vertices):
            raise ValueError(f"tr_reg_{i:03d} has {len(dst.vertices)} vertices, tr_reg_{src_id:03d} has "
                             f"{len(src.vertices)}: registered FAUST meshes share their vertex order")
        shapes.check_pair(src, dst)
        a, b, ta, tb = shapes.normalise_pair(src, dst, align_feet=True)
        names = [faust_paper_name(j) for j in (src_id, i)]
        label = f" ({names[0]} -> {names[1]}, App. D)" if all(names) else ""
        for mesh, name, T in ((a, f"faust_{src_id:03d}_{i:03d}_src", ta), (b, f"faust_{src_id:03d}_{i:03d}_dst", tb)):
            print(f"prepared {prepare_one(mesh, name, args.out, transform=T, **_fit_args(args))}{label}")


def cmd_fetch(args):
    import pooch  # a well-kept downloader with hashing and caching

    safe_name(args.name, "--name (the prepared folder's name under --out)")
    path = pooch.retrieve(args.url, known_hash=(f"sha256:{args.sha256}" if args.sha256 else None),
                          path=args.cache, progressbar=True)
    if not args.sha256:
        digest = pooch.file_hash(path, alg="sha256")
        print(f"downloaded without a checked hash: {path} has sha256 {digest}; to pin it (and refuse a "
              f"changed file), run again with --sha256 {digest}", file=sys.stderr)
    args.input, args.pair = path, None
    cmd_mesh(args)


def build_parser() -> argparse.ArgumentParser:
    """The command line: the subcommands mesh, faust and fetch with their options."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p):
        p.add_argument("--out", default=str(DEFAULT_OUT), help="folder of prepared shapes")
        p.add_argument("--method", choices=fitting.SDF_METHODS, default="grid",
                       help="grid: exact SDF on a grid, tricubic (seconds; default); siren: the paper's SIREN")
        p.add_argument("--res", type=int, default=128, help="grid SDF nodes per axis")
        p.add_argument("--check-res", type=int, default=128,
                       help="marching-cubes resolution of the fit's topology check over [-1.2, 1.2]^3")
        p.add_argument("--steps", type=int, default=3000, help="SIREN fitting steps (early stop at tol)")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--hidden", type=int, default=128, help="SIREN width (paper: 128)")
        p.add_argument("--layers", type=int, default=6, help="SIREN hidden layers (paper: 6)")

    p = sub.add_parser("mesh", help="prepare one mesh (or a pair, normalised jointly)")
    p.add_argument("input")
    p.add_argument("--name", required=True)
    p.add_argument("--pair")
    p.add_argument("--pair-name")
    p.add_argument("--align-feet", action="store_true")
    p.add_argument("--repair", choices=mesh_io.REPAIRS,
                   help="repair an open mesh first (off by default; the distance moved is reported)")
    common(p)
    p.set_defaults(fn=cmd_mesh)

    p = sub.add_parser("faust", help="prepare MPI-FAUST registration pairs (App. D)")
    p.add_argument("faust_dir")
    p.add_argument("--ids", type=int, nargs="+", default=list(FAUST_PAPER_IDS),
                   help="first id is the source, the others targets (default: the paper's Faust1 -> Faust2..9 "
                        "of App. D, i.e. 80 -> 81 84 87 85 83 88 89 86)")
    common(p)
    p.set_defaults(fn=cmd_faust)

    p = sub.add_parser("fetch", help="download a mesh with pooch, then prepare it")
    p.add_argument("url")
    p.add_argument("--name", required=True)
    p.add_argument("--sha256")
    p.add_argument("--cache", default="data/downloads")
    p.add_argument("--align-feet", action="store_true")
    common(p)
    p.set_defaults(fn=cmd_fetch)
    return ap


def main(argv=None):
    args = build_parser().parse_args(argv)
    args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
