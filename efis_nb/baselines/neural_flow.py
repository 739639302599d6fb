"""Neural Flows (Bilos et al. 2021; paper App. E, Eq. A10): coupling layers scaled by u(t).

F(x, t) has log-scales and translations multiplied by u(t) = t (``time_embedding="tanh"``: tanh(alpha t)),
so F(x, 0) = x. Evaluated like EFIS, phi((x, t0), t) = F(F^{-1}(x, t0), t0 + t) is a flow by
construction; ``evaluation="trajectory"`` is F(x, t) itself, with no group law (Bizzi et al. 2024).
"""
from __future__ import annotations

import torch
from torch import nn

from efis_nb.baselines.backbone import _Backbone
from efis_nb.flow.coupling import TimeCoupling
from efis_nb.flow.efis_flow import make_config

__all__ = ['NeuralFlow']


# ---------------------------------------------------------------------------------------------- Neural Flow
#: Time embeddings u(t) of a Neural Flow layer (both vanish at t = 0, so F(x, 0) = x).
NF_TIME_EMBEDDINGS = ("linear", "tanh")
#: How a Neural Flow is evaluated as phi((x, t0), t) (see :class:`NeuralFlow`).
NF_EVALUATIONS = ("flow", "trajectory")


class _NeuralFlowCoupling(TimeCoupling):
    """One layer of Eq. (A10): y_I = x_I, y_J = exp(u(t) s(x_I, t)) x_J + u(t) v(x_I, t).

    The networks s, v (two SIRENs evaluated together) and their initialisation are those of
    :class:`efis_nb.flow.coupling.TimeCoupling`. The time embedding, u(0) = 0 in both cases:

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
        Flow preset of :data:`efis_nb.flow.efis_flow.PRESETS` (``paper``, ``laptop``, ``ci``).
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

    # psi-interface, so that efis_nb.losses.terms can train a Neural Flow with the paper's losses (Sec. 6.1,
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
