"""Thin-shell editing energies (Sec. 8, App. C, adapted from NFGP, Yang et al. 2021, Sec. 5.3).

Only the source surface S = {g = 0} is given. A flow phi deforms it; the edited surface at time t is
S~_t = {g~_t = 0} with

    D_t(x) = phi((x, t), -t)                 the map from the edited volume back to the source volume
    g~_t(x) = g(D_t(x))                      the implicit of the edited surface (App. C; t = 1 in the paper)
    n(x) = grad g~(x) / |grad g~(x)|,  P(x) = I_d - n n^T     projection onto the tangent plane of S~

and the energies, per point x on S~ (Frobenius norms of (d, d) matrices):

    bending     (Eq. A7)   || P (H_g~(x) - J_D(x)^T H_g(D(x)) J_D(x)) P ||_F^2
    stretching  (Eq. A8)   || P (I_d - J_D(x)^T J_D(x)) P ||_F^2

Conventions and choices (each one against the equations)
--------------------------------------------------------
* J_D is the ordinary Jacobian, [J_D]_ij = d D_i / d x_j, shape (N, d, d). App. C writes
  [J_D]_ij = d_i D_j, the transpose; with that reading J_D^T H_g J_D would not be the chain-rule term of
  H_{g o D} = J_D^T H_g(D) J_D + sum_k d_k g(D) H_{D_k}, which is what Eq. (A7) compares with. The
  authors' code (src/nfgp_utils.py, ``jacobian_nfgp``) uses the ordinary Jacobian, and so do we. The
  chain rule also shows that bending is || P (sum_k d_k g(D) H_{D_k}) P ||_F^2: it vanishes for every
  affine D, stretching for every rigid D (the tests check both).
* The integrals of App. C are over S~; as Eq. (A9) says, they are computed over y in S through the
  change of variables x = D^{-1}(y) = phi((y, 0), t) (``points="advected"``, the default), with
  the weight

      w(x) = |det(J_D(x) P(x) + n_g(D(x)) n(x)^T)|^(-2)                          Eq. (A9)

  as the paper states it (``weighting="paper"``: the energy is w * L). The matrix in the determinant
  maps the tangent plane of S~ at x onto that of S at D(x) and n(x) to n_g(D(x)); its |det| is the
  area ratio dA_S / dA_S~, so the exact change of variables of a surface integral has the power -1,
  not -2: that is ``weighting="area"``, a named deviation for who wants the integral of App. C exactly.
  The authors' code (src/losses/loss_edition.py) evaluates at the rest-surface samples y themselves at
  a random time t (x = y, not D^{-1}(y): ``points="rest"``) and puts w inside the square,
  ((w * M))^2 = w^2 L (``weighting="authors"``). We follow the paper by default; both of theirs are
  options. ``weighting="none"`` leaves w out.

  Measured on trained edits (:func:`efis_nb.edit.task.edit`, bar, 90 degrees, ci preset, one seed; evaluated
  on 4000 fresh samples of S at t = 1 with the exact area weight, ``weighting="area"``, whatever the
  training used; max handle error of both directions):

  ====================================  ======================  ======================
  training variant                      twist: stretch / error  bend: stretch / error
  ====================================  ======================  ======================
  paper: w L at D^{-1}(y) (default)     0.0820 / 1.7e-3         0.0957 / 1.8e-3
  authors: w^2 L at the rest samples    0.0819 / 1.7e-3         0.1001 / 2.4e-3
  w^2 L at D^{-1}(y)                    0.0863 / 2.1e-3         0.0954 / 3.0e-3
  w L at the rest samples               0.0818 / 2.3e-3         0.0983 / 2.5e-3
  handles only (no energies)            0.1198 / 2.4e-3         0.1898 / 1.7e-3
  ====================================  ======================  ======================

  The four placements are within 5 % of each other in stretching (the energies halve it against the
  handles-only flow either way); the authors' pair is not better on the twist and 5 % worse in
  stretching, 30 % worse in handle error on the bend, so the paper's stays the default.
* Normals are normalised without an epsilon (the authors add 1e-6 to |grad|): |grad g~| vanishes only
  where the implicit is degenerate, never on a valid surface.
* Derivatives: J_D comes from the flow's own forward-mode Jacobians, J_D(x) = J_psi_0(z) J_psi_t^{-1}(x)
  with z = psi_t^{-1}(x) (``EFISFlow.psi_inv_derivatives``, ``psi_derivatives``), so that
  grad g~ = J_D^T grad g(D(x)) needs no reverse pass through the flow; H_g~ is then d reverse passes
  through that gradient (reverse over forward), for all points at once (points are independent), and
  grad g, H_g are d + 1 reverse passes through g alone (:func:`_grad_hessian`). Forward over forward
  (``torch.func.jvp`` of the forward-mode J_D along each e_i, then H_g~ by the chain rule) was the first
  version: it was 1.6x SLOWER than plain double autograd (192 vs 125 ms, laptop preset, 1000 points,
  float32, this 2-core CPU under load), against 82 ms for this one: torch.func's per-op overhead on the
  tangent-carrying couplings outweighs what forward mode saves. Everything stays differentiable w.r.t.
  the flow's parameters (training back-propagates through it); the tests compare every quantity with
  plain autograd per point in float64. benchmarks/bench_editing.py times it against double autograd.

The flow argument needs only the part of the EFISFlow API used here: ``flow(x, t0, t)``,
``flow.psi_inv_derivatives(y, t)``, ``flow.psi_derivatives(x, t, with_dt=False)`` and ``flow.dim``.
g is any callable (N, d) -> (N,) that autograd can differentiate twice (every efis_nb.surfaces.implicit function).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from efis_nb.surfaces.derivatives import _grad_hessian, _jacobian_rows

__all__ = ['REDUCTIONS', 'EditGeometry', 'WEIGHTINGS', 'bending', 'change_of_variables_weight', 'edit_geometry',
           'editing_energies', 'reduction_scale', 'stretching']


#: How the change-of-variables weight w of Eq. (A9) enters the per-point energy L (see module docstring).
WEIGHTINGS = ("paper", "area", "authors", "none")
POINTS = ("advected", "rest")

#: How the per-point energies are reduced (editing and the morphing regulariser alike): ``"entries"``, the
#: authors' mean over the N x d x d entries of the matrices (``((w M)**2).mean()`` in their
#: src/losses/loss_edition.py), i.e. the per-point squared Frobenius norm divided by d^2, with which the
#: paper's weights 0.1 and 10 were tuned; ``"frobenius"``, the plain ||.||_F^2 of App. C as written
#: (d^2 = 9 times stronger in 3D at the same weights).
REDUCTIONS = ("entries", "frobenius")


def reduction_scale(dim: int, reduction: str) -> float:
    """The factor that turns a mean of per-point ||.||_F^2 into the given reduction (:data:`REDUCTIONS`)."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, given {reduction!r}")
    return 1.0 / dim ** 2 if reduction == "entries" else 1.0


@dataclass
class EditGeometry:
    """Every quantity of App. C at N points x of the edited surface, dimension d.

    Attributes
    ----------
    x : (N, d)          points where the energies are evaluated (x = D^{-1}(y) = phi((y, 0), t) by default)
    t : float | (N, 1)  the time of the edit (D = D_t), one for all points or one per point
    D : (N, d)          D(x) = phi((x, t), -t)
    J_D : (N, d, d)     [J_D]_ij = d D_i / d x_j
    grad_g : (N, d)     grad g at D(x)
    H_g : (N, d, d)     Hessian of g at D(x)
    grad_gt : (N, d)    grad g~(x) = J_D^T grad g(D(x))
    H_gt : (N, d, d)    Hessian of g~ = g o D at x
    n : (N, d)          n(x) = grad g~ / |grad g~|  (normal of the edited surface)
    n_g : (N, d)        n_g(D(x)) = grad g / |grad g| at D(x)  (normal of the source surface)
    P : (N, d, d)       I_d - n n^T
    """

    x: torch.Tensor
    t: float | torch.Tensor
    D: torch.Tensor
    J_D: torch.Tensor
    grad_g: torch.Tensor
    H_g: torch.Tensor
    grad_gt: torch.Tensor
    H_gt: torch.Tensor
    n: torch.Tensor
    n_g: torch.Tensor
    P: torch.Tensor


def _check(flow, g, y, t):
    dim = getattr(flow, "dim", None)
    if not isinstance(dim, int) or not callable(flow):
        raise TypeError(f"flow must be an EFISFlow (or a callable with the same API and an int .dim), "
                        f"given {type(flow).__name__}")
    if not callable(g):
        raise TypeError(f"g must be an implicit function (N, {dim}) -> (N,), given {type(g).__name__}")
    if not isinstance(y, torch.Tensor) or y.dim() != 2 or y.shape[1] != dim:
        got = tuple(y.shape) if isinstance(y, torch.Tensor) else type(y).__name__
        raise ValueError(f"y must be a tensor of points of shape (N, {dim}) for this {dim}D flow, given {got}")
    if not y.is_floating_point():
        raise TypeError(f"y must be a floating-point tensor, given dtype {y.dtype}")
    if isinstance(t, torch.Tensor) and t.numel() != 1:
        n = y.shape[0]
        if t.shape not in ((n,), (n, 1)):
            raise ValueError(f"t must be one time (a float) or one time per point, shape ({n},) or ({n}, 1), "
                             f"given a tensor of shape {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise ValueError("t contains NaN or infinite values")
        return t.reshape(n, 1).to(y)
    if isinstance(t, torch.Tensor):
        t = t.item()
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not torch.isfinite(torch.tensor(float(t))):
        raise ValueError(f"t must be a finite float (the edit time; 1.0 in App. C), given {t!r}")
    return float(t)


def edit_geometry(flow, g, y: torch.Tensor, t: float = 1.0, points: str = "advected") -> EditGeometry:
    """D, J_D, the gradients and Hessians of g and g~, n and P of App. C at the points of the edit.

    Parameters
    ----------
    flow : EFISFlow     the editing flow phi
    g : callable        implicit of the source surface S, (N, d) -> (N,)
    y : (N, d)          samples on S
    t : float | (N,)    edit time (App. C: t = 1; intermediate times for a smooth transition, Fig. 21),
                        one for all points or one per point (the authors draw t ~ U(0, 1) per point)
    points : str        ``"advected"`` (default, Eq. A9): x = D^{-1}(y) = phi((y, 0), t), a point of S~_t;
                        ``"rest"`` (the authors' code): x = y.
    """
    t = _check(flow, g, y, t)
    if points not in POINTS:
        raise ValueError(f"points must be one of {POINTS}, given {points!r}")
    x = flow(y, 0.0, t) if points == "advected" else y
    grad_on = torch.is_grad_enabled()

    with torch.enable_grad():                           # the derivatives need autograd even under no_grad
        if not x.requires_grad:                         # e.g. under torch.no_grad(), or a flow without parameters
            x = x.detach().requires_grad_(True)
        z, _, J_inv = flow.psi_inv_derivatives(x, t)    # z = psi_t^{-1}(x), J_inv = d psi_t^{-1}/dx (forward mode)
        D, _, J_psi, _ = flow.psi_derivatives(z, 0.0, with_dt=False)   # D(x) = psi_0(z): t0 + t = t - t = 0
        J_D = J_psi @ J_inv                             # (N, d, d), chain rule
        grad_g, H_g = _grad_hessian(g, D)
        grad_gt = (J_D.transpose(1, 2) @ grad_g[..., None])[..., 0]          # grad g~ = J_D^T grad g(D)
        H_gt = _jacobian_rows(grad_gt, x)                                     # d reverse passes
    n = grad_gt / grad_gt.norm(dim=1, keepdim=True)
    n_g = grad_g / grad_g.norm(dim=1, keepdim=True)
    eye = torch.eye(x.shape[1], dtype=x.dtype, device=x.device)
    P = eye - n[:, :, None] * n[:, None, :]
    fields = dict(x=x, D=D, J_D=J_D, grad_g=grad_g, H_g=H_g, grad_gt=grad_gt, H_gt=H_gt, n=n, n_g=n_g, P=P)
    if not grad_on:                                     # under no_grad: keep no graph
        fields = {k: v.detach() for k, v in fields.items()}
    return EditGeometry(t=t, **fields)


def _sq_frobenius(M: torch.Tensor) -> torch.Tensor:
    return (M ** 2).sum(dim=(1, 2))


def bending(geom: EditGeometry) -> torch.Tensor:
    """|| P (H_g~ - J_D^T H_g(D(x)) J_D) P ||_F^2 per point, Eq. (A7): (N,), unweighted."""
    P, J = geom.P, geom.J_D
    return _sq_frobenius(P @ (geom.H_gt - J.transpose(1, 2) @ geom.H_g @ J) @ P)


def stretching(geom: EditGeometry) -> torch.Tensor:
    """|| P (I_d - J_D^T J_D) P ||_F^2 per point, Eq. (A8): (N,), unweighted."""
    P, J = geom.P, geom.J_D
    eye = torch.eye(J.shape[1], dtype=J.dtype, device=J.device)
    return _sq_frobenius(P @ (eye - J.transpose(1, 2) @ J) @ P)


def change_of_variables_weight(geom: EditGeometry, weighting: str = "paper") -> torch.Tensor:
    """The factor multiplying the per-point energy L in Eq. (A9), (N,).

    With M = J_D P + n_g(D(x)) n(x)^T (so |det M| = dA_S / dA_S~):
    ``"paper"``: w = |det M|^-2 as App. C states it; ``"area"``: |det M|^-1, the exact change of
    variables of a surface integral; ``"authors"``: w^2 = |det M|^-4, what multiplies L when w is put
    inside the square as in the authors' code; ``"none"``: 1.
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, given {weighting!r}")
    if weighting == "none":
        return torch.ones_like(geom.x[:, 0])
    M = geom.J_D @ geom.P + geom.n_g[:, :, None] * geom.n[:, None, :]
    power = {"paper": 2.0, "area": 1.0, "authors": 4.0}[weighting]
    return torch.linalg.det(M).abs() ** (-power)


def editing_energies(flow, g, y: torch.Tensor, t: float = 1.0, weighting: str = "paper",
                     points: str = "advected") -> dict:
    """Bending (Eq. A7) and stretching (Eq. A8) of the edit at time t, over samples y of S (Eq. A9).

    Parameters: see :func:`edit_geometry` (``flow``, ``g``, ``y`` (N, d), ``t``, ``points``) and
    :func:`change_of_variables_weight` (``weighting``).

    Returns
    -------
    dict with ``bending`` (N,) and ``stretching`` (N,): w(x) * L(x) per point; ``w`` (N,); the means
    ``bending_mean``, ``stretching_mean`` (0-d, differentiable w.r.t. the flow's parameters: the
    Monte-Carlo estimates of the integrals of App. C up to the area of S); and ``geometry``
    (:class:`EditGeometry`).
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, given {weighting!r}")
    geom = edit_geometry(flow, g, y, t, points)
    w = change_of_variables_weight(geom, weighting)
    b, s = w * bending(geom), w * stretching(geom)
    return {"bending": b, "stretching": s, "w": w, "bending_mean": b.mean(), "stretching_mean": s.mean(),
            "geometry": geom}
