"""Static pictures of 3D shapes (matplotlib): meshes side by side, filmstrips, forw/backw/blend compared.

What a notebook viewer without a kernel (GitHub, nbconvert) shows, and what the widgets use as posters.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh
from tqdm.auto import tqdm

from efis_nb.morphing import fields as _fields
from efis_nb.util.device import progress_disabled
from efis_nb.viz.frames3d import COLORS, _check_field, _check_times, _with_mode, mesh_frames
from efis_nb.viz.poster import figure_png

__all__ = ['compare_modes', 'filmstrip', 'principal_view', 'show_meshes']


def _poster_png(meshes, titles, bound, lines=None, points=None, color=None) -> bytes:
    """A small matplotlib render (PNG bytes) of meshes: the static fallback of the 3D widgets."""
    fig = show_meshes(meshes, titles, bound=bound, size=4.0, lines=lines, points=points, colors=color)
    return figure_png(fig, dpi=80)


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


def principal_view(*meshes) -> np.ndarray:
    """A rotation (3, 3) that shows meshes along their principal axes, upright where possible.

    The camera looks along the axis of least extent of all the meshes' vertices together (principal
    component analysis), so their largest extents lie in the picture. Up in the picture is the input's
    y axis (the convention of OBJ and PLY files, and of this package's shapes) made perpendicular to the
    viewing direction, or z, then x, when y is nearly the viewing direction. Rows of the result: the
    picture's right, depth and up directions, i.e. ``vertices @ R.T`` gives coordinates (x right, y into
    the picture, z up) for :func:`show_meshes` with ``view=(0, -90)``.
    """
    pts = np.concatenate([np.asarray(m.vertices, dtype=np.float64) for m in meshes if len(m.vertices)])
    centred = pts - pts.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    depth = vt[2]                                               # least extent: along the camera
    for axis in (1, 2, 0):
        up = np.eye(3)[axis]
        if abs(up @ depth) < 0.8:
            break
    up = up - (up @ depth) * depth
    up /= np.linalg.norm(up)
    right = np.cross(depth, up)
    return np.stack([right, depth, up])


def show_meshes(meshes: Sequence[trimesh.Trimesh], titles: Sequence[str] | None = None, *, bound: float = 1.2,
                colors=None, view: tuple[float, float] = (20.0, -60.0), size: float = 2.4, lines=None,
                points=None, values=None, cmap: str = "viridis", vmax: float | None = None,
                value_label: str = "", title: str | None = None, ncols: int | None = None,
                rotation=None, centre: bool = False):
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
    ncols : panels per row (default: all in one row); more panels wrap onto further rows
    rotation : (3, 3) applied to everything drawn (``p @ rotation.T``), e.g. :func:`principal_view`
    centre : frame the common box around the centre of what is drawn, not around the origin (tighter)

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
    if rotation is not None:
        R = np.asarray(rotation, dtype=np.float64)
        if R.shape != (3, 3):
            raise ValueError(f"rotation must be a (3, 3) matrix, got shape {R.shape}")
        meshes = [trimesh.Trimesh(np.asarray(m.vertices) @ R.T, m.faces, process=False) if len(m.faces) else m
                  for m in meshes]
        if lines is not None:
            lines = np.asarray(lines) @ R.T
        if points is not None:
            points = ([np.asarray(p) @ R.T for p in points] if isinstance(points, list)
                      else np.asarray(points) @ R.T)
    n = len(meshes)
    ncols = n if ncols is None else max(1, min(int(ncols), n))
    nrows = -(-n // ncols)
    head = 0.3 if title else 0.0                      # inches above the panels for the row's title
    fig = plt.figure(figsize=(size * ncols + (1.1 if values is not None else 0.0), (size * 1.05) * nrows + head))
    # one common cube around everything drawn (the box [-bound, bound]^3 leaves the shapes small)
    pts = [np.asarray(m.vertices) for m in meshes if len(m.vertices)]
    if lines is not None:
        pts.append(np.asarray(lines).reshape(-1, 3))
    mid = np.zeros(3)
    if centre and pts:
        allp = np.concatenate(pts)
        mid = (allp.max(0) + allp.min(0)) / 2
    extent = min(float(bound), 1.05 * max((float(np.abs(p - mid).max()) for p in pts), default=float(bound)))
    for k, m in enumerate(meshes):
        if not isinstance(m, trimesh.Trimesh):
            raise TypeError(f"meshes[{k}] must be a trimesh.Trimesh, got {type(m).__name__}")
        ax = fig.add_subplot(nrows, ncols, k + 1, projection="3d")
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
        ax.set(xlim=(mid[0] - extent, mid[0] + extent), ylim=(mid[1] - extent, mid[1] + extent),
               zlim=(mid[2] - extent, mid[2] + extent))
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
    fig.subplots_adjust(left=0, right=right, bottom=0, top=top, wspace=0, hspace=0.1 if nrows > 1 else 0.0)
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
