"""Evaluation of flows and morphs (Sec. 9): flow errors, landmark and correspondence errors, sequences.

* :func:`inversion_error` E_inv (Eq. 20) and :func:`group_error` E_group (Eq. 21), by Monte Carlo, for
  any model ``model(x, t0, t)`` (EFIS or a baseline);
* :func:`landmark_error`, the mean squared landmark error (Table 3), :func:`correspondence_error`;
* :func:`sequence_distances` (Table 4) and :func:`volume_over_time` for mesh sequences.

Distances between surfaces are in :mod:`efis_nb.surfaces.distances`, topology in
:mod:`efis_nb.surfaces.topology`, curvature in :mod:`efis_nb.surfaces.curvature`.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
import trimesh

from efis_nb.surfaces.distances import _check_mesh, _nearest, _points

__all__ = ['group_error', 'inversion_error', 'correspondence_error', 'sequence_distances', 'landmark_error',
           'motion_profile', 'volume_over_time']


# ---------------------------------------------------------------------------------------- flow errors
def inversion_error(model, n: int = 5000, dim: int | None = None, bound: float = 1.0, seed: int = 0, *,
                    t0: float = 0.0, inverse: Callable | None = None, reduce: bool = True,
                    dtype=None, device=None):
    """E_inv, Eq. (20): E_{t, x} |phi^{-1}(phi(x, t), t) - x|^2, x ~ U[-bound, bound]^d, t ~ U[0, 1].

    For a flow, phi^{-1}(., t) = phi(., -t) from time t0 + t, so the default inverse is
    ``model(y, t0 + t, -t)``; that the two compose to the identity is then a property of the model.

    Parameters
    ----------
    model : callable ``model(x, t0, t)`` -> (N, d), x (N, d), t0 a float, t (N,) per-point times
    n : int, Monte Carlo samples (Table 2: 5000)
    dim : int, the dimension d (default ``model.dim``)
    bound : float
    seed : int, for the samples
    t0 : float, start time of phi
    inverse : callable ``inverse(y, t0, t)`` -> x with ``model(x, t0, t) = y``, optional
        For models that are not flows (e.g. Neural Flows, iResNet): their own inverse.
    reduce : bool, True: the mean (a float); False: the (n,) per-sample squared errors (for a std)
    dtype, device : of the samples (default: those of the model's parameters, else float32 / CPU)

    Returns
    -------
    float, or (n,) tensor
    """
    dim, dtype, device = _model_spec(model, dim, dtype, device)
    gen = torch.Generator().manual_seed(int(seed))
    x = _uniform(n, dim, bound, gen).to(device=device, dtype=dtype)
    t = torch.rand(n, generator=gen, dtype=torch.float64).to(device=device, dtype=dtype)
    inv = inverse if inverse is not None else (lambda y, s0, s: model(y, s0 + s, -s))
    with torch.no_grad():
        y = model(x, t0, t)
        back = inv(y, t0, t)
        err = (back - x).pow(2).sum(-1)
    return float(err.mean()) if reduce else err


def group_error(model, n: int = 5000, dim: int | None = None, bound: float = 1.0, seed: int = 0, *,
                t0: float = 0.0, reduce: bool = True, dtype=None, device=None):
    """E_group, Eq. (21): E |phi(phi(x, t), s) - phi(x, t + s)|^2 over s, t >= 0 with t + s <= 1.

    (t, s) is uniform on that triangle, x uniform in [-bound, bound]^d; phi(x, t) starts at time t0,
    so the outer step starts at t0 + t: ``model(model(x, t0, t), t0 + t, s)``.

    Parameters and returns as :func:`inversion_error`.
    """
    dim, dtype, device = _model_spec(model, dim, dtype, device)
    gen = torch.Generator().manual_seed(int(seed))
    x = _uniform(n, dim, bound, gen).to(device=device, dtype=dtype)
    u = torch.rand(n, 2, generator=gen, dtype=torch.float64)
    flip = u.sum(1) > 1                      # fold the unit square onto the triangle t + s <= 1
    u[flip] = 1.0 - u[flip]
    t, s = (u[:, 0].to(device=device, dtype=dtype), u[:, 1].to(device=device, dtype=dtype))
    with torch.no_grad():
        two_steps = model(model(x, t0, t), t0 + t, s)
        one_step = model(x, t0, t + s)
        err = (two_steps - one_step).pow(2).sum(-1)
    return float(err.mean()) if reduce else err


def landmark_error(pred, target, *, reduce: bool = True):
    """Mean squared landmark error (Table 3): mean_k |pred_k - target_k|^2.

    Parameters
    ----------
    pred : (K, d) advected landmarks, e.g. ``flow(x0_lm, 0., 1.)``
    target : (K, d) their known correspondences (held out of training, Sec. 9)
    reduce : bool, True: the mean (float); False: the (K,) squared errors (Table 3 also gives the std)

    Returns
    -------
    float, or (K,) ndarray
    """
    p, q = _points(pred, "pred"), _points(target, "target")
    if p.shape != q.shape:
        raise ValueError(f"pred and target must have the same shape, got {p.shape} and {q.shape}")
    err = ((p - q) ** 2).sum(-1)
    return float(err.mean()) if reduce else err


def correspondence_error(pred, target) -> dict:
    """Squared correspondence error over many points (Table 3): mean and deviation of |pred_k - target_k|^2.

    The paper's Table 3 reports the "average mean square error and deviation between target landmarks and
    advected landmarks" on the correspondences not used in training; we read it as the mean and the
    standard deviation over the points of the squared distance (:func:`landmark_error` per point).

    Parameters
    ----------
    pred, target : (K, d) arrays or tensors (e.g. the held-out vertices of S0 advected to t = 1, and the
        same vertices of S1)

    Returns
    -------
    dict with ``mean``, ``std``, ``max`` (of the squared errors), ``rms`` (sqrt of the mean, a length)
    and ``n`` (K)
    """
    err = landmark_error(pred, target, reduce=False)
    if not len(err):
        raise ValueError("correspondence_error: no points given")
    return {"mean": float(err.mean()), "std": float(err.std()), "max": float(err.max()),
            "rms": float(np.sqrt(err.mean())), "n": int(len(err))}


def sequence_distances(pred_meshes: Sequence, gt_meshes: Sequence, *, n_samples: int = 10000,
                       seed: int = 0) -> dict:
    """Chamfer and Hausdorff distances frame by frame (Table 4): "average deviation to the ground truth".

    Parameters
    ----------
    pred_meshes, gt_meshes : sequences of equal length of trimesh.Trimesh (or (N, d) point arrays)
    n_samples : surface samples per mesh (:func:`chamfer_distance`)

    Returns
    -------
    dict with ``chamfer`` and ``hausdorff`` ((T,) arrays), their means over the frames ``chamfer_mean``,
    ``hausdorff_mean``, and the paper's units ``chamfer_x1e3`` = 1e3 * chamfer_mean and
    ``hausdorff_x1e2`` = 1e2 * hausdorff_mean.
    """
    if len(pred_meshes) != len(gt_meshes) or not len(pred_meshes):
        raise ValueError(f"sequence_distances: expected two non-empty sequences of the same length, got "
                         f"{len(pred_meshes)} and {len(gt_meshes)}")
    ch, hd = np.empty(len(pred_meshes)), np.empty(len(pred_meshes))
    for i, (a, b) in enumerate(zip(pred_meshes, gt_meshes)):
        # one nearest-point query per frame for both: the same samples chamfer_distance and
        # hausdorff_distance draw with this seed, so the same values at half the cost
        d_ab, d_ba = _nearest(a, b, n_samples, seed + i)
        ch[i] = np.mean(d_ab ** 2) + np.mean(d_ba ** 2)
        hd[i] = max(d_ab.max(), d_ba.max())
    return {"chamfer": ch, "hausdorff": hd, "chamfer_mean": float(ch.mean()), "hausdorff_mean": float(hd.mean()),
            "chamfer_x1e3": float(1e3 * ch.mean()), "hausdorff_x1e2": float(1e2 * hd.mean())}


# ---------------------------------------------------------------------------------------- sequences
def volume_over_time(meshes: Sequence[trimesh.Trimesh]) -> np.ndarray:
    """Enclosed volume of each mesh of a sequence, (T,) (Eq. 16 drives it to stay constant).

    Raises ValueError for a mesh that is not watertight (its volume is undefined), naming its index.
    """
    out = []
    for k, m in enumerate(meshes):
        _check_mesh(m, k)
        if not m.is_watertight:
            raise ValueError(f"mesh {k} is not watertight, its volume is undefined (is the surface cut by "
                             "the meshing box? enlarge bound)")
        out.append(float(m.volume))
    return np.asarray(out)


# ---------------------------------------------------------------------------------------- helpers
def _model_spec(model, dim, dtype, device):
    params = [p for p in model.parameters() if p.is_floating_point()] if isinstance(model, torch.nn.Module) else []
    if dim is None:
        dim = getattr(model, "dim", None)
        if dim is None:
            raise ValueError("dim is needed for a model without a .dim attribute")
    dtype = dtype if dtype is not None else (params[0].dtype if params else torch.float32)
    device = device if device is not None else (params[0].device if params else torch.device("cpu"))
    return int(dim), dtype, device


def _uniform(n: int, dim: int, bound: float, gen: torch.Generator) -> torch.Tensor:
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    return (2.0 * torch.rand(int(n), dim, generator=gen, dtype=torch.float64) - 1.0) * float(bound)


def motion_profile(traj) -> np.ndarray:
    """How the motion is spread over time: the share of the final displacement reached at each time.

    m(t_k) = mean_n |x_n(t_k) - x_n(t_0)| / mean_n |x_n(t_{T-1}) - x_n(t_0)|, so m = 0 at the first time
    and 1 at the last. Motion at constant speed along straight lines gives m(t) = t (on times from 0 to
    1); m(0.5) < 0.5 means the points stay back and move late (the bias of Neural Flows towards t = 1,
    Sec. 6.1 and App. E), m(0.5) > 0.5 that they move early.

    Parameters
    ----------
    traj : (T, N, d) array-like, positions at increasing times (e.g. :func:`efis_nb.morphing.fields.trajectories`;
        d = 2 or 3: the measure is the same for 3D morphs)

    Returns
    -------
    (T,) ndarray
    """
    if isinstance(traj, torch.Tensor):
        traj = traj.detach().cpu().numpy()
    P = np.asarray(traj, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] not in (2, 3) or P.shape[0] == 0 or P.shape[1] == 0:
        raise ValueError(f"trajectories must be a (T, N, 2) or (T, N, 3) array, got shape {P.shape}")
    if not np.isfinite(P).all():
        raise ValueError("trajectories contain NaN or infinite values")
    d = np.linalg.norm(P - P[:1], axis=-1).mean(axis=1)               # (T,)
    if not d[-1] > 0:
        raise ValueError("the points do not move between the first and the last time: no profile to compute")
    return d / d[-1]
