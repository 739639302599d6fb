"""Pose of the source before a morph: the source turned so that its principal axes lie along the target's.

A flow is a diffeomorphism that deforms S0 continuously into S1 (Def. 1), so whatever S0 is given it can
morph; but how hard the morph is depends on the pose in which S0 is given (Fig. 26: the initial pose
sensitivity, which the paper shows and leaves to the user, and to landmarks). For shapes with handles it
decides more than the quality: a genus-1 part whose hole axis lies across the torus's must turn its hole
by 90 degrees on the way, and the flows measured here did not (BENCHMARKS.md, "A user's own pair of
meshes": a rocker arm -> the torus, checked genus 2-13 over t and Hausdorff 0.33 as given; aligned first,
Chamfer 1.4e-4 and Hausdorff 0.041 in the same 1500 steps).

Neither the paper nor the authors' code turns the shapes: they morph them in the pose they are given
(their data are pre-aligned). This module is a named, deliberate difference, ``TrainConfig.align``:

* ``"none"`` (the default everywhere, as the paper): the pose as given;
* ``"principal_axes"``: S0 turned by the rotation R (det +1) that maps its principal axes of inertia onto
  S1's, the signs of the axes chosen among the four proper rotations by the smallest Chamfer distance of
  surface samples; then re-centred and, if it sticks out, scaled into the [-0.9, 0.9]^3 of every loaded
  mesh: x -> s R x + c (:func:`principal_alignment`).

It is not a default, because the whole shape's inertia does not say where its handles are: measured with
the default command (6-minute budget), a rocker arm -> the torus went from Hausdorff 0.33 (as given) to
0.026 turned, but a cow with a tilted hole drilled through it -> the torus went from 0.032 (as given) to
0.29 turned (BENCHMARKS.md). A rule that picks the pose from the shapes' Chamfer chose the turn in both
cases (0.216 -> 0.047 and 0.168 -> 0.055) and was dropped. The verdict of a failed pair with handles
suggests trying it.

The morph is then of the turned source: its frames, metrics and verdict are of that pose, which the run
records (``meta["alignment"]``: R, s, c), and :func:`apply_alignment` rebuilds it after training.
"""
from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import trimesh

from efis_nb.training.settings import ALIGNMENTS

__all__ = ["ALIGNMENTS", "alignment_for", "apply_alignment", "move_points", "principal_alignment"]


#: Half-width of the box every loaded mesh is normalised into (efis_nb.surfaces.mesh_io.normalise).
_BOX = 0.9


def _samples(mesh: trimesh.Trimesh, n: int, seed: int) -> np.ndarray:
    return np.asarray(trimesh.sample.sample_surface(mesh, n, seed=seed)[0])


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial import cKDTree
    return float(np.mean(cKDTree(b).query(a)[0] ** 2) + np.mean(cKDTree(a).query(b)[0] ** 2))


def _similarity(v: np.ndarray, R: np.ndarray, s: float, c: np.ndarray) -> np.ndarray:
    return s * (v @ R.T) + c


def principal_alignment(mesh0: trimesh.Trimesh, mesh1: trimesh.Trimesh, *, n_samples: int = 5000) -> dict:
    """The similarity x -> s R x + c that turns ``mesh0`` onto ``mesh1``'s principal axes (module docstring).

    R maps mesh0's principal axes of inertia (about its centre of mass) onto mesh1's, axis of smallest
    moment to smallest; of the four proper rotations (sign choices with det +1) the one with the smallest
    Chamfer distance between surface samples (mesh0 turned about its centre of mass) wins. Then c and s
    re-centre the turned mesh's bounding box at the origin and shrink it into [-0.9, 0.9]^3 if it sticks
    out (s <= 1).

    Returns
    -------
    dict: ``rotation`` (3, 3) list, ``scale`` s, ``offset`` c (3,) list, ``chamfer_as_given`` and
    ``chamfer_aligned`` (of the samples, the mesh-to-mesh Chamfer before and after).
    """
    for name, m in (("mesh0", mesh0), ("mesh1", mesh1)):
        if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
            raise ValueError(f"principal_alignment: {name} must be a non-empty trimesh.Trimesh, "
                             f"got {type(m).__name__}")
    A0, A1 = np.asarray(mesh0.principal_inertia_vectors), np.asarray(mesh1.principal_inertia_vectors)
    m0 = np.asarray(mesh0.center_mass)
    p0, p1 = _samples(mesh0, n_samples, 0), _samples(mesh1, n_samples, 1)
    best = None
    for signs in itertools.product((1.0, -1.0), repeat=3):
        R = A1.T @ np.diag(signs) @ A0            # rows of A are the axes: A0[i] -> signs[i] A1[i]
        if np.linalg.det(R) < 0:
            continue
        ch = _chamfer((p0 - m0) @ R.T + m0, p1)
        if best is None or ch < best[0]:
            best = (ch, R)
    R = best[1]
    # orthonormalise (round-off) so that Rotate accepts it
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    turned = np.asarray(mesh0.vertices) @ R.T
    lo, hi = turned.min(0), turned.max(0)
    s = min(1.0, _BOX / float(np.max((hi - lo) / 2)))
    c = -s * (lo + hi) / 2
    return {"rotation": R.tolist(), "scale": s, "offset": c.tolist(),
            "chamfer_as_given": _chamfer(p0, p1), "chamfer_aligned": _chamfer(_similarity(p0, R, s, c), p1)}


def alignment_for(how: str, shape0, shape1) -> dict | None:
    """What ``TrainConfig.align`` = ``how`` does to this pair: the :func:`principal_alignment` dict (with
    ``"how"`` added) or None (the pose as given)."""
    if how not in ALIGNMENTS:
        raise ValueError(f"align must be one of {ALIGNMENTS}, got {how!r}")
    if how == "none":
        return None
    for who, shape in (("source", shape0), ("target", shape1)):
        if shape.dim != 3 or shape.mesh is None:
            raise ValueError(f"align: principal_axes needs two 3D shapes with meshes; the {who} "
                             f"{getattr(shape, 'name', '')!r} is {shape.dim}D"
                             + ("" if shape.mesh is not None else ", without a mesh"))
    return {"how": how, **principal_alignment(shape0.mesh, shape1.mesh)}


def move_points(points, alignment: dict | None) -> np.ndarray:
    """Points of the source (N, 3), e.g. its landmarks, moved with it by a recorded alignment (x -> s R x + c);
    unchanged (as an array) for None."""
    p = np.asarray(points, dtype=np.float64)
    if not alignment:
        return p
    R, s, c = (np.asarray(alignment[k], dtype=np.float64) for k in ("rotation", "scale", "offset"))
    return _similarity(p, R, float(s), c)


def apply_alignment(shape0, alignment: dict | None):
    """``shape0`` moved by a recorded alignment (x -> s R x + c): its implicit becomes
    g0'(x) = s g0(R^T (x - c) / s) (an SDF stays an SDF) and its mesh is moved. None: unchanged."""
    if not alignment:
        return shape0
    from efis_nb.surfaces.implicit import Rotate, Scale, Translate
    R = np.asarray(alignment["rotation"], dtype=np.float64)
    s, c = float(alignment["scale"]), np.asarray(alignment["offset"], dtype=np.float64)
    g = Translate(Scale(Rotate(shape0.implicit, R), s), c).requires_grad_(False)
    mesh = None
    if shape0.mesh is not None:
        mesh = shape0.mesh.copy()
        mesh.vertices = move_points(mesh.vertices, alignment)
    desc = f"{shape0.description} (turned onto the target's principal axes)"
    return dataclasses.replace(shape0, implicit=g, mesh=mesh, description=desc)
