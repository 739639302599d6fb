"""The live 3D view (k3d): re-meshes the field at any t when its slider moves, in a worker thread.

Moves made while a mesh is computed replace each other (stale requests dropped); arrays are padded to a
constant capacity (:func:`efis_nb.viz.frames3d.pad_mesh`) and sent vertices first, so k3d's in-place
updates never show new indices on old vertices (tests/test_browser.py checks it in a real browser).
"""
from __future__ import annotations

import threading
import time

import ipywidgets as _widgets
import numpy as np

from efis_nb.morphing import fields as _fields
from efis_nb.util.device import default_device
from efis_nb.viz.frames3d import (
    _FAINT,
    COLORS,
    _capacity,
    _check_field,
    _field_dtype_device,
    _mesh_at,
    _threads,
    _with_mode,
    pad_mesh,
)
from efis_nb.viz.poster import StaticFallback, caption_figure, figure_png
from efis_nb.viz.scrub3d import _end_meshes, _k3d, _new_plot, _send_geometry
from efis_nb.viz.stills3d import show_meshes

__all__ = ['LiveView', 'default_live_res', 'live']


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
                                                style={"button_width": "6.5em"},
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
        fig = show_meshes([self.last_mesh], [f"live view, t = {t:.3f}"], bound=self.bound, size=4.0)
        caption_figure(fig, "live widget: run the notebook to move t")
        return figure_png(fig, dpi=80)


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
    show_shapes, height, menu, band, num_threads : as in :func:`efis_nb.viz.scrub3d.scrub`

    Returns
    -------
    LiveView
    """
    return LiveView(field, t=t, res=res, bound=bound, mode=mode, capacity=capacity, show_shapes=show_shapes,
                    height=height, menu=menu, band=band, num_threads=num_threads)
