"""Gradients and Hessians of an implicit g by reverse-mode autograd, kept differentiable.

Used by the mean curvature (:mod:`efis_nb.surfaces.curvature`) and the bending energy (Eq. A7,
:mod:`efis_nb.losses.thin_shell`).
"""
from __future__ import annotations

import torch


def _grad_hessian(g, p: torch.Tensor):
    """grad g (N, d) and Hessian H_g (N, d, d) at p, by reverse over reverse, kept differentiable.

    Not forward-over-reverse: a ``torch.func.jvp`` of the gradient of an SDF made with
    ``torch.linalg.vector_norm`` (Sphere, Capsule, ...) breaks a later backward pass to the flow's
    parameters in torch 2.13 (its backward modifies a saved tensor in place). g is cheap next to the
    flow, so d + 1 reverse passes cost little.
    """
    if not p.requires_grad:
        p = p.detach().requires_grad_(True)
    gp = g(p)
    if not isinstance(gp, torch.Tensor) or gp.shape != p.shape[:1]:
        got = tuple(gp.shape) if isinstance(gp, torch.Tensor) else type(gp).__name__
        raise ValueError(f"g must map points (N, d) to values (N,), given (N={p.shape[0]}) -> {got}")
    gg = _jacobian_rows(gp[:, None], p)[:, 0]
    return gg, _jacobian_rows(gg, p)


def _jacobian_rows(out: torch.Tensor, inp: torch.Tensor) -> torch.Tensor:
    """d out_i / d inp per point, (N, m, d), by m reverse passes (points independent), graph kept."""
    if not out.requires_grad:                           # out does not depend on inp at all
        return out.new_zeros(out.shape[0], out.shape[1], inp.shape[1])
    rows = [torch.autograd.grad(out[:, i].sum(), inp, create_graph=True, allow_unused=True,
                                materialize_grads=True)[0] for i in range(out.shape[1])]
    return torch.stack(rows, dim=1)
