"""From implicit fields to meshes and curves: chunked grid evaluation, marching cubes, contours, export.

The reconstruction of a zero level set (Sec. 9: the morph at time t is the zero level set of
f0(., t), f1(., t) or their blend, Sec. 5.2) is done the way the authors do it: evaluate the field on a
regular grid over ``[-bound, bound]^d`` (``bound = 1.2`` by default, resolution 128 in the paper) and run
scikit-image's marching cubes (3D) or marching squares (2D) at level 0.

Grid convention (used everywhere in this module)
------------------------------------------------
For resolution ``res`` the grid has ``res`` nodes per axis at

    x_i = -bound + 2 * bound * i / (res - 1),    i = 0, ..., res - 1,

computed as ``bound * (2 i - (res - 1)) / (res - 1)`` from *integer* indices, so that the corners are
exactly ``-bound`` and ``bound``, the centre node (odd ``res``) is exactly 0 and the grid is exactly
symmetric. ``grid[i, j, k]`` is the field at ``(x_i, x_j, x_k)`` ("ij" indexing: axis 0 is x). The
authors' code divides integer indices with true division on a flattened index, which shears sample
positions by up to a voxel; here every node is rebuilt from its own integer index per chunk.

Sign convention: fields are negative inside. Meshes come out with outward normals (the gradient
direction of the field), 2D contours are oriented with the inside on their left (counter-clockwise
around solid regions, clockwise around holes).
"""
from __future__ import annotations

import os
import warnings
from collections.abc import Callable

import numpy as np
import torch
import trimesh
from skimage import measure
from tqdm.auto import tqdm

from efis_nb.util.atomic import atomic_write
from efis_nb.util.device import default_device, progress_disabled

__all__ = [
    "evaluate_grid",
    "export_ply",
    "extract_contours",
    "extract_mesh",
    "grid_coordinates",
    "refine_grid",
    "seeded_grid",
]

Field = Callable[[torch.Tensor], torch.Tensor]


def grid_coordinates(res: int, bound: float = 1.2, dtype=np.float64) -> np.ndarray:
    """The node coordinates ``x_i = -bound + 2 bound i / (res - 1)`` of one grid axis.

    Parameters
    ----------
    res : int
        Number of nodes per axis, at least 2.
    bound : float
        Half-width of the box ``[-bound, bound]``.

    Returns
    -------
    x : (res,) ndarray
        Exactly ``-bound`` at ``i = 0``, ``bound`` at ``i = res - 1``, 0 at the centre of an odd grid.
    """
    res = _check_res(res)
    bound = _check_bound(bound)
    i = np.arange(res, dtype=np.int64)
    # integer numerator -> one correctly rounded division -> exact ends, centre and symmetry
    return (bound * ((2 * i - (res - 1)) / (res - 1))).astype(dtype)


def evaluate_grid(
    field: Field,
    res: int,
    bound: float = 1.2,
    dim: int = 3,
    chunk: int = 65536,
    device=None,
    dtype=None,
    progress: bool | None = None,
) -> np.ndarray:
    """Evaluate ``field`` on the regular grid ``{x_i}^dim`` over ``[-bound, bound]^dim``.

    The grid is never materialised as points: each chunk of flat node indices is unravelled into
    integer (i, j, k) and mapped to coordinates by table look-up, so memory is ``O(chunk * dim)`` plus
    the output array. Evaluation runs under ``torch.no_grad()``.

    Parameters
    ----------
    field : callable
        ``field(x)`` with x (N, dim) -> (N,) or (N, 1) values (an implicit, or a lambda over a
        space-time field at a fixed t).
    res : int
        Nodes per axis (at least 2).
    bound : float
        Half-width of the box.
    dim : int
        2 or 3.
    chunk : int
        Points per field call.
    device, dtype
        Where and in which precision to evaluate. Default device: that of the field's parameters or
        buffers when it is a ``torch.nn.Module`` that has any, else ``default_device()``. Default
        dtype: that of its floating parameters, else float32.
    progress : bool, optional
        Show a progress bar. Default: only for grids of more than 16 chunks, and never when
        ``$EFIS_PROGRESS=0``.

    Returns
    -------
    grid : ndarray, shape ``(res,) * dim``
        ``grid[i, j(, k)] = field((x_i, x_j(, x_k)))``, float32 (float64 when ``dtype`` is float64).

    Raises
    ------
    ValueError
        For a bad ``res``/``dim``/``chunk``, a field output of the wrong shape, or NaN/inf values.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")
    if not callable(field):
        raise TypeError(f"field must be a callable x (N, {dim}) -> (N,), got {type(field).__name__}")
    res = _check_res(res)
    if int(chunk) < 1:
        raise ValueError(f"chunk must be a positive number of points, got {chunk!r}")
    chunk = int(chunk)
    device, dtype = _resolve_device_dtype(field, device, dtype)
    axis = torch.as_tensor(grid_coordinates(res, bound), dtype=dtype, device=device)  # (res,)

    total = res**dim
    out = np.empty(total, dtype=np.float64 if dtype == torch.float64 else np.float32)
    starts = range(0, total, chunk)
    if progress is None:
        progress = len(starts) > 16
    bar = tqdm(starts, desc="grid", unit="chunk", disable=(not progress) or progress_disabled(),
               leave=False)
    with torch.no_grad():
        for start in bar:
            stop = min(start + chunk, total)
            flat = torch.arange(start, stop, dtype=torch.int64, device=device)  # (n,)
            idx = []
            for _ in range(dim):  # unravel, last axis fastest (C order)
                idx.append(flat % res)
                flat = torch.div(flat, res, rounding_mode="floor")
            x = torch.stack([axis[i] for i in reversed(idx)], dim=1)  # (n, dim)
            values = field_values(field, x)
            out[start:stop] = values.detach().to("cpu", torch.float64 if dtype == torch.float64
                                                 else torch.float32).numpy()
    grid = out.reshape((res,) * dim)
    _check_finite(grid, res, bound)
    return grid


def refine_grid(field: Field, grid, bound: float = 1.2, levels: int = 1, *, band: float = 3.0,
                level: float = 0.0, chunk: int = 65536, device=None, dtype=None, progress: bool | None = None):
    """A finer grid of ``field`` evaluated only near the ``level`` set (a narrow band), from a coarse grid.

    Each of ``levels`` halvings of the grid spacing h keeps the nodes of the previous grid and evaluates
    ``field`` at the new nodes of the *band cells* only: the cells whose 8 corners change sign or have
    |f - level| < ``band`` * h at some corner. Every other node gets the trilinear interpolation of its
    coarse cell's corners, which has the sign of those corners. So a grid of res R becomes one of res
    (R - 1) 2^levels + 1 over the same box, at the cost of the band (about 10% of the cells of a real
    mesh's frame at band 3) instead of the whole finer grid, and marching cubes of the result is the mesh
    the full finer grid would give wherever the assumption below holds.

    What it can miss (stated, not hidden): a zero-level piece inside a cell that is not in the band. By
    the distance from any point of a cell to its nearest corner (<= sqrt(3) h / 2) that needs the field
    to change faster than ``2 band / sqrt(3)`` per unit length (3.46 at band 3; an SDF has slope 1, an
    SDF pulled back by a flow has the flow's local stretch). The largest slope seen between neighbouring
    evaluated nodes is returned (``stats["max_slope"]``); a warning says when it exceeds that bound.

    Parameters
    ----------
    field : callable x (N, 3) -> (N,), as for :func:`evaluate_grid`
    grid : (R, R, R) ndarray, the field at :func:`evaluate_grid`'s nodes over [-bound, bound]^3
    bound, levels, band, level : the box, the number of halvings (>= 1), the band width in cells, the iso-value
    chunk, device, dtype, progress : as for :func:`evaluate_grid` (progress: a bar over the band's chunks)

    Returns
    -------
    fine : ((R - 1) 2^levels + 1,)^3 ndarray, same dtype as ``grid``
    stats : dict with ``res``, ``evaluated`` (field evaluations per level), ``band_cells`` (fraction of
        each level's cells refined) and ``max_slope``
    """
    grid = np.asarray(grid)
    if grid.ndim != 3 or len(set(grid.shape)) != 1 or grid.shape[0] < 2:
        raise ValueError(f"refine_grid: expected a cubic 3D grid (R, R, R), got shape {grid.shape}")
    if isinstance(levels, bool) or int(levels) != levels or int(levels) < 1:
        raise ValueError(f"refine_grid: levels must be an integer >= 1, got {levels!r}")
    if not band > 0:
        raise ValueError(f"refine_grid: band must be a positive number of cells, got {band!r}")
    bound = _check_bound(bound)
    _check_finite(grid, grid.shape[0], bound)
    device, dtype = _resolve_device_dtype(field, device, dtype)
    G = grid.astype(np.float64 if dtype == torch.float64 else np.float32)
    exact = np.ones(G.shape, dtype=bool)
    stats = {"evaluated": [], "band_cells": [], "max_slope": _max_slope(G, exact, 2.0 * bound / (G.shape[0] - 1))}
    for _ in range(int(levels)):
        R = G.shape[0]
        h = 2.0 * bound / (R - 1)
        cells = _band_cells(G, level, band * h)
        Rf = 2 * (R - 1) + 1
        G, exact = _upsample2(G), _upsample2_exact(exact)
        todo = np.zeros(G.shape, dtype=bool)
        for a in range(3):   # the 27 nodes of each band cell at the finer level
            for b in range(3):
                for c in range(3):
                    todo[a:a + 2 * (R - 1):2, b:b + 2 * (R - 1):2, c:c + 2 * (R - 1):2] |= cells
        todo &= ~exact
        flat = np.flatnonzero(todo)
        axis = torch.as_tensor(grid_coordinates(Rf, bound), dtype=dtype, device=device)
        starts = range(0, len(flat), chunk)
        bar = tqdm(starts, desc=f"band {Rf}", unit="chunk", leave=False,
                   disable=(not (len(starts) > 16 if progress is None else progress)) or progress_disabled())
        values = np.empty(len(flat), dtype=G.dtype)
        with torch.no_grad():
            for start in bar:
                i, j, k = np.unravel_index(flat[start:start + chunk], G.shape)
                x = torch.stack([axis[torch.as_tensor(i, device=device)], axis[torch.as_tensor(j, device=device)],
                                 axis[torch.as_tensor(k, device=device)]], dim=1)
                v = field_values(field, x)
                values[start:start + len(i)] = v.detach().to("cpu", torch.float64 if dtype == torch.float64
                                                             else torch.float32).numpy()
        G.reshape(-1)[flat] = values
        exact.reshape(-1)[flat] = True
        stats["evaluated"].append(int(len(flat)))
        stats["band_cells"].append(float(cells.mean()))
        stats["max_slope"] = max(stats["max_slope"], _max_slope(G, exact, 2.0 * bound / (Rf - 1)))
    _check_finite(G, G.shape[0], bound)
    stats["res"] = int(G.shape[0])
    if stats["max_slope"] > 2.0 * band / np.sqrt(3.0):
        warnings.warn(f"refine_grid: the field's slope reaches {stats['max_slope']:.3g} between neighbouring "
                      f"nodes, above {2.0 * band / np.sqrt(3.0):.3g} = 2 band / sqrt(3), the slope up to which "
                      f"the band (band = {band:g} cells) provably holds every zero-level piece: raise band",
                      stacklevel=2)
    return G, stats


def seeded_grid(field: Field, seeds, res: int, bound: float = 1.2, *, radius: int = 2, level: float = 0.0,
                chunk: int = 8192, max_rounds: int = 6, device=None, dtype=None):
    """The grid of :func:`evaluate_grid`, with ``field`` evaluated only near points known to lie on its level set.

    When points on the level set are known beforehand (the frame of a morph's forward field at time t is
    the source surface carried by the flow, phi((S0, 0), t), so advecting samples of S0 gives them,
    :func:`efis_nb.morphing.fields.frame_seeds`), the field is evaluated at the nodes within ``radius`` cells
    of the cells that hold a seed, not at all res^3 nodes. Every other node gets the sign of its region:

    1. the nodes not evaluated form regions (6-connected); each region's sign is read from the evaluated
       nodes next to it;
    2. a region next to evaluated nodes of *both* signs is crossed by the level set away from the seeds (a
       gap between seeds, or a piece they miss): the band is widened there by ``radius`` cells and step 1
       is repeated, at most ``max_rounds`` times, after which such regions are evaluated in full;
    3. a region with no evaluated neighbour (no seed at all) is evaluated in full.

    So every grid edge that the level set crosses has exact values at both ends, and marching cubes gives
    the mesh of the full grid, unless a closed piece of the level set lies wholly inside a region that
    no seed comes near (a bubble the seeds do not know of: for a morph's frame, a spurious zero of the
    fitted g0 away from its mesh, which the fit's own check looks for). The value written at the nodes
    not evaluated is their region's sign times a magnitude larger than any evaluated one.

    Parameters
    ----------
    field : callable x (N, 3) -> (N,)
    seeds : (M, 3) points on or near the level set (those outside the box are ignored)
    res, bound : the grid, as for :func:`evaluate_grid`
    radius : band half-width in cells around the seeds' cells
    level : the iso-value
    chunk, device, dtype : as for :func:`evaluate_grid` (small chunks are faster for a flow on a CPU)
    max_rounds : widenings of the band before the regions still crossed are evaluated in full

    Returns
    -------
    grid : (res, res, res) ndarray
    stats : dict with ``evaluated`` (field evaluations), ``fraction`` (of res^3) and ``rounds``
    """
    from scipy import ndimage
    res = _check_res(res)
    bound = _check_bound(bound)
    seeds = np.asarray(seeds, dtype=np.float64)
    if seeds.ndim != 2 or seeds.shape[1] != 3:
        raise ValueError(f"seeded_grid: expected seeds of shape (M, 3), got {seeds.shape}")
    if not np.isfinite(seeds).all():
        raise ValueError(f"seeded_grid: {int((~np.isfinite(seeds)).any(1).sum())} seeds are NaN or infinite")
    if isinstance(radius, bool) or int(radius) != radius or radius < 0:
        raise ValueError(f"seeded_grid: radius must be an int >= 0 (cells), got {radius!r}")
    device, dtype = _resolve_device_dtype(field, device, dtype)
    h = 2.0 * bound / (res - 1)
    axis = torch.as_tensor(grid_coordinates(res, bound), dtype=dtype, device=device)
    G = np.zeros((res,) * 3, dtype=np.float64 if dtype == torch.float64 else np.float32)
    exact = np.zeros(G.shape, dtype=bool)
    cube = ndimage.generate_binary_structure(3, 3)
    inside = seeds[np.all(np.abs(seeds) <= bound, axis=1)]
    cells = np.clip(np.floor((inside + bound) / h).astype(np.int64), 0, res - 2)
    todo = np.zeros(G.shape, dtype=bool)
    for off in np.ndindex(2, 2, 2):                    # the 8 corners of every seed's cell
        todo[tuple((cells + np.asarray(off)).T)] = True
    if radius and todo.any():
        todo = ndimage.binary_dilation(todo, cube, iterations=int(radius))
    count = 0

    def evaluate(mask):
        nonlocal count
        idx = np.argwhere(mask & ~exact)
        with torch.no_grad():
            for s in range(0, len(idx), chunk):
                part = torch.as_tensor(idx[s:s + chunk], device=device)
                v = field_values(field, axis[part])
                G[tuple(idx[s:s + chunk].T)] = v.detach().to("cpu", torch.float64).numpy()
        exact[tuple(idx.T)] = True
        count += len(idx)

    rounds = 0
    while True:
        evaluate(todo)
        rounds += 1
        free = ~exact
        if not free.any():
            break
        labels, n = ndimage.label(free)
        pos, neg = np.zeros(n + 1, np.int64), np.zeros(n + 1, np.int64)
        for a in range(3):                             # the evaluated neighbours of every free node
            for lo, hi in ((slice(0, -1), slice(1, None)), (slice(1, None), slice(0, -1))):
                sa = tuple(lo if b == a else slice(None) for b in range(3))
                sb = tuple(hi if b == a else slice(None) for b in range(3))
                pair = (labels[sa] > 0) & exact[sb]
                lab, val = labels[sa][pair], G[sb][pair]
                pos += np.bincount(lab[val >= level], minlength=n + 1)
                neg += np.bincount(lab[val < level], minlength=n + 1)
        crossed = (pos > 0) & (neg > 0)
        unknown = (pos == 0) & (neg == 0)
        crossed[0] = unknown[0] = False
        if not crossed.any() and not unknown.any():
            fill = max(float(np.abs(G[exact] - level).max()) if exact.any() else 0.0, (radius + 1) * h)
            sign = np.where(pos > 0, 1.0, -1.0)
            G[free] = level + sign[labels[free]] * fill
            break
        full = np.isin(labels, np.flatnonzero(unknown | (crossed if rounds >= max_rounds else False)))
        grow = np.isin(labels, np.flatnonzero(crossed)) if rounds < max_rounds else np.zeros_like(full)
        if grow.any():
            grow &= ndimage.binary_dilation(exact, cube, iterations=max(int(radius), 1))
        todo = full | grow
    _check_finite(G, res, bound)
    return G, {"evaluated": int(count), "fraction": count / res ** 3, "rounds": rounds}


def field_values(field: Field, x: torch.Tensor) -> torch.Tensor:
    """``field(x)`` for (n, d) points, as (n,) values ((n, 1) outputs squeezed); refuses anything else.

    The one place the grid evaluators (:func:`evaluate_grid`, :func:`refine_grid`, :func:`efis_nb.viz.frames3d.band_grid`)
    check a field's output.
    """
    v = field(x)
    if not isinstance(v, torch.Tensor):
        raise TypeError(f"field must return a torch.Tensor, got {type(v).__name__}")
    if v.dim() == 2 and v.shape[1] == 1:
        v = v[:, 0]
    n, d = x.shape
    if v.shape != (n,):
        raise ValueError(f"field must map x of shape ({n}, {d}) to ({n},) or ({n}, 1) values, "
                         f"got shape {tuple(v.shape)}")
    return v


def _band_cells(G: np.ndarray, level: float, width: float) -> np.ndarray:
    """(R-1)^3 mask of the cells whose corners change sign or come within ``width`` of ``level``."""
    n = G.shape[0] - 1
    corners = [G[a:a + n, b:b + n, c:c + n] for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    near = np.zeros((n, n, n), dtype=bool)
    below, above = np.zeros_like(near), np.zeros_like(near)
    for v in corners:
        near |= np.abs(v - level) < width
        below |= v < level
        above |= v >= level
    return near | (below & above)


def _upsample2(G: np.ndarray) -> np.ndarray:
    """Trilinear interpolation at the nodes of the grid of half the spacing (old nodes kept exactly)."""
    for axis in range(3):
        G = np.moveaxis(G, axis, 0)
        out = np.empty((2 * G.shape[0] - 1, *G.shape[1:]), dtype=G.dtype)
        out[0::2] = G
        out[1::2] = 0.5 * (G[:-1] + G[1:])
        G = np.moveaxis(out, 0, axis)
    return np.ascontiguousarray(G)


def _upsample2_exact(E: np.ndarray) -> np.ndarray:
    out = np.zeros(tuple(2 * n - 1 for n in E.shape), dtype=bool)
    out[0::2, 0::2, 0::2] = E
    return out


def _max_slope(G: np.ndarray, exact: np.ndarray, h: float) -> float:
    """Largest |f(a) - f(b)| / h over neighbouring nodes a, b that were both evaluated."""
    top = 0.0
    for axis in range(3):
        d = np.abs(np.diff(G, axis=axis))
        both = np.logical_and(np.delete(exact, -1, axis=axis), np.delete(exact, 0, axis=axis))
        if both.any():
            top = max(top, float(d[both].max()) / h)
    return top


def extract_mesh(
    field_or_grid,
    res: int = 128,
    bound: float = 1.2,
    level: float = 0.0,
    allow_empty: bool = False,
    chunk: int = 65536,
    device=None,
    dtype=None,
    progress: bool | None = None,
) -> trimesh.Trimesh:
    """Marching cubes of the ``level`` set of a 3D field, as a mesh in world coordinates.

    Parameters
    ----------
    field_or_grid : callable or ndarray / tensor (n0, n1, n2)
        A field ``x (N, 3) -> (N,)`` (evaluated with :func:`evaluate_grid` at ``res``), or grid values
        laid out as :func:`evaluate_grid` returns them (then ``res`` is ignored; each axis
        ``a`` spans ``[-bound, bound]`` with ``n_a`` nodes).
    res : int
        Grid nodes per axis for a callable (paper: 128).
    bound : float
        The grid covers ``[-bound, bound]^3`` (paper: 1.2).
    level : float
        Iso-value (0 for the surface).
    allow_empty : bool
        When the level is not crossed: False (default) raises; True warns and returns an empty mesh.
    chunk, device, dtype, progress
        Passed to :func:`evaluate_grid` for a callable.

    Returns
    -------
    mesh : trimesh.Trimesh
        Vertices (V, 3) in world coordinates, faces (F, 3) wound so that normals point outward, i.e.
        towards increasing field values (negative inside). Watertight when the level set is closed and
        stays inside the box (a warning says when the inside reaches the box boundary).

    Raises
    ------
    ValueError
        Non-finite grid values, a grid that is not 3D, or a level that the grid values do not cross.
    """
    grid = _as_grid(field_or_grid, 3, res, bound, chunk, device, dtype, progress)
    empty = _level_not_crossed(grid, level, bound, allow_empty)
    if empty:
        return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64),
                               process=False)
    _warn_if_cut(grid, level, bound)
    spacing = tuple(2.0 * bound / (n - 1) for n in grid.shape)
    # 'descent' orients faces towards increasing values = outward for negative-inside fields
    verts, faces, _, _ = measure.marching_cubes(grid, level=level, spacing=spacing,
                                                gradient_direction="descent", allow_degenerate=False)
    verts = verts.astype(np.float64) - bound  # index * h - bound = grid coordinate
    return trimesh.Trimesh(vertices=verts, faces=faces.astype(np.int64), process=False)


def extract_contours(
    field_or_grid,
    res: int = 256,
    bound: float = 1.2,
    level: float = 0.0,
    allow_empty: bool = False,
    chunk: int = 65536,
    device=None,
    dtype=None,
    progress: bool | None = None,
) -> list[np.ndarray]:
    """Marching squares of the ``level`` set of a 2D field, as curves in world coordinates.

    Parameters
    ----------
    field_or_grid : callable or ndarray / tensor (n0, n1)
        A field ``x (N, 2) -> (N,)`` or grid values as :func:`evaluate_grid` returns them.
    res, bound, level, allow_empty, chunk, device, dtype, progress
        As in :func:`extract_mesh`.

    Returns
    -------
    curves : list of (M_i, 2) ndarray
        Polylines ``(x, y)``. A closed curve repeats its first point at the end; curves are oriented
        with the inside (values below ``level``) on their left: counter-clockwise around solid
        regions, clockwise around holes. Curves cut by the box boundary are returned open.
    """
    grid = _as_grid(field_or_grid, 2, res, bound, chunk, device, dtype, progress)
    if _level_not_crossed(grid, level, bound, allow_empty):
        return []
    _warn_if_cut(grid, level, bound)
    # 'low': counter-clockwise around values below the level in (axis 0, axis 1) = (x, y)
    curves = measure.find_contours(grid, level=level, positive_orientation="low")
    out = []
    for c in curves:
        scale = np.array([2.0 * bound / (n - 1) for n in grid.shape])
        out.append(c.astype(np.float64) * scale - bound)
    return out


def export_ply(mesh: trimesh.Trimesh, path) -> str:
    """Write ``mesh`` as a binary PLY (opens in MeshLab and Blender), atomically.

    The file is written to a temporary file in the same folder and moved into place with
    ``os.replace``, so a crash never leaves a half-written mesh under ``path``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Vertices (V, 3), faces (F, 3).
    path : str or path-like
        Target file, must end in ``.ply``; its folder must exist.

    Returns
    -------
    path : str
    """
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"export_ply expects a trimesh.Trimesh, got {type(mesh).__name__}")
    path = os.fspath(path)
    if not path.lower().endswith(".ply"):
        raise ValueError(f"export_ply writes PLY files; the path must end in .ply, got {path!r}")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"folder {folder!r} for {path!r} does not exist")
    if len(mesh.faces) == 0:
        warnings.warn(f"writing an empty mesh (0 faces) to {path!r}", stacklevel=2)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary")
    atomic_write(path, lambda f: f.write(data))
    return path


# ----------------------------------------------------------------------------------------- helpers


def _check_res(res) -> int:
    if isinstance(res, bool) or int(res) != res or int(res) < 2:
        raise ValueError(f"res must be an integer number of grid nodes per axis >= 2, got {res!r}")
    return int(res)


def _check_bound(bound) -> float:
    bound = float(bound)
    if not np.isfinite(bound) or bound <= 0:
        raise ValueError(f"bound must be a positive finite half-width, got {bound!r}")
    return bound


def _resolve_device_dtype(field, device, dtype):
    # parameters decide the dtype (analytic implicits keep float64 buffers but compute in the dtype
    # of x); parameters or buffers decide the device
    params, tensors = [], []
    if isinstance(field, torch.nn.Module):
        params = [p for p in field.parameters() if p.is_floating_point()]
        tensors = params + list(field.buffers())
    if device is None:
        device = tensors[0].device if tensors else default_device()
    if dtype is None:
        dtype = params[0].dtype if params else torch.float32
    if not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating dtype, got {dtype}")
    return torch.device(device), dtype


def _check_finite(grid: np.ndarray, res, bound) -> None:
    bad = ~np.isfinite(grid)
    if bad.any():
        first = np.unravel_index(int(np.flatnonzero(bad)[0]), grid.shape)
        coords = [float(grid_coordinates(n, bound)[i]) for n, i in zip(grid.shape, first)]
        raise ValueError(
            f"field returned {int(bad.sum())} NaN/inf values on the {'x'.join(map(str, grid.shape))} "
            f"grid over [-{bound}, {bound}]; first at index {tuple(int(i) for i in first)}, "
            f"x = {tuple(round(c, 6) for c in coords)}"
        )


def _as_grid(field_or_grid, dim, res, bound, chunk, device, dtype, progress) -> np.ndarray:
    bound = _check_bound(bound)
    if callable(field_or_grid) and not isinstance(field_or_grid, (np.ndarray, torch.Tensor)):
        return evaluate_grid(field_or_grid, res, bound=bound, dim=dim, chunk=chunk, device=device,
                             dtype=dtype, progress=progress)
    if isinstance(field_or_grid, torch.Tensor):
        field_or_grid = field_or_grid.detach().cpu().numpy()
    grid = np.asarray(field_or_grid)
    if grid.ndim != dim or min(grid.shape) < 2:
        raise ValueError(f"expected a {dim}D grid of values with at least 2 nodes per axis (or a "
                         f"callable field), got an array of shape {grid.shape}")
    if not np.issubdtype(grid.dtype, np.floating):
        grid = grid.astype(np.float64)
    _check_finite(grid, res, bound)
    return grid


def _warn_if_cut(grid: np.ndarray, level: float, bound: float) -> None:
    """Warn when the inside reaches the faces of the box: the result is then open (not closed)."""
    faces = [np.take(grid, i, axis=a) for a in range(grid.ndim) for i in (0, -1)]
    if min(float(f.min()) for f in faces) < level:
        warnings.warn(f"the surface is cut by the grid box [-{bound}, {bound}]^{grid.ndim}: values below "
                      f"level {level} on its boundary, so the result is open; enlarge bound",
                      stacklevel=3)


def _level_not_crossed(grid: np.ndarray, level: float, bound: float, allow_empty: bool) -> bool:
    lo, hi = float(grid.min()), float(grid.max())
    if lo < level < hi:
        return False
    where = "above" if lo >= level else "below"
    msg = (f"level {level} is not crossed: all field values on the grid over [-{bound}, {bound}] lie "
           f"{where} it (min {lo:.4g}, max {hi:.4g}); the surface is empty or outside the box")
    if allow_empty:
        warnings.warn(msg + "; returning an empty result", stacklevel=3)
        return True
    raise ValueError(msg)
