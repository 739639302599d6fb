"""3D views of a morph: a k3d time scrubber, a live re-meshing view, a matplotlib filmstrip, HTML snapshots.

The shape at time t is the zero level set of a space-time field f(., t) (Def. 2; f0, f1 or their blend,
Sec. 5.2, :class:`efis_nb.fields.MorphField`). Meshes come from marching cubes,
:func:`efis_nb.meshing.extract_mesh`, on grids that :func:`band_grid` evaluates exactly only near the
surface (the same meshes as the dense :func:`efis_nb.meshing.evaluate_grid`, 5x fewer flow evaluations);
this module only decides what to evaluate and shows the result.

Four views, from most to least interactive
------------------------------------------
:func:`scrub`
    Precomputes meshes at a list of times (a progress bar) and sends them once to the browser as k3d
    keyframes: ``mesh.vertices = {"0.0000": V0, "0.0500": V1, ...}`` and the same for ``indices``, in
    a plot made with ``time_interpolation=False`` (interpolating index arrays garbles them). A
    ``FloatSlider`` is ``jslink``-ed to ``plot.time``, so scrubbing runs in the browser without a kernel
    round trip; the Play button starts k3d's own front-end animation, which moves the slider too. Options:
    the field mode (``forw``/``backw``/``meanw``), source and target shown faintly, point trajectories (k3d
    lines and moving points), landmarks, and an advected mesh (the source mesh moved by the flow: vertices
    keyframes only, its connectivity is kept).
    Payload: about ``54 A / h^2`` bytes per frame for a surface of area A on a grid of spacing
    ``h = 2 bound / (res - 1)`` (:func:`estimate_payload`); measured, 21 frames at 64^3 of a sphere to a
    rounded box send 3.4 MB, and the size grows as res^2. Choose ``res`` and the frame count with that in mind
    (the scrubber says what it sent).
:class:`LiveView` (:func:`live`)
    Re-meshes at any t when the slider moves (64^3 by default on a CPU, :data:`LIVE_RES`), in a worker
    thread: the view says "computing" until the new mesh is sent, moves made meanwhile replace each other
    (stale requests are dropped), and it shows the grid-evaluation and marching-cubes times.
    ``update(t)`` re-meshes from code and moves the slider to t. k3d 3.2 patches same-sized buffers in
    place and, when the indices arrive before the vertices, shows new indices on old vertices; so the arrays are padded to a constant capacity
    (:func:`pad_mesh`: repeated vertex, degenerate triangles) and sent in one state message with the keys
    in the order vertices, indices (tests/test_browser.py checks the picture in a real browser).
:func:`filmstrip`, :func:`show_meshes`
    Static matplotlib renders (what a notebook viewer such as GitHub shows).
:func:`save_snapshot`
    k3d's self-contained HTML page (all keyframes and a working time control, offline).
:func:`compare_modes`
    f0, f1 and the blend at one t, f0 and f1 coloured by their distance to each other.

Without a kernel (GitHub, nbconvert) a widget's output shows a PNG of its current frame and one line,
"live widget: run the notebook to scrub" (:mod:`efis_nb._poster`).
"""
from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import ipywidgets as _widgets
import numpy as np
import trimesh
from tqdm.auto import tqdm

from efis_nb import fields as _fields
from efis_nb import meshing
from efis_nb._atomic import atomic_write
from efis_nb._poster import StaticFallback, figure_png
from efis_nb.device import default_device, progress_disabled

__all__ = [
    "Keyframes",
    "LiveView",
    "Scrubber",
    "advected_keyframes",
    "band_grid",
    "compare_modes",
    "default_live_res",
    "estimate_payload",
    "filmstrip",
    "live",
    "mesh_frames",
    "mesh_keyframes",
    "pad_mesh",
    "save_snapshot",
    "scrub",
    "show_meshes",
    "time_key",
]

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
    meshes : sequence of T trimesh.Trimesh, e.g. from :func:`efis_nb.fields.mesh_sequence`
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
    every ``step``-th node of :func:`efis_nb.meshing.grid_coordinates`; a Lipschitz constant L is
    estimated from the finite differences of those values (times ``safety``); a cell of diagonal d
    whose corner values share one sign and all exceed L d / 2 in magnitude cannot hold the surface
    (every point of it lies within d / 2 of a corner), so its nodes get the trilinear interpolation of
    its corners, which has that same sign. The other cells are split in two along each axis and
    tested again, down to single grid cells, whose nodes are all evaluated exactly. Where the field
    is L-Lipschitz, every grid edge that the surface crosses has exact values at both ends and
    :func:`efis_nb.meshing.extract_mesh` returns the mesh of the dense grid.

    Parameters
    ----------
    field : callable x (N, 3) -> (N,) (e.g. ``MorphField.at(t)``)
    res : int, grid nodes per axis
    bound : float, the grid covers [-bound, bound]^3 (nodes as in :func:`efis_nb.meshing.grid_coordinates`)
    step : int, a power of two: grid cells per coarsest cell (1 evaluates every node)
    safety : float >= 1, factor on the estimated Lipschitz constant (larger: a wider band, safer)
    chunk : int, points per field call (small chunks keep the flow's activations in cache: 8192 points
        were faster here than 65536)

    Returns
    -------
    grid : (res, res, res) ndarray, laid out as :func:`efis_nb.meshing.evaluate_grid` returns it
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
    """The dtype and device :func:`efis_nb.meshing.evaluate_grid` picks for ``field``."""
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
    :func:`efis_nb.meshing.extract_mesh`; ``band=False`` is :func:`efis_nb.fields.mesh_sequence` (dense grids).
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


def _send_geometry(obj, V: np.ndarray, I: np.ndarray) -> None:
    """Set ``obj.vertices`` and ``obj.indices`` and send them in one message, vertices first.

    ``hold_sync`` alone sends the changed keys in set order, which varies between kernel processes; the
    keys it queued are dropped here and the state is sent explicitly with an ordered key list (ipywidgets
    builds the message dict in that order). Relies on ipywidgets' ``_states_to_send``: the real-browser
    test (tests/test_browser.py) is what checks it.
    """
    with obj.hold_sync():
        obj.vertices = V
        obj.indices = I
        obj._states_to_send.clear()
    obj.send_state(["vertices", "indices"])


# ---------------------------------------------------------------------------------------- k3d helpers
def _k3d():
    import k3d  # imported on use: the rest of the package does not need a browser stack
    return k3d


def _camera(bound: float) -> list[float]:
    s = float(bound) / 1.2
    return [1.55 * s, -1.9 * s, 1.3 * s, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]     # eye, target, up (z)


def _new_plot(bound: float, height: int, menu: bool):
    k3d = _k3d()
    plot = k3d.plot(time_interpolation=False, camera_auto_fit=False, grid_auto_fit=False, grid_visible=False,
                    axes_helper=0.0, height=int(height), menu_visibility=bool(menu),
                    grid=(-bound, -bound, -bound, bound, bound, bound))
    plot.camera = _camera(bound)
    return plot


def _with_mode(field, mode):
    """``field`` in the requested mode when it is a MorphField; any other space-time field as it is."""
    if mode is None or not isinstance(field, _fields.MorphField) or field.mode == mode:
        return field
    return _fields.MorphField(field.flow, field.g0, field.g1, mode=mode)


def _check_field(field) -> None:
    if not callable(field) or getattr(field, "dim", None) != 3:
        raise ValueError(f"expected a 3D space-time field f(x, t) with dim 3 (e.g. MorphField), got "
                         f"{type(field).__name__} with dim={getattr(field, 'dim', None)!r}")


def _end_meshes(field, res: int, bound: float):
    """Meshes of g0 and g1 of a MorphField (else None, None), for the faint source and target."""
    if not isinstance(field, _fields.MorphField):
        return None, None
    return (meshing.extract_mesh(field.g0, res=res, bound=bound, allow_empty=True),
            meshing.extract_mesh(field.g1, res=res, bound=bound, allow_empty=True))


def _flow_of(field, flow):
    if flow is not None:
        return flow
    return getattr(field, "flow", None)


def _as_points(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3) points, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


# ---------------------------------------------------------------------------------------- the scrubber
class Scrubber(StaticFallback, _widgets.VBox):
    """The widget :func:`scrub` returns: a k3d plot, a time slider jslinked to ``plot.time``, Play.

    Attributes
    ----------
    plot : k3d.Plot
    slider : ipywidgets.FloatSlider  (jslinked to ``plot.time``: scrubbing needs no kernel)
    play : ipywidgets.ToggleButton   (starts / stops k3d's front-end animation)
    info : ipywidgets.HTML           (frames, resolution, payload, precompute time)
    times : (T,) ndarray
    meshes : list of T trimesh.Trimesh or None (marching-cubes frames; None with ``show_field=False``)
    keyframes : dict name -> Keyframes of the objects with time series ("morph", "advected", ...)
    payload_bytes : int, bytes of all arrays sent to the browser
    precompute_s : float, seconds spent meshing (and advecting)
    """

    def __init__(self, plot, times, meshes, keyframes, payload_bytes, precompute_s, res, bound):
        self.plot, self.times, self.meshes = plot, times, meshes
        self.keyframes, self.payload_bytes, self.precompute_s = keyframes, payload_bytes, precompute_s
        step = float(np.min(np.diff(times))) if len(times) > 1 else 1.0
        uniform = len(times) > 1 and np.allclose(np.diff(times), step, rtol=1e-6, atol=1e-9)
        self.slider = _widgets.FloatSlider(value=float(times[0]), min=float(times[0]),
                                           max=float(times[-1]) if len(times) > 1 else float(times[0]) + 1.0,
                                           step=step if uniform else 1e-3, description="t",
                                           readout_format=".3f", continuous_update=True,
                                           layout=_widgets.Layout(flex="1 1 auto", width="auto"))
        self.link = _widgets.jslink((self.slider, "value"), (plot, "time"))
        self.play = _widgets.ToggleButton(value=False, description="Play", icon="play",
                                          tooltip="animate t in the browser (k3d time series)",
                                          layout=_widgets.Layout(flex="0 0 auto", width="auto"))
        self.play.observe(self._on_play, names="value")
        self.info = _widgets.HTML(
            f"{len(times)} frames at {res}^3 over [-{bound}, {bound}]^3, t in [{times[0]:g}, {times[-1]:g}]: "
            f"{payload_bytes / 1e6:.2f} MB sent once, precomputed in {precompute_s:.1f} s; "
            "the slider runs in the browser.")
        self.bound = float(bound)
        super().__init__([plot, _widgets.HBox([self.play, self.slider], layout=_widgets.Layout(width="100%")),
                          self.info])
        self.add_class("efis-scrubber")          # a handle for styling and for tests/test_browser.py

    def frame_index(self) -> int:
        """Index of the precomputed time the slider is at (the frame k3d shows)."""
        return int(np.argmin(np.abs(self.times - float(self.slider.value))))

    def poster(self) -> bytes:
        """PNG of the frame shown now (the widget's static fallback): the morph's mesh, else the advected
        mesh, with the trajectories and moving points when there are some."""
        k = self.frame_index()
        key = time_key(self.times[k])
        color = _hex(COLORS["morph"])
        if self.meshes is not None:
            mesh = self.meshes[k]
        elif "advected" in self.keyframes:
            kf = self.keyframes["advected"]
            mesh, color = trimesh.Trimesh(kf.vertices[key], kf.indices, process=False), _hex(COLORS["advected"])
        else:
            mesh = trimesh.Trimesh()
        lines = points = None
        if "trajectory points" in self.keyframes:
            pos = self.keyframes["trajectory points"].vertices
            lines = np.stack([pos[time_key(t)] for t in self.times])            # (T, N, 3)
            points = pos[key]
        return _poster_png([mesh], [f"t = {self.times[k]:.3f} (frame {k + 1} of {len(self.times)})"],
                           self.bound, lines=lines, points=points, color=color)

    def _on_play(self, change) -> None:
        if change["new"]:
            self.play.description, self.play.icon = "Pause", "pause"
            self.plot.start_auto_play()
        else:
            self.play.description, self.play.icon = "Play", "play"
            self.plot.stop_auto_play()


def scrub(field, times=None, *, res: int = 64, bound: float = 1.2, mode: str | None = "meanw",
          trajectories=None, landmarks=None, show_shapes: bool = True, progress: bool = True,
          advected_mesh: trimesh.Trimesh | None = None, show_field: bool = True, flow=None, t0: float = 0.0,
          height: int = 420, menu: bool = True, time_speed: float = 0.25, band: bool = True,
          num_threads: int | None = None) -> Scrubber:
    """A k3d time scrubber of a 3D morph: meshes precomputed at ``times``, scrubbed in the browser.

    Parameters
    ----------
    field : SpaceTimeField with dim 3 (e.g. ``MorphResult.field()``, a :class:`~efis_nb.fields.MorphField`)
    times : (T,) increasing times, default 21 in [0, 1] (``np.linspace(0, 1, 21)``)
    res : int, marching-cubes grid nodes per axis (payload grows as res^2, see :func:`estimate_payload`)
    bound : float, meshing box [-bound, bound]^3
    mode : "forw" | "backw" | "meanw" | None
        f0 (Eq. 18), f1 (Eq. 19) or their blend (Sec. 5.2), for a MorphField; None or other fields: as given.
    trajectories : (N, 3) points at time ``t0``, or (T', N, 3) positions, optional
        Points are advected with the flow to every time (:func:`efis_nb.fields.trajectories`); paths are drawn
        as k3d lines, and a point moves along each when the paths are given at ``times``.
    landmarks : (K, 3) array, or a pair (x0, x1) of (K, 3) arrays, optional
        x0 (at time ``t0``) move with the flow over time; x1 (targets) are drawn fixed.
    show_shapes : bool, source and target meshes drawn faintly (for a MorphField)
    progress : bool, a progress bar over the frames (also off when ``$EFIS_PROGRESS=0``)
    advected_mesh : trimesh.Trimesh at time ``t0``, optional
        Drawn moved by the flow (vertices keyframes, faces kept): the explicit flow carries a mesh in one call.
    show_field : bool, False skips the marching-cubes frames (e.g. to show only the advected mesh)
    flow : EFISFlow, optional, default ``field.flow`` (needed for trajectories, landmarks, advection)
    t0 : float, time at which trajectory points, landmarks and the advected mesh are given
    height : int, plot height in pixels
    menu : bool, k3d's settings panel
    time_speed : float, model time per second of the Play animation
    band : bool, evaluate the field exactly only near the surface (:func:`band_grid`, the same meshes for
        Lipschitz fields, several times faster); False: the dense grid of :func:`efis_nb.fields.mesh_sequence`
    num_threads : int, optional, torch CPU threads while precomputing (None: unchanged; one is much faster
        on a small shared CPU, see ``TrainConfig.num_threads``)

    Returns
    -------
    Scrubber (an ipywidgets VBox; display it, or ``save_snapshot(scrubber, path)``)
    """
    _check_field(field)
    times = _check_times(np.linspace(0.0, 1.0, 21) if times is None else times)
    field = _with_mode(field, mode)
    flow = _flow_of(field, flow)
    plot = _new_plot(bound, height, menu)
    plot.time_speed = float(time_speed)
    plot.time = float(times[0])
    k3d = _k3d()
    keyframes: dict[str, Keyframes] = {}
    extra_bytes = 0
    start = time.perf_counter()

    meshes = None
    if show_field:
        meshes = mesh_frames(field, times, res=res, bound=bound, band=band, progress=progress,
                             num_threads=num_threads)
        kf = mesh_keyframes(meshes, times)
        keyframes["morph"] = kf
        plot += k3d.mesh(kf.vertices, kf.indices, color=COLORS["morph"], flat_shading=False, name="morph")
    if advected_mesh is not None:
        if flow is None:
            raise ValueError("advected_mesh needs a flow: pass flow= or a field with a .flow (MorphField)")
        with _threads(num_threads):
            kf = advected_keyframes(advected_mesh, flow, times, t0=t0)
        keyframes["advected"] = kf
        plot += k3d.mesh(kf.vertices, kf.indices, color=COLORS["advected"], flat_shading=False,
                         wireframe=show_field, name="advected mesh")
    if show_shapes:
        m0, m1 = _end_meshes(field, res, bound)
        for m, name in ((m0, "source"), (m1, "target")):
            if m is not None and len(m.faces):
                plot += k3d.mesh(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32),
                                 color=COLORS[name], opacity=_FAINT, flat_shading=False, name=name)
                extra_bytes += len(m.vertices) * 12 + len(m.faces) * 12
    if trajectories is not None:
        extra_bytes += _add_trajectories(plot, trajectories, flow, times, t0, keyframes)
    if landmarks is not None:
        extra_bytes += _add_landmarks(plot, landmarks, flow, times, t0, keyframes)
    precompute_s = time.perf_counter() - start
    payload = extra_bytes + sum(kf.nbytes for kf in keyframes.values())
    return Scrubber(plot, times, meshes, keyframes, payload, precompute_s, res, bound)


def _add_trajectories(plot, trajectories, flow, times, t0, keyframes) -> int:
    k3d = _k3d()
    if hasattr(trajectories, "detach"):
        trajectories = trajectories.detach().cpu().numpy()
    paths = np.asarray(trajectories, dtype=np.float64)
    if paths.ndim == 2:
        if flow is None:
            raise ValueError("trajectories given as start points need a flow: pass flow= or a MorphField")
        paths = _fields.trajectories(_as_points(paths, "trajectories"), flow, times, t0=t0)  # (T, N, 3)
    if paths.ndim != 3 or paths.shape[2] != 3 or paths.shape[0] < 2:
        raise ValueError(f"trajectories must be (N, 3) start points or (T, N, 3) paths with T >= 2, "
                         f"got shape {paths.shape}")
    if not np.isfinite(paths).all():
        raise ValueError("trajectories contain NaN or infinite values")
    T, N, _ = paths.shape
    verts = np.ascontiguousarray(paths.transpose(1, 0, 2).reshape(-1, 3), dtype=np.float32)  # (N*T, 3)
    seg = np.arange(T - 1)
    idx = (np.arange(N)[:, None, None] * T + np.stack([seg, seg + 1], 1)[None]).reshape(-1, 2).astype(np.uint32)
    plot += k3d.lines(verts, idx, indices_type="segment", color=COLORS["trajectory"], width=0.006,
                      shader="simple", name="trajectories")
    n = verts.nbytes + idx.nbytes
    if T == len(times):
        pos = {time_key(t): np.ascontiguousarray(p, dtype=np.float32) for t, p in zip(times, paths)}
        keyframes["trajectory points"] = Keyframes(times=times, vertices=pos, indices=np.zeros((0, 3), np.uint32))
        plot += k3d.points(pos, color=COLORS["point"], point_size=0.035, shader="3d", name="moving points")
    return n


def _add_landmarks(plot, landmarks, flow, times, t0, keyframes) -> int:
    k3d = _k3d()
    if isinstance(landmarks, (tuple, list)) and len(landmarks) == 2:
        x0, x1 = _as_points(landmarks[0], "landmarks[0]"), _as_points(landmarks[1], "landmarks[1]")
        if x0.shape != x1.shape:
            raise ValueError(f"landmark pairs must have equal shapes, got {x0.shape} and {x1.shape}")
    else:
        x0, x1 = _as_points(landmarks, "landmarks"), None
    n = 0
    if flow is not None:
        paths = _fields.trajectories(x0, flow, times, t0=t0)
        pos = {time_key(t): np.ascontiguousarray(p, dtype=np.float32) for t, p in zip(times, paths)}
        keyframes["landmarks"] = Keyframes(times=times, vertices=pos, indices=np.zeros((0, 3), np.uint32))
        plot += k3d.points(pos, color=COLORS["landmark0"], point_size=0.05, shader="3d", name="landmarks")
        n += sum(p.nbytes for p in pos.values())
    else:
        plot += k3d.points(x0.astype(np.float32), color=COLORS["landmark0"], point_size=0.05, shader="3d",
                           name="landmarks")
        n += x0.size * 4
    if x1 is not None:
        plot += k3d.points(x1.astype(np.float32), color=COLORS["landmark1"], point_size=0.05, shader="3d",
                           name="landmark targets")
        n += x1.size * 4
    return n


# ---------------------------------------------------------------------------------------- live re-meshing
#: Grid nodes per axis of the live view by default, per device type. Measured on a 2-core CPU, one torch
#: thread: at 64^3 the field of the laptop preset's morph takes 0.4-0.55 s on the grid (96^3: 1.0-1.1 s),
#: the ci preset's 0.23 s, and in the browser a move of the ci morph showed its new mesh 0.32-0.36 s after
#: the slider's Enter (tests/test_browser.py, a machine shared with other jobs).
LIVE_RES = {"cpu": 64, "cuda": 128}


def default_live_res(device=None) -> int:
    """The live view's default grid resolution on ``device`` (default: :func:`efis_nb.default_device`)."""
    import torch

    kind = torch.device(device if device is not None else default_device()).type
    return LIVE_RES.get(kind, LIVE_RES["cpu"])


class LiveView(StaticFallback, _widgets.VBox):
    """Re-meshes f(., t) at any t when the slider moves (see the module docstring for the k3d bug it avoids).

    Use :func:`live` to build one. :meth:`update` re-meshes from code (and moves the slider to its t).

    A slider move (or a mode switch) is a *request*: the widget says "computing t = ..." at once, and
    a worker thread meshes the latest request, sends it and says what it did. Requests that arrive
    while a mesh is being computed replace each other, so after a quick drag only the last position is
    computed (``requests`` counts the moves, ``computed`` the meshes made for them) and the kernel stays
    free. :meth:`wait` blocks until the view shows the latest request.

    Attributes
    ----------
    plot : k3d.Plot, mesh : k3d Mesh (padded arrays), slider : FloatSlider (``continuous_update=True``),
    modes : ToggleButtons (forw / backw / meanw, for a MorphField, else None), info : HTML,
    vertex_capacity, face_capacity : int, timings : list of dicts (one per mesh made),
    last_mesh : trimesh.Trimesh, requests, computed : int, res : int
    """

    def __init__(self, field, *, t: float = 0.5, res: int | None = None, bound: float = 1.2,
                 mode: str | None = "meanw", capacity: tuple[int, int] | None = None, show_shapes: bool = True,
                 height: int = 420, menu: bool = True, band: bool = True, num_threads: int | None = None):
        _check_field(field)
        if res is None:
            res = default_live_res(_field_dtype_device(field)[1])
        self.base_field, self.res, self.bound, self.band = field, int(res), float(bound), bool(band)
        self.num_threads = num_threads
        self.field = _with_mode(field, mode)
        self.timings: list[dict] = []
        self.requests = self.computed = 0
        self._lock = threading.Lock()           # guards _pending, _worker, the counters and info
        self._compute = threading.Lock()        # one re-meshing at a time
        self._pending: float | None = None
        self._worker: threading.Thread | None = None
        self._quiet = False                     # True while update() moves the slider itself
        self._error: BaseException | None = None
        k3d = _k3d()
        self.plot = _new_plot(bound, height, menu)
        ends = _end_meshes(field, self.res, self.bound) if show_shapes or capacity is None else (None, None)
        first = self._remesh(float(t))
        if capacity is None:
            sizes = [(len(m.vertices), len(m.faces)) for m in (first[0],) + ends if m is not None]
            capacity = (_capacity(max(s[0] for s in sizes)), _capacity(max(s[1] for s in sizes)))
        self.vertex_capacity, self.face_capacity = (int(c) for c in capacity)
        V, I = pad_mesh(first[0].vertices, first[0].faces, *self._fit(first[0]))
        self.mesh = k3d.mesh(V, I, color=COLORS["morph"], flat_shading=False, name="morph (live)")
        self.plot += self.mesh
        self.end_meshes = [m if show_shapes and m is not None and len(m.faces) else None for m in ends]
        for m, name in zip(self.end_meshes, ("source", "target")):
            if m is not None:
                self.plot += k3d.mesh(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32),
                                      color=COLORS[name], opacity=_FAINT, flat_shading=False, name=name)
        self.last_mesh = first[0]
        self.slider = _widgets.FloatSlider(value=float(t), min=0.0, max=1.0, step=1e-3, description="t",
                                           readout_format=".3f", continuous_update=True,
                                           layout=_widgets.Layout(flex="1 1 auto", width="auto"))
        self.slider.observe(self._on_slider, names="value")
        self.modes = None
        if isinstance(field, _fields.MorphField):
            self.modes = _widgets.ToggleButtons(options=list(_fields.MODES), value=self.field.mode,
                                                tooltips=["f0 (Eq. 18)", "f1 (Eq. 19)", "blend (Sec. 5.2)"],
                                                style={"button_width": "4.5em"},
                                                layout=_widgets.Layout(flex="0 0 auto", width="auto"))
            self.modes.observe(self._on_mode, names="value")
        self.info = _widgets.HTML()
        row = [self.slider] + ([self.modes] if self.modes is not None else [])
        super().__init__([self.plot, _widgets.HBox(row, layout=_widgets.Layout(width="100%")), self.info])
        self.add_class("efis-live")
        self._record(float(t), first[1], first[2], first[0], 0.0)

    # -- meshing
    def _remesh(self, t: float):
        with _threads(self.num_threads):
            return _mesh_at(self.field, t, self.res, self.bound, self.band)

    def _fit(self, mesh) -> tuple[int, int]:
        """The capacity, grown (a one-off size change in the browser) when a mesh does not fit."""
        if len(mesh.vertices) > self.vertex_capacity:
            self.vertex_capacity = _capacity(len(mesh.vertices))
        if len(mesh.faces) > self.face_capacity:
            self.face_capacity = _capacity(len(mesh.faces))
        return self.vertex_capacity, self.face_capacity

    def _record(self, t, grid_s, mc_s, mesh, send_s) -> dict:
        rec = {"t": t, "grid_ms": 1e3 * grid_s, "marching_cubes_ms": 1e3 * mc_s, "send_ms": 1e3 * send_s,
               "vertices": len(mesh.vertices), "faces": len(mesh.faces)}
        with self._lock:
            self.timings.append(rec)
            if self._pending is None:           # else a newer request is waiting: keep saying "computing"
                self._show_done(rec)
        return rec

    def _show_done(self, rec) -> None:
        dropped = self.requests - self.computed
        moves = (f"; {self.computed} of {self.requests} slider requests computed ({dropped} stale ones dropped)"
                 if self.requests else "")
        self.info.value = (f"t = {rec['t']:.3f}, {self.res}^3 grid, mode {getattr(self.field, 'mode', '-')}: "
                           f"field on the grid {rec['grid_ms']:.0f} ms, "
                           f"marching cubes {rec['marching_cubes_ms']:.0f} ms, "
                           f"sent in {rec['send_ms']:.1f} ms; {rec['faces']} triangles "
                           f"(capacity {self.face_capacity}){moves}")
        self.remove_class("efis-computing")

    def _show_computing(self, t: float) -> None:
        self.info.value = (f"<b>computing</b> t = {t:.3f} ({self.res}^3 grid, mode "
                           f"{getattr(self.field, 'mode', '-')}) ...")
        self.add_class("efis-computing")

    def _make(self, t: float) -> dict:
        with self._compute:
            mesh, grid_s, mc_s = self._remesh(t)
            start = time.perf_counter()
            V, I = pad_mesh(mesh.vertices, mesh.faces, *self._fit(mesh))
            _send_geometry(self.mesh, V, I)
            send_s = time.perf_counter() - start
            self.last_mesh = mesh
            return self._record(t, grid_s, mc_s, mesh, send_s)

    def update(self, t: float) -> dict:
        """Re-mesh at time ``t`` now (from code), move the slider to ``t``, send the padded arrays
        (vertices, then indices) and return the timings
        ``{"t", "grid_ms", "marching_cubes_ms", "send_ms", "vertices", "faces"}``."""
        t = float(t)
        if not 0.0 <= t <= 1.0:
            raise ValueError(f"t must lie in [0, 1], got {t}")
        self.wait()
        self._quiet = True                      # the slider follows, without a second request
        try:
            self.slider.value = t
        finally:
            self._quiet = False
        return self._make(t)

    # -- requests from the widget (slider, mode buttons): the latest one wins
    def request(self, t: float) -> None:
        """Ask for the mesh at ``t`` without waiting (what a slider move does): see the class docstring."""
        t = float(t)
        if not 0.0 <= t <= 1.0:
            raise ValueError(f"t must lie in [0, 1], got {t}")
        with self._lock:
            self.requests += 1
            self._pending = t
            self._show_computing(t)
            if self._worker is None:
                self._worker = threading.Thread(target=self._work, name="efis-live-view", daemon=True)
                self._worker.start()

    def _work(self) -> None:
        while True:
            with self._lock:
                t, self._pending = self._pending, None
                if t is None:
                    self._worker = None
                    return
                self.computed += 1
            try:
                self._make(t)
            except BaseException as e:          # shown in the view and raised by wait(), never swallowed
                with self._lock:
                    self._error, self._pending, self._worker = e, None, None
                    self.info.value = f"<b>failed</b> at t = {t:.3f}: {type(e).__name__}: {e}"
                    self.remove_class("efis-computing")
                return

    def wait(self, timeout: float | None = None) -> None:
        """Block until the view shows the latest request (re-raises an error of the worker)."""
        with self._lock:
            worker = self._worker
        if worker is not None:
            worker.join(timeout)
            if worker.is_alive():
                raise TimeoutError(f"the live view is still meshing after {timeout} s")
        if self._error is not None:
            e, self._error = self._error, None
            raise RuntimeError("the live view failed to re-mesh on a slider request") from e

    def _on_slider(self, change) -> None:
        if not self._quiet:
            self.request(change["new"])

    def _on_mode(self, change) -> None:
        with self._compute:
            self.field = _with_mode(self.base_field, change["new"])
        self.request(self.slider.value)

    # -- the static picture (no kernel)
    def poster(self) -> bytes:
        """PNG of the mesh shown now, with the faint source and target (the widget's static fallback)."""
        t = float(self.slider.value)
        return _poster_png([self.last_mesh], [f"live view, t = {t:.3f}"], self.bound)


def live(field, t: float = 0.5, *, res: int | None = None, bound: float = 1.2, mode: str | None = "meanw",
         capacity: tuple[int, int] | None = None, show_shapes: bool = True, height: int = 420,
         menu: bool = True, band: bool = True, num_threads: int | None = None) -> LiveView:
    """A live view: marching cubes of f(., t) at ``res``^3, redone when the slider moves (any t).

    Parameters
    ----------
    field : 3D SpaceTimeField (MorphField: the mode can be switched in the view)
    t : float, initial time
    res : int, grid nodes per axis; default :data:`LIVE_RES` of the field's device (64 on a CPU, where a
        move of the laptop preset's morph takes about half a second, 128 on CUDA)
    bound : float
    mode : "forw" | "backw" | "meanw" | None
    capacity : (vertices, faces), optional; default 1.5 x the largest of the first mesh, source and target
    show_shapes, height, menu, band, num_threads : as in :func:`scrub`

    Returns
    -------
    LiveView
    """
    return LiveView(field, t=t, res=res, bound=bound, mode=mode, capacity=capacity, show_shapes=show_shapes,
                    height=height, menu=menu, band=band, num_threads=num_threads)


class ValueView(StaticFallback, _widgets.VBox):
    """The widget :func:`show_values` returns: a k3d mesh coloured by a per-vertex value, with a legend.

    Attributes: ``plot`` (k3d.Plot), ``mesh`` (trimesh.Trimesh), ``values`` ((V,) ndarray), ``vmax``,
    ``label``. Its static fallback is the same colouring rendered by :func:`show_meshes`.
    """

    def __init__(self, plot, mesh, values, vmax, label, bound):
        self.plot, self.mesh, self.values, self.vmax, self.label = plot, mesh, values, vmax, label
        self.bound = float(bound)
        legend = _widgets.HTML(f"colour: {label or 'value'} from 0 (dark) to {vmax:.3g} (yellow), viridis; "
                               f"mean {values.mean():.3g}, max {values.max():.3g}")
        super().__init__([plot, legend])

    def poster(self) -> bytes:
        fig = show_meshes([self.mesh], [self.label], bound=self.bound, size=4.0, values=[self.values],
                          vmax=self.vmax, value_label=self.label)
        return figure_png(fig, dpi=80)


def show_values(mesh: trimesh.Trimesh, values, *, label: str = "", vmax: float | None = None,
                bound: float = 1.2, height: int = 380, menu: bool = False) -> ValueView:
    """A k3d view of ``mesh`` coloured by one value per vertex (e.g. a correspondence error, Fig. 11).

    Parameters
    ----------
    mesh : trimesh.Trimesh with V vertices
    values : (V,) finite array, one value per vertex
    label : what the values are (legend and poster title)
    vmax : top of the colour range [0, vmax] (default: the largest value)
    bound, height, menu : as :func:`scrub`

    Returns
    -------
    ValueView (a widget; its static fallback is a matplotlib render with a colour bar)
    """
    k3d = _k3d()
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh must be a non-empty trimesh.Trimesh, got {type(mesh).__name__}")
    v = np.asarray(values.detach().cpu().numpy() if hasattr(values, "detach") else values, dtype=np.float64)
    if v.shape != (len(mesh.vertices),):
        raise ValueError(f"values must be one per vertex, shape ({len(mesh.vertices)},), got {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("values contain NaN or infinite values")
    top = float(v.max()) if vmax is None else float(vmax)
    if not top > 0:
        top = 1.0
    plot = _new_plot(bound, height, menu)
    plot += k3d.mesh(np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.uint32),
                     attribute=v.astype(np.float32), color_map=k3d.colormaps.matplotlib_color_maps.Viridis,
                     color_range=[0.0, top], flat_shading=False, name=label or "values")
    return ValueView(plot, mesh, v, top, label, bound)


def _poster_png(meshes, titles, bound, lines=None, points=None, color=None) -> bytes:
    """A small matplotlib render (PNG bytes) of meshes: the static fallback of the 3D widgets."""
    fig = show_meshes(meshes, titles, bound=bound, size=4.0, lines=lines, points=points, colors=color)
    return figure_png(fig, dpi=80)


# ---------------------------------------------------------------------------------------- snapshots
def save_snapshot(plot, path) -> str:
    """Write k3d's standalone HTML page of a plot (or a :class:`Scrubber` / :class:`LiveView`) to ``path``.

    The page holds every keyframe and k3d's own time control and opens offline in any browser.
    Written atomically (temporary file, then ``os.replace``). Returns the path.
    """
    plot = getattr(plot, "plot", plot)
    if not hasattr(plot, "get_snapshot"):
        raise TypeError(f"expected a k3d.Plot, Scrubber or LiveView, got {type(plot).__name__}")
    path = os.fspath(path)
    if not path.lower().endswith((".html", ".htm")):
        raise ValueError(f"a snapshot is an HTML page; the path must end in .html, got {path!r}")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"folder {folder!r} for {path!r} does not exist")
    html = plot.get_snapshot()
    atomic_write(path, lambda f: f.write(html), binary=False)
    return path


# ---------------------------------------------------------------------------------------- matplotlib
def _shaded_faces(mesh: trimesh.Trimesh, color, light=(0.4, -0.6, 0.7), face_rgba=None):
    """Triangles (F, 3, 3) and Lambert-shaded RGBA face colours (F, 4) of a mesh (one colour, or
    ``face_rgba`` (F, 4) per face)."""
    from matplotlib.colors import to_rgba
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]                    # (F, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)
    light = np.asarray(light, dtype=np.float64) / np.linalg.norm(light)
    shade = 0.3 + 0.7 * np.clip(n @ light, 0.0, 1.0)                          # (F,)
    if face_rgba is None:
        rgba = np.tile(np.asarray(to_rgba(color)), (len(tri), 1))
    else:
        rgba = np.array(face_rgba, dtype=np.float64)
    rgba[:, :3] *= shade[:, None]
    return tri, rgba


def _hex(c: int) -> str:
    return f"#{c:06x}"


def show_meshes(meshes: Sequence[trimesh.Trimesh], titles: Sequence[str] | None = None, *, bound: float = 1.2,
                colors=None, view: tuple[float, float] = (20.0, -60.0), size: float = 2.4, lines=None,
                points=None, values=None, cmap: str = "viridis", vmax: float | None = None,
                value_label: str = "", title: str | None = None):
    """Matplotlib renders of meshes side by side (flat Lambert shading, painter's order).

    Parameters
    ----------
    meshes : sequence of trimesh.Trimesh (an empty mesh gives an empty panel)
    titles : one per mesh, optional
    bound : float, the largest axis limits [-bound, bound]^3 (tighter when everything drawn is smaller)
    colors : a colour or one per mesh (matplotlib colours), default the morph blue
    view : (elevation, azimuth) in degrees
    size : inches per panel
    lines : (T, N, 3) paths (e.g. trajectories), drawn in every panel over the mesh, optional
    points : (K, 3) or a list of one (K_i, 3) array per panel, drawn over the mesh, optional
    values : list of one (V_k,) per-vertex array or None per mesh, optional
        Colours those meshes by value (a face gets the mean of its vertices) with ``cmap`` over
        [0, ``vmax``] (default: the largest value), and adds a colour bar labelled ``value_label``.
    title : a title over the whole row, optional (room is made for it above the panels' titles)

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    meshes = list(meshes)
    if not meshes:
        raise ValueError("show_meshes needs at least one mesh")
    if titles is not None and len(titles) != len(meshes):
        raise ValueError(f"expected one title per mesh ({len(meshes)}), got {len(titles)}")
    if colors is None or isinstance(colors, str) or (isinstance(colors, tuple) and len(colors) in (3, 4)
                                                      and all(isinstance(c, (int, float)) for c in colors)):
        colors = [colors or _hex(COLORS["morph"])] * len(meshes)
    if len(colors) != len(meshes):
        raise ValueError(f"expected one colour per mesh ({len(meshes)}), got {len(colors)}")
    if values is not None:
        if len(values) != len(meshes):
            raise ValueError(f"expected one value array (or None) per mesh ({len(meshes)}), got {len(values)}")
        values = [None if v is None else np.asarray(v, dtype=np.float64).reshape(-1) for v in values]
        for k, (m, v) in enumerate(zip(meshes, values)):
            if v is not None and len(v) != len(m.vertices):
                raise ValueError(f"values[{k}] must have one value per vertex ({len(m.vertices)}), got {len(v)}")
        top = max((float(v.max()) for v in values if v is not None and v.size), default=1.0)
        norm = Normalize(0.0, float(vmax) if vmax is not None else (top if top > 0 else 1.0))
        colormap = plt.get_cmap(cmap)
    head = 0.3 if title else 0.0                      # inches above the panels for the row's title
    fig = plt.figure(figsize=(size * len(meshes) + (1.1 if values is not None else 0.0), size * 1.05 + head))
    # one common cube around everything drawn (the box [-bound, bound]^3 leaves the shapes small)
    pts = [np.asarray(m.vertices) for m in meshes if len(m.vertices)]
    if lines is not None:
        pts.append(np.asarray(lines).reshape(-1, 3))
    extent = min(float(bound), 1.05 * max((float(np.abs(p).max()) for p in pts), default=float(bound)))
    for k, m in enumerate(meshes):
        if not isinstance(m, trimesh.Trimesh):
            raise TypeError(f"meshes[{k}] must be a trimesh.Trimesh, got {type(m).__name__}")
        ax = fig.add_subplot(1, len(meshes), k + 1, projection="3d")
        # painter's order within the mesh only; lines and points are drawn over it (else mostly hidden)
        ax.computed_zorder = False
        if len(m.faces):
            face_rgba = None
            if values is not None and values[k] is not None:
                face_rgba = colormap(norm(values[k][np.asarray(m.faces)].mean(axis=1)))     # (F, 4)
            tri, rgba = _shaded_faces(m, colors[k], face_rgba=face_rgba)
            # edges in the face colour hide the seams that antialiasing draws between triangles
            ax.add_collection3d(Poly3DCollection(tri, facecolors=rgba, edgecolors=rgba, linewidths=0.3, zorder=1))
        if lines is not None:
            paths = np.asarray(lines)
            for j in range(paths.shape[1]):
                ax.plot(paths[:, j, 0], paths[:, j, 1], paths[:, j, 2], color=_hex(COLORS["trajectory"]), lw=0.8,
                        zorder=2)
        if points is not None:
            p = np.asarray(points[k] if isinstance(points, list) else points)
            ax.scatter(p[:, 0], p[:, 1], p[:, 2], color=_hex(COLORS["point"]), s=6, depthshade=False, zorder=3)
        ax.set(xlim=(-extent, extent), ylim=(-extent, extent), zlim=(-extent, extent))
        ax.set_box_aspect((1, 1, 1), zoom=1.25)
        ax.view_init(elev=view[0], azim=view[1])
        ax.set_axis_off()
        ax.set_title(titles[k] if titles is not None else "", fontsize=10)
    right = 1.0
    if values is not None:
        right = 1.0 - 1.1 / fig.get_figwidth()
        cax = fig.add_axes([right + 0.05 / fig.get_figwidth(), 0.15, 0.12 / fig.get_figwidth(), 0.65])
        fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=colormap), cax=cax, label=value_label)
    top = 1.0 - (0.08 * size * 1.05 + head) / fig.get_figheight()
    if title:
        fig.suptitle(title, fontsize=11, y=1.0 - 0.05 / fig.get_figheight(), va="top")
    fig.subplots_adjust(left=0, right=right, bottom=0, top=top, wspace=0)
    return fig


def compare_modes(field, t: float = 0.5, *, res: int = 64, bound: float = 1.2, num_threads: int | None = None,
                  size: float = 2.6, cmap: str = "magma_r", vmax: float | None = None, progress: bool = False):
    """f0 (Eq. 18), f1 (Eq. 19) and their blend (Sec. 5.2) at time t, so that their difference shows.

    Side by side the three meshes look alike (they differ by the training error); here f0's mesh is
    coloured by the distance of each of its vertices to f1's surface and f1's by the distance to f0's
    (exact point-to-triangle distances), on one colour scale; the blend, in between, is drawn plain.

    Parameters
    ----------
    field : MorphField or MorphResult (anything with ``field(mode)``)
    t : float in [0, 1]
    res, bound : marching-cubes grid (nodes per axis) and box
    num_threads : torch CPU threads while meshing, optional
    size : inches per panel
    cmap, vmax : colour map and top of its scale (default: the largest distance)
    progress : bool, a progress bar over the three meshes

    Returns
    -------
    matplotlib.figure.Figure with ``fig.meshes`` ({mode: Trimesh}) and ``fig.distances``
    ({"forw": (V0,) distances of f0's vertices to f1's surface, "backw": (V1,) the other way}).
    """
    t = float(t)
    if not 0.0 <= t <= 1.0:
        raise ValueError(f"t must be in [0, 1], got {t}")
    if hasattr(field, "field") and not isinstance(field, _fields.MorphField):
        fields_by_mode = {m: field.field(m) for m in _fields.MODES}
    elif isinstance(field, _fields.MorphField):
        fields_by_mode = {m: _with_mode(field, m) for m in _fields.MODES}
    else:
        raise TypeError(f"compare_modes needs a MorphField or a MorphResult, got {type(field).__name__}")
    bar = tqdm(fields_by_mode.items(), desc=f"meshing f0, f1, blend at t = {t:g}", unit="mesh", leave=False,
               total=len(fields_by_mode), disable=(not progress) or progress_disabled())
    meshes = {m: mesh_frames(f, [t], res=res, bound=bound, progress=False, num_threads=num_threads)[0]
              for m, f in bar}
    f0, f1 = meshes["forw"], meshes["backw"]
    if not (len(f0.faces) and len(f1.faces)):
        raise ValueError(f"f0 or f1 has an empty level set at t = {t} on the {res}^3 grid")
    dist = {"forw": trimesh.proximity.closest_point(f1, f0.vertices)[1],
            "backw": trimesh.proximity.closest_point(f0, f1.vertices)[1]}
    fig = show_meshes([f0, f1, meshes["meanw"]],
                      [f"$f_0$ (Eq. 18), t = {t:g}", f"$f_1$ (Eq. 19), t = {t:g}", f"blend, t = {t:g}"],
                      bound=bound, size=size, values=[dist["forw"], dist["backw"], None], cmap=cmap, vmax=vmax,
                      value_label="distance to the other surface")
    fig.meshes, fig.distances = meshes, dist
    return fig


def filmstrip(field, times=(0.0, 0.25, 0.5, 0.75, 1.0), *, res: int = 48, bound: float = 1.2,
              mode: str | None = "meanw", meshes: Sequence[trimesh.Trimesh] | None = None, progress: bool = False,
              view: tuple[float, float] = (20.0, -60.0), size: float = 2.2, num_threads: int | None = None,
              title: str | None = None):
    """A static filmstrip of the morph: the zero level set of f(., t) at a few times, side by side.

    Parameters
    ----------
    field : 3D SpaceTimeField (MorphField: ``mode`` picks f0, f1 or the blend)
    times : a few times
    res, bound : marching-cubes grid (ignored when ``meshes`` is given)
    mode : "forw" | "backw" | "meanw" | None
    meshes : precomputed meshes, one per time (e.g. ``scrubber.meshes`` at the matching times), optional
    progress : bool, a progress bar over the frames
    view, size, title : as in :func:`show_meshes`
    num_threads : int, optional, torch CPU threads while meshing (as in :func:`scrub`)

    Returns
    -------
    matplotlib.figure.Figure
    """
    times = _check_times(times)
    if meshes is None:
        _check_field(field)
        meshes = mesh_frames(_with_mode(field, mode), times, res=res, bound=bound, progress=progress,
                             num_threads=num_threads)
    elif len(meshes) != len(times):
        raise ValueError(f"expected one mesh per time: {len(times)} times, got {len(meshes)} meshes")
    return show_meshes(meshes, [f"t = {t:.2f}" for t in times], bound=bound, view=view, size=size, title=title)
