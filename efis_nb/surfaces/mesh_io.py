"""Real meshes: loading (PLY / OBJ / OFF / STL via trimesh), cleaning, opt-in repair, normalising, checks.

What a user's mesh goes through, in order:

1. :func:`load_mesh` reads it and :func:`clean_mesh` merges vertices by position (OBJ files duplicate
   them along UV and normal seams, which leaves a closed surface looking open), drops faces that
   collapse and unreferenced vertices, and records what it did in ``mesh.metadata["cleaning"]``.
   The order of the remaining vertices is kept (registered datasets such as FAUST rely on it).
2. Opt-in only, never silent: :func:`repair_mesh` closes small holes (trimesh's hole filling) or
   rebuilds a watertight manifold (point-cloud-utils, after Huang et al. 2018), and reports how far the
   repaired surface lies from the original.
3. :func:`check_mesh` checks what a flow needs (Sec. 10): closed (watertight), every vertex a
   manifold vertex (one fan of faces, else the genus is undefined), and reports the components and the
   genus of each from its Euler characteristic; :func:`efis_nb.surfaces.shapes.check_pair` refuses a pair of
   different topology, which no flow can morph.
4. :func:`normalise` / :func:`normalise_pair` map it into [-EXTENT, EXTENT]^3 (:mod:`efis_nb.surfaces.boxes`)
   by :class:`Similarity` maps that can be undone.

:func:`load_checked` does 1-3 for a file once per process and file version (a command that checks a
pair before fitting, fits and then meshes reads each file once).
"""
from __future__ import annotations

import copy
import os
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from efis_nb.surfaces import distances
from efis_nb.surfaces.boxes import EXTENT, TRAIN_BOUND

__all__ = ["MeshError", "MeshReport", "Similarity", "check_mesh", "clean_mesh", "load_checked", "load_mesh",
           "normalise", "normalise_pair", "repair_mesh", "REPAIRS"]

class MeshError(ValueError):
    """A mesh an implicit cannot be made of (open, pinched), or a pair no flow can morph."""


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
    """What :func:`check_mesh` found.

    ``component_genus`` lists the genus of each connected component, largest component (by faces)
    first; ``genus`` is their sum, kept for single-component meshes (compare ``component_genus`` for
    several). ``cleaning`` is what :func:`clean_mesh` did to the file's mesh, when it went through it.
    """

    n_vertices: int
    n_faces: int
    n_components: int
    watertight: bool
    euler: int
    genus: int
    volume: float
    component_genus: list = field(default_factory=list)
    cleaning: dict | None = None

    def summary(self) -> str:
        """One line, e.g. ``"1 component(s), genus [0], 6669 vertices, 13334 faces"``."""
        return (f"{self.n_components} component(s), genus {self.component_genus}, {self.n_vertices} vertices, "
                f"{self.n_faces} faces")


_FORMATS = (".ply", ".obj", ".off", ".stl")

#: The most faces :func:`load_mesh` accepts unless ``EFIS_ALLOW_LARGE=1``
#: (:func:`efis_nb.util.device.allow_large`). Above it the checks and the SDF fit take many minutes and GBs
#: on a laptop (measured: a 4-million-face sphere loads in 6 s, then its check alone takes 45 s and the
#: run was not done after 5 min and 4.5 GB); EFIS learns a smooth implicit whose detail a few hundred
#: thousand faces already carry.
MAX_FACES = 1_000_000

#: Repairs :func:`repair_mesh` offers (none is ever applied by default).
REPAIRS = ("fill_holes", "watertight")


def load_mesh(path, process: bool | None = None, clean: bool = True) -> trimesh.Trimesh:
    """Load a triangle mesh from PLY, OBJ, OFF or STL via trimesh, cleaned by :func:`clean_mesh`.

    Parameters
    ----------
    path : str or path-like
    process : bool, optional
        Let trimesh process the mesh (its own merging, which reorders vertices). Default: True for
        STL (a format without shared vertices), False otherwise, so the file's vertex order is kept
        (registered datasets such as FAUST rely on it for correspondences).
    clean : bool
        Merge vertices by position, drop collapsed faces and unreferenced vertices (default True);
        what was done is in ``mesh.metadata["cleaning"]``.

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
    from efis_nb.util.device import allow_large
    if len(mesh.faces) > MAX_FACES and not allow_large():
        raise ValueError(f"{path!r} has {len(mesh.faces):_} faces; expected at most {MAX_FACES:_} (checking and "
                         "fitting it would take many minutes and GBs). Simplify it first (e.g. MeshLab's Quadric "
                         "Edge Collapse Decimation, or Blender's Decimate modifier), or set EFIS_ALLOW_LARGE=1")
    bad = int((~np.isfinite(np.asarray(mesh.vertices))).any(axis=1).sum())
    if bad:
        raise ValueError(f"{path!r}: {bad} of {len(mesh.vertices)} vertices have NaN/inf coordinates; "
                         "expected finite numbers (fix or remove them in a mesh editor)")
    if clean:
        mesh, _ = clean_mesh(mesh)
    _check_faces_have_area(mesh, repr(path))
    return mesh


def _check_faces_have_area(mesh: trimesh.Trimesh, name: str) -> None:
    """A ValueError for a mesh none of whose faces has an area (collinear or repeated corners): it has no
    surface, whatever else is wrong with it."""
    n = len(mesh.faces)
    diag = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0))) if len(mesh.vertices) else 0.0
    if n == 0 or not (np.asarray(mesh.area_faces) > 1e-12 * max(diag, 1e-300) ** 2).any():
        cleaning = mesh.metadata.get("cleaning") if isinstance(mesh.metadata, dict) else None
        removed = (cleaning or {}).get("removed_faces", 0)
        raise ValueError(f"{name} has no face with a non-zero area ({n + removed} faces, all degenerate: their "
                         "corners repeat or lie on one line), so no surface; expected a closed triangle mesh")


#: :func:`load_checked`'s results in this process: (path, size, mtime, inode, repair) -> (mesh, report, repair).
_CHECKED: OrderedDict = OrderedDict()
_CHECKED_MAX = 8


def load_checked(path, repair: str | None = None, *, name: str | None = None, cache: bool = True):
    """A mesh file loaded (:func:`load_mesh`), repaired when asked (:func:`repair_mesh`) and checked
    (:func:`check_mesh`), once per process and file version: ``(mesh, MeshReport, repair info or None)``.

    The result is kept (the last 8 files) under the file's resolved path, size, modification time (ns)
    and inode, and ``repair``: a file written again is read again; each call returns copies, so a caller
    may change its mesh. A file that fails to load or check raises each time (nothing is kept). Warnings
    of :func:`check_mesh` are given on the first read only. ``name`` (default: the path) is quoted in
    messages; ``cache=False`` reads and checks anew (and keeps nothing). On a file system with coarse
    timestamps, a rewrite of the same size within one timestamp tick is not seen: use ``cache=False``.
    """
    path = os.fspath(path)
    name = path if name is None else name
    key = None
    if cache and os.path.isfile(path):
        st = os.stat(path)
        key = (os.path.realpath(path), st.st_size, st.st_mtime_ns, st.st_ino, repair)
        if key in _CHECKED:
            _CHECKED.move_to_end(key)
            return copy.deepcopy(_CHECKED[key])
    mesh = load_mesh(path)
    info = None
    if repair:
        mesh, info = repair_mesh(mesh, repair)
    out = (mesh, check_mesh(mesh, name=name), info)
    if key is not None:
        _CHECKED[key] = copy.deepcopy(out)
        while len(_CHECKED) > _CHECKED_MAX:
            _CHECKED.popitem(last=False)
    return out


def clean_mesh(mesh: trimesh.Trimesh, digits: int = 9):
    """Merge vertices by position, drop faces that collapse and vertices no face uses; keep the order.

    Vertices closer than about ``10**-digits`` times the bounding-box diagonal are one vertex (seams of
    UVs and normals duplicate vertices at one position). A face that then repeats a vertex has no area
    and goes, so does a second copy of a face. Surviving vertices keep their relative order.

    Returns
    -------
    mesh : trimesh.Trimesh
        A cleaned copy (``process=False``), with ``mesh.metadata["cleaning"]`` the dict below.
    info : dict
        ``merged_vertices`` (duplicates joined), ``removed_faces`` (collapsed or repeated),
        ``unreferenced_vertices`` (dropped), and ``changed`` (any of them non-zero).
    """
    _check_trimesh(mesh, "mesh")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if not np.isfinite(v).all():
        raise ValueError(f"clean_mesh: the mesh has NaN/inf vertex coordinates "
                         f"({int((~np.isfinite(v)).any(axis=1).sum())} of {len(v)} vertices)")
    diag = float(np.linalg.norm(np.ptp(v, axis=0))) or 1.0
    key = np.round(v / (diag * 10.0 ** -digits)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    rep = first[inverse.reshape(-1)]                      # each vertex -> its first copy (by index)
    merged = int(len(v) - len(first))
    f = rep[f]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    _, uniq = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    keep &= np.isin(np.arange(len(f)), uniq)
    removed_faces = int((~keep).sum())
    f = f[keep]
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    unreferenced = int((~used).sum()) - merged             # duplicates are unused by now: not counted twice
    new_index = np.cumsum(used) - 1
    out = trimesh.Trimesh(vertices=v[used], faces=new_index[f], process=False)
    info = {"merged_vertices": merged, "removed_faces": removed_faces, "unreferenced_vertices": unreferenced,
            "changed": bool(merged or removed_faces or unreferenced)}
    out.metadata.update(mesh.metadata)
    out.metadata["cleaning"] = info
    return out, info


def repair_mesh(mesh: trimesh.Trimesh, method: str = "fill_holes", *, resolution: int = 20_000,
                n_samples: int = 20_000, seed: int = 0):
    """Repair a mesh that is not closed (holes) or not one clean body, on request only.

    Parameters
    ----------
    method : str
        ``"fill_holes"``: trimesh's hole filling (``trimesh.repair.fill_holes``, for small, simple
        holes; it leaves other defects alone), then consistent winding and outward normals.
        ``"watertight"``: point-cloud-utils' ``make_mesh_watertight`` (the watertight manifold of Huang
        et al. 2018: an octree of the surface at ``resolution`` leaves, its outer boundary projected back
        onto the mesh); it closes any mesh and merges overlapping bodies, moves the surface by about a
        leaf, and wraps an open sheet into a thin closed shell (whose genus can differ: check it).
    resolution : int
        Octree leaves of ``"watertight"`` (more: closer, slower).
    n_samples, seed : the Chamfer / Hausdorff between repaired and original are measured on samples.

    Returns
    -------
    mesh : trimesh.Trimesh
        The repaired copy (cleaned), ``mesh.metadata["repair"]`` the dict below.
    info : dict
        ``method``, ``watertight`` (after repair), ``split_vertices`` (pinched vertices given one copy per
        fan of faces, so that the result is a 2-manifold), ``faces_before``, ``faces_after``, ``chamfer`` and
        ``hausdorff`` from the repaired surface to the original (:func:`efis_nb.surfaces.distances.chamfer_distance`:
        mean squared nearest distances, both ways summed; Hausdorff: the largest nearest distance), and
        ``bbox_diagonal`` of the original to read them against.
    """

    _check_trimesh(mesh, "mesh")
    if method not in REPAIRS:
        raise ValueError(f"repair: expected one of {REPAIRS}, given {method!r}")
    if method == "fill_holes":
        out = mesh.copy()
        trimesh.repair.fill_holes(out)
        trimesh.repair.fix_winding(out)
        trimesh.repair.fix_normals(out)
    else:
        import point_cloud_utils as pcu

        v, f = pcu.make_mesh_watertight(np.asarray(mesh.vertices, dtype=np.float64),
                                        np.asarray(mesh.faces, dtype=np.int64), resolution=int(resolution))
        out = trimesh.Trimesh(vertices=v, faces=f, process=False)
        trimesh.repair.fix_normals(out)
    out, _ = clean_mesh(out)
    out, split = _split_pinched(out)     # its output can touch itself at a vertex: give each fan its own
    info = {"method": method, "watertight": bool(out.is_watertight), "split_vertices": split,
            "faces_before": int(len(mesh.faces)),
            "faces_after": int(len(out.faces)),
            "chamfer": distances.chamfer_distance(out, mesh, n_samples=n_samples, seed=seed),
            "hausdorff": distances.hausdorff_distance(out, mesh, n_samples=n_samples, seed=seed),
            "bbox_diagonal": float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0)))}
    out.metadata["repair"] = info
    return out, info


def normalise(mesh: trimesh.Trimesh, bound: float = TRAIN_BOUND, margin: float = TRAIN_BOUND - EXTENT):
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


def normalise_pair(a: trimesh.Trimesh, b: trimesh.Trimesh, bound: float = TRAIN_BOUND,
                   margin: float = TRAIN_BOUND - EXTENT,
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
    """Check that a mesh can serve as a surface S for EFIS, and report its topology component by component.

    Raises ``ValueError`` for an empty mesh, NaN coordinates, a mesh that is not watertight (no
    inside/outside, so no SDF) and a pinched (non-manifold) vertex, where the faces around a vertex
    form several fans (two surfaces touching at a point: the genus is then undefined and meshes of the
    mesh's SDF change topology with the grid). Each message says what to do. Warns for several
    connected components, inconsistent winding or inward-facing normals.

    The genus of each component comes from its Euler characteristic chi = V - E + F, genus = (2 - chi) / 2.
    """
    _check_trimesh(mesh, name)
    if not np.isfinite(mesh.vertices).all():
        raise ValueError(f"{name} has NaN/inf vertex coordinates")
    _check_faces_have_area(mesh, name)
    V, F = len(mesh.vertices), len(mesh.faces)
    edges = np.sort(mesh.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    E = len(counts)
    cleaning = mesh.metadata.get("cleaning") if isinstance(mesh.metadata, dict) else None
    if not mesh.is_watertight:
        open_edges = int((counts == 1).sum())
        bad_edges = int((counts > 2).sum())
        n_bodies = len(trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(F), min_len=1))
        merged = ("" if cleaning is not None else " Merge duplicate vertices first (efis_nb.surfaces.mesh_io.clean_mesh; "
                  "load_mesh does it).")
        raise MeshError(f"{name} is not watertight ({open_edges} boundary edges, {bad_edges} edges shared by "
                         f"more than two faces, {n_bodies} bodies): an implicit needs a closed surface.{merged} "
                         f"Repair it on request: efis_nb.surfaces.mesh_io.repair_mesh(mesh, 'fill_holes') for small holes, "
                         f"'watertight' for anything else (run config: sdf: {{repair: watertight}}; "
                         f"data_scripts/prepare.py --repair watertight); both report how far the surface moved")
    pinched = _pinched_vertices(np.asarray(mesh.faces), V)
    if len(pinched):
        raise MeshError(f"{name} has {len(pinched)} pinched (non-manifold) vertex(es), e.g. vertex "
                         f"{int(pinched[0])} at {np.round(mesh.vertices[pinched[0]], 4).tolist()}: the faces around "
                         f"it form several fans, so the surface touches itself there and its genus is undefined "
                         f"(V - E + F = {V - E + F}). Pull the touching parts apart in a mesh editor, or rebuild "
                         f"it with repair_mesh(mesh, 'watertight')")
    labels = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(F), min_len=1)
    comp_genus = []
    for faces in sorted(labels, key=len, reverse=True):
        sub = np.asarray(mesh.faces)[faces]
        e = np.unique(np.sort(np.concatenate([sub[:, [0, 1]], sub[:, [1, 2]], sub[:, [2, 0]]]), axis=1), axis=0)
        chi_c = len(np.unique(sub)) - len(e) + len(sub)
        comp_genus.append(int((2 - chi_c) // 2))
    n_comp = len(comp_genus)
    chi = V - E + F
    if n_comp > 1 and mesh.is_winding_consistent:
        _check_nesting(mesh, sorted(labels, key=len, reverse=True), name)
    if n_comp > 1:
        warnings.warn(f"{name} has {n_comp} connected components (genus {comp_genus}); a flow maps each to "
                      f"itself, so the other shape needs the same components", stacklevel=2)
    if not mesh.is_winding_consistent:
        warnings.warn(f"{name} has inconsistent face winding; normals will be unreliable "
                      f"(trimesh.repair.fix_winding)", stacklevel=2)
    volume = float(mesh.volume)
    if volume < 0:
        warnings.warn(f"{name} has inward-facing normals (signed volume {volume:.4g} < 0); use "
                      f"mesh.invert()", stacklevel=2)
    return MeshReport(V, F, n_comp, True, int(chi), int(sum(comp_genus)), volume, comp_genus,
                      None if cleaning is None else dict(cleaning))


def winding_numbers(mesh: trimesh.Trimesh, points) -> np.ndarray:
    """The generalised winding number of a closed mesh at ``points`` (P, 3): the solid angle its triangles
    subtend, over 4 pi (Van Oosterom and Strackee's formula): 1 inside an outward-oriented surface, 0 outside,
    2 inside two nested outward ones."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)                       # (F, 3, 3)
    out = np.empty(len(points))
    for i, p in enumerate(np.asarray(points, dtype=np.float64)):
        a, b, c = (tri[:, k] - p for k in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb \
            + np.einsum("ij,ij->i", b, c) * la
        out[i] = 2.0 * np.arctan2(num, den).sum() / (4.0 * np.pi)
    return out


#: The components :func:`_check_nesting` probes (the largest ones; the rest are not checked).
_NESTING_PROBES = 32


def _check_nesting(mesh: trimesh.Trimesh, components: list, name: str) -> None:
    """A MeshError when the winding number next to a component is not 1 just inside it and 0 just outside:
    the component lies inside another one with the same orientation (a cavity that faces outward, or two
    overlapping bodies), so the mesh bounds no single solid and its SDF's sign is wrong there. A mesh
    turned inside out as a whole (0 / -1) is left to the inward-normals warning."""
    faces = np.asarray(mesh.faces)
    areas, normals, centres = mesh.area_faces, mesh.face_normals, mesh.triangles_center
    probes = []
    for comp in components[:_NESTING_PROBES]:
        f = comp[int(np.argmax(areas[comp]))]                                 # its largest face
        size = float(np.sqrt(areas[f]))
        probes += [centres[f] - 1e-3 * size * normals[f], centres[f] + 1e-3 * size * normals[f]]
    w = np.rint(winding_numbers(mesh, np.asarray(probes))).astype(int).reshape(-1, 2)
    if (w == [[0, -1]]).all(axis=1).all():
        return
    for k, (w_in, w_out) in enumerate(w):
        if (w_in, w_out) != (1, 0):
            n_vert = len(np.unique(faces[components[k]]))
            raise MeshError(f"{name}: component {k + 1} of {len(components)} ({n_vert} vertices) has winding number "
                            f"{w_in} just inside and {w_out} just outside it (expected 1 and 0): it lies inside "
                            "another component with the same orientation, so the mesh bounds no single solid. A "
                            "cavity must face inward (invert that component's faces); overlapping bodies must be "
                            "merged (repair_mesh(mesh, 'watertight'))")


def _fans(faces: np.ndarray):
    """Label the fans around each vertex: ``(corner_vertex (3F,), corner_fan (3F,), fan_vertex (K,))``.

    Around vertex v each face (v, a, b) links the neighbours a and b; the faces around v form one fan
    iff this link graph on v's neighbours is connected. Nodes are the pairs (v, neighbour); corner k
    of the stacked corners (face k % F, its vertex k // F) gets the label of its fan.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, dtype=np.int64)
    corner = np.concatenate([f, np.roll(f, -1, axis=1), np.roll(f, -2, axis=1)])    # rows (v, a, b)
    pairs = np.concatenate([corner[:, [0, 1]], corner[:, [0, 2]]])
    uniq, inv = np.unique(pairs, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n = len(corner)
    graph = coo_matrix((np.ones(n), (inv[:n], inv[n:])), shape=(len(uniq), len(uniq)))
    _, lab = connected_components(graph, directed=False)
    fan_vertex = np.zeros(lab.max() + 1, dtype=np.int64)
    fan_vertex[lab] = uniq[:, 0]
    return corner[:, 0], lab[inv[:n]], fan_vertex


def _pinched_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Indices of vertices whose incident faces form more than one fan (see :func:`_fans`)."""
    _, _, fan_vertex = _fans(faces)
    counts = np.bincount(fan_vertex, minlength=n_vertices)
    return np.flatnonzero(counts > 1)


def _split_pinched(mesh: trimesh.Trimesh):
    """Give each fan of a pinched vertex its own copy of the vertex (same position): the surface is
    then a 2-manifold, touching itself at a point without sharing it. Returns (mesh, vertices split)."""
    f = np.asarray(mesh.faces, dtype=np.int64)
    cv, cf, fan_vertex = _fans(f)
    counts = np.bincount(fan_vertex, minlength=len(mesh.vertices))
    if not (counts > 1).any():
        return mesh, 0
    order = np.argsort(fan_vertex, kind="stable")
    first = np.ones(len(fan_vertex), dtype=bool)
    first[order[1:]] = fan_vertex[order[1:]] != fan_vertex[order[:-1]]   # the first fan keeps the vertex
    new_index = np.where(first, fan_vertex, 0)
    extra = np.flatnonzero(~first)
    new_index[extra] = len(mesh.vertices) + np.arange(len(extra))
    v = np.vstack([np.asarray(mesh.vertices), np.asarray(mesh.vertices)[fan_vertex[extra]]])
    faces = new_index[cf].reshape(3, -1).T
    return trimesh.Trimesh(vertices=v, faces=faces, process=False), int(len(extra))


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

