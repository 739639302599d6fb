"""Evaluation of flows and morphs (Sec. 9): flow errors, surface distances, landmarks, topology.

* :func:`inversion_error` E_inv (Eq. 20) and :func:`group_error` E_group (Eq. 21), by Monte Carlo, for
  any model ``model(x, t0, t)`` (EFIS or a baseline);
* :func:`chamfer_distance`, :func:`hausdorff_distance` between point sets or meshes (Table 4);
* :func:`landmark_error`, the mean squared landmark error (Table 3);
* :func:`mean_curvature` of an implicit's level set, exact (autograd), and :func:`curvature_roughness`, the
  spread of the curvature over a surface (the imprint of a noisy canonical shape, Fig. 15);
* :func:`surface_topology`, the topology of one mesh component by component (components, the genus of
  each, boundary edges and loops); :func:`field_topology`, that of a field's zero set, meshed in a
  narrow band at a finer resolution, with every extra small piece checked by sampling it 8x finer; and :func:`volume_over_time`, :func:`topology_over_time`,
  :func:`assert_topology_constant` for mesh sequences (a flow cannot change topology, Sec. 10; the
  blend of Sec. 5.2 can).
"""
from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

__all__ = [
    "assert_topology_constant",
    "chamfer_distance",
    "field_topology",
    "group_error",
    "hausdorff_distance",
    "inversion_error",
    "correspondence_error",
    "sequence_distances",
    "landmark_error",
    "curvature_roughness",
    "mean_curvature",
    "surface_topology",
    "topology_over_time",
    "volume_over_time",
]


# ---------------------------------------------------------------------------------------- flow errors
def inversion_error(model, n: int = 5000, dim: int | None = None, bound: float = 1.0, seed: int = 0, *,
                    t0: float = 0.0, inverse: Callable | None = None, reduce: bool = True,
                    dtype=None, device=None):
    """E_inv, Eq. (20): E_{t, x} |phi^{-1}(phi(x, t), t) - x|^2, x ~ U[-bound, bound]^d, t ~ U[0, 1].

    For a flow, phi^{-1}(., t) = phi(., -t) from time t0 + t, so the default inverse is
    ``model(y, t0 + t, -t)``; that the two compose to the identity is then a property of the model.

    Parameters
    ----------
    model : callable ``model(x, t0, t)`` -> (N, d), x (N, d), t0 a float, t (N,) per-point times
    n : int, Monte Carlo samples (Table 2: 5000)
    dim : int, the dimension d (default ``model.dim``)
    bound : float
    seed : int, for the samples
    t0 : float, start time of phi
    inverse : callable ``inverse(y, t0, t)`` -> x with ``model(x, t0, t) = y``, optional
        For models that are not flows (e.g. Neural Flows, iResNet): their own inverse.
    reduce : bool, True: the mean (a float); False: the (n,) per-sample squared errors (for a std)
    dtype, device : of the samples (default: those of the model's parameters, else float32 / CPU)

    Returns
    -------
    float, or (n,) tensor
    """
    dim, dtype, device = _model_spec(model, dim, dtype, device)
    gen = torch.Generator().manual_seed(int(seed))
    x = _uniform(n, dim, bound, gen).to(device=device, dtype=dtype)
    t = torch.rand(n, generator=gen, dtype=torch.float64).to(device=device, dtype=dtype)
    inv = inverse if inverse is not None else (lambda y, s0, s: model(y, s0 + s, -s))
    with torch.no_grad():
        y = model(x, t0, t)
        back = inv(y, t0, t)
        err = (back - x).pow(2).sum(-1)
    return float(err.mean()) if reduce else err


def group_error(model, n: int = 5000, dim: int | None = None, bound: float = 1.0, seed: int = 0, *,
                t0: float = 0.0, reduce: bool = True, dtype=None, device=None):
    """E_group, Eq. (21): E |phi(phi(x, t), s) - phi(x, t + s)|^2 over s, t >= 0 with t + s <= 1.

    (t, s) is uniform on that triangle, x uniform in [-bound, bound]^d; phi(x, t) starts at time t0,
    so the outer step starts at t0 + t: ``model(model(x, t0, t), t0 + t, s)``.

    Parameters and returns as :func:`inversion_error`.
    """
    dim, dtype, device = _model_spec(model, dim, dtype, device)
    gen = torch.Generator().manual_seed(int(seed))
    x = _uniform(n, dim, bound, gen).to(device=device, dtype=dtype)
    u = torch.rand(n, 2, generator=gen, dtype=torch.float64)
    flip = u.sum(1) > 1                      # fold the unit square onto the triangle t + s <= 1
    u[flip] = 1.0 - u[flip]
    t, s = (u[:, 0].to(device=device, dtype=dtype), u[:, 1].to(device=device, dtype=dtype))
    with torch.no_grad():
        two_steps = model(model(x, t0, t), t0 + t, s)
        one_step = model(x, t0, t + s)
        err = (two_steps - one_step).pow(2).sum(-1)
    return float(err.mean()) if reduce else err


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


def landmark_error(pred, target, *, reduce: bool = True):
    """Mean squared landmark error (Table 3): mean_k |pred_k - target_k|^2.

    Parameters
    ----------
    pred : (K, d) advected landmarks, e.g. ``flow(x0_lm, 0., 1.)``
    target : (K, d) their known correspondences (held out of training, Sec. 9)
    reduce : bool, True: the mean (float); False: the (K,) squared errors (Table 3 also gives the std)

    Returns
    -------
    float, or (K,) ndarray
    """
    p, q = _points(pred, "pred"), _points(target, "target")
    if p.shape != q.shape:
        raise ValueError(f"pred and target must have the same shape, got {p.shape} and {q.shape}")
    err = ((p - q) ** 2).sum(-1)
    return float(err.mean()) if reduce else err


def correspondence_error(pred, target) -> dict:
    """Squared correspondence error over many points (Table 3): mean and deviation of |pred_k - target_k|^2.

    The paper's Table 3 reports the "average mean square error and deviation between target landmarks and
    advected landmarks" on the correspondences not used in training; we read it as the mean and the
    standard deviation over the points of the squared distance (:func:`landmark_error` per point).

    Parameters
    ----------
    pred, target : (K, d) arrays or tensors (e.g. the held-out vertices of S0 advected to t = 1, and the
        same vertices of S1)

    Returns
    -------
    dict with ``mean``, ``std``, ``max`` (of the squared errors), ``rms`` (sqrt of the mean, a length)
    and ``n`` (K)
    """
    err = landmark_error(pred, target, reduce=False)
    if not len(err):
        raise ValueError("correspondence_error: no points given")
    return {"mean": float(err.mean()), "std": float(err.std()), "max": float(err.max()),
            "rms": float(np.sqrt(err.mean())), "n": int(len(err))}


def sequence_distances(pred_meshes: Sequence, gt_meshes: Sequence, *, n_samples: int = 10000,
                       seed: int = 0) -> dict:
    """Chamfer and Hausdorff distances frame by frame (Table 4): "average deviation to the ground truth".

    Parameters
    ----------
    pred_meshes, gt_meshes : sequences of equal length of trimesh.Trimesh (or (N, d) point arrays)
    n_samples : surface samples per mesh (:func:`chamfer_distance`)

    Returns
    -------
    dict with ``chamfer`` and ``hausdorff`` ((T,) arrays), their means over the frames ``chamfer_mean``,
    ``hausdorff_mean``, and the paper's units ``chamfer_x1e3`` = 1e3 * chamfer_mean and
    ``hausdorff_x1e2`` = 1e2 * hausdorff_mean.
    """
    if len(pred_meshes) != len(gt_meshes) or not len(pred_meshes):
        raise ValueError(f"sequence_distances: expected two non-empty sequences of the same length, got "
                         f"{len(pred_meshes)} and {len(gt_meshes)}")
    ch, hd = np.empty(len(pred_meshes)), np.empty(len(pred_meshes))
    for i, (a, b) in enumerate(zip(pred_meshes, gt_meshes)):
        # one nearest-point query per frame for both: the same samples chamfer_distance and
        # hausdorff_distance draw with this seed, so the same values at half the cost
        d_ab, d_ba = _nearest(a, b, n_samples, seed + i)
        ch[i] = np.mean(d_ab ** 2) + np.mean(d_ba ** 2)
        hd[i] = max(d_ab.max(), d_ba.max())
    return {"chamfer": ch, "hausdorff": hd, "chamfer_mean": float(ch.mean()), "hausdorff_mean": float(hd.mean()),
            "chamfer_x1e3": float(1e3 * ch.mean()), "hausdorff_x1e2": float(1e2 * hd.mean())}


# ---------------------------------------------------------------------------------------- sequences
def volume_over_time(meshes: Sequence[trimesh.Trimesh]) -> np.ndarray:
    """Enclosed volume of each mesh of a sequence, (T,) (Eq. 16 drives it to stay constant).

    Raises ValueError for a mesh that is not watertight (its volume is undefined), naming its index.
    """
    out = []
    for k, m in enumerate(meshes):
        _check_mesh(m, k)
        if not m.is_watertight:
            raise ValueError(f"mesh {k} is not watertight, its volume is undefined (is the surface cut by "
                             "the meshing box? enlarge bound)")
        out.append(float(m.volume))
    return np.asarray(out)


def mean_curvature(g, x) -> torch.Tensor:
    """Mean curvature of the level set of ``g`` through each point: H = div(grad g / |grad g|) / (d - 1).

    Exact, by automatic differentiation (the gradient and the Hessian of g at x, d + 1 reverse passes):
    div(n) = (tr Hess g - n^T (Hess g) n) / |grad g| with n = grad g / |grad g|. In 3D, H is the mean
    (kappa_1 + kappa_2) / 2 of the principal curvatures (1 / R on a sphere of radius R, for g negative
    inside); in 2D the curvature of the curve. Independent of any mesh, so it measures the surface of a
    field, not the marching-cubes grid.

    Parameters
    ----------
    g : callable, (N, d) -> (N,), twice differentiable (an implicit, or ``field.at(t)``).
    x : (N, d) tensor or array; points on (or near) the level set.

    Returns
    -------
    (N,) tensor, detached, in the dtype of ``x``. NaN where grad g = 0.
    """
    from efis_nb.editing import _grad_hessian

    x = torch.as_tensor(x)
    if x.dim() != 2 or not x.is_floating_point() or x.shape[1] not in (2, 3):
        raise ValueError(f"mean_curvature: expected floating points (N, 2) or (N, 3), given "
                         f"{tuple(x.shape)} {x.dtype}")
    with torch.enable_grad():
        grad, hess = _grad_hessian(g, x.detach())
    grad, hess = grad.detach(), hess.detach()
    norm = torch.linalg.vector_norm(grad, dim=1)
    n = grad / norm[:, None]
    div = (torch.diagonal(hess, dim1=1, dim2=2).sum(1) - torch.einsum("ni,nij,nj->n", n, hess, n)) / norm
    return div / (x.shape[1] - 1)


def curvature_roughness(g, mesh: trimesh.Trimesh, *, n: int = 2000, seed: int = 0) -> float:
    """Spread of the mean curvature over a surface: the standard deviation of H (:func:`mean_curvature`)
    at ``n`` points sampled uniformly by area on ``mesh`` and Newton-projected onto g = 0.

    ``mesh`` is only where the points start (e.g. the marching-cubes mesh of g); H is g's own. Bumps of
    amplitude a and wavelength L add about a (2 pi / L)^2 / sqrt(2) to it, so it shows the oscillations that
    a noisy canonical shape leaves mid-way in a composed morph (Fig. 15). Points where H is not finite
    (grad g = 0) are left out.
    """
    from efis_nb.sampling import project_to_surface

    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise TypeError(f"curvature_roughness: expected a trimesh.Trimesh with faces, given {type(mesh).__name__}")
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    x0 = torch.as_tensor(np.asarray(pts))
    try:
        dtype = next(iter(g.parameters())).dtype
    except (AttributeError, StopIteration):
        dtype = x0.dtype
    x, _ = project_to_surface(g, x0.to(dtype), steps=5, with_normals=False)
    h = mean_curvature(g, x)
    h = h[torch.isfinite(h)]
    if h.numel() < 2:
        raise ValueError(f"curvature_roughness: the curvature is finite at {h.numel()} of {n} points")
    return float(h.std())


def surface_topology(mesh: trimesh.Trimesh) -> dict:
    """The topology of a triangle mesh, component by component (not a sum).

    Duplicate vertices are merged first (marching cubes may leave them). For each connected component
    with chi = V - E + F and b boundary loops, genus = (2 - chi - b) / 2 (a closed sphere 0, a torus 1;
    a disc, cut from a sphere: 0 with one loop).

    Returns
    -------
    dict with ``components`` (int), ``genus`` (list, one per component, largest component by faces
    first), ``faces`` (list, faces per component), ``boundary_edges`` (int; 0 for a closed surface),
    ``boundary_loops`` (list per component), ``nonmanifold_edges`` (edges of more than two faces) and
    ``closed`` (no boundary and no non-manifold edge). An empty mesh has 0 components.
    """
    _check_mesh(mesh, 0)
    out = {"components": 0, "genus": [], "faces": [], "boundary_edges": 0, "boundary_loops": [],
           "nonmanifold_edges": 0, "closed": True}
    if len(mesh.faces) == 0:
        return out
    m = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=True)      # merge duplicates
    # trimesh's split would fill small holes (repair=True by default): split without repair
    comps = sorted(m.split(only_watertight=False, repair=False), key=lambda c: len(c.faces), reverse=True)
    for c in comps:
        edges = np.sort(c.edges, axis=1)
        uniq, counts = np.unique(edges, axis=0, return_counts=True)
        open_edges = uniq[counts == 1]
        loops = 0
        if len(open_edges):
            g = trimesh.graph.connected_components(open_edges, min_len=1)
            loops = len(g)
        chi = len(c.vertices) - len(counts) + len(c.faces)
        out["genus"].append(int((2 - chi - loops) // 2))
        out["faces"].append(int(len(c.faces)))
        out["boundary_loops"].append(int(loops))
        out["boundary_edges"] += int(len(open_edges))
        out["nonmanifold_edges"] += int((counts > 2).sum())
    out["components"] = len(comps)
    out["closed"] = out["boundary_edges"] == 0 and out["nonmanifold_edges"] == 0
    return out


def field_topology(field, grid=None, *, res: int = 64, bound: float = 1.2, refine: int = 0, band: float = 3.0,
                   verify: int = 8, max_piece_faces: int = 200, level: float = 0.0) -> dict:
    """The topology of the zero set of a 3D field, with sampling artifacts told from real pieces.

    Marching cubes sees a part of the surface thinner than a grid cell (a thin sheet, or a narrow gap
    between two parts) only at the nodes that happen to fall inside it: a lone node inside a thin part,
    or a lone outside node in a narrow gap, becomes an extra closed piece of 8 faces that the field
    does not have. Two measures against it, both reported:

    1. ``refine`` halvings of the grid spacing in a narrow band around the zero level
       (:func:`efis_nb.meshing.refine_grid`): the mesh is that of res (res - 1) 2^refine + 1 at the cost
       of the band (refine 2: res 64 -> 253);
    2. every extra closed mesh component (not the largest) of at most ``max_piece_faces`` faces is
       checked: the grid nodes it encloses (inside nodes when its volume is positive, outside nodes when
       it bounds a bubble of outside) are sampled again ``verify`` times finer in a window of 2 cells
       (then 4) around it, and the piece is *joined* when there they connect, through samples of the same sign
       (6-connected), to nodes of the largest 6-connected set of that sign on the grid: it is then a
       feature thinner than a cell of the main body or of the outside, not a piece of the zero set.
       A piece that stays separate, or is larger, stays a component: nothing is dropped unchecked.

    Parameters
    ----------
    field : callable x (N, 3) -> (N,)
    grid : optional (res, res, res) values of ``field`` on :func:`efis_nb.meshing.evaluate_grid`'s nodes
        (evaluated when None)
    res, bound : the grid (when ``grid`` is None) and its box [-bound, bound]^3
    refine, band : narrow-band halvings and band width in cells (``meshing.refine_grid``)
    verify : how many times finer the pieces are sampled (0: no check)
    max_piece_faces, level : the largest piece checked; the iso-value

    Returns
    -------
    dict: the :func:`surface_topology` of the mesh (``components``, ``genus``, ``faces``...), ``res`` (the
    resolution meshed), ``band`` (the stats of ``refine_grid``, when refining), ``pieces_checked``,
    ``pieces_joined`` (list of ``{"faces": int, "inside": bool, "at": [x, y, z]}``) and
    ``components_checked`` = ``components`` - joined pieces, with ``genus_checked`` the genus of those.
    """
    from scipy import ndimage

    from efis_nb import meshing
    if grid is None:
        grid = meshing.evaluate_grid(field, res, bound, progress=False)
    grid = np.asarray(grid)
    extra = {}
    if refine:
        grid, extra["band"] = meshing.refine_grid(field, grid, bound, refine, band=band, level=level,
                                                  progress=False)
    R = grid.shape[0]
    h = 2.0 * bound / (R - 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")      # an empty or cut frame is reported by its topology
        mesh = meshing.extract_mesh(grid, bound=bound, level=level, allow_empty=True)
    out = {**surface_topology(mesh), "res": int(R), **extra}
    joined, checked, keep = [], 0, list(range(out["components"]))
    if verify and out["components"] > 1:
        m = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=True)
        comps = sorted(m.split(only_watertight=False, repair=False), key=lambda c: len(c.faces), reverse=True)
        labels = {}
        for k, c in enumerate(comps[1:], start=1):
            if len(c.faces) > max_piece_faces or not c.is_watertight:
                continue
            checked += 1
            inside = bool(c.volume > 0)              # outward normals: a positive volume encloses inside nodes
            seeds = _enclosed_nodes(grid, c.vertices, bound, h, level, inside)
            if not len(seeds):
                continue
            if inside not in labels:
                labels[inside] = ndimage.label(grid < level if inside else grid >= level)[0]
            lab = labels[inside]
            main = int(np.argmax(np.bincount(lab.reshape(-1))[1:])) + 1
            if _piece_joins(field, lab, main, seeds, bound, h, int(verify), level, inside):
                joined.append({"faces": int(len(c.faces)), "inside": inside,
                               "at": [round(float(x), 4) for x in np.asarray(c.vertices).mean(0)]})
                keep.remove(k)
    out.update(pieces_checked=checked, pieces_joined=joined, components_checked=len(keep),
               genus_checked=[out["genus"][k] for k in keep])
    return out


def _enclosed_nodes(grid, vertices, bound, h, level, inside) -> np.ndarray:
    """The grid nodes of the given sign at the ends of the grid edges that a piece's vertices lie on."""
    R = grid.shape[0]
    u = (np.asarray(vertices) + bound) / h                           # node units
    lo = np.clip(np.floor(u + 1e-9).astype(np.int64), 0, R - 1)
    ends = [lo]
    for a in range(3):                                               # the edge's other end along its axis
        e = lo.copy()
        e[:, a] = np.minimum(e[:, a] + 1, R - 1)
        ends.append(e)
    nodes = np.unique(np.concatenate(ends), axis=0)
    v = grid[tuple(nodes.T)]
    return nodes[(v < level) if inside else (v >= level)]


def _piece_joins(field, labels, main, seeds, bound, h, verify, level, inside) -> bool:
    """Whether ``seeds`` connect to ``main``-set nodes through same-sign samples ``verify`` times finer, in
    a window of 2, then 4 cells around them."""
    if (labels[tuple(seeds.T)] == main).any():
        return True                                                  # already connected on the grid itself
    return any(_joins_in_window(field, labels, main, seeds, bound, h, verify, level, inside, cells)
               for cells in (2, 4))


def _joins_in_window(field, labels, main, seeds, bound, h, verify, level, inside, cells) -> bool:
    from scipy import ndimage

    from efis_nb.meshing import _resolve_device_dtype
    R = labels.shape[0]
    lo, hi = seeds.min(0) - cells, seeds.max(0) + cells              # a window of ``cells`` around the piece
    axes = [np.arange(a * verify, b * verify + 1) / verify for a, b in zip(lo, hi)]   # in node units
    idx = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    device, dtype = _resolve_device_dtype(field, None, None)          # as the grid was evaluated
    x = torch.as_tensor((-bound + idx * h).reshape(-1, 3), dtype=dtype, device=device)
    with torch.no_grad():
        v = field(x).reshape(-1).double().cpu().numpy().reshape(idx.shape[:3])
    fine = ndimage.label(v < level if inside else v >= level)[0]
    node = np.rint(idx).astype(np.int64)
    at_node = np.all(np.abs(idx - node) < 1e-9, axis=-1) & np.all((node >= 0) & (node < R), axis=-1)
    lab_at = np.zeros(idx.shape[:3], dtype=labels.dtype)
    lab_at[at_node] = labels[tuple(node[at_node].T)]
    seed_at = np.zeros(idx.shape[:3], dtype=bool)
    s = (seeds - lo) * verify
    seed_at[tuple(s.T)] = True
    piece = set(np.unique(fine[seed_at])) - {0}
    return bool(piece & (set(np.unique(fine[lab_at == main])) - {0}))


def topology_over_time(meshes: Sequence[trimesh.Trimesh]) -> list[tuple[int, int]]:
    """(components, genus) of each mesh of a sequence.

    Genus from the Euler characteristic, component by component: a closed orientable surface with
    chi = V - E + F has genus (2 - chi) / 2; the genus reported is the sum over components (a sphere
    and a torus: (2, 1)). Duplicate vertices are merged first, as marching cubes may leave them.

    Raises ValueError (naming the index) for a mesh with boundary edges, for which this formula
    does not give the genus.
    """
    out = []
    for k, m in enumerate(meshes):
        _check_mesh(m, k)
        if len(m.faces) == 0:
            out.append((0, 0))
            continue
        m = trimesh.Trimesh(vertices=m.vertices, faces=m.faces, process=True)     # merge duplicates
        comps = m.split(only_watertight=False, repair=False)   # trimesh's default would fill holes
        genus = 0
        for c in comps:
            edges = np.sort(c.edges, axis=1)
            _, counts = np.unique(edges, axis=0, return_counts=True)
            if (counts != 2).any():
                raise ValueError(f"mesh {k} is not a closed manifold surface ({int((counts == 1).sum())} "
                                 f"boundary and {int((counts > 2).sum())} non-manifold edges): its genus is "
                                 "undefined (is the surface cut by the meshing box? enlarge bound)")
            chi = len(c.vertices) - len(counts) + len(c.faces)
            genus += (2 - chi) // 2
        out.append((len(comps), int(genus)))
    return out


def assert_topology_constant(meshes: Sequence[trimesh.Trimesh], times: Sequence[float] | None = None) -> None:
    """Raise AssertionError when (components, genus) changes along a sequence, naming where.

    Parameters
    ----------
    meshes : sequence of trimesh.Trimesh
    times : optional times of the meshes, quoted in the message
    """
    topo = topology_over_time(meshes)
    for k in range(1, len(topo)):
        if topo[k] != topo[k - 1]:
            when = "" if times is None else f" (t = {float(times[k - 1]):g} -> {float(times[k]):g})"
            raise AssertionError(
                f"topology changes between mesh {k - 1} and mesh {k}{when}: (components, genus) "
                f"{topo[k - 1]} -> {topo[k]}; full sequence: {topo}")


# ---------------------------------------------------------------------------------------- helpers
def _model_spec(model, dim, dtype, device):
    params = [p for p in model.parameters() if p.is_floating_point()] if isinstance(model, torch.nn.Module) else []
    if dim is None:
        dim = getattr(model, "dim", None)
        if dim is None:
            raise ValueError("dim is needed for a model without a .dim attribute")
    dtype = dtype if dtype is not None else (params[0].dtype if params else torch.float32)
    device = device if device is not None else (params[0].device if params else torch.device("cpu"))
    return int(dim), dtype, device


def _uniform(n: int, dim: int, bound: float, gen: torch.Generator) -> torch.Tensor:
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    return (2.0 * torch.rand(int(n), dim, generator=gen, dtype=torch.float64) - 1.0) * float(bound)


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
