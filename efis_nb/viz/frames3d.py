"""The meshes the 3D views show: a field meshed at a list of times, and keyframe arrays for k3d.

:func:`band_grid` evaluates the field exactly only in a narrow band around its zero level (the same meshes
as the dense :func:`efis_nb.surfaces.meshing.evaluate_grid`, about 5x fewer flow evaluations);
:func:`mesh_frames` meshes a field at several times, :func:`mesh_keyframes` / :func:`advected_keyframes`
turn meshes into k3d keyframe dicts (``"0.0000"`` -> array, :func:`time_key`), :func:`estimate_payload`
says what a scrubber sends, :func:`pad_mesh` pads arrays to a constant capacity.
"""
from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from tqdm.auto import tqdm

from efis_nb.morphing import fields as _fields
from efis_nb.surfaces import meshing
from efis_nb.util.device import default_device, progress_disabled

__all__ = ['Keyframes', 'advected_keyframes', 'band_grid', 'estimate_payload', 'mesh_frames', 'mesh_keyframes', 'pad_mesh', 'time_key']


#: Colours (0xRRGGBB) of the views: the morph, the faint source and target, the advected mesh,
#: trajectories and moving points, landmarks (source side, target side).
COLORS = {"morph": 0x3B7DD8, "source": 0x8A8A8A, "target": 0xE08A2C, "advected": 0x2CA05A,
          "trajectory": 0x333333, "point": 0xD62728, "landmark0": 0x9467BD, "landmark1": 0xE377C2}
_FAINT = 0.15
_KEY_DIGITS = 4


# ---------------------------------------------------------------------------------------- keyframes
def time_key(t: float) -> str:
    """The k3d keyframe key of time ``t``: ``"0.0500"`` (a string that parses as the float)."""
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"a keyframe time must be finite, got {t!r}")
    return f"{t:.{_KEY_DIGITS}f}"


@dataclass
class Keyframes:
    """Per-time geometry in k3d's time-series layout.

    Attributes
    ----------
    times : (T,) float64 ndarray, increasing
    vertices : dict str -> (V_k, 3) float32, keyed by :func:`time_key`
    indices : dict str -> (F_k, 3) uint32 (one mesh per time), or one (F, 3) uint32 array when the
        connectivity is constant (an advected mesh)
    """

    times: np.ndarray
    vertices: dict
    indices: dict | np.ndarray

    @property
    def keys(self) -> list[str]:
        return [time_key(t) for t in self.times]

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays sent to the browser (the payload of this object)."""
        n = sum(v.nbytes for v in self.vertices.values())
        if isinstance(self.indices, dict):
            return n + sum(i.nbytes for i in self.indices.values())
        return n + self.indices.nbytes


def _check_times(times) -> np.ndarray:
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if times.size == 0:
        raise ValueError("times must contain at least one time")
    if not np.isfinite(times).all():
        raise ValueError(f"times must be finite, got {times}")
    if times.size > 1 and not (np.diff(times) > 0).all():
        raise ValueError(f"times must be strictly increasing, got {times}")
    keys = [time_key(t) for t in times]
    if len(set(keys)) != len(keys):
        raise ValueError(f"times closer than 1e-{_KEY_DIGITS} give equal keyframe keys: {keys}")
    return times


def mesh_keyframes(meshes: Sequence[trimesh.Trimesh], times) -> Keyframes:
    """k3d keyframes of one mesh per time (marching-cubes frames, connectivity changes with t).

    Parameters
    ----------
    meshes : sequence of T trimesh.Trimesh, e.g. from :func:`efis_nb.morphing.fields.mesh_sequence`
    times : (T,) increasing times

    Returns
    -------
    Keyframes with ``vertices[key]`` = mesh vertices as float32 (V_k, 3) and ``indices[key]`` = faces as
    uint32 (F_k, 3).
    """
    times = _check_times(times)
    if len(meshes) != len(times):
        raise ValueError(f"expected one mesh per time: {len(times)} times, got {len(meshes)} meshes")
    verts, inds = {}, {}
    for k, (t, m) in enumerate(zip(times, meshes)):
        if not isinstance(m, trimesh.Trimesh):
            raise TypeError(f"meshes[{k}] must be a trimesh.Trimesh, got {type(m).__name__}")
        key = time_key(t)
        verts[key] = np.ascontiguousarray(m.vertices, dtype=np.float32)
        inds[key] = np.ascontiguousarray(m.faces, dtype=np.uint32)
    return Keyframes(times=times, vertices=verts, indices=inds)


def advected_keyframes(mesh: trimesh.Trimesh, flow, times, t0: float = 0.0) -> Keyframes:
    """k3d keyframes of a mesh carried by the flow: vertices phi((v, t0), t - t0), faces kept (Sec. 6.2).

    Parameters
    ----------
    mesh : trimesh.Trimesh given at time ``t0`` (e.g. the source mesh at t0 = 0)
    flow : EFISFlow
    times : (T,) increasing absolute times
    t0 : float

    Returns
    -------
    Keyframes with ``vertices[key]`` (V, 3) float32 per time and one ``indices`` (F, 3) uint32 array.
    """
    times = _check_times(times)
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    paths = _fields.trajectories(np.asarray(mesh.vertices, dtype=np.float64), flow, times, t0=t0)  # (T, V, 3)
    verts = {time_key(t): np.ascontiguousarray(p, dtype=np.float32) for t, p in zip(times, paths)}
    return Keyframes(times=times, vertices=verts, indices=np.ascontiguousarray(mesh.faces, dtype=np.uint32))


def estimate_payload(n_frames: int, res: int, area: float, bound: float = 1.2) -> int:
    """Bytes that ``n_frames`` marching-cubes meshes of a surface of ``area`` at ``res``^3 weigh in k3d.

    Marching cubes puts one vertex on every grid edge the surface crosses: per unit area
    (|n_x| + |n_y| + |n_z|) / h^2 of them, 1.5 / h^2 on average over orientations, with
    h = 2 bound / (res - 1). A closed surface has about twice as many triangles as vertices, and k3d sends
    12 bytes per vertex (float32 xyz) and 12 per triangle (uint32 indices): about 54 A / h^2 bytes a frame.

    Parameters
    ----------
    n_frames : int
    res : int, grid nodes per axis
    area : float, surface area (e.g. the mean of the source's and the target's)
    bound : float, half-width of the meshing box

    Returns
    -------
    int, estimated bytes
    """
    if int(n_frames) < 1 or int(res) < 2:
        raise ValueError(f"need n_frames >= 1 and res >= 2, got {n_frames} and {res}")
    if not area > 0:
        raise ValueError(f"area must be positive, got {area}")
    h = 2.0 * float(bound) / (int(res) - 1)
    n_vertices = 1.5 * float(area) / h ** 2
    return round(int(n_frames) * n_vertices * (12 + 2 * 12))


# ---------------------------------------------------------------------------------------- narrow-band grids
def band_grid(field, res: int, bound: float = 1.2, *, step: int = 8, safety: float = 2.0,
              chunk: int = 8192) -> tuple[np.ndarray, float]:
    """Grid values of ``field``, exact near its zero level set and interpolated elsewhere: the same mesh
    from far fewer field evaluations.

    Marching cubes reads only the signs of the grid values, and the values themselves at both ends of
    the edges where the sign changes. So the grid is refined coarse to fine: the field is evaluated at
    every ``step``-th node of :func:`efis_nb.surfaces.meshing.grid_coordinates`; a Lipschitz constant L is
    estimated from the finite differences of those values (times ``safety``); a cell of diagonal d
    whose corner values share one sign and all exceed L d / 2 in magnitude cannot hold the surface
    (every point of it lies within d / 2 of a corner), so its nodes get the trilinear interpolation of
    its corners, which has that same sign. The other cells are split in two along each axis and
    tested again, down to single grid cells, whose nodes are all evaluated exactly. Where the field
    is L-Lipschitz, every grid edge that the surface crosses has exact values at both ends and
    :func:`efis_nb.surfaces.meshing.extract_mesh` returns the mesh of the dense grid.

    Parameters
    ----------
    field : callable x (N, 3) -> (N,) (e.g. ``MorphField.at(t)``)
    res : int, grid nodes per axis
    bound : float, the grid covers [-bound, bound]^3 (nodes as in :func:`efis_nb.surfaces.meshing.grid_coordinates`)
    step : int, a power of two: grid cells per coarsest cell (1 evaluates every node)
    safety : float >= 1, factor on the estimated Lipschitz constant (larger: a wider band, safer)
    chunk : int, points per field call (small chunks keep the flow's activations in cache: 8192 points
        were faster here than 65536)

    Returns
    -------
    grid : (res, res, res) ndarray, laid out as :func:`efis_nb.surfaces.meshing.evaluate_grid` returns it
    fraction : float, share of the grid nodes evaluated exactly
    """
    import torch

    res, step = int(res), int(step)
    if res < 2 or step < 1 or step & (step - 1):
        raise ValueError(f"need res >= 2 and step a power of two, got res={res}, step={step}")
    if not safety >= 1.0:
        raise ValueError(f"safety must be >= 1 (a factor on the Lipschitz estimate), got {safety}")
    axis = meshing.grid_coordinates(res, bound)                                   # (R,)
    dtype, device = _field_dtype_device(field)
    while step > 1 and res <= 2 * step:
        step //= 2
    if step == 1:
        return meshing.evaluate_grid(field, res, bound=bound, dim=3, chunk=chunk, device=device, dtype=dtype,
                                     progress=False), 1.0
    grid = np.zeros((res,) * 3, dtype=np.float64)
    exact = np.zeros((res,) * 3, dtype=bool)

    def evaluate(mask: np.ndarray) -> None:                                       # exact values where mask
        idx = np.argwhere(mask & ~exact)                                          # (n, 3) node indices
        with torch.no_grad():
            for s in range(0, len(idx), chunk):
                part = idx[s:s + chunk]
                x = torch.as_tensor(axis[part], dtype=dtype, device=device)       # (n, 3)
                v = meshing.field_values(field, x).detach().to("cpu", torch.float64).numpy()
                if not np.isfinite(v).all():
                    raise ValueError(f"field returned {int((~np.isfinite(v)).sum())} NaN/inf values on the "
                                     f"grid over [-{bound}, {bound}]^3")
                grid[tuple(part.T)] = v
        exact[tuple(idx.T)] = True

    def lattice(s: int) -> np.ndarray:                                            # node indices of step s
        return np.unique(np.r_[np.arange(0, res, s), res - 1])

    lat = lattice(step)
    on = np.zeros(res, dtype=bool)
    on[lat] = True
    evaluate(on[:, None, None] & on[None, :, None] & on[None, None, :])
    sub = grid[np.ix_(lat, lat, lat)]
    h = np.diff(axis[lat])
    lip = max(float((np.abs(np.diff(sub, axis=a)) / h.reshape([-1 if b == a else 1 for b in range(3)])).max())
              for a in range(3))
    lip = safety * max(lip, 1e-12)
    candidate = np.ones((len(lat) - 1,) * 3, dtype=bool)                          # cells that may hold it
    while True:
        C = len(lat)
        sub = grid[np.ix_(lat, lat, lat)]                                         # exact on candidates' corners
        corners = [sub[i:C - 1 + i, j:C - 1 + j, k:C - 1 + k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
        cmin, cmax = np.minimum.reduce(corners), np.maximum.reduce(corners)
        h = np.diff(axis[lat])
        half_diag = 0.5 * np.sqrt(h[:, None, None] ** 2 + h[None, :, None] ** 2 + h[None, None, :] ** 2)
        active = candidate & (cmin < lip * half_diag) & (cmax > -lip * half_diag)
        # cells ruled out now: trilinear interpolation of their corners (of their corners' sign)
        cell = np.clip(np.searchsorted(lat, np.arange(res), side="right") - 1, 0, C - 2)   # (R,) cell of node
        quiet = (candidate & ~active)[np.ix_(cell, cell, cell)] & ~exact
        if quiet.any():
            W = np.zeros((res, C))
            w1 = (np.arange(res) - lat[cell]) / (lat[cell + 1] - lat[cell])
            W[np.arange(res), cell] = 1.0 - w1
            W[np.arange(res), cell + 1] += w1
            interp = np.einsum("ia,jb,kc,abc->ijk", W, W, W, sub, optimize=True)
            grid[quiet] = interp[quiet]
        # nodes of the next lattice in the closed boxes of the active cells
        nxt = lattice(step // 2) if step > 1 else None
        box = np.zeros((res,) * 3, dtype=bool)
        for a, b, c in np.argwhere(active):
            box[lat[a]:lat[a + 1] + 1, lat[b]:lat[b + 1] + 1, lat[c]:lat[c + 1] + 1] = True
        if step == 2 or nxt is None:
            evaluate(box)                                                         # every node near the surface
            break
        on = np.zeros(res, dtype=bool)
        on[nxt] = True
        evaluate(box & on[:, None, None] & on[None, :, None] & on[None, None, :])
        parent = np.searchsorted(lat, nxt[:-1], side="right") - 1                 # child cell -> parent cell
        candidate = active[np.ix_(parent, parent, parent)]
        lat, step = nxt, step // 2
    out_dtype = np.float64 if dtype == torch.float64 else np.float32
    return grid.astype(out_dtype), float(exact.mean())


@contextlib.contextmanager
def _threads(n: int | None):
    """torch's CPU intra-op threads set to ``n`` inside the block (None: unchanged), restored after.

    On a small CPU shared with other processes, one thread was 6x faster here than two (21 frames at 64^3:
    21 s against 137 s): the second thread mostly waits. The training presets set one thread too
    (``TrainConfig.num_threads``).
    """
    import torch

    if n is None:
        yield
        return
    if int(n) < 1:
        raise ValueError(f"num_threads must be >= 1 or None, got {n}")
    before = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _field_dtype_device(field):
    """The dtype and device :func:`efis_nb.surfaces.meshing.evaluate_grid` picks for ``field``."""
    import torch

    params, tensors = [], []
    if isinstance(field, torch.nn.Module):
        params = [p for p in field.parameters() if p.is_floating_point()]
        tensors = params + list(field.buffers())
    device = tensors[0].device if tensors else default_device()
    return (params[0].dtype if params else torch.float32), device


def _mesh_at(field, t: float, res: int, bound: float, band: bool) -> tuple[trimesh.Trimesh, float, float]:
    """Mesh of f(., t) with the grid and marching-cubes times (s): band grid or dense meshing.evaluate_grid."""
    start = time.perf_counter()
    if band:
        grid, _ = band_grid(field.at(t), res, bound)
    else:
        grid = meshing.evaluate_grid(field.at(t), res, bound=bound, dim=3, progress=False)
    grid_s = time.perf_counter() - start
    start = time.perf_counter()
    mesh = meshing.extract_mesh(grid, bound=bound, allow_empty=True)
    return mesh, grid_s, time.perf_counter() - start


def mesh_frames(field, times, *, res: int = 64, bound: float = 1.2, band: bool = True,
                progress: bool = True, num_threads: int | None = None) -> list[trimesh.Trimesh]:
    """Meshes of a 3D space-time field at ``times`` (a progress bar over the frames).

    ``band=True`` evaluates each frame with :func:`band_grid` and meshes it with
    :func:`efis_nb.surfaces.meshing.extract_mesh`; ``band=False`` is :func:`efis_nb.morphing.fields.mesh_sequence` (dense grids).
    Frames where the level set is empty give empty meshes (with a warning). ``num_threads``: torch CPU
    threads while meshing (None: unchanged; see the training presets' ``num_threads``).
    """
    _check_field(field)
    times = _check_times(times)
    with _threads(num_threads):
        if not band:
            return _fields.mesh_sequence(field, times, res=res, bound=bound, progress=progress, allow_empty=True)
        bar = tqdm(times, desc="meshing", unit="frame", disable=(not progress) or progress_disabled(), leave=False)
        return [_mesh_at(field, float(t), res, bound, True)[0] for t in bar]


# ---------------------------------------------------------------------------------------- padding (live mode)
def pad_mesh(vertices, faces, vertex_capacity: int, face_capacity: int) -> tuple[np.ndarray, np.ndarray]:
    """Pad a mesh to fixed array sizes so that k3d always receives buffers of the same length.

    Extra vertices repeat vertex 0 (so the bounding box does not change); extra triangles are the
    degenerate (0, 0, 0), which draws nothing. The valid part is ``V[:len(vertices)]``, ``I[:len(faces)]``.

    Parameters
    ----------
    vertices : (V, 3) array
    faces : (F, 3) integer array, indices into vertices
    vertex_capacity, face_capacity : int, at least V and F

    Returns
    -------
    V : (vertex_capacity, 3) float32
    I : (face_capacity, 3) uint32
    """
    v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    f = np.asarray(faces).reshape(-1, 3)
    if len(v) > vertex_capacity or len(f) > face_capacity:
        raise ValueError(f"mesh of {len(v)} vertices and {len(f)} faces exceeds the capacity "
                         f"({vertex_capacity} vertices, {face_capacity} faces)")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    V = np.empty((int(vertex_capacity), 3), dtype=np.float32)
    V[:len(v)] = v
    V[len(v):] = v[0] if len(v) else 0.0
    I = np.zeros((int(face_capacity), 3), dtype=np.uint32)
    I[:len(f)] = f
    return V, I


def _capacity(n: int, headroom: float = 1.5, multiple: int = 4096) -> int:
    return int(max(multiple, math.ceil(n * headroom / multiple) * multiple))


def _with_mode(field, mode):
    """``field`` in the requested mode when it is a MorphField; any other space-time field as it is."""
    if mode is None or not isinstance(field, _fields.MorphField) or field.mode == mode:
        return field
    return _fields.MorphField(field.flow, field.g0, field.g1, mode=mode)


def _check_field(field) -> None:
    if not callable(field) or getattr(field, "dim", None) != 3:
        raise ValueError(f"expected a 3D space-time field f(x, t) with dim 3 (e.g. MorphField), got "
                         f"{type(field).__name__} with dim={getattr(field, 'dim', None)!r}")
