"""Did a morph come out right? The verdict of a trained morph, in one line and in ``metrics.json``.

A morph with two unrelated shapes can end far from its target, or squeeze parts of the source into sheets
thinner than any grid, while its loss curve looks fine. :func:`judge` turns what a run measures into a
verdict that says so:

1. **End distances.** The forward field f0 at t = 1 against the target S1 and the backward field f1 at t = 0
   against the source S0 (Chamfer: mean squared nearest distance both ways summed, Hausdorff: the larger
   one-sided maximum; :mod:`efis_nb.surfaces.distances`). Each is compared with a limit tied to the shape's
   size L (the diagonal of its bounding box) and to the *floor*: the distance of the shape's own implicit
   (g1, resp. g0), meshed on the same grid, to its mesh, which is what a perfect flow would reach (the
   fit's error and the grid's: sharp edges and thin parts of a mesh are rounded at res 96):

       Chamfer limit   = max(c^2, floor_chamfer + FLOOR_SHARE c^2),     c = CHAMFER_REL * L
       Hausdorff limit = max(h, floor_hausdorff + FLOOR_SHARE h),       h = HAUSDORFF_REL * L

   With L = 2.5 (a shape normalised into [-0.9, 0.9]^3) c^2 = 1e-3 and h = 0.05: a morph may add half of
   that on top of a floor it cannot go below.
2. **Topology of every frame.** A flow is a diffeomorphism: f0 at every time has the source's topology
   (Sec. 10). A frame whose checked topology (:func:`efis_nb.surfaces.topology.field_topology`: components
   and genus after joining pieces thinner than a cell) differs was squeezed thinner than the check's grid,
   i.e. the flow is far from a good morph there. The blend (meanw) may change topology and is not judged.

Where a check fails, :attr:`Verdict.message` names it and :attr:`Verdict.advice` says what to try.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

__all__ = ['CHAMFER_REL', 'FLOOR_SHARE', 'FRAME_MAX_SEPARATE', 'FRAME_VERIFY', 'HAUSDORFF_REL', 'STRICT_EXIT',
           'Verdict', 'assess', 'distances_to', 'expected_topology', 'floors', 'frame_topology', 'judge', 'mesh_frames',
           'mesh_topology', 'seed_points']

#: Chamfer limit (squared distance) is (CHAMFER_REL * L)^2: 1e-3 for L = 2.5.
CHAMFER_REL = 0.01265
#: Hausdorff limit is HAUSDORFF_REL * L: 0.05 for L = 2.5.
HAUSDORFF_REL = 0.02
#: A limit is never below the floor (the shape's own implicit meshed on the same grid) plus this share of
#: the size tolerance.
FLOOR_SHARE = 0.5
#: The frames' topology check (:func:`efis_nb.surfaces.topology.field_topology`): an extra small piece is
#: resampled this many times finer around it (a quarter of a cell: parts down to about a third of a cell
#: thick join; cheburashka's ears are three quarters of a res-96 cell), and a frame's check stops once this
#: many pieces stayed separate (its topology is wrong whatever the others do). Both bound the check's cost,
#: which is the flow at the resampled points: 8 times finer and every piece cost 15-20 s for one crumpled
#: frame at res 96 on this CPU, against 2-3 s (BENCHMARKS.md, "A user's own pair of meshes").
FRAME_VERIFY = 4
FRAME_MAX_SEPARATE = 2
#: Exit status of ``python -m efis_nb morph --strict`` (and ``reconstruct --strict``) when the verdict fails.
STRICT_EXIT = 3


@dataclass
class Verdict:
    """What :func:`judge` returns.

    Attributes
    ----------
    passed : bool           every check passed
    checks : list of dict   one per check: ``name``, ``value``, ``limit`` (distances) or ``expected``
                            (topology), ``passed``, ``what`` (a phrase naming what was measured)
    message : str           one plain line: "verdict: passed ..." or "verdict: FAILED: <what failed>"
    advice : list of str    what to try, for a failed verdict (empty when passed)
    details : dict          what it was judged on, when :func:`assess` made it (frames, distances, floors)
    """

    passed: bool
    checks: list = field(default_factory=list)
    message: str = ""
    advice: list = field(default_factory=list)
    details: dict = field(default_factory=dict, repr=False)

    def __str__(self) -> str:
        return self.message if self.passed or not self.advice else f"{self.message}; try: {'; '.join(self.advice)}"

    def __bool__(self) -> bool:
        return self.passed

    def to_dict(self) -> dict:
        return {"passed": self.passed, "message": self.message, "advice": list(self.advice),
                "checks": [dict(c) for c in self.checks],
                "definition": f"efis_nb.morphing.verdict.judge: end Chamfer <= max(c^2, floor + {FLOOR_SHARE:g} c^2), "
                              f"c = {CHAMFER_REL:g} L; Hausdorff <= max(h, floor + {FLOOR_SHARE:g} h), "
                              f"h = {HAUSDORFF_REL:g} L; L the shape's bounding-box diagonal, floor the distance of "
                              "the shape's own implicit meshed on the same grid; the checked topology of every "
                              "forward frame equals the source's"}

    def _repr_html_(self) -> str:
        import html
        colour = "#1a7f37" if self.passed else "#b42318"
        rows = "".join(
            f"<tr><td>{html.escape(c['what'])}</td><td>{_fmt(c.get('value'))}</td>"
            f"<td>{_fmt(c['limit']) if 'limit' in c else html.escape(str(c.get('expected')))}</td>"
            f"<td style='color:{'#1a7f37' if c['passed'] else '#b42318'}'>{'yes' if c['passed'] else 'NO'}</td></tr>"
            for c in self.checks)
        tips = "".join(f"<li>{html.escape(a)}</li>" for a in self.advice)
        return (f"<div><b style='color:{colour}'>{html.escape(self.message)}</b>"
                f"<table><tr><th>check</th><th>measured</th><th>limit / expected</th><th>passed</th></tr>{rows}"
                f"</table>{f'<p>Try:</p><ul>{tips}</ul>' if tips else ''}</div>")


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.3g}"
    return str(v)


def _num(v) -> float:
    """A floor's value, 0 where it is missing or NaN (an empty mesh of the implicit itself)."""
    return 0.0 if v is None or not math.isfinite(float(v)) else float(v)


def expected_topology(shape) -> dict:
    """The topology every forward frame must have: the source's (3D: components and the sorted genus of each,
    from its mesh; 2D: solid regions and holes)."""
    if shape.dim == 2:
        return {"solids": 1, "holes": int(shape.genus)}
    if shape.mesh is not None and len(shape.mesh.faces):
        from efis_nb.surfaces.topology import surface_topology
        topo = surface_topology(shape.mesh)
        if topo["closed"]:
            return {"components": int(topo["components"]), "genus": sorted(int(g) for g in topo["genus"])}
    return {"components": 1, "genus": [int(shape.genus)]}


def frame_topology(record: dict) -> dict:
    """The checked topology of one frame's record in metrics.json (3D: ``components_checked`` /
    ``genus_checked`` when the frame was checked, else ``components`` / ``genus``; 2D: solids, holes)."""
    if "solids" in record:
        return {"solids": int(record["solids"]), "holes": int(record["holes"])}
    comps = record.get("components_checked", record.get("components"))
    genus = record.get("genus_checked", record.get("genus"))
    return {"components": int(comps), "genus": sorted(int(g) for g in genus)}


def _describe(topo: dict) -> str:
    if "solids" in topo:
        return f"{topo['solids']} region(s) with {topo['holes']} hole(s)"
    g = topo["genus"]
    if topo["components"] == 1:
        return f"1 component of genus {g[0]}"
    if topo["components"] > 3:         # many pieces: the largest genus and how many are spheres
        spheres = sum(1 for x in g if x == 0)
        return f"{topo['components']} components ({spheres} of genus 0, the others of genus " \
               f"{', '.join(str(x) for x in sorted((x for x in g if x), reverse=True)) or '-'})"
    return f"{topo['components']} components of genus {', '.join(str(x) for x in g) or '-'}"


def _times(ts) -> str:
    """t = 0.2-0.4, 0.7 for a sorted list of reconstruction times (a run of 0.1-spaced times is a range)."""
    ts = sorted(float(t) for t in ts)
    parts, start, prev = [], None, None
    for t in ts:
        if start is None:
            start = prev = t
        elif t - prev <= 0.1 + 1e-9:
            prev = t
        else:
            parts.append(f"{start:g}" if start == prev else f"{start:g}-{prev:g}")
            start = prev = t
    if start is not None:
        parts.append(f"{start:g}" if start == prev else f"{start:g}-{prev:g}")
    return ", ".join(parts)


def judge(ends: dict, floors: dict, sizes: dict, frames: list, expected: dict, *, run: dict | None = None) -> Verdict:
    """The verdict of a morph from what was measured.

    Parameters
    ----------
    ends : {"forw_t1_vs_target": {"chamfer", "hausdorff"}, "backw_t0_vs_source": {...}}
        end distances (the keys of metrics.json)
    floors : the same keys: the distances of g1 (resp. g0) meshed on the same grid to S1 (resp. S0), and
             optionally their checked ``topology`` there (:func:`frame_topology` form): where it is not the
             source's, the grid cannot resolve the shapes and the verdict says so
    sizes : {"forw_t1_vs_target": L1, "backw_t0_vs_source": L0}, bounding-box diagonals of S1 and S0
    frames : list of ``{"t": t, **topology record}`` of the forward field (metrics.json ``topology["forw"]``)
    expected : the source's topology (:func:`expected_topology`)
    run : optional facts for the advice: ``stop_reason``, ``steps``, ``steps_planned``, ``preset``,
          ``time_budget_s``, ``training_time_s``

    Returns
    -------
    Verdict
    """
    checks, failed = [], []
    for key, label in (("forw_t1_vs_target", "forward field at t = 1 against the target"),
                       ("backw_t0_vs_source", "backward field at t = 0 against the source")):
        d, fl, L = ends.get(key) or {}, floors.get(key) or {}, float(sizes[key])
        c2, h = (CHAMFER_REL * L) ** 2, HAUSDORFF_REL * L
        for metric, limit in (("chamfer", max(c2, _num(fl.get("chamfer")) + FLOOR_SHARE * c2)),
                              ("hausdorff", max(h, _num(fl.get("hausdorff")) + FLOOR_SHARE * h))):
            v = d.get(metric, math.nan)
            v = math.nan if v is None else float(v)
            ok = bool(v <= limit)                 # NaN (an empty frame) fails
            checks.append({"name": f"{key}.{metric}", "what": f"{metric.capitalize()}, {label}", "value": v,
                           "limit": float(limit), "floor": fl.get(metric), "passed": ok})
            if not ok:
                side, at = ("forward", "t = 1") if key.startswith("forw") else ("backward", "t = 0")
                failed.append(f"{side} {metric.capitalize()} {_fmt(v)} > {_fmt(limit)} at {at}")
    for key, who in (("backw_t0_vs_source", "g0"), ("forw_t1_vs_target", "g1")):
        own = (floors.get(key) or {}).get("topology")
        if own is not None and own != expected:
            checks.append({"name": f"topology_{who}", "what": f"checked topology of {who} itself on this grid",
                           "value": _describe(own), "expected": _describe(expected), "passed": False})
            failed.append(f"this grid cannot resolve the shapes' topology ({who} itself meshes as {_describe(own)})")
    bad = []
    for rec in frames:
        topo = frame_topology(rec)
        ok = topo == expected
        checks.append({"name": f"topology_forw_t{float(rec['t']):.2f}", "what": f"checked topology, forward, "
                       f"t = {float(rec['t']):g}", "value": _describe(topo), "expected": _describe(expected),
                       "passed": ok})
        if not ok:
            bad.append((float(rec["t"]), topo))
    if bad:
        kinds = list(dict.fromkeys(_describe(t) for _, t in bad))        # in time order, each once
        shown = " or ".join(kinds[:2]) + (f" or {len(kinds) - 2} other kinds" if len(kinds) > 2 else "")
        failed.append(f"checked topology at t = {_times([t for t, _ in bad])} is {shown} "
                      f"(source: {_describe(expected)})")
    passed = not failed
    n_frames = len(frames)
    if passed:
        message = (f"verdict: passed (end distances within their limits, one topology at all {n_frames} "
                   f"checked times)")
        return Verdict(True, checks, message, [])
    return Verdict(False, checks, "verdict: FAILED: " + "; ".join(failed),
                   _advice(checks, bad, {**(run or {}), "handles": max(expected.get("genus") or [0]) >= 1}))


def _advice(checks, bad_topology, run) -> list:
    """What to try, from what failed and how the run stopped."""
    tips = []
    dist_failed = any(not c["passed"] for c in checks if "limit" in c)
    floor_bound = any(not c["passed"] and _num(c.get("floor")) > 0.5 * c["limit"] for c in checks if "limit" in c)
    stop = str(run.get("stop_reason") or "")
    if dist_failed or bad_topology:
        if stop.startswith("time budget"):
            tips.append(f"a longer training (train.time_budget_s: {2 * float(run.get('time_budget_s') or 300):g}; "
                        f"it stopped on its budget after {run.get('steps')} steps)")
        elif stop.startswith("completed") or not stop:
            steps = run.get("steps") or run.get("steps_planned") or 0
            tips.append(f"more steps (train.steps: {max(2 * int(steps), 1000)}, with train.time_budget_s to "
                        "bound the time)")
        elif stop.startswith("converged"):
            tips.append("the schedule's early stop fired (train.stop_dirichlet / stop_time): lower them or set "
                        "them to null to train on")
        tips.append("a bigger flow (flow: {width: 128, n_layers: 12})")
        if run.get("preset") != "paper":
            tips.append("the paper preset on a GPU (preset: paper; hours)")
    if bad_topology and run.get("handles") and run.get("aligned") is False:
        tips.append("the source turned onto the target's principal axes first (train: {align: principal_axes}):"
                    " it helps when the handles lie across each other (a rocker arm -> torus: Hausdorff 0.33 -> "
                    "0.026), and it can hurt (a holed cow -> torus: 0.032 -> 0.29), so compare both")
    if any(c["name"].startswith("topology_g") for c in checks):
        tips.insert(0, "a finer reconstruction grid (reconstruction: {res: 128}): a part of the shapes is thinner "
                       "than its cells")
    if bad_topology and not dist_failed:
        tips.append("a finer topology check, in case the thin parts are the shapes' own "
                    "(reconstruction: {res: 128, topology_refine: 1})")
    if floor_bound:
        tips.append("a finer fit of the implicit (sdf: {res: 192}): its own error bounds the limit")
    return tips


# ---------------------------------------------------------------------------------------------------- measuring
def seed_points(mesh, n: int = 20000) -> np.ndarray:
    """Points on a surface for :func:`efis_nb.surfaces.meshing.seeded_grid`: the mesh's vertices and ``n``
    area-uniform samples (seeded), (V + n, 3)."""
    import trimesh
    pts, _ = trimesh.sample.sample_surface(mesh, int(n), seed=0)
    return np.concatenate([np.asarray(mesh.vertices, dtype=np.float64), np.asarray(pts, dtype=np.float64)])


def mesh_frames(field, times, *, res: int, bound: float, check: bool, refine: int = 0, seeds=None):
    """3D frames of a space-time field at ``times`` (marching cubes at ``res``) and, with ``check``, the
    topology of each (:func:`efis_nb.surfaces.topology.field_topology` from the same grid, refined ``refine``
    times in a narrow band, small pieces checked 8x finer).

    ``seeds``: optional ``seeds(t) -> (K, 3)`` points on the frame's zero set (the surfaces carried by the
    flow, :func:`efis_nb.morphing.fields.frame_seeds`); the grid is then evaluated near them only
    (:func:`efis_nb.surfaces.meshing.seeded_grid`: the same mesh as the full grid from 5-10 % of its field
    evaluations), else at every node.

    Returns ``(frames, topology)``: dicts by time of trimesh.Trimesh and of field_topology dicts (empty
    without ``check``).
    """
    from tqdm.auto import tqdm

    from efis_nb.surfaces import meshing
    from efis_nb.surfaces.topology import field_topology
    from efis_nb.util.device import progress_disabled
    frames, topology = {}, {}
    for t in tqdm(list(times), desc="meshing" + (" + topology" if check else ""), unit="frame", leave=False,
                  disable=progress_disabled()):
        at = field.at(float(t))
        if seeds is None:
            grid = meshing.evaluate_grid(at, res, bound, chunk=8192, progress=False)
        else:
            grid, _ = meshing.seeded_grid(at, seeds(float(t)), res, bound)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")       # an empty frame is reported by its topology and distances
            frames[t] = meshing.extract_mesh(grid, bound=bound, allow_empty=True)
        if check:
            topology[t] = field_topology(at, grid, bound=bound, refine=refine, verify=FRAME_VERIFY,
                                         max_separate=FRAME_MAX_SEPARATE)
    return frames, topology


def _surface_of(shape):
    """A shape's explicit surface: 3D its mesh, 2D its contours' points (N, 2)."""
    if shape.dim == 3:
        return shape.mesh
    return np.concatenate([np.asarray(c) for c in shape.polyline])


def distances_to(frame, shape, *, n_samples: int = 30000) -> dict:
    """Chamfer and Hausdorff (:mod:`efis_nb.surfaces.distances`) of a frame (a mesh, or 2D contours) to a
    shape's explicit surface; NaN with a note for an empty frame."""
    from efis_nb.surfaces import distances
    if shape.dim == 3:
        pred = frame if len(frame.faces) else None
    else:
        pred = np.concatenate([np.asarray(c) for c in frame]) if frame else None
    if pred is None:
        return {"chamfer": math.nan, "hausdorff": math.nan, "note": "empty reconstruction"}
    ref = _surface_of(shape)
    return {"chamfer": distances.chamfer_distance(pred, ref, n_samples=n_samples),
            "hausdorff": distances.hausdorff_distance(pred, ref, n_samples=n_samples)}


def mesh_topology(frame, dim: int) -> dict:
    """3D: components with the genus of each (:func:`efis_nb.surfaces.topology.surface_topology`); 2D: (solid
    regions, holes) from the orientation of the closed contours."""
    if dim == 3:
        from efis_nb.surfaces.topology import surface_topology
        return surface_topology(frame)
    solids = holes = 0
    for c in frame:
        c = np.asarray(c)
        if len(c) > 2 and np.allclose(c[0], c[-1]):
            area = 0.5 * np.sum(c[:-1, 0] * c[1:, 1] - c[1:, 0] * c[:-1, 1])
            solids, holes = (solids + 1, holes) if area > 0 else (solids, holes + 1)
    return {"solids": solids, "holes": holes}


def floors(g0, g1, shape0, shape1, *, res: int, bound: float, points=None) -> tuple[dict, dict]:
    """The floors and sizes of :func:`judge`: the distances of g1 (resp. g0) itself, meshed on the same grid,
    to S1 (resp. S0), and the bounding-box diagonals of S1 and S0. ``points``: their
    :func:`seed_points` (3D; the grids are then evaluated near them only)."""
    import torch

    from efis_nb.surfaces import meshing
    out, sizes = {}, {}
    for key, g, shape, k in (("forw_t1_vs_target", g1, shape1, 1), ("backw_t0_vs_source", g0, shape0, 0)):
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if shape.dim == 3:
                pts = seed_points(shape.mesh) if points is None else points[k]
                grid, _ = meshing.seeded_grid(g, pts, res, bound)
                own = meshing.extract_mesh(grid, bound=bound, allow_empty=True)
            else:
                own = meshing.extract_contours(g, res=res, bound=bound, allow_empty=True)
        out[key] = distances_to(own, shape)
        if shape.dim == 3:          # can this grid resolve the shape's own topology? (else no frame can show it)
            from efis_nb.surfaces.topology import field_topology
            out[key]["topology"] = frame_topology(field_topology(g, grid, bound=bound))
        else:
            out[key]["topology"] = frame_topology(mesh_topology(own, 2))
        ref = _surface_of(shape)
        ref = np.asarray(ref.vertices) if hasattr(ref, "vertices") else np.asarray(ref)
        sizes[key] = float(np.linalg.norm(ref.max(0) - ref.min(0)))
    return out, sizes


def assess(flow, shape0, shape1, *, times=None, res: int = 96, bound: float = 1.2, refine: int = 0,
           g0=None, g1=None, run: dict | None = None) -> tuple[Verdict, dict]:
    """Mesh a trained morph and judge it: what ``python -m efis_nb morph`` writes into metrics.json, for a flow
    in a notebook (:meth:`efis_nb.morphing.task.MorphResult.verdict`).

    The forward field f0 is meshed at ``times`` (default 0, 0.1, ..., 1) and t = 0, 1 with the checked
    topology of each frame, the backward field f1 at t = 0; the grids are seeded by the surfaces carried by
    the flow (:func:`mesh_frames`). ``g0``, ``g1`` default to the shapes' implicits.

    Returns
    -------
    (Verdict, dict) : the verdict, and what it was judged on (``forw_t1_vs_target``, ``backw_t0_vs_source``,
    ``floors``, ``sizes``, ``topology`` (the forward frames), ``expected``, ``frames`` (the meshes by time))
    """
    import torch

    from efis_nb.morphing import fields
    from efis_nb.surfaces.spec import _implicit_on
    ref = next(flow.parameters())
    g0 = _implicit_on(shape0.implicit if g0 is None else g0, ref.device)
    g1 = _implicit_on(shape1.implicit if g1 is None else g1, ref.device)
    ts = sorted({round(0.1 * k, 10) for k in range(11)} if times is None else set(map(float, times)) | {0.0, 1.0})
    dim = shape0.dim
    for who, shape in (("source", shape0), ("target", shape1)):
        if (shape.mesh if dim == 3 else shape.polyline) is None:
            raise ValueError(f"verdict: the {who} shape {getattr(shape, 'name', '')!r} has no explicit surface "
                             f"({'mesh' if dim == 3 else 'polyline'}) to measure the morph against")
    points = (seed_points(shape0.mesh), seed_points(shape1.mesh)) if dim == 3 else None
    out = {}
    with torch.no_grad():
        fw, bw = fields.MorphField(flow, g0, g1, "forw"), fields.MorphField(flow, g0, g1, "backw")
        if dim == 3:
            frames, topo = mesh_frames(fw, ts, res=res, bound=bound, check=True, refine=refine,
                                       seeds=lambda t: fields.frame_seeds(fw, t, *points))
            back, _ = mesh_frames(bw, [0.0], res=res, bound=bound, check=False,
                                  seeds=lambda t: fields.frame_seeds(bw, t, *points))
        else:
            frames = dict(zip(ts, fields.mesh_sequence(fw, ts, res=res, bound=bound, allow_empty=True,
                                                       progress=False)))
            topo = {}
            back = {0.0: fields.mesh_sequence(bw, [0.0], res=res, bound=bound, allow_empty=True, progress=False)[0]}
    out["forw_t1_vs_target"] = distances_to(frames[1.0], shape1)
    out["backw_t0_vs_source"] = distances_to(back[0.0], shape0)
    out["floors"], out["sizes"] = floors(g0, g1, shape0, shape1, res=res, bound=bound, points=points)
    out["topology"] = [{"t": t, **(topo.get(t) or mesh_topology(frames[t], dim))} for t in ts]
    out["expected"] = expected_topology(shape0)
    out["frames"] = frames
    v = judge({k: out[k] for k in ("forw_t1_vs_target", "backw_t0_vs_source")}, out["floors"], out["sizes"],
              out["topology"], out["expected"], run=run)
    return v, out
