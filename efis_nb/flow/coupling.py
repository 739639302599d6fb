"""Time-parameterised RealNVP coupling layer (paper Sec. 4.2, Eq. 7-9) and its masks.

Notation (paper Sec. 4.2): a point x in R^d is split into a kept block x_I and a changed block x_J.
One layer is

    psi~_t(x) = ( x_I ,  exp(s(x_I, t)) * x_J + v(x_I, t) )                      Eq. (8)
    psi~_t^{-1}(y) = ( y_I ,  (y_J - v(y_I, t)) * exp(-s(y_I, t)) )               Eq. (9)
    log|det d psi~_t / dx| = sum_J s(x_I, t)                                       (Sec. 5.1)

where s (log-scale) and v (translation) are two separate sine-activated MLPs (SIREN) of ``depth`` hidden
layers of ``width`` units, fed with (x_I, t). The two networks are *evaluated* together, as one batched
matrix product per layer (``torch.baddbmm`` over a leading axis of size 2), which keeps the paper's
parameterisation (two independent networks) while halving the number of kernel launches.

Forward-mode derivatives. :meth:`TimeCoupling.forward` optionally propagates tangents ``T`` of shape
``(D, N, d)`` (D directions: typically the d spatial directions and the time direction) through the layer
with the chain rule written out for sin / tanh / exp. This gives the spatial Jacobian and d psi_t/dt of the
whole stack in one pass, with the autograd graph kept (so losses on them can be trained), without finite
differences and without d reverse passes.

Bounded log-scale (an option, off by default). With ``s_max`` set, the raw network output is soft-clamped,
s = s_max * tanh(s_raw / s_max), so each layer scales a coordinate by a factor in
[exp(-s_max), exp(s_max)] and exp cannot overflow. Neither the paper nor the authors' code has it, and it
was measured not to matter: in laptop and ci morphs (sphere -> rounded box, circle -> star,
disc -> annulus) the largest |s| of any layer stayed below 0.27, where s_max = 3 changes s by less than
0.3 %, and the results with and without it agreed (Chamfer 9.34e-5 / 9.36e-5 for the demo morph). So the
default is None, the paper's unbounded s; the option stays for experiments with large learning rates.
"""
from __future__ import annotations

import itertools
import math

import torch
from torch import nn

#: kept blocks I of the paper's 3D default (Sec. 4.2): x; y; z; xy; yz; xz (repeated twice for 12 layers).
PAPER_MASKS_3D = ((0,), (1,), (2,), (0, 1), (1, 2), (0, 2))
#: kept blocks I of the authors' code (``src/models/RealNVP.py``, ``archi: [full, 2, 2]``: masks [1,0,1],
#: [0,1,0], [0,1,1], [1,0,0], [1,1,0], [0,0,1] with 1 = kept): xz; y; yz; x; xy; z (twice for 12 layers).
AUTHORS_MASKS_3D = ((0, 2), (1,), (1, 2), (0,), (0, 1), (2,))
#: The 3D layer orders :func:`default_masks` knows (:class:`efis_nb.flow.efis_flow.FlowConfig`, ``mask_order``).
MASK_ORDERS = ("paper_text", "authors")


def default_masks(dim: int, n_layers: int, order: str = "paper_text") -> tuple[tuple[int, ...], ...]:
    """Kept blocks I for ``n_layers`` coupling layers in dimension ``dim``.

    d = 2: x; y alternating. d = 3: ``order="paper_text"``, the paper's x; y; z; xy; yz; xz, cycled;
    ``order="authors"``, the authors' code's xz; y; yz; x; xy; z, cycled. d >= 4: every single
    coordinate, then every complement of a single coordinate, cycled. Every coordinate is changed by
    some layer of each cycle, so the stack can move all of them. ``order`` matters in 3D only.
    """
    if dim < 2:
        raise ValueError(f"coupling flows need dim >= 2, got dim={dim}")
    if order not in MASK_ORDERS:
        raise ValueError(f"mask order must be one of {MASK_ORDERS}, got {order!r}")
    if dim == 2:
        cycle = ((0,), (1,))
    elif dim == 3:
        cycle = PAPER_MASKS_3D if order == "paper_text" else AUTHORS_MASKS_3D
    else:
        singles = tuple((i,) for i in range(dim))
        complements = tuple(tuple(c) for c in itertools.combinations(range(dim), dim - 1))
        cycle = singles + complements[::-1]
    return tuple(cycle[i % len(cycle)] for i in range(n_layers))


class _SinCos(torch.autograd.Function):
    """(sin z, cos z) with a backward that reuses both: dL/dz = g_sin cos z - g_cos sin z.

    The forward-mode path needs both functions of every pre-activation z. Taken separately, autograd
    would save z and recompute cos z (for sin) and sin z (for cos) in the backward pass; here the two
    outputs, which later products keep alive anyway, are all that is saved, and z itself can be freed.
    The backward is written with differentiable operations on saved outputs, so double backward works.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(z):
        return torch.sin(z), torch.cos(z)

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(*output)

    @staticmethod
    def backward(ctx, g_sin, g_cos):
        s, c = ctx.saved_tensors                 # (an unused output's gradient arrives as zeros)
        return torch.addcmul(g_sin * c, g_cos, s, value=-1.0)


class _NarrowProduct(torch.autograd.Function):
    """bias + a @ w for a narrow w (2, W, P), P small: the output layers and the last Jacobian factor.

    Autograd's weight gradient a^T g, (W, N) x (N, P), takes 2.2-2.8 times as long as the same product
    taken as (g^T a)^T, (P, N) x (N, W), on this CPU's MKL (BENCHMARKS.md); the backward here takes the
    fast form. It is written with differentiable operations, so double backward works, and has a jvp
    for forward mode (torch.func.jvp).
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(bias, a, w):
        return _product(bias, a, w)

    @staticmethod
    def setup_context(ctx, inputs, output):
        bias, a, w = inputs
        ctx.has_bias = bias is not None
        ctx.save_for_backward(a, w)
        ctx.save_for_forward(a, w)

    @staticmethod
    def backward(ctx, g):
        a, w = ctx.saved_tensors
        ga = torch.bmm(g, w.transpose(1, 2)) if ctx.needs_input_grad[1] else None
        gw = torch.bmm(g.transpose(1, 2), a).transpose(1, 2) if ctx.needs_input_grad[2] else None
        gb = g.sum(dim=1, keepdim=True) if ctx.has_bias and ctx.needs_input_grad[0] else None
        return gb, ga, gw

    @staticmethod
    def jvp(ctx, db, da, dw):          # forward mode (torch.func.jvp): d(b + a w) = db + da w + a dw
        a, w = ctx.saved_tensors
        out = None
        for term in (db, None if da is None else torch.bmm(da, w), None if dw is None else torch.bmm(a, dw)):
            if term is not None:
                out = term if out is None else out + term
        return out if out is not None else torch.zeros(a.shape[0], a.shape[1], w.shape[2],
                                                       dtype=a.dtype, device=a.device)


def _product(bias, a, w):
    """bias + a @ w (bias None: a @ w), batched over the leading axis."""
    return torch.bmm(a, w) if bias is None else torch.baddbmm(bias, a, w)


def _narrow(bias, a, w):
    """:func:`_product` for a narrow w, through :class:`_NarrowProduct` when autograd records."""
    if torch.is_grad_enabled() and (a.requires_grad or w.requires_grad):
        return _NarrowProduct.apply(bias, a, w)
    return _product(bias, a, w)


def _sincos(z):
    """sin z and cos z of the same tensor; through :class:`_SinCos` when autograd records."""
    if torch.is_grad_enabled() and z.requires_grad:
        return _SinCos.apply(z)
    return torch.sin(z), torch.cos(z)


def _mlp_jacobian(w_in, hidden, w_out, cosines):
    """Jacobians m = d out / d u of the two sine MLPs at every point: (2, N, P, K), P outputs, K inputs.

    With z_1 = u W_in + b, h_l = sin(z_l), z_{l+1} = h_l W_l + b_l, out = h_L W_out + b_out (weights
    already multiplied by w0), the chain rule reads m^T = W_in diag(c_1) W_1 diag(c_2) ... diag(c_L) W_out,
    c_l = cos(z_l). The product is evaluated from the shorter end: from W_in (K rows, pushing input
    directions forward) when K <= P, else from W_out^T (P rows, pulling output rows back). Its first
    factor is folded into the next weight matrix, diag(c_1) applied to the R rows of W_in times W_1
    being c_1 (W_in[r]^T * W_1) for each row r, so the first hidden step is one (N, W) x (W, R W)
    product with no (R, N, W) tangent tensor built and multiplied first. The x; y; z layers in 3D then
    cost 2 and the xy; yz; xz layers 1 matrix product of the hidden size per hidden layer.
    """
    K, P = w_in.shape[1], w_out.shape[2]
    if K <= P:   # forward: rows k of W_in, then W_1, ..., W_out
        first, mats, cs, back = w_in, list(hidden) + [w_out], cosines, False
    else:        # backward: rows j of W_out^T, then W_{L-1}^T, ..., W_in^T
        first = w_out.transpose(1, 2)
        mats = [w.transpose(1, 2) for w in reversed(hidden)] + [w_in.transpose(1, 2)]
        cs, back = cosines[::-1], True
    R, W, N = first.shape[1], first.shape[2], cs[0].shape[1]
    folded = (first.unsqueeze(-1) * mats[0].unsqueeze(1))                     # (2, R, W, C): row r folded in
    C = folded.shape[-1]
    g = torch.bmm(cs[0], folded.permute(0, 2, 1, 3).reshape(2, W, R * C)).view(2, N, R, C)
    for c, m in zip(cs[1:], mats[1:]):
        gc = (g * c.unsqueeze(2)).reshape(2, N * R, -1)
        g = (_narrow(None, gc, m) if m.shape[2] < W else torch.bmm(gc, m)).view(2, N, R, -1)
    return g if back else g.transpose(2, 3)                                    # (2, N, P, K)


def workspace(layers, x: torch.Tensor):
    """Two (2, N, width) buffers for evaluating ``layers`` on x without autograd, or None when autograd
    records (then every activation must be its own tensor) or the layers' widths differ."""
    widths = {layer.width for layer in layers}
    if torch.is_grad_enabled() or len(widths) != 1:
        return None
    w = widths.pop()
    return x.new_empty(2, x.shape[0], w), x.new_empty(2, x.shape[0], w)


def _input_tangents(tangents, dt, I):
    """Tangents of the MLP input u = (x_I, t): (D, N, |I|+1), or (D, N, |I|) when ``dt`` is None."""
    if tangents is None:
        return None
    dI = tangents[:, :, I]
    return dI if dt is None else torch.cat([dI, dt], dim=2)


class TimeCoupling(nn.Module):
    """One coupling layer psi~_t of Eq. (8), with its inverse Eq. (9).

    Parameters
    ----------
    dim : int
        Dimension d of the points.
    kept : tuple of int
        The kept block I (indices of the coordinates fed to s and v and left unchanged).
    width, depth : int
        Hidden width and number of hidden layers of each of the two MLPs s and v (paper: 128, 2).
    w0 : float
        SIREN frequency: every hidden layer computes sin(w0 (W h + b)) (paper and authors' code: 60).
    s_max : float or None
        Bound of the soft-clamped log-scale (see module docstring); None (default): no clamp, as the paper.
    first_fan_in : int, optional
        Fan-in n of the SIREN first-layer bound, W_in ~ U(-1/n, 1/n), b_in ~ U(-1/sqrt(n), 1/sqrt(n)).
        Default: the layer's real input size |I| + 1. The authors' networks take the masked full position
        and t, so their n is d + 1 for every layer (:class:`efis_nb.flow.efis_flow.FlowConfig`, ``siren_init``).
    """

    def __init__(self, dim: int, kept, width: int = 128, depth: int = 2, w0: float = 60.0,
                 s_max: float | None = None, first_fan_in: int | None = None):
        super().__init__()
        kept = tuple(sorted(int(i) for i in kept))
        if not kept or len(kept) >= dim or len(set(kept)) != len(kept) or min(kept) < 0 or max(kept) >= dim:
            raise ValueError(f"kept block must be a non-empty proper subset of range({dim}), got {kept}")
        if depth < 1 or width < 1:
            raise ValueError(f"depth and width must be >= 1, got depth={depth}, width={width}")
        if not (math.isfinite(float(w0)) and float(w0) > 0):
            raise ValueError(f"w0 must be a finite number > 0, got {w0}")
        if s_max is not None and not (math.isfinite(float(s_max)) and float(s_max) > 0):
            raise ValueError(f"s_max must be a finite number > 0 or None, got {s_max}")
        self.dim, self.width, self.depth, self.w0 = dim, width, depth, float(w0)
        self.s_max = None if s_max is None else float(s_max)
        self.kept = kept
        self.changed = tuple(i for i in range(dim) if i not in kept)
        self.register_buffer("_I", torch.tensor(self.kept), persistent=False)
        self.register_buffer("_J", torch.tensor(self.changed), persistent=False)
        n_in, n_out = len(kept) + 1, len(self.changed)
        self.first_fan_in = n_in if first_fan_in is None else int(first_fan_in)
        # Leading axis 2: index 0 is the log-scale network s, index 1 the translation network v.
        # Weights are stored transposed, (2, fan_in, fan_out), ready for baddbmm.
        self.w_in = nn.Parameter(torch.empty(2, n_in, width))
        self.b_in = nn.Parameter(torch.empty(2, 1, width))
        self.w_hid = nn.ParameterList(
            [nn.Parameter(torch.empty(2, width, width)) for _ in range(depth - 1)])
        self.b_hid = nn.ParameterList([nn.Parameter(torch.empty(2, 1, width)) for _ in range(depth - 1)])
        self.w_out = nn.Parameter(torch.zeros(2, width, n_out))
        self.b_out = nn.Parameter(torch.zeros(2, 1, n_out))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self):
        """SIREN initialisation (Sitzmann et al. 2020), last layers zero: psi~_t = id for every t."""
        n_in = self.first_fan_in
        self.w_in.uniform_(-1.0 / n_in, 1.0 / n_in)
        self.b_in.uniform_(-1.0 / math.sqrt(n_in), 1.0 / math.sqrt(n_in))
        bound = math.sqrt(6.0 / self.width) / self.w0
        for w, b in zip(self.w_hid, self.b_hid):
            w.uniform_(-bound, bound)
            b.uniform_(-1.0 / math.sqrt(self.width), 1.0 / math.sqrt(self.width))
        self.w_out.zero_()
        self.b_out.zero_()

    @torch.no_grad()
    def siren_output_(self, generator: torch.Generator | None = None):
        """Draw the last layers as the authors' SIREN does every layer (``sine_init`` on the weights,
        U(+-sqrt(6 / width) / w0), torch's default U(+-1 / sqrt(width)) on the biases) instead of zeros:
        psi~_t is then a random map, which the authors' ``init_id`` warm-up drives towards the identity."""
        bound = math.sqrt(6.0 / self.width) / self.w0
        for p, b in ((self.w_out, bound), (self.b_out, 1.0 / math.sqrt(self.width))):
            noise = (torch.rand(p.shape, generator=generator, dtype=p.dtype, device="cpu") * 2 - 1) * b
            p.copy_(noise.to(p.device))
        return self

    @torch.no_grad()
    def perturb_(self, scale: float = 0.1, generator: torch.Generator | None = None):
        """Give the zero-initialised last layers random weights N(0, scale^2 / width): psi~_t != id."""
        std = scale / math.sqrt(self.width)
        for p in (self.w_out, self.b_out):
            noise = torch.randn(p.shape, generator=generator, dtype=p.dtype, device="cpu") * std
            p.copy_(noise.to(p.device))
        return self

    def _nets(self, u, du=None, ws=None):
        """Evaluate s and v on u = (x_I, t), shape (N, |I|+1); tangents du optional.

        du is (D, N, |I|+1), or (D, N, |I|) when t is held fixed. ``ws``: see :meth:`forward`.
        Returns s, v (N, |J|) and, with ``du``, their tangents ds, dv (D, N, |J|).

        Tangents are not pushed through the MLPs direction by direction. The MLPs' own Jacobians
        m = d(s_raw, v)/du, (N, |J|, K) with K = |I|+1, are built by :func:`_mlp_jacobian` from whichever
        end of the chain rule has fewer rows (K input directions or |J| outputs), then contracted with
        ``du``. In 3D this is 2 products of the hidden size per hidden layer for the x; y; z layers and 1
        for xy; yz; xz, instead of D = 4 for naive forward mode. With autograd recording, (sin, cos) of
        each pre-activation come from :class:`_SinCos`, whose backward reuses both.
        """
        w0 = self.w0
        w_in = self.w_in * w0
        hidden = [w * w0 for w in self.w_hid]
        # Without autograd and tangents, sines are taken in place (no extra (2, N, W) buffers).
        sin = torch.sin if torch.is_grad_enabled() else torch.sin_
        # The input layer's bias rides on a column of ones: (N, K+1) x (K+1, W), no broadcast copy of it.
        u1 = torch.cat([u, u.new_ones(u.shape[0], 1)], dim=1)
        cosines = []
        layers = list(zip(hidden, self.b_hid))
        if ws is not None and du is None and not torch.is_grad_enabled():
            # no autograd: every (2, N, W) activation lives in the two buffers of ``ws`` (see forward)
            a, b_ = ws
            torch.bmm(u1.expand(2, *u1.shape), torch.cat([w_in, self.b_in * w0], dim=1), out=a).sin_()
            for w, b in layers:
                torch.baddbmm(b * w0, a, w, out=b_).sin_()
                a, b_ = b_, a
            out = torch.baddbmm(self.b_out, a, self.w_out)
            if self.s_max is None:
                return out[0], out[1], None, None
            return self.s_max * torch.tanh(out[0] / self.s_max), out[1], None, None
        z = torch.bmm(u1.expand(2, *u1.shape), torch.cat([w_in, self.b_in * w0], dim=1))   # (2, N, W)
        for i in range(len(layers) + 1):
            if du is None:
                h = sin(z)
            else:
                h, c = _sincos(z)
                cosines.append(c)
            if i < len(layers):
                w, b = layers[i]
                z = torch.baddbmm(b * w0, h, w)
        out = _narrow(self.b_out, h, self.w_out)                                        # (2, N, |J|)
        th = None if self.s_max is None else torch.tanh(out[0] / self.s_max)
        s, v = (out[0] if th is None else self.s_max * th), out[1]
        if du is None:
            return s, v, None, None
        # du without its time column (t held fixed): the Jacobian only needs the x_I rows of W_in
        rows = w_in if du.shape[2] == w_in.shape[1] else w_in[:, :-1]
        m = _mlp_jacobian(rows, hidden, self.w_out, cosines)                            # (2, N, P, K)
        dsv = torch.einsum("anjk,dnk->adnj", m, du)                                     # (2, D, N, |J|)
        return s, v, (dsv[0] if th is None else dsv[0] * (1.0 - th * th)), dsv[1]

    def forward(self, x, t, tangents=None, dt=None, ws=None):
        """Apply psi~_t, Eq. (8).

        Parameters
        ----------
        x : (N, d) tensor
        t : (N, 1) tensor
        tangents : (D, N, d) tensor, optional
            Forward-mode tangents dx of x along D directions.
        dt : (D, N, 1) tensor, optional
            Tangent of t along the same directions. None with ``tangents``: t is held fixed (spatial
            directions only), which lets the MLP Jacobians skip their time column (fewer products).
        ws : pair of (2, N, width) tensors, optional
            Workspace for evaluations without autograd (:func:`workspace`): the MLP activations are
            written into it instead of fresh tensors. The flow passes one pair to all its layers, so a
            whole psi_t allocates two activation buffers instead of a few per layer; on this CPU that
            made phi 1.4x faster (BENCHMARKS.md), most of it page faults of freshly mapped memory.

        Returns
        -------
        y : (N, d), logdet : (N,) = sum_J s, and the tangents dy (D, N, d) (None without ``tangents``).
        """
        I, J = self._I, self._J
        xI, xJ = x[:, I], x[:, J]
        u = torch.cat([xI, t], dim=1)
        s, v, ds, dv = self._nets(u, _input_tangents(tangents, dt, I), ws)
        es = torch.exp(s)
        y = x.index_copy(1, J, es * xJ + v)
        dy = None
        if tangents is not None:
            dxJ = tangents[:, :, J]
            dy = tangents.index_copy(2, J, es * (ds * xJ + dxJ) + dv)
        return y, s.sum(dim=1), dy

    def inverse(self, y, t, tangents=None, dt=None, ws=None):
        """Apply psi~_t^{-1}, Eq. (9).

        Returns x (N, d), logdet (N,) = -sum_J s (of the inverse map) and, with ``tangents`` (D, N, d)
        (and ``dt`` (D, N, 1) or None, and ``ws``, as in :meth:`forward`), the tangents of x:
        dx_J = (dy_J - dv) exp(-s) - x_J ds (else None).
        """
        I, J = self._I, self._J
        s, v, ds, dv = self._nets(torch.cat([y[:, I], t], dim=1), _input_tangents(tangents, dt, I), ws)
        es = torch.exp(-s)
        xJ = (y[:, J] - v) * es
        x = y.index_copy(1, J, xJ)
        dx = None
        if tangents is not None:
            dx = tangents.index_copy(2, J, (tangents[:, :, J] - dv) * es - xJ * ds)
        return x, -s.sum(dim=1), dx

    def extra_repr(self) -> str:
        return (f"dim={self.dim}, kept={self.kept}, width={self.width}, depth={self.depth}, "
                f"w0={self.w0}, s_max={self.s_max}")
