"""3D time scrubber of a morph (k3d): keyframed meshes, a browser-side slider, overlays; value views.


The shape at time t is the zero level set of a space-time field f(., t) (Def. 2; f0, f1 or their blend,
Sec. 5.2, :class:`efis_nb.morphing.fields.MorphField`). Meshes come from marching cubes,
:func:`efis_nb.surfaces.meshing.extract_mesh`, on grids that :func:`~efis_nb.viz.frames3d.band_grid` evaluates exactly only near the
surface (the same meshes as the dense :func:`efis_nb.surfaces.meshing.evaluate_grid`, 5x fewer flow evaluations);
this module only decides what to evaluate and shows the result.

The 3D views, from most to least interactive (this module: :func:`scrub`, :func:`show_values`,
:func:`save_snapshot`; :mod:`efis_nb.viz.live3d`: the live view; :mod:`efis_nb.viz.stills3d`: static pictures;
:mod:`efis_nb.viz.frames3d`: the meshes they show)
------------------------------------------
:func:`scrub`
    Precomputes meshes at a list of times (a progress bar) and sends them once to the browser as k3d
    keyframes keyed by *frame index*: ``mesh.vertices = {"0": V0, "1": V1, ...}`` and the same for
    ``indices``, in a plot made with ``time_interpolation=False`` (interpolating index arrays garbles
    them), so ``plot.time`` is the frame index k and frame k is the mesh at ``times[k]``. The controls
    live in the browser: an ``ipywidgets.Play`` is ``jslink``-ed to the slider's integer ``index`` (a
    ``SelectionSlider`` whose labels are the times t, so the readout shows t), and the slider's index to
    ``plot.time`` (``jsdlink``). Scrubbing and playing need no kernel round trip: Play's first frame
    follows the click at once, even while the kernel is busy (tests/test_browser.py checks it with the
    kernel asleep). Options:
    the field mode (``forw``/``backw``/``meanw``), source and target shown faintly, point trajectories (k3d
    lines and moving points), landmarks, and an advected mesh (the source mesh moved by the flow: vertices
    keyframes only, its connectivity is kept).
    Payload: about ``54 A / h^2`` bytes per frame for a surface of area A on a grid of spacing
    ``h = 2 bound / (res - 1)`` (:func:`~efis_nb.viz.frames3d.estimate_payload`); measured, 21 frames at 64^3 of a sphere to a
    rounded box send 3.4 MB, and the size grows as res^2. Choose ``res`` and the frame count with that in mind
    (the scrubber says what it sent).
:class:`~efis_nb.viz.live3d.LiveView` (:func:`~efis_nb.viz.live3d.live`)
    Re-meshes at any t when the slider moves (64^3 by default on a CPU, :data:`~efis_nb.viz.live3d.LIVE_RES`), in a worker
    thread: the view says "computing" until the new mesh is sent, moves made meanwhile replace each other
    (stale requests are dropped), and it shows the grid-evaluation and marching-cubes times.
    ``update(t)`` re-meshes from code and moves the slider to t. k3d 3.2 patches same-sized buffers in
    place and, when the indices arrive before the vertices, shows new indices on old vertices; so the arrays are padded to a constant capacity
    (:func:`~efis_nb.viz.frames3d.pad_mesh`: repeated vertex, degenerate triangles) and sent in one state message with the keys
    in the order vertices, indices (tests/test_browser.py checks the picture in a real browser).
:func:`~efis_nb.viz.stills3d.filmstrip`, :func:`~efis_nb.viz.stills3d.show_meshes`
    Static matplotlib renders (what a notebook viewer such as GitHub shows).
:func:`save_snapshot`
    k3d's self-contained HTML page (all keyframes and a working time control, offline; its time is the
    frame index).
:func:`~efis_nb.viz.stills3d.compare_modes`
    f0, f1 and the blend at one t, f0 and f1 coloured by their distance to each other.

Without a kernel (GitHub, nbconvert) a widget's output shows a PNG of its current frame and one line,
"live widget: run the notebook to scrub" (:mod:`efis_nb.viz.poster`).
"""
from __future__ import annotations

import os
import time

import ipywidgets as _widgets
import numpy as np
import trimesh

from efis_nb.morphing import fields as _fields
from efis_nb.surfaces import meshing
from efis_nb.util.atomic import atomic_write
from efis_nb.viz.frames3d import (
    _FAINT,
    COLORS,
    Keyframes,
    _check_field,
    _check_times,
    _threads,
    _with_mode,
    advected_keyframes,
    mesh_frames,
    mesh_keyframes,
    time_key,
)
from efis_nb.viz.poster import StaticFallback, caption_figure, figure_png, sheet_frames
from efis_nb.viz.stills3d import _hex, show_meshes

__all__ = ['Scrubber', 'save_snapshot', 'scrub']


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


#: Which axis is drawn up: "z" (the package's shapes, and matplotlib's default) or "y" (the articulated
#: figure stands along y). For "y" the posters turn the geometry by :data:`Y_UP` (y -> z) for matplotlib.
UPS = ("z", "y")
Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _check_up(up: str) -> str:
    if up not in UPS:
        raise ValueError(f"up must be one of {UPS}, got {up!r}")
    return up


def _camera(bound: float, up: str = "z") -> list[float]:
    s = float(bound) / 1.2
    if _check_up(up) == "y":     # the same view as "z" turned by Y_UP: the figure stands upright
        return [1.55 * s, 1.3 * s, 1.9 * s, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]   # eye, target, up (y)
    return [1.55 * s, -1.9 * s, 1.3 * s, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]     # eye, target, up (z)


def _upright(x, up: str):
    """Points (..., 3), or a mesh, as matplotlib (z up) should draw them for a plot with ``up``."""
    if up == "z" or x is None:
        return x
    if isinstance(x, trimesh.Trimesh):
        return trimesh.Trimesh(np.asarray(x.vertices) @ Y_UP.T, x.faces, process=False)
    return np.asarray(x) @ Y_UP.T


def _new_plot(bound: float, height: int, menu: bool, up: str = "z"):
    k3d = _k3d()
    plot = k3d.plot(time_interpolation=False, camera_auto_fit=False, grid_auto_fit=False, grid_visible=False,
                    axes_helper=0.0, height=int(height), menu_visibility=bool(menu),
                    grid=(-bound, -bound, -bound, bound, bound, bound))
    plot.camera = _camera(bound, up)
    return plot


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
def _time_labels(times) -> list[str]:
    """The slider's labels of ``times``: t with 3 decimals, or 4 where 3 would repeat a label."""
    for digits in (3, 4):
        labels = [f"{float(t):.{digits}f}" for t in times]
        if len(set(labels)) == len(labels):
            return labels
    return [time_key(t) for t in times]        # distinct: _check_times refuses equal keyframe keys


def _play_interval_ms(times, time_speed: float) -> int:
    """Milliseconds per frame of the Play button: ``time_speed`` model time per second (at least 20 ms)."""
    if len(times) < 2:
        return 200
    if not time_speed > 0:
        raise ValueError(f"time_speed must be positive, got {time_speed}")
    return max(20, round(1000.0 * (float(times[-1]) - float(times[0])) / (len(times) - 1) / time_speed))


def _by_frame(series: dict, times) -> dict:
    """A time series keyed by :func:`time_key` of t, re-keyed by frame index ("0", "1", ...) for k3d."""
    return {str(k): series[time_key(t)] for k, t in enumerate(times)}


class Scrubber(StaticFallback, _widgets.VBox):
    """The widget :func:`scrub` returns: a k3d plot, a Play button and a time slider, all in the browser.

    ``plot.time`` is the frame index k (the keyframes are keyed "0", "1", ...): the Play button's integer
    value is ``jslink``-ed to the slider's ``index``, and the slider's ``index`` drives ``plot.time``
    (``jsdlink``), so playing and scrubbing run in the browser without the kernel. The slider is a
    ``SelectionSlider`` over the times (its options are ``(label, t)`` pairs): its readout shows t, its
    ``value`` is ``times[index]``.

    Attributes
    ----------
    plot : k3d.Plot
    slider : ipywidgets.SelectionSlider  (``index``: the frame, ``value``: its time t, readout: t)
    play : ipywidgets.Play               (integer frame index, ``jslink``-ed to ``slider.index``)
    link : the Play <-> slider jslink; time_link : the slider -> ``plot.time`` jsdlink
    info : ipywidgets.HTML           (frames, resolution, payload, precompute time)
    times : (T,) ndarray
    meshes : list of T trimesh.Trimesh or None (marching-cubes frames; None with ``show_field=False``)
    keyframes : dict name -> Keyframes of the objects with time series ("morph", "advected", ...), keyed
        by :func:`~efis_nb.viz.frames3d.time_key` of t (k3d gets the same arrays keyed by frame index)
    payload_bytes : int, bytes of all arrays sent to the browser
    precompute_s : float, seconds spent meshing (and advecting)
    """

    def __init__(self, plot, times, meshes, keyframes, payload_bytes, precompute_s, res, bound, up="z",
                 time_speed: float = 0.25):
        self.plot, self.times, self.meshes, self.up = plot, times, meshes, _check_up(up)
        self.keyframes, self.payload_bytes, self.precompute_s = keyframes, payload_bytes, precompute_s
        n = len(times)
        self.slider = _widgets.SelectionSlider(options=list(zip(_time_labels(times), (float(t) for t in times))),
                                               index=0, description="t", continuous_update=True,
                                               layout=_widgets.Layout(flex="1 1 auto", width="auto"))
        self.play = _widgets.Play(value=0, min=0, max=n - 1, step=1, interval=_play_interval_ms(times, time_speed),
                                  description="Play", tooltip="play t in the browser (no kernel round trip)",
                                  layout=_widgets.Layout(flex="0 0 auto", width="auto"))
        self.link = _widgets.jslink((self.play, "value"), (self.slider, "index"))
        self.time_link = _widgets.jsdlink((self.slider, "index"), (plot, "time"))
        self.info = _widgets.HTML(
            f"{n} frames at {res}^3 over [-{bound}, {bound}]^3, t in [{times[0]:g}, {times[-1]:g}]: "
            f"{payload_bytes / 1e6:.2f} MB sent once, precomputed in {precompute_s:.1f} s; "
            "the slider and Play run in the browser.")
        self.bound = float(bound)
        super().__init__([plot, _widgets.HBox([self.play, self.slider], layout=_widgets.Layout(width="100%")),
                          self.info])
        self.add_class("efis-scrubber")          # a handle for styling and for tests/test_browser.py

    def frame_index(self) -> int:
        """Index of the precomputed time the slider is at (the frame k3d shows, ``plot.time``)."""
        return int(self.slider.index)

    def show(self, t: float) -> int:
        """Move the slider (and so the picture) to the precomputed time nearest ``t``; returns its index."""
        k = int(np.argmin(np.abs(self.times - float(t))))
        self.slider.index = k
        return k

    def poster(self) -> bytes:
        """PNG of a contact sheet (the widget's static fallback): the first, middle and last frames and the
        one shown now (its title says so), each with the morph's mesh, else the advected mesh, the
        trajectories and moving points, the landmarks and their targets, when there are some; the line
        "live widget: run the notebook to scrub" is written under the panels."""
        current = self.frame_index()
        color = _hex(COLORS["morph"])
        picks = sheet_frames(len(self.times), current)
        meshes, titles, points = [], [], []
        lines = None
        if "trajectory points" in self.keyframes:
            pos = self.keyframes["trajectory points"].vertices
            lines = _upright(np.stack([pos[time_key(t)] for t in self.times]), self.up)     # (T, N, 3)
        targets = self.keyframes.get("landmark targets")
        for k in picks:
            key = time_key(self.times[k])
            if self.meshes is not None:
                mesh = self.meshes[k]
            elif "advected" in self.keyframes:
                kf = self.keyframes["advected"]
                mesh, color = trimesh.Trimesh(kf.vertices[key], kf.indices, process=False), _hex(COLORS["advected"])
            else:
                mesh = trimesh.Trimesh()
            meshes.append(_upright(mesh, self.up))
            titles.append(f"t = {self.times[k]:.2f}" + (" (slider)" if k == current else ""))
            pts = [self.keyframes[name].vertices[key] for name in ("trajectory points", "landmarks")
                   if name in self.keyframes]
            if targets is not None:
                pts.append(targets)
            points.append(_upright(np.concatenate(pts), self.up) if pts else None)
        if all(p is None for p in points):
            points = None
        else:
            points = [np.zeros((0, 3)) if p is None else p for p in points]
        fig = show_meshes(meshes, titles, bound=self.bound, size=2.6, lines=lines, points=points, colors=color)
        caption_figure(fig)
        return figure_png(fig, dpi=80)


def scrub(field, times=None, *, res: int = 64, bound: float = 1.2, mode: str | None = "meanw",
          trajectories=None, landmarks=None, show_shapes: bool = True, progress: bool = True,
          advected_mesh: trimesh.Trimesh | None = None, show_field: bool = True, flow=None, t0: float = 0.0,
          height: int = 420, menu: bool = True, time_speed: float = 0.25, band: bool = True,
          num_threads: int | None = None, up: str = "z") -> Scrubber:
    """A k3d time scrubber of a 3D morph: meshes precomputed at ``times``, scrubbed in the browser.

    Parameters
    ----------
    field : SpaceTimeField with dim 3 (e.g. ``MorphResult.field()``, a :class:`~efis_nb.morphing.fields.MorphField`)
    times : (T,) increasing times, default 21 in [0, 1] (``np.linspace(0, 1, 21)``)
    res : int, marching-cubes grid nodes per axis (payload grows as res^2, see :func:`estimate_payload`)
    bound : float, meshing box [-bound, bound]^3
    mode : "forw" | "backw" | "meanw" | None
        f0 (Eq. 18), f1 (Eq. 19) or their blend (Sec. 5.2), for a MorphField; None or other fields: as given.
    trajectories : (N, 3) points at time ``t0``, or (T', N, 3) positions, optional
        Points are advected with the flow to every time (:func:`efis_nb.morphing.fields.trajectories`); paths are drawn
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
    time_speed : float, model time per second of the Play button (its interval between frames is
        ``(times[-1] - times[0]) / (T - 1) / time_speed`` seconds, at least 20 ms)
    band : bool, evaluate the field exactly only near the surface (:func:`band_grid`, the same meshes for
        Lipschitz fields, several times faster); False: the dense grid of :func:`efis_nb.morphing.fields.mesh_sequence`
    num_threads : int, optional, torch CPU threads while precomputing (None: unchanged; one is much faster
        on a small shared CPU, see ``TrainConfig.num_threads``)
    up : "z" (default) or "y": the axis drawn up, in k3d and in the poster ("y" for the articulated figure,
        which stands along y)

    Returns
    -------
    Scrubber (an ipywidgets VBox; display it, or ``save_snapshot(scrubber, path)``)
    """
    _check_field(field)
    times = _check_times(np.linspace(0.0, 1.0, 21) if times is None else times)
    field = _with_mode(field, mode)
    flow = _flow_of(field, flow)
    plot = _new_plot(bound, height, menu, _check_up(up))
    # k3d's own animation (its menu, a saved snapshot) in frames per second: plot.time is the frame index
    span = float(times[-1] - times[0]) if len(times) > 1 else 1.0
    plot.time_speed = float(time_speed) * max(len(times) - 1, 1) / (span if span > 0 else 1.0)
    plot.time = 0.0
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
        plot += k3d.mesh(_by_frame(kf.vertices, times), _by_frame(kf.indices, times), color=COLORS["morph"],
                         flat_shading=False, name="morph")
    if advected_mesh is not None:
        if flow is None:
            raise ValueError("advected_mesh needs a flow: pass flow= or a field with a .flow (MorphField)")
        with _threads(num_threads):
            kf = advected_keyframes(advected_mesh, flow, times, t0=t0)
        keyframes["advected"] = kf
        plot += k3d.mesh(_by_frame(kf.vertices, times), kf.indices, color=COLORS["advected"], flat_shading=False,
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
    return Scrubber(plot, times, meshes, keyframes, payload, precompute_s, res, bound, up, time_speed)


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
        plot += k3d.points(_by_frame(pos, times), color=COLORS["point"], point_size=0.035, shader="3d",
                           name="moving points")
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
        plot += k3d.points(_by_frame(pos, times), color=COLORS["landmark0"], point_size=0.05, shader="3d",
                           name="landmarks")
        n += sum(p.nbytes for p in pos.values())
    else:
        plot += k3d.points(x0.astype(np.float32), color=COLORS["landmark0"], point_size=0.05, shader="3d",
                           name="landmarks")
        n += x0.size * 4
    if x1 is not None:
        keyframes["landmark targets"] = x1                 # fixed points (the poster draws them)
        plot += k3d.points(x1.astype(np.float32), color=COLORS["landmark1"], point_size=0.05, shader="3d",
                           name="landmark targets")
        n += x1.size * 4
    return n


class ValueView(StaticFallback, _widgets.VBox):
    """The widget :func:`show_values` returns: a k3d mesh coloured by a per-vertex value, with a legend.

    Attributes: ``plot`` (k3d.Plot), ``mesh`` (trimesh.Trimesh), ``values`` ((V,) ndarray), ``vmax``,
    ``label``. Its static fallback is the same colouring rendered by :func:`show_meshes`.
    """

    def __init__(self, plot, mesh, values, vmax, label, bound, up="z"):
        self.plot, self.mesh, self.values, self.vmax, self.label = plot, mesh, values, vmax, label
        self.up = _check_up(up)
        self.bound = float(bound)
        legend = _widgets.HTML(f"colour: {label or 'value'} from 0 (dark) to {vmax:.3g} (yellow), viridis; "
                               f"mean {values.mean():.3g}, max {values.max():.3g}")
        super().__init__([plot, legend])

    def poster(self) -> bytes:
        fig = show_meshes([_upright(self.mesh, self.up)], [self.label], bound=self.bound, size=4.0,
                          values=[self.values], vmax=self.vmax, value_label=self.label)
        caption_figure(fig)
        return figure_png(fig, dpi=80)


def show_values(mesh: trimesh.Trimesh, values, *, label: str = "", vmax: float | None = None,
                bound: float = 1.2, height: int = 380, menu: bool = False, up: str = "z") -> ValueView:
    """A k3d view of ``mesh`` coloured by one value per vertex (e.g. a correspondence error, Fig. 11).

    Parameters
    ----------
    mesh : trimesh.Trimesh with V vertices
    values : (V,) finite array, one value per vertex
    label : what the values are (legend and poster title)
    vmax : top of the colour range [0, vmax] (default: the largest value)
    bound, height, menu, up : as :func:`scrub`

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
    plot = _new_plot(bound, height, menu, _check_up(up))
    plot += k3d.mesh(np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.uint32),
                     attribute=v.astype(np.float32), color_map=k3d.colormaps.matplotlib_color_maps.Viridis,
                     color_range=[0.0, top], flat_shading=False, name=label or "values")
    return ValueView(plot, mesh, v, top, label, bound, up)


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
