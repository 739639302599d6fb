"""Real meshes: loading (PLY / OBJ / OFF / STL via trimesh), normalising into the paper's box, checks.

Meshes are checked for what a flow needs (Sec. 10): watertight, one component, and their genus from the
Euler characteristic; :func:`efis_nb.shapes.check_pair` refuses a genus mismatch, which no flow can
morph. Normalisations are :class:`Similarity` maps that can be undone.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

__all__ = ["MeshReport", "Similarity", "check_mesh", "load_mesh", "normalise", "normalise_pair"]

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

