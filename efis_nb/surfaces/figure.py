"""An articulated figure: the package's stand-in for FAUST (Sec. 6.2, Table 3) and the Bear sequence (Table 4).

A humanoid of smoothly blended capsules (torso, head, two arms, two legs) posed by joint angles. Every
pose has an analytic implicit and a mesh with the *same connectivity* and exact per-vertex
correspondences: the rest pose is meshed once, each vertex moves with its bones (compactly supported
skinning weights) and is Newton-projected back onto the posed zero level set. Any in-between pose
(:func:`interpolate_pose`) is a ground truth for a morph over time. ``efis_nb.surfaces.shapes.get("figure_walk")``
gives the named poses of :data:`POSES` as shapes.
"""
from __future__ import annotations

import functools
import math
import warnings

import numpy as np
import torch
import trimesh

from efis_nb.surfaces import implicit as imp
from efis_nb.surfaces import shapes as _shapes
from efis_nb.surfaces.sampling import project_to_surface
from efis_nb.surfaces.shapes import Shape, _mesh_of, _rotation

__all__ = ["POSES", "Figure", "figure_extremities", "figure_path", "figure_pose", "figure_sequence", "interpolate_pose", "path_pose"]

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
    "turned": {"root": 180.0},      # the rest pose turned about the vertical axis (Fig. 9)
    "step_up": {"shoulder_l": 60.0, "elbow_l": 45.0, "hip_r": 30.0, "knee_r": 40.0, "neck": -10.0},
}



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

    def extremities(self) -> dict[str, int]:
        """Rest-mesh vertex indices at the tips of the hands, feet and head (a handful of landmarks, Fig. 9).

        For each of the bones ``forearm_l/r`` (hands), ``shin_l/r`` (feet) and ``head``: the vertex nearest
        to the bone's end point pushed outwards along the bone by its end capsule's radius.
        """
        self._ensure_rest()
        v = np.asarray(self._rest_mesh.vertices)
        out = {}
        for label, bone in (("hand_l", "forearm_l"), ("hand_r", "forearm_r"), ("foot_l", "shin_l"),
                            ("foot_r", "shin_r"), ("head", "head")):
            a, b, r = self._bones[bone]["caps"][-1]
            tip = b + r * (b - a) / np.linalg.norm(b - a)
            out[label] = int(np.argmin(((v - tip) ** 2).sum(1)))
        return out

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


def figure_extremities(res: int | None = None) -> dict[str, int]:
    """:meth:`Figure.extremities` of the default figure (cached per process) at ``res``."""
    return _figure(128 if res is None else int(res)).extremities()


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


def path_pose(poses, t: float, knots=None) -> dict[str, float]:
    """Joint angles at time t of a piecewise-linear path through ``poses`` (names or angle dicts).

    ``knots``: the times of the poses, increasing from 0 to 1 (default: evenly spaced). Between two
    knots the angles are interpolated linearly (:func:`interpolate_pose`).
    """
    poses = list(poses)
    if len(poses) < 2:
        raise ValueError(f"a path needs at least 2 poses, got {len(poses)}")
    knots = np.linspace(0.0, 1.0, len(poses)) if knots is None else np.asarray(knots, dtype=float)
    if knots.shape != (len(poses),) or np.any(np.diff(knots) <= 0) or knots[0] != 0.0 or knots[-1] != 1.0:
        raise ValueError(f"knots must increase from 0 to 1, one per pose ({len(poses)}), got {knots.tolist()}")
    t = float(t)
    if not 0.0 <= t <= 1.0:
        raise ValueError(f"t must be in [0, 1], got {t}")
    i = min(int(np.searchsorted(knots, t, side="right")) - 1, len(poses) - 2)
    return interpolate_pose(poses[i], poses[i + 1], (t - knots[i]) / (knots[i + 1] - knots[i]))


def figure_path(poses, times, res: int | None = None, knots=None) -> list[Shape]:
    """Posed figures along a path through several poses (:func:`path_pose`), one per t in ``times``:
    an animated sequence with exact per-vertex correspondences (the stand-in for the Bear, Table 4)."""
    return [figure_pose(path_pose(poses, t, knots), res=res) for t in times]


def _named_pose(pose: str, res: int | None) -> Shape:
    """``efis_nb.surfaces.shapes.get("figure_<pose>")``: a pose of :data:`POSES`."""
    if pose not in POSES:
        raise KeyError(f"unknown figure pose {pose!r} in 'figure_{pose}'; poses: {sorted(POSES)}")
    return figure_pose(pose, res=res)


_shapes._FAMILIES["figure_"] = _named_pose   # shapes.get("figure_walk"), without shapes importing us
