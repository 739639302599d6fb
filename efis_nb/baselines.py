"""Comparison backbones of the paper's Sec. 9 / Table 2, with the interface of :class:`EFISFlow`.

Every model here is an ``nn.Module`` with

    model(x, t0, t)          -> (N, d)  the model's map from time t0 to time t0 + t, applied to x (N, d)
    model.inverse(y, t0, t)  -> (N, d)  the model's inverse of that map (what E_inv, Eq. 20, measures)
    model.dim, model.num_parameters(), model.perturb_(scale, generator)

so :func:`efis_nb.metrics.inversion_error` / :func:`efis_nb.metrics.group_error`, :func:`compare_backbones`
and the notebooks treat them like EFIS. Times t0, t are python floats, 0-d tensors, (N,) or (N, 1).

The five backbones of Table 2 (the authors' models, ``src/models/*.py``), and why each one does or does
not satisfy the flow laws of Definition 1:

``NeuralFlow`` (Bilos et al. 2021, paper App. E, Eq. A10)
    F(x, t) = coupling layers whose log-scale and translation are multiplied by u(t) = t (the paper's
    linear factor; ``time_embedding="tanh"`` gives Bilos et al.'s tanh(alpha t)), so F(x, 0) = x exactly.
    The paper (and the authors' code) evaluates it like EFIS, phi((x, t0), t) = F(F^{-1}(x, t0), t0 + t),
    which is a flow by construction: E_inv and E_group at round-off (Table 2: 4.3e-8, 2.7e-6).
    ``evaluation="trajectory"`` gives the map a Neural Flow is defined as, phi := F(x, t), inverse
    F^{-1}(y, t): E_inv at round-off but F(F(x, t), s) != F(x, t + s), no group law (Bizzi et al. 2024).
``NODEFlow`` (Chen et al. 2018/2019)
    A velocity network v(x, t) (the authors': a SIREN, 6 x 256, w0 = 30) integrated by torchdiffeq
    (dopri5, rtol 1e-7, atol 1e-9): phi((x, t0), t) = x(t0 + t) with dx/dt = v(x, t), x(t0) = x; the
    inverse integrates back. A true flow, but group law and inverse hold only up to the solver tolerance,
    at the cost of many velocity evaluations (``model.nfe`` counts them). ``adjoint=True`` is Table 2's
    Adjoint-NODE: the same ODE, gradients by a backward solve (no stored activations).
``IResNetFlow`` (Behrmann et al. 2019)
    The EFIS construction of Eq. (4), phi((x, t0), t) = psi_{t0+t}(psi_{t0}^{-1}(x)), with psi_t a stack
    of residual blocks x + g(x, t), Lip(g) < 1 by spectral normalisation. psi_t is exact, psi_t^{-1}
    is a fixed-point iteration, so both E_inv and E_group equal the fixed-point error, which
    decreases geometrically with the number of iterations (:meth:`IResNetFlow.authors`: 15).
``NeuralConjugateFlow`` (Bizzi et al. 2024)
    H^{-1}(exp(t A) H(x)) with H a static RealNVP and A an affine generator: a flow exactly (up to
    round-off), every motion conjugate to one affine flow.

:func:`similar_size_models` builds the six columns of Table 2 (EFIS, iResNet, Neural Flow, NCF, NODE,
Adjoint-NODE); :data:`PAPER_TABLE2` holds the paper's numbers, which ``format_table(rows, paper=True)``
prints under ours.

Measuring (:func:`compare_backbones`, :func:`format_table`): Monte Carlo E_inv, E_group as Eq. (20, 21),
forward and auto-diff times, and the memory that reverse-mode differentiation needs.
"""
from __future__ import annotations

import functools
import itertools
import math
import statistics
import time

import torch
from torch import nn
from torch.nn.utils import parametrize
from torch.nn.utils.parametrizations import spectral_norm

from . import metrics
from .coupling import TimeCoupling
from .flow import EFISFlow, FlowInputs, coupling_layers, make_config

__all__ = [
    "IResNetFlow",
    "NODEFlow",
    "NeuralConjugateFlow",
    "NeuralFlow",
    "PAPER_TABLE2",
    "TABLE2_MODELS",
    "compare_backbones",
    "format_table",
    "similar_size_models",
]


# ---------------------------------------------------------------------------------------------- common
class _Backbone(FlowInputs):
    """Input checks and bookkeeping shared by the baselines: those of EFISFlow (efis_nb.flow.FlowInputs)."""


@functools.cache
def _efis_parameters(dim: int, preset: str) -> int:
    """Parameter count of ``EFISFlow(dim, preset)``: the size the baselines are matched to."""
    with torch.random.fork_rng(devices=[]):        # counting must not advance the global generator
        return EFISFlow(dim, preset).num_parameters()


def _closest_width(count, target: int) -> int:
    """The width w >= 1 whose parameter count ``count(w)`` (increasing in w) is closest to ``target``."""
    lo, hi = 1, 2
    while count(hi) < target:
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if count(mid) < target else (lo, mid)
    return min((lo, hi), key=lambda w: abs(count(w) - target))


# ---------------------------------------------------------------------------------------------- Neural Flow
#: Time embeddings u(t) of a Neural Flow layer (both vanish at t = 0, so F(x, 0) = x).
NF_TIME_EMBEDDINGS = ("linear", "tanh")
#: How a Neural Flow is evaluated as phi((x, t0), t) (see :class:`NeuralFlow`).
NF_EVALUATIONS = ("flow", "trajectory")


class _NeuralFlowCoupling(TimeCoupling):
    """One layer of Eq. (A10): y_I = x_I, y_J = exp(u(t) s(x_I, t)) x_J + u(t) v(x_I, t).

    The networks s, v (two SIRENs evaluated together) and their initialisation are those of
    :class:`efis_nb.coupling.TimeCoupling`. The time embedding, u(0) = 0 in both cases:

    * ``"linear"`` (default; the paper's Eq. A10 and the authors' ``Affine_Coupling_Sir_NF``):
      u(t) = t, no extra parameter;
    * ``"tanh"``: the Neural Flows ``TimeTanh`` of Bilos et al., u(t) = tanh(alpha t), one learnable
      rate alpha per changed coordinate and per network, started at 1.
    """

    def __init__(self, dim, kept, width, depth, w0, s_max, time_embedding="linear", first_fan_in=None):
        super().__init__(dim, kept, width, depth, w0, s_max, first_fan_in=first_fan_in)
        if time_embedding not in NF_TIME_EMBEDDINGS:
            raise ValueError(f"time_embedding must be one of {NF_TIME_EMBEDDINGS}, got {time_embedding!r}")
        self.time_embedding_kind = time_embedding
        if time_embedding == "tanh":
            # alpha[0]: rates of u_s (log-scale), alpha[1]: rates of u_v (translation). Bilos et al. draw
            # them at random (Xavier); we start them at 1 (u(t) = tanh(t)), which keeps the model
            # deterministic under the seeded perturbations of the tests.
            self.alpha = nn.Parameter(torch.ones(2, 1, len(self.changed)))

    def time_embedding(self, t: torch.Tensor) -> torch.Tensor:
        """u(t): t (N, 1) -> (2, N, |J|) or broadcastable (index 0 multiplies s, index 1 multiplies v)."""
        if self.time_embedding_kind == "linear":
            return t.expand(2, *t.shape)
        return torch.tanh(self.alpha * t)

    def forward(self, x, t):
        """F_layer(x, t): x (N, d), t (N, 1) -> y (N, d), logdet (N,) = sum_J u_s(t) s."""
        I, J = self._I, self._J
        s, v, _, _ = self._nets(torch.cat([x[:, I], t], dim=1))
        u = self.time_embedding(t)
        a = u[0] * s
        y = x.index_copy(1, J, torch.exp(a) * x[:, J] + u[1] * v)
        return y, a.sum(dim=1)

    def inverse(self, y, t):
        """F_layer^{-1}(y, t): x_J = (y_J - u_v v) exp(-u_s s); logdet (N,) of the inverse."""
        I, J = self._I, self._J
        s, v, _, _ = self._nets(torch.cat([y[:, I], t], dim=1))
        u = self.time_embedding(t)
        a = u[0] * s
        x = y.index_copy(1, J, (y[:, J] - u[1] * v) * torch.exp(-a))
        return x, -a.sum(dim=1)


class NeuralFlow(_Backbone):
    """Neural Flow of Bilos et al. (2021) with coupling layers (paper App. E, Eq. A10).

    F(x, t) is a stack of coupling layers whose log-scale s and translation v are multiplied by a time
    embedding u(t) with u(0) = 0 (default u(t) = t, the paper's and the authors'), so F(x, 0) = x exactly
    and F(., t) is invertible in closed form. The s and v networks are EFIS's (SIREN, fed with (x_I, t)),
    with the same masks, width and depth as ``EFISFlow(dim, preset)``, hence the same parameter count
    (Table 2: 421,302 for both).

    Evaluation (``evaluation``):

    * ``"flow"`` (default; the paper's Table 2 and the authors' ``NeuralFlow.forward``): like EFIS,
      phi((x, t0), t) = F(F^{-1}(x, t0), t0 + t), Eq. (4) with psi_t := F(., t). A flow by construction,
      so E_inv and E_group are round-off (Table 2: 4.3e-8 and 2.7e-6 in float32);
    * ``"trajectory"``: phi((x, t0), t) := F(x, t), the map a Neural Flow is defined as (one trajectory
      map from t = 0; t0 is checked and ignored), with inverse F^{-1}(y, t). E_inv is round-off but
      E_group = |F(F(x, t), s) - F(x, t + s)|^2 is of the order of the deformation: F is not a flow
      (no group law, Bizzi et al. 2024, paper Sec. 2).

    Parameters
    ----------
    dim : int
        Dimension d (>= 2).
    preset : str
        Flow preset of :data:`efis_nb.flow.PRESETS` (``paper``, ``laptop``, ``ci``).
    time_embedding : {"linear", "tanh"}
        u(t) = t (default) or tanh(alpha t) (Bilos et al.'s TimeTanh, 2 |J| more parameters per layer).
    evaluation : {"flow", "trajectory"}
        See above.
    **overrides
        ``n_layers``, ``width``, ``depth``, ``w0``, ``s_max``, ``masks`` as for EFISFlow.
    """

    def __init__(self, dim: int = 3, preset: str = "paper", *, time_embedding: str = "linear",
                 evaluation: str = "flow", **overrides):
        super().__init__()
        if evaluation not in NF_EVALUATIONS:
            raise ValueError(f"evaluation must be one of {NF_EVALUATIONS}, got {evaluation!r}")
        self.config = make_config(dim, preset, **overrides)
        self.preset, self.evaluation, self.time_embedding = preset, evaluation, time_embedding
        c = self.config
        fan_in = c.dim + 1 if c.siren_init == "authors" else None
        self.layers = nn.ModuleList(_NeuralFlowCoupling(c.dim, kept, c.width, c.depth, c.w0, c.s_max,
                                                        time_embedding, fan_in)
                                    for kept in c.resolved_masks())

    @property
    def dim(self) -> int:
        return self.config.dim

    @torch.no_grad()
    def perturb_(self, scale: float = 0.1, generator: torch.Generator | None = None) -> NeuralFlow:
        """Randomise the zero-initialised last layers of s and v (std ``scale / sqrt(width)``), in place."""
        for layer in self.layers:
            layer.perturb_(scale, generator)
        return self

    def _F(self, x, t):
        logdet = x.new_zeros(x.shape[0])
        for layer in self.layers:
            x, ld = layer(x, t)
            logdet = logdet + ld
        return x, logdet

    def _F_inv(self, y, t):
        logdet = y.new_zeros(y.shape[0])
        for layer in reversed(self.layers):
            y, ld = layer.inverse(y, t)
            logdet = logdet + ld
        return y, logdet

    def F(self, x: torch.Tensor, t) -> tuple[torch.Tensor, torch.Tensor]:
        """F(x, t) of Eq. (A10) and log|det dF/dx|: x (N, d), t scalar/(N,)/(N, 1) -> ((N, d), (N,))."""
        x = self._check_x(x)
        return self._F(x, self._time(t, x.shape[0]))

    def F_inv(self, y: torch.Tensor, t) -> tuple[torch.Tensor, torch.Tensor]:
        """F^{-1}(y, t) (closed form, layer by layer) and log|det dF^{-1}/dy|: ((N, d), (N,))."""
        y = self._check_x(y, "y")
        return self._F_inv(y, self._time(t, y.shape[0]))

    # psi-interface, so that efis_nb.losses can train a Neural Flow with the paper's losses (Sec. 6.1,
    # App. E). With psi_t := F(., t), psi_0 = id, the losses' phi((x, 0), 1) = psi_1(psi_0^{-1}(x)) is
    # F(x, 1) and phi((y, 1), -1) = F^{-1}(y, 1): exactly how a Neural Flow is trained to morph.
    psi = F
    psi_inv = F_inv

    def psi_derivatives(self, x: torch.Tensor, t, with_dt: bool = True):
        """F(x, t), log-det, spatial Jacobian (N, d, d) and dF/dt (N, d) (None without ``with_dt``), by
        autograd (graph kept): d reverse passes, one per output coordinate (the plain way: this
        backbone is for comparison)."""
        x = self._check_x(x)
        n, d = x.shape
        t = self._time(t, n).clone()
        with torch.enable_grad():
            xg = x if x.requires_grad else x.detach().requires_grad_(True)
            t.requires_grad_(True)
            y, logdet = self._F(xg, t)
            rows, dts = [], []
            for i in range(d):
                gx, gt = torch.autograd.grad(y[:, i].sum(), (xg, t), create_graph=True)
                rows.append(gx)
                dts.append(gt[:, 0])
        return y, logdet, torch.stack(rows, dim=1), (torch.stack(dts, dim=1) if with_dt else None)

    def forward(self, x: torch.Tensor, t0, t) -> torch.Tensor:
        """phi((x, t0), t): F(F^{-1}(x, t0), t0 + t) (``"flow"``) or F(x, t) (``"trajectory"``), (N, d)."""
        x = self._check_x(x)
        n = x.shape[0]
        t0, t = self._time(t0, n, "t0"), self._time(t, n)
        if self.evaluation == "trajectory":
            return self._F(x, t)[0]
        return self._F(self._F_inv(x, t0)[0], t0 + t)[0]

    def inverse(self, y: torch.Tensor, t0, t) -> torch.Tensor:
        """Inverse of ``model(., t0, t)``: phi((y, t0 + t), -t), or F^{-1}(y, t) (``"trajectory"``)."""
        y = self._check_x(y, "y")
        n = y.shape[0]
        t0, t = self._time(t0, n, "t0"), self._time(t, n)
        if self.evaluation == "trajectory":
            return self._F_inv(y, t)[0]
        return self.forward(y, t0 + t, -t)

    def extra_repr(self) -> str:
        c = self.config
        u = "t" if self.time_embedding == "linear" else "tanh(alpha t)"
        return (f"dim={c.dim}, preset={self.preset!r}, n_layers={c.n_layers}, width={c.width}, "
                f"depth={c.depth}, w0={c.w0}, time_embedding='{u}', evaluation={self.evaluation!r}, "
                f"parameters={self.num_parameters():,}")


# ---------------------------------------------------------------------------------------------- NODE
class _VelocityMLP(nn.Module):
    """v(x, t): an MLP on (x, t) with ``depth`` hidden layers of ``width``, tanh or sine activations.

    The last layer is zero-initialised, so v = 0 and the flow is the identity until perturbed or trained.
    ``activation="sine"`` is a SIREN (sin(w0 (W h + b)), Sitzmann et al. initialisation).
    """

    def __init__(self, dim, width, depth, activation, w0):
        super().__init__()
        if activation not in ("tanh", "sine"):
            raise ValueError(f"activation must be 'tanh' or 'sine', got {activation!r}")
        self.activation, self.w0, self.width = activation, float(w0), width
        sizes = [dim + 1] + [width] * depth
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))
        self.out = nn.Linear(width, dim)
        with torch.no_grad():
            if activation == "sine":
                for k, lin in enumerate(self.hidden):
                    fan_in = lin.in_features
                    bound = 1.0 / fan_in if k == 0 else math.sqrt(6.0 / fan_in) / self.w0
                    lin.weight.uniform_(-bound, bound)
            self.out.weight.zero_()
            self.out.bias.zero_()

    def forward(self, x, t):
        h = torch.cat([x, t], dim=1)
        for lin in self.hidden:
            h = torch.sin(self.w0 * lin(h)) if self.activation == "sine" else torch.tanh(lin(h))
        return self.out(h)


def _velocity_parameters(dim: int, width: int, depth: int) -> int:
    return (dim + 2) * width + (depth - 1) * (width * width + width) + width * dim + dim


#: The authors' NODE velocity network (``src/models/Node.py``): a SIREN (d + 1) -> 256 (x 6) -> d, w0 = 30.
NODE_AUTHORS_WIDTH, NODE_AUTHORS_DEPTH, NODE_AUTHORS_W0 = 256, 6, 30.0


class NODEFlow(_Backbone):
    """Neural ODE flow: dx/dt = v(x, t), integrated with torchdiffeq (Chen et al. 2018, 2019).

    phi((x, t0), t) = x(t0 + t) where x(.) solves dx/dt = v(x, t), x(t0) = x. Per-point start times and
    durations are handled by one integration over a normalised time tau in [0, 1]:
    z(tau) = x(t0 + tau t), dz/dtau = t v(z, t0 + tau t), z(0) = x, phi = z(1). The inverse integrates back,
    ``inverse(y, t0, t) = model(y, t0 + t, -t)``. Exact flow laws, approximate integration: E_inv and
    E_group are of the order of the solver's tolerance, and the price is ``nfe`` velocity evaluations per
    call, where EFIS needs the equivalent of two network passes (psi_{t0}^{-1} then psi_{t0+t}).

    Parameters
    ----------
    dim : int
        Dimension d.
    preset : str
        ``"paper"``: the authors' velocity network, 6 hidden sine layers of 256 (w0 = 30) on (x, t)
        (331,011 parameters in 3D; the paper's Table 2 lists 413,699, which we cannot account for);
        other presets: the same depth and activation, the width chosen so that the parameter count
        matches ``EFISFlow(dim, preset)`` (when ``width`` is None).
    width, depth : int, optional
        Hidden width and number of hidden layers (default: see ``preset``; depth 6).
    activation : {"sine", "tanh"}
        Hidden activation (default sine, the authors' SIREN); ``w0`` is the SIREN frequency (30).
    method, rtol, atol, options
        Passed to ``torchdiffeq.odeint``: default dopri5 with torchdiffeq's defaults rtol 1e-7,
        atol 1e-9, which the authors use (they pass none).
    adjoint : bool
        Use ``odeint_adjoint`` (constant memory in the number of steps, gradients by a backward solve).
        Gradients w.r.t. the times t0, t are then not available (an error is raised if they are asked for).

    Attributes
    ----------
    nfe : int
        Velocity evaluations since the start of the last ``forward``/``inverse`` call (the adjoint's
        backward solve adds to it).
    """

    def __init__(self, dim: int = 3, preset: str = "paper", *, width: int | None = None,
                 depth: int = NODE_AUTHORS_DEPTH, activation: str = "sine", w0: float = NODE_AUTHORS_W0,
                 method: str = "dopri5", rtol: float = 1e-7, atol: float = 1e-9, options: dict | None = None,
                 adjoint: bool = False):
        super().__init__()
        if int(dim) < 1:
            raise ValueError(f"NODEFlow needs dim >= 1, got dim={dim}")
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        if not (rtol > 0 and atol > 0):
            raise ValueError(f"rtol and atol must be positive, got rtol={rtol}, atol={atol}")
        self._dim, self.preset = int(dim), preset
        if width is None and preset == "paper":
            width = NODE_AUTHORS_WIDTH
        elif width is None:
            target = _efis_parameters(self._dim, preset)
            width = _closest_width(lambda w: _velocity_parameters(self._dim, w, depth), target)
        self.velocity = _VelocityMLP(self._dim, int(width), int(depth), activation, w0)
        self.method, self.rtol, self.atol = method, float(rtol), float(atol)
        self.options = dict(options) if options else None
        self.adjoint = bool(adjoint)
        self.nfe = 0

    @property
    def dim(self) -> int:
        return self._dim

    @torch.no_grad()
    def perturb_(self, scale: float = 0.1, generator: torch.Generator | None = None) -> NODEFlow:
        """Randomise the zero-initialised last layer of v (std ``scale / sqrt(width)``), in place."""
        std = scale / math.sqrt(self.velocity.width)
        for p in (self.velocity.out.weight, self.velocity.out.bias):
            p.copy_((torch.randn(p.shape, generator=generator, dtype=p.dtype) * std).to(p.device))
        return self

    def forward(self, x: torch.Tensor, t0, t) -> torch.Tensor:
        """phi((x, t0), t): integrate dx/dt = v(x, t) from t0 to t0 + t. x (N, d) -> (N, d)."""
        from torchdiffeq import odeint, odeint_adjoint

        x = self._check_x(x)
        n = x.shape[0]
        t0, t = self._time(t0, n, "t0"), self._time(t, n, "t")
        if self.adjoint and (t0.requires_grad or t.requires_grad):
            raise ValueError("NODEFlow(adjoint=True) does not propagate gradients to the times t0, t; "
                             "pass times that do not require grad, or use adjoint=False")
        self.nfe = 0

        def dz_dtau(tau, z):                       # tau: 0-d tensor, z: (N, d)
            self.nfe += 1
            return t * self.velocity(z, t0 + tau * t)

        tau = torch.tensor([0.0, 1.0], dtype=x.dtype, device=x.device)
        kw = {"rtol": self.rtol, "atol": self.atol, "method": self.method, "options": self.options}
        if self.adjoint:
            z = odeint_adjoint(dz_dtau, x, tau, adjoint_params=tuple(self.velocity.parameters()), **kw)
        else:
            z = odeint(dz_dtau, x, tau, **kw)
        return z[1]

    def inverse(self, y: torch.Tensor, t0, t) -> torch.Tensor:
        """Inverse of ``model(., t0, t)``: integrate back from t0 + t to t0, i.e. ``model(y, t0 + t, -t)``."""
        y = self._check_x(y, "y")
        n = y.shape[0]
        t0, t = self._time(t0, n, "t0"), self._time(t, n, "t")
        return self.forward(y, t0 + t, -t)

    def extra_repr(self) -> str:
        v = self.velocity
        return (f"dim={self.dim}, width={v.width}, depth={len(v.hidden)}, activation={v.activation!r}, "
                f"method={self.method!r}, rtol={self.rtol:g}, atol={self.atol:g}, adjoint={self.adjoint}, "
                f"parameters={self.num_parameters():,}")


# ---------------------------------------------------------------------------------------------- iResNet
class _ResidualBlock(nn.Module):
    """x -> x + g(x, t), g(x, t) = c tanh(gamma) MLP_sn(x, t), Lip_x(g) <= c |tanh(gamma)| < 1.

    Every linear layer of the MLP is spectrally normalised (``torch.nn.utils.parametrizations.spectral_norm``:
    W / sigma(W), sigma by power iteration) and the activations (ELU or tanh) are 1-Lipschitz, so the MLP
    is 1-Lipschitz in (x, t), hence in x. The gain gamma starts at 0 (the block is the identity, like EFIS's
    zero last layers; a zero *weight* cannot be spectrally normalised).

    With ``pos_enc_freq`` = F > 0 the MLP first sees the authors' Lipschitz-bounded positional encoding of
    u = (x, t) (their ``LipBoundedPosEnc``): [sin(c_k u) / c_k, cos(c_k u) / c_k (k < F), u] / sqrt(2F + 1),
    c_k = 2^k pi, which is 1-Lipschitz too.
    """

    def __init__(self, dim, width, depth, coeff, activation, pos_enc_freq=0):
        super().__init__()
        if activation not in ("elu", "tanh"):
            raise ValueError(f"activation must be 'elu' or 'tanh', got {activation!r}")
        self.coeff, self.activation, self.pos_enc_freq = float(coeff), activation, int(pos_enc_freq)
        self.register_buffer("_freq", (2.0 ** torch.arange(self.pos_enc_freq)) * math.pi, persistent=False)
        sizes = [(dim + 1) * (2 * self.pos_enc_freq + 1)] + [width] * depth + [dim]
        self.linears = nn.ModuleList(spectral_norm(nn.Linear(a, b)) for a, b in itertools.pairwise(sizes))
        self.gain = nn.Parameter(torch.zeros(()))

    def g(self, x, t):
        """The residual g(x, t): x (N, d), t (N, 1) -> (N, d)."""
        act = nn.functional.elu if self.activation == "elu" else torch.tanh
        h = torch.cat([x, t], dim=1)
        if self.pos_enc_freq:
            c = self._freq.to(h.dtype)                                              # (F,)
            z = h[:, :, None] * c                                                   # (N, d + 1, F)
            h = torch.cat([(torch.sin(z) / c).flatten(1), (torch.cos(z) / c).flatten(1), h], dim=1)
            h = h / math.sqrt(2 * self.pos_enc_freq + 1)
        for lin in self.linears[:-1]:
            h = act(lin(h))
        return (self.coeff * torch.tanh(self.gain)) * self.linears[-1](h)

    def inverse(self, y, t, n_iter, tol):
        """Fixed point x = y - g(x, t) from x = y; returns x and the number of iterations used.

        Stops when the largest update is <= ``tol`` (``tol`` > 0), else after exactly ``n_iter`` iterations.
        """
        x = y
        for k in range(1, n_iter + 1):
            x_new = y - self.g(x, t)
            delta = (x_new - x).abs().max()
            x = x_new
            if tol > 0 and delta <= tol:
                return x, k
        return x, n_iter

    @torch.no_grad()
    def lipschitz_bound(self) -> float:
        """c |tanh(gamma)| prod_l ||W_l||_2 with exact (SVD) spectral norms of the normalised weights."""
        bound = self.coeff * abs(math.tanh(float(self.gain)))
        for lin in self.linears:
            bound *= float(torch.linalg.matrix_norm(lin.weight, ord=2))
        return bound


def _iresnet_parameters(dim: int, width: int, depth: int, n_blocks: int, pos_enc_freq: int = 0) -> int:
    n_in = (dim + 1) * (2 * pos_enc_freq + 1)
    return n_blocks * ((n_in + 1) * width + (depth - 1) * (width * width + width) + width * dim + dim + 1)


class IResNetFlow(_Backbone):
    """EFIS with an invertible-ResNet backbone (Behrmann et al. 2019): phi = psi_{t0+t} o psi_{t0}^{-1}, Eq. (4).

    psi_t = B_K o ... o B_1 with residual blocks B_k(x) = x + g_k(x, t), Lip_x(g_k) < 1 (spectral norm with
    coefficient ``coeff`` < 1, see :class:`_ResidualBlock`). psi_t is evaluated exactly; psi_t^{-1} block by
    block by the fixed-point iteration x <- y - g_k(x, t) (Banach: the error shrinks by Lip(g_k) per
    iteration), stopped after ``n_iter`` iterations or when the largest update is below ``tol``. Since phi
    uses psi^{-1}, the identity phi(., 0) = id, the inverse and the group law all hold only up to the
    fixed-point error: E_inv and E_group decrease with ``n_iter``.

    Parameters
    ----------
    dim : int
        Dimension d.
    preset : str
        EFIS preset whose size is matched: ``n_blocks`` = its number of layers, ``depth`` = its depth, and
        ``width`` chosen for the same parameter count (when not given).
    n_blocks, width, depth : int, optional
        Architecture; each g_k is an MLP (d + 1) -> width (x depth) -> d.
    coeff : float
        Spectral-norm coefficient c in (0, 1] (Behrmann et al.: 0.9; the authors of EFIS: none, i.e. 1;
        the gain tanh(gamma) < 1 keeps every block a contraction).
    pos_enc_freq : int
        Frequencies F of the Lipschitz-bounded positional encoding of (x, t) (0: none; the authors: 5).
    n_iter : int
        Maximum number of fixed-point iterations per block (default 100).
    tol : float, optional
        Stop a block's iteration when max |x_{k+1} - x_k| <= tol; default 10 eps of the dtype. ``tol=0``
        never stops early: every block runs exactly ``n_iter`` iterations, as the authors' code does (an
        early stop at an update of exactly zero would depend on the CPU's floating-point reductions).
    activation : {"elu", "tanh"}
        1-Lipschitz activation (iResNet uses ELU).

    Attributes
    ----------
    fixed_point_iterations : list of int
        Iterations used per block by the last psi^{-1} evaluation (the last one of a ``forward`` call).

    Notes
    -----
    In training mode ``spectral_norm`` does one power iteration per weight evaluation; every public call
    here evaluates the weights once (``torch.nn.utils.parametrize.cached``), so psi_t and its fixed-point
    inverse see the same normalised weights.
    """

    def __init__(self, dim: int = 3, preset: str = "paper", *, n_blocks: int | None = None,
                 width: int | None = None, depth: int | None = None, coeff: float = 0.9, n_iter: int = 100,
                 tol: float | None = None, activation: str = "elu", pos_enc_freq: int = 0):
        super().__init__()
        if int(dim) < 1:
            raise ValueError(f"IResNetFlow needs dim >= 1, got dim={dim}")
        if not 0.0 < coeff <= 1.0:
            raise ValueError(f"coeff must be in (0, 1] for the residual blocks to be invertible, got {coeff}")
        if pos_enc_freq < 0:
            raise ValueError(f"pos_enc_freq must be >= 0, got {pos_enc_freq}")
        if n_iter < 1:
            raise ValueError(f"n_iter must be >= 1, got {n_iter}")
        if tol is not None and tol < 0:
            raise ValueError(f"tol must be >= 0 or None, got {tol}")
        self._dim, self.preset = int(dim), preset
        cfg = make_config(self._dim, preset) if (n_blocks is None or depth is None or width is None) else None
        n_blocks = cfg.n_layers if n_blocks is None else int(n_blocks)
        depth = cfg.depth if depth is None else int(depth)
        if n_blocks < 1 or depth < 1:
            raise ValueError(f"n_blocks and depth must be >= 1, got n_blocks={n_blocks}, depth={depth}")
        if width is None:
            target = _efis_parameters(self._dim, preset)
            width = _closest_width(lambda w: _iresnet_parameters(self._dim, w, depth, n_blocks, pos_enc_freq),
                                   target)
        self.blocks = nn.ModuleList(_ResidualBlock(self._dim, int(width), depth, coeff, activation, pos_enc_freq)
                                    for _ in range(n_blocks))
        self.pos_enc_freq = int(pos_enc_freq)
        self.width, self.depth, self.coeff = int(width), depth, float(coeff)
        self.n_iter, self.tol = int(n_iter), tol
        self.fixed_point_iterations: list[int] = []
        self.refresh_spectral_norms_()

    @classmethod
    def authors(cls, dim: int = 3, preset: str = "paper", **overrides) -> IResNetFlow:
        """The authors' iResNet (``src/models/iResNet.py``): 6 blocks, MLPs of two hidden layers (width 256
        at the paper preset, else matched to EFIS's parameter count), ELU, the Lipschitz-bounded positional
        encoding with 5 frequencies, spectral norm without coefficient, and 15 fixed-point iterations per
        block, no tolerance (``tol=0``: always exactly 15) (468,504 parameters in 3D with our gains; Table 2 lists 407,862)."""
        kw = dict(n_blocks=6, depth=2, pos_enc_freq=5, n_iter=15, tol=0.0, coeff=1.0,
                  width=256 if preset == "paper" else None)
        return cls(dim, preset, **{**kw, **overrides})

    @property
    def dim(self) -> int:
        return self._dim

    @torch.no_grad()
    def refresh_spectral_norms_(self) -> IResNetFlow:
        """Set every spectral norm's power-iteration vectors (buffers ``_u``, ``_v``) to the exact top
        singular vectors of its weight (SVD), so that sigma is exact and ||W / sigma||_2 = 1.

        The 15 power iterations ``spectral_norm`` runs at registration can underestimate sigma by several
        per cent for square layers (then ||W / sigma|| > 1 and Lip(g) could exceed ``coeff``). Called at
        construction; call it again after training if the layers must be exactly normalised (in training
        mode each forward pass also advances the power iteration by one step).
        """
        for block in self.blocks:
            for lin in block.linears:
                sn = lin.parametrizations.weight[0]
                U, _, Vh = torch.linalg.svd(lin.parametrizations.weight.original, full_matrices=False)
                sn._u.copy_(U[:, 0])
                sn._v.copy_(Vh[0])
        return self

    def _tol(self, dtype) -> float:
        return 10.0 * torch.finfo(dtype).eps if self.tol is None else float(self.tol)

    @torch.no_grad()
    def perturb_(self, scale: float = 0.5, generator: torch.Generator | None = None) -> IResNetFlow:
        """Draw the block gains gamma ~ N(0, scale^2) (they start at 0, psi_t = id), in place.

        Each residual then has Lip(g_k) <= coeff |tanh(gamma_k)| < coeff.
        """
        for block in self.blocks:
            block.gain.copy_((torch.randn((), generator=generator, dtype=block.gain.dtype) * scale)
                             .to(block.gain.device))
        return self

    def lipschitz_bounds(self) -> list[float]:
        """Upper bounds of Lip_x(g_k) per block (exact spectral norms of the normalised weights)."""
        return [b.lipschitz_bound() for b in self.blocks]

    def _psi(self, x, t):
        for block in self.blocks:
            x = x + block.g(x, t)
        return x

    def _psi_inv(self, y, t):
        tol = self._tol(y.dtype)
        its = []
        for block in reversed(self.blocks):
            y, k = block.inverse(y, t, self.n_iter, tol)
            its.append(k)
        self.fixed_point_iterations = its[::-1]
        return y

    def psi(self, x: torch.Tensor, t) -> torch.Tensor:
        """psi_t(x), exact: x (N, d), t scalar/(N,)/(N, 1) -> (N, d)."""
        x = self._check_x(x)
        with parametrize.cached():
            return self._psi(x, self._time(t, x.shape[0]))

    def psi_inv(self, y: torch.Tensor, t) -> torch.Tensor:
        """psi_t^{-1}(y) by fixed-point iterations: (N, d) -> (N, d)."""
        y = self._check_x(y, "y")
        with parametrize.cached():
            return self._psi_inv(y, self._time(t, y.shape[0]))

    def forward(self, x: torch.Tensor, t0, t) -> torch.Tensor:
        """phi((x, t0), t) = psi_{t0+t}(psi_{t0}^{-1}(x)), Eq. (4): (N, d) -> (N, d)."""
        x = self._check_x(x)
        n = x.shape[0]
        t0, t = self._time(t0, n, "t0"), self._time(t, n, "t")
        with parametrize.cached():
            return self._psi(self._psi_inv(x, t0), t0 + t)

    def inverse(self, y: torch.Tensor, t0, t) -> torch.Tensor:
        """Inverse of ``model(., t0, t)`` as EFIS defines it: phi((y, t0 + t), -t) (Eq. 4, Def. 1)."""
        y = self._check_x(y, "y")
        n = y.shape[0]
        t0, t = self._time(t0, n, "t0"), self._time(t, n, "t")
        return self.forward(y, t0 + t, -t)

    def extra_repr(self) -> str:
        return (f"dim={self.dim}, n_blocks={len(self.blocks)}, width={self.width}, depth={self.depth}, "
                f"coeff={self.coeff}, pos_enc_freq={self.pos_enc_freq}, n_iter={self.n_iter}, tol={self.tol}, "
                f"parameters={self.num_parameters():,}")


# ---------------------------------------------------------------------------------------------- NCF
class NeuralConjugateFlow(_Backbone):
    """Neural Conjugate Flow (Bizzi et al. 2024): phi((x, t0), t) = H^{-1}(exp(t A) H(x)).

    H is a static RealNVP (coupling layers without time: EFIS's layers with t held at 0, same masks, width,
    depth and SIREN networks), A = [[M, b], [0, 0]] the generator of an affine flow acting on homogeneous
    coordinates, as in the authors' ``NCF.py`` (``StatRealNVP`` + ``AffineFlow``, general linear M).
    exp((s + t) A) = exp(s A) exp(t A) makes it a flow exactly (up to the round-off of ``matrix_exp`` and of
    H, H^{-1}); it is time-homogeneous, so t0 is checked and ignored. The price is expressiveness: every
    trajectory is conjugate to one affine flow (Sec. 2).

    A starts at 0 and H's last layers at 0 (phi = id); :meth:`perturb_` randomises both (the authors draw
    M ~ xavier_normal / (10 d), b ~ N(0, 1) / 10 at construction).

    Parameters
    ----------
    dim : int
    preset : str
        Flow preset of H (:data:`efis_nb.flow.PRESETS`).
    **overrides
        ``n_layers``, ``width``, ``depth``, ``w0``, ``s_max``, ``masks``, ``siren_init`` as for EFISFlow.
    """

    def __init__(self, dim: int = 3, preset: str = "paper", **overrides):
        super().__init__()
        self.config = make_config(dim, preset, **overrides)
        self.preset = preset
        c = self.config
        self.layers = coupling_layers(c)                  # H: the couplings of EFIS, evaluated at t = 0
        self.M = nn.Parameter(torch.zeros(c.dim, c.dim))
        self.b = nn.Parameter(torch.zeros(c.dim))

    @property
    def dim(self) -> int:
        return self.config.dim

    @torch.no_grad()
    def perturb_(self, scale: float = 0.1, generator: torch.Generator | None = None) -> NeuralConjugateFlow:
        """Randomise H's zero last layers (std ``scale / sqrt(width)``) and the generator, M ~ N(0, (scale/d)^2),
        b ~ N(0, scale^2), in place."""
        for layer in self.layers:
            layer.perturb_(scale, generator)
        d = self.config.dim
        for p, std in ((self.M, scale / d), (self.b, scale)):
            p.copy_((torch.randn(p.shape, generator=generator, dtype=p.dtype) * std).to(p.device))
        return self

    def H(self, x: torch.Tensor) -> torch.Tensor:
        """The static conjugation H(x): (N, d) -> (N, d)."""
        t = x.new_zeros(x.shape[0], 1)
        for layer in self.layers:
            x = layer(x, t)[0]
        return x

    def H_inv(self, y: torch.Tensor) -> torch.Tensor:
        """H^{-1}(y) in closed form: (N, d) -> (N, d)."""
        t = y.new_zeros(y.shape[0], 1)
        for layer in reversed(self.layers):
            y = layer.inverse(y, t)[0]
        return y

    def affine_flow(self, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """exp(t A) applied to y in homogeneous coordinates: y (N, d), t (N, 1) -> (N, d)."""
        d = self.config.dim
        A = torch.cat([torch.cat([self.M, self.b[:, None]], dim=1), self.M.new_zeros(1, d + 1)])   # (d+1, d+1)
        E = torch.linalg.matrix_exp(t[:, :, None] * A)                                            # (N, d+1, d+1)
        return (E[:, :d, :d] @ y[:, :, None])[:, :, 0] + E[:, :d, d]

    def forward(self, x: torch.Tensor, t0, t) -> torch.Tensor:
        """phi((x, t0), t) = H^{-1}(exp(t A) H(x)): (N, d) -> (N, d); t0 validated and ignored."""
        x = self._check_x(x)
        n = x.shape[0]
        self._time(t0, n, "t0")
        return self.H_inv(self.affine_flow(self.H(x), self._time(t, n)))

    def inverse(self, y: torch.Tensor, t0, t) -> torch.Tensor:
        """Inverse of ``model(., t0, t)``: phi((y, t0 + t), -t) = H^{-1}(exp(-t A) H(y))."""
        y = self._check_x(y, "y")
        n = y.shape[0]
        t0, t = self._time(t0, n, "t0"), self._time(t, n)
        return self.forward(y, t0 + t, -t)

    def extra_repr(self) -> str:
        c = self.config
        return (f"dim={c.dim}, preset={self.preset!r}, n_layers={c.n_layers}, width={c.width}, "
                f"depth={c.depth}, w0={c.w0}, generator='affine (general linear)', "
                f"parameters={self.num_parameters():,}")


# ---------------------------------------------------------------------------------------------- sizing
#: The models of Table 2, in the paper's column order, and how each is built here.
TABLE2_MODELS = ("EFIS", "iResNet", "NeuralFlow", "NCF", "NODE", "Adjoint-NODE")


def _table2_builders():
    return {
        "EFIS": EFISFlow,
        "iResNet": IResNetFlow.authors,
        "NeuralFlow": NeuralFlow,
        "NCF": NeuralConjugateFlow,
        "NODE": NODEFlow,
        "Adjoint-NODE": functools.partial(NODEFlow, adjoint=True),
    }


def similar_size_models(dim: int, preset: str = "laptop", *, perturb: float | dict | None = None, seed: int = 0,
                        dtype: torch.dtype | None = None, device=None, rel_tol: float = 0.25,
                        options: dict | None = None, models=TABLE2_MODELS) -> dict[str, nn.Module]:
    """EFIS and the baselines of Table 2 (the paper's "models of similar size"), in its column order.

    ``EFIS`` (:class:`~efis_nb.flow.EFISFlow`), ``iResNet`` (:meth:`IResNetFlow.authors`), ``NeuralFlow``
    (linear time factor, evaluated as a flow), ``NCF`` (:class:`NeuralConjugateFlow`), ``NODE`` and
    ``Adjoint-NODE`` (:class:`NODEFlow`, the authors' velocity network and tolerances, the second with
    ``adjoint=True``: the same ODE, so the same errors, other times and memory). At the ``paper`` preset
    the baselines have the authors' sizes (NODE 331,011, iResNet 468,504 parameters in 3D, against EFIS's
    411,684); at the other presets their widths are matched to EFIS's count.

    Parameters
    ----------
    dim : int
    preset : str
        EFIS preset (``ci``, ``laptop``, ``paper``); the baselines are sized to its parameter count.
    perturb : float or dict name -> float, optional
        If given, every model (or every model named in the dict) is perturbed with
        ``perturb_(scale, generator)``, the generator seeded with ``seed`` (which also seeds the initial
        weights, without touching torch's global generator), so that none is the identity map
        (all errors would then be 0 trivially). The same scale moves points by different amounts in
        different models (``displacement`` in :func:`compare_backbones` shows by how much); a dict lets
        the deformations be made comparable.
    dtype, device : optional
        Move the models there (default: torch's default dtype, CPU).
    rel_tol : float
        Every model's parameter count must be within ``rel_tol`` of EFIS's (else RuntimeError).
    options : dict name -> dict, optional
        Extra keyword arguments per model, e.g. ``{"NODE": {"rtol": 1e-5}, "iResNet": {"n_iter": 5}}``
        (size options that break the ``rel_tol`` match are errors).
    models : sequence of names
        Which of :data:`TABLE2_MODELS` to build (default all six).

    Returns
    -------
    dict name -> model, in the order of ``models``.
    """
    classes = _table2_builders()
    unknown = [m for m in models if m not in classes]
    if unknown:
        raise KeyError(f"unknown models {unknown}; models are {list(classes)}")
    options = dict(options or {})
    unknown = set(options) - set(models)
    if unknown:
        raise KeyError(f"options name unknown models {sorted(unknown)}; models are {list(models)}")
    if "NODE" in options and "Adjoint-NODE" not in options:     # the same ODE unless told otherwise
        options["Adjoint-NODE"] = dict(options["NODE"])
    with torch.random.fork_rng(devices=[]):        # reproducible initial weights, global RNG untouched
        torch.manual_seed(seed)
        built = {name: classes[name](dim, preset, **options.get(name, {})) for name in models}
    n_ref = _efis_parameters(dim, preset)
    for name, m in built.items():
        if abs(m.num_parameters() - n_ref) > rel_tol * n_ref:
            raise RuntimeError(f"{name} has {m.num_parameters()} parameters, more than {rel_tol:.0%} away "
                               f"from EFIS's {n_ref} at preset {preset!r}")
    same_ode = ("NODE" in built and "Adjoint-NODE" in built
                and options.get("NODE", {}) == {k: v for k, v in options.get("Adjoint-NODE", {}).items()})
    if same_ode:                                   # one ODE, two ways to differentiate it
        built["Adjoint-NODE"].load_state_dict(built["NODE"].state_dict())
    if isinstance(perturb, dict):
        unknown = set(perturb) - set(built)
        if unknown:
            raise KeyError(f"perturb names unknown models {sorted(unknown)}; models are {list(built)}")
        scales = dict(perturb)
    else:
        scales = {name: perturb for name in built} if perturb is not None else {}
    gen = torch.Generator().manual_seed(seed)
    for name, m in built.items():
        m.to(dtype=dtype, device=device)
        if scales.get(name) is not None:
            if name == "Adjoint-NODE" and same_ode and scales.get("NODE") == scales[name]:
                m.load_state_dict(built["NODE"].state_dict())       # the same perturbed ODE
            else:
                m.perturb_(scales[name], gen)
    return built


#: The paper's Table 2 ("Explicit flows for implicit surfaces", SIGGRAPH 2026): 5000 untrained inputs on a
#: V100, float32. E_inv and E_group as (mean, std) in units of 1e-8 (as printed there), times in ms,
#: memory in MB.
PAPER_TABLE2 = {
    "EFIS":         dict(parameters=421302, E_inv=(11.46, 74.32), E_group=(10.22, 28.51),
                         forward_ms=19.65, autodiff_ms=82.24, memory_mb=492.7),
    "iResNet":      dict(parameters=407862, E_inv=(3348.0, 3152.0), E_group=(418.6, 477.5),
                         forward_ms=130.1, autodiff_ms=167.7, memory_mb=3088.0),
    "NeuralFlow":   dict(parameters=421302, E_inv=(4.295, 6.671), E_group=(267.0, 351.2),
                         forward_ms=36.15, autodiff_ms=104.8, memory_mb=487.4),
    "NCF":          dict(parameters=417948, E_inv=(25.68, 131.2), E_group=(28.31, 96.08),
                         forward_ms=18.71, autodiff_ms=80.03, memory_mb=484.3),
    "NODE":         dict(parameters=413699, E_inv=(22.08, 30.00), E_group=(17.33, 23.07),
                         forward_ms=26.58, autodiff_ms=123.4, memory_mb=2585.0),
    "Adjoint-NODE": dict(parameters=413699, E_inv=(22.08, 30.00), E_group=(17.33, 23.07),
                         forward_ms=27.82, autodiff_ms=2022.0, memory_mb=0.1538),
}


# ---------------------------------------------------------------------------------------------- measuring
def _sync(device: torch.device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device, repeats):
    """Run ``fn`` once to warm up, then ``repeats`` times; return the wall times in ms."""
    fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(1e3 * (time.perf_counter() - start))
    return times


def _saved_tensor_bytes(fn, exclude):
    """Run ``fn`` and return (its result, bytes of distinct storages saved for backward during it).

    Storages of ``exclude`` (parameters, inputs: they exist anyway) are not counted; a storage saved
    several times counts once. This is the activation memory reverse-mode differentiation must keep,
    the part of the peak that grows with the batch (and what the adjoint method avoids).
    """
    skip = {t.untyped_storage().data_ptr() for t in exclude}
    seen = {}

    def pack(t):
        storage = t.untyped_storage()
        if storage.data_ptr() not in skip:
            seen[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, sum(seen.values())


def compare_backbones(models: dict, *, dim: int, n: int = 5000, seed: int = 0, repeats: int = 3,
                      num_threads: int | None = 1) -> list[dict]:
    """Measure the models like Table 2: parameters, E_inv, E_group, forward/auto-diff time, memory.

    Parameters
    ----------
    models : dict name -> model
        Models with the interface of this module (EFISFlow included), all of dimension ``dim``.
    dim : int
    n : int
        Number of Monte Carlo points (Table 2: 5000).
    seed : int
        Seed of the points and times (the same for every model).
    repeats : int
        Timed repetitions (after one warm-up run).
    num_threads : int or None
        torch CPU threads while measuring (restored afterwards); None leaves torch's setting. Default 1:
        for these small models on a shared CPU one thread is steadier and much faster under load
        (notebook 01's ci table, the six models at 300 points, measured side by side on this 2-core
        machine at a load average of about 6: 328 s with 2 threads, 10.2 s with one).

    Returns
    -------
    list of dict, one per model, with keys
        ``model``, ``parameters``,
        ``E_inv``, ``E_group``: Eq. (20), (21) by Monte Carlo (:mod:`efis_nb.metrics`), x uniform in
        [-1, 1]^d, t uniform in [0, 1], (t, s) uniform with t + s in [0, 1]; ``E_inv_std``,
        ``E_group_std``: the standard deviations of the per-point squared errors (Table 2's "+-"),
        ``forward_ms`` (median), ``forward_ms_std``: ``model(x, 0, t)`` under ``torch.no_grad``,
        ``autodiff_ms`` (median), ``autodiff_ms_std``: forward and ``backward()`` of the sum of the outputs,
        w.r.t. the inputs x *and* all parameters (what a training step with a gradient loss needs),
        ``saved_mb``: MB of tensors autograd saves for that backward (see :func:`_saved_tensor_bytes`),
        ``peak_mb``: on CUDA, peak allocated memory above the baseline during forward + backward
        (``torch.cuda.max_memory_allocated``); ``None`` on CPU, where no allocator statistic is reliable,
        ``nfe``: velocity evaluations of one forward call for ODE models, else ``None``,
        ``displacement``: mean ||model(x, 0, t) - x||, to see that the models really deform space,
        ``device``, ``dtype``.

    Notes
    -----
    EFIS's forward is two network passes (psi_{t0}^{-1}, then psi_{t0+t}), a Neural Flow's one (F(x, t)),
    a NODE's ``nfe`` passes. Timings are wall-clock medians: on a shared, loaded CPU they can vary several
    fold between runs, so compare rows of one call only (one intra-op thread, ``torch.set_num_threads(1)``,
    is much steadier for these small models); NFE and ``saved_mb`` do not depend on the load.
    """
    if not models:
        raise ValueError("models must be a non-empty dict name -> model")
    if n < 1 or repeats < 1:
        raise ValueError(f"n and repeats must be >= 1, got n={n}, repeats={repeats}")
    for name, model in models.items():
        if getattr(model, "dim", None) != dim:
            raise ValueError(f"model {name!r} has dim={getattr(model, 'dim', None)}, expected dim={dim}")
    threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    try:
        return [{"model": name, **_measure(model, dim, n, seed, repeats)} for name, model in models.items()]
    finally:
        torch.set_num_threads(threads)


def _measure(model, dim: int, n: int, seed: int, repeats: int) -> dict:
    """One row of :func:`compare_backbones` (without the name)."""
    ref = next(model.parameters())
    device, dtype = ref.device, ref.dtype
    gen = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, dim, generator=gen, dtype=dtype) * 2 - 1).to(device)
    t = torch.rand(n, generator=gen, dtype=dtype).to(device)
    e_inv = metrics.inversion_error(model, n=n, dim=dim, seed=seed, inverse=getattr(model, "inverse", None),
                                    reduce=False).double()
    e_group = metrics.group_error(model, n=n, dim=dim, seed=seed, reduce=False).double()

    def forward():
        return model(x, 0.0, t)

    def autodiff():
        xg = x.detach().requires_grad_(True)
        model(xg, 0.0, t).sum().backward()
        model.zero_grad(set_to_none=True)

    with torch.no_grad():
        displacement = float((forward() - x).norm(dim=1).mean())
        nfe = getattr(model, "nfe", None)
        fwd = _timed(forward, device, repeats)
    ad = _timed(autodiff, device, repeats)

    xg = x.detach().requires_grad_(True)
    params = [p for p in model.parameters() if p.requires_grad]
    _, saved = _saved_tensor_bytes(lambda: model(xg, 0.0, t), exclude=[*params, xg, t])
    peak_mb = None
    if device.type == "cuda":
        _sync(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        autodiff()
        _sync(device)
        peak_mb = (torch.cuda.max_memory_allocated(device) - base) / 2**20
    model.zero_grad(set_to_none=True)
    return {"parameters": int(model.num_parameters()), "E_inv": float(e_inv.mean()),
            "E_inv_std": float(e_inv.std()), "E_group": float(e_group.mean()), "E_group_std": float(e_group.std()),
            "forward_ms": statistics.median(fwd), "forward_ms_std": statistics.pstdev(fwd),
            "autodiff_ms": statistics.median(ad), "autodiff_ms_std": statistics.pstdev(ad),
            "saved_mb": saved / 2**20, "peak_mb": peak_mb, "nfe": nfe, "displacement": displacement,
            "device": str(device), "dtype": str(dtype).replace("torch.", "")}


def format_table(rows: list[dict], *, paper: bool = False) -> str:
    """A plain-text table of :func:`compare_backbones` rows (one line per model), aligned with spaces.

    With ``paper=True`` every model of :data:`PAPER_TABLE2` gets a second line, ``  paper (V100)``, with the
    paper's numbers in the same units (errors converted from its 1e-8 units; its memory in the memory
    column, against our saved-for-backward MB on a CPU or peak MB on CUDA).
    """
    if not rows:
        raise ValueError("format_table needs at least one row")
    cols = [("model", "model", str),
            ("parameters", "params", lambda v: f"{v:,}"),
            ("E_inv", "E_inv (mean ± std)", "pm"),
            ("E_group", "E_group (mean ± std)", "pm"),
            ("forward_ms", "forward ms", "ms"),
            ("autodiff_ms", "auto-diff ms", "ms"),
            ("saved_mb", "memory MB", "mem"),
            ("nfe", "NFE", lambda v: "-" if v is None else str(v)),
            ("displacement", "mean |phi-x|", lambda v: f"{v:.3f}")]
    missing = [k for k, _, _ in cols if any(k not in r for r in rows)]
    if missing:
        raise KeyError(f"rows lack the keys {missing}; expected rows from compare_backbones")
    header = [h for _, h, _ in cols]

    def cell(r, key, fmt):
        if fmt == "pm":
            return f"{r[key]:.2e} ± {r[key + '_std']:.1e}"
        if fmt == "ms":
            return f"{r[key]:.1f} ± {r[key + '_std']:.1f}"
        if fmt == "mem":
            return f"{r['peak_mb']:.1f} peak" if r.get("peak_mb") is not None else f"{r[key]:.2f} saved"
        return fmt(r[key])

    def paper_line(name):
        p = PAPER_TABLE2[name]
        return ["  paper (V100)", f"{p['parameters']:,}", f"{p['E_inv'][0] * 1e-8:.2e} ± {p['E_inv'][1] * 1e-8:.1e}",
                f"{p['E_group'][0] * 1e-8:.2e} ± {p['E_group'][1] * 1e-8:.1e}", f"{p['forward_ms']:g}",
                f"{p['autodiff_ms']:g}", f"{p['memory_mb']:g}", "", ""]

    body = []
    for r in rows:
        body.append([cell(r, key, fmt) for key, _, fmt in cols])
        if paper and r["model"] in PAPER_TABLE2:
            body.append(paper_line(r["model"]))
    widths = [max(len(row[i]) for row in [header] + body) for i in range(len(cols))]

    def fmt_line(cells):
        return " | ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    lines = [fmt_line(header), "-+-".join("-" * w for w in widths)] + [fmt_line(b) for b in body]
    return "\n".join(lines)
