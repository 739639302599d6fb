"""Monte Carlo samples for the EFIS losses (Sec. 5): surface points with normals, volume points, times.

The losses are expectations over [-1, 1]^d x [0, 1] (Sec. 5): Dirichlet and Neumann terms (Eq. 11-12)
take points x on S0 (S1) with their normals n_x, the interior/exterior term (Eq. 13) and the
regularisers (Eq. 15-17) take uniform points in the box and uniform times, the landmark term
(Eq. 14) takes a subset of known correspondences, the rest being held out for evaluation (Table 3).

Every function takes ``seed`` (an int, or a CPU ``torch.Generator`` that is advanced), draws on the
CPU in float64 and returns torch tensors in ``dtype`` (float32 by default) on ``device`` (default
``efis_nb.util.device.default_device()``), so the same seed gives the same samples on every device.
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh

from efis_nb.util.device import default_device

__all__ = [
    "LANDMARK_METHODS",
    "farthest_point_order",
    "project_to_surface",
    "sample_surface",
    "sample_times",
    "sample_volume",
    "select_landmarks",
]


def sample_surface(
    shape_or_mesh,
    n: int,
    seed=0,
    *,
    project: bool = False,
    return_index: bool = False,
    dtype: torch.dtype = torch.float32,
    device=None,
):
    """Points uniform by area (3D) or arc length (2D) on a surface, with outward unit normals.

    3D: a face is drawn with probability proportional to its area, then a point uniform in it with
    barycentric coordinates ``(1 - sqrt(r1), sqrt(r1) (1 - r2), sqrt(r1) r2)``, r1, r2 ~ U(0, 1);
    the normal is the face normal. 2D: a segment is drawn with probability proportional to its
    length, then a uniform point on it; the normal is the segment normal to the right of the curve's
    direction (outward for curves with the inside on their left, the convention of
    :func:`efis_nb.surfaces.meshing.extract_contours` and of the 2D shapes).

    Parameters
    ----------
    shape_or_mesh : Shape, trimesh.Trimesh, (M, 2) ndarray or list of (M_i, 2) ndarrays
        A built-in :class:`efis_nb.surfaces.shapes.Shape` (its mesh in 3D, its polyline in 2D), a mesh, or
        closed 2D curves (the closing segment is added when a curve's last point differs from its
        first).
    n : int
        Number of samples.
    seed : int or torch.Generator
    project : bool
        Only for a Shape: Newton-project the samples onto the zero level set of its implicit and use
        the normalised implicit gradient as normal (:func:`project_to_surface`).
    return_index : bool
        Also return the face (3D) or segment (2D) index of each sample, counted over the mesh's faces
        or over the segments of the curves in order.
    dtype, device
        Of the returned tensors.

    Returns
    -------
    points : (n, d) tensor
    normals : (n, d) tensor of unit vectors
    index : (n,) int64 tensor, only with ``return_index``
    """
    n = _check_count(n, "n")
    gen = _generator(seed)
    implicit = None
    if _is_shape(shape_or_mesh):
        implicit = shape_or_mesh.implicit
        source = shape_or_mesh.mesh if shape_or_mesh.dim == 3 else shape_or_mesh.polyline
        if source is None:
            raise ValueError(f"shape {shape_or_mesh.name!r} has no "
                             f"{'mesh' if shape_or_mesh.dim == 3 else 'polyline'} to sample")
    else:
        if project:
            raise ValueError("project=True needs a Shape with an implicit, given "
                             f"{type(shape_or_mesh).__name__}")
        source = shape_or_mesh

    if isinstance(source, trimesh.Trimesh):
        points, normals, index = _sample_mesh(source, n, gen)
    else:
        points, normals, index = _sample_curves(source, n, gen)

    if project:
        if implicit is None:
            raise ValueError(f"shape {shape_or_mesh.name!r} has no implicit to project onto")
        where = next((t.device for t in list(implicit.parameters()) + list(implicit.buffers())),
                     points.device) if isinstance(implicit, torch.nn.Module) else points.device
        points, normals = project_to_surface(implicit, points.to(where))
        bad = int((~torch.isfinite(normals).all(dim=1)).sum())
        if bad:
            raise ValueError(f"the gradient of {shape_or_mesh.name!r}'s implicit is undefined at {bad} of "
                             f"{n} projected samples; sample with project=False")
    device = default_device() if device is None else torch.device(device)
    out = (points.to(device=device, dtype=dtype), normals.to(device=device, dtype=dtype))
    if return_index:
        out = out + (index.to(device),)
    return out


def sample_volume(n: int, dim: int, bound: float = 1.0, seed=0, *, dtype: torch.dtype = torch.float32,
                  device=None) -> torch.Tensor:
    """Points uniform in the box ``[-bound, bound]^dim``.

    Returns
    -------
    x : (n, dim) tensor
    """
    n = _check_count(n, "n")
    if isinstance(dim, bool) or int(dim) != dim or int(dim) < 1:
        raise ValueError(f"dim must be a positive integer, got {dim!r}")
    bound = float(bound)
    if not (np.isfinite(bound) and bound > 0):
        raise ValueError(f"bound must be a positive finite half-width, got {bound!r}")
    u = torch.rand(n, int(dim), generator=_generator(seed), dtype=torch.float64)
    x = (2.0 * u - 1.0) * bound
    return x.to(device=default_device() if device is None else device, dtype=dtype)


def sample_times(n: int, seed=0, *, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """Times uniform in [0, 1] (the time axis of the space-time domain, Sec. 5).

    Returns
    -------
    t : (n,) tensor
    """
    n = _check_count(n, "n")
    t = torch.rand(n, generator=_generator(seed), dtype=torch.float64)
    return t.to(device=default_device() if device is None else device, dtype=dtype)


#: How :func:`select_landmarks` picks the trained vertices.
LANDMARK_METHODS = ("random", "first", "fps")


def select_landmarks(n_vertices_or_mesh, fraction: float, seed=0, *, method: str = "random", device=None):
    """Split vertex indices into landmarks for training (Eq. 14) and held-out ones for evaluation.

    The paper uses 1% of the vertices as landmarks for FAUST (Sec. 6.2, Table 3) and measures the
    error on the correspondences not used in training.

    Methods
    -------
    ``"random"`` (default): a random subset (``seed``).
    ``"first"``: the first entries of the correspondence list, as the authors do (their ``read_corres``
    keeps ``c[:int(fraction * V)]`` of the FAUST ``.vts`` list, whose order spreads over the body). Here the
    list is the vertex order: for a marching-cubes mesh (the built-in figure) that order sweeps the grid,
    so the first entries are all at one end of the shape: faithful, but a poor choice for such meshes.
    ``"fps"``: farthest-point sampling over the vertex positions (needs a mesh): starting from a vertex
    chosen by ``seed``, each next landmark is the vertex farthest from those taken. Evenly spread and
    nested (a smaller share is a prefix of a larger one's sampling order), which a sweep over the share
    (Fig. 10) wants.

    Parameters
    ----------
    n_vertices_or_mesh : int or trimesh.Trimesh
        Number of vertices V (or a mesh, whose vertex count is used; ``"fps"`` needs the mesh).
    fraction : float in [0, 1]
        Share of the vertices used as landmarks: ``round(fraction * V)``, at least 1 when
        ``fraction > 0`` (the authors floor it; with 1% of a few thousand vertices the two differ by one).
    seed : int or torch.Generator
    method : str, one of :data:`LANDMARK_METHODS`

    Returns
    -------
    train_idx : (K,) int64 tensor, sorted
    heldout_idx : (V - K,) int64 tensor, sorted, disjoint from ``train_idx``
    """
    if method not in LANDMARK_METHODS:
        raise ValueError(f"method must be one of {list(LANDMARK_METHODS)}, got {method!r}")
    mesh = n_vertices_or_mesh if isinstance(n_vertices_or_mesh, trimesh.Trimesh) else None
    if mesh is not None:
        n_vertices = len(mesh.vertices)
    else:
        n_vertices = _check_count(n_vertices_or_mesh, "n_vertices")
        if method == "fps":
            raise ValueError("method='fps' needs the mesh (its vertex positions), got a vertex count")
    fraction = float(fraction)
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must lie in [0, 1], got {fraction}")
    k = round(fraction * n_vertices)
    if fraction > 0 and n_vertices > 0:
        k = max(k, 1)
    if method == "random":
        order = torch.randperm(n_vertices, generator=_generator(seed))
    elif method == "first":
        order = torch.arange(n_vertices)
    else:
        start = int(torch.randint(n_vertices, (1,), generator=_generator(seed))) if n_vertices else 0
        order = torch.as_tensor(farthest_point_order(np.asarray(mesh.vertices), k, start=start), dtype=torch.long)
        rest = torch.ones(n_vertices, dtype=torch.bool)
        rest[order] = False
        order = torch.cat([order, torch.nonzero(rest)[:, 0]])
    device = default_device() if device is None else torch.device(device)
    train = torch.sort(order[:k]).values
    held = torch.sort(order[k:]).values
    return train.to(device), held.to(device)


def farthest_point_order(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """The first ``k`` indices of a farthest-point sampling of ``points`` (V, d), from ``start``: (k,) int.

    Each next index maximises the distance to the nearest of those already taken (ties: the lowest index).
    """
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or not len(x):
        raise ValueError(f"points must be a non-empty (V, d) array, got shape {x.shape}")
    k = int(k)
    if not 0 <= k <= len(x):
        raise ValueError(f"k must be in [0, {len(x)}], got {k}")
    out = np.empty(k, dtype=np.int64)
    if k == 0:
        return out
    dist = np.full(len(x), np.inf)
    idx = int(start)
    for i in range(k):
        out[i] = idx
        dist = np.minimum(dist, ((x - x[idx]) ** 2).sum(1))
        idx = int(np.argmax(dist))
    return out


def project_to_surface(g, x: torch.Tensor, steps: int = 5, eps: float = 1e-12,
                       with_normals: bool = True):
    """Newton projection onto the zero level set: x <- x - g(x) grad g(x) / |grad g(x)|^2.

    For an exact SDF one step lands on the surface (up to rounding) wherever the closest point is
    unique; a few steps handle smooth unions and other near-SDFs. Points where ``|grad g|^2 < eps``
    are left where they are.

    Parameters
    ----------
    g : callable
        Implicit ``x (N, d) -> (N,)``, differentiable.
    x : (N, d) tensor
    steps : int
        Newton steps.
    with_normals : bool
        Evaluate the normals at the final points (one more gradient pass); else ``normals`` is None.

    Returns
    -------
    x : (N, d) tensor
        Projected points (detached), same dtype/device as the input.
    normals : (N, d) tensor
        ``grad g / |grad g|`` at the projected points (outward for negative-inside implicits). Where
        the gradient is undefined at the final point, the normal of the last iterate where it was
        defined; NaN if it never was.
    """
    if not isinstance(x, torch.Tensor) or x.dim() != 2:
        raise ValueError(f"x must be a tensor of shape (N, d), got "
                         f"{tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__}")
    x = x.detach().clone()
    normals = torch.full_like(x, float("nan"))
    for it in range(int(steps) + int(with_normals)):
        with torch.enable_grad():
            xr = x.requires_grad_(True)
            v = g(xr)
            (grad,) = torch.autograd.grad(v.sum(), xr)
        x, v = xr.detach(), v.detach()
        g2 = (grad * grad).sum(dim=1)
        # a gradient can be undefined exactly on the surface (e.g. sqrt of a squared distance at 0):
        # such points stay put and keep the normal of their previous iterate
        ok = torch.isfinite(grad).all(dim=1) & torch.isfinite(v) & (g2 > eps)
        normals = torch.where(ok[:, None], grad / g2.clamp_min(eps).sqrt()[:, None], normals)
        if it == int(steps):  # the extra pass only evaluates the normals at the final points
            break
        step = torch.where(ok, v / g2.clamp_min(eps), torch.zeros_like(v))             # (N,)
        x = x - step[:, None] * torch.where(ok[:, None], grad, torch.zeros_like(grad))
    return x, (normals if with_normals else None)


# ----------------------------------------------------------------------------------------- helpers


def _generator(seed) -> torch.Generator:
    if isinstance(seed, torch.Generator):
        if seed.device.type != "cpu":
            raise ValueError(f"seed must be an int or a CPU torch.Generator, got a generator on {seed.device}")
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an int or a torch.Generator, got {type(seed).__name__}")
    return torch.Generator().manual_seed(int(seed))


def _check_count(n, name) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {n!r}")
    return int(n)


def _is_shape(obj) -> bool:
    return all(hasattr(obj, a) for a in ("name", "dim", "implicit", "mesh", "polyline"))


def _sample_mesh(mesh: trimesh.Trimesh, n: int, gen: torch.Generator):
    if len(mesh.faces) == 0:
        raise ValueError("cannot sample the surface of an empty mesh (0 faces)")
    tri = torch.as_tensor(np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)])  # (F, 3, 3)
    cross = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3)
    area2 = torch.linalg.vector_norm(cross, dim=1)  # twice the areas
    if not torch.isfinite(area2).all() or float(area2.sum()) <= 0:
        raise ValueError("cannot sample a mesh with zero total area or non-finite vertices")
    face = _choose(area2, n, gen)  # (n,)
    r1, r2 = torch.rand(2, n, generator=gen, dtype=torch.float64)
    s = r1.sqrt()
    w = torch.stack([1.0 - s, s * (1.0 - r2), s * r2], dim=1)  # (n, 3) barycentric
    points = (w[:, :, None] * tri[face]).sum(dim=1)
    normals = cross[face] / area2[face, None]
    return points, normals, face


def _curve_segments(curves):
    if isinstance(curves, (np.ndarray, torch.Tensor)) and np.asarray(curves).ndim == 2:
        curves = [curves]
    if not isinstance(curves, (list, tuple)) or len(curves) == 0:
        raise TypeError("expected a Shape, a trimesh.Trimesh, an (M, 2) array or a non-empty list of "
                        f"(M_i, 2) arrays, got {type(curves).__name__}")
    starts, ends = [], []
    for i, c in enumerate(curves):
        c = np.asarray(c, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 2 or len(c) < 3:
            raise ValueError(f"curve {i}: expected a closed polyline of shape (M, 2) with M >= 3, got "
                             f"shape {c.shape}")
        if not np.isfinite(c).all():
            raise ValueError(f"curve {i}: contains NaN/inf coordinates")
        if not np.array_equal(c[0], c[-1]):
            c = np.concatenate([c, c[:1]])
        starts.append(c[:-1])
        ends.append(c[1:])
    return torch.as_tensor(np.concatenate(starts)), torch.as_tensor(np.concatenate(ends))


def _sample_curves(curves, n: int, gen: torch.Generator):
    a, b = _curve_segments(curves)  # (S, 2) each
    e = b - a
    length = torch.linalg.vector_norm(e, dim=1)
    if float(length.sum()) <= 0:
        raise ValueError("cannot sample curves of zero total length")
    seg = _choose(length, n, gen)
    u = torch.rand(n, generator=gen, dtype=torch.float64)
    points = a[seg] + u[:, None] * e[seg]
    normals = torch.stack([e[seg, 1], -e[seg, 0]], dim=1) / length[seg, None]  # right of the tangent
    return points, normals, seg


def _choose(weights: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """Indices drawn with probability proportional to ``weights`` (zero weights never drawn)."""
    cum = torch.cumsum(weights, dim=0)
    u = torch.rand(n, generator=gen, dtype=torch.float64) * cum[-1]
    return torch.searchsorted(cum, u, right=True).clamp_max(len(weights) - 1)
