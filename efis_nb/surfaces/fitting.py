"""Implicits of real meshes: fitting g0, g1 to a mesh, checking the fit, and caching it (Sec. 6, 9).

Two methods, one report:

* ``"grid"`` (the ``ci`` and ``laptop`` presets): the exact signed distance (point-cloud-utils) sampled
  once on a res^3 grid and interpolated by a tricubic B-spline, :class:`efis_nb.surfaces.implicit.GridSDF`.
  Seconds on a CPU; smooth normals (C2). Not the paper's g: a CPU substitute (BENCHMARKS.md).
* ``"siren"`` (the ``paper`` preset): the paper's SIREN neural SDF (:func:`efis_nb.surfaces.siren.fit_siren_sdf`,
  6 x 128, w0 = 60, sign-supervised by the exact SDF over the training box).

Both are made valid in all of R^3 the same way: outside the training box [-1, 1]^3
(:data:`efis_nb.surfaces.boxes.TRAIN_BOUND`) g is at least the box's SDF, > 0, so no spurious zero level can lie there
and the flow cannot carry one into view (f0(x, t) = g0(phi((x, t), -t)) reads g0 wherever phi lands).
The SIREN is clipped by an intersection with that box: inside, where the mesh lies in [-0.9, 0.9]^3,
the SDF of the box is below the SIREN's (|g| <= distance to the box face), so nothing changes there.

:func:`fit_report` checks a fitted g against its mesh: surface error (mean |g| on surface samples),
normal error, sign accuracy against the exact SDF on uniform points of the reconstruction box, and the
topology of the zero set of g over the *whole* reconstruction box [-1.2, 1.2]^3, component by
component, against the mesh's, by the morph's own check (:func:`efis_nb.surfaces.topology.field_topology`: marching
cubes refined in a narrow band, thin pieces resampled finer and joined, never dropped); a mismatch is a
warning that says what to do.

:func:`fit_mesh_sdf` fits and reports; :func:`cached_fit` does it once per mesh and fit options, in a
cache folder outside any run (``EFIS_CACHE`` or the user cache folder, ``efis_nb/sdf``), so a rerun,
``--force`` or a changed training setting reuses the fitted g.

A file of :func:`save_sdf` (format v2) carries a SHA-256 ``checksum`` of its content (every tensor's dtype,
shape and bytes, the scalars and the report); a cache entry also carries the :func:`mesh_hash` of the mesh
and the fitting options it was made from. :func:`load_sdf` verifies the checksum (a mismatch is a
ValueError naming the file); :func:`cached_fit` never uses an entry that fails to load, fails its checksum
or was made from another mesh or other options: it refits, warns once (:class:`FitWarning`, naming the
file) and replaces the entry atomically.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import trimesh

from efis_nb.surfaces import boxes
from efis_nb.surfaces.implicit import Box, GridSDF, Implicit, Intersection, exact_sdf
from efis_nb.util.atomic import atomic_write

__all__ = ["REPORT_FORMAT", "SDF_DEFAULTS", "SDF_METHODS", "FitWarning", "cache_dir", "cached_fit", "fit_mesh_sdf",
           "fit_report", "load_sdf", "mesh_hash", "method_for_preset", "save_sdf"]

SDF_METHODS = ("grid", "siren")

#: Fitting options and their defaults. ``method`` "grid" or "siren" (None: by preset, see
#: :func:`method_for_preset`); ``res``: grid nodes per axis (grid); the SIREN's ``hidden``, ``layers``,
#: ``w0`` (the paper's 128, 6, 60), ``steps``, ``batch``, ``lr``, ``tol`` (early stop on the surface
#: error), ``sign_supervision``; ``seed``; ``check_res``, ``check_refine``, ``check_verify``: the zero-set
#: check over the reconstruction box (:func:`fit_report`: grid nodes per axis, narrow-band halvings, how
#: many times finer small extra pieces are resampled; they change the report, not g); ``repair``: None,
#: "fill_holes" or "watertight" (:func:`efis_nb.surfaces.mesh_io.repair_mesh`, opt-in).
SDF_DEFAULTS = {"method": None, "res": 128, "hidden": 128, "layers": 6, "w0": 60.0, "steps": 3000,
                "batch": 4096, "lr": 1e-4, "tol": 1e-3, "sign_supervision": True, "seed": 0, "check_res": 128,
                "check_refine": 1, "check_verify": 8, "repair": None}
_SIREN_KEYS = ("hidden", "layers", "w0", "steps", "batch", "lr", "tol", "sign_supervision", "seed")
#: Format of :func:`save_sdf`'s files. v2: with a content ``checksum`` (and, in the cache, ``mesh_hash`` and
#: ``options``); v1 files (no checksum) are still read by :func:`load_sdf`, never used from the cache.
_FORMAT = "efis_nb.fitted_sdf/v2"
_FORMATS = ("efis_nb.fitted_sdf/v1", _FORMAT)
#: Version of :func:`fit_report`'s dict. v2: the zero-set check is :func:`efis_nb.surfaces.topology.field_topology`
#: (narrow-band refinement, thin pieces joined), with ``check_refine``, ``check_verify`` and the
#: ``zero_set`` keys ``components_checked`` / ``genus_checked`` / ``pieces_joined``; v1 (no
#: ``report_format`` key) was plain marching cubes at ``check_res``.
REPORT_FORMAT = "efis_nb.fit_report/v2"


class FitWarning(UserWarning):
    """A fitted implicit does not have the mesh's topology over the reconstruction box, or misses tol; or a
    cache entry was bad (unreadable, checksum mismatch, another mesh or options) and was refitted."""


def method_for_preset(preset: str) -> str:
    """The fitting method of a training preset: the paper's SIREN for ``paper``, the grid SDF else."""
    return "siren" if preset == "paper" else "grid"


def _options(options: dict | None, preset: str | None = None) -> dict:
    opts = dict(SDF_DEFAULTS)
    unknown = sorted(set(options or {}) - set(SDF_DEFAULTS))
    if unknown:
        raise TypeError(f"unknown SDF fitting option(s) {unknown}; valid options: {list(SDF_DEFAULTS)}")
    opts.update(options or {})
    if opts["method"] is None:
        opts["method"] = method_for_preset(preset or "laptop")
    _check_check_options(opts["check_refine"], opts["check_verify"])
    if opts["method"] not in SDF_METHODS:
        raise ValueError(f"sdf method: expected one of {SDF_METHODS}, given {opts['method']!r}")
    from efis_nb.surfaces.mesh_io import REPAIRS
    if opts["repair"] not in (None, *REPAIRS):
        raise ValueError(f"sdf repair: expected none or one of {REPAIRS}, given {opts['repair']!r}")
    return opts


def _check_check_options(check_refine, check_verify) -> None:
    if isinstance(check_refine, bool) or not isinstance(check_refine, (int, np.integer)) or not 0 <= check_refine <= 3:
        raise ValueError(f"sdf check_refine: expected an int in 0..3, given {check_refine!r}")
    if isinstance(check_verify, bool) or not isinstance(check_verify, (int, np.integer)) or check_verify < 0:
        raise ValueError(f"sdf check_verify: expected an int >= 0, given {check_verify!r}")


def _clip(g: Implicit) -> Implicit:
    """max(g, SDF of the training box): the zero set of g inside the box, g > 0 outside it."""
    b = boxes.TRAIN_BOUND
    return Intersection(g, Box((b, b, b)))


def _check_inside(mesh: trimesh.Trimesh) -> None:
    lim = boxes.EXTENT + 1e-6
    far = float(np.abs(np.asarray(mesh.vertices)).max())
    if far > lim:
        raise ValueError(f"the mesh reaches |x|_max = {far:.4g}; expected a mesh normalised into "
                         f"[-{boxes.EXTENT}, {boxes.EXTENT}]^3 (efis_nb.surfaces.mesh_io.normalise), inside the training box")


def fit_mesh_sdf(mesh: trimesh.Trimesh, options: dict | None = None, *, preset: str | None = None,
                 progress: bool = True, name: str = "mesh", mesh_topology: dict | None = None):
    """Fit g to a normalised, watertight mesh (in [-0.9, 0.9]^3) and check it (:func:`fit_report`).

    Parameters
    ----------
    mesh : trimesh.Trimesh, normalised (:func:`efis_nb.surfaces.mesh_io.normalise`) and checked.
    options : dict of :data:`SDF_DEFAULTS` keys (``repair`` is the caller's business, ignored here).
    preset : the training preset that picks the method when ``options["method"]`` is None.
    progress : progress bars.  name : quoted in warnings.
    mesh_topology : the mesh's ``{"components", "genus"}`` when already checked (see :func:`fit_report`).

    Returns
    -------
    (g, report) : the implicit (valid in all of R^3, see the module docstring) and the dict of
    :func:`fit_report` plus ``method``, ``time_s`` (fitting), ``check_time_s`` (the report), ``steps`` (SIREN steps; 0 for the grid),
    ``res`` (grid), ``converged`` and ``tol``.
    """
    opts = _options(options, preset)
    _check_inside(mesh)
    t0 = time.perf_counter()
    if opts["method"] == "grid":
        g = GridSDF.from_mesh(mesh, res=int(opts["res"]), clip=boxes.TRAIN_BOUND, progress=progress)
        extra = {"steps": 0, "res": int(opts["res"])}
    else:
        from efis_nb.surfaces.siren import fit_siren_sdf
        siren, rep = fit_siren_sdf(mesh, normalise=False, progress=progress,
                                   **{k: opts[k] for k in _SIREN_KEYS})
        siren = siren.cpu().float().requires_grad_(False)
        g = _clip(siren)
        extra = {"steps": rep["steps"], "siren": {k: opts[k] for k in _SIREN_KEYS}}
    fit_time = time.perf_counter() - t0
    g = g.eval().requires_grad_(False)
    t1 = time.perf_counter()
    check = fit_report(g, mesh, check_res=int(opts["check_res"]), check_refine=opts["check_refine"],
                       check_verify=opts["check_verify"], seed=int(opts["seed"]), name=name, progress=progress,
                       mesh_topology=mesh_topology)
    report = {"method": opts["method"], "time_s": fit_time, "check_time_s": time.perf_counter() - t1, **extra,
              **check}
    report["tol"] = float(opts["tol"])
    report["converged"] = report["surface_error"] <= report["tol"]
    if not report["converged"]:
        warnings.warn(f"{name}: the fitted SDF's surface error {report['surface_error']:.3g} is above tol "
                      f"{report['tol']:.3g}; " + ("raise sdf.res" if opts["method"] == "grid"
                                                  else "raise sdf.steps, or use sdf.method: grid"),
                      FitWarning, stacklevel=2)
    return g, report


def fit_report(g: Implicit, mesh: trimesh.Trimesh, *, check_res: int = 128, check_refine: int = 1,
               check_verify: int = 8, n_surface: int = 20_000, n_volume: int = 100_000,
               bound: float = boxes.RECON_BOUND, seed: int = 0, name: str = "mesh", progress: bool = False,
               mesh_topology: dict | None = None) -> dict:
    """Check a fitted implicit g against its (normalised, watertight) mesh.

    The zero-set check is the morph's own (:func:`efis_nb.surfaces.topology.field_topology`, as metrics.json's
    topology over t with ``reconstruction.topology_refine``): g on a ``check_res``^3 grid over the whole
    box [-bound, bound]^3, refined ``check_refine`` times in a narrow band around the zero level
    (:func:`efis_nb.surfaces.meshing.refine_grid`: res (check_res - 1) 2^check_refine + 1 there), meshed by marching
    cubes, and every small extra closed piece sampled ``check_verify`` times finer, where it is *joined*
    (listed, not dropped) when it connects to the main body or the outside. Plain marching cubes at
    check_res (``check_refine=0, check_verify=0``, the v1 report) aliases parts thinner than a cell
    (0.019 at res 128 over [-1.2, 1.2]) into extra pieces or holes that g does not have.

    Parameters
    ----------
    g : the fitted implicit.  mesh : its normalised, watertight mesh.
    check_res : grid nodes per axis of the zero-set check (``sdf.check_res``).
    check_refine : narrow-band halvings of that grid (``sdf.check_refine``, 0..3; 1: res 128 -> 255).
    check_verify : how many times finer small extra pieces are resampled (``sdf.check_verify``; 0: none).
    n_surface, n_volume, seed : samples of the surface and volume errors.
    bound : half-width of the checked box (the reconstruction box).  name : quoted in the warning.
    mesh_topology : optional ``{"components": int, "genus": [..]}`` of the mesh, when the caller has
        already checked it (:func:`efis_nb.surfaces.mesh_io.check_mesh`; topology does not change under
        normalisation); else the mesh is checked here.

    Returns
    -------
    dict with
    ``surface_error`` mean |g| on ``n_surface`` surface samples (normalised units), ``surface_error_max``,
    ``normal_error`` mean 1 - cos(grad g, n) there; ``sign_accuracy`` the share of ``n_volume`` uniform
    points of [-bound, bound]^3 where sign g = sign of the exact SDF, ``sign_errors_far`` the number of
    wrong signs farther than 0.01 from the surface; ``zero_set`` the :func:`efis_nb.surfaces.topology.field_topology`
    of g over [-bound, bound]^3 (``components`` / ``genus`` those of the marching-cubes mesh, as in v1;
    ``components_checked`` / ``genus_checked`` after the joined pieces, ``pieces_joined``, ``res`` the
    resolution meshed, ``band``); ``check_res``, ``check_refine``, ``check_verify``, ``bound``;
    ``mesh_topology`` the mesh's components and genus; ``topology_ok`` whether the zero set has the mesh's
    components and genus (after the joins) and is closed; ``report_format`` ``"efis_nb.fit_report/v2"``.
    A disagreement warns (:class:`FitWarning`) with what to do.
    """
    from efis_nb.surfaces.meshing import evaluate_grid
    from efis_nb.surfaces.topology import field_topology

    _check_check_options(check_refine, check_verify)
    pts, fid = trimesh.sample.sample_surface(mesh, n_surface, seed=seed)
    x = torch.as_tensor(pts, dtype=torch.float64).requires_grad_(True)
    with torch.enable_grad():
        v = g(x)
        (grad,) = torch.autograd.grad(v.sum(), x)
    normals = torch.as_tensor(mesh.face_normals[fid])
    rng = np.random.default_rng(seed)
    q = rng.uniform(-bound, bound, size=(n_volume, 3))
    with torch.no_grad():
        gq = g(torch.as_tensor(q)).numpy()
    dq = exact_sdf(mesh, q)
    agree = np.sign(gq) == np.sign(dq)
    with torch.no_grad():
        grid = evaluate_grid(g, int(check_res), bound, dtype=torch.float32, device="cpu",
                             progress=None if progress else False)
        zs = field_topology(g, grid, bound=bound, refine=int(check_refine), verify=int(check_verify))
    if mesh_topology is None:
        from efis_nb.surfaces.mesh_io import check_mesh
        rep = check_mesh(mesh, name=name)
        mesh_topology = {"components": rep.n_components, "genus": rep.component_genus}
    want = {"components": int(mesh_topology["components"]), "genus": sorted(int(k) for k in mesh_topology["genus"])}
    got = {"components": zs["components_checked"], "genus": sorted(zs["genus_checked"])}
    ok = zs["closed"] and got == want
    out = {"surface_error": float(v.detach().abs().mean()), "surface_error_max": float(v.detach().abs().max()),
           "normal_error": float((1 - torch.cosine_similarity(grad, normals, dim=1)).mean()),
           "sign_accuracy": float(agree.mean()), "sign_errors_far": int((~agree & (np.abs(dq) > 0.01)).sum()),
           "check_res": int(check_res), "check_refine": int(check_refine), "check_verify": int(check_verify),
           "bound": float(bound), "zero_set": zs, "mesh_topology": want, "topology_ok": bool(ok),
           "report_format": REPORT_FORMAT}
    if not ok:
        joined = len(zs["pieces_joined"])
        warnings.warn(f"{name}: the zero set of the fitted SDF over [-{bound}, {bound}]^3 has {got['components']} "
                      f"component(s) of genus {zs['genus_checked']}{'' if zs['closed'] else ' and is open'} "
                      f"(res {zs['res']}{f', {joined} thin piece(s) joined' if joined else ''}); the mesh has "
                      f"{want['components']} of genus {want['genus']}. A flow keeps the topology of g0, so the morph "
                      f"would too: fit on a finer grid (sdf.res), or check that parts of the mesh thinner than a "
                      f"grid cell of the check ({2 * bound / (zs['res'] - 1):.3g}) are meant to be there "
                      f"(sdf.check_refine refines the check near the surface)", FitWarning, stacklevel=3)
    return out


# ------------------------------------------------------------------------------------------ files and cache
def _checksum(payload: dict) -> str:
    """SHA-256 of a save_sdf payload without its ``checksum``: every tensor by name, dtype, shape and bytes
    (the SIREN's state_dict entry by entry), every other value as sorted JSON."""
    h = hashlib.sha256()

    def feed(key: str, value) -> None:
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"{key}:{t.dtype}:{tuple(t.shape)}:".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(value, dict):
            for k in sorted(value):
                feed(f"{key}/{k}", value[k])
        else:
            h.update(f"{key}={json.dumps(value, sort_keys=True)};".encode())

    for k in sorted(payload):
        if k != "checksum":
            feed(k, payload[k])
    return h.hexdigest()


def save_sdf(g: Implicit, report: dict, path, *, mesh_hash: str | None = None, options: dict | None = None) -> Path:
    """Write a fitted implicit (GridSDF or clipped SIREN) and its report to one file, atomically.

    The file holds a SHA-256 ``checksum`` of its content (verified by :func:`load_sdf`) and, when given,
    the :func:`mesh_hash` of the mesh and the fitting ``options`` it was made from (the cache's entries:
    :func:`cached_fit` checks them).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(g, GridSDF):
        body = {"kind": "grid", "values": g.values.cpu(), "bound": g.bound, "clip": g.clip}
    elif isinstance(g, Intersection) and type(g.parts[0]).__name__ == "SirenSDF":
        s = g.parts[0]
        body = {"kind": "siren", "dim": s.dim, "hidden": s.hidden, "layers": s.layers, "w0": s.w0,
                "centre": s.norm_centre.tolist(), "scale": float(s.norm_scale),
                "state_dict": {k: v.detach().cpu() for k, v in s.state_dict().items()}}
    else:
        raise TypeError(f"save_sdf: expected a GridSDF or a clipped SirenSDF from fit_mesh_sdf, given "
                        f"{type(g).__name__}")
    payload = {"format": _FORMAT, "report": json.dumps(report), "mesh_hash": mesh_hash,
               "options": None if options is None else json.dumps(_fit_options(options), sort_keys=True), **body}
    payload["checksum"] = _checksum(payload)
    return atomic_write(path, lambda f: torch.save(payload, f))


def _read_sdf_file(path: Path) -> dict:
    """The checked payload of a save_sdf file (format, checksum of v2 files); ValueError naming the file."""
    if not path.is_file():
        raise FileNotFoundError(f"load_sdf: no fitted SDF at {path}")
    try:
        p = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"load_sdf: {path} is not a fitted SDF file ({type(err).__name__}: "
                         f"{' '.join(str(err).split())[:200]})") from err
    if not isinstance(p, dict) or p.get("format") not in _FORMATS:
        raise ValueError(f"load_sdf: {path} is not a fitted SDF file: expected format {_FORMAT!r}, given "
                         f"{p.get('format') if isinstance(p, dict) else type(p).__name__!r}")
    if p["format"] == _FORMAT:
        given = p.get("checksum")
        try:
            actual = _checksum(p)
        except (TypeError, ValueError, RuntimeError):   # values a save_sdf file never holds
            actual = None
        if not isinstance(given, str) or given != actual:
            raise ValueError(f"load_sdf: {path} is damaged: its content does not match its checksum "
                             "(delete it, or refit)")
    if p.get("kind") not in ("grid", "siren"):
        raise ValueError(f"load_sdf: {path}: expected kind 'grid' or 'siren', given {p.get('kind')!r}")
    return p


def load_sdf(path):
    """Read a file of :func:`save_sdf`: ``(g, report)`` on the CPU.

    Raises FileNotFoundError when there is no file, ValueError when it is not a fitted SDF file, cannot be
    read (e.g. truncated) or its content does not match its checksum (v2 files).
    """
    path = Path(path)
    p = _read_sdf_file(path)
    return _build(p, path)


def _build(p: dict, path: Path):
    try:
        if p["kind"] == "grid":
            g = GridSDF(p["values"].double().numpy(), p["bound"], p["clip"])
        else:
            from efis_nb.surfaces.siren import SirenSDF, _checked_state
            state = _checked_state(p, path)      # sizes checked against the weights before allocating
            s = SirenSDF(p["dim"], p["hidden"], p["layers"], p["w0"], centre=p["centre"], scale=p["scale"])
            s = s.to(dtype=state["linears.0.weight"].dtype)
            s.load_state_dict(state)
            g = _clip(s)
        report = json.loads(p["report"])
    except (KeyError, TypeError, AttributeError, RuntimeError) as err:
        raise ValueError(f"load_sdf: {path} is not a valid fitted SDF file ({type(err).__name__}: "
                         f"{' '.join(str(err).split())[:200]})") from err
    return g.eval().requires_grad_(False), report


def cache_dir() -> Path:
    """Folder of fitted SDFs: ``$EFIS_CACHE/sdf``, else the user cache folder's ``efis_nb/sdf``."""
    root = os.environ.get("EFIS_CACHE")
    if root:
        return Path(root).expanduser() / "sdf"
    import pooch
    return Path(pooch.os_cache("efis_nb")) / "sdf"


def mesh_hash(mesh: trimesh.Trimesh) -> str:
    """SHA-256 of a mesh's vertices (float64) and faces (int64)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.asarray(mesh.vertices, dtype=np.float64)).tobytes())
    h.update(np.ascontiguousarray(np.asarray(mesh.faces, dtype=np.int64)).tobytes())
    return h.hexdigest()


def _fit_options(options: dict) -> dict:
    """The options that make g and its report (``repair`` is applied before, to the mesh)."""
    return {k: v for k, v in options.items() if k != "repair"}


def cache_key(mesh: trimesh.Trimesh, options: dict) -> str:
    """SHA-256 of the (normalised) mesh's :func:`mesh_hash`, of the fitting options and of the file format."""
    h = hashlib.sha256()
    h.update(mesh_hash(mesh).encode())
    h.update(json.dumps({"format": _FORMAT, **_fit_options(options)}, sort_keys=True).encode())
    return h.hexdigest()


def _load_entry(path: Path, want_mesh: str, want_options: str):
    """``(g, report)`` of a verified cache entry, else ValueError saying what is wrong with it."""
    p = _read_sdf_file(path)
    if p["format"] != _FORMAT:
        raise ValueError(f"{path}: expected a cache entry of format {_FORMAT!r} (with a checksum), "
                         f"given {p['format']!r}")
    if p.get("mesh_hash") != want_mesh:
        raise ValueError(f"{path}: made from another mesh (mesh hash {str(p.get('mesh_hash'))[:12]}..., "
                         f"expected {want_mesh[:12]}...)")
    if p.get("options") != want_options:
        raise ValueError(f"{path}: made with other fitting options ({p.get('options')}, expected {want_options})")
    return _build(p, path)


def cached_fit(mesh: trimesh.Trimesh, options: dict | None = None, *, preset: str | None = None,
               progress: bool = True, name: str = "mesh", cache: bool = True, mesh_topology: dict | None = None):
    """:func:`fit_mesh_sdf` once per mesh and options: ``(g, report)``, ``report["cache"]`` the file.

    The file is ``cache_dir() / (cache_key + ".pt")``; ``report["cached"]`` says whether it was reused.
    An entry is used only when it loads, its checksum matches its content and its mesh hash and options
    are this mesh's and these options; otherwise (truncated, altered, an older format, a key collision)
    g is refitted, a one-line :class:`FitWarning` names the file and why, and the entry is replaced
    atomically. A bad entry is never used.
    """
    opts = _options(options, preset)
    path = cache_dir() / f"{cache_key(mesh, opts)}.pt"
    want_mesh, want_options = mesh_hash(mesh), json.dumps(_fit_options(opts), sort_keys=True)

    def cached():
        if not (path.exists() or path.is_symlink()):
            return None
        try:
            g, report = _load_entry(path, want_mesh, want_options)
        except (OSError, ValueError) as err:
            why = " ".join(str(err).split()).removeprefix("load_sdf: ")
            warnings.warn(f"{name}: the fit cache entry {path} is bad and is not used; refitting and replacing "
                          f"it ({why[:300]})", FitWarning, stacklevel=3)
            return None
        report.update(cached=True, cache=str(path))
        return g, report

    if not cache:
        g, report = fit_mesh_sdf(mesh, opts, progress=progress, name=name, mesh_topology=mesh_topology)
        report.update(cached=False, cache=None)
        return g, report
    def stamp():
        try:
            st = path.stat()
        except OSError:
            return None
        return st.st_ino, st.st_size, st.st_mtime_ns

    seen = stamp()
    hit = cached()
    if hit is not None:
        return hit
    # one fit per entry: processes that miss the same entry at once take turns, and the later ones use the
    # entry the first one wrote (a fit of a big mesh is minutes; two at once would both fit)
    with _fit_lock(path, name):
        hit = cached() if stamp() not in (None, seen) else None     # written meanwhile: checked afresh
        if hit is not None:
            return hit
        g, report = fit_mesh_sdf(mesh, opts, progress=progress, name=name, mesh_topology=mesh_topology)
        if path.is_symlink() or path.is_dir():
            raise ValueError(f"{path}: expected a fit cache file, found a "
                             f"{'symbolic link' if path.is_symlink() else 'folder'}; remove it")
        save_sdf(g, report, path, mesh_hash=want_mesh, options=opts)
    report.update(cached=False, cache=str(path))
    return g, report


@contextlib.contextmanager
def _fit_lock(path: Path, name: str):
    """An exclusive ``fcntl.flock`` on ``.<entry>.lock`` next to a cache entry while it is fitted and written
    (no lock where fcntl is missing: concurrent fits then both write whole entries atomically)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.parent / f".{path.name}.lock", os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"{name}: another process is fitting this mesh's SDF ({path.name}); waiting for it",
                  file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)          # closing releases the lock
