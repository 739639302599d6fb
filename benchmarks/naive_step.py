"""A naive training step of the full morphing loss, the baseline of bench_train_step.py.

Same maths as efis_nb.losses.morph_losses, written the way the authors' code does it: the naive flow of
naive_flow.py (separate s and v networks, masked full inputs), every term evaluated on its own (no
shared psi^{-1} passes), Dirichlet and Neumann through an intermediate time (x -> t = 0.5 -> t = 1),
Jacobians and d/dt by autograd (one reverse pass per output coordinate, graph kept).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

SHARP = 5.0


def _grad(fn, x):
    x = x.detach().requires_grad_(True)
    y = fn(x)
    (g,) = torch.autograd.grad(y.sum(), x, create_graph=True)
    return y, g


def naive_losses(flow, g0, g1, batch, w):
    """Weighted total of the seven morphing terms, each term on its own passes."""
    n = lambda x: x.shape[0]  # noqa: E731
    half = lambda x, t0: flow(flow(x, t0, 0.5 if t0 == 0 else -0.5), 0.5, 0.5 if t0 == 0 else -0.5)  # noqa: E731
    # Dirichlet (Eq. 11), through the mid time as the authors do
    dir_ = g1(half(batch.x0, 0.0)).square().mean() + g0(half(batch.x1, 1.0)).square().mean()
    # Neumann (Eq. 12): separate passes again
    _, gr0 = _grad(lambda x: g1(half(x, 0.0)), batch.x0)
    _, gr1 = _grad(lambda x: g0(half(x, 1.0)), batch.x1)
    neu = ((1 - F.cosine_similarity(gr0, batch.n0, dim=1).abs()).mean()
           + (1 - F.cosine_similarity(gr1, batch.n1, dim=1).abs()).mean())
    # interior / exterior (Eq. 13)
    with torch.no_grad():
        s0, s1 = torch.sigmoid(SHARP * g0(batch.xu)), torch.sigmoid(SHARP * g1(batch.xu))
    p1 = torch.sigmoid(SHARP * g1(flow(batch.xu, 0.0, 1.0)))
    p0 = torch.sigmoid(SHARP * g0(flow(batch.xu, 1.0, -1.0)))
    sign = F.binary_cross_entropy(p1, s0) + F.binary_cross_entropy(p0, s1)
    # regularisers (Eq. 15-17) at uniform points and at S0 points at random times, autograd Jacobians
    tu = batch.tu[:, None]
    ts = batch.ts[:, None]
    zs = flow.psi_inv(batch.xs, torch.zeros_like(ts))[0]
    xr = torch.cat([batch.xu, zs.detach()])
    tr = torch.cat([tu, ts])
    _, ld, J, dt = flow.psi_derivatives(xr, tr)
    eye = torch.eye(J.shape[-1], dtype=J.dtype)
    iso = (J.transpose(1, 2) @ J - eye).square().sum((1, 2)).mean()
    vol = ld.square().mean()
    tim = dt.square().sum(1).mean()
    del n
    return (w.dirichlet * dir_ + w.neumann * neu + w.sign * sign + w.iso * iso + w.vol * vol
            + w.time * tim)
