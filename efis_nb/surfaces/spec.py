"""A shape from its spec: a built-in name, a mesh file, or ``prepared:NAME``, checked and fitted.

:func:`load_shape` turns a spec into a :class:`efis_nb.surfaces.shapes.Shape` whose implicit g is ready for
a flow: built-in shapes come from the registry, mesh files are read once and checked
(:func:`efis_nb.surfaces.mesh_io.load_checked`), normalised and given a fitted SDF through the cache
(:func:`efis_nb.surfaces.fitting.cached_fit`), prepared folders (``data_scripts/prepare.py``) reuse the SDF
fitted there. :func:`check_shapes` checks a pair before any fitting (a flow cannot change topology,
Sec. 10); :func:`shape_identity` and :func:`file_sha256` say what a run was made from.
"""
from __future__ import annotations

import copy
import hashlib
import os
import warnings
from pathlib import Path

import torch
from torch import nn

from efis_nb.util.device import progress_disabled

__all__ = ['check_shapes', 'TopologyWarning', 'load_shape', 'not_a_mesh_file', 'shape_identity']


def _implicit_on(g: nn.Module, device: torch.device) -> nn.Module:
    """``g`` itself if all its tensors are on ``device``, else a copy moved there (built-in shapes
    share their implicits, which must not be moved under other users' feet)."""
    tensors = list(g.parameters()) + list(g.buffers())
    if all(t.device == device for t in tensors):
        return g
    return copy.deepcopy(g).to(device)


PREPARED_PREFIX = "prepared:"
#: Where ``prepared:NAME`` looks for the folders of ``data_scripts/prepare.py`` (relative to the
#: working directory; an absolute or relative folder path works too).
PREPARED_ROOT = "data/prepared"


def _prepared_folder(text: str) -> Path | None:
    """The folder of a prepared shape named ``prepared:NAME`` or given as a folder path, else None."""
    if text.startswith(PREPARED_PREFIX):
        name = text[len(PREPARED_PREFIX):]
        folder = Path(name).expanduser() if os.sep in name or "/" in name else Path(PREPARED_ROOT) / name
        if not (folder / "mesh.ply").is_file():
            raise FileNotFoundError(
                f"no prepared shape {name!r} at {folder} (no mesh.ply); make it with "
                f"`python data_scripts/prepare.py mesh YOUR_MESH.ply --name {Path(name).name}`")
        return folder.resolve()
    path = Path(text).expanduser()
    if path.is_dir() and (path / "mesh.ply").is_file():
        return path.resolve()
    return None


def not_a_mesh_file(path: Path, where: str | None = None) -> OSError:
    """The error for a mesh path that is not a regular file, saying what it is: missing
    (FileNotFoundError), a folder (IsADirectoryError) or a fifo, socket or device (OSError)."""
    head = f"{where}: " if where else ""
    if path.is_dir():
        return IsADirectoryError(f"{head}{path} is a folder; expected a mesh file (or a prepared folder "
                                 "holding mesh.ply, data_scripts/prepare.py)")
    if path.exists():
        return OSError(f"{head}{path} is not a regular file (a fifo, socket or device); expected a mesh file")
    return FileNotFoundError(f"{head}mesh file not found: {path}")


def shape_identity(spec) -> dict:
    """A JSON-like identity of a shape for checkpoints and run folders.

    ``{"name": ...}`` for a built-in shape, ``{"path": absolute, "sha256": hex}`` for a mesh file,
    ``{"prepared": folder, "sha256": hex of its mesh.ply}`` for a shape prepared by
    ``data_scripts/prepare.py`` (``"prepared:NAME"`` or the folder's path), ``{"object": name}`` for a
    Shape object built in memory (which a checkpoint cannot rebuild).
    """
    from efis_nb.surfaces import shapes
    if isinstance(spec, (str, os.PathLike)):
        text = os.fspath(spec)
        if text in shapes.names():
            return {"name": text}
        folder = _prepared_folder(text)
        if folder is not None:
            return {"prepared": str(folder), "sha256": file_sha256(folder / "mesh.ply")}
        path = Path(text).expanduser()
        if path.is_file():
            return {"path": str(path.resolve()), "sha256": file_sha256(path)}
        if path.suffix or os.sep in text:
            raise not_a_mesh_file(path)
        raise ValueError(f"unknown shape {text!r}: not a built-in shape ({shapes.names()}), "
                         "not prepared:NAME and not a mesh file path")
    if not (hasattr(spec, "implicit") and hasattr(spec, "dim")):
        raise TypeError(f"a shape must be a built-in name, a mesh file path or a Shape, got {type(spec).__name__}")
    return {"object": str(getattr(spec, "name", type(spec).__name__))}


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


#: Options of the SDF fitting of mesh files (:data:`efis_nb.surfaces.fitting.SDF_DEFAULTS`) a run may set.
SDF_OPTIONS = ("method", "res", "hidden", "layers", "w0", "steps", "batch", "lr", "tol", "seed",
               "sign_supervision", "check_res", "check_refine", "check_verify", "repair")


def _source_mesh(ident: dict, options: dict):
    """The checked mesh of a mesh-file or prepared identity, cleaned (and repaired when asked):
    ``(mesh, MeshReport, repair info or None)``. Raises ValueError with what to do when unusable.
    Read and checked once per process and file version (:func:`efis_nb.surfaces.mesh_io.load_checked`): the pair
    check, the fit and the meshing of one command share it."""
    from efis_nb.surfaces import mesh_io
    if "prepared" in ident:
        return mesh_io.load_checked(Path(ident["prepared"]) / "mesh.ply")
    return mesh_io.load_checked(Path(ident["path"]), options.get("repair") or None)


def check_shapes(source, target, *, sdf: dict | None = None, topology: str = "refuse"):
    """Refuse a pair no flow can morph, before any fitting: :func:`efis_nb.surfaces.shapes.check_pair` on the
    (cleaned, repaired when asked) meshes of mesh files, prepared shapes and built-in shapes.

    ``topology``: ``"refuse"`` raises :class:`efis_nb.surfaces.shapes.TopologyMismatch` (a ValueError) for
    different genus or components; ``"warn"`` warns instead (:class:`TopologyWarning`), for teaching
    what a flow cannot do; ``"auto"`` refuses when a mesh file or prepared shape is involved (a fit
    would follow) and warns for built-in and in-memory shapes. Raises ValueError for a mesh that is
    unusable (open, pinched), FileNotFoundError for a missing file. Returns the two reports of
    ``check_pair`` (None after a warning).
    """
    from efis_nb.surfaces import shapes
    if topology not in ("refuse", "warn", "auto"):
        raise ValueError(f"topology: expected 'refuse', 'warn' or 'auto', given {topology!r}")
    items, meshes = [], False
    for spec in (source, target):
        ident = shape_identity(spec)
        if "object" in ident:
            items.append(spec)
        elif "name" in ident:
            items.append(shapes.get(ident["name"]))
        else:
            opts = {**(sdf or {})}
            _check_sdf_options(opts)
            _, report, _ = _source_mesh(ident, opts)
            items.append(report)               # checked once when loaded: check_pair takes the report
            meshes = True
    dims = [getattr(s, "dim", 3) for s in items]
    if dims[0] != dims[1]:
        return None   # load_shape's callers report the dimension mismatch
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # check_mesh's warnings were or will be shown when loading
            return shapes.check_pair(*items)
    except shapes.TopologyMismatch as e:
        if topology == "refuse" or (topology == "auto" and meshes):
            raise
        warnings.warn(f"{e}; training anyway (topology={topology!r}): expect the morph to fail",
                      TopologyWarning, stacklevel=3)
        return None


class TopologyWarning(UserWarning):
    """Source and target differ in topology, and training was asked to go on (to show it fails)."""


def _check_sdf_options(options: dict) -> None:
    unknown = sorted(set(options) - set(SDF_OPTIONS))
    if unknown:
        raise TypeError(f"unknown SDF fitting option(s) {unknown}; valid options: {list(SDF_OPTIONS)}")


def load_shape(spec, *, sdf: dict | None = None, preset: str | None = None, sdf_cache=None,
               cache: bool = True):
    """A :class:`efis_nb.surfaces.shapes.Shape` from a built-in name, a mesh file, a prepared shape or a Shape.

    A mesh file (PLY, OBJ, OFF, STL) is cleaned (:func:`efis_nb.surfaces.mesh_io.clean_mesh`), repaired if
    ``sdf["repair"]`` asks, checked (watertight, manifold), normalised into [-0.9, 0.9]^3 and given its
    g by :func:`efis_nb.surfaces.fitting.cached_fit`: the grid SDF for the ``ci``/``laptop`` presets, the paper's
    SIREN for ``paper`` (``sdf["method"]`` overrides), fitted once per mesh and options in the cache
    folder (:func:`efis_nb.surfaces.fitting.cache_dir`). A prepared shape (``"prepared:NAME"`` or its folder)
    reuses the SDF that ``data_scripts/prepare.py`` fitted. The Shape's ``fit_report`` is the fit report
    (with ``cleaning`` and ``repair`` for mesh files).

    Parameters
    ----------
    sdf : dict of :data:`SDF_OPTIONS`.  preset : training preset, picks the fitting method.
    sdf_cache : path, optional; a copy of the fitted SDF file is written there (a run folder's record).
    cache : reuse / fill the cache folder (default True).
    """
    from efis_nb.surfaces import fitting, mesh_io, shapes
    ident = shape_identity(spec)
    if "object" in ident:
        return spec
    if "name" in ident:
        return shapes.get(ident["name"])
    if "prepared" in ident:
        return shapes.load_prepared(ident["prepared"])
    options = dict(sdf or {})
    _check_sdf_options(options)
    path = Path(ident["path"])
    mesh, report, repair = _source_mesh(ident, options)
    normalised, _ = mesh_io.normalise(mesh)
    g, fit = fitting.cached_fit(normalised, options, preset=preset, progress=not progress_disabled(),
                                name=str(path), mesh_topology={"components": report.n_components,
                                                               "genus": report.component_genus})
    fit.update(cleaning=report.cleaning, repair=repair, mesh=report.summary())
    if sdf_cache is not None:
        fitting.save_sdf(g, fit, sdf_cache)
    return shapes.Shape(name=path.stem, dim=3, implicit=g, mesh=normalised, genus=report.genus,
                        description=f"mesh file {path} ({fit['method']} SDF)", fit_report=fit)
