"""Implicit surfaces g : R^d -> R, the inputs g0 and g1 that EFIS deforms (Sec. 3.2, 6, 9).

Protocol. An implicit is a :class:`Implicit` (a ``torch.nn.Module``) with an attribute ``dim``.
``g(x)`` takes points ``x`` of shape ``(N, d)`` and returns values ``(N,)``: negative inside, zero on
the surface S = {g = 0}, positive outside. Values are computed in the dtype and on the device of ``x``
and are differentiable with respect to ``x`` (the Neumann loss, Eq. 12, needs grad_x g), except
:class:`MeshSDF`, which is a numpy ground truth. The paper only asks g to be Lipschitz (Sec. 3.2);
its experiments use SIREN neural SDFs of 6 x 128 (Sec. 6) and also Gaussian RBF sums (Fig. 25).

Contents
--------
* Analytic SDFs. 2D: :class:`Circle`, :class:`Polygon`, :class:`Star`, :class:`Glyph`;
  3D: :class:`Sphere`, :class:`Torus`, :class:`Cylinder`; any d: :class:`Box`, :class:`RoundedBox`,
  :class:`Capsule`. All are exact signed distances (|grad g| = 1 away from the medial axis).
* CSG: ``a | b`` (union, min), ``a & b`` (intersection, max), ``a - b`` (difference, max(a, -b)),
  :func:`union`, :func:`intersection`, :func:`difference` with ``k > 0`` for the quadratic polynomial
  smooth minimum ``smin_k(a, b) = min(a, b) - max(k - |a - b|, 0)^2 / (4k)`` (Quilez). Sharp CSG of
  exact SDFs is exact outside a union (inside an intersection) and elsewhere a conservative bound,
  |g| <= distance; smooth CSG adds a fillet of size ~k where the operands meet (not an SDF there)
  and equals the sharp result where |a - b| >= k.
* Transforms: :class:`Translate`, :class:`Rotate`, :class:`Scale` (uniform, s * g(x / s), keeps an SDF
  exact) and the methods ``g.translate(offset)``, ``g.rotate(rotation)``, ``g.scale(s)``.
* :class:`RBFImplicit` (Fig. 25) and :class:`MeshSDF`, the ground-truth signed distance of a watertight
  mesh.
* SIREN neural SDFs are in :mod:`efis_nb.surfaces.siren` (:class:`SirenSDF`, :func:`fit_siren_sdf`,
  :func:`save_siren`, :func:`load_siren`), which builds on this module.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

__all__ = [
    "Box", "Capsule", "Circle", "Cylinder", "Difference", "Glyph", "GridSDF", "Implicit", "Intersection",
    "MeshSDF", "Polygon", "RBFImplicit", "Rotate", "RoundedBox", "Scale", "Sphere", "Star",
    "Torus", "Translate", "Union", "difference", "exact_sdf", "intersection",
    "smooth_difference", "smooth_intersection", "smooth_union", "union",
]


def _check_points(x, dim: int, who: str) -> None:
    """Raise unless ``x`` is a floating tensor of shape (N, dim) without NaN."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{who}: expected a torch.Tensor of shape (N, {dim}), given {type(x).__name__}")
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"{who}: expected points of shape (N, {dim}), given shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"{who}: expected a floating-point tensor, given dtype {x.dtype}")
    if torch.isnan(x).any():
        raise ValueError(f"{who}: expected points without NaN, given {int(torch.isnan(x).any(1).sum())} "
                         f"point(s) with NaN")


def _vector(v, dim: int | None, name: str) -> torch.Tensor:
    """A finite float64 vector (d,), checked against ``dim`` when given."""
    t = torch.as_tensor(np.asarray(v, dtype=np.float64))
    if t.ndim != 1 or (dim is not None and t.shape[0] != dim) or not torch.isfinite(t).all():
        want = f"({dim},)" if dim is not None else "(d,)"
        raise ValueError(f"{name}: expected a finite vector of shape {want}, given {np.asarray(v).tolist()}")
    return t


def _positive(v, name: str) -> float:
    v = float(v)
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"{name}: expected a positive finite number, given {v}")
    return v


class Implicit(nn.Module):
    """Base class of implicit functions g : R^d -> R (Sec. 3.2: S = {g = 0}, negative inside).

    Subclasses set ``self.dim`` and implement ``_eval(x)`` (no validation needed there);
    :meth:`forward` checks the input. Contract, checked by tests/test_implicit.py:

    * g < 0 inside, g = 0 on S, g > 0 outside; for an exact SDF |g(x)| = dist(x, S) and
      |grad g| = 1 wherever g is differentiable (off the medial axis);
    * (a | b)(x) = min(a(x), b(x)), (a & b)(x) = max(a(x), b(x)), (a - b)(x) = max(a(x), -b(x));
    * g.translate(c)(x) = g(x - c), g.rotate(R)(x) = g(R^T x), g.scale(s)(x) = s g(x / s).

    Parameters of ``forward``
    -------------------------
    x : (N, d) floating tensor without NaN, d = ``self.dim``.

    Returns
    -------
    (N,) tensor in the dtype/device of ``x``, differentiable w.r.t. ``x``.
    """

    dim: int

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_points(x, self.dim, type(self).__name__)
        return self._eval(x)

    def _eval(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__} must implement _eval(x)")

    def _buf(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """A stored float64 buffer cast to the dtype/device of ``x``."""
        return getattr(self, name).to(dtype=x.dtype, device=x.device)

    # CSG operators (sharp) and transforms
    def __or__(self, other):
        return Union(self, other) if isinstance(other, Implicit) else NotImplemented

    def __and__(self, other):
        return Intersection(self, other) if isinstance(other, Implicit) else NotImplemented

    def __sub__(self, other):
        return Difference(self, other) if isinstance(other, Implicit) else NotImplemented

    def translate(self, offset) -> Translate:
        return Translate(self, offset)

    def rotate(self, rotation) -> Rotate:
        return Rotate(self, rotation)

    def scale(self, s: float) -> Scale:
        return Scale(self, s)


# --------------------------------------------------------------------------------------------------
# Analytic signed distances
# --------------------------------------------------------------------------------------------------

class _Ball(Implicit):
    def __init__(self, dim: int, radius: float, centre=None):
        super().__init__()
        self.dim, self.radius = dim, _positive(radius, "radius")
        self.register_buffer("centre", _vector(np.zeros(dim) if centre is None else centre, dim, "centre"))

    def _eval(self, x):
        return torch.linalg.vector_norm(x - self._buf("centre", x), dim=1) - self.radius

    def extra_repr(self):
        return f"radius={self.radius}, centre={self.centre.tolist()}"


class Circle(_Ball):
    """Exact SDF of a disc in 2D: g(x) = |x - c| - r.  radius r > 0, centre c (2,) (default 0)."""

    def __init__(self, radius: float = 0.5, centre=None):
        super().__init__(2, radius, centre)


class Sphere(_Ball):
    """Exact SDF of a ball in 3D: g(x) = |x - c| - r.  radius r > 0, centre c (3,) (default 0)."""

    def __init__(self, radius: float = 0.5, centre=None):
        super().__init__(3, radius, centre)


class Box(Implicit):
    """Exact SDF of an axis-aligned box in any dimension d = len(half_extents).

    g(x) = |max(q, 0)| + min(max_i q_i, 0) with q = |x - c| - h (componentwise).

    Parameters
    ----------
    half_extents : (d,) positive half side lengths h.
    centre : (d,) box centre c, default the origin.
    """

    def __init__(self, half_extents=(0.5, 0.5, 0.5), centre=None):
        super().__init__()
        h = _vector(half_extents, None, "half_extents")
        if (h <= 0).any():
            raise ValueError(f"half_extents: expected positive values, given {h.tolist()}")
        self.dim = int(h.shape[0])
        self.register_buffer("half_extents", h)
        self.register_buffer("centre", _vector(np.zeros(self.dim) if centre is None else centre, self.dim,
                                               "centre"))

    def _eval(self, x):
        q = (x - self._buf("centre", x)).abs() - self._buf("half_extents", x)   # (N, d)
        outside = torch.linalg.vector_norm(q.clamp(min=0), dim=1)
        return outside + q.max(dim=1).values.clamp(max=0)

    def extra_repr(self):
        return f"half_extents={self.half_extents.tolist()}, centre={self.centre.tolist()}"


class RoundedBox(Box):
    """Exact SDF of a box with rounded edges (a box of half extents h - r, offset by r), any d.

    Parameters
    ----------
    half_extents : (d,) outer half side lengths h (the rounded box fits in the box h).
    radius : rounding radius r, 0 < r <= min(h).
    centre : (d,) default the origin.
    """

    def __init__(self, half_extents=(0.5, 0.5, 0.5), radius: float = 0.1, centre=None):
        super().__init__(half_extents, centre)
        self.radius = _positive(radius, "radius")
        if self.radius > float(self.half_extents.min()):
            raise ValueError(f"radius: expected at most min(half_extents) = "
                             f"{float(self.half_extents.min())}, given {self.radius}")

    def _eval(self, x):
        q = (x - self._buf("centre", x)).abs() - (self._buf("half_extents", x) - self.radius)
        outside = torch.linalg.vector_norm(q.clamp(min=0), dim=1)
        return outside + q.max(dim=1).values.clamp(max=0) - self.radius

    def extra_repr(self):
        return super().extra_repr() + f", radius={self.radius}"


class Torus(Implicit):
    """Exact SDF of a torus around the z axis: g(x) = |(|x_xy| - R, z)| - r.

    Parameters
    ----------
    major : R, distance from the z axis to the centre of the tube.
    minor : r, tube radius, 0 < r < R.
    """

    dim = 3

    def __init__(self, major: float = 0.5, minor: float = 0.2):
        super().__init__()
        self.major, self.minor = _positive(major, "major"), _positive(minor, "minor")
        if self.minor >= self.major:
            raise ValueError(f"minor: expected less than major = {self.major}, given {self.minor}")

    def _eval(self, x):
        ring = torch.linalg.vector_norm(x[:, :2], dim=1) - self.major
        return torch.sqrt(ring ** 2 + x[:, 2] ** 2) - self.minor

    def extra_repr(self):
        return f"major={self.major}, minor={self.minor}"


class Capsule(Implicit):
    """Exact SDF of a capsule (segment [a, b] thickened by r) in any d = len(a).

    g(x) = |x - a - clamp(<x - a, b - a> / |b - a|^2, 0, 1) (b - a)| - r.
    """

    def __init__(self, a=(0.0, 0.0, -0.5), b=(0.0, 0.0, 0.5), radius: float = 0.25):
        super().__init__()
        a = _vector(a, None, "a")
        self.dim = int(a.shape[0])
        b = _vector(b, self.dim, "b")
        if torch.equal(a, b):
            raise ValueError(f"a and b: expected distinct end points, given a = b = {a.tolist()}")
        self.radius = _positive(radius, "radius")
        self.register_buffer("a", a)
        self.register_buffer("b", b)

    def _eval(self, x):
        a, e = self._buf("a", x), self._buf("b", x) - self._buf("a", x)
        t = (((x - a) @ e) / (e @ e)).clamp(0, 1)                 # (N,)
        return torch.linalg.vector_norm(x - a - t[:, None] * e, dim=1) - self.radius

    def extra_repr(self):
        return f"a={self.a.tolist()}, b={self.b.tolist()}, radius={self.radius}"


class Cylinder(Implicit):
    """Exact SDF of a capped cylinder around the z axis, z in [-h, h], radius r.

    With q = (|x_xy| - r, |z| - h): g(x) = min(max(q), 0) + |max(q, 0)|.
    """

    dim = 3

    def __init__(self, radius: float = 0.4, half_height: float = 0.5):
        super().__init__()
        self.radius, self.half_height = _positive(radius, "radius"), _positive(half_height, "half_height")

    def _eval(self, x):
        q = torch.stack([torch.linalg.vector_norm(x[:, :2], dim=1) - self.radius,
                         x[:, 2].abs() - self.half_height], dim=1)   # (N, 2)
        return q.max(dim=1).values.clamp(max=0) + torch.linalg.vector_norm(q.clamp(min=0), dim=1)

    def extra_repr(self):
        return f"radius={self.radius}, half_height={self.half_height}"


class Polygon(Implicit):
    """Exact SDF of a 2D region bounded by one or more closed polygonal loops.

    |g(x)| is the distance to the nearest edge (exact); the sign is negative where the point is inside
    by the fill rule: ``"evenodd"`` (odd number of crossings; holes need no orientation) or
    ``"nonzero"`` (winding number != 0).

    Parameters
    ----------
    loops : (M, 2) array of vertices of one closed loop, or a list of such arrays (M_i >= 3 each).
        A repeated closing vertex is dropped.
    fill : ``"evenodd"`` (default) or ``"nonzero"``.
    """

    dim = 2
    _CHUNK = 2 ** 21   # points x edges per block, bounds the (n, M, 2) temporaries

    def __init__(self, loops, fill: str = "evenodd"):
        super().__init__()
        if fill not in ("evenodd", "nonzero"):
            raise ValueError(f"fill: expected 'evenodd' or 'nonzero', given {fill!r}")
        try:
            arr = np.asarray(loops, dtype=np.float64)
        except (ValueError, TypeError):
            arr = None                                        # ragged: a list of loops
        if arr is not None and arr.ndim == 2:
            loops = [arr]
        starts, ends = [], []
        for i, loop in enumerate(loops):
            v = np.asarray(loop, dtype=np.float64)
            if v.ndim != 2 or v.shape[1] != 2 or not np.isfinite(v).all():
                raise ValueError(f"loop {i}: expected finite vertices of shape (M, 2), given shape {v.shape}")
            if len(v) > 1 and np.array_equal(v[0], v[-1]):
                v = v[:-1]
            if len(v) < 3:
                raise ValueError(f"loop {i}: expected at least 3 distinct vertices, given {len(v)}")
            w = np.roll(v, -1, axis=0)
            keep = np.any(v != w, axis=1)                     # drop zero-length edges
            starts.append(v[keep])
            ends.append(w[keep])
        if not starts:
            raise ValueError("loops: expected at least one loop, given none")
        self.fill = fill
        self.register_buffer("a", torch.as_tensor(np.concatenate(starts)))   # (M, 2) edge starts
        self.register_buffer("b", torch.as_tensor(np.concatenate(ends)))     # (M, 2) edge ends

    def _eval(self, x):
        a, b = self._buf("a", x), self._buf("b", x)
        n = max(1, self._CHUNK // a.shape[0])
        return torch.cat([self._block(x[i:i + n], a, b) for i in range(0, x.shape[0], n)])

    def _block(self, x, a, b):
        e = b - a                                             # (M, 2)
        w = x[:, None, :] - a[None]                           # (n, M, 2)
        t = ((w * e).sum(-1) / (e * e).sum(-1)).clamp(0, 1)   # (n, M)
        # clamp before sqrt: exactly on an edge the distance's gradient is undefined, not NaN
        dist = torch.sqrt(((w - t[..., None] * e) ** 2).sum(-1).min(dim=1).values.clamp_min(1e-30))
        with torch.no_grad():
            px, py = x[:, None, 0], x[:, None, 1]
            up = (a[:, 1] <= py) & (py < b[:, 1])             # edge crosses the ray y = py upwards
            down = (b[:, 1] <= py) & (py < a[:, 1])
            left = e[:, 0] * (py - a[:, 1]) - e[:, 1] * (px - a[:, 0])   # > 0: point left of edge
            if self.fill == "evenodd":
                # crossing of the ray to +x: (up and point left) or (down and point right)
                inside = ((up & (left > 0)) | (down & (left < 0))).sum(1) % 2 == 1
            else:
                inside = ((up & (left > 0)).sum(1) - (down & (left < 0)).sum(1)) != 0
        return torch.where(inside, -dist, dist)

    def extra_repr(self):
        return f"edges={self.a.shape[0]}, fill={self.fill!r}"


class Star(Polygon):
    """Exact SDF of a regular star: a polygon of 2n vertices alternating radii r_out and r_in.

    Parameters
    ----------
    n : number of branches (>= 2).  r_out > r_in > 0 : tip and notch radii.
    angle : rotation in radians; at 0 the first tip points along +y.  centre : (2,).
    """

    def __init__(self, n: int = 5, r_out: float = 0.8, r_in: float = 0.35, angle: float = 0.0, centre=None):
        if int(n) < 2 or not (0 < r_in < r_out):
            raise ValueError(f"Star: expected n >= 2 and 0 < r_in < r_out, given n={n}, r_in={r_in}, "
                             f"r_out={r_out}")
        theta = math.pi / 2 + angle + np.arange(2 * int(n)) * math.pi / int(n)
        r = np.where(np.arange(2 * int(n)) % 2 == 0, r_out, r_in)
        c = np.zeros(2) if centre is None else _vector(centre, 2, "centre").numpy()
        super().__init__(c + np.stack([r * np.cos(theta), r * np.sin(theta)], 1))


class Glyph(Polygon):
    """Exact SDF of the outline of a text glyph (e.g. a letter), even-odd fill so holes work.

    The outline comes from ``matplotlib.textpath.TextPath`` (font DejaVu Sans, shipped with
    matplotlib), its Bezier curves flattened into ``curve_steps`` segments each; the polygon is then
    centred on ``centre`` and scaled so that the larger side of its bounding box equals ``size``.
    The SDF is exact for the flattened outline.
    """

    def __init__(self, text: str = "A", size: float = 1.5, centre=None, family: str = "DejaVu Sans",
                 curve_steps: int = 8):
        from matplotlib.font_manager import FontProperties
        from matplotlib.path import Path as MplPath
        from matplotlib.textpath import TextPath

        if not isinstance(text, str) or not text.strip():
            raise ValueError(f"text: expected a non-empty string, given {text!r}")
        size = _positive(size, "size")
        path = TextPath((0, 0), text, size=1.0, prop=FontProperties(family=family))
        ts = np.linspace(0, 1, int(curve_steps) + 1)[1:]
        loops, cur = [], []
        for seg, code in path.iter_bezier():
            if code == MplPath.MOVETO:
                loops.append(cur)
                cur = [seg.control_points[0]]
            elif code in (MplPath.CURVE3, MplPath.CURVE4):
                cur.extend(seg(ts))
            else:                                          # LINETO / CLOSEPOLY: straight edge
                cur.append(seg.control_points[-1])
        loops.append(cur)
        loops = [np.asarray(v) for v in loops if len(v) >= 3]
        if not loops:
            raise ValueError(f"text: {text!r} has no closed outline in font {family!r}")
        allv = np.concatenate(loops)
        lo, hi = allv.min(0), allv.max(0)
        c = np.zeros(2) if centre is None else _vector(centre, 2, "centre").numpy()
        s = size / float((hi - lo).max())
        super().__init__([(v - (lo + hi) / 2) * s + c for v in loops], fill="evenodd")
        self.text = text


# --------------------------------------------------------------------------------------------------
# CSG and transforms
# --------------------------------------------------------------------------------------------------

def _smin(a: torch.Tensor, b: torch.Tensor, k: float) -> torch.Tensor:
    """Quadratic polynomial smooth minimum: min(a, b) - max(k - |a - b|, 0)^2 / (4k) (<= min)."""
    if k <= 0:
        return torch.minimum(a, b)
    h = (k - (a - b).abs()).clamp(min=0)
    return torch.minimum(a, b) - h * h / (4 * k)


class _CSG(Implicit):
    def __init__(self, parts, k: float):
        super().__init__()
        parts = list(parts)
        if len(parts) < 2 or not all(isinstance(g, Implicit) for g in parts):
            raise TypeError(f"{type(self).__name__}: expected at least two Implicit operands, given "
                            f"{[type(g).__name__ for g in parts]}")
        dims = {g.dim for g in parts}
        if len(dims) != 1:
            raise ValueError(f"{type(self).__name__}: expected operands of one dimension, given dims "
                             f"{[g.dim for g in parts]}")
        k = float(k)
        if not (k >= 0 and math.isfinite(k)):
            raise ValueError(f"k: expected a finite smoothing radius >= 0, given {k}")
        self.dim, self.k, self.parts = dims.pop(), k, nn.ModuleList(parts)

    def extra_repr(self):
        return f"k={self.k}"


class Union(_CSG):
    """Union: min_i g_i (k = 0), or the folded polynomial smooth min of radius k (a lower bound)."""

    def __init__(self, *parts: Implicit, k: float = 0.0):
        super().__init__(parts, k)

    def _eval(self, x):
        out = self.parts[0](x)
        for g in self.parts[1:]:
            out = _smin(out, g(x), self.k)
        return out


class Intersection(_CSG):
    """Intersection: max_i g_i (k = 0), or smooth max -smin(-a, -b) of radius k (an upper bound)."""

    def __init__(self, *parts: Implicit, k: float = 0.0):
        super().__init__(parts, k)

    def _eval(self, x):
        out = self.parts[0](x)
        for g in self.parts[1:]:
            out = -_smin(-out, -g(x), self.k)
        return out


class Difference(_CSG):
    """Difference a \\ b: max(g_a, -g_b) (k = 0), or its smooth max of radius k."""

    def __init__(self, a: Implicit, b: Implicit, k: float = 0.0):
        super().__init__((a, b), k)

    def _eval(self, x):
        return -_smin(-self.parts[0](x), self.parts[1](x), self.k)


def union(*gs: Implicit, k: float = 0.0) -> Union:
    """Union of implicits, sharp (k = 0) or smooth with polynomial smooth min of radius k."""
    return Union(*gs, k=k)


def intersection(*gs: Implicit, k: float = 0.0) -> Intersection:
    """Intersection of implicits, sharp (k = 0) or smooth (radius k)."""
    return Intersection(*gs, k=k)


def difference(a: Implicit, b: Implicit, k: float = 0.0) -> Difference:
    """a minus b, sharp (k = 0) or smooth (radius k)."""
    return Difference(a, b, k=k)


def smooth_union(a: Implicit, b: Implicit, k: float) -> Union:
    return Union(a, b, k=k)


def smooth_intersection(a: Implicit, b: Implicit, k: float) -> Intersection:
    return Intersection(a, b, k=k)


def smooth_difference(a: Implicit, b: Implicit, k: float) -> Difference:
    return Difference(a, b, k=k)


class _Transform(Implicit):
    def __init__(self, g: Implicit):
        super().__init__()
        if not isinstance(g, Implicit):
            raise TypeError(f"{type(self).__name__}: expected an Implicit, given {type(g).__name__}")
        self.dim, self.g = g.dim, g


class Translate(_Transform):
    """g(x - offset): moves the shape by ``offset`` (d,). Keeps an SDF exact."""

    def __init__(self, g: Implicit, offset):
        super().__init__(g)
        self.register_buffer("offset", _vector(offset, g.dim, "offset"))

    def _eval(self, x):
        return self.g(x - self._buf("offset", x))


def _rotation_matrix(rotation, dim: int) -> torch.Tensor:
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape == (dim, dim):
        if not np.allclose(r.T @ r, np.eye(dim), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError(f"rotation: expected an orthogonal matrix with det +1, given {r.tolist()}")
        return torch.as_tensor(r)
    if dim == 2 and r.size == 1:
        c, s = math.cos(float(r)), math.sin(float(r))
        return torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    if dim == 3 and r.shape == (3,):
        cx, cy, cz = np.cos(r)
        sx, sy, sz = np.sin(r)
        rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        return torch.as_tensor(rz @ ry @ rx)
    raise ValueError(f"rotation: expected a ({dim}, {dim}) matrix or "
                     f"{'one angle' if dim == 2 else '3 Euler angles (x, y, z)'}, given shape {r.shape}")


class Rotate(_Transform):
    """Rotated shape g(R^T x). Keeps an SDF exact.

    rotation : (d, d) rotation matrix R, or an angle in radians (2D), or Euler angles (ax, ay, az)
    in radians (3D), R = Rz(az) Ry(ay) Rx(ax).
    """

    def __init__(self, g: Implicit, rotation):
        super().__init__(g)
        self.register_buffer("R", _rotation_matrix(rotation, g.dim))

    def _eval(self, x):
        return self.g(x @ self._buf("R", x))      # row vectors: (R^T x)^T = x^T R


class Scale(_Transform):
    """Uniformly scaled shape s * g(x / s), s > 0. Keeps an SDF exact (distances scale by s)."""

    def __init__(self, g: Implicit, s: float):
        super().__init__(g)
        self.s = _positive(s, "s")

    def _eval(self, x):
        return self.s * self.g(x / self.s)

    def extra_repr(self):
        return f"s={self.s}"


# --------------------------------------------------------------------------------------------------
# Gaussian RBF implicit (Fig. 25)
# --------------------------------------------------------------------------------------------------

class RBFImplicit(Implicit):
    """Level set of a Gaussian RBF sum (Fig. 25): g(x) = level - sum_k w_k exp(-|x - c_k|^2 / (2 sigma^2)).

    Negative inside, where the Gaussian sum exceeds ``level``. Not an SDF, but Lipschitz with
    constant at most sum_k |w_k| / (sigma sqrt(e)) (:attr:`lipschitz_bound`), which is all EFIS needs
    (Sec. 3.2).

    Parameters
    ----------
    centres : (K, d).  weights : (K,).  sigma : Gaussian width > 0.  level : iso value > 0.
    """

    def __init__(self, centres, weights, sigma: float = 0.2, level: float = 0.5):
        super().__init__()
        c = torch.as_tensor(np.asarray(centres, dtype=np.float64))
        w = torch.as_tensor(np.asarray(weights, dtype=np.float64))
        finite = bool(torch.isfinite(c).all() and torch.isfinite(w).all())
        if c.ndim != 2 or w.shape != (c.shape[0],) or not finite:
            raise ValueError(f"RBFImplicit: expected finite centres (K, d) and weights (K,), given shapes "
                             f"{tuple(c.shape)} and {tuple(w.shape)}")
        self.dim, self.sigma, self.level = int(c.shape[1]), _positive(sigma, "sigma"), float(level)
        self.register_buffer("centres", c)
        self.register_buffer("weights", w)

    @property
    def lipschitz_bound(self) -> float:
        return float(self.weights.abs().sum()) / (self.sigma * math.sqrt(math.e))

    def _eval(self, x):
        d2 = torch.cdist(x, self._buf("centres", x)) ** 2                # (N, K)
        return self.level - torch.exp(-d2 / (2 * self.sigma ** 2)) @ self._buf("weights", x)


# --------------------------------------------------------------------------------------------------
# Ground truth from a mesh
# --------------------------------------------------------------------------------------------------

def _winding_number(v: np.ndarray, f: np.ndarray, p: np.ndarray, chunk: int = 2 ** 18) -> np.ndarray:
    """Generalized winding number (N,) of points p (N, 3) w.r.t. triangles v[f]: sum of solid angles / 4 pi.

    Solid angle of a triangle seen from p (Van Oosterom and Strackee 1983), with a, b, c = corners - p:
    tan(Omega / 2) = det[a, b, c] / (|a||b||c| + (a.b)|c| + (b.c)|a| + (c.a)|b|).
    """
    tri = np.asarray(v, dtype=np.float64)[np.asarray(f)]          # (F, 3, 3)
    out = np.empty(len(p))
    n = max(1, chunk // len(tri))
    for i in range(0, len(p), n):
        q = p[i:i + n, None, :]                                      # (n, 1, 3)
        a, b, c = tri[None, :, 0] - q, tri[None, :, 1] - q, tri[None, :, 2] - q   # (n, F, 3)
        la, lb, lc = (np.sqrt(np.einsum("nfi,nfi->nf", r, r)) for r in (a, b, c))
        det = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("nfi,nfi->nf", a, b) * lc + np.einsum("nfi,nfi->nf", b, c) * la
               + np.einsum("nfi,nfi->nf", c, a) * lb)
        out[i:i + n] = np.arctan2(det, den).sum(1) / (2 * np.pi)
    return out


class MeshSDF(Implicit):
    """Ground-truth signed distance of a closed triangle mesh (3D), negative inside.

    |g| is the distance to the closest point (``trimesh.proximity.closest_point``); the sign comes from
    ``mesh.contains`` (``sign="contains"``, the mesh must be watertight) or from the generalized
    winding number w > 1/2 (``sign="winding"``, robust to small holes, O(N F) memory in chunks).

    Computed in numpy float64 and returned in the dtype/device of x. NOT differentiable: the result
    carries no gradient with respect to x, even if x requires grad.
    """

    dim = 3

    def __init__(self, mesh, sign: str = "contains"):
        super().__init__()
        import trimesh

        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise TypeError(f"MeshSDF: expected a non-empty trimesh.Trimesh, given {type(mesh).__name__}")
        if sign not in ("contains", "winding"):
            raise ValueError(f"sign: expected 'contains' or 'winding', given {sign!r}")
        if sign == "contains" and not mesh.is_watertight:
            raise ValueError("MeshSDF: expected a watertight mesh for sign='contains', given a mesh that is "
                             "not watertight (repair it, or use sign='winding')")
        self.mesh, self.sign = mesh, sign

    def _eval(self, x):
        import trimesh

        p = x.detach().cpu().double().numpy()
        _, dist, _ = trimesh.proximity.closest_point(self.mesh, p)
        if self.sign == "contains":
            inside = self.mesh.contains(p)
        else:
            inside = _winding_number(np.asarray(self.mesh.vertices), np.asarray(self.mesh.faces), p) > 0.5
        return torch.as_tensor(np.where(inside, -dist, dist), dtype=x.dtype, device=x.device)

    def extra_repr(self):
        return f"vertices={len(self.mesh.vertices)}, faces={len(self.mesh.faces)}, sign={self.sign!r}"


def exact_sdf(mesh, points) -> np.ndarray:
    """Exact signed distance (N,) of points (N, 3) to a watertight triangle mesh, negative inside.

    point-cloud-utils' ``signed_distance_to_mesh`` (closest point on the triangles, sign from the
    mesh's orientation); float64, numpy. The mesh must be closed and consistently oriented outwards
    (:func:`efis_nb.surfaces.mesh_io.check_mesh`), else the sign has no meaning.
    """
    import point_cloud_utils as pcu

    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    v = np.ascontiguousarray(np.asarray(mesh.vertices, dtype=np.float64))
    f = np.ascontiguousarray(np.asarray(mesh.faces, dtype=np.int64))
    out = np.empty(len(p))
    step = 1 << 18
    for s in range(0, len(p), step):
        out[s:s + step] = pcu.signed_distance_to_mesh(p[s:s + step], v, f)[0]
    return out


def _bspline_weights(u: torch.Tensor) -> torch.Tensor:
    """Uniform cubic B-spline weights (..., 4) of the nodes i-1, i, i+1, i+2 at fraction u in [0, 1)."""
    u2, u3 = u * u, u * u * u
    return torch.stack([(1 - u) ** 3, 3 * u3 - 6 * u2 + 4, -3 * u3 + 3 * u2 + 3 * u + 1, u3], -1) / 6


class GridSDF(Implicit):
    """A signed distance sampled once on a grid and interpolated by a tricubic B-spline, clipped to a box.

    g(x) = max(s(x), b(x)): s is the interpolating cubic B-spline of the node values (C2, so grad g and
    its Hessian are continuous and the Neumann loss, Eq. 12, sees smooth normals; it reproduces cubics,
    error O(h^4) where the distance is smooth); b is the exact SDF of the box [-clip, clip]^3. Where the
    surface lies inside [-(clip - m), clip - m]^3 with m > 0, the maximum changes nothing inside the box
    (there |s| <= dist to the box face < |b|) and makes g >= b > 0 outside it, however far: the zero set of
    g is the surface's, everywhere a flow can pull a point from (f0(x, t) = g0(phi((x, t), -t)), Eq. 18).
    Not in the paper (its g is a SIREN, kept for the ``paper`` preset, :mod:`efis_nb.surfaces.siren`): a CPU
    substitute that costs seconds instead of minutes (BENCHMARKS.md).

    Parameters
    ----------
    values : (R, R, R) array of the signed distance at the nodes of the grid over [-bound, bound]^3
        (node (i, j, k) at -bound + (i, j, k) * 2 bound / (R - 1); x along the first axis).
    bound : half side of the grid (> clip + 2 cells, so the spline's stencil is inside the grid).
    clip : half side of the box outside of which g >= the box's SDF > 0; None: no clipping.

    Values are differentiable (twice) with respect to x; the node values are a buffer, not parameters.
    """

    dim = 3

    def __init__(self, values, bound: float, clip: float | None = 1.0):
        super().__init__()
        from scipy import ndimage

        v = np.asarray(values, dtype=np.float64)
        if v.ndim != 3 or len(set(v.shape)) != 1 or v.shape[0] < 8 or not np.isfinite(v).all():
            raise ValueError(f"GridSDF: expected finite values on a cubic grid (R, R, R), R >= 8, given "
                             f"shape {v.shape}")
        self.res, self.bound = int(v.shape[0]), _positive(bound, "bound")
        h = 2 * self.bound / (self.res - 1)
        if clip is not None and not 0 < clip < self.bound - 2 * h:
            raise ValueError(f"GridSDF: clip must lie in (0, bound - 2 cells) = (0, {self.bound - 2 * h:.4g}) "
                             f"so that the spline is exact inside the box, given {clip}")
        self.clip = None if clip is None else float(clip)
        self.register_buffer("values", torch.as_tensor(v))
        # interpolating spline: coefficients c with sum_k c_k B(i - k) = v_i (Unser's prefilter)
        coef = ndimage.spline_filter(v, order=3, mode="mirror")
        self.register_buffer("coef", torch.as_tensor(coef).reshape(-1))

    @classmethod
    def from_mesh(cls, mesh, res: int = 128, bound: float | None = None, clip: float | None = 1.0,
                  progress: bool = False) -> GridSDF:
        """Sample :func:`exact_sdf` of a watertight mesh on a res^3 grid (default bound: clip + 3 cells)."""
        res = int(res)
        if res < 8:
            raise ValueError(f"GridSDF.from_mesh: res must be >= 8, given {res}")
        if bound is None:
            c = 1.0 if clip is None else float(clip)
            bound = c * (res - 1) / (res - 7)          # clip + 3 cells: 2 for the stencil, 1 to spare
        axis = np.linspace(-bound, bound, res)
        values = np.empty((res, res, res))
        for i in tqdm(range(res), desc="exact SDF on the grid", unit="slice", disable=not progress,
                      leave=False):
            yz = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
            p = np.column_stack([np.full(len(yz), axis[i]), yz])
            values[i] = exact_sdf(mesh, p).reshape(res, res)
        return cls(values, bound, clip)

    def _coef_as(self, x: torch.Tensor) -> torch.Tensor:
        """The coefficients in the dtype/device of x, cast once (a grid of 128^3 is 2M numbers)."""
        c = self.coef
        if c.dtype == x.dtype and c.device == x.device:
            return c
        key = (c.data_ptr(), x.dtype, x.device)
        if getattr(self, "_cast_key", None) != key:
            self._cast, self._cast_key = c.to(dtype=x.dtype, device=x.device), key
        return self._cast

    def _spline(self, x: torch.Tensor) -> torch.Tensor:
        R = self.res
        s = (x + self.bound) * ((R - 1) / (2 * self.bound))           # (N, 3) grid coordinates
        s = s.clamp(1.0, R - 3.0 - 1e-9)     # keep the stencil i-1..i+2 inside (beyond, the box decides)
        i = torch.floor(s.detach())
        w = _bspline_weights(s - i)                                    # (N, 3, 4)
        idx = i.long()[..., None] + torch.arange(-1, 3, device=x.device)  # (N, 3, 4)
        flat = (idx[:, 0, :, None, None] * R + idx[:, 1, None, :, None]) * R + idx[:, 2, None, None, :]
        c = self._coef_as(x)[flat.reshape(len(x), -1)].reshape(-1, 4, 4, 4)   # (N, 4, 4, 4)
        return torch.einsum("nabc,na,nb,nc->n", c, w[:, 0], w[:, 1], w[:, 2])

    def _eval(self, x):
        if len(x) > 65536 and not (torch.is_grad_enabled() and x.requires_grad):
            return torch.cat([self._eval(x[s:s + 65536]) for s in range(0, len(x), 65536)])
        out = self._spline(x)
        if self.clip is not None:
            q = x.abs() - self.clip                                     # exact SDF of the box
            box = torch.linalg.vector_norm(q.clamp(min=0), dim=1) + q.max(dim=1).values.clamp(max=0)
            out = torch.maximum(out, box)
        return out

    def extra_repr(self):
        return f"res={self.res}, bound={self.bound:.4g}, clip={self.clip}"



