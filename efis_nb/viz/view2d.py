"""Pictures of 2D flows and morphs: matplotlib figures and an ipywidgets time scrubber.

What is here, and which part of the paper each picture illustrates:

* :func:`rigid_motion`, :func:`trajectory_crossings`, :func:`spacetime_separation`, :func:`plot_lifting`:
  Fig. 2 / Sec. 3.1. A simultaneous rotation and translation of a 2D shape makes vertex trajectories
  cross in R^2 (two vertices pass through the same point p at different times and then go different
  ways), so no flow of R^2 (Definition 1) produces it; lifted to space-time (x, y, t) the curves never
  meet (Eq. 1).
* :func:`plot_grid_deformation`: psi_t or phi((., 0), t) applied to a grid over time (Sec. 4, Eq. 4).
* :func:`plot_trajectories`: point trajectories, (T, N, 2) arrays from
  :func:`efis_nb.morphing.fields.trajectories`.
* :func:`scrub`, :func:`filmstrip`: the advected implicit value f(x, t) as an image with its zero level
  set, and point trajectories, over time (Fig. 22): a widget with a time slider (frames precomputed, so
  scrubbing only swaps images) and its static counterpart.
* :func:`filmstrips`: several morphs of the same pair, one filmstrip row each, in one figure (the Fig. 6 and
  Fig. 22 comparisons; notebook 06).
* :func:`compare_modes`: f0 (forw, Eq. 18), f1 (backw, Eq. 19) and the blend (meanw, Sec. 5.2) at one t.
* :func:`motion_profile`, :func:`plot_motion_profiles`, :func:`plot_advected_curves`: how a morph spreads
  its motion over time (the share of the final displacement reached at t; Neural Flows move late,
  Sec. 6.1, App. E), and curves carried explicitly by several models side by side.

Conventions. Arrays follow :mod:`efis_nb.surfaces.meshing`: the grid has ``res`` nodes per axis over
``[-bound, bound]``, ``grid[i, j]`` is the value at ``(x_i, y_j)`` (axis 0 is x), and images are drawn
with ``imshow(grid.T, origin="lower")``. Implicit values are negative inside: the colour map shows the
inside in blue and the outside in red, with one symmetric colour scale for all frames of a figure.

The ``field`` arguments accept a :class:`efis_nb.morphing.task.MorphResult` (anything with a ``field(mode)``
method and a ``flow``), a :class:`efis_nb.morphing.fields.MorphField` (rebuilt with the requested ``mode``), or
any other 2D space-time field with ``dim == 2`` and ``at(t)`` (``mode`` does not apply to those, and
trajectories must then be given as a (T, N, 2) array).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import ipywidgets as widgets
import numpy as np
import torch
from tqdm.auto import tqdm

from efis_nb.morphing.metrics import motion_profile  # noqa: F401  (a measure; re-exported: view2d.motion_profile)
from efis_nb.util.device import progress_disabled
from efis_nb.viz.poster import StaticFallback, figure_png, png_sheet, sheet_frames

__all__ = [
    "Scrubber",
    "compare_modes",
    "filmstrip",
    "filmstrips",
    "motion_profile",
    "plot_advected_curves",
    "plot_coupling_layer",
    "plot_grid_deformation",
    "plot_lifting",
    "plot_motion_profiles",
    "plot_trajectories",
    "rigid_motion",
    "scrub",
    "spacetime_separation",
    "trajectory_crossings",
]

_CMAP = "coolwarm"            # blue below 0 (inside), red above 0 (outside)
_TRAJ = "gold"                # trajectories on the images
_MODE_TITLES = {"forw": "forw: f0 = g0(phi((x,t),-t))", "backw": "backw: f1 = g1(phi((x,t),1-t))",
                "meanw": "meanw: (1-t) f0 + t f1"}


# ---------------------------------------------------------------------------------------- Fig. 2
def rigid_motion(points, times, *, angle: float = math.pi, translation=(1.2, 0.0), centre=None) -> np.ndarray:
    """Trajectories of a simultaneous rotation and translation (Fig. 2): (T, N, 2).

    x(t) = c + t T + R(angle t) (x0 - c): at t = 0 the points are x0, at t = 1 they are rotated by
    ``angle`` about ``c`` and moved by ``T``. Every x -> x(t) is a rigid motion (distances between points
    are preserved at each t), yet the trajectories of different points can cross (see
    :func:`trajectory_crossings`), so the motion is no flow of R^2.

    Parameters
    ----------
    points : (N, 2) array-like
        Positions x0 at t = 0 (e.g. the vertices of a polygon S0).
    times : (T,) array-like of floats
    angle : float
        Rotation angle at t = 1, radians (counter-clockwise).
    translation : (2,) array-like
        T, the translation at t = 1.
    centre : (2,) array-like, optional
        Centre of rotation c (default: the mean of the points).

    Returns
    -------
    (T, N, 2) float64 ndarray, ``[k, n]`` = x_n(t_k).
    """
    x0 = np.asarray(points, dtype=np.float64)
    if x0.ndim != 2 or x0.shape[1] != 2 or len(x0) == 0:
        raise ValueError(f"points must be a non-empty (N, 2) array, got shape {x0.shape}")
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if t.size == 0:
        raise ValueError("times must hold at least one time")
    tr = np.asarray(translation, dtype=np.float64).reshape(-1)
    if tr.shape != (2,):
        raise ValueError(f"translation must have 2 components, got {tr.shape}")
    c = x0.mean(axis=0) if centre is None else np.asarray(centre, dtype=np.float64).reshape(-1)
    if c.shape != (2,):
        raise ValueError(f"centre must have 2 components, got {c.shape}")
    if not (np.isfinite(x0).all() and np.isfinite(t).all() and np.isfinite(tr).all() and np.isfinite(c).all()
            and math.isfinite(angle)):
        raise ValueError("points, times, angle, translation and centre must be finite")
    a = angle * t                                                       # (T,)
    cos, sin = np.cos(a)[:, None], np.sin(a)[:, None]                  # (T, 1)
    r = x0 - c                                                          # (N, 2)
    rx = cos * r[None, :, 0] - sin * r[None, :, 1]                      # (T, N)
    ry = sin * r[None, :, 0] + cos * r[None, :, 1]
    return np.stack([rx, ry], axis=-1) + c + t[:, None, None] * tr      # (T, N, 2)


def trajectory_crossings(traj, times, *, min_dt: float = 1e-6) -> list[dict]:
    """Where trajectories of different points cross in R^2 at different times.

    The trajectories are polylines through ``traj[:, n]``; every pair of segments of two different
    points is intersected exactly. A crossing of points i and j at p with times t_i != t_j is what
    Definition 1 forbids: a flow would have to send p along one trajectory only (phi(p, s) is unique).

    Parameters
    ----------
    traj : (T, N, 2) array-like, positions at ``times``
    times : (T,) increasing times
    min_dt : float
        Crossings whose two times differ by less than this are not reported (those would be points
        meeting at the same time, which no bijection allows anyway).

    Returns
    -------
    list of dict ``{"i", "j", "point" (2,), "t_i", "t_j"}``, i < j, with the crossing times interpolated
    linearly along the segments; sorted by (i, j, t_i).
    """
    P = _trajectory_array(traj)
    t = _times_for(P, times)
    T, N, _ = P.shape
    if T < 2:
        return []
    a, b = P[:-1], P[1:]                                  # (T-1, N, 2) segment starts / ends
    out = []
    for i in range(N):
        for j in range(i + 1, N):
            p, r = a[:, i][:, None], (b[:, i] - a[:, i])[:, None]      # (S, 1, 2)
            q, s = a[:, j][None], (b[:, j] - a[:, j])[None]            # (1, S, 2)
            denom = _cross(r, s)                                       # (S, S)
            qp = q - p
            with np.errstate(divide="ignore", invalid="ignore"):
                u = _cross(qp, s) / denom                              # along segment of i
                v = _cross(qp, r) / denom                              # along segment of j
            hit = (denom != 0) & (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
            for ki, kj in zip(*np.nonzero(hit)):
                ti = t[ki] + u[ki, kj] * (t[ki + 1] - t[ki])
                tj = t[kj] + v[ki, kj] * (t[kj + 1] - t[kj])
                if abs(ti - tj) < min_dt:
                    continue
                point = a[ki, i] + u[ki, kj] * (b[ki, i] - a[ki, i])
                out.append({"i": i, "j": j, "point": point, "t_i": float(ti), "t_j": float(tj)})
    # a crossing exactly at a shared segment end is found twice: keep one
    out.sort(key=lambda c: (c["i"], c["j"], c["t_i"]))
    dedup = []
    for c in out:
        if dedup and (c["i"], c["j"]) == (dedup[-1]["i"], dedup[-1]["j"]) \
                and abs(c["t_i"] - dedup[-1]["t_i"]) < min_dt and abs(c["t_j"] - dedup[-1]["t_j"]) < min_dt:
            continue
        dedup.append(c)
    return dedup


def spacetime_separation(traj) -> float:
    """Smallest distance between two lifted trajectories (x_i(t), t), (x_j(t), t) at equal times.

    Lifted to space-time, two trajectories can only meet at the same t, so this minimum over times
    and pairs (i != j) is the distance between the lifted curves, with x(t) interpolated linearly
    between the samples. It is > 0 exactly when the lifted curves never meet (Eq. 1: trajectories
    never cross in R^{d+1}).

    Parameters
    ----------
    traj : (T, N, 2) array-like (N >= 2)

    Returns
    -------
    float
    """
    P = _trajectory_array(traj)
    T, N, _ = P.shape
    if N < 2:
        raise ValueError(f"spacetime_separation needs at least 2 trajectories, got {N}")
    iu, ju = np.triu_indices(N, k=1)
    D = P[:, iu] - P[:, ju]                                  # (T, pairs, 2) differences x_i - x_j
    best = float(np.linalg.norm(D, axis=-1).min())
    if T >= 2:                                               # min over s in [0, 1] of |(1-s) d0 + s d1|
        d0, e = D[:-1], D[1:] - D[:-1]
        ee = (e * e).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.clip(np.where(ee > 0, -(d0 * e).sum(-1) / ee, 0.0), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(d0 + s[..., None] * e, axis=-1).min()))
    return best


def plot_lifting(polygon, *, angle: float = math.pi, translation=(1.2, 0.0), n_times: int = 201,
                 snapshots: Sequence[float] = (0.0, 0.25, 0.5, 0.75, 1.0), highlight=None, figsize=(11, 4.6)):
    """Fig. 2: a rotating and translating polygon, its crossing trajectories in R^2 and the lifted,
    non-crossing curves in space-time (x, y, t).

    Parameters
    ----------
    polygon : (M, 2) array-like
        Vertices of S0 (a closing repeated vertex is dropped). Each vertex gets a trajectory.
    angle, translation
        The motion at t = 1, see :func:`rigid_motion` (rotation about the polygon's vertex mean).
    n_times : int
        Samples of t in [0, 1] for the trajectories.
    snapshots : sequence of floats
        Times at which the shape is drawn (S0 = t 0, S1 = t 1).
    highlight : (i, j), optional
        Two vertex indices whose crossing is marked ``p`` (default: the pair of the first crossing found).

    Returns
    -------
    matplotlib.figure.Figure with two axes: ``axes[0]`` in R^2, ``axes[1]`` a 3D axis (x, y, t).
    Attributes ``fig.crossings`` (from :func:`trajectory_crossings`) and ``fig.trajectories`` (T, M, 2).
    """
    import matplotlib.pyplot as plt

    V = np.asarray(polygon, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 2 or len(V) < 3:
        raise ValueError(f"polygon must be an (M, 2) array with M >= 3, got shape {V.shape}")
    if np.array_equal(V[0], V[-1]):
        V = V[:-1]
    if n_times < 2:
        raise ValueError(f"n_times must be >= 2, got {n_times}")
    times = np.linspace(0.0, 1.0, n_times)
    traj = rigid_motion(V, times, angle=angle, translation=translation)
    crossings = trajectory_crossings(traj, times)
    snap = np.asarray(list(snapshots), dtype=np.float64)
    shapes_t = rigid_motion(V, snap, angle=angle, translation=translation)        # (S, M, 2)

    fig = plt.figure(figsize=figsize)
    ax2 = fig.add_subplot(1, 2, 1)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    colors = plt.get_cmap("tab10")(np.arange(len(V)) % 10)
    grey = plt.get_cmap("Greys")
    for k, (tk, S) in enumerate(zip(snap, shapes_t)):
        closed = np.vstack([S, S[:1]])
        shade = grey(0.35 + 0.55 * tk)
        ax2.fill(closed[:, 0], closed[:, 1], color=shade, alpha=0.18 if 0 < tk < 1 else 0.35, lw=0)
        ax2.plot(closed[:, 0], closed[:, 1], color=shade, lw=1.6 if tk in (0, 1) else 0.8)
        ax3.plot(closed[:, 0], closed[:, 1], np.full(len(closed), tk), color=shade, lw=1.0)
    for lbl, S in (("$S_0$", shapes_t[0]), ("$S_1$", shapes_t[-1])):
        if snap[0] == 0 and lbl == "$S_0$" or snap[-1] == 1 and lbl == "$S_1$":
            ax2.annotate(lbl, S.mean(axis=0), ha="center", va="center", fontsize=12)
    for n in range(len(V)):
        ax2.plot(traj[:, n, 0], traj[:, n, 1], color=colors[n], lw=1.4)
        ax3.plot(traj[:, n, 0], traj[:, n, 1], times, color=colors[n], lw=1.4)
    pick = None
    if highlight is not None:
        i, j = sorted(int(k) for k in highlight)
        pick = next((c for c in crossings if (c["i"], c["j"]) == (i, j)), None)
        if pick is None:
            raise ValueError(f"the trajectories of vertices {i} and {j} do not cross")
    elif crossings:
        pick = crossings[0]
    if pick is not None:
        p = pick["point"]
        ax2.plot(*p, "ko", ms=6, zorder=5)
        ax2.annotate(f"p  ($t$={pick['t_i']:.2f} and {pick['t_j']:.2f})", p, xytext=(6, 6),
                     textcoords="offset points", fontsize=9)
        for key, n in (("t_i", pick["i"]), ("t_j", pick["j"])):
            ax3.plot([p[0]], [p[1]], [pick[key]], "o", color=colors[n], ms=5)
        ax3.plot([p[0], p[0]], [p[1], p[1]], [pick["t_i"], pick["t_j"]], "k:", lw=1)
    ax2.set_aspect("equal")
    ax2.set_title(f"in $R^2$: {len(crossings)} crossing(s) of vertex trajectories")
    ax2.set_xlabel("x")
    ax2.set_ylabel("y")
    ax3.set_xlabel("x")
    ax3.set_ylabel("y")
    ax3.set_zlabel("t")
    ax3.set_title("lifted to $(x, y, t)$: the curves never meet")
    ax3.view_init(elev=18, azim=-60)
    fig.tight_layout()
    fig.crossings, fig.trajectories = crossings, traj
    return fig


# ---------------------------------------------------------------------------------------- grids, paths
def plot_grid_deformation(transform, times: Sequence[float], *, kind: str = "phi", bound: float = 1.0,
                          n_lines: int = 11, n_samples: int = 101, axes=None, color="C0", title: str | None = None,
                          panel_size: float = 2.6):
    """A grid over [-bound, bound]^2 deformed at several times, one panel per time.

    Parameters
    ----------
    transform : EFISFlow-like module or callable
        A flow (``flow(x, t0, t)``, ``flow.psi(x, t)``), used according to ``kind``, or any callable
        ``transform(x, t)`` with x an (N, 2) tensor and t a float, returning (N, 2).
    times : sequence of floats
    kind : ``"phi"`` or ``"psi"``
        For a flow: ``"phi"`` draws phi((x, 0), t) (Eq. 4), the identity at t = 0; ``"psi"`` draws psi_t(x)
        (which need not be the identity at any t). Ignored for a plain callable.
    bound, n_lines, n_samples : the grid: ``n_lines`` lines per direction, ``n_samples`` points per line.
    axes : sequence of matplotlib axes, optional (one per time); default: a new figure with one row.
    color : line colour; the undeformed grid is drawn in light grey underneath.
    title : optional figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt

    times = [float(t) for t in times]
    if not times:
        raise ValueError("times must hold at least one time")
    fn = _as_transform(transform, kind)
    dtype, device = _dtype_device(transform)
    u = np.linspace(-bound, bound, n_lines)
    s = np.linspace(-bound, bound, n_samples)
    # lines of constant x, then of constant y: (2 n_lines, n_samples, 2)
    lines = np.concatenate([np.stack(np.broadcast_arrays(u[:, None], s[None, :]), -1),
                            np.stack(np.broadcast_arrays(s[None, :], u[:, None]), -1)])
    flat = torch.as_tensor(lines.reshape(-1, 2), dtype=dtype, device=device)
    if axes is None:
        fig, axes = plt.subplots(1, len(times), figsize=(panel_size * len(times), panel_size + 0.3),
                                 squeeze=False)
        axes = axes[0]
    else:
        axes = list(np.ravel(axes))
        if len(axes) != len(times):
            raise ValueError(f"axes must hold one axis per time: {len(times)} times, {len(axes)} axes")
        fig = axes[0].figure
    for ax, t in zip(axes, times):
        with torch.no_grad():
            y = fn(flat, t)
        y = _to_numpy(y, (flat.shape[0], 2), "transform(x, t)").reshape(lines.shape)
        for line in lines:
            ax.plot(line[:, 0], line[:, 1], color="0.85", lw=0.6)
        for line in y:
            ax.plot(line[:, 0], line[:, 1], color=color, lw=0.8)
        ax.set_aspect("equal")
        ax.set_title(f"t = {t:g}", fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_coupling_layer(transform, t: float = 0.5, *, kept=(0,), bound: float = 1.0, panel_size: float = 2.8):
    """The paper's Fig. 3, a coupling layer as a diagram, beside what one layer does to a grid in 2D.

    Parameters
    ----------
    transform : callable ``transform(x, t)``, x an (N, 2) float64 tensor, t a float, returning (N, 2):
        one coupling layer at time t (for instance a layer written out from Eq. 8).
    t : the time at which the grid is deformed.
    kept : the kept block I of that layer, (0,) (x kept, y changed) or (1,); labels the diagram.
    bound, panel_size : the grid's extent [-bound, bound]^2 and the panels' size in inches.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyBboxPatch

    kept = tuple(int(i) for i in kept)
    if kept not in ((0,), (1,)):
        raise ValueError(f"kept must be (0,) or (1,) for a 2D layer, got {kept}")
    xi, xj = ("x", "y") if kept == (0,) else ("y", "x")
    fig, (ax, ax_grid) = plt.subplots(1, 2, figsize=(2.2 * panel_size, panel_size + 0.3),
                                      gridspec_kw={"width_ratios": [1.45, 1.0]})
    ax.set(xlim=(0, 10), ylim=(0, 6))
    ax.axis("off")

    def box(x, y, w, h, text, color):
        ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.1", fc=color, ec="0.3", lw=0.8))
        ax.text(x + w / 2, y + h / 2, text, ha="center", va="center", fontsize=9)

    def arrow(x0, y0, x1, y1, text=None):
        ax.annotate("", xy=(x1, y1), xytext=(x0, y0), arrowprops={"arrowstyle": "->", "lw": 1.0, "color": "0.2"})
        if text:
            ax.text((x0 + x1) / 2, (y0 + y1) / 2 + 0.2, text, ha="center", fontsize=8)

    box(0.2, 4.3, 1.6, 0.9, f"$x_I = {xi}$", "#dbe9f6")
    box(0.2, 0.8, 1.6, 0.9, f"$x_J = {xj}$", "#fde3c8")
    box(0.2, 2.6, 1.6, 0.9, "$t$", "#eeeeee")
    box(3.3, 3.3, 2.2, 1.0, "$s(x_I, t)$\nSIREN", "#e4f2e4")
    box(3.3, 1.7, 2.2, 1.0, "$v(x_I, t)$\nSIREN", "#e4f2e4")
    box(7.2, 4.3, 2.6, 0.9, "$y_I = x_I$", "#dbe9f6")
    box(6.6, 0.8, 3.2, 0.9, "$y_J = e^{s} \\odot x_J + v$", "#fde3c8")
    arrow(1.9, 4.75, 7.1, 4.75)
    for y_net in (3.8, 2.2):
        arrow(1.9, 4.5, 3.2, y_net)
        arrow(1.9, 3.05, 3.2, y_net)
    arrow(5.6, 3.8, 7.4, 1.8, "scale")
    arrow(5.6, 2.2, 7.0, 1.75, "shift")
    arrow(1.9, 1.25, 6.5, 1.25)
    ax.set_title("one coupling layer (Eq. 8; Fig. 3)", fontsize=10)
    plot_grid_deformation(transform, [t], axes=[ax_grid], bound=bound, color="C1")
    ax_grid.set_title(f"t = {t:g}: points move along {xj} only", fontsize=9)
    fig.tight_layout()
    return fig


def plot_trajectories(traj, *, times=None, ax=None, color=None, lw: float = 1.0, alpha: float = 0.8,
                      markers: bool = True, cmap: str = "viridis"):
    """Trajectories of points, (T, N, 2) (e.g. :func:`efis_nb.morphing.fields.trajectories`), on one axis.

    Parameters
    ----------
    traj : (T, N, 2) array-like
    times : (T,) times, optional; with ``markers`` the positions at these times are dotted and coloured
        by time with ``cmap``.
    ax : matplotlib axis, optional (default: a new figure)
    color : one colour for every path (default: black)
    markers : mark the start (circle) and end (cross) of each path, and the sample times if given.

    Returns
    -------
    the matplotlib axis
    """
    import matplotlib.pyplot as plt

    P = _trajectory_array(traj)
    if ax is None:
        _, ax = plt.subplots(figsize=(4, 4))
        ax.set_aspect("equal")
    c = "k" if color is None else color
    for n in range(P.shape[1]):
        ax.plot(P[:, n, 0], P[:, n, 1], color=c, lw=lw, alpha=alpha)
    if markers:
        if times is not None:
            t = _times_for(P, times)
            ax.scatter(P[:, :, 0].ravel(), P[:, :, 1].ravel(), c=np.repeat(t, P.shape[1]), cmap=cmap,
                       s=6, vmin=0.0, vmax=1.0, zorder=3)
        ax.plot(P[0, :, 0], P[0, :, 1], "o", color=c, ms=3, zorder=4)
        ax.plot(P[-1, :, 0], P[-1, :, 1], "x", color=c, ms=4, zorder=4)
    return ax


def plot_advected_curves(curves: dict, times: Sequence[float], *, reference=None, panel_size: float = 2.2,
                         colors=None):
    """Curves carried by several models over time: one row per model, one panel per time.

    Parameters
    ----------
    curves : dict name -> (T, M, 2) array (or a list of such arrays, one per closed curve)
        Positions of the points of S0's curve(s) at ``times``, e.g. ``fields.trajectories(curve, flow,
        times)``: the explicit flow carries the curve itself, no level set is extracted.
    times : (T,) times
    reference : (curves of S0, curves of S1), optional
        Lists of (M, 2) curves drawn dashed (S0) and dotted (S1) in every panel.

    Returns
    -------
    matplotlib.figure.Figure with ``len(curves) * len(times)`` axes (row-major).
    """
    import matplotlib.pyplot as plt

    if not curves:
        raise ValueError("curves must name at least one model")
    times = _check_times(times)
    rows = {name: [_trajectory_array(c) for c in (v if isinstance(v, (list, tuple)) else [v])]
            for name, v in curves.items()}
    for name, cs in rows.items():
        for c in cs:
            if c.shape[0] != len(times):
                raise ValueError(f"curves[{name!r}] has {c.shape[0]} frames for {len(times)} times")
    fig, axes = plt.subplots(len(rows), len(times), figsize=(panel_size * len(times), panel_size * len(rows) + 0.2),
                             squeeze=False, layout="constrained")
    allp = np.concatenate([c.reshape(-1, 2) for cs in rows.values() for c in cs])
    lo, hi = allp.min(0), allp.max(0)
    pad = 0.1 * float((hi - lo).max())
    colors = colors or [f"C{k}" for k in range(len(rows))]
    for r, ((name, cs), color) in enumerate(zip(rows.items(), colors)):
        for k, t in enumerate(times):
            ax = axes[r, k]
            if reference is not None:
                for ref, style in zip(reference, ("--", ":")):
                    for c in ref:
                        ax.plot(c[:, 0], c[:, 1], style, color="0.45", lw=0.9)
            for c in cs:
                ax.fill(c[k, :, 0], c[k, :, 1], color=color, alpha=0.25, lw=0)
                ax.plot(c[k, :, 0], c[k, :, 1], color=color, lw=1.5)
            ax.set_xlim(lo[0] - pad, hi[0] + pad)
            ax.set_ylim(lo[1] - pad, hi[1] + pad)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t = {t:g}", fontsize=10)
            if k == 0:
                ax.set_ylabel(name)
    return fig


def plot_motion_profiles(profiles: dict, times: Sequence[float], *, ax=None, mark: float | None = 0.5):
    """Plot :func:`motion_profile` curves of several models against time, with the constant-speed diagonal.

    Parameters
    ----------
    profiles : dict name -> (T,) shares of the final displacement
    times : (T,) times in [0, 1]
    ax : matplotlib axis, optional
    mark : a time at which each profile's value is marked and written in the legend (None: no mark)

    Returns
    -------
    the matplotlib axis
    """
    import matplotlib.pyplot as plt

    t = np.asarray(_check_times(times))
    if ax is None:
        _, ax = plt.subplots(figsize=(4.2, 3.4), layout="constrained")
    ax.plot([t[0], t[-1]], [0, 1], ":", color="0.5", label="constant speed")
    for name, m in profiles.items():
        m = np.asarray(m, dtype=np.float64)
        if m.shape != t.shape:
            raise ValueError(f"profile {name!r} has shape {m.shape}, expected {t.shape}")
        label = name
        if mark is not None:
            v = float(np.interp(mark, t, m))
            label = f"{name}: {v:.2f} at t = {mark:g}"
        line, = ax.plot(t, m, "-", lw=1.8, label=label)
        if mark is not None:
            ax.plot([mark], [v], "o", color=line.get_color(), ms=5)
    ax.set_xlabel("t")
    ax.set_ylabel("share of the final displacement")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    return ax


# ---------------------------------------------------------------------------------------- fields over time
def _resolve_field(field, mode: str):
    """(space-time field, flow or None, g0 or None, g1 or None) for the accepted ``field`` kinds."""
    from efis_nb.morphing.fields import MODES, MorphField

    if mode is not None and mode not in MODES:
        raise ValueError(f"mode must be one of {MODES} or None, got {mode!r}")
    if isinstance(field, MorphField):
        f = field if mode is None or field.mode == mode else MorphField(field.flow, field.g0, field.g1, mode)
        return f, field.flow, field.g0, field.g1
    if callable(getattr(field, "field", None)) and hasattr(field, "flow"):      # a MorphResult
        f = field.field("meanw" if mode is None else mode)
        return f, f.flow, f.g0, f.g1
    if getattr(field, "dim", None) != 2 or not callable(getattr(field, "at", None)):
        raise TypeError("field must be a MorphResult, a MorphField or a 2D space-time field with dim == 2 "
                        f"and an at(t) method, got {type(field).__name__} with dim={getattr(field, 'dim', None)!r}")
    return field, None, None, None


def _frames(field, times, res: int, bound: float, progress: bool) -> np.ndarray:
    """f(., t_k) on the grid for every time: (T, res, res), ``[k, i, j]`` = f((x_i, y_j), t_k)."""
    from efis_nb.surfaces.meshing import evaluate_grid

    out = []
    for t in tqdm(times, desc="frames", unit="frame", leave=False,
                  disable=(not progress) or progress_disabled()):
        out.append(evaluate_grid(field.at(float(t)), res, bound, dim=2, progress=False))
    return np.stack(out)


def _trajectory_frames(trajectories, flow, times) -> np.ndarray | None:
    """(T, N, 2) positions at ``times``: advected with the flow from (N, 2) start points, or as given."""
    if trajectories is None:
        return None
    if isinstance(trajectories, torch.Tensor):
        trajectories = trajectories.detach().cpu().numpy()
    P = np.asarray(trajectories, dtype=np.float64)
    if P.ndim == 2 and P.shape[1] == 2:
        if flow is None:
            raise ValueError("trajectories given as (N, 2) start points need a field with a flow (a "
                             "MorphResult or MorphField); for other fields pass (T, N, 2) positions")
        from efis_nb.morphing.fields import trajectories as advect_all
        return np.asarray(advect_all(P, flow, list(times)), dtype=np.float64)
    if P.ndim == 3 and P.shape[2] == 2:
        if P.shape[0] != len(times):
            raise ValueError(f"trajectories of shape {P.shape} must have one frame per time: "
                             f"{len(times)} times given")
        return P
    raise ValueError(f"trajectories must be (N, 2) start points or (T, N, 2) positions, got shape {P.shape}")


def _landmark_frames(landmarks, flow, times):
    """(advected source landmarks (T, K, 2) or None, target landmarks (K, 2) or None)."""
    if landmarks is None:
        return None, None
    if not (isinstance(landmarks, (tuple, list)) and len(landmarks) == 2):
        raise ValueError("landmarks must be a pair (x0_lm, x1_lm) of (K, 2) arrays")
    a, b = (np.asarray(v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v, dtype=np.float64)
            for v in landmarks)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape != b.shape:
        raise ValueError(f"landmarks must be two (K, 2) arrays of the same shape, got {a.shape} and {b.shape}")
    moving = _trajectory_frames(a, flow, times) if flow is not None else None
    return moving, b


def _zero_curves(g, res: int, bound: float):
    from efis_nb.surfaces.meshing import extract_contours

    return extract_contours(g, res=res, bound=bound, allow_empty=True, progress=False)


def _colour_limit(frames: np.ndarray) -> float:
    lim = float(np.percentile(np.abs(frames), 98))
    return lim if lim > 0 else 1.0


def _draw_frame(ax, grid, bound, lim, *, title=None, ref_curves=(), traj=None, k=None, lm=None,
                lm_target=None, extent_pad=0.0):
    ext = (-bound, bound, -bound, bound)
    im = ax.imshow(grid.T, origin="lower", extent=ext, cmap=_CMAP, vmin=-lim, vmax=lim, interpolation="bilinear")
    if grid.min() < 0 < grid.max():
        ax.contour(np.linspace(-bound, bound, grid.shape[0]), np.linspace(-bound, bound, grid.shape[1]),
                   grid.T, levels=[0.0], colors="k", linewidths=1.6)
    for curves, style in ref_curves:
        for c in curves:
            ax.plot(c[:, 0], c[:, 1], style, lw=0.9, color="0.25")
    if traj is not None:
        for n in range(traj.shape[1]):
            ax.plot(traj[:, n, 0], traj[:, n, 1], color=_TRAJ, lw=0.8, alpha=0.35)
            if k is not None:
                ax.plot(traj[:k + 1, n, 0], traj[:k + 1, n, 1], color=_TRAJ, lw=1.1)
        if k is not None:
            ax.plot(traj[k, :, 0], traj[k, :, 1], "o", ms=3.5, color=_TRAJ, mec="k", mew=0.5)
    if lm is not None and k is not None:
        ax.plot(lm[k, :, 0], lm[k, :, 1], "s", ms=4, color="lime", mec="k", mew=0.5)
    if lm_target is not None:
        ax.plot(lm_target[:, 0], lm_target[:, 1], "x", ms=5, color="k")
    ax.set_xlim(-bound, bound)
    ax.set_ylim(-bound, bound)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=10)
    return im


def filmstrip(field, times: Sequence[float] = (0.0, 0.25, 0.5, 0.75, 1.0), *, res: int = 128, bound: float = 1.2,
              mode: str | None = "meanw",
              trajectories=None, show_shapes: bool = False, panel_size: float = 2.4, progress: bool = False):
    """The advected implicit value and its zero level set at several times, one panel each (Fig. 22).

    Parameters
    ----------
    field : MorphResult, MorphField or 2D space-time field (see the module docstring)
    times : sequence of floats
    res : int
        Grid nodes per axis (default 128).
    bound : float
        The image covers [-bound, bound]^2 (paper's reconstruction box: 1.2).
    mode : ``"forw"``, ``"backw"``, ``"meanw"`` (Sec. 5.2) or None (a MorphField's own mode), for morph fields.
    trajectories : (N, 2) start points (advected with the flow) or (T, N, 2) positions at ``times``, optional
    show_shapes : draw the zero sets of g0 (dashed) and g1 (dotted) in every panel (morph fields only).

    Returns
    -------
    matplotlib.figure.Figure with ``len(times)`` image axes and a colour bar axis; ``fig.frames``
    holds the (T, res, res) values drawn.
    """
    import matplotlib.pyplot as plt

    times = _check_times(times)
    f, flow, g0, g1 = _resolve_field(field, mode)
    frames = _frames(f, times, res, bound, progress)
    traj = _trajectory_frames(trajectories, flow, times)
    refs = _reference_curves(g0, g1, res, bound) if show_shapes else ()
    lim = _colour_limit(frames)
    fig, axes = plt.subplots(1, len(times), figsize=(panel_size * len(times) + 0.8, panel_size + 0.3),
                             squeeze=False, layout="constrained")
    im = None
    for k, (ax, t) in enumerate(zip(axes[0], times)):
        im = _draw_frame(ax, frames[k], bound, lim, title=f"t = {t:g}", ref_curves=refs, traj=traj, k=k)
    fig.colorbar(im, ax=list(axes[0]), shrink=0.85, label=f"f(x, t) [{mode}]")
    fig.frames = frames
    return fig


def filmstrips(entries: dict, times: Sequence[float] = (0.0, 0.25, 0.5, 0.75, 1.0), *, res: int = 96,
               bound: float = 1.2, mode: str | None = "forw", trajectories=None, show_shapes: bool = True,
               panel_size: float = 1.7, progress: bool = False):
    """Several morphs side by side, one row per entry, one panel per time (Fig. 6, Fig. 22): each row is
    :func:`filmstrip` of that entry (the advected implicit value and its zero level set), with its own
    colour scale and colour bar, and the entry's name on the left.

    Parameters
    ----------
    entries : dict name -> MorphResult, PeerResult, MorphField or 2D space-time field
    times, res, bound : as for :func:`filmstrip`.
    mode : the mode of the entries with a flow (default ``"forw"``, f0 = g0(phi((x, t), -t)): the flow's own
        output, whose zero set at t = 1 is S0 carried); entries with one field ignore it.
    trajectories : (N, 2) start points, drawn advected in the rows of entries with a flow (the others
        have no map to draw).
    show_shapes : draw the zero sets of g0 (dashed) and g1 (dotted) in every panel, for entries that have
        g0 and g1 (morph results and fields, :class:`efis_nb.baselines.peers.PeerResult` s).

    Returns
    -------
    matplotlib.figure.Figure with a ``len(entries) x len(times)`` grid of image axes and one colour bar
    per row; ``fig.frames`` maps each name to its (T, res, res) values.
    """
    import matplotlib.pyplot as plt

    if not entries:
        raise ValueError("filmstrips needs at least one entry")
    times = _check_times(times)
    rows = len(entries)
    fig, axes = plt.subplots(rows, len(times), figsize=(panel_size * len(times) + 1.6, panel_size * rows + 0.3),
                             squeeze=False, layout="constrained")
    fig.frames = {}
    for r, (name, entry) in enumerate(entries.items()):
        f, flow, g0, g1 = _resolve_field(entry, mode)
        if g0 is None:
            g0, g1 = getattr(entry, "g0", None), getattr(entry, "g1", None)
        frames = _frames(f, times, res, bound, progress)
        traj = (_trajectory_frames(trajectories, flow, times) if (trajectories is not None and flow is not None)
                else None)
        refs = _reference_curves(g0, g1, res, bound) if (show_shapes and g0 is not None and g1 is not None) else ()
        lim = _colour_limit(frames)
        im = None
        for k, (ax, t) in enumerate(zip(axes[r], times)):
            im = _draw_frame(ax, frames[k], bound, lim, title=f"t = {t:g}" if r == 0 else None, ref_curves=refs,
                             traj=traj, k=k)
        axes[r][0].set_ylabel(name, fontsize=9)
        fig.colorbar(im, ax=list(axes[r]), shrink=0.85, pad=0.01)
        fig.frames[name] = frames
    return fig


def compare_modes(field, t: float = 0.5, *, res: int = 128, bound: float = 1.2, panel_size: float = 3.0):
    """forw (f0, Eq. 18), backw (f1, Eq. 19) and meanw (the blend, Sec. 5.2) side by side at time t.

    The third panel also draws the zero sets of f0 (dashed) and f1 (dotted): where they differ is the
    training error that the blend hides.

    Parameters
    ----------
    field : MorphResult or MorphField (needs the flow and both implicits)
    t : float in [0, 1]
    res, bound : the grid (nodes per axis, default 128; half-width of the box)

    Returns
    -------
    matplotlib.figure.Figure with 3 image axes and a colour bar; ``fig.frames`` is a dict
    ``{mode: (res, res) values}``.
    """
    import matplotlib.pyplot as plt

    t = float(t)
    if not 0.0 <= t <= 1.0:
        raise ValueError(f"t must be in [0, 1], got {t}")
    _, flow, _, _ = _resolve_field(field, "meanw")
    if flow is None:
        raise TypeError("compare_modes needs a MorphResult or a MorphField (the flow and g0, g1), "
                        f"got {type(field).__name__}")
    grids = {m: _frames(_resolve_field(field, m)[0], [t], res, bound, False)[0] for m in ("forw", "backw", "meanw")}
    lim = _colour_limit(np.stack(list(grids.values())))
    fig, axes = plt.subplots(1, 3, figsize=(3 * panel_size + 0.8, panel_size + 0.4), layout="constrained")
    im = None
    xs = np.linspace(-bound, bound, res)
    for ax, (m, grid) in zip(axes, grids.items()):
        im = _draw_frame(ax, grid, bound, lim, title=_MODE_TITLES[m])
    for m, style in (("forw", "--"), ("backw", ":")):
        g = grids[m]
        if g.min() < 0 < g.max():
            axes[2].contour(xs, xs, g.T, levels=[0.0], colors="0.2", linewidths=1.0, linestyles=style)
    fig.colorbar(im, ax=list(axes), shrink=0.85, label=f"value at t = {t:g}")
    fig.frames = grids
    return fig


# ---------------------------------------------------------------------------------------- the scrubber
def _reference_curves(g0, g1, res, bound):
    if g0 is None:
        return ()
    return ((_zero_curves(g0, res, bound), "--"), (_zero_curves(g1, res, bound), ":"))


class Scrubber(StaticFallback, widgets.VBox):
    """A time slider over precomputed frames of a 2D space-time field (built by :func:`scrub`).

    Layout: Play, the time and the slider (the rest of the picture's width) above the picture, which is
    shown at the size it was rendered (``size`` CSS pixels, shrunk with its aspect kept on a narrower
    screen), so picture and slider fit on one screen together. Without a kernel (GitHub, nbconvert) the
    output shows a PNG of the current frame and one line (:mod:`efis_nb.viz.poster`).

    Attributes
    ----------
    times : (T,) ndarray
    frames : (T, res, res) ndarray, ``frames[k, i, j]`` = f((x_i, y_j), t_k) (the grid of efis_nb.surfaces.meshing)
    trajectories : (T, N, 2) ndarray or None, positions of the tracked points at ``times``
    images : list of T PNG byte strings, the rendered frames (``size`` x ``size`` pixels)
    size : int, pixels of the picture
    slider, play : the controls (an IntSlider over frame indices, jslinked to a Play button: ``link``); the
        kernel answers a slider move with that frame's precomputed PNG and its time in ``label``
    image : the ipywidgets.Image showing the current frame
    """

    def __init__(self, times, frames, trajectories, images, bound: float, mode: str, size: int = 480):
        if not (len(times) == len(frames) == len(images)) or len(times) == 0:
            raise ValueError(f"need one frame and one image per time, got {len(times)} times, "
                             f"{len(frames)} frames, {len(images)} images")
        self.times, self.frames, self.trajectories, self.images = times, frames, trajectories, images
        self.bound, self.mode, self.size = bound, mode, int(size)
        width = f"{self.size}px"
        # the picture at its own pixel size (no stretching), narrower screens shrink it keeping the aspect
        self.image = widgets.Image(value=images[0], format="png", width=self.size, height=self.size,
                                   layout=widgets.Layout(width=width, max_width="100%", height="auto"))
        self.slider = widgets.IntSlider(value=0, min=0, max=len(times) - 1, step=1, readout=False,
                                        continuous_update=True, description="",
                                        layout=widgets.Layout(flex="1 1 auto", width="auto"))
        self.play = widgets.Play(value=0, min=0, max=len(times) - 1, step=1, interval=150,
                                 layout=widgets.Layout(flex="0 0 auto", width="auto"))
        # Play moves the slider in the browser; the picture is the kernel's (slider -> show -> image.value)
        self.link = widgets.jslink((self.play, "value"), (self.slider, "value"))
        self.label = widgets.Label(value=self._label(0), layout=widgets.Layout(flex="0 0 auto"))
        self.slider.observe(self._on_change, names="value")
        controls = widgets.HBox([self.play, self.label, self.slider],
                                layout=widgets.Layout(width=width, max_width="100%"))
        super().__init__([controls, self.image], layout=widgets.Layout(width="auto"))
        self.add_class("efis-scrubber-2d")          # a handle for styling and for tests/test_browser.py

    def __repr__(self) -> str:
        res = self.frames.shape[1]
        n = 0 if self.trajectories is None else self.trajectories.shape[1]
        return (f"Scrubber({len(self.times)} frames, t = {self.times[0]:g} .. {self.times[-1]:g}, mode "
                f"{self.mode!r}, {res}x{res} grid over [-{self.bound:g}, {self.bound:g}]^2, {n} trajectories)")

    def poster(self) -> bytes:
        """PNG of a contact sheet (the static fallback of the widget's output): the first, middle and last
        frames and the one shown now (framed in orange), at half size, with "live widget: run the notebook
        to scrub" written under them."""
        picks = sheet_frames(len(self.images), int(self.slider.value))
        return png_sheet([self.images[k] for k in picks], marked=picks.index(int(self.slider.value)))

    def _label(self, k: int) -> str:
        return f"t = {self.times[k]:.3f}"

    def _on_change(self, change) -> None:
        self.show(change["new"])

    def show(self, k: int) -> None:
        """Display frame ``k`` (0 <= k < T)."""
        k = int(k)
        if not 0 <= k < len(self.times):
            raise IndexError(f"frame index must be in [0, {len(self.times) - 1}], got {k}")
        self.image.value = self.images[k]
        self.label.value = self._label(k)
        if self.slider.value != k:
            self.slider.value = k


def scrub(field, times=None, *, res: int = 128, bound: float = 1.2, mode: str | None = "meanw", trajectories=None,
          landmarks=None, show_shapes: bool = True, progress: bool = True, size: int = 480):
    """A widget with a time slider showing f(x, t) as an image, its zero level set and trajectories (Fig. 22).

    Every frame is computed and rendered once, up front (one grid evaluation and one PNG per time), so
    moving the slider only swaps images; it needs a live kernel (the slider's callback runs there).
    The frames are kept on the widget (``widget.frames``), for checks and for further plots.

    Parameters
    ----------
    field : MorphResult, MorphField or 2D space-time field (see the module docstring)
    times : sequence of floats, optional
        Frame times (default: 21 times evenly spaced in [0, 1]).
    res : int
        Grid nodes per axis (default 128).
    bound : float
        The image covers [-bound, bound]^2.
    mode : ``"forw"``, ``"backw"``, ``"meanw"`` (Sec. 5.2) or None (a MorphField's own mode), for morph fields.
    trajectories : (N, 2) start points at t = 0 (advected with the flow, :func:`efis_nb.morphing.fields.trajectories`)
        or (T, N, 2) positions at ``times``, optional. The full paths are drawn faintly, the path up to t
        in black and the current positions as dots.
    landmarks : (x0_lm, x1_lm), optional
        (K, 2) source and target landmarks: the source ones advected to t (green squares), the targets
        as crosses.
    show_shapes : draw the zero sets of g0 (dashed) and g1 (dotted) for reference (morph fields only).
    progress : a progress bar over the frames (also off when ``$EFIS_PROGRESS=0``).
    size : int
        Width and height of the picture in pixels (default 480): the frames are rendered at exactly this
        size and shown at it, with the slider above them, so both fit on a laptop screen.

    Returns
    -------
    Scrubber (an ``ipywidgets.VBox``) with ``times``, ``frames`` (T, res, res), ``trajectories``,
    ``slider``, ``play``, ``image`` and ``show(k)``.
    """
    import matplotlib.pyplot as plt

    size = int(size)
    if size < 64:
        raise ValueError(f"size is the picture's width in pixels and must be >= 64, got {size}")
    times = _check_times(np.linspace(0.0, 1.0, 21) if times is None else times)
    f, flow, g0, g1 = _resolve_field(field, mode)
    frames = _frames(f, times, res, bound, progress)
    traj = _trajectory_frames(trajectories, flow, times)
    lm, lm_target = _landmark_frames(landmarks, flow, times)
    refs = _reference_curves(g0, g1, res, bound) if show_shapes else ()
    lim = _colour_limit(frames)
    images = []
    dpi = 100
    fig, ax = plt.subplots(figsize=(size / dpi, size / dpi), layout="constrained")
    try:
        for k, t in enumerate(times):
            ax.clear()
            _draw_frame(ax, frames[k], bound, lim, title=f"t = {t:.3f}" + (f" ({mode})" if mode else ""),
                        ref_curves=refs, traj=traj, k=k, lm=lm, lm_target=lm_target)
            images.append(figure_png(fig, dpi, close=False))
    finally:
        plt.close(fig)
    return Scrubber(np.asarray(times), frames, traj, images, bound, mode, size=size)


# ---------------------------------------------------------------------------------------- helpers
def _check_times(times) -> list[float]:
    t = [float(v) for v in np.asarray(times, dtype=np.float64).reshape(-1)]
    if not t:
        raise ValueError("times must hold at least one time")
    if not all(math.isfinite(v) for v in t):
        raise ValueError(f"times must be finite, got {t}")
    return t


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _trajectory_array(traj, dims=(2,)) -> np.ndarray:
    if isinstance(traj, torch.Tensor):
        traj = traj.detach().cpu().numpy()
    P = np.asarray(traj, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] not in dims or P.shape[0] == 0 or P.shape[1] == 0:
        want = " or ".join(f"(T, N, {d})" for d in dims)
        raise ValueError(f"trajectories must be a {want} array, got shape {P.shape}")
    if not np.isfinite(P).all():
        raise ValueError("trajectories contain NaN or infinite values")
    return P


def _times_for(P: np.ndarray, times) -> np.ndarray:
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if t.shape != (P.shape[0],):
        raise ValueError(f"times must have one entry per trajectory sample ({P.shape[0]}), got {t.shape}")
    if t.size > 1 and not (np.diff(t) > 0).all():
        raise ValueError("times must be strictly increasing")
    return t


def _as_transform(transform, kind: str):
    if kind not in ("phi", "psi"):
        raise ValueError(f"kind must be 'phi' or 'psi', got {kind!r}")
    if hasattr(transform, "psi") and isinstance(transform, torch.nn.Module):
        if kind == "psi":
            def psi(x, t):
                y = transform.psi(x, t)                  # EFISFlow: (y, logdet); IResNetFlow: y
                return y[0] if isinstance(y, tuple) else y
            return psi
        return lambda x, t: transform(x, 0.0, t)
    if not callable(transform):
        raise TypeError(f"transform must be a flow or a callable (x, t) -> (N, 2), got {type(transform).__name__}")
    return transform


def _dtype_device(obj):
    if isinstance(obj, torch.nn.Module):
        for p in obj.parameters():
            if p.is_floating_point():
                return p.dtype, p.device
    return torch.float64, torch.device("cpu")


def _to_numpy(y, shape, what: str) -> np.ndarray:
    if isinstance(y, torch.Tensor):
        y = y.detach().cpu().numpy()
    y = np.asarray(y, dtype=np.float64)
    if y.shape != shape:
        raise ValueError(f"{what} must return shape {shape}, got {y.shape}")
    return y
