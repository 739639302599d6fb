"""As-rigid-as-possible deformation (Sorkine and Alexa 2007), the paper's mesh baseline, via libigl.

The paper compares its editing (Sec. 8, Fig. 19) with ARAP through Open3D, and its sequence
interpolation (Table 4) with ARAP using the same explicit correspondences. We use libigl's Python
bindings (``igl.arap_precomputation`` / ``igl.arap_solve``) instead of Open3D: the same energy (the
"spokes and rims" energy of Sorkine and Alexa is libigl's default for triangle meshes), a 14 MB wheel
against Open3D's ~400 MB, and no GUI/OpenGL stack to install on a headless CPU machine.

ARAP works on a mesh and gives only the deformed vertex positions for one set of constraints: the end
pose of an edit, nothing in between and no implicit. :func:`arap_sequence` makes in-between frames the
usual way (constraints interpolated linearly between keyframes, each frame solved from the previous
one), which is our reading of the paper's Table 4 baseline ("ARAP ... used only explicit
correspondences"); the paper does not say how its ARAP frames were made.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import trimesh

__all__ = ["ArapResult", "arap_deform", "arap_sequence", "edge_strain", "nearest_vertices"]

ENERGIES = ("spokes_and_rims", "spokes", "elements")


@dataclass
class ArapResult:
    """What :func:`arap_deform` returns.

    ``mesh`` is the deformed mesh (same faces as the input), ``seconds`` the wall time of the
    precomputation plus the solve, ``handle_error`` the largest distance of a constrained vertex to its
    target (libigl enforces the constraints exactly, so this is round-off).
    """
    mesh: trimesh.Trimesh
    seconds: float
    handle_error: float


def _igl():
    try:
        import igl
    except ImportError as e:  # pragma: no cover - libigl is a dependency
        raise ImportError("ARAP needs libigl's Python bindings: pip install libigl") from e
    return igl


def _check_inputs(mesh, handle_idx, handle_pos):
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    V = np.asarray(mesh.vertices, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3 or len(mesh.faces) == 0:
        raise ValueError(f"ARAP needs a 3D triangle mesh, got vertices {V.shape} and {len(mesh.faces)} faces")
    idx = np.asarray(handle_idx)
    if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"handle_idx must be a non-empty 1D integer array, got shape {idx.shape}, dtype {idx.dtype}")
    if idx.min() < 0 or idx.max() >= len(V):
        raise ValueError(f"handle_idx must index the mesh's {len(V)} vertices, got range [{idx.min()}, {idx.max()}]")
    if len(np.unique(idx)) != len(idx):
        raise ValueError("handle_idx has repeated vertices: give each constrained vertex once")
    pos = np.asarray(handle_pos, dtype=np.float64)
    if pos.shape != (len(idx), 3):
        raise ValueError(f"handle_pos must be ({len(idx)}, 3) for {len(idx)} handles, got {pos.shape}")
    if not (np.isfinite(pos).all() and np.isfinite(V).all()):
        raise ValueError("ARAP inputs contain NaN or inf")
    return V, np.ascontiguousarray(mesh.faces, dtype=np.int64), idx.astype(np.int32), pos


def _precompute(V, F, idx, energy, max_iter):
    igl = _igl()
    if energy not in ENERGIES:
        raise ValueError(f"energy must be one of {ENERGIES}, got {energy!r}")
    data = igl.ARAPData()
    data.energy = {"spokes_and_rims": igl.ARAP_ENERGY_TYPE_SPOKES_AND_RIMS,
                   "spokes": igl.ARAP_ENERGY_TYPE_SPOKES,
                   "elements": igl.ARAP_ENERGY_TYPE_ELEMENTS}[energy]
    data.max_iter = int(max_iter)
    igl.arap_precomputation(V, F, 3, idx, data)
    return igl, data


def arap_deform(mesh: trimesh.Trimesh, handle_idx, handle_pos, *, max_iter: int = 50,
                energy: str = "spokes_and_rims", initial=None) -> ArapResult:
    """Deform ``mesh`` as rigidly as possible so that vertex ``handle_idx[k]`` lands on ``handle_pos[k]``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The rest mesh (V vertices).
    handle_idx : (K,) int array
        Constrained vertices (see :func:`nearest_vertices` to get them from handle points).
    handle_pos : (K, 3) float array
        Their target positions.
    max_iter : int
        Local-global iterations (libigl's default is 10; 50 converges the bar and tube edits).
    energy : {"spokes_and_rims", "spokes", "elements"}
        The ARAP energy; "spokes_and_rims" is Sorkine and Alexa's for surfaces.
    initial : (V, 3) array, optional
        Starting positions (default: the rest pose with the handles moved), e.g. the previous frame.

    Returns
    -------
    ArapResult
    """
    V, F, idx, pos = _check_inputs(mesh, handle_idx, handle_pos)
    t0 = time.perf_counter()
    igl, data = _precompute(V, F, idx, energy, max_iter)
    U0 = V.copy() if initial is None else np.array(initial, dtype=np.float64)
    if U0.shape != V.shape:
        raise ValueError(f"initial must have the mesh's vertex shape {V.shape}, got {U0.shape}")
    U0[idx] = pos
    U = igl.arap_solve(pos, data, U0)
    seconds = time.perf_counter() - t0
    out = trimesh.Trimesh(U, mesh.faces.copy(), process=False)
    return ArapResult(out, seconds, float(np.abs(U[idx] - pos).max()))


def arap_sequence(mesh: trimesh.Trimesh, handle_idx, key_times, key_positions, times, *,
                  max_iter: int = 50, energy: str = "spokes_and_rims") -> list[trimesh.Trimesh]:
    """ARAP in-betweens from keyframe constraints: the Table 4 baseline as we read it.

    At each time ``t`` in ``times`` the constrained vertices are placed by linear interpolation of
    ``key_positions`` between the surrounding keyframes (clamped outside [key_times[0], key_times[-1]])
    and the rest of the mesh follows by ARAP, each frame starting from the previous solution (one
    precomputation for all frames: the constrained set is fixed).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The rest mesh (V vertices); its vertices need not be any keyframe's.
    handle_idx : (K,) int array
        The supervised vertices.
    key_times : (M,) increasing float array
    key_positions : (M, K, 3) float array
        Positions of the supervised vertices at the keyframes.
    times : (T,) float array
        Where to produce frames.

    Returns
    -------
    list of trimesh.Trimesh, one per time, with the rest mesh's faces (vertex i corresponds to vertex i).
    """
    kt = np.asarray(key_times, dtype=np.float64)
    kp = np.asarray(key_positions, dtype=np.float64)
    if kt.ndim != 1 or len(kt) < 1 or np.any(np.diff(kt) <= 0):
        raise ValueError(f"key_times must be a 1D increasing array, got {kt!r}")
    K = len(np.asarray(handle_idx))
    if kp.shape != (len(kt), K, 3):
        raise ValueError(f"key_positions must be ({len(kt)}, {K}, 3), got {kp.shape}")
    V, F, idx, _ = _check_inputs(mesh, handle_idx, kp[0])
    igl, data = _precompute(V, F, idx, energy, max_iter)
    U = V.copy()
    frames = []
    for t in np.asarray(times, dtype=np.float64):
        j = int(np.clip(np.searchsorted(kt, t) - 1, 0, max(len(kt) - 2, 0)))
        if len(kt) == 1:
            pos = kp[0]
        else:
            a = float(np.clip((t - kt[j]) / (kt[j + 1] - kt[j]), 0.0, 1.0))
            pos = (1 - a) * kp[j] + a * kp[j + 1]
        U[idx] = pos
        U = igl.arap_solve(np.ascontiguousarray(pos), data, U)
        frames.append(trimesh.Trimesh(U.copy(), mesh.faces.copy(), process=False))
    return frames


def nearest_vertices(mesh: trimesh.Trimesh, points) -> np.ndarray:
    """Index of the mesh vertex nearest to each of ``points`` ((K, 3)): handle points -> ARAP constraints.

    Raises if two points share a vertex (the mesh is too coarse for the handles).
    """
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must be (K, 3), got {P.shape}")
    _, idx = cKDTree(np.asarray(mesh.vertices)).query(P)
    idx = np.asarray(idx, dtype=np.int64)
    if len(np.unique(idx)) != len(idx):
        raise ValueError(f"{len(idx) - len(np.unique(idx))} handle points share a nearest vertex: "
                         "use a finer mesh or fewer handles")
    return idx


def edge_strain(rest: trimesh.Trimesh, deformed) -> np.ndarray:
    """Relative length change |l' / l - 1| of every edge of ``rest`` under a deformation, (E,) float64.

    ``deformed``: a mesh with the same faces (vertex i corresponds to vertex i: an ARAP result, or the
    mesh advected by a flow) or its (V, 3) vertex positions. A discrete stretching measure that both
    ARAP and EFIS results can be compared on: 0 for a rigid motion, |s - 1| for a scaling by s.
    """
    V = np.asarray(rest.vertices, dtype=np.float64)
    U = np.asarray(deformed.vertices if isinstance(deformed, trimesh.Trimesh) else deformed, dtype=np.float64)
    if U.shape != V.shape:
        raise ValueError(f"the deformed vertices must have the rest mesh's shape {V.shape}, got {U.shape}")
    e = rest.edges_unique
    length = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    return np.abs(np.linalg.norm(U[e[:, 0]] - U[e[:, 1]], axis=1) / length - 1.0)
