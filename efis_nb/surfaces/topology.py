"""Topology of meshes and of zero sets of fields: components, genus, and checks over time (Sec. 10).

* :func:`surface_topology`: one mesh, component by component (components, the genus of each, boundary
  edges and loops);
* :func:`field_topology`: the zero set of a field, meshed on a grid (optionally refined in a narrow band),
  with every extra small piece resampled finer and listed as joined when it is a part thinner than a cell;
* :func:`topology_over_time`, :func:`assert_topology_constant`: mesh sequences (a flow cannot change
  topology; the blend of Sec. 5.2 can).
"""
from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import torch
import trimesh

from efis_nb.surfaces.distances import _check_mesh

__all__ = ['assert_topology_constant', 'field_topology', 'surface_topology', 'topology_over_time']


def surface_topology(mesh: trimesh.Trimesh) -> dict:
    """The topology of a triangle mesh, component by component (not a sum).

    Duplicate vertices are merged first (marching cubes may leave them). For each connected component
    with chi = V - E + F and b boundary loops, genus = (2 - chi - b) / 2 (a closed sphere 0, a torus 1;
    a disc, cut from a sphere: 0 with one loop).

    Returns
    -------
    dict with ``components`` (int), ``genus`` (list, one per component, largest component by faces
    first), ``faces`` (list, faces per component), ``boundary_edges`` (int; 0 for a closed surface),
    ``boundary_loops`` (list per component), ``nonmanifold_edges`` (edges of more than two faces) and
    ``closed`` (no boundary and no non-manifold edge). An empty mesh has 0 components.
    """
    _check_mesh(mesh, 0)
    out = {"components": 0, "genus": [], "faces": [], "boundary_edges": 0, "boundary_loops": [],
           "nonmanifold_edges": 0, "closed": True}
    if len(mesh.faces) == 0:
        return out
    m = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=True)      # merge duplicates
    # trimesh's split would fill small holes (repair=True by default): split without repair
    comps = sorted(m.split(only_watertight=False, repair=False), key=lambda c: len(c.faces), reverse=True)
    for c in comps:
        edges = np.sort(c.edges, axis=1)
        uniq, counts = np.unique(edges, axis=0, return_counts=True)
        open_edges = uniq[counts == 1]
        loops = 0
        if len(open_edges):
            g = trimesh.graph.connected_components(open_edges, min_len=1)
            loops = len(g)
        chi = len(c.vertices) - len(counts) + len(c.faces)
        out["genus"].append(int((2 - chi - loops) // 2))
        out["faces"].append(int(len(c.faces)))
        out["boundary_loops"].append(int(loops))
        out["boundary_edges"] += int(len(open_edges))
        out["nonmanifold_edges"] += int((counts > 2).sum())
    out["components"] = len(comps)
    out["closed"] = out["boundary_edges"] == 0 and out["nonmanifold_edges"] == 0
    return out


def field_topology(field, grid=None, *, res: int = 64, bound: float = 1.2, refine: int = 0, band: float = 3.0,
                   verify: int = 8, max_piece_faces: int = 200, level: float = 0.0,
                   max_separate: int | None = None) -> dict:
    """The topology of the zero set of a 3D field, with sampling artifacts told from real pieces.

    Marching cubes sees a part of the surface thinner than a grid cell (a thin sheet, or a narrow gap
    between two parts) only at the nodes that happen to fall inside it: a lone node inside a thin part,
    or a lone outside node in a narrow gap, becomes an extra closed piece of 8 faces that the field
    does not have. Two measures against it, both reported:

    1. ``refine`` halvings of the grid spacing in a narrow band around the zero level
       (:func:`efis_nb.surfaces.meshing.refine_grid`): the mesh is that of res (res - 1) 2^refine + 1 at the cost
       of the band (refine 2: res 64 -> 253);
    2. every extra closed mesh component (not the largest) of at most ``max_piece_faces`` faces is
       checked: the grid nodes it encloses (inside nodes when its volume is positive, outside nodes when
       it bounds a bubble of outside) are sampled again ``verify`` times finer in a window of 2 cells
       (then 4) around it, and the piece is *joined* when there they connect, through samples of the same sign
       (6-connected), to nodes of the largest 6-connected set of that sign on the grid: it is then a
       feature thinner than a cell of the main body or of the outside, not a piece of the zero set.
       A piece that stays separate, or is larger, stays a component: nothing is dropped unchecked.

    Parameters
    ----------
    field : callable x (N, 3) -> (N,)
    grid : optional (res, res, res) values of ``field`` on :func:`efis_nb.surfaces.meshing.evaluate_grid`'s nodes
        (evaluated when None)
    res, bound : the grid (when ``grid`` is None) and its box [-bound, bound]^3
    refine, band : narrow-band halvings and band width in cells (``meshing.refine_grid``)
    verify : how many times finer the pieces are sampled (0: no check)
    max_piece_faces, level : the largest piece checked; the iso-value
    max_separate : stop checking pieces once this many stayed separate (the frame's topology is wrong
        whatever the others do); the pieces left are kept as components, unchecked (``pieces_unchecked``).
        None: check them all. Each separate piece costs the finest, widest window (seconds at res 96).

    Returns
    -------
    dict: the :func:`surface_topology` of the mesh (``components``, ``genus``, ``faces``...), ``res`` (the
    resolution meshed), ``band`` (the stats of ``refine_grid``, when refining), ``pieces_checked``,
    ``pieces_joined`` (list of ``{"faces": int, "inside": bool, "at": [x, y, z]}``) and
    ``components_checked`` = ``components`` - joined pieces, with ``genus_checked`` the genus of those.
    """
    from scipy import ndimage

    from efis_nb.surfaces import meshing
    if grid is None:
        grid = meshing.evaluate_grid(field, res, bound, progress=False)
    grid = np.asarray(grid)
    extra = {}
    if refine:
        grid, extra["band"] = meshing.refine_grid(field, grid, bound, refine, band=band, level=level,
                                                  progress=False)
    R = grid.shape[0]
    h = 2.0 * bound / (R - 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")      # an empty or cut frame is reported by its topology
        mesh = meshing.extract_mesh(grid, bound=bound, level=level, allow_empty=True)
    out = {**surface_topology(mesh), "res": int(R), **extra}
    joined, checked, unchecked, keep = [], 0, 0, list(range(out["components"]))
    if verify and out["components"] > 1:
        m = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=True)
        comps = sorted(m.split(only_watertight=False, repair=False), key=lambda c: len(c.faces), reverse=True)
        labels, separate = {}, 0
        for k, c in enumerate(comps[1:], start=1):
            if len(c.faces) > max_piece_faces or not c.is_watertight:
                continue
            if max_separate is not None and separate >= max_separate:
                unchecked += 1
                continue
            checked += 1
            inside = bool(c.volume > 0)              # outward normals: a positive volume encloses inside nodes
            seeds = _enclosed_nodes(grid, c.vertices, bound, h, level, inside)
            if not len(seeds):
                continue
            if inside not in labels:
                labels[inside] = ndimage.label(grid < level if inside else grid >= level)[0]
            lab = labels[inside]
            main = int(np.argmax(np.bincount(lab.reshape(-1))[1:])) + 1
            if _piece_joins(field, lab, main, seeds, bound, h, int(verify), level, inside):
                joined.append({"faces": int(len(c.faces)), "inside": inside,
                               "at": [round(float(x), 4) for x in np.asarray(c.vertices).mean(0)]})
                keep.remove(k)
            else:
                separate += 1
    out.update(pieces_checked=checked, pieces_joined=joined, components_checked=len(keep),
               genus_checked=[out["genus"][k] for k in keep])
    if max_separate is not None:
        out["pieces_unchecked"] = unchecked
    return out


def _enclosed_nodes(grid, vertices, bound, h, level, inside) -> np.ndarray:
    """The grid nodes of the given sign at the ends of the grid edges that a piece's vertices lie on."""
    R = grid.shape[0]
    u = (np.asarray(vertices) + bound) / h                           # node units
    lo = np.clip(np.floor(u + 1e-9).astype(np.int64), 0, R - 1)
    ends = [lo]
    for a in range(3):                                               # the edge's other end along its axis
        e = lo.copy()
        e[:, a] = np.minimum(e[:, a] + 1, R - 1)
        ends.append(e)
    nodes = np.unique(np.concatenate(ends), axis=0)
    v = grid[tuple(nodes.T)]
    return nodes[(v < level) if inside else (v >= level)]


def _piece_joins(field, labels, main, seeds, bound, h, verify, level, inside) -> bool:
    """Whether ``seeds`` connect to ``main``-set nodes through same-sign samples ``verify`` times finer, in
    a window of 2, then 4 cells around them. With ``verify`` a multiple of 4 above it, the samplings 4 times
    finer (whose nodes are among those ``verify`` times finer) are tried first: most pieces join there, at
    an eighth of the cost."""
    if (labels[tuple(seeds.T)] == main).any():
        return True                                                  # already connected on the grid itself
    tries = [(verify, 2), (verify, 4)]
    if verify > 4 and verify % 4 == 0:   # 4x in 2 cells, 4x in 4 cells, then ``verify``x in 2 and 4 cells
        tries = [(4, 2), (4, 4), *tries]
    return any(_joins_in_window(field, labels, main, seeds, bound, h, v, level, inside, cells) for v, cells in tries)


def _joins_in_window(field, labels, main, seeds, bound, h, verify, level, inside, cells) -> bool:
    from scipy import ndimage

    from efis_nb.surfaces.meshing import _resolve_device_dtype
    R = labels.shape[0]
    lo, hi = seeds.min(0) - cells, seeds.max(0) + cells              # a window of ``cells`` around the piece
    axes = [np.arange(a * verify, b * verify + 1) / verify for a, b in zip(lo, hi)]   # in node units
    idx = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    device, dtype = _resolve_device_dtype(field, None, None)          # as the grid was evaluated
    x = torch.as_tensor((-bound + idx * h).reshape(-1, 3), dtype=dtype, device=device)
    with torch.no_grad():
        v = field(x).reshape(-1).double().cpu().numpy().reshape(idx.shape[:3])
    fine = ndimage.label(v < level if inside else v >= level)[0]
    node = np.rint(idx).astype(np.int64)
    at_node = np.all(np.abs(idx - node) < 1e-9, axis=-1) & np.all((node >= 0) & (node < R), axis=-1)
    lab_at = np.zeros(idx.shape[:3], dtype=labels.dtype)
    lab_at[at_node] = labels[tuple(node[at_node].T)]
    seed_at = np.zeros(idx.shape[:3], dtype=bool)
    s = (seeds - lo) * verify
    seed_at[tuple(s.T)] = True
    piece = set(np.unique(fine[seed_at])) - {0}
    return bool(piece & (set(np.unique(fine[lab_at == main])) - {0}))


def topology_over_time(meshes: Sequence[trimesh.Trimesh]) -> list[tuple[int, int]]:
    """(components, genus) of each mesh of a sequence.

    Genus from the Euler characteristic, component by component: a closed orientable surface with
    chi = V - E + F has genus (2 - chi) / 2; the genus reported is the sum over components (a sphere
    and a torus: (2, 1)). Duplicate vertices are merged first, as marching cubes may leave them.

    Raises ValueError (naming the index) for a mesh with boundary edges, for which this formula
    does not give the genus.
    """
    out = []
    for k, m in enumerate(meshes):
        _check_mesh(m, k)
        if len(m.faces) == 0:
            out.append((0, 0))
            continue
        m = trimesh.Trimesh(vertices=m.vertices, faces=m.faces, process=True)     # merge duplicates
        comps = m.split(only_watertight=False, repair=False)   # trimesh's default would fill holes
        genus = 0
        for c in comps:
            edges = np.sort(c.edges, axis=1)
            _, counts = np.unique(edges, axis=0, return_counts=True)
            if (counts != 2).any():
                raise ValueError(f"mesh {k} is not a closed manifold surface ({int((counts == 1).sum())} "
                                 f"boundary and {int((counts > 2).sum())} non-manifold edges): its genus is "
                                 "undefined (is the surface cut by the meshing box? enlarge bound)")
            chi = len(c.vertices) - len(counts) + len(c.faces)
            genus += (2 - chi) // 2
        out.append((len(comps), int(genus)))
    return out


def assert_topology_constant(meshes: Sequence[trimesh.Trimesh], times: Sequence[float] | None = None) -> None:
    """Raise AssertionError when (components, genus) changes along a sequence, naming where.

    Parameters
    ----------
    meshes : sequence of trimesh.Trimesh
    times : optional times of the meshes, quoted in the message
    """
    topo = topology_over_time(meshes)
    for k in range(1, len(topo)):
        if topo[k] != topo[k - 1]:
            when = "" if times is None else f" (t = {float(times[k - 1]):g} -> {float(times[k]):g})"
            raise AssertionError(
                f"topology changes between mesh {k - 1} and mesh {k}{when}: (components, genus) "
                f"{topo[k - 1]} -> {topo[k]}; full sequence: {topo}")
