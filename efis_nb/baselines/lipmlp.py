"""LipMLP (Liu et al. 2022, "Learning smooth neural functions via Lipschitz regularization"): a morph as
one space-time network f(x, t) with Lipschitz-bounded layers.

The method (as the authors' 2D interpolation demo has it, jaxgptoolbox ``demos/lipschitz_mlp``, read for this)
----------------------------------------------------------------------------------------------------------
Layers y_{i+1} = sigma(W^_i y_i + b_i), y_0 = (x, t), sigma = ReLU, no activation after the last layer,
with their weight normalisation (for the l-infinity operator norm)

    W^_i = normalization(W_i, softplus(c_i)),   row j of W^_i = W_i[j] * min(1, softplus(c_i) / sum_k |W_i[j, k]|)

so that ||W^_i||_inf <= softplus(c_i) and Lip(f) <= prod_i softplus(c_i) (ReLU is 1-Lipschitz). Each
layer has one trainable bound c_i, initialised to the largest absolute row sum of its initial W_i.
The interpolation loss (the latent code is the time, t in {0, 1}):

    L = mean_x (f(x, 0) - g0(x))^2 + mean_x (f(x, 1) - g1(x))^2 + alpha prod_i softplus(c_i)

on a fresh uniform batch of points x per step; the intermediate shapes are the zero sets of f(., t),
0 < t < 1, which only the Lipschitz term shapes. There are no trajectories (the method has no map).

The authors' settings (demo): 5 hidden layers of 64, ReLU, W ~ N(0, 2 / fan_in), b = 0, Adam at 1e-4,
200,000 steps of 512 points, alpha = 1e-6. The ``paper`` preset uses these.

Deliberate differences, each an option of :func:`build_lipmlp` / ``fit_peer("lipmlp", ..., options=...)``
--------------------------------------------------------------------------------------------------
* ``box`` (default 1.0): points uniform in [-1, 1]^d, the package's frame; the demo draws them in the unit
  square [0, 1]^2, where its SDFs live.
* ``hidden``/``layers`` and the training length: at the ``ci`` and ``laptop`` presets the network is
  smaller and trained with the preset's steps, batch and learning rate (a few hundred steps at 1e-3
  instead of 200,000 at 1e-4), so that it trains in seconds beside EFIS; ``paper`` is theirs.
* ``alpha`` (default 1e-6, theirs). At a few hundred steps the Lipschitz term barely acts; raise it to
  see the smoothing.
* Adam as the package's :class:`efis_nb.training.trainer.Trainer` runs it (best weights kept, guards),
  without EFIS's schedule, weight decay or gradient clipping (the authors' plain Adam).
"""
from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn

from efis_nb.morphing.fields import SpaceTimeField

__all__ = ["LIPMLP_PRESETS", "LipMLPField", "LipschitzLinear", "build_lipmlp", "lipmlp_loss"]

#: Network and loss settings per preset (``paper``: the authors' demo).
LIPMLP_PRESETS = {
    "paper": {"hidden": 64, "layers": 5, "alpha": 1e-6, "box": 1.0},
    "laptop": {"hidden": 64, "layers": 4, "alpha": 1e-6, "box": 1.0},
    "ci": {"hidden": 32, "layers": 3, "alpha": 1e-6, "box": 1.0},
}


class LipschitzLinear(nn.Module):
    """y = W^ x + b with W^ = normalization(W, softplus(c)) (Liu et al.): ||W^||_inf <= softplus(c).

    Parameters
    ----------
    n_in, n_out : int
    generator : torch.Generator, optional, for W ~ N(0, 2 / n_in) (the authors' initialisation; b = 0,
        c = max_j sum_k |W[j, k]|)
    """

    def __init__(self, n_in: int, n_out: int, generator: torch.Generator | None = None):
        super().__init__()
        w = torch.randn(n_out, n_in, generator=generator) * math.sqrt(2.0 / n_in)
        self.weight = nn.Parameter(w)
        self.bias = nn.Parameter(torch.zeros(n_out))
        self.c = nn.Parameter(w.abs().sum(1).max().reshape(1))

    def lipschitz_bound(self) -> torch.Tensor:
        """softplus(c), the layer's bound on ||W^||_inf: a (1,) tensor."""
        return F.softplus(self.c)

    def normalised_weight(self) -> torch.Tensor:
        """W^ (n_out, n_in): each row scaled by min(1, softplus(c) / its absolute sum)."""
        scale = torch.clamp(self.lipschitz_bound() / self.weight.abs().sum(1), max=1.0)
        return self.weight * scale[:, None]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.normalised_weight(), self.bias)


class LipMLPField(SpaceTimeField):
    """f(x, t) = LipMLP((x, t)): a :class:`~efis_nb.morphing.fields.SpaceTimeField` (``field(x, t)``,
    ``field.at(t)``), x (N, d), t scalar or (N,) / (N, 1) -> (N,).

    Parameters
    ----------
    dim : d (2 or 3)
    hidden, layers : width and number of hidden layers (authors: 64, 5)
    activation : ``"relu"`` (the authors') or ``"tanh"``
    generator : torch.Generator for the initialisation (see :class:`LipschitzLinear`)
    """

    def __init__(self, dim: int, hidden: int = 64, layers: int = 5, activation: str = "relu",
                 generator: torch.Generator | None = None):
        super().__init__()
        if activation not in ("relu", "tanh"):
            raise ValueError(f"activation must be 'relu' (the authors') or 'tanh', got {activation!r}")
        for name, v in (("dim", dim), ("hidden", hidden), ("layers", layers)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"LipMLPField: {name} must be a positive int, got {v!r}")
        self.dim, self.activation = int(dim), activation
        sizes = [self.dim + 1] + [int(hidden)] * int(layers) + [1]
        self.linears = nn.ModuleList(LipschitzLinear(a, b, generator) for a, b in itertools.pairwise(sizes))

    def lipschitz_bound(self) -> torch.Tensor:
        """prod_i softplus(c_i): the bound on Lip(f) that the regulariser minimises (0-d tensor)."""
        out = self.linears[0].lipschitz_bound()
        for lin in self.linears[1:]:
            out = out * lin.lipschitz_bound()
        return out[0]

    def forward(self, x: torch.Tensor, t) -> torch.Tensor:
        _check_points(x, self.dim, "LipMLPField")
        h = torch.cat([x, _time_column(t, x)], dim=1)
        act = torch.relu if self.activation == "relu" else torch.tanh
        for lin in self.linears[:-1]:
            h = act(lin(h))
        return self.linears[-1](h)[:, 0]

    def extra_repr(self) -> str:
        return f"dim={self.dim}, activation={self.activation!r}"


def lipmlp_loss(field: LipMLPField, g0, g1, x: torch.Tensor, alpha: float):
    """L = mean (f(x, 0) - g0(x))^2 + mean (f(x, 1) - g1(x))^2 + alpha prod softplus(c_i) (Liu et al.).

    Returns (total, terms) with terms ``fit0``, ``fit1``, ``lipschitz`` (the bound, unweighted)."""
    with torch.no_grad():
        y0, y1 = g0(x), g1(x)
    fit0 = (field(x, 0.0) - y0).pow(2).mean()
    fit1 = (field(x, 1.0) - y1).pow(2).mean()
    lip = field.lipschitz_bound()
    return fit0 + fit1 + alpha * lip, {"fit0": fit0, "fit1": fit1, "lipschitz": lip}


def build_lipmlp(dim: int, g0, g1, cfg, *, preset: str = "laptop", hidden: int | None = None,
                 layers: int | None = None, alpha: float | None = None, box: float | None = None,
                 activation: str = "relu"):
    """The LipMLP field (initialised from ``cfg.seed``) and its loss closure for the Trainer.

    Parameters
    ----------
    dim : d
    g0, g1 : implicits of S0 and S1 on the training device
    cfg : TrainConfig (``batch_size`` points per step; ``dtype``, ``device``)
    preset : key of :data:`LIPMLP_PRESETS` for the defaults of hidden, layers, alpha, box
    hidden, layers, alpha, box, activation : see the module docstring

    Returns
    -------
    (field, loss_fn, options) with ``loss_fn(model, step, generator) -> (total, terms)`` and the
    resolved options (a dict).
    """
    from efis_nb.training.settings import _DTYPES

    base = LIPMLP_PRESETS[preset]
    opts = {"hidden": base["hidden"] if hidden is None else hidden, "layers": base["layers"] if layers is None else layers,
                "alpha": base["alpha"] if alpha is None else alpha, "box": base["box"] if box is None else box,
                "activation": activation}
    if isinstance(opts["alpha"], bool) or not (isinstance(opts["alpha"], (int, float)) and opts["alpha"] >= 0
                                              and math.isfinite(opts["alpha"])):
        raise ValueError(f"LipMLP: alpha must be a finite number >= 0, got {opts['alpha']!r}")
    if isinstance(opts["box"], bool) or not (isinstance(opts["box"], (int, float)) and opts["box"] > 0):
        raise ValueError(f"LipMLP: box must be a positive number (half-width of the sampling box), got {opts['box']!r}")
    gen = torch.Generator().manual_seed(cfg.seed)
    field = LipMLPField(dim, opts["hidden"], opts["layers"], activation, generator=gen)
    dtype, alpha, box = _DTYPES[cfg.dtype], float(opts["alpha"]), float(opts["box"])

    def loss_fn(model, step, generator):
        x = (torch.rand(cfg.batch_size, dim, generator=generator, dtype=dtype) * 2 - 1) * box
        ref = next(model.parameters())
        return lipmlp_loss(model, g0, g1, x.to(ref.device), alpha)

    return field, loss_fn, opts


def _check_points(x, dim: int, who: str) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim != 2 or x.shape[1] != dim:
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{who}: points must be a ({'N'}, {dim}) tensor, got {got}")


def _time_column(t, x: torch.Tensor) -> torch.Tensor:
    """Times as an (N, 1) column in x's dtype and device: float, 0-d, (N,) or (N, 1)."""
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
    n = x.shape[0]
    if t.dim() == 0:
        return t.expand(n, 1)
    if t.dim() == 1 and t.shape[0] == n:
        return t[:, None]
    if t.dim() == 2 and t.shape == (n, 1):
        return t
    raise ValueError(f"t must be a scalar or have shape ({n},) or ({n}, 1), got {tuple(t.shape)}")
