"""A naive training step of the full morphing loss, the baseline of bench_train_step.py.

Same maths as efis_nb.losses.terms.morph_losses, written the way the authors' code does it: the naive flow of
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
    # interior / exterior (Eq. 13): one BCE mean over both directions
    with torch.no_grad():
        s0, s1 = torch.sigmoid(SHARP * g0(batch.xu0)), torch.sigmoid(SHARP * g1(batch.xu1))
    p1 = torch.sigmoid(SHARP * g1(flow(batch.xu0, 0.0, 1.0)))
    p0 = torch.sigmoid(SHARP * g0(flow(batch.xu1, 1.0, -1.0)))
    sign = F.binary_cross_entropy(torch.cat([p1, p0]), torch.cat([s0, s1]))
    # regularisers (Eq. 15-17) at the random-time points, isometry also at the surface samples carried
    # to their times (detached), autograd Jacobians; means over the d x d entries
    tr = batch.tr[:, None]
    with torch.no_grad():
        adv = torch.cat([flow(batch.x0, 0.0, batch.ts0[:, None]), flow(batch.x1, 1.0, batch.ts1[:, None] - 1)])
    ts = torch.cat([batch.ts0, batch.ts1])[:, None]
    _, ld, J, dt = flow.psi_derivatives(batch.xr, tr)
    J_adv = flow.psi_derivatives(adv, ts)[2]
    eye = torch.eye(J.shape[-1], dtype=J.dtype)
    iso = (J.transpose(1, 2) @ J - eye).square().mean() + (J_adv.transpose(1, 2) @ J_adv - eye).square().mean()
    vol = ld.square().mean()
    tim = dt.square().sum(1).mean()
    del n
    return (w.dirichlet * dir_ + w.neumann * neu + w.sign * sign + w.iso * iso + w.vol * vol
            + w.time * tim)
