"""NISE (Novello et al. 2023, "Neural implicit surface evolution"): a morph as one space-time SIREN f(x, s)
trained with the level-set equation and NISE's interpolation velocity, the vanilla version the EFIS
paper compares with (Fig. 6, Tables 1 and 4).

The method (as the authors' released code has it, ``nise/loss.py``, ``LossMorphingNI``, read for this;
NISE's own time s)
-------------------------------------------------------------------------------------------------
A SIREN f(x, s) on space-time, s in [s0, s1] = [-1, 1] (their morphing configs put S0 at s = -1 and
S1 at s = 1; here t = (s + 1) / 2, so ``field(x, t)`` = f(x, 2 t - 1)). The level-set equation (LSE)

    df/ds + <V, grad_x f> = 0                                                              (LSE)

says that the level sets of f move with the velocity V. NISE's interpolation velocity moves each level
set along its normal towards the target's, faster where f is far from g1 and near the zero level set:

    V(x, s) = -lambda (g1(x) - f(x, s)) exp(-f(x, s)^2) grad_x f / |grad_x f|,  lambda = 0.5

so the LSE residual is r = df/ds - lambda (g1 - f) exp(-f^2) |grad_x f|. The loss, each term a mean over
the whole batch (zeros where a term does not apply, the authors' reduction):

    L = 1e4 [ (f(x, s_i) - g_i(x))^2 at the points of time s_i ]              (data, i = 0, 1)
      + 1e1 [ 1 - cos(grad_x f(x, s_i), grad g_i(x)) at the points of time s_i ] (normals)
      + 1e1 [ r(x, s)^2 at every point ]                                       (LSE)

Batch (the authors' ``SpaceTimePointCloudNI``): 1/4 on the surfaces (half on S0 at s0, half on S1 at
s1), 1/4 uniform in the box at s0 and s1 (half each), the rest uniform in space-time. The network:
3 hidden sine layers of 128, w0 = 30 (their morphing configs), Adam at 1e-4. f(., s_i) = g_i holds only
as well as the data term is fitted; there are no trajectories (the method has no map; the paper: "the
trajectories of points are not explicit").

Deliberate differences, each an option of :func:`build_nise` / ``fit_peer("nise", ..., options=...)``
-----------------------------------------------------------------------------------------------------
* Normals of the constraint points are grad g_i / |grad g_i| for surface and box points alike (the
  authors take the mesh normals on the surface, the implicit's gradient off it; for an SDF they agree).
* Intermediate times uniform in [s0, s1] (``time_range``); the authors' point-cloud class draws them
  from a range of its own.
* ``hidden`` / ``layers`` and the training length: smaller networks and the preset's steps, batch and
  learning rate at ``ci`` and ``laptop``; ``paper`` has their network and learning rate, with the
  package's paper steps and batch (their "epochs" are not single steps).
* Adam in the package's :class:`efis_nb.training.trainer.Trainer`, without EFIS's schedule, weight decay or
  gradient clipping.
"""
from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn

from efis_nb.baselines.lipmlp import _check_points, _time_column
from efis_nb.morphing.fields import SpaceTimeField
from efis_nb.surfaces.siren import siren_init_

__all__ = ["NISE_PRESETS", "NISEField", "build_nise", "nise_loss", "spacetime_batch"]

#: Network and loss settings per preset (``paper``: the authors' morphing configs).
NISE_PRESETS = {
    "paper": {"hidden": 128, "layers": 3, "w0": 30.0, "speed": 0.5},
    "laptop": {"hidden": 64, "layers": 3, "w0": 30.0, "speed": 0.5},
    "ci": {"hidden": 32, "layers": 3, "w0": 30.0, "speed": 0.5},
}

#: The authors' loss weights (data, normals, level-set equation).
NISE_WEIGHTS = {"data": 1e4, "normal": 1e1, "lse": 1e1}


class NISEField(SpaceTimeField):
    """f(x, t) = SIREN(x, s), s = 2 t - 1: a :class:`~efis_nb.morphing.fields.SpaceTimeField`.

    ``net(x, s)`` evaluates the network at NISE's own time s in [-1, 1]; ``field(x, t)`` at the morph's
    time t in [0, 1]. x (N, d), t scalar or (N,) / (N, 1) -> (N,).

    Parameters
    ----------
    dim : d.  hidden, layers : width and number of sine layers (authors: 128, 3).  w0 : SIREN frequency (30)
    generator : torch.Generator for the SIREN initialisation (first layer U(-1/n, 1/n), later layers
        U(-sqrt(6/n)/w0, sqrt(6/n)/w0), biases U(-1/sqrt(n), 1/sqrt(n)), n = fan-in)
    """

    def __init__(self, dim: int, hidden: int = 128, layers: int = 3, w0: float = 30.0,
                 generator: torch.Generator | None = None):
        super().__init__()
        for name, v in (("dim", dim), ("hidden", hidden), ("layers", layers)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"NISEField: {name} must be a positive int, got {v!r}")
        if not (isinstance(w0, (int, float)) and w0 > 0):
            raise ValueError(f"NISEField: w0 must be a positive number, got {w0!r}")
        self.dim, self.w0 = int(dim), float(w0)
        sizes = [self.dim + 1] + [int(hidden)] * int(layers) + [1]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))
        siren_init_(self.linears, self.w0, generator)

    def net(self, x: torch.Tensor, s) -> torch.Tensor:
        """f at NISE's time s (scalar or (N,) / (N, 1)): (N,)."""
        _check_points(x, self.dim, "NISEField")
        h = torch.cat([x, _time_column(s, x)], dim=1)
        for lin in self.linears[:-1]:
            h = torch.sin(self.w0 * lin(h))
        return self.linears[-1](h)[:, 0]

    def forward(self, x: torch.Tensor, t) -> torch.Tensor:
        _check_points(x, self.dim, "NISEField")
        return self.net(x, 2.0 * _time_column(t, x) - 1.0)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, w0={self.w0:g}, time s = 2 t - 1"


def nise_loss(field: NISEField, g0, g1, x: torch.Tensor, s: torch.Tensor, which: torch.Tensor, speed: float,
              weights: dict | None = None):
    """NISE's loss (module docstring) on points x (N, d) at NISE times s (N,).

    ``which`` (N,) int: 0 for the constraint points of S0 (at s = -1), 1 for those of S1 (at s = 1),
    -1 for the intermediate points. Returns (total, terms): ``data``, ``normal``, ``lse`` unweighted.
    """
    w = NISE_WEIGHTS if weights is None else weights
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        sg = s.detach().clone().requires_grad_(True)
        f = field.net(xg, sg)
        gx, gs = torch.autograd.grad(f.sum(), (xg, sg), create_graph=True)
        xr = x.detach().requires_grad_(True)
        t0, t1 = g0(xr), g1(xr)
        dg0, dg1 = torch.autograd.grad(t0.sum(), xr, retain_graph=True)[0], torch.autograd.grad(t1.sum(), xr)[0]
    t0, t1, dg0, dg1 = t0.detach(), t1.detach(), dg0.detach(), dg1.detach()
    at0, at1 = (which == 0), (which == 1)
    target = torch.where(at0, t0, t1)
    dtarget = torch.where(at0[:, None], dg0, dg1)
    on = (at0 | at1).to(f.dtype)
    data = (on * (f - target).pow(2)).mean()
    normal = (on * (1.0 - F.cosine_similarity(gx, dtarget, dim=-1, eps=1e-12))).mean()
    residual = gs - speed * (t1 - f) * torch.exp(-f.pow(2)) * gx.norm(dim=-1)
    lse = residual.pow(2).mean()
    total = w["data"] * data + w["normal"] * normal + w["lse"] * lse
    return total, {"data": data, "normal": normal, "lse": lse}


def build_nise(shape0, shape1, g0, g1, cfg, *, preset: str = "laptop", hidden: int | None = None,
               layers: int | None = None, w0: float | None = None, speed: float | None = None,
               time_range=(-1.0, 1.0), box: float = 1.0):
    """The NISE field (initialised from ``cfg.seed``) and its loss closure for the Trainer.

    Parameters
    ----------
    shape0, shape1 : Shape (surface samples, :func:`efis_nb.surfaces.sampling.sample_surface`)
    g0, g1 : their implicits on the training device
    cfg : TrainConfig (``batch_size`` points per step, ``dtype``)
    preset : key of :data:`NISE_PRESETS` (defaults of hidden, layers, w0, speed)
    time_range : (lo, hi) within [-1, 1], the intermediate times s (default the whole morph)
    box : half-width of the box of the off-surface and intermediate points (authors: 1)

    Returns
    -------
    (field, loss_fn, options)
    """
    from efis_nb.training.settings import _DTYPES

    base = NISE_PRESETS[preset]
    opts = {"hidden": base["hidden"] if hidden is None else hidden, "layers": base["layers"] if layers is None else layers,
                "w0": base["w0"] if w0 is None else w0, "speed": base["speed"] if speed is None else speed,
                "time_range": tuple(float(v) for v in time_range), "box": box}
    lo, hi = opts["time_range"]
    if not -1.0 <= lo < hi <= 1.0:
        raise ValueError(f"NISE: time_range must be (lo, hi) with -1 <= lo < hi <= 1 (NISE's time s), "
                         f"got {time_range!r}")
    if isinstance(opts["speed"], bool) or not (isinstance(opts["speed"], (int, float)) and opts["speed"] > 0):
        raise ValueError(f"NISE: speed (lambda of the interpolation velocity) must be > 0, got {opts['speed']!r}")
    if cfg.batch_size < 16:
        raise ValueError(f"NISE needs batch_size >= 16 (four kinds of points), got {cfg.batch_size}")
    gen = torch.Generator().manual_seed(cfg.seed)
    field = NISEField(shape0.dim, opts["hidden"], opts["layers"], opts["w0"], generator=gen)
    dtype = _DTYPES[cfg.dtype]

    def loss_fn(model, step, generator):
        x, s, which = spacetime_batch(shape0, shape1, cfg.batch_size, generator, dtype=dtype, box=box,
                                      time_range=(lo, hi))
        dev = next(model.parameters()).device
        return nise_loss(model, g0, g1, x.to(dev), s.to(dev), which.to(dev), float(opts["speed"]))

    return field, loss_fn, opts


def spacetime_batch(shape0, shape1, n: int, generator: torch.Generator, *, dtype=torch.float32, box: float = 1.0,
                    time_range=(-1.0, 1.0), times=(-1.0, 1.0)):
    """The authors' space-time batch of n points (``SpaceTimePointCloudNI``), drawn on the CPU.

    1/4 on the surfaces (half on S0 at its time ``times[0]``, half on S1 at ``times[1]``; NISE: -1 and 1),
    1/4 uniform in [-box, box]^d at those two times (half each), the rest uniform in the box at times uniform
    in ``time_range``.

    Returns
    -------
    x (n', d), s (n',) NISE times, which (n',) long: 0 / 1 for the points of S0's / S1's time, -1 for the
    intermediate ones (n' = n up to the rounding of the halves).
    """
    from efis_nb.surfaces import sampling

    lo, hi = time_range
    d = shape0.dim
    n_on, n_off = math.ceil(0.25 * n) // 2, math.floor(0.25 * n) // 2
    n_int = n - 2 * n_on - 2 * n_off
    kw = {"dtype": dtype, "device": "cpu"}
    x0 = sampling.sample_surface(shape0, n_on, generator, **kw)[0]
    x1 = sampling.sample_surface(shape1, n_on, generator, **kw)[0]
    xb = sampling.sample_volume(2 * n_off + n_int, d, box, generator, **kw)
    si = lo + (hi - lo) * torch.rand(n_int, generator=generator, dtype=dtype)
    x = torch.cat([x0, xb[:n_off], x1, xb[n_off:2 * n_off], xb[2 * n_off:]])
    which = torch.cat([torch.zeros(n_on + n_off, dtype=torch.long), torch.ones(n_on + n_off, dtype=torch.long),
                       torch.full((n_int,), -1, dtype=torch.long)])
    s = torch.cat([torch.full((n_on + n_off,), float(times[0]), dtype=dtype),
                   torch.full((n_on + n_off,), float(times[1]), dtype=dtype), si])
    return x, s, which
