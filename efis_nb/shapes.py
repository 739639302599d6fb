"""Built-in shapes (procedural stand-ins for the paper's data), an articulated figure, mesh loading.

No third-party meshes ship with the package, so the notebooks run on shapes made here:

* a registry of named shapes in 2D and 3D (:func:`get`, :func:`names`), each a :class:`Shape` with
  an analytic implicit g (negative inside, ``efis_nb.implicit``) and a surface mesh (3D, watertight,
  marching cubes of g at a stated resolution with vertices Newton-projected onto g = 0) or closed
  polylines (2D). All fit in [-0.9, 0.9]^d, inside the paper's box [-1, 1]^d (the reconstruction grid
  is [-1.2, 1.2]^d). The topological genus is stored: a flow is a diffeomorphism, so it can only morph
  shapes of equal genus (Sec. 10);
* :class:`Figure`, a humanoid of smoothly blended capsules posed by joint angles, whose meshes share
  one connectivity across poses with exact per-vertex correspondences: the package's stand-in for
  FAUST (Sec. 6.2, Table 3) and for the Bear sequence (Table 4);
* editing handles for the bar and the tube in the NFGP format (Sec. 8, App. C);
* loading, normalising and checking real meshes (PLY / OBJ / OFF / STL).

2D polylines are lists of closed curves, each an (M, 2) array whose last point repeats the first,
oriented with the inside on the left (counter-clockwise around solid parts, clockwise around holes),
the format of :func:`efis_nb.meshing.extract_contours`. The "genus" of a 2D region is its number of
holes.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh

from efis_nb import implicit as imp
from efis_nb.meshing import extract_contours, extract_mesh
from efis_nb.sampling import project_to_surface

__all__ = [
    "POSES",
    "Figure",
    "MeshReport",
    "Shape",
    "Similarity",
    "check_mesh",
    "check_pair",
    "editing_handles",
    "figure_pose",
    "figure_sequence",
    "get",
    "interpolate_pose",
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
    implicit : efis_nb.implicit.Implicit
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
    """

    name: str
    dim: int
    implicit: imp.Implicit
    mesh: trimesh.Trimesh | None = None
    polyline: list | None = None
    genus: int = 0
    description: str = ""
    resolution: int | None = None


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
_FIGURE_POSES = ("rest", "t_pose", "arms_up", "walk", "wave")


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
        of :data:`POSES`.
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


@functools.cache
def _build(name: str, res: int | None) -> Shape:
    if name.startswith("figure_"):
        pose = name[len("figure_"):]
        if pose not in POSES:
            raise KeyError(f"unknown figure pose {pose!r} in {name!r}; poses: {sorted(POSES)}")
        return figure_pose(pose, res=res)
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


# ------------------------------------------------------------------------------ articulated figure

# Bones of the rest pose (an A-pose, y up, facing +z; "_l" is the +x side). Each bone: parent, joint
# (pivot, rest coordinates), capsules (a, b, radius), and an end point (landmark). Every joint is a
# ball joint: the child's capsule starts at the pivot, inside the parent's thicker end cap (shoulder
# girdle, pelvis, upper arm, thigh), so rotating the child changes the blend around the joint but
# never folds the parent's surface.
_S45, _C45 = math.sin(math.pi / 4), math.cos(math.pi / 4)
_S6, _C6 = math.sin(math.radians(6)), math.cos(math.radians(6))


def _bone(parent, joint, end, caps) -> dict:
    return {"parent": parent, "joint": joint, "end": end, "caps": caps}


def _bones() -> dict:
    """Rest-pose bones, lifted by 0.05 so the figure spans about y in [-0.87, 0.87]."""
    b = {}
    b["torso"] = _bone(None, (0.0, 0.0, 0.0), (0.0, 0.43, 0.0), [
        ((0.0, -0.06, 0.0), (0.0, 0.36, 0.0), 0.15),     # trunk
        ((-0.2, 0.40, 0.0), (0.2, 0.40, 0.0), 0.075),    # shoulder girdle
        ((-0.09, -0.12, 0.0), (0.09, -0.12, 0.0), 0.1),  # pelvis
    ])
    b["head"] = _bone("torso", (0.0, 0.50, 0.0), (0.0, 0.82, 0.0), [
        ((0.0, 0.50, 0.0), (0.0, 0.60, 0.0), 0.055),     # neck
        ((0.0, 0.64, 0.0), (0.0, 0.70, 0.0), 0.12),      # head
    ])
    for side, sx in (("l", 1.0), ("r", -1.0)):
        sh = np.array([0.2 * sx, 0.40, 0.0])
        el = sh + 0.3 * np.array([_S45 * sx, -_C45, 0.0])
        ha = el + 0.27 * np.array([_S45 * sx, -_C45, 0.0])
        hip = np.array([0.09 * sx, -0.12, 0.0])
        kn = hip + 0.38 * np.array([_S6 * sx, -_C6, 0.0])
        an = kn + 0.36 * np.array([_S6 * sx, -_C6, 0.0])
        b[f"upper_arm_{side}"] = _bone("torso", sh, el, [(sh, el, 0.055)])
        b[f"forearm_{side}"] = _bone(f"upper_arm_{side}", el, ha, [(el, ha, 0.045)])
        b[f"thigh_{side}"] = _bone("torso", hip, kn, [(hip, kn, 0.075)])
        b[f"shin_{side}"] = _bone(f"thigh_{side}", kn, an, [(kn, an, 0.06)])
    lift = np.array([0.0, 0.05, 0.0])
    for bone in b.values():
        bone["joint"] = np.asarray(bone["joint"], dtype=np.float64) + lift
        bone["end"] = np.asarray(bone["end"], dtype=np.float64) + lift
        bone["caps"] = [(np.asarray(a, dtype=np.float64) + lift, np.asarray(c, dtype=np.float64) + lift, r)
                        for a, c, r in bone["caps"]]
    return b


# angle name -> (bone, rotation axis in the parent frame); positive angles (degrees) raise the arms
# sideways (shoulder), swing arms / legs forward to +z (shoulder_*_fwd, hip), bend elbows forward and
# knees backward, nod the head forward; "root" turns the whole figure about +y.
_JOINTS = {
    "root": ("torso", (0.0, 1.0, 0.0)),
    "neck": ("head", (1.0, 0.0, 0.0)),
    "shoulder_l": ("upper_arm_l", (0.0, 0.0, 1.0)),
    "shoulder_r": ("upper_arm_r", (0.0, 0.0, -1.0)),
    "shoulder_l_fwd": ("upper_arm_l", (-1.0, 0.0, 0.0)),
    "shoulder_r_fwd": ("upper_arm_r", (-1.0, 0.0, 0.0)),
    "elbow_l": ("forearm_l", (-1.0, 0.0, 0.0)),
    "elbow_r": ("forearm_r", (-1.0, 0.0, 0.0)),
    "hip_l": ("thigh_l", (-1.0, 0.0, 0.0)),
    "hip_r": ("thigh_r", (-1.0, 0.0, 0.0)),
    "knee_l": ("shin_l", (1.0, 0.0, 0.0)),
    "knee_r": ("shin_r", (1.0, 0.0, 0.0)),
}

#: Named poses of :class:`Figure`: joint angles in degrees (missing joints are 0, the rest pose).
POSES: dict[str, dict[str, float]] = {
    "rest": {},
    "t_pose": {"shoulder_l": 45.0, "shoulder_r": 45.0},
    "arms_up": {"shoulder_l": 80.0, "shoulder_r": 80.0},
    "walk": {"hip_l": 25.0, "hip_r": -20.0, "knee_l": 5.0, "knee_r": 30.0, "shoulder_l_fwd": -20.0,
             "shoulder_r_fwd": 25.0, "elbow_l": 10.0, "elbow_r": 30.0},
    "wave": {"shoulder_r": 70.0, "elbow_r": 60.0, "shoulder_l": 10.0, "neck": 10.0, "root": 30.0},
}


def _rotation(axis, degrees: float) -> np.ndarray:
    """Rotation matrix (3, 3) by ``degrees`` about the unit ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    a = math.radians(degrees)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


class _Capsules(imp.Implicit):
    """Smooth union of C capsules, evaluated in one batched pass (the figure's implicit).

    d_c(x) = |x - a_c - h_c (b_c - a_c)| - r_c with h_c = clamp(<x - a_c, b_c - a_c> / |b_c - a_c|^2, 0, 1)
    (exact capsule SDFs), united by the log-sum-exp smooth minimum
    g(x) = -k log sum_c exp(-d_c(x) / k), which is C-infinity (smooth Newton steps and Hessians), lies
    below min_c d_c by at most k log C and equals it up to O(k exp(-gap / k)) away from the joints.
    """

    dim = 3

    def __init__(self, a, b, radius, k: float):
        super().__init__()
        a = torch.as_tensor(np.asarray(a, dtype=np.float64))
        b = torch.as_tensor(np.asarray(b, dtype=np.float64))
        r = torch.as_tensor(np.asarray(radius, dtype=np.float64))
        if a.ndim != 2 or a.shape[1] != 3 or b.shape != a.shape or r.shape != (a.shape[0],):
            raise ValueError(f"_Capsules: expected a, b (C, 3) and radius (C,), given {tuple(a.shape)}, "
                             f"{tuple(b.shape)}, {tuple(r.shape)}")
        if not k > 0:
            raise ValueError(f"_Capsules: expected a smoothing radius k > 0, given {k}")
        self.k = float(k)
        self.register_buffer("a", a)
        self.register_buffer("b", b)
        self.register_buffer("r", r)

    def distances(self, x: torch.Tensor) -> torch.Tensor:
        """Capsule SDFs d (N, C) at points x (N, 3)."""
        a, r = self._buf("a", x), self._buf("r", x)
        e = self._buf("b", x) - a                                      # (C, 3)
        w = x[:, None, :] - a[None]                                    # (N, C, 3)
        h = ((w * e).sum(-1) / (e * e).sum(-1)).clamp(0.0, 1.0)        # (N, C)
        return torch.linalg.vector_norm(w - h[..., None] * e, dim=-1) - r

    def _eval(self, x):
        return -self.k * torch.logsumexp(-self.distances(x) / self.k, dim=1)


class Figure:
    """A humanoid of smoothly united capsules, posed by joint angles, with exact correspondences.

    The posed implicit is g_theta(x) = smin_k over the capsules c of d_c(x; T_b(a_c), T_b(b_c), r_c)
    (log-sum-exp smooth minimum, see :class:`_Capsules`), where T_b = (R_b, t_b) is the rigid motion
    of the capsule's bone b from forward kinematics of the joint angles theta (:data:`POSES`,
    degrees). The rest pose is meshed once by marching cubes; a posed mesh has the same faces and
    vertex order: each vertex v is moved by linear blend skinning sum_b w_b(v) T_b(v) and then
    Newton-projected onto g_theta = 0 (x <- x - g grad g / |grad g|^2). The weights are compactly
    supported: with d_b the distance of v to bone b at rest and u_b = (d_b - min_b' d_b') / blend,
    w_b is proportional to max(1 - u_b, 0)^3, so a vertex farther than ``blend`` from every other bone
    moves rigidly with its own bone. Vertex i of every pose is "the same point of the body": a ground
    truth for correspondences (FAUST, Table 3) and, with :func:`interpolate_pose`, for morphs over
    time (Bear, Table 4).

    Parameters
    ----------
    res : int
        Marching-cubes resolution of the rest pose over [-1, 1]^3.
    k : float
        Smoothing radius of the capsule union.
    blend : float
        Width of the skinning transition between bones (distance units).
    newton_steps : int
        Projection steps after skinning.
    """

    joint_names = tuple(_JOINTS)

    def __init__(self, res: int = 128, k: float = 0.015, blend: float = 0.12, newton_steps: int = 5):
        self.res, self.k, self.blend, self.newton_steps = int(res), float(k), float(blend), int(newton_steps)
        if self.res < 16 or not (self.k > 0 and self.blend > 0):
            raise ValueError(f"Figure: expected res >= 16, k > 0 and blend > 0, given res={res}, k={k}, "
                             f"blend={blend}")
        self._bones = _bones()
        self.bone_names = tuple(self._bones)
        self._owner = np.array([bi for bi, bone in enumerate(self._bones.values()) for _ in bone["caps"]])
        self._rest_mesh = None
        self._weights = None

    # -- kinematics
    def transforms(self, angles=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Rigid motion (R (3, 3), t (3,)) of each bone, x_posed = R x_rest + t."""
        theta = self._angles(angles)
        out = {}
        for name, bone in self._bones.items():  # parents come before children
            j = bone["joint"]
            Q = np.eye(3)
            for jn, (bn, axis) in _JOINTS.items():
                if bn == name and theta[jn] != 0.0:
                    Q = _rotation(axis, theta[jn]) @ Q
            if bone["parent"] is None:
                Rp, tp = np.eye(3), np.zeros(3)
            else:
                Rp, tp = out[bone["parent"]]
            R = Rp @ Q
            t = Rp @ j + tp - R @ j
            out[name] = (R, t)
        return out

    def joints(self, angles=None) -> dict[str, np.ndarray]:
        """Posed joint positions (3,) of each bone and its end point (``<bone>_end``), e.g. landmarks."""
        T = self.transforms(angles)
        out = {}
        for name, bone in self._bones.items():
            R, t = T[name]
            out[name] = R @ bone["joint"] + t
            out[name + "_end"] = R @ bone["end"] + t
        return out

    def implicit(self, angles=None) -> imp.Implicit:
        """The posed analytic implicit g_theta (smooth union of the posed capsules)."""
        T = self.transforms(angles)
        a, b, r = [], [], []
        for name, bone in self._bones.items():
            R, t = T[name]
            for ca, cb, cr in bone["caps"]:
                a.append(R @ ca + t)
                b.append(R @ cb + t)
                r.append(cr)
        return _Capsules(a, b, r, k=self.k)

    # -- meshes
    @property
    def rest_mesh(self) -> trimesh.Trimesh:
        """The rest-pose mesh (built once; a copy is returned)."""
        self._ensure_rest()
        return self._rest_mesh.copy()

    @property
    def weights(self) -> np.ndarray:
        """Skinning weights (V, B) of the rest vertices over :attr:`bone_names`, rows sum to 1."""
        self._ensure_rest()
        return self._weights.copy()

    def pose_vertices(self, angles=None) -> np.ndarray:
        """Posed vertex positions (V, 3) float64, rows in the order of the rest mesh's vertices."""
        self._ensure_rest()
        theta = self._angles(angles)
        v = np.asarray(self._rest_mesh.vertices)
        if all(a == 0.0 for a in theta.values()):
            return v.copy()
        T = self.transforms(theta)
        R = np.stack([T[n][0] for n in self.bone_names])                 # (B, 3, 3)
        t = np.stack([T[n][1] for n in self.bone_names])                 # (B, 3)
        moved = np.einsum("bij,vj->vbi", R, v) + t[None]                 # (V, B, 3)
        posed = np.einsum("vb,vbi->vi", self._weights, moved)            # linear blend skinning
        x, _ = project_to_surface(self.implicit(theta), torch.as_tensor(posed), steps=self.newton_steps,
                                  with_normals=False)
        return x.numpy()

    def pose(self, angles=None, name: str | None = None) -> Shape:
        """The posed figure as a :class:`Shape` (genus 0): implicit g_theta and the posed mesh.

        Warns when faces of the posed mesh fold over (their normal opposes grad g_theta), which
        happens for poses far from the rest pose (measured: shoulders beyond about 85 degrees, hips
        beyond about 40, elbows beyond about 100, the neck beyond about 25, arms lowered into the
        trunk); the named :data:`POSES` have no folded face.
        """
        theta = self._angles(angles)
        g = self.implicit(theta)
        mesh = trimesh.Trimesh(vertices=self.pose_vertices(theta), faces=self._rest_mesh.faces.copy(),
                               process=False)
        folded = _folded_faces(mesh, g)
        if folded:
            warnings.warn(f"pose {theta}: {folded} of {len(mesh.faces)} faces of the posed figure fold over "
                          f"(joint angles too far from the rest pose for skinning + projection)",
                          stacklevel=2)
        label = name or (angles if isinstance(angles, str) else "figure")
        return Shape(label if label.startswith("figure") else f"figure_{label}", 3, g,
                     mesh=mesh, genus=0, description=f"articulated figure, angles {theta}",
                     resolution=self.res)

    # -- helpers
    @staticmethod
    def _angles(angles) -> dict[str, float]:
        if angles is None:
            angles = {}
        elif isinstance(angles, str):
            if angles not in POSES:
                raise KeyError(f"unknown pose {angles!r}; poses: {sorted(POSES)}")
            angles = POSES[angles]
        if not isinstance(angles, dict):
            raise TypeError(f"angles must be a pose name or a dict of joint angles, got "
                            f"{type(angles).__name__}")
        unknown = set(angles) - set(_JOINTS)
        if unknown:
            raise ValueError(f"unknown joint angle(s) {sorted(unknown)}; joints: {list(_JOINTS)}")
        out = {j: 0.0 for j in _JOINTS}
        for j, a in angles.items():
            a = float(a)
            if not math.isfinite(a):
                raise ValueError(f"joint angle {j!r} must be finite, got {a}")
            out[j] = a
        return out

    def _ensure_rest(self) -> None:
        if self._rest_mesh is not None:
            return
        g = self.implicit()
        # evaluate g only inside the capsules' bounding box (with a margin of 0.1 > k log C, the
        # most the smooth union lowers values); the grid value elsewhere is 1 (outside)
        r = g.r[:, None]
        lo = torch.minimum(g.a - r, g.b - r).min(dim=0).values - 0.1
        hi = torch.maximum(g.a + r, g.b + r).max(dim=0).values + 0.1

        def culled(x):
            box = ((x >= lo.to(x.dtype)) & (x <= hi.to(x.dtype))).all(dim=1)
            out = torch.ones(x.shape[0], dtype=x.dtype, device=x.device)
            if box.any():
                out[box] = g(x[box])
            return out

        mesh = _mesh_of(g, self.res, newton_steps=self.newton_steps, chunk=2**17, stand_in=culled)
        d_caps = g.distances(torch.tensor(np.asarray(mesh.vertices), dtype=torch.float64)).numpy()  # (V, C)
        d = np.stack([d_caps[:, self._owner == bi].min(axis=1) for bi in range(len(self._bones))], 1)
        u = (d - d.min(axis=1, keepdims=True)) / self.blend
        w = np.clip(1.0 - u, 0.0, None) ** 3                           # (V, B), 1 for the nearest bone
        self._weights = w / w.sum(axis=1, keepdims=True)
        self._rest_mesh = mesh


def _folded_faces(mesh: trimesh.Trimesh, g: imp.Implicit) -> int:
    """Number of faces whose normal points against grad g at the face centre."""
    c = torch.tensor(np.asarray(mesh.triangles_center), dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(g(c).sum(), c)
    return int(((torch.tensor(np.asarray(mesh.face_normals)) * grad).sum(dim=1) < 0).sum())


@functools.cache
def _figure(res: int) -> Figure:
    return Figure(res=res)


def figure_pose(angles="rest", res: int | None = None) -> Shape:
    """The default :class:`Figure` (cached per process) at a pose name of :data:`POSES` or angles."""
    return _figure(128 if res is None else int(res)).pose(angles)


def interpolate_pose(a, b, t: float) -> dict[str, float]:
    """Joint angles (1 - t) theta_a + t theta_b; ``a``, ``b`` pose names or angle dicts."""
    ta, tb = Figure._angles(a), Figure._angles(b)
    t = float(t)
    return {j: (1.0 - t) * ta[j] + t * tb[j] for j in ta}


def figure_sequence(a, b, times, res: int | None = None) -> list[Shape]:
    """Posed figures at interpolated angles for each t in ``times``: a ground-truth morph over time."""
    return [figure_pose(interpolate_pose(a, b, t), res=res) for t in times]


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


@dataclass
class Similarity:
    """The map x -> scale * x + translation (uniform scale, no rotation), and its inverse.

    Attributes
    ----------
    scale : float
    translation : (3,) ndarray
    """

    scale: float
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def apply(self, x):
        """Map points (N, 3) (ndarray or tensor, dtype kept)."""
        if isinstance(x, torch.Tensor):
            return x * self.scale + torch.as_tensor(self.translation, dtype=x.dtype, device=x.device)
        return np.asarray(x) * self.scale + self.translation

    def inverse(self) -> Similarity:
        """The inverse map x -> (x - translation) / scale."""
        return Similarity(1.0 / self.scale, -np.asarray(self.translation) / self.scale)

    @property
    def matrix(self) -> np.ndarray:
        """Homogeneous (4, 4) matrix, usable with ``trimesh.Trimesh.apply_transform``."""
        m = np.eye(4)
        m[:3, :3] *= self.scale
        m[:3, 3] = self.translation
        return m


@dataclass
class MeshReport:
    """What :func:`check_mesh` found. ``genus`` is the total genus over components."""

    n_vertices: int
    n_faces: int
    n_components: int
    watertight: bool
    euler: int
    genus: int
    volume: float


_FORMATS = (".ply", ".obj", ".off", ".stl")


def load_mesh(path, process: bool | None = None) -> trimesh.Trimesh:
    """Load a triangle mesh from PLY, OBJ, OFF or STL via trimesh.

    Parameters
    ----------
    path : str or path-like
    process : bool, optional
        Let trimesh merge duplicate vertices. Default: True for STL (a format without shared
        vertices), False otherwise, so the file's vertex order is kept (registered datasets such as
        FAUST rely on it for correspondences).

    Raises
    ------
    FileNotFoundError, ValueError (unsupported format, unreadable file, no faces)
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no mesh file at {path!r}")
    ext = os.path.splitext(path)[1].lower()
    if ext not in _FORMATS:
        raise ValueError(f"unsupported mesh format {ext or '(no extension)'!r} for {path!r}; expected one "
                         f"of {_FORMATS}")
    if process is None:
        process = ext == ".stl"
    try:
        mesh = trimesh.load(path, force="mesh", process=process)
    except Exception as err:
        raise ValueError(f"could not read {path!r} as a {ext} mesh: {type(err).__name__}: {err}") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path!r} holds no triangles (an empty mesh or a point cloud)")
    return mesh


def normalise(mesh: trimesh.Trimesh, bound: float = 1.0, margin: float = 0.1):
    """Centre and uniformly scale a mesh so its bounding box fits [-(bound - margin), bound - margin]^3.

    The bounding box centre goes to the origin and its largest half side to ``bound - margin``.

    Returns
    -------
    mesh : trimesh.Trimesh
        A transformed copy (the input is not modified).
    transform : Similarity
        The map applied; ``transform.inverse().apply(points)`` undoes it.
    """
    _check_trimesh(mesh, "mesh")
    lo, hi = mesh.bounds
    T = _fit_box(lo, hi, bound, margin)
    return _transformed(mesh, T), T


def normalise_pair(a: trimesh.Trimesh, b: trimesh.Trimesh, bound: float = 1.0, margin: float = 0.1,
                   align_feet: bool = False):
    """Normalise two meshes jointly, so that their relative size (and position) is kept.

    Without ``align_feet`` both get the same :class:`Similarity`, fitted to the union of their
    bounding boxes. With ``align_feet`` (as for FAUST, App. D) ``b`` is first shifted along y so that
    both lowest points (minimum y) coincide; then one scale and centring is fitted to both, so the two
    transforms differ only by that y shift.

    Returns
    -------
    a_n, b_n : trimesh.Trimesh (copies)
    transform_a, transform_b : Similarity
    """
    _check_trimesh(a, "a")
    _check_trimesh(b, "b")
    shift = np.zeros(3)
    if align_feet:
        shift[1] = a.bounds[0, 1] - b.bounds[0, 1]
    lo = np.minimum(a.bounds[0], b.bounds[0] + shift)
    hi = np.maximum(a.bounds[1], b.bounds[1] + shift)
    Ta = _fit_box(lo, hi, bound, margin)
    Tb = Similarity(Ta.scale, Ta.translation + Ta.scale * shift)
    return _transformed(a, Ta), _transformed(b, Tb), Ta, Tb


def check_mesh(mesh: trimesh.Trimesh, name: str = "mesh") -> MeshReport:
    """Check that a mesh can serve as a surface S for EFIS, and report its topology.

    Raises ``ValueError`` for an empty or non-watertight mesh (no inside/outside, so no SDF);
    warns for several connected components, inconsistent winding or inward-facing normals.
    The genus comes from the Euler characteristic chi = V - E + F: for c closed components,
    total genus = (2c - chi) / 2 (one component: genus = (2 - chi) / 2).
    """
    _check_trimesh(mesh, name)
    if not np.isfinite(mesh.vertices).all():
        raise ValueError(f"{name} has NaN/inf vertex coordinates")
    V, F = len(mesh.vertices), len(mesh.faces)
    edges = np.sort(mesh.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    E = len(counts)
    if not mesh.is_watertight:
        open_edges = int((counts == 1).sum())
        bad_edges = int((counts > 2).sum())
        raise ValueError(f"{name} is not watertight ({open_edges} boundary edges, {bad_edges} edges shared "
                         f"by more than two faces): an implicit needs a closed surface; repair it first "
                         f"(e.g. trimesh.repair.fill_holes, or a remesher such as ManifoldPlus)")
    n_comp = int(trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(F),
                                                    min_len=1).__len__())
    chi = V - E + F
    genus = (2 * n_comp - chi) // 2
    if n_comp > 1:
        warnings.warn(f"{name} has {n_comp} connected components; a flow maps each to itself, so the other "
                      f"shape needs the same components", stacklevel=2)
    if not mesh.is_winding_consistent:
        warnings.warn(f"{name} has inconsistent face winding; normals will be unreliable "
                      f"(trimesh.repair.fix_winding)", stacklevel=2)
    volume = float(mesh.volume)
    if volume < 0:
        warnings.warn(f"{name} has inward-facing normals (signed volume {volume:.4g} < 0); use "
                      f"mesh.invert()", stacklevel=2)
    return MeshReport(V, F, n_comp, True, int(chi), int(genus), volume)


def check_pair(a, b) -> tuple:
    """Check two shapes (meshes or :class:`Shape`) for morphing; raise on different topology.

    A flow is a diffeomorphism of space, so source and target must have the same genus and number of
    components (Sec. 10): otherwise no flow can morph one into the other.

    Returns
    -------
    (MeshReport or int, MeshReport or int)
        The reports of :func:`check_mesh` for meshes (3D), or the genus for 2D shapes.
    """
    infos = []
    for who, s in (("source", a), ("target", b)):
        if isinstance(s, Shape) and s.dim == 2:
            infos.append((s.genus, 1, s.genus))
        else:
            mesh = s.mesh if isinstance(s, Shape) else s
            rep = check_mesh(mesh, name=who)
            infos.append((rep.genus, rep.n_components, rep))
    (ga, ca, ra), (gb, cb, rb) = infos
    if ga != gb:
        raise ValueError(f"genus mismatch: source has genus {ga}, target has genus {gb}; a flow is a "
                         f"diffeomorphism and cannot create or close holes, so no flow can morph them "
                         f"(Sec. 10)")
    if ca != cb:
        raise ValueError(f"component mismatch: source has {ca} connected components, target {cb}; no flow "
                         f"can morph them (Sec. 10)")
    return ra, rb


def _check_trimesh(mesh, name) -> None:
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"{name} must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError(f"{name} is empty (0 faces)")


def _fit_box(lo, hi, bound, margin) -> Similarity:
    bound, margin = float(bound), float(margin)
    if not (bound > 0 and 0 <= margin < bound):
        raise ValueError(f"need bound > 0 and 0 <= margin < bound, got bound={bound}, margin={margin}")
    half = float(np.max(hi - lo)) / 2
    if not half > 0:
        raise ValueError("the mesh's bounding box has zero size")
    s = (bound - margin) / half
    return Similarity(s, -s * (np.asarray(lo) + np.asarray(hi)) / 2)


def _transformed(mesh: trimesh.Trimesh, T: Similarity) -> trimesh.Trimesh:
    out = mesh.copy()
    out.vertices = T.apply(np.asarray(mesh.vertices, dtype=np.float64))
    return out


def load_prepared(name, root="data/prepared") -> Shape:
    """A real mesh prepared by ``data_scripts/prepare.py`` as a :class:`Shape`.

    Parameters
    ----------
    name : str or path-like
        The prepared folder's name under ``root`` (or a path to the folder itself) holding
        ``mesh.ply`` (normalised into [-1, 1]^3) and ``sdf.pt`` (its fitted SIREN SDF).

    Raises
    ------
    FileNotFoundError
        When the folder or one of its files is missing, with the command that makes them.
    """
    folder = Path(name) if Path(name).is_dir() else Path(root) / str(name)
    missing = [f for f in ("mesh.ply", "sdf.pt") if not (folder / f).is_file()]
    if missing:
        raise FileNotFoundError(
            f"no prepared shape at {folder} (missing {', '.join(missing)}); make one with "
            f"`python data_scripts/prepare.py mesh YOUR_MESH.ply --name {Path(str(name)).name}`")
    mesh = load_mesh(folder / "mesh.ply")
    report = check_mesh(mesh, name=str(folder / "mesh.ply"))
    g = imp.load_siren(folder / "sdf.pt")
    for p in g.parameters():
        p.requires_grad_(False)
    return Shape(folder.name, 3, g, mesh=mesh, genus=report.genus,
                 description=f"prepared mesh from {folder}", resolution=None)
