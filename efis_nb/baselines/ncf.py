"""Neural Conjugate Flows (Bizzi et al. 2024): H^{-1}(exp(t A) H(x)), exactly a flow.

H is a static RealNVP and A an affine generator; every motion is conjugate to one affine flow.
"""
from __future__ import annotations

import itertools

import torch
from torch import nn

from efis_nb.baselines.backbone import _Backbone
from efis_nb.flow.coupling import AUTHORS_MASKS_3D, default_masks
from efis_nb.flow.efis_flow import coupling_layers, make_config
from efis_nb.surfaces.siren import siren_init_

__all__ = ['AUTHORS_STATIC_MASKS_3D', 'NCF_H', 'NeuralConjugateFlow']

#: The kept blocks of the authors' ``StatRealNVP`` (``src/models/StaticRealNVP.py``, ``archi=["full", 2, 2]``):
#: masks [1,0,1], [0,1,0], [0,1,1], [1,0,0], [1,1,0], [0,0,1] (1 = kept), i.e. xz; y; yz; x; xy; z, twice:
#: the order of their time-dependent RealNVP (:data:`efis_nb.flow.coupling.AUTHORS_MASKS_3D`).
AUTHORS_STATIC_MASKS_3D = AUTHORS_MASKS_3D
#: The two readings of H (:class:`NeuralConjugateFlow`, ``H``).
NCF_H = ("efis", "authors")


class _StaticCoupling(nn.Module):
    """The authors' static affine coupling (``Stat_Affine_Coupling_Sir``): u = m * x (m the 0/1 mask of the
    kept block, so the networks take all d coordinates, the changed ones zeroed: fan-in d), s = S(u),
    v = V(u) two SIRENs d -> width (x depth) -> d (w0 60 at the paper's size), y = m x + (1 - m)(x e^s + v).

    SIREN initialisation of every layer, the last included (:func:`efis_nb.surfaces.siren.siren_init_`, the
    authors' ``SIREN.reset_weights`` with torch's default biases): an untrained H is a random draw.
    """

    def __init__(self, dim, kept, width, depth, w0):
        super().__init__()
        mask = torch.zeros(dim)
        mask[list(kept)] = 1.0
        self.register_buffer("mask", mask)
        self.kept, self.w0 = tuple(kept), float(w0)
        sizes = [dim] + [width] * depth + [dim]
        self.s = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))
        self.v = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))
        siren_init_(self.s, self.w0)
        siren_init_(self.v, self.w0)

    def _net(self, layers, u):
        for lin in layers[:-1]:
            u = torch.sin(self.w0 * lin(u))
        return layers[-1](u)

    def forward(self, x):
        m = self.mask.to(x.dtype)
        u = x * m
        s, v = self._net(self.s, u), self._net(self.v, u)
        return m * x + (1 - m) * (x * torch.exp(s) + v)

    def inverse(self, y):
        m = self.mask.to(y.dtype)
        u = y * m
        s, v = self._net(self.s, u), self._net(self.v, u)
        return m * y + (1 - m) * ((y - v) * torch.exp(-s))


# ---------------------------------------------------------------------------------------------- NCF
class NeuralConjugateFlow(_Backbone):
    """Neural Conjugate Flow (Bizzi et al. 2024): phi((x, t0), t) = H^{-1}(exp(t A) H(x)).

    H is a static RealNVP (coupling layers without time: EFIS's layers with t held at 0, same masks, width,
    depth and SIREN networks), A = [[M, b], [0, 0]] the generator of an affine flow acting on homogeneous
    coordinates, as in the authors' ``NCF.py`` (``StatRealNVP`` + ``AffineFlow``, general linear M).
    exp((s + t) A) = exp(s A) exp(t A) makes it a flow exactly (up to the round-off of ``matrix_exp`` and of
    H, H^{-1}); it is time-homogeneous, so t0 is checked and ignored. The price is expressiveness: every
    trajectory is conjugate to one affine flow (Sec. 2).

    ``H="efis"`` (default, our reading): A starts at 0 and H's last layers at 0 (phi = id); :meth:`perturb_`
    randomises both. ``H="authors"`` (:meth:`authors`, their ``NCF.py``): H is their static RealNVP
    (:class:`_StaticCoupling`: SIRENs of fan-in d on the masked position, d outputs, no time input, their
    mask order :data:`AUTHORS_STATIC_MASKS_3D` in 3D, every layer SIREN-drawn) and A is drawn as theirs,
    M = xavier_normal(d x d) / (10 d), b ~ N(0, 1) / 10: an untrained NCF is a random draw, not the
    identity, and :meth:`perturb_` leaves it as it is (417,876 parameters at the paper's size in 3D,
    417,948 with the authors' 12 mask tensors of 3 entries counted twice: Table 2's count).

    Parameters
    ----------
    dim : int
    preset : str
        Flow preset of H (:data:`efis_nb.flow.efis_flow.PRESETS`).
    H : {"efis", "authors"}
        The reading of H and of the initialisation (above).
    **overrides
        ``n_layers``, ``width``, ``depth``, ``w0``, ``s_max``, ``masks``, ``siren_init`` as for EFISFlow
        (``H="authors"`` uses ``n_layers``, ``width``, ``depth``, ``w0`` and ``masks``).
    """

    def __init__(self, dim: int = 3, preset: str = "paper", *, H: str = "efis", **overrides):
        super().__init__()
        if H not in NCF_H:
            raise ValueError(f"H must be one of {NCF_H}, got {H!r}")
        self.config = make_config(dim, preset, **overrides)
        self.preset, self.h_style = preset, H
        c = self.config
        #: True when the untrained network is already the random draw Table 2 measures (nothing to perturb).
        self.authors_draw = H == "authors"
        if H == "efis":
            self.layers = coupling_layers(c)              # H: the couplings of EFIS, evaluated at t = 0
            self.M = nn.Parameter(torch.zeros(c.dim, c.dim))
            self.b = nn.Parameter(torch.zeros(c.dim))
        else:
            if c.masks is not None:
                masks = c.resolved_masks()
            elif c.dim == 3:
                masks = tuple(AUTHORS_STATIC_MASKS_3D[i % 6] for i in range(c.n_layers))
            else:
                masks = default_masks(c.dim, c.n_layers)
            self.layers = nn.ModuleList(_StaticCoupling(c.dim, kept, c.width, c.depth, c.w0) for kept in masks)
            M = nn.init.xavier_normal_(torch.randn(c.dim, c.dim)) / (10 * c.dim)
            self.M = nn.Parameter(M)
            self.b = nn.Parameter(torch.randn(c.dim) / 10)

    @classmethod
    def authors(cls, dim: int = 3, preset: str = "paper", **overrides) -> NeuralConjugateFlow:
        """The authors' NCF (``src/models/NCF.py``, ``NeuralConjugate.load_from_config``): ``H="authors"``."""
        return cls(dim, preset, H="authors", **overrides)

    @property
    def dim(self) -> int:
        return self.config.dim

    @torch.no_grad()
    def perturb_(self, scale: float = 0.1, generator: torch.Generator | None = None) -> NeuralConjugateFlow:
        """Randomise H's zero last layers (std ``scale / sqrt(width)``) and the generator, M ~ N(0, (scale/d)^2),
        b ~ N(0, scale^2), in place. With ``H="authors"`` the network is already the authors' random draw:
        returns ``self`` unchanged."""
        if self.authors_draw:
            return self
        for layer in self.layers:
            layer.perturb_(scale, generator)
        d = self.config.dim
        for p, std in ((self.M, scale / d), (self.b, scale)):
            p.copy_((torch.randn(p.shape, generator=generator, dtype=p.dtype) * std).to(p.device))
        return self

    def H(self, x: torch.Tensor) -> torch.Tensor:
        """The static conjugation H(x): (N, d) -> (N, d)."""
        if self.authors_draw:
            for layer in self.layers:
                x = layer(x)
            return x
        t = x.new_zeros(x.shape[0], 1)
        for layer in self.layers:
            x = layer(x, t)[0]
        return x

    def H_inv(self, y: torch.Tensor) -> torch.Tensor:
        """H^{-1}(y) in closed form: (N, d) -> (N, d)."""
        if self.authors_draw:
            for layer in reversed(self.layers):
                y = layer.inverse(y)
            return y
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
        return (f"dim={c.dim}, preset={self.preset!r}, H={self.h_style!r}, n_layers={c.n_layers}, width={c.width}, "
                f"depth={c.depth}, w0={c.w0}, generator='affine (general linear)', "
                f"parameters={self.num_parameters():,}")
