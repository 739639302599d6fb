"""Landmarks and correspondences on shapes with per-vertex ground truth (Sec. 6.2, Table 3).

Shapes here come with meshes of the *same connectivity*, vertex i of one being the same point of the
body as vertex i of the other (the articulated figure of :mod:`efis_nb.surfaces.figure`, FAUST's registrations).
Then a subset of the vertices can be given to training as landmarks (Eq. 14) and the rest held out to
measure how well the flow carries S0's points to their counterparts on S1 (Table 3), and an animated
sequence can be supervised at a few keyframes and measured on the others (Table 4).

* :func:`split_vertices`: trained / held-out vertex indices (farthest-point sampling by default, or the
  authors' "first entries of the correspondence list", or random).
* :func:`held_out_error`: the squared error of the advected held-out vertices (mean and deviation).
* :func:`radial_correspondences`: made-up correspondences for two shapes without any, star-shaped about the
  origin (circle -> star): the target's points and the source's on the same rays (for INSD, which needs them).
* :func:`morph_pair` and :func:`table3`: one morph per column of Table 3 (isometry or bending-stretching
  regulariser, with or without 1% landmarks) for each pair, errors on the held-out vertices.

The Table 4 protocol (keyframes against end poses and ARAP) is :mod:`efis_nb.baselines.table4`.
The paper's numbers (:data:`PAPER_TABLE3`) are for FAUST, with units the paper does not state: only the ordering of the methods compares with ours.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import trimesh

from efis_nb.morphing import metrics, task
from efis_nb.surfaces import sampling

__all__ = ['PAPER_TABLE3', 'TABLE3_COLUMNS', 'PairRun', 'format_table3', 'held_out_error', 'morph_pair',
           'radial_correspondences', 'split_vertices', 'table3', 'vertex_pairs']


#: Table 3 of the paper (FAUST 1 -> k, held-out correspondences): (mean, deviation) per column.
PAPER_TABLE3: dict[str, dict[str, tuple[float, float]]] = {
    f"faust 1-{k}": dict(zip(("isometry", "isometry + landmarks", "bend-stretch", "bend-stretch + landmarks",
                              "INSD"), vals))
    for k, vals in {
        2: ((0.89, 1.43), (0.27, 0.31), (1.82, 4.19), (0.22, 0.25), (1.40, 3.58)),
        3: ((1.84, 5.25), (0.34, 0.53), (0.50, 0.77), (0.21, 0.26), (18.44, 42.37)),
        4: ((24.19, 52.35), (0.86, 1.77), (63.33, 126.14), (1.00, 2.40), (4.99, 12.34)),
        5: ((0.44, 1.15), (0.19, 0.22), (0.19, 0.20), (0.18, 0.19), (0.78, 1.87)),
        6: ((51.65, 112.03), (1.35, 2.49), (52.62, 113.30), (1.38, 2.06), (3.53, 23.36)),
        7: ((79.68, 87.53), (0.33, 0.53), (82.86, 98.23), (0.20, 0.28), (3.98, 12.90)),
        8: ((11.38, 28.74), (0.42, 1.13), (59.70, 126.50), (0.34, 1.00), (23.95, 87.83)),
        9: ((58.48, 116.00), (0.44, 0.97), (57.28, 115.54), (1.27, 2.76), (80.33, 146.4)),
    }.items()}

#: The columns of Table 3: loss-weight overrides (of :class:`efis_nb.losses.terms.LossWeights`) and whether
#: landmarks are trained on. "Bend.-Stretch." replaces the isometry term (Eq. 15) by the App. C energies
#: with the paper's editing weights (bending 0.1, stretching 10) and the editing loss's reduction (the
#: authors' mean over the d x d entries, :func:`efis_nb.losses.terms.bend_stretch_terms`); our reading of the
#: table, whose morphing variant the authors' released code does not have.
TABLE3_COLUMNS: dict[str, dict] = {
    "isometry": {"weights": {}, "landmarks": False},
    "isometry + landmarks": {"weights": {}, "landmarks": True},
    "bend-stretch": {"weights": {"iso": 0.0, "bending": 0.1, "stretching": 10.0}, "landmarks": False},
    "bend-stretch + landmarks": {"weights": {"iso": 0.0, "bending": 0.1, "stretching": 10.0}, "landmarks": True},
}


# ----------------------------------------------------------------------------------------- splits
def _mesh_of(shape_or_mesh) -> trimesh.Trimesh:
    mesh = shape_or_mesh if isinstance(shape_or_mesh, trimesh.Trimesh) else getattr(shape_or_mesh, "mesh", None)
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"expected a trimesh.Trimesh or a Shape with a mesh, got {type(shape_or_mesh).__name__}")
    return mesh


def radial_correspondences(source, target, k: int = 64, *, radius: float = 1.5, iters: int = 60):
    """Correspondences of two shapes that are star-shaped about the origin: k points of the target's surface
    (its polyline vertices in 2D, mesh vertices in 3D, evenly strided) and, on the same rays from the origin,
    the points of the source's zero set (bisection of g0 along each ray over [0, ``radius``], ``iters`` halvings).

    A construction for pairs with no correspondences of their own (the built-in circle -> star), for the
    methods that need them (INSD): not a ground truth. Returns (x0 (k', d) on S0, x1 (k', d) on S1), float64.
    Raises ValueError if g0 is not negative at the origin and positive at ``radius`` along every ray (the source
    is then not star-shaped about the origin, or not inside the ball).
    """
    import torch

    from efis_nb.surfaces import shapes as _shapes

    s0 = _shapes.get(source) if isinstance(source, str) else source
    s1 = _shapes.get(target) if isinstance(target, str) else target
    pts = (np.concatenate([np.asarray(c)[:-1] for c in s1.polyline]) if s1.dim == 2
           else np.asarray(s1.mesh.vertices))
    x1 = pts[:: max(1, len(pts) // int(k))].astype(np.float64)
    u = x1 / np.linalg.norm(x1, axis=1, keepdims=True)
    lo, hi = np.zeros(len(u)), np.full(len(u), float(radius))

    def g0(r):
        with torch.no_grad():
            return s0.implicit(torch.as_tensor(r[:, None] * u, dtype=torch.float64)).numpy()

    if np.any(g0(lo) >= 0) or np.any(g0(hi) <= 0):
        raise ValueError(f"radial_correspondences: the source must be star-shaped about the origin, inside the ball "
                         f"of radius {radius} (g0 < 0 at 0 and > 0 at that radius on every ray)")
    for _ in range(int(iters)):
        mid = 0.5 * (lo + hi)
        inside = g0(mid) < 0
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    return 0.5 * (lo + hi)[:, None] * u, x1


def split_vertices(shape_or_mesh, fraction: float, *, method: str = "fps", seed: int = 0):
    """Trained and held-out vertex indices, numpy (K,) and (V - K,), sorted and disjoint.

    ``method`` (:data:`efis_nb.surfaces.sampling.LANDMARK_METHODS`): ``"fps"`` (default here: evenly spread and
    nested across shares), ``"first"`` (the authors: the first entries of the correspondence list) or
    ``"random"``; see :func:`efis_nb.surfaces.sampling.select_landmarks`. ``fraction = 0`` trains on none.
    """
    mesh = _mesh_of(shape_or_mesh)
    tr, held = sampling.select_landmarks(mesh, fraction, seed, method=method, device="cpu")
    return tr.numpy(), held.numpy()


def vertex_pairs(shape0, shape1, idx) -> tuple[np.ndarray, np.ndarray]:
    """Positions (K, 3) of the vertices ``idx`` on S0 and on S1 (meshes with the same vertex order)."""
    m0, m1 = _mesh_of(shape0), _mesh_of(shape1)
    if len(m0.vertices) != len(m1.vertices):
        raise ValueError(f"the meshes must correspond vertex by vertex, got {len(m0.vertices)} and "
                         f"{len(m1.vertices)} vertices")
    idx = np.asarray(idx, dtype=np.int64)
    return np.asarray(m0.vertices)[idx], np.asarray(m1.vertices)[idx]


def held_out_error(flow, shape0, shape1, idx, *, both_ways: bool = False) -> dict:
    """Squared error of S0's vertices ``idx`` advected to t = 1 against S1's (Table 3), or both ways.

    Returns :func:`efis_nb.morphing.metrics.correspondence_error` of phi((a, 0), 1) against b (``mean``, ``std``...);
    with ``both_ways`` also ``backward``: phi((b, 1), -1) against a.
    """
    from efis_nb.morphing import fields
    a, b = vertex_pairs(shape0, shape1, idx)
    out = metrics.correspondence_error(fields.advect(a, flow, 1.0, 0.0), b)
    if both_ways:
        out["backward"] = metrics.correspondence_error(fields.advect(b, flow, 0.0, 1.0), a)
    return out


# ----------------------------------------------------------------------------------------- Table 3
@dataclass
class PairRun:
    """One trained morph of a corresponding pair: the result, the split and the held-out error."""
    result: object                 # efis_nb.morphing.task.MorphResult
    train_idx: np.ndarray
    held_idx: np.ndarray
    error: dict                    # held_out_error(...) on held_idx
    column: str = ""
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def flow(self):
        return self.result.flow


def morph_pair(source, target, *, fraction: float = 0.01, method: str = "fps", seed: int = 0,
               weights: dict | None = None, preset: str = "laptop", held_idx=None, **overrides) -> PairRun:
    """Train one morph of a corresponding pair with ``fraction`` of the vertices as landmarks (Eq. 14).

    Parameters
    ----------
    source, target : Shape (or built-in names) with corresponding meshes
    fraction, method, seed : the landmark split (:func:`split_vertices`); 0 trains without landmarks
    weights : dict of :class:`efis_nb.losses.terms.LossWeights` overrides (e.g. a Table 3 column's)
    preset : training preset; ``**overrides``: TrainConfig fields (``steps=``...)
    held_idx : optional, the vertices to measure on (default: all the vertices not trained on). Give
        the same set to compare runs with different shares (Fig. 10).
    """
    from efis_nb.losses.terms import LossWeights
    from efis_nb.surfaces import shapes
    s0 = shapes.get(source) if isinstance(source, str) else source
    s1 = shapes.get(target) if isinstance(target, str) else target
    tr, held = split_vertices(s0, fraction, method=method, seed=seed)
    lm = vertex_pairs(s0, s1, tr) if len(tr) else None
    t = time.perf_counter()
    result = task.morph(s0, s1, preset=preset, weights=LossWeights(**(weights or {})), landmarks=lm,
                         **overrides)
    seconds = time.perf_counter() - t
    held = held if held_idx is None else np.asarray(held_idx, dtype=np.int64)
    if np.intersect1d(held, tr).size:
        raise ValueError("held_idx overlaps the trained landmarks")
    # measured against the shapes trained on (equalise_volumes, paper preset, may have rescaled one)
    return PairRun(result, tr, held, held_out_error(result.flow, result.source, result.target, held),
                   seconds=seconds)


def table3(source, targets, *, columns=None, fraction: float = 0.01, method: str = "fps", seed: int = 0,
           preset: str = "laptop", progress: bool = True, reuse: dict | None = None, **overrides) -> dict:
    """Table 3 analog: for each target and each column, a morph and its held-out error.

    The held-out set of a pair is the same for every column: the vertices not among the ``fraction``
    landmarks (so the columns without landmarks are measured on the same points). ``reuse``:
    ``{(target name, column): PairRun}`` of runs already trained the same way (same split, weights and
    training settings, e.g. by :func:`morph_pair` in a sweep); they are re-measured on this held-out set
    instead of trained again.

    Returns
    -------
    dict ``{target name: {column: PairRun}}`` (PairRun.error["mean"], ["std"] are the table's entries)
    """
    from efis_nb.surfaces import shapes
    from efis_nb.util.device import progress as bar
    cols = TABLE3_COLUMNS if columns is None else {c: TABLE3_COLUMNS[c] if isinstance(c, str) else c
                                                  for c in columns}
    s0 = shapes.get(source) if isinstance(source, str) else source
    _, held = split_vertices(s0, fraction, method=method, seed=seed)
    out: dict = {}
    jobs = [(tg, c) for tg in targets for c in cols]
    for tg, c in bar(jobs, desc="Table 3 morphs", total=len(jobs), disable=not progress):
        s1 = shapes.get(tg) if isinstance(tg, str) else tg
        spec = cols[c]
        key = (getattr(s1, "name", str(tg)), c)
        if reuse and key in reuse:
            old = reuse[key]
            run = PairRun(old.result, old.train_idx, held,
                          held_out_error(old.flow, old.result.source, old.result.target, held), column=c,
                          seconds=old.seconds)
            out.setdefault(key[0], {})[c] = run
            continue
        run = morph_pair(s0, s1, fraction=fraction if spec["landmarks"] else 0.0, method=method, seed=seed,
                         weights=spec["weights"], preset=preset, held_idx=held, **overrides)
        run.column = c
        out.setdefault(getattr(s1, "name", str(tg)), {})[c] = run
    return out


def format_table3(table: dict, *, scale: float = 1.0, paper: bool = True) -> str:
    """Text table: rows = pairs, columns = mean +- std of the held-out squared error (x ``scale``; "-" where
    a row lacks a column), then the paper's Table 3 rows (FAUST, its own units) below, for the ordering."""
    seen = [c for row in table.values() for c in row]
    cols = [c for c in TABLE3_COLUMNS if c in seen] + [c for c in dict.fromkeys(seen) if c not in TABLE3_COLUMNS]

    def cell(run):
        if run is None:
            return f"{'-':>14}    {'':<8}"
        return f"{scale * run.error['mean']:>14.3g} +- {scale * run.error['std']:<8.3g}"
    lines = [f"{'pair':<24}" + "".join(f"{c:>26}" for c in cols)]
    for name, row in table.items():
        lines.append(f"{name:<24}" + "".join(cell(row.get(c)) for c in cols))
    if paper:
        lines.append("")
        lines.append("paper, Table 3 (FAUST, units not stated; mean / deviation):")
        for name, row in PAPER_TABLE3.items():
            lines.append(f"{name:<24}" + "".join(f"{row[c][0]:>14.3g} +- {row[c][1]:<8.3g}" for c in cols if c in row))
    return "\n".join(lines)
