"""A naive implementation of the same EFIS maths, the baseline the benchmarks compare against.

Written the straightforward way (as in the authors' code): for each coupling layer two separate
``nn.Sequential`` SIREN networks s and v, each fed the masked full position (x with x_J zeroed) and t,
returning d values masked to J; Jacobians and d/dt by autograd, one reverse pass per output coordinate.
It computes the same functions as efis_nb.EFISFlow (tests/test_benchmarks_naive.py checks that), so
timing the two side by side measures implementation, not maths.
"""
from __future__ import annotations

import torch
from torch import nn


class Sine(nn.Module):
    def __init__(self, w0):
        super().__init__()
        self.w0 = w0

    def forward(self, x):
        return torch.sin(self.w0 * x)


def _mlp(n_in, width, depth, n_out, w0):
    layers, d = [], n_in
    for _ in range(depth):
        layers += [nn.Linear(d, width), Sine(w0)]
        d = width
    layers.append(nn.Linear(d, n_out))
    return nn.Sequential(*layers)


class NaiveCoupling(nn.Module):
    def __init__(self, dim, kept, width, depth, w0, s_max):
        super().__init__()
        mask = torch.zeros(dim)
        mask[list(kept)] = 1.0
        self.register_buffer("mask", mask)
        self.s_max = s_max
        self.s = _mlp(dim + 1, width, depth, dim, w0)
        self.v = _mlp(dim + 1, width, depth, dim, w0)

    def _sv(self, x, t):
        u = torch.cat([x * self.mask, t], dim=1)
        raw = self.s(u)
        s = (raw if self.s_max is None else self.s_max * torch.tanh(raw / self.s_max)) * (1 - self.mask)
        v = self.v(u) * (1 - self.mask)
        return s, v

    def forward(self, x, t):
        s, v = self._sv(x, t)
        return x * torch.exp(s) + v, s.sum(1)

    def inverse(self, y, t):
        s, v = self._sv(y, t)
        return (y - v) * torch.exp(-s), -s.sum(1)


class NaiveFlow(nn.Module):
    """psi_t, psi_t^{-1}, phi and autograd derivatives, the plain way."""

    def __init__(self, dim, masks, width=128, depth=2, w0=60.0, s_max=None):
        super().__init__()
        self.dim = dim
        self.layers = nn.ModuleList(NaiveCoupling(dim, m, width, depth, w0, s_max) for m in masks)

    @classmethod
    def like(cls, flow):
        """A naive flow computing exactly the same function as an efis_nb.EFISFlow (weights copied)."""
        c = flow.config
        naive = cls(c.dim, c.resolved_masks(), c.width, c.depth, c.w0, c.s_max)
        naive = naive.to(dtype=flow.layers[0].w_in.dtype, device=flow.layers[0].w_in.device)
        with torch.no_grad():
            for nl, fl in zip(naive.layers, flow.layers):
                I, J = list(fl.kept), list(fl.changed)
                for k, net in enumerate((nl.s, nl.v)):
                    lin = [m for m in net if isinstance(m, nn.Linear)]
                    for m in lin:
                        m.weight.zero_()
                        m.bias.zero_()
                    lin[0].weight[:, I] = fl.w_in[k, :len(I)].T
                    lin[0].weight[:, -1] = fl.w_in[k, len(I)]
                    lin[0].bias.copy_(fl.b_in[k, 0])
                    for m, w, b in zip(lin[1:-1], fl.w_hid, fl.b_hid):
                        m.weight.copy_(w[k].T)
                        m.bias.copy_(b[k, 0])
                    lin[-1].weight[J] = fl.w_out[k].T
                    lin[-1].bias[J] = fl.b_out[k, 0]
        return naive

    def psi(self, x, t):
        ld = x.new_zeros(x.shape[0])
        for layer in self.layers:
            x, l = layer(x, t)
            ld = ld + l
        return x, ld

    def psi_inv(self, y, t):
        ld = y.new_zeros(y.shape[0])
        for layer in reversed(self.layers):
            y, l = layer.inverse(y, t)
            ld = ld + l
        return y, ld

    def forward(self, x, t0, t):
        t0, t = (torch.as_tensor(v, dtype=x.dtype).expand(x.shape[0], 1) if not torch.is_tensor(v)
                 or v.dim() == 0 else v.reshape(-1, 1) for v in (t0, t))
        z, _ = self.psi_inv(x, t0)
        return self.psi(z, t0 + t)[0]

    def psi_derivatives(self, x, t, create_graph=True):
        """psi_t, J (N, d, d) and d psi_t/dt (N, d) by autograd: d reverse passes."""
        x = x.detach().requires_grad_(True)
        t = t.detach().requires_grad_(True)
        y, ld = self.psi(x, t)
        rows, dts = [], []
        for i in range(self.dim):
            gx, gt = torch.autograd.grad(y[:, i].sum(), (x, t), create_graph=create_graph)
            rows.append(gx)
            dts.append(gt[:, 0])
        return y, ld, torch.stack(rows, dim=1), torch.stack(dts, dim=1)
