"""Built-in shapes (procedural stand-ins for the paper's data), an articulated figure, mesh loading.

No third-party meshes ship with the package, so the notebooks run on shapes made here:

* a registry of named shapes in 2D and 3D (:func:`get`, :func:`names`), each a :class:`Shape` with
  an analytic implicit g (negative inside, ``efis_nb.surfaces.implicit``) and a surface mesh (3D, watertight,
  marching cubes of g at a stated resolution with vertices Newton-projected onto g = 0) or closed
  polylines (2D). All fit in [-0.9, 0.9]^d, inside the paper's box [-1, 1]^d (the reconstruction grid
  is [-1.2, 1.2]^d). The topological genus is stored: a flow is a diffeomorphism, so it can only morph
  shapes of equal genus (Sec. 10);
* the poses of the articulated figure (``"figure_<pose>"``, made by :mod:`efis_nb.surfaces.figure`, the
  package's stand-in for FAUST and the Bear sequence);
* editing handles for the bar and the tube in the NFGP format (Sec. 8, App. C);
* loading, normalising and checking real meshes (:mod:`efis_nb.surfaces.mesh_io`, re-exported here), the
  topology check of a pair, and shapes prepared by ``data_scripts/prepare.py``.

2D polylines are lists of closed curves, each an (M, 2) array whose last point repeats the first,
oriented with the inside on the left (counter-clockwise around solid parts, clockwise around holes),
the format of :func:`efis_nb.surfaces.meshing.extract_contours`. The "genus" of a 2D region is its number of
holes.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from efis_nb.surfaces import implicit as imp
from efis_nb.surfaces.mesh_io import (
    MeshError,
    MeshReport,
    Similarity,
    check_mesh,
    load_mesh,
    normalise,
    normalise_pair,
)
from efis_nb.surfaces.meshing import extract_contours, extract_mesh
from efis_nb.surfaces.sampling import project_to_surface

__all__ = [
    "MeshReport",
    "Shape",
    "Similarity",
    "TopologyMismatch",
    "check_mesh",
    "check_pair",
    "editing_handles",
    "from_implicit",
    "get",
    "load_mesh",
    "load_prepared",
    "names",
    "normalise",
    "normalise_pair",
]


@dataclass
class Shape:
    """A named shape: its implicit and an explicit surface.

    Attributes
    ----------
    name : str
    dim : int
        2 or 3.
    implicit : efis_nb.surfaces.implicit.Implicit
        g : (N, dim) -> (N,), negative inside.
    mesh : trimesh.Trimesh or None
        3D only: watertight surface mesh, vertices (V, 3) on g = 0 (to ~1e-6), outward normals.
    polyline : list of (M_i, 2) ndarray or None
        2D only: closed curves (last point = first), inside on the left, points on g = 0.
    genus : int
        3D: genus of the closed surface; 2D: number of holes of the region.
    description : str
    resolution : int or None
        Marching-cubes / marching-squares resolution over [-1, 1]^dim the surface was made at; for
        polygons (star, letters), whose exact outline is used, edges are split into pieces of at
        most 2 / resolution. None for the icosphere.
    fit_report : dict or None
        Meshes from files and prepared shapes: the report of the fitted g
        (:func:`efis_nb.surfaces.fitting.fit_report`: time, surface error, sign accuracy, topology of the zero set).
    """

    name: str
    dim: int
    implicit: imp.Implicit
    mesh: trimesh.Trimesh | None = None
    polyline: list | None = None
    genus: int = 0
    description: str = ""
    resolution: int | None = None
    fit_report: dict | None = None


# --------------------------------------------------------------------------------- private implicits


class _Swept(imp.Implicit):
    """Tube of radius r swept along the zero level set C of a 2D SDF g2 placed in the plane z = 0.

    Exact SDF: the distance from (p, z) to a point c of C is sqrt(|p - c|^2 + z^2), so
    dist((p, z), C) = sqrt(g2(p)^2 + z^2) and g(p, z) = sqrt(g2(p)^2 + z^2) - r.
    With g2 a circle of radius R this is the torus (R, r).
    """

    dim = 3

    def __init__(self, curve: imp.Implicit, radius: float):
        super().__init__()
        if curve.dim != 2:
            raise ValueError(f"_Swept: expected a 2D curve implicit, given dim {curve.dim}")
        self.curve, self.radius = curve, float(radius)

    def _eval(self, x):
        d = self.curve(x[:, :2])
        return torch.sqrt(d * d + x[:, 2] ** 2) - self.radius


class _RoundedTube(imp.Implicit):
    """Exact SDF of a thick-walled tube along the x axis with rounded rims.

    Mid-wall radius ``rm``, wall thickness ``2 w``, length ``2 h``, rim rounding ``rho``: the sharp
    tube {| |(y, z)| - rm | <= w - rho, |x| <= h - rho} offset by rho.
    """

    dim = 3

    def __init__(self, rm: float, w: float, h: float, rho: float):
        super().__init__()
        if not (0 < rho < w < rm and rho < h):
            raise ValueError(f"_RoundedTube: expected 0 < rho < w < rm and rho < h, given "
                             f"rm={rm}, w={w}, h={h}, rho={rho}")
        self.rm, self.w, self.h, self.rho = rm, w, h, rho

    def _eval(self, x):
        radial = torch.sqrt(x[:, 1] ** 2 + x[:, 2] ** 2)
        q = torch.stack([(radial - self.rm).abs() - (self.w - self.rho),
                         x[:, 0].abs() - (self.h - self.rho)], dim=1)  # (N, 2)
        inside = q.max(dim=1).values.clamp(max=0)
        return inside + torch.linalg.vector_norm(q.clamp(min=0), dim=1) - self.rho


class _NoisySphere(imp.Implicit):
    """A sphere with small radial oscillations: the "sphere with added noise" canonical of Fig. 15 (Sec. 7).

    Star-shaped about the origin, so genus 0 for any amplitude below the radius:
    g(x) = |x| - (R + a n(x / |x|)), with n(u) = sum_k cos(w d_k . u + p_k) / sqrt(K) a sum of K plane
    waves of angular frequency w on the unit sphere, directions d_k and phases p_k drawn once from a
    fixed seed (the shape is the same on every machine). The noise fades linearly to 0 inside
    |x| < R / 2 (far from S), where u = x / |x| would make grad g blow up. Not an exact SDF: near S,
    |grad g| lies within 1 +- a w sqrt(K) / R, which is enough for the losses and for meshing (the
    vertices are still Newton-projected onto g = 0).
    """

    dim = 3

    def __init__(self, radius: float = 0.6, amplitude: float = 0.015, frequency: float = 16.0, waves: int = 16,
                 seed: int = 0):
        super().__init__()
        if not 0 < amplitude * waves**0.5 < radius:
            raise ValueError(f"_NoisySphere: expected 0 < amplitude sqrt(waves) < radius, given amplitude "
                             f"{amplitude}, waves {waves}, radius {radius}")
        rng = np.random.default_rng(seed)
        d = rng.normal(size=(waves, 3))
        self.register_buffer("d", torch.as_tensor(d / np.linalg.norm(d, axis=1, keepdims=True)))
        self.register_buffer("p", torch.as_tensor(rng.uniform(0, 2 * np.pi, waves)))
        self.radius, self.amplitude, self.frequency, self.waves = float(radius), float(amplitude), float(frequency), waves

    def _eval(self, x):
        r = torch.linalg.vector_norm(x, dim=1)
        u = x / r.clamp(min=1e-9)[:, None]
        n = torch.cos(self.frequency * u @ self._buf("d", x).T + self._buf("p", x)).sum(1) / self.waves**0.5
        fade = (r / (0.5 * self.radius)).clamp(max=1.0)      # 1 on and near S; tames grad g near the centre
        return r - (self.radius + self.amplitude * fade * n)


# ------------------------------------------------------------------------------------ registry


@dataclass(frozen=True)
class _Spec:
    dim: int
    make: Callable[[], imp.Implicit]
    genus: int
    description: str
    res: int | None = 96  # marching cubes / squares resolution over [-1, 1]^dim


def _blob() -> imp.Implicit:
    # sphere with seven smooth bumps at golden-spiral directions
    k = np.arange(7) + 0.5
    z = 1 - 2 * k / 7
    phi = np.pi * (1 + 5**0.5) * k
    dirs = np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], 1)
    bumps = [imp.Sphere(0.2, centre=0.5 * d) for d in dirs]
    return imp.union(imp.Sphere(0.55), *bumps, k=0.15)


def _double_torus() -> imp.Implicit:
    a = imp.Torus(0.35, 0.13).translate((-0.38, 0.0, 0.0))
    b = imp.Torus(0.35, 0.13).translate((0.38, 0.0, 0.0))
    return imp.union(a, b, k=0.08)


_SPECS: dict[str, _Spec] = {
    # 3D
    "sphere": _Spec(3, lambda: imp.Sphere(0.6), 0, "sphere of radius 0.6 (icosphere mesh)", None),
    "rounded_box": _Spec(3, lambda: imp.RoundedBox((0.6, 0.45, 0.35), radius=0.15), 0,
                         "box of half extents (0.6, 0.45, 0.35) with edges rounded by 0.15"),
    "noisy_sphere": _Spec(3, _NoisySphere, 0, "sphere of radius 0.6 with radial noise: 16 plane waves of frequency 16, "
                          "amplitude 0.015 (Fig. 15's noisy canonical)", 128),
    "blob": _Spec(3, _blob, 0, "sphere of radius 0.55 with seven smooth bumps (smooth union, k=0.15)"),
    "torus": _Spec(3, lambda: imp.Torus(0.55, 0.22), 1,
                   "torus around the z axis, major radius 0.55, minor radius 0.22"),
    "square_ring": _Spec(3, lambda: _Swept(imp.RoundedBox((0.5, 0.5), radius=0.2), 0.18), 1,
                         "tube of radius 0.18 swept along a rounded square (half side 0.5) in z = 0"),
    "double_torus": _Spec(3, _double_torus, 2,
                          "two tori (0.35, 0.13) at x = -0.38 and 0.38, smoothly united (k=0.08)", 128),
    "bar": _Spec(3, lambda: imp.RoundedBox((0.8, 0.15, 0.15), radius=0.05), 0,
                 "bar along x, half extents (0.8, 0.15, 0.15), rounded by 0.05 (for editing)", 128),
    "tube": _Spec(3, lambda: _RoundedTube(rm=0.2, w=0.06, h=0.75, rho=0.02), 1,
                  "tube along x, radii 0.14..0.26, length 1.5, rounded rims (for editing)", 128),
    # 2D
    "circle": _Spec(2, lambda: imp.Circle(0.6), 0, "disc of radius 0.6 at the origin", 400),
    "disc": _Spec(2, lambda: imp.Circle(0.35, centre=(0.25, 0.2)), 0,
                  "small disc, radius 0.35 at (0.25, 0.2): 'circle' moved and scaled", 400),
    "star": _Spec(2, lambda: imp.Star(5, r_out=0.8, r_in=0.4), 0, "five-pointed star, radii 0.8 / 0.4",
                  400),
    "rounded_box_2d": _Spec(2, lambda: imp.RoundedBox((0.7, 0.45), radius=0.15), 0,
                            "rectangle of half extents (0.7, 0.45) with corners rounded by 0.15", 400),
    "annulus": _Spec(2, lambda: imp.difference(imp.Circle(0.7), imp.Circle(0.35)), 1,
                     "annulus between radii 0.35 and 0.7", 400),
}
_LETTERS = "ABCDEOPS"  # listed by names(); get("letter_X") accepts any one-piece glyph
_FIGURE_POSES = ("rest", "t_pose", "arms_up", "walk", "wave", "turned", "step_up")  # = figure.POSES (tested)


def names(dim: int | None = None) -> list[str]:
    """Names accepted by :func:`get`, optionally only those of dimension ``dim`` (2 or 3)."""
    if dim not in (None, 2, 3):
        raise ValueError(f"dim must be None, 2 or 3, got {dim!r}")
    out = [n for n, s in _SPECS.items() if dim in (None, s.dim)]
    if dim in (None, 2):
        out += [f"letter_{c}" for c in _LETTERS]
    if dim in (None, 3):
        out += [f"figure_{p}" for p in _FIGURE_POSES]
    return out


def get(name: str, res: int | None = None) -> Shape:
    """The built-in shape ``name`` (see :func:`names`), surface built once per process and cached.

    Parameters
    ----------
    name : str
        A registry name, ``"letter_<c>"`` for a one-piece glyph c, or ``"figure_<pose>"`` for a pose
        of :data:`efis_nb.surfaces.figure.POSES`.
    res : int, optional
        Override the stated meshing resolution (over [-1, 1]^dim). Ignored for the icosphere.

    Returns
    -------
    Shape
        A fresh copy of the cached mesh / polylines (safe to modify); the implicit is shared.
    """
    if not isinstance(name, str):
        raise TypeError(f"shape name must be a str, got {type(name).__name__}")
    shape = _build(name, res)
    return dataclasses.replace(
        shape,
        mesh=None if shape.mesh is None else shape.mesh.copy(),
        polyline=None if shape.polyline is None else [c.copy() for c in shape.polyline],
    )


def from_implicit(g: imp.Implicit, name: str, *, res: int = 96, genus: int | None = None,
                  description: str = "") -> Shape:
    """A :class:`Shape` of any implicit g (negative inside), its surface made as the built-in shapes' are.

    EFIS needs only a Lipschitz implicit that can be queried and differentiated anywhere (Sec. 9, Fig. 25:
    Gaussian RBF sums, :class:`efis_nb.surfaces.implicit.RBFImplicit`); this gives such a g the surface
    samples and the mesh (3D) or closed curves (2D) that a morph, its metrics and its views take: marching
    cubes / squares of g at ``res`` over [-1, 1]^d, vertices Newton-projected onto g = 0.

    Parameters
    ----------
    g : Implicit with ``dim`` 2 or 3, g : (N, dim) -> (N,).
    name : str.  description : str.
    res : int, the meshing resolution over [-1, 1]^dim (>= 16).
    genus : int, optional; the genus (3D) or number of holes (2D) the surface must have: ValueError if the
        surface made has another one. None: measured (:func:`efis_nb.surfaces.topology.surface_topology`).

    Raises
    ------
    ValueError when the zero set is empty, leaves the box [-1, 1]^d, has more than one component (a flow
    cannot split or merge parts), or has another genus than ``genus``.
    """
    from efis_nb.surfaces.topology import surface_topology
    dim = getattr(g, "dim", None)
    if dim not in (2, 3):
        raise ValueError(f"from_implicit: g must be an Implicit of dim 2 or 3, got dim={dim!r}")
    if isinstance(res, bool) or int(res) != res or res < 16:
        raise ValueError(f"from_implicit: res must be an integer >= 16, got {res!r}")
    res = int(res)
    if dim == 3:
        mesh = _mesh_of(g, res)
        if len(mesh.faces) == 0:
            raise ValueError(f"from_implicit: the zero set of {name!r} is empty in [-1, 1]^3")
        topo = surface_topology(mesh)
        if not topo["closed"]:
            raise ValueError(f"from_implicit: the surface of {name!r} is not closed in [-1, 1]^3 "
                             f"({topo['boundary_edges']} boundary edges): does the shape fit in the box?")
        solids, found = topo["components"], topo["genus"][0]
        out = Shape(name, 3, g, mesh=mesh, genus=found, description=description, resolution=res)
    else:
        curves = _curves_of(g, res)
        solids, found = _count_regions(curves)
        out = Shape(name, 2, g, polyline=curves, genus=found, description=description, resolution=res)
    if solids != 1:
        raise ValueError(f"from_implicit: {name!r} has {solids} separate parts; expected one piece "
                         "(a flow cannot split or merge parts)")
    if genus is not None and found != genus:
        raise ValueError(f"from_implicit: {name!r} has genus {found}, expected {genus}")
    return out


#: Shape families defined by modules that build on this one, ``prefix -> make(rest_of_name, res)``:
#: :mod:`efis_nb.surfaces.figure` registers ``"figure_"`` when imported (``import efis_nb`` imports it), so this
#: module never imports that one and imports run one way.
_FAMILIES: dict[str, Callable] = {}


@functools.cache
def _build(name: str, res: int | None) -> Shape:
    for prefix, make in _FAMILIES.items():
        if name.startswith(prefix):
            return make(name[len(prefix):], res)
    if name.startswith("letter_"):
        text = name[len("letter_"):]
        if len(text) != 1:
            raise KeyError(f"letter shapes take one character, as in 'letter_A', got {name!r}")
        spec = _Spec(2, lambda: imp.Glyph(text, size=1.5), -1, f"glyph {text!r} (DejaVu Sans)", 256)
    elif name in _SPECS:
        spec = _SPECS[name]
    else:
        raise KeyError(f"unknown shape {name!r}; known shapes: {names()}")
    g = spec.make()
    r = res if res is not None else spec.res
    if spec.dim == 3:
        if name == "sphere" and res is None:
            mesh = trimesh.creation.icosphere(subdivisions=4, radius=g.radius)
            r = None
        else:
            mesh = _mesh_of(g, r)
        genus = spec.genus
        return Shape(name, 3, g, mesh=mesh, genus=genus, description=spec.description, resolution=r)
    curves = _curves_of(g, r)
    solids, holes = _count_regions(curves)
    if solids != 1:
        raise ValueError(f"shape {name!r} has {solids} separate solid parts; built-in 2D shapes must be "
                         f"one piece (a flow cannot split or merge parts)")
    genus = holes if spec.genus < 0 else spec.genus
    return Shape(name, 2, g, polyline=curves, genus=genus, description=spec.description, resolution=r)


_CHUNK = 2**20  # grid points per implicit call when meshing: fewer, larger torch calls


def _mesh_of(g: imp.Implicit, res: int, bound: float = 1.0, newton_steps: int = 3,
             chunk: int = _CHUNK, stand_in=None) -> trimesh.Trimesh:
    """Marching cubes of g (or of ``stand_in``, a cheaper field with the same zero set) on
    [-bound, bound]^3, vertices Newton-projected onto g = 0 (float64)."""
    mesh = extract_mesh(g if stand_in is None else stand_in, res=res, bound=bound, dtype=torch.float64,
                        device="cpu", progress=False, chunk=chunk)
    v = torch.tensor(np.asarray(mesh.vertices), dtype=torch.float64)
    v, _ = project_to_surface(g, v, steps=newton_steps, with_normals=False)
    mesh = trimesh.Trimesh(vertices=v.numpy(), faces=mesh.faces, process=False)
    mesh.merge_vertices()  # marching cubes already shares vertices; this only joins coincident ones
    return mesh


def _curves_of(g: imp.Implicit, res: int, bound: float = 1.0, newton_steps: int = 3) -> list:
    """Closed curves of a 2D implicit, inside on the left: the exact loops of a polygon (subdivided
    into pieces of at most 2 bound / res), else marching squares with Newton-projected vertices."""
    if isinstance(g, imp.Polygon):
        return _polygon_loops(g, max_len=2.0 * bound / res)
    curves = extract_contours(g, res=res, bound=bound, dtype=torch.float64, device="cpu",
                              progress=False, chunk=_CHUNK)
    out = []
    for c in curves:
        if not np.array_equal(c[0], c[-1]):
            raise ValueError("a contour of the shape is cut by the box [-1, 1]^2: the shape does not fit")
        p = torch.as_tensor(c[:-1], dtype=torch.float64)
        p, _ = project_to_surface(g, p, steps=newton_steps, with_normals=False)
        p = p.numpy()
        out.append(np.concatenate([p, p[:1]]))
    return out


def _polygon_loops(g: imp.Polygon, max_len: float) -> list:
    a, b = g.a.numpy(), g.b.numpy()  # (M, 2) edge starts and ends, loop after loop
    loops, start = [], 0
    for i in range(len(a)):
        if np.array_equal(b[i], a[start]):  # the edge that closes the current loop
            loops.append(a[start:i + 1])
            start = i + 1
    if start != len(a):
        raise ValueError("polygon edges do not form closed loops")
    out = []
    for v in loops:
        w = np.roll(v, -1, axis=0)
        pieces = np.maximum(1, np.ceil(np.linalg.norm(w - v, axis=1) / max_len).astype(int))
        pts = [v[i] + (w[i] - v[i]) * (np.arange(m)[:, None] / m) for i, m in enumerate(pieces)]
        c = np.concatenate(pts)
        c = np.concatenate([c, c[:1]])
        # orient with the inside on the left: probe just left of the longest edge's midpoint
        e = np.argmax(np.linalg.norm(w - v, axis=1))
        d = w[e] - v[e]
        probe = (v[e] + w[e]) / 2 + 1e-6 * np.array([-d[1], d[0]]) / np.linalg.norm(d)
        with torch.no_grad():
            left_inside = float(g(torch.as_tensor(probe[None], dtype=torch.float64))[0]) < 0
        out.append(c if left_inside else c[::-1].copy())
    return out


def _signed_area(c: np.ndarray) -> float:
    x, y = c[:, 0], c[:, 1]
    return 0.5 * float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))


def _count_regions(curves) -> tuple[int, int]:
    """(number of counter-clockwise curves = solid parts, number of clockwise curves = holes)."""
    areas = [_signed_area(c) for c in curves]
    return sum(a > 0 for a in areas), sum(a < 0 for a in areas)


def _rotation(axis, degrees: float) -> np.ndarray:
    """Rotation matrix (3, 3) by ``degrees`` about the unit ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    a = math.radians(degrees)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


# ------------------------------------------------------------------------------- editing handles


def editing_handles(shape_name: str, kind: str = "twist", angle: float = 90.0) -> dict[str, np.ndarray]:
    """Handle points and their targets for editing the bar or the tube (Sec. 8, NFGP format).

    Handles are points on the two end faces (x = -L and x = +L). The middle cross-section x = 0 is the
    one that stays put:

    * ``"twist"``: the end at +L is turned by +angle/2 and the end at -L by -angle/2 about the x axis
      (a relative twist of ``angle``, 90 degrees by default);
    * ``"bend"``: the bar's axis becomes a circular arc of the same length in the xy plane, bending
      towards +y, whose end tangents differ by ``angle``; each end face is moved and turned with it
      (by -+angle/2 about z).

    Returns
    -------
    dict with ``handles`` (K, 3) and ``targets`` (K, 3) float64 arrays (handle i moves to target i).
    """
    if shape_name not in ("bar", "tube"):
        raise ValueError(f"editing handles exist for 'bar' and 'tube', got {shape_name!r}")
    if kind not in ("twist", "bend"):
        raise ValueError(f"kind must be 'twist' or 'bend', got {kind!r}")
    angle = float(angle)
    if not (0 < abs(angle) <= 180):
        raise ValueError(f"angle must be in (0, 180] degrees in magnitude, got {angle}")
    if shape_name == "bar":
        L = 0.8  # flat end faces at x = +-0.8 for |y|, |z| <= 0.1
        yz = np.array([(y, z) for y in (-0.08, 0.0, 0.08) for z in (-0.08, 0.0, 0.08)])
    else:
        L = 0.75  # annular end faces at x = +-0.75 for radius in [0.16, 0.24]
        phi = np.arange(8) * np.pi / 4
        yz = 0.2 * np.stack([np.cos(phi), np.sin(phi)], 1)
    ends = [np.column_stack([np.full(len(yz), s * L), yz]) for s in (-1.0, 1.0)]
    handles = np.concatenate(ends)
    if kind == "twist":
        targets = np.concatenate([ends[0] @ _rotation((1, 0, 0), -angle / 2).T,
                                  ends[1] @ _rotation((1, 0, 0), angle / 2).T])
    else:
        rho = L / math.radians(angle / 2)  # arc radius: an arc of length L turns by angle / 2
        theta = handles[:, 0] / rho
        r = rho - handles[:, 1]
        targets = np.column_stack([r * np.sin(theta), rho - r * np.cos(theta), handles[:, 2]])
    return {"handles": handles, "targets": targets}


# -------------------------------------------------------------------------------- real meshes

class TopologyMismatch(MeshError):
    """Source and target differ in genus or components: no flow can morph them (Sec. 10)."""


def check_pair(a, b) -> tuple:
    """Check two shapes (meshes, :class:`Shape` or the :class:`MeshReport` of a checked mesh) for morphing; raise
    on different topology. A report is used as it is (a mesh file checked once is not checked again).

    A flow is a diffeomorphism of space, so source and target must have the same number of components
    and the same genus component for component (Sec. 10): otherwise no flow can morph one into the other.

    Returns
    -------
    (MeshReport or int, MeshReport or int)
        The reports of :func:`check_mesh` for meshes (3D), or the genus for 2D shapes.

    Raises
    ------
    TopologyMismatch (a ValueError) naming both topologies; ValueError for an unusable mesh.
    """
    infos = []
    for who, s in (("source", a), ("target", b)):
        if isinstance(s, Shape) and s.dim == 2:
            infos.append((s.genus, 1, [s.genus], s.genus))
        else:
            rep = s if isinstance(s, MeshReport) else check_mesh(s.mesh if isinstance(s, Shape) else s, name=who)
            infos.append((rep.genus, rep.n_components, sorted(rep.component_genus), rep))
    (ga, ca, la, ra), (gb, cb, lb, rb) = infos
    if ca != cb:
        raise TopologyMismatch(f"component mismatch: source has {ca} connected components, target {cb}; no "
                               f"flow can morph them (Sec. 10)")
    if la != lb:
        what = (f"source has genus {ga}, target has genus {gb}" if ca == 1 else
                f"source components have genus {la}, target components {lb}")
        raise TopologyMismatch(f"genus mismatch: {what}; a flow is a diffeomorphism and cannot create or "
                               f"close holes, so no flow can morph them (Sec. 10)")
    return ra, rb


def load_prepared(name, root="data/prepared") -> Shape:
    """A real mesh prepared by ``data_scripts/prepare.py`` as a :class:`Shape`.

    Parameters
    ----------
    name : str or path-like
        The prepared folder's name under ``root`` (or a path to the folder itself) holding
        ``mesh.ply`` (normalised into [-0.9, 0.9]^3) and ``sdf.pt`` (its fitted SDF,
        :func:`efis_nb.surfaces.fitting.save_sdf`; a bare SirenSDF file of older versions is read too and
        clipped to the training box like a new one).

    Raises
    ------
    FileNotFoundError
        When the folder or one of its files is missing, with the command that makes them.
    """
    from efis_nb.surfaces import fitting, siren
    folder = Path(name) if Path(name).is_dir() else Path(root) / str(name)
    missing = [f for f in ("mesh.ply", "sdf.pt") if not (folder / f).is_file()]
    if missing:
        raise FileNotFoundError(
            f"no prepared shape at {folder} (missing {', '.join(missing)}); make one with "
            f"`python data_scripts/prepare.py mesh YOUR_MESH.ply --name {Path(str(name)).name}`")
    mesh = load_mesh(folder / "mesh.ply")
    report = check_mesh(mesh, name=str(folder / "mesh.ply"))
    try:
        g, fit = fitting.load_sdf(folder / "sdf.pt")
    except ValueError:
        g, fit = fitting._clip(siren.load_siren(folder / "sdf.pt")).eval().requires_grad_(False), None
    return Shape(folder.name, 3, g, mesh=mesh, genus=report.genus,
                 description=f"prepared mesh from {folder}", resolution=None, fit_report=fit)
