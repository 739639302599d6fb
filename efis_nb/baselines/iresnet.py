"""Invertible-ResNet backbone (Behrmann et al. 2019) in the EFIS construction of Eq. (4).

psi_t is a stack of residual blocks x + g_k(x, t) with Lip(g_k) < 1 (spectral normalisation); psi_t is
exact and psi_t^{-1} a fixed-point iteration per block, so E_inv and E_group equal the fixed-point error.
"""
from __future__ import annotations

import contextlib
import itertools
import math

import torch
from torch import nn
from torch.nn.utils import parametrize
from torch.nn.utils.parametrizations import spectral_norm

from efis_nb.baselines.backbone import _Backbone, _closest_width, _efis_parameters
from efis_nb.flow.efis_flow import make_config

__all__ = ['POWER_ITERATIONS', 'IResNetFlow']


# ---------------------------------------------------------------------------------------------- iResNet
class _ResidualBlock(nn.Module):
    """x -> x + g(x, t), g(x, t) = c tanh(gamma) MLP_sn(x, t), Lip_x(g) <= c |tanh(gamma)| < 1.

    Without the gain (``gain=False``, the authors' block): g(x, t) = c MLP_sn(x, t), Lip_x(g) <= c, and the
    block is a random draw, not the identity.

    Every linear layer of the MLP is spectrally normalised (``torch.nn.utils.parametrizations.spectral_norm``:
    W / sigma(W), sigma by power iteration) and the activations (ELU or tanh) are 1-Lipschitz, so the MLP
    is 1-Lipschitz in (x, t), hence in x. The gain gamma starts at 0 (the block is the identity, like EFIS's
    zero last layers; a zero *weight* cannot be spectrally normalised).

    With ``pos_enc_freq`` = F > 0 the MLP first sees the authors' Lipschitz-bounded positional encoding of
    u = (x, t) (their ``LipBoundedPosEnc``): [sin(c_k u) / c_k, cos(c_k u) / c_k (k < F), u] / sqrt(2F + 1),
    c_k = 2^k pi, which is 1-Lipschitz too.
    """

    def __init__(self, dim, width, depth, coeff, activation, pos_enc_freq=0, gain=True):
        super().__init__()
        if activation not in ("elu", "tanh"):
            raise ValueError(f"activation must be 'elu' or 'tanh', got {activation!r}")
        self.coeff, self.activation, self.pos_enc_freq = float(coeff), activation, int(pos_enc_freq)
        self.register_buffer("_freq", (2.0 ** torch.arange(self.pos_enc_freq)) * math.pi, persistent=False)
        sizes = [(dim + 1) * (2 * self.pos_enc_freq + 1)] + [width] * depth + [dim]
        self.linears = nn.ModuleList(spectral_norm(nn.Linear(a, b)) for a, b in itertools.pairwise(sizes))
        self.gain = nn.Parameter(torch.zeros(())) if gain else None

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
        factor = self.coeff if self.gain is None else self.coeff * torch.tanh(self.gain)
        return factor * self.linears[-1](h)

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
        """c |tanh(gamma)| prod_l ||W_l||_2 (c prod_l ||W_l||_2 without the gain) with exact (SVD) spectral
        norms of the normalised weights (in training mode, reading them advances a per-call power iteration)."""
        bound = self.coeff * (1.0 if self.gain is None else abs(math.tanh(float(self.gain))))
        for lin in self.linears:
            bound *= float(torch.linalg.matrix_norm(lin.weight, ord=2))
        return bound


def _iresnet_parameters(dim: int, width: int, depth: int, n_blocks: int, pos_enc_freq: int = 0,
                        gain: bool = True) -> int:
    n_in = (dim + 1) * (2 * pos_enc_freq + 1)
    return n_blocks * ((n_in + 1) * width + (depth - 1) * (width * width + width) + width * dim + dim + int(gain))


#: How the spectral norms' power iteration runs (:class:`IResNetFlow`, ``power_iteration``).
POWER_ITERATIONS = ("cached", "per_call")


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
    gain : bool
        True (default, our reading): each residual is multiplied by tanh(gamma_k), gamma_k = 0 at the start,
        so the flow starts at the identity like EFIS and :meth:`perturb_` draws the gains. False (the
        authors' blocks, ``src/models/iResNet.py``): no gain, g_k = c MLP_sn, an untrained random draw with
        Lip(g_k) up to c (the fixed point converges slowly when it is near 1: Table 2's iResNet errors).
    power_iteration : {"cached", "per_call"}
        ``"cached"`` (default): the power-iteration vectors are set to the exact top singular vectors at
        construction (:meth:`refresh_spectral_norms_`) and each public call evaluates the normalised
        weights once (``parametrize.cached``), so psi_t and its fixed-point inverse see the same weights
        and Lip(g_k) <= c holds exactly. ``"per_call"`` (the authors': ``nn.utils.spectral_norm`` with its
        default one power iteration, a forward hook): u, v start as random unit vectors, and in training
        mode every evaluation of a layer advances the power iteration by one step, inside the fixed-point
        loop too, so sigma is underestimated at first (Lip(g_k) can exceed c) and the weights change from
        one iteration to the next. (torch's parametrisation does u <- W v / |.|, then v <- W^T u / |.| per
        step, the legacy hook v first; either is one step from a random start.)

    Attributes
    ----------
    fixed_point_iterations : list of int
        Iterations used per block by the last psi^{-1} evaluation (the last one of a ``forward`` call).

    Notes
    -----
    In training mode ``spectral_norm`` does one power iteration per weight evaluation; with
    ``power_iteration="cached"`` every public call here evaluates the weights once
    (``torch.nn.utils.parametrize.cached``), so psi_t and its fixed-point inverse see the same normalised
    weights; with ``"per_call"`` (the authors') every layer evaluation does its own.
    """

    def __init__(self, dim: int = 3, preset: str = "paper", *, n_blocks: int | None = None,
                 width: int | None = None, depth: int | None = None, coeff: float = 0.9, n_iter: int = 100,
                 tol: float | None = None, activation: str = "elu", pos_enc_freq: int = 0, gain: bool = True,
                 power_iteration: str = "cached"):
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
        if power_iteration not in POWER_ITERATIONS:
            raise ValueError(f"power_iteration must be one of {POWER_ITERATIONS}, got {power_iteration!r}")
        self._dim, self.preset = int(dim), preset
        cfg = make_config(self._dim, preset) if (n_blocks is None or depth is None or width is None) else None
        n_blocks = cfg.n_layers if n_blocks is None else int(n_blocks)
        depth = cfg.depth if depth is None else int(depth)
        if n_blocks < 1 or depth < 1:
            raise ValueError(f"n_blocks and depth must be >= 1, got n_blocks={n_blocks}, depth={depth}")
        if width is None:
            target = _efis_parameters(self._dim, preset)
            width = _closest_width(lambda w: _iresnet_parameters(self._dim, w, depth, n_blocks, pos_enc_freq,
                                                                 bool(gain)), target)
        self.blocks = nn.ModuleList(_ResidualBlock(self._dim, int(width), depth, coeff, activation, pos_enc_freq,
                                                   bool(gain)) for _ in range(n_blocks))
        self.gain, self.power_iteration = bool(gain), power_iteration
        #: True when the untrained network is already the random draw Table 2 measures (no gain to perturb).
        self.authors_draw = not self.gain
        self.pos_enc_freq = int(pos_enc_freq)
        self.width, self.depth, self.coeff = int(width), depth, float(coeff)
        self.n_iter, self.tol = int(n_iter), tol
        self.fixed_point_iterations: list[int] = []
        if power_iteration == "cached":
            self.refresh_spectral_norms_()
        else:
            self._random_power_vectors_()

    @classmethod
    def authors(cls, dim: int = 3, preset: str = "paper", **overrides) -> IResNetFlow:
        """The authors' iResNet (``src/models/iResNet.py``): 6 blocks, MLPs of two hidden layers (width 256
        at the paper preset, else matched to EFIS's parameter count), ELU, the Lipschitz-bounded positional
        encoding with 5 frequencies, spectral norm without coefficient and without our gain factor
        (``gain=False``: the untrained network is a random draw, as theirs), one power iteration per layer
        evaluation from random vectors (``power_iteration="per_call"``, ``nn.utils.spectral_norm``'s
        default), and 15 fixed-point iterations per block, no tolerance (``tol=0``: always exactly 15).
        468,498 parameters in 3D (Table 2 lists 407,862)."""
        kw = {"n_blocks": 6, "depth": 2, "pos_enc_freq": 5, "n_iter": 15, "tol": 0.0, "coeff": 1.0, "gain": False,
              "power_iteration": "per_call", "width": 256 if preset == "paper" else None}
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

    @torch.no_grad()
    def _random_power_vectors_(self) -> IResNetFlow:
        """Start every power iteration from random unit vectors u, v (torch's global generator), as the
        legacy ``nn.utils.spectral_norm`` does (the parametrisation's 15 iterations at registration undone)."""
        for block in self.blocks:
            for lin in block.linears:
                sn = lin.parametrizations.weight[0]
                for buf in (sn._u, sn._v):
                    buf.copy_(nn.functional.normalize(torch.randn(buf.shape, dtype=buf.dtype), dim=0).to(buf.device))
        return self

    def _weights(self):
        """The context of one public call: the normalised weights evaluated once (``"cached"``) or at every
        layer evaluation (``"per_call"``)."""
        return parametrize.cached() if self.power_iteration == "cached" else contextlib.nullcontext()

    def _tol(self, dtype) -> float:
        return 10.0 * torch.finfo(dtype).eps if self.tol is None else float(self.tol)

    @torch.no_grad()
    def perturb_(self, scale: float = 0.5, generator: torch.Generator | None = None) -> IResNetFlow:
        """Draw the block gains gamma ~ N(0, scale^2) (they start at 0, psi_t = id), in place.

        Each residual then has Lip(g_k) <= coeff |tanh(gamma_k)| < coeff. Without gains (``gain=False``, the
        authors' blocks) the network is already its random draw and there is nothing to perturb: returns
        ``self`` unchanged (:func:`efis_nb.baselines.table2.similar_size_models` does not call it then).
        """
        if not self.gain:
            return self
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
        with self._weights():
            return self._psi(x, self._time(t, x.shape[0]))

    def psi_inv(self, y: torch.Tensor, t) -> torch.Tensor:
        """psi_t^{-1}(y) by fixed-point iterations: (N, d) -> (N, d)."""
        y = self._check_x(y, "y")
        with self._weights():
            return self._psi_inv(y, self._time(t, y.shape[0]))

    def forward(self, x: torch.Tensor, t0, t) -> torch.Tensor:
        """phi((x, t0), t) = psi_{t0+t}(psi_{t0}^{-1}(x)), Eq. (4): (N, d) -> (N, d)."""
        x = self._check_x(x)
        n = x.shape[0]
        t0, t = self._time(t0, n, "t0"), self._time(t, n, "t")
        with self._weights():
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
                f"gain={self.gain}, power_iteration={self.power_iteration!r}, "
                f"parameters={self.num_parameters():,}")
