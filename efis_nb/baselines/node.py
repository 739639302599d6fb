"""Neural ODE flows (Chen et al. 2018): a velocity network integrated by torchdiffeq.

phi((x, t0), t) = x(t0 + t) with dx/dt = v(x, t), x(t0) = x (dopri5, rtol 1e-7, atol 1e-9, the authors'
tolerances); the inverse integrates back. ``adjoint=True`` is Table 2's Adjoint-NODE. The group law and
the inverse hold up to the solver tolerance; ``model.nfe`` counts velocity evaluations.
"""
from __future__ import annotations

import itertools
import math

import torch
from torch import nn

from efis_nb.baselines.backbone import _Backbone, _closest_width, _efis_parameters

__all__ = ['NODE_TIMES', 'NODEFlow']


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
#: How per-point times are integrated (:class:`NODEFlow`, ``times``).
NODE_TIMES = ("per_point", "first_point")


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
    times : {"per_point", "first_point"}
        ``"per_point"`` (default): every point is carried by its own duration t (the normalised time tau
        above). ``"first_point"`` (the authors' ``NODE.forward``): the state is the space-time point
        (x, t0), d(x, s)/ds = (v(x, s), 1), integrated over [0, t_1] for every point, t_1 the *first*
        point's duration (their ``t.reshape(N)[0:1]``); each point keeps its own start time t0 through the
        state's time column. With per-point durations every point but the first is carried by t_1 and ends
        at t0 + t_1 (the time column of their output): :meth:`inverse` starts from there, as theirs would,
        but a second call of the group law, ``model(y, t0 + t, s)``, starts each point at t0 + t_i, so
        E_group at per-point times also measures that start-time mismatch, not only the solver.

    Attributes
    ----------
    nfe : int
        Velocity evaluations since the start of the last ``forward``/``inverse`` call (the adjoint's
        backward solve adds to it).
    """

    def __init__(self, dim: int = 3, preset: str = "paper", *, width: int | None = None,
                 depth: int = NODE_AUTHORS_DEPTH, activation: str = "sine", w0: float = NODE_AUTHORS_W0,
                 method: str = "dopri5", rtol: float = 1e-7, atol: float = 1e-9, options: dict | None = None,
                 adjoint: bool = False, times: str = "per_point"):
        super().__init__()
        if int(dim) < 1:
            raise ValueError(f"NODEFlow needs dim >= 1, got dim={dim}")
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        if not (rtol > 0 and atol > 0):
            raise ValueError(f"rtol and atol must be positive, got rtol={rtol}, atol={atol}")
        if times not in NODE_TIMES:
            raise ValueError(f"times must be one of {NODE_TIMES}, got {times!r}")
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
        self.times = times
        self.nfe = 0

    @classmethod
    def authors(cls, dim: int = 3, preset: str = "paper", **overrides) -> NODEFlow:
        """The authors' NODE (``src/models/Node.py``): their SIREN velocity (the class defaults), torchdiffeq's
        default tolerances, every point integrated to the first point's time (``times="first_point"``) and,
        as their class imports ``odeint_adjoint as odeint``, the adjoint solver (``adjoint=True``; Table 2's
        "NODE" column is the same with ``adjoint=False``, its memory column needs the stored activations)."""
        return cls(dim, preset, **{"adjoint": True, "times": "first_point", **overrides})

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
        if self.times == "first_point":
            return self._first_point(x, t0, t, odeint_adjoint if self.adjoint else odeint)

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

    def _first_point(self, x, t0, t, solve):
        """The authors' integration: the state (x, t0) over s in [0, t_1], t_1 = t[0] for every point."""
        d = x.shape[1]

        def f(s, state):                           # d(x, tau)/ds = (v(x, tau), 1)
            self.nfe += 1
            return torch.cat([self.velocity(state[:, :d], state[:, d:]), torch.ones_like(state[:, d:])], dim=1)

        if x.shape[0] == 0:
            return x
        span = torch.cat([t.new_zeros(1), t[0:1, 0]])
        if float(span[1]) == 0.0:                  # their t = 0 branch: the points as they are
            return x
        state = torch.cat([x, t0], dim=1)
        kw = {"rtol": self.rtol, "atol": self.atol, "method": self.method, "options": self.options}
        if self.adjoint:
            out = solve(f, state, span.detach(), adjoint_params=tuple(self.velocity.parameters()), **kw)
        else:
            out = solve(f, state, span, **kw)
        return out[1][:, :d]

    def inverse(self, y: torch.Tensor, t0, t) -> torch.Tensor:
        """Inverse of ``model(., t0, t)``: integrate back from t0 + t to t0, i.e. ``model(y, t0 + t, -t)``.

        With ``times="first_point"`` the forward call left every point at t0 + t_1 (the time column of the
        authors' output), so the way back starts there: ``model(y, t0 + t_1, -t)``, their
        ``model(model(x, t)["model_out"], -t)``.
        """
        y = self._check_x(y, "y")
        n = y.shape[0]
        t0, t = self._time(t0, n, "t0"), self._time(t, n, "t")
        if self.times == "first_point" and n:
            return self.forward(y, t0 + t[0:1], -t)
        return self.forward(y, t0 + t, -t)

    def extra_repr(self) -> str:
        v = self.velocity
        return (f"dim={self.dim}, width={v.width}, depth={len(v.hidden)}, activation={v.activation!r}, "
                f"method={self.method!r}, rtol={self.rtol:g}, atol={self.atol:g}, adjoint={self.adjoint}, "
                f"times={self.times!r}, "
                f"parameters={self.num_parameters():,}")
