"""Neural Conjugate Flows (Bizzi et al. 2024): H^{-1}(exp(t A) H(x)), exactly a flow.

H is a static RealNVP and A an affine generator; every motion is conjugate to one affine flow.
"""
from __future__ import annotations

import torch
from torch import nn

from efis_nb.baselines.backbone import _Backbone
from efis_nb.flow.efis_flow import coupling_layers, make_config

__all__ = ['NeuralConjugateFlow']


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
        Flow preset of H (:data:`efis_nb.flow.efis_flow.PRESETS`).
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
