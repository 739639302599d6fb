"""What runs write: meshes of fields at times, filmstrips, JSON, and the distances and topology of frames.

Shared by morph and edit runs (:mod:`efis_nb.runs.jobs`); the frames, distances and topology they report
are :mod:`efis_nb.morphing.verdict`'s.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from efis_nb.runs.folder import RunFolderError
from efis_nb.util.atomic import atomic_write
from efis_nb.viz import stills3d


def _run_shape(spec, sdf: dict, sdf_file: Path):
    """The Shape a run trained on: built-in and prepared shapes as they are; a mesh file's mesh (cleaned,
    repaired as the config says, normalised) with the run's own fitted g from ``sdf_file`` (never refitted,
    whatever the fit cache holds)."""
    from efis_nb.surfaces import fitting, mesh_io, shapes
    from efis_nb.surfaces.spec import _source_mesh, load_shape, shape_identity
    ident = shape_identity(spec)
    if "path" not in ident:
        return load_shape(spec, sdf=sdf)
    if not sdf_file.is_file():
        raise RunFolderError(f"{sdf_file} is missing: the run's fitted SDF of {ident['path']} (written when it "
                             "trained); without it the meshes would not be of the implicit the flow was trained "
                             "on. Train the run again (--force)")
    g, fit = fitting.load_sdf(sdf_file)
    mesh, report, _ = _source_mesh(ident, dict(sdf or {}))
    normalised, _ = mesh_io.normalise(mesh)
    path = Path(ident["path"])
    return shapes.Shape(name=path.stem, dim=3, implicit=g, mesh=normalised, genus=report.genus,
                        description=f"mesh file {path} ({fit['method']} SDF of the run)", fit_report=fit)


#: Panels per row of a run's 3D filmstrip (11 frames: two rows).
FILMSTRIP_COLUMNS = 6


def _write_filmstrip(frames, rec, dim, flow, g0, g1, path: Path, shapes=None) -> None:
    """One PNG of the first reconstruction mode at the reconstruction times (3D: the meshes made, large,
    :data:`FILMSTRIP_COLUMNS` to a row, seen along the principal axes of source and target together
    (:func:`efis_nb.viz.stills3d.principal_view`) and framed tightly around them)."""
    from efis_nb.morphing import fields
    from efis_nb.viz import view2d
    mode = rec.modes[0]
    if dim == 3:
        meshes = [frames[mode][t] for t in rec.times]
        ref = [s.mesh for s in shapes if s is not None and s.mesh is not None] if shapes else []
        R = stills3d.principal_view(*(ref or meshes)) if any(len(m.vertices) for m in ref or meshes) else None
        fig = stills3d.show_meshes(meshes, [f"{mode}, t = {t:.2f}" for t in rec.times], bound=rec.bound,
                                   size=3.2, ncols=FILMSTRIP_COLUMNS, rotation=R, centre=True,
                                   view=(12.0, -78.0) if R is not None else (20.0, -60.0))
    else:
        fig = view2d.filmstrip(fields.MorphField(flow, g0, g1, mode), rec.times, res=rec.res, bound=rec.bound)
    _save_figure(fig, path)


def _save_figure(fig, path: Path) -> None:
    import matplotlib.pyplot as plt
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=80))
    plt.close(fig)


def _write_frame(frame, path: Path, dim: int) -> None:
    from efis_nb.surfaces import meshing
    if dim == 3:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # an empty frame is reported in metrics.json
            meshing.export_ply(frame, path)
    else:
        _export_curves_ply(frame, path)


def _export_curves_ply(curves, path: Path) -> None:
    """2D contours as an ASCII PLY of vertices (z = 0) and edges, written atomically."""
    verts, edges, base = [], [], 0
    for c in curves:
        c = np.asarray(c, dtype=float)
        closed = len(c) > 2 and np.allclose(c[0], c[-1])
        pts = c[:-1] if closed else c
        m = len(pts)
        verts.append(pts)
        idx = np.arange(m) + base
        nxt = np.roll(idx, -1) if closed else idx[1:]
        edges.append(np.stack([idx[:len(nxt)], nxt], 1))
        base += m
    V = np.concatenate(verts) if verts else np.zeros((0, 2))
    E = np.concatenate(edges) if edges else np.zeros((0, 2), dtype=int)
    lines = ["ply", "format ascii 1.0", "comment efis_nb 2D contours (z = 0)", f"element vertex {len(V)}",
             "property float x", "property float y", "property float z", f"element edge {len(E)}",
             "property int vertex1", "property int vertex2", "end_header"]
    lines += [f"{x:.7g} {y:.7g} 0" for x, y in V] + [f"{a} {b}" for a, b in E]
    _atomic_write(path, "\n".join(lines) + "\n")


def _atomic_write(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text), binary=False)


def _write_json(data: dict, path: Path) -> None:
    _atomic_write(path, json.dumps(data, indent=2, allow_nan=True) + "\n")


# ---------------------------------------------------------------------------------------------------- reports
def _check_mesh_shape(spec, sdf: dict) -> None:
    """Load and check the mesh of a mesh-file or prepared shape (ValueError / OSError when unusable)."""
    from efis_nb.surfaces.spec import _check_sdf_options, _source_mesh, shape_identity
    ident = shape_identity(spec)
    if "path" in ident or "prepared" in ident:
        _check_sdf_options(dict(sdf))
        _source_mesh(ident, dict(sdf))
