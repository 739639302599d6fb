"""EFISFlow: the explicit flow of the paper (Sec. 4, Eq. 1, 4, 7-9).

Contract (the tests in tests/test_flow.py check exactly these, in float64)
-------------------------------------------------------------------------
Notation: a space-time point p = (x, t0), x in R^d. psi_t is a stack of time-parameterised coupling
layers (efis_nb.flow.coupling), a diffeomorphism of R^d for every t. The flow is

    phi((x, t0), t) = ( psi_{t0+t}( psi_{t0}^{-1}(x) ), t0 + t )                    Eq. (4)

and satisfies, for all x, t0, s, t (Definition 1, Theorem 1), to floating-point precision:

    phi(p, 0) = p                                     (identity at t = 0)
    phi(phi(p, s), t) = phi(p, s + t)                 (group law)
    phi^{-1}(p, t) = phi(p, -t)                       (inverse)

psi_t itself need not be the identity at any t; only the composition is. (At initialisation psi_t is the
identity for every t, exactly, because the last layer of every s and v network is zero: training starts
from the identity flow without the authors' 500-step warm-up.)

Log-determinants: ``psi(x, t)`` returns log|det d psi_t/dx (x)| = sum over layers of sum_J s (Sec. 5.1);
``psi_inv(y, t)`` returns log|det d psi_t^{-1}/dy (y)|, which is minus the forward log-det at
x = psi_t^{-1}(y); ``phi(..., with_logdet=True)`` returns log|det d_x phi((x, t0), t)| = the inverse's
log-det at x plus the forward log-det at psi_{t0}^{-1}(x). All log-dets are natural logarithms, shape (N,).

Shapes: x (N, d); times t, t0 are python floats, 0-d tensors, or per-point tensors of shape (N,) or (N, 1).
All methods work on CPU or GPU, float32 or float64 (the flow follows its parameters' dtype/device; inputs
must match them) and are differentiable w.r.t. the inputs and the parameters.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from efis_nb.flow.coupling import MASK_ORDERS, TimeCoupling, default_masks, workspace


@dataclass(frozen=True)
class FlowConfig:
    """Architecture of an EFISFlow. Paper defaults (Sec. 4.2) are the ``paper`` preset.

    Attributes
    ----------
    dim : int             dimension d of space (>= 2).
    n_layers : int        number of coupling layers (paper: 12).
    width, depth : int    hidden width / number of hidden layers of each s and v MLP (paper: 128, 2).
    w0 : float            SIREN frequency (paper and authors' code: 60).
    s_max : float | None  bound of a soft clamp of the log-scale per layer (see efis_nb.flow.coupling); None
                          (default): none, as in the paper and the authors' code (measured not to matter).
    masks : tuple         kept blocks I per layer; None -> :func:`efis_nb.flow.coupling.default_masks` in the
                          order ``mask_order`` names.
    mask_order : str      3D layer order when ``masks`` is None (:data:`efis_nb.flow.coupling.MASK_ORDERS`):
                          ``"paper_text"``, Sec. 4.2's x; y; z; xy; yz; xz, or ``"authors"``, their code's
                          xz; y; yz; x; xy; z (``archi: [full, 2, 2]``). The paper preset follows the
                          authors; the others keep the order measured better (:data:`PRESETS`).
    siren_init : str      fan-in n of the SIREN first-layer bound U(-1/n, 1/n): ``"authors"`` (default):
                          n = d + 1 for every layer, as in the authors' code, whose networks take the masked
                          full position (d values) and t; ``"inputs"``: n = |I| + 1, the inputs our networks
                          really take (Sitzmann's rule applied to them; 2 or 3 in 3D instead of 4).
    """

    dim: int = 3
    n_layers: int = 12
    width: int = 128
    depth: int = 2
    w0: float = 60.0
    s_max: float | None = None
    masks: tuple | None = None
    siren_init: str = "authors"
    mask_order: str = "paper_text"

    def resolved_masks(self) -> tuple[tuple[int, ...], ...]:
        if self.masks is None:
            return default_masks(self.dim, self.n_layers, self.mask_order)
        masks = tuple(tuple(int(i) for i in m) for m in self.masks)
        if len(masks) != self.n_layers:
            raise ValueError(f"masks must give one kept block per layer: expected {self.n_layers}, "
                             f"got {len(masks)}")
        return masks


#: Flow presets. ``paper``: Sec. 4.2 (12 layers, 2 x 128, w0 = 60). In 3D this has 411,684 parameters,
#: against 421,302 in Table 2: each of our s and v networks takes (x_I, t) and returns |J| values, whereas
#: the authors' code feeds the masked full position (x with x_J zeroed, d inputs) and returns d values
#: masked to J. The extra weights multiply zeros or produce discarded outputs (9,252 of them in 3D, which
#: gives 420,936). Each of the authors' layers also holds two frozen mask tensors of d + 1 = 4 entries as
#: parameters, which a count over ``parameters()`` includes: 12 x 2 x 4 = 96 more, 421,032, Table 2's
#: 421,302 with two digits swapped (tests/test_flow.py rebuilds it). The maps the two can represent are
#: the same. ``laptop`` and ``ci`` are smaller flows for a 2-core CPU.
#:
#: Layer order (``mask_order``, issue 26 item 4, the paper's Fig. 23 right-hand ablation): ``paper`` follows
#: the authors' code (xz; y; yz; x; xy; z); ``laptop`` and ``ci`` keep the paper text's x; y; z; xy; yz; xz,
#: because the two orders measured the same and this one leaves every quoted laptop / ci number as it
#: was. Demo morph sphere -> rounded box, best total loss and forward Chamfer at t = 1: ci (100 steps),
#: seeds 0, 1, 2: paper text 0.631, 0.619, 0.755 and 9.72e-5, 9.69e-5, 9.85e-5; authors 0.714, 0.640,
#: 0.618 and 9.70e-5, 9.73e-5, 9.74e-5. laptop (200 steps, seed 0): paper text 0.521, 9.57e-5 (Hausdorff
#: 0.0221); authors 0.514, 9.43e-5 (0.0225). Every morph passed its verdict.
PRESETS = {
    "paper": {"n_layers": 12, "width": 128, "depth": 2, "w0": 60.0, "mask_order": "authors"},
    "laptop": {"n_layers": 6, "width": 64, "depth": 2, "w0": 30.0, "mask_order": "paper_text"},
    "ci": {"n_layers": 6, "width": 32, "depth": 2, "w0": 30.0, "mask_order": "paper_text"},
}


def make_config(dim: int = 3, preset: str = "paper", **overrides) -> FlowConfig:
    """A :class:`FlowConfig` from a preset name and keyword overrides (unknown keys are errors)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown flow preset {preset!r}; expected one of {sorted(PRESETS)}")
    valid = {f.name for f in dataclasses.fields(FlowConfig)} - {"dim"}
    unknown = set(overrides) - valid
    if unknown:
        raise TypeError(f"unknown EFISFlow option(s) {sorted(unknown)}; valid options: {sorted(valid)}")
    if overrides.get("masks") is not None:
        overrides["masks"] = tuple(tuple(int(i) for i in m) for m in overrides["masks"])
        overrides.setdefault("n_layers", len(overrides["masks"]))
    cfg = FlowConfig(dim=dim, **{**PRESETS[preset], **overrides})
    for name in ("dim", "n_layers", "width", "depth"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"EFISFlow option {name} must be an int, got {v!r} ({type(v).__name__})")
    if cfg.dim < 2:
        raise ValueError(f"EFISFlow needs dim >= 2, got dim={cfg.dim}")
    for name in ("n_layers", "width", "depth"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"EFISFlow option {name} must be >= 1, got {getattr(cfg, name)}")
    for name in ("w0", "s_max"):
        v = getattr(cfg, name)
        if name == "s_max" and v is None:          # no soft clamp of the log-scale (the default)
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v) \
                or not v > 0:
            raise ValueError(f"EFISFlow option {name} must be a finite number > 0, got {v!r}")
    cfg = dataclasses.replace(cfg, dim=int(cfg.dim), n_layers=int(cfg.n_layers), width=int(cfg.width),
                              depth=int(cfg.depth), w0=float(cfg.w0),
                              s_max=None if cfg.s_max is None else float(cfg.s_max))
    if cfg.mask_order not in MASK_ORDERS:
        raise ValueError(f"mask_order must be one of {MASK_ORDERS}, got {cfg.mask_order!r}")
    cfg.resolved_masks()  # validate now
    if cfg.siren_init not in ("authors", "inputs"):
        raise ValueError(f"siren_init must be 'authors' or 'inputs', got {cfg.siren_init!r}")
    return cfg


class FlowInputs(nn.Module):
    """Argument checks shared by EFISFlow and the baselines: points (N, d) and times, same conventions."""

    dim: int

    def num_parameters(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def _ref(self) -> torch.Tensor:
        return next(self.parameters())

    def _check_x(self, x, name="x") -> torch.Tensor:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor of shape (N, {self.dim}), got {type(x).__name__}")
        if x.dim() != 2 or x.shape[1] != self.dim:
            raise ValueError(f"{name} must have shape (N, {self.dim}) for this {self.dim}D {type(self).__name__}, "
                             f"got {tuple(x.shape)}")
        ref = self._ref()
        if x.dtype != ref.dtype or x.device != ref.device:
            raise TypeError(f"{name} has dtype {x.dtype} on {x.device}, but the {type(self).__name__}'s "
                            f"parameters are {ref.dtype} on {ref.device}: use model.to(x) or x.to(...)")
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or infinite values "
                             f"({int((~torch.isfinite(x)).any(dim=1).sum())} of {x.shape[0]} points)")
        return x

    def _time(self, t, n: int, name="t") -> torch.Tensor:
        """Times as an (N, 1) tensor: accepts floats, 0-d tensors, (N,) or (N, 1)."""
        ref = self._ref()
        t = torch.as_tensor(t, dtype=ref.dtype, device=ref.device)
        if t.dim() == 0:
            t = t.expand(n, 1)
        elif t.dim() == 1 and t.shape[0] == n:
            t = t[:, None]
        elif not (t.dim() == 2 and t.shape == (n, 1)):
            raise ValueError(f"{name} must be a scalar or have shape ({n},) or ({n}, 1) to match {n} points, "
                             f"got shape {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise ValueError(f"{name} contains NaN or infinite values")
        return t



def coupling_layers(c: FlowConfig) -> nn.ModuleList:
    """The coupling layers psi = L_K o ... o L_1 of a :class:`FlowConfig` (Eq. 7-8), one per kept block I
    of ``c.resolved_masks()``, with the SIREN first-layer bound that ``c.siren_init`` names."""
    fan_in = c.dim + 1 if c.siren_init == "authors" else None
    return nn.ModuleList(TimeCoupling(c.dim, kept, c.width, c.depth, c.w0, c.s_max, first_fan_in=fan_in)
                         for kept in c.resolved_masks())

class EFISFlow(FlowInputs):
    """Explicit flow phi((x, t0), t) = (psi_{t0+t}(psi_{t0}^{-1}(x)), t0 + t), Eq. (4).

    See the module docstring for the contract (identity, group law, inverse, log-det conventions).

    Parameters
    ----------
    dim : int
        Dimension d of space (2 and 3 in the notebooks; any d >= 2 works).
    preset : str
        ``"paper"`` (Sec. 4.2), ``"laptop"`` or ``"ci"``; see :data:`PRESETS`.
    **overrides
        Any :class:`FlowConfig` field: ``n_layers``, ``width``, ``depth``, ``w0``, ``s_max``, ``masks``.

    Examples
    --------
    >>> flow = EFISFlow(dim=3, preset="paper")
    >>> x = torch.rand(5, 3) * 2 - 1
    >>> y = flow(x, 0.0, 1.0)                     # phi((x, 0), 1), shape (5, 3)
    """

    #: Points per pass when evaluating without autograd (``torch.no_grad()``): any number of points then
    #: runs in bounded memory, with the same results (None: one pass). With autograd on, the graph of all
    #: points is kept for the backward pass: split large inputs yourself (an out-of-memory error says so).
    eval_chunk: int | None = 1 << 17

    def __init__(self, dim: int = 3, preset: str = "paper", **overrides):
        super().__init__()
        self.config = make_config(dim, preset, **overrides)
        self.preset = preset
        self.layers = coupling_layers(self.config)

    @classmethod
    def from_config(cls, config: FlowConfig | dict) -> "EFISFlow":
        """Rebuild a flow from a :class:`FlowConfig` (or its ``dataclasses.asdict``)."""
        d = dataclasses.asdict(config) if isinstance(config, FlowConfig) else dict(config)
        d.setdefault("mask_order", "paper_text")      # configs saved before the option: built in that order
        dim = d.pop("dim")
        return cls(dim=dim, preset="paper", **d)

    @property
    def dim(self) -> int:
        return self.config.dim

    @torch.no_grad()
    def perturb_(self, scale: float = 0.1, generator: torch.Generator | None = None) -> "EFISFlow":
        """Randomise the zero-initialised last layers (std ``scale / sqrt(width)``), in place.

        After this the flow really deforms space (psi_t != id), which is what checks of the group law,
        inverse and log-det need: on the identity initialisation they would pass trivially.
        """
        for layer in self.layers:
            layer.perturb_(scale, generator)
        return self

    # ------------------------------------------------------------------ psi_t and its inverse
    def psi(self, x: torch.Tensor, t) -> tuple[torch.Tensor, torch.Tensor]:
        """psi_t(x) and log|det d psi_t/dx|: x (N, d), t scalar/(N,)/(N, 1) -> ((N, d), (N,))."""
        x = self._check_x(x)
        return self._pass(self._psi, x, self._time(t, x.shape[0]))

    def psi_inv(self, y: torch.Tensor, t) -> tuple[torch.Tensor, torch.Tensor]:
        """psi_t^{-1}(y) (Eq. 9 per layer) and log|det d psi_t^{-1}/dy|: ((N, d), (N,))."""
        y = self._check_x(y, "y")
        return self._pass(self._psi_inv, y, self._time(t, y.shape[0]))

    def _phi(self, x, t0, t):
        z, ld_inv = self._psi_inv(x, t0)
        y, ld = self._psi(z, t0 + t)
        return y, ld_inv + ld

    def _pass(self, fn, x, *times):
        """``fn(x, *times)`` in chunks of :attr:`eval_chunk` points without autograd; with autograd, an
        out-of-memory error that says how to avoid it."""
        n, c = x.shape[0], self.eval_chunk
        if not torch.is_grad_enabled() and c is not None and n > c:
            parts = [fn(x[s:s + c], *(t[s:s + c] for t in times)) for s in range(0, n, c)]
            return tuple(torch.cat(p) for p in zip(*parts))
        try:
            return fn(x, *times)
        except RuntimeError as e:   # torch.OutOfMemoryError (GPU) is a RuntimeError too
            if not torch.is_grad_enabled() or "memory" not in str(e).lower():
                raise
            raise MemoryError(f"EFISFlow on {n} points with autograd on ran out of memory ({str(e)[:160]}): "
                              f"evaluate under torch.no_grad() (then in chunks of eval_chunk = {c} points "
                              "automatically), or split the points into chunks yourself") from e

    def _psi(self, x, t):
        logdet = x.new_zeros(x.shape[0])
        ws = workspace(self.layers, x)          # without autograd: two activation buffers for all layers
        for layer in self.layers:
            x, ld, _ = layer(x, t, ws=ws)
            logdet = logdet + ld
        return x, logdet

    def _psi_inv(self, y, t):
        logdet = y.new_zeros(y.shape[0])
        ws = workspace(self.layers, y)
        for layer in reversed(self.layers):
            y, ld, _ = layer.inverse(y, t, ws=ws)
            logdet = logdet + ld
        return y, logdet

    # ------------------------------------------------------------------ the flow phi
    def phi(self, x: torch.Tensor, t0, t, with_logdet: bool = False):
        """Spatial part of phi((x, t0), t) = psi_{t0+t}(psi_{t0}^{-1}(x)), Eq. (4).

        Returns y (N, d), or (y, logdet) with logdet = log|det d_x phi| (N,) when ``with_logdet``.
        """
        x = self._check_x(x)
        n = x.shape[0]
        t0, t = self._time(t0, n, "t0"), self._time(t, n, "t")
        y, logdet = self._pass(self._phi, x, t0, t)
        return (y, logdet) if with_logdet else y

    def forward(self, x: torch.Tensor, t0, t) -> torch.Tensor:
        """``flow(x, t0, t)``: the spatial part of phi((x, t0), t), shape (N, d). See :meth:`phi`."""
        return self.phi(x, t0, t)

    # ------------------------------------------------------------------ derivatives of psi_t
    def psi_derivatives(self, x: torch.Tensor, t, with_dt: bool = True):
        """psi_t(x) with its log-det, spatial Jacobian and time derivative, in one forward-mode pass.

        Tangents along the d spatial directions and the time direction are pushed through every
        coupling layer with the chain rule (see efis_nb.flow.coupling): per hidden layer this costs one or two
        extra matrix products of the hidden size, with no finite differences and no reverse passes. The
        result stays differentiable w.r.t. the parameters (the losses Eq. 15-17 train through it).
        ``with_dt=False`` leaves the time direction out (``dy_dt`` is then None), which makes the
        x; y; z layers' Jacobians one product instead of two (the Neumann term needs only J).

        Returns
        -------
        y : (N, d)          psi_t(x)
        logdet : (N,)       log|det d psi_t/dx|
        J : (N, d, d)       J[n, i, j] = d psi_t(x_n)_i / d x_j
        dy_dt : (N, d)      d psi_t(x) / dt (None with ``with_dt=False``)
        """
        x = self._check_x(x)
        n, d = x.shape
        t = self._time(t, n)
        if n == 0:   # an empty batch: empty results of the documented shapes (as flow(x) gives)
            return x.clone(), x.new_zeros(0), x.new_zeros(0, d, d), (x.new_zeros(0, d) if with_dt else None)
        D = d + 1 if with_dt else d
        tangents = torch.eye(D, d, dtype=x.dtype, device=x.device)[:, None, :].expand(D, n, d)
        dt = None
        if with_dt:
            dt = torch.zeros(D, 1, 1, dtype=x.dtype, device=x.device)
            dt[d] = 1.0
            dt = dt.expand(D, n, 1)
        logdet = x.new_zeros(n)
        y = x
        for layer in self.layers:
            y, ld, tangents = layer(y, t, tangents, dt)
            logdet = logdet + ld
        J = tangents[:d].permute(1, 2, 0)          # (N, d_out, d_in)
        return y, logdet, J, (tangents[d] if with_dt else None)

    def psi_inv_derivatives(self, y: torch.Tensor, t):
        """psi_t^{-1}(y) with its log-det and spatial Jacobian, in one forward-mode pass.

        The same tangent propagation as :meth:`psi_derivatives`, through the inverse layers (Eq. 9).
        J_inv = d psi_t^{-1}/dy at y is the inverse of J_psi_t at x = psi_t^{-1}(y), obtained without a
        solve. With t = t0 it gives the Jacobian of the flow, d phi((y, t0), s)/dy = J_psi_{t0+s}(x) J_inv,
        which is how the Neumann term (Eq. 12) gets its gradients without a double backward.

        Returns
        -------
        x : (N, d)          psi_t^{-1}(y)
        logdet : (N,)       log|det d psi_t^{-1}/dy|
        J_inv : (N, d, d)   J_inv[n, i, j] = d psi_t^{-1}(y_n)_i / d y_j
        """
        y = self._check_x(y, "y")
        n, d = y.shape
        t = self._time(t, n)
        if n == 0:
            return y.clone(), y.new_zeros(0), y.new_zeros(0, d, d)
        tangents = torch.eye(d, dtype=y.dtype, device=y.device)[:, None, :].expand(d, n, d)
        logdet = y.new_zeros(n)
        x = y
        for layer in reversed(self.layers):
            x, ld, tangents = layer.inverse(x, t, tangents)           # t fixed: spatial directions only
            logdet = logdet + ld
        return x, logdet, tangents.permute(1, 2, 0)

    def jacobian(self, x: torch.Tensor, t) -> torch.Tensor:
        """Spatial Jacobian of psi_t at x, (N, d, d), J[n, i, j] = d psi_t(x_n)_i / d x_j."""
        return self.psi_derivatives(x, t, with_dt=False)[2]

    def dpsi_dt(self, x: torch.Tensor, t) -> torch.Tensor:
        """d psi_t(x) / dt at fixed x, (N, d) (forward mode in t alone)."""
        x = self._check_x(x)
        n, d = x.shape
        t = self._time(t, n)
        if n == 0:
            return x.new_zeros(0, d)
        tangents = x.new_zeros(1, n, d)
        dt = x.new_ones(1, n, 1)
        y = x
        for layer in self.layers:
            y, _, tangents = layer(y, t, tangents, dt)
        return tangents[0]

    def extra_repr(self) -> str:
        c = self.config
        return (f"dim={c.dim}, preset={self.preset!r}, n_layers={c.n_layers}, width={c.width}, "
                f"depth={c.depth}, w0={c.w0}, parameters={self.num_parameters():,}")
