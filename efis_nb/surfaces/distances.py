"""Distances between surfaces: Chamfer and Hausdorff, between point sets or meshes (Sec. 9, Table 4).

Both sample meshes uniformly by area (``n_samples`` points, fixed seed) and use nearest neighbours
(scipy's cKDTree). Chamfer is the mean of the two squared one-sided distances, Hausdorff the larger of
the two one-sided maxima.
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

__all__ = ['chamfer_distance', 'hausdorff_distance']


# ---------------------------------------------------------------------------------------- surface distances
def chamfer_distance(a, b, *, n_samples: int = 30000, seed: int = 0) -> float:
    """Chamfer distance: mean_a min_b |a - b|^2 + mean_b min_a |a - b|^2 (squared, both ways summed).

    Shapes are compared in the normalised frame of the experiments ([-1, 1]^3). Table 4 reports
    Chamfer x 1e3 (and Hausdorff x 1e2): compare ``1e3 * chamfer_distance(...)`` with it, keeping in mind
    that papers differ in the definition (squared or not, sum or mean of the two directions) and in the
    normalisation, so only numbers computed the same way compare.

    Parameters
    ----------
    a, b : (N, d) ndarray / tensor of points, or trimesh.Trimesh (then ``n_samples`` points are drawn
        uniformly by area with ``seed``)
    n_samples : int, points per mesh
    seed : int

    Returns
    -------
    float
    """
    d_ab, d_ba = _nearest(a, b, n_samples, seed)
    return float(np.mean(d_ab ** 2) + np.mean(d_ba ** 2))


def hausdorff_distance(a, b, *, n_samples: int = 30000, seed: int = 0) -> float:
    """Hausdorff distance: max(max_a min_b |a - b|, max_b min_a |a - b|) (not squared).

    For meshes this is the Hausdorff distance of ``n_samples`` surface samples, a lower estimate of
    the surfaces' one. Table 4 reports it x 1e2. Inputs as :func:`chamfer_distance`.
    """
    d_ab, d_ba = _nearest(a, b, n_samples, seed)
    return float(max(d_ab.max(), d_ba.max()))


def _points(x, name: str, n_samples: int | None = None, seed: int = 0) -> np.ndarray:
    if isinstance(x, trimesh.Trimesh):
        if n_samples is None:
            raise TypeError(f"{name}: expected points, got a mesh")
        if len(x.faces) == 0:
            raise ValueError(f"{name}: the mesh is empty")
        pts, _ = trimesh.sample.sample_surface(x, int(n_samples), seed=seed)
        return np.asarray(pts, dtype=np.float64)
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"{name}: expected a non-empty (N, d) array of points, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: points contain NaN or infinite values")
    return x


def _nearest(a, b, n_samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances from each point of a to its nearest in b, and back."""
    pa, pb = _points(a, "a", n_samples, seed), _points(b, "b", n_samples, seed + 1)
    if pa.shape[1] != pb.shape[1]:
        raise ValueError(f"a and b must have the same dimension, got {pa.shape[1]} and {pb.shape[1]}")
    d_ab, _ = cKDTree(pb).query(pa)
    d_ba, _ = cKDTree(pa).query(pb)
    return d_ab, d_ba


def _check_mesh(m, k: int) -> None:
    if not isinstance(m, trimesh.Trimesh):
        raise TypeError(f"item {k} must be a trimesh.Trimesh, got {type(m).__name__}")
