"""ADADIV (Buonomo, Digne and Chaine 2025, "Volume preserving neural shape morphing"): a space-time implicit
f(x, s) advected by a learned velocity whose divergence vanishes near the surface, the vanilla version the
EFIS paper compares with (Fig. 6, Tables 1 and 4).

The method (as the authors' released code runs it, ``-p ADADIV``: ``HODGE_SIREN`` and
``loss_AVSDF_interpolation``, with their morphing configs: S0 at t = 0, S1 at t = 1, times in [0, 1])
-------------------------------------------------------------------------------------------------
Two SIRENs on space-time: the implicit f(x, t) and a potential network (G, D)(x, t). The velocity is a
Hodge-like sum of a divergence-free part and a gradient part that is switched off on the zero level set:

    V(x, t) = curl D(x, t) + (1 - exp(-a f(x, t)^2)) grad_x G(x, t),      a = 0.1          (ADADIV)

so div V = (1 - exp(-a f^2)) lap G + (grad G terms) vanishes where f = 0: the surface is carried by a
volume-preserving field (the "adaptive divergence"), the rest of space may compress. In 3D curl D of a
vector potential D (3 outputs); in 2D the curl of a scalar stream function psi, (d psi/dy, -d psi/dx).
The band factor is evaluated without gradient (the authors' ``torch.no_grad``). The loss, means over
the whole batch (zeros where a term does not apply), with the authors' weights:

    L = 1e4 [ exp(-f^2) (f(x, t_i) - g_i(x))^2 at the points of time t_i ]              (data)
      + 1e1 [ 1 - cos(grad_x f(x, t_i), grad g_i(x)) at the points of time t_i ]        (normals)
      + 1e5 [ (df/dt + <grad_x f, V>)^2 at every point ]                                 (level-set eq.)
      + 1e0 [ exp(-f^2) (|grad_x f| - 1)^2 at every point ]                              (Eikonal, near f = 0)

Both networks are trained together by one Adam (lr 5e-5), on NISE's batches
(:func:`efis_nb.baselines.nise.spacetime_batch`: a quarter on the surfaces, a quarter in the box at t = 0
and t = 1, the rest at times uniform in [0, 1]), after the authors' volume equalisation of the two shapes
(their ``scale_volume``, here :func:`efis_nb.morphing.task.equalise_volumes`, on by default for this method:
volume preservation needs equal volumes). SIRENs: their configs' 6 hidden layers of 128, w0 = 60 (the
``paper`` preset). The implicit starts as the source (their ``init_method: initial_condition``: the
source's neural SDF copied into f, so f(., t) = g0 at every t before training). No trajectories are
returned (the velocity could be integrated; the paper: "the trajectories of points are not explicit").

Status (measured, BENCHMARKS.md): it morphs, given the authors' training length. On circle -> star at the
``ci`` size with the authors' lr 5e-5, 150 to 3000 steps do not reach the star (Chamfer at t = 1 1.6e-2 after
3000 steps, the untrained identity 2.3e-2; at lr 1e-3 the level-set term flattens f until no zero set is left);
20,000 steps (133 s here; the authors train thousands of epochs) give Chamfer 7.9e-5 / 6.8e-4 at t = 0 / 1,
Hausdorff 0.015 / 0.092 and one curve at every checked time. The notebooks and tests run it far shorter, so
they check its velocity's divergence, its start and its interface, and show the short runs for what they are.

Deliberate differences, each an option of :func:`build_adadiv` / ``fit_peer("adadiv", ..., options=...)``
------------------------------------------------------------------------------------------------------
* Start as the source (``warm_start`` steps, default 500): the package's shapes are analytic, not SIRENs
  of f's architecture, so instead of copying g0's weights into f, f is first fitted to g0 at uniform
  (x, t) in [-1.25 box, 1.25 box]^d (mean squared error, Adam at 1e-3, on the CPU; the margin covers the
  meshing box [-1.2, 1.2]^d, where an unfitted SIREN has spurious zeros), the same start up to the fit error.
  Its time is added to ``elapsed_s``; its steps are not in the history.
* 2D: a stream function in place of the vector potential (the authors' code is 3D only).
* ``hidden`` / ``layers`` / ``w0``, training length and learning rate at ``ci`` and ``laptop`` (smaller
  networks, the preset's steps and rate); ``paper`` has their networks and lr 5e-5 with the package's paper
  steps and batch. The box is [-1, 1]^d (``box``; their configs use 2, the size of their frame).
* Normals of the constraint points from grad g_i (as for NISE).
* The Trainer's best weights are kept from the first step (theirs after a 10 % warm-up).
"""
from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F
from torch import nn

from efis_nb.baselines.lipmlp import _check_points, _time_column
from efis_nb.baselines.nise import NISEField, spacetime_batch
from efis_nb.morphing.fields import SpaceTimeField
from efis_nb.surfaces.siren import siren_init_

__all__ = ["ADADIV_PRESETS", "ADADIVField", "adadiv_loss", "build_adadiv"]

#: Network settings per preset (``paper``: the authors' configs).
ADADIV_PRESETS = {
    "paper": {"hidden": 128, "layers": 6, "w0": 60.0, "band": 0.1},
    "laptop": {"hidden": 64, "layers": 3, "w0": 30.0, "band": 0.1},
    "ci": {"hidden": 32, "layers": 3, "w0": 30.0, "band": 0.1},
}

#: The authors' loss weights.
ADADIV_WEIGHTS = {"data": 1e4, "normal": 1e1, "lse": 1e5, "eikonal": 1.0}


class ADADIVField(SpaceTimeField):
    """f(x, t), the implicit SIREN, with the potential network of its velocity (module docstring).

    ``field(x, t)`` / ``field.at(t)`` evaluate the implicit; :meth:`velocity` gives V(x, t).

    Parameters
    ----------
    dim : 2 or 3.  hidden, layers, w0 : both SIRENs' width, number of sine layers, frequency.
    band : a of the band factor 1 - exp(-a f^2) (authors: 0.1).
    generator : torch.Generator for both SIREN initialisations.
    """

    def __init__(self, dim: int, hidden: int = 128, layers: int = 3, w0: float = 30.0, band: float = 0.1,
                 generator: torch.Generator | None = None):
        super().__init__()
        if dim not in (2, 3):
            raise ValueError(f"ADADIVField: dim must be 2 or 3 (a stream function or a vector potential), got {dim!r}")
        if isinstance(band, bool) or not (isinstance(band, (int, float)) and band > 0):
            raise ValueError(f"ADADIVField: band must be a positive number, got {band!r}")
        self.dim, self.band = int(dim), float(band)
        self.implicit = NISEField(dim, hidden, layers, w0, generator=generator)
        self.potential = _Siren(dim + 1, 2 if dim == 2 else 4, hidden, layers, w0, generator)

    def net(self, x: torch.Tensor, t) -> torch.Tensor:
        """f(x, t): (N,) (the authors' time is the morph's, t in [0, 1])."""
        return self.implicit.net(x, t)

    def forward(self, x: torch.Tensor, t) -> torch.Tensor:
        return self.implicit.net(x, t)

    def velocity(self, x: torch.Tensor, s, f: torch.Tensor | None = None) -> torch.Tensor:
        """V(x, s) = curl D + (1 - exp(-a f^2)) grad_x G: (N, d), differentiable (graph kept).

        ``f`` : (N,) implicit values at the points (default: evaluated here); used without gradient."""
        _check_points(x, self.dim, "ADADIVField.velocity")
        with torch.enable_grad():
            xg = x if x.requires_grad else x.detach().requires_grad_(True)
            out = self.potential(torch.cat([xg, _time_column(s, xg)], dim=1))          # (N, 1 + k)
            grads = [torch.autograd.grad(out[:, k].sum(), xg, create_graph=True)[0] for k in range(out.shape[1])]
        gradG = grads[0]
        if self.dim == 2:
            dpsi = grads[1]
            curl = torch.stack([dpsi[:, 1], -dpsi[:, 0]], dim=1)
        else:
            J = torch.stack(grads[1:], dim=1)                                          # J[:, k, j] = dD_k / dx_j
            curl = torch.stack([J[:, 2, 1] - J[:, 1, 2], J[:, 0, 2] - J[:, 2, 0], J[:, 1, 0] - J[:, 0, 1]], dim=1)
        if f is None:
            with torch.no_grad():
                f = self.net(x.detach(), s)
        w = 1.0 - torch.exp(-self.band * f.detach().pow(2))
        return curl + w[:, None] * gradG

    def extra_repr(self) -> str:
        return f"dim={self.dim}, band={self.band:g}"


class _Siren(nn.Module):
    """A SIREN n_in -> n_out (sine hidden layers, linear output), the NISE initialisation."""

    def __init__(self, n_in, n_out, hidden, layers, w0, generator):
        super().__init__()
        self.w0 = float(w0)
        sizes = [n_in] + [int(hidden)] * int(layers) + [n_out]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))
        siren_init_(self.linears, self.w0, generator)

    def forward(self, h):
        for lin in self.linears[:-1]:
            h = torch.sin(self.w0 * lin(h))
        return self.linears[-1](h)


def adadiv_loss(field: ADADIVField, g0, g1, x: torch.Tensor, s: torch.Tensor, which: torch.Tensor,
                weights: dict | None = None):
    """ADADIV's loss (module docstring) on points x (N, d) at NISE times s (N,), ``which`` as for
    :func:`efis_nb.baselines.nise.nise_loss`. Returns (total, terms): ``data``, ``normal``, ``lse``, ``eikonal``."""
    w = ADADIV_WEIGHTS if weights is None else weights
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        sg = s.detach().clone().requires_grad_(True)
        f = field.net(xg, sg)
        gx, gs = torch.autograd.grad(f.sum(), (xg, sg), create_graph=True)
        V = field.velocity(xg, sg, f)
        xr = x.detach().requires_grad_(True)
        t0, t1 = g0(xr), g1(xr)
        dg0, dg1 = torch.autograd.grad(t0.sum(), xr, retain_graph=True)[0], torch.autograd.grad(t1.sum(), xr)[0]
    t0, t1, dg0, dg1 = t0.detach(), t1.detach(), dg0.detach(), dg1.detach()
    at0, at1 = (which == 0), (which == 1)
    target = torch.where(at0, t0, t1)
    dtarget = torch.where(at0[:, None], dg0, dg1)
    on = (at0 | at1).to(f.dtype)
    near = torch.exp(-f.pow(2))
    data = (on * near * (f - target).pow(2)).mean()
    normal = (on * (1.0 - F.cosine_similarity(gx, dtarget, dim=-1, eps=1e-12))).mean()
    lse = (gs + (gx * V).sum(-1)).pow(2).mean()
    eikonal = (near * (gx.norm(dim=-1) - 1.0).pow(2)).mean()
    total = w["data"] * data + w["normal"] * normal + w["lse"] * lse + w["eikonal"] * eikonal
    return total, {"data": data, "normal": normal, "lse": lse, "eikonal": eikonal}


def build_adadiv(shape0, shape1, g0, g1, cfg, *, preset: str = "laptop", hidden: int | None = None,
                 layers: int | None = None, w0: float | None = None, band: float | None = None,
                 time_range=(0.0, 1.0), box: float = 1.0, warm_start: int = 500):
    """The ADADIV field (both networks initialised from ``cfg.seed``) and its loss closure for the Trainer.

    Returns (field, loss_fn, options); arguments as :func:`efis_nb.baselines.nise.build_nise`, ``band`` the
    a of the band factor."""
    from efis_nb.training.settings import _DTYPES

    base = ADADIV_PRESETS[preset]
    opts = {"hidden": base["hidden"] if hidden is None else hidden,
            "layers": base["layers"] if layers is None else layers,
            "w0": base["w0"] if w0 is None else w0, "band": base["band"] if band is None else band,
            "time_range": tuple(float(v) for v in time_range), "box": box}
    opts["warm_start"] = warm_start
    lo, hi = opts["time_range"]
    if not 0.0 <= lo < hi <= 1.0:
        raise ValueError(f"ADADIV: time_range must be (lo, hi) with 0 <= lo < hi <= 1, got {time_range!r}")
    if isinstance(warm_start, bool) or not isinstance(warm_start, int) or warm_start < 0:
        raise ValueError(f"ADADIV: warm_start must be an int >= 0 (steps fitting f to g0), got {warm_start!r}")
    if cfg.batch_size < 16:
        raise ValueError(f"ADADIV needs batch_size >= 16 (four kinds of points), got {cfg.batch_size}")
    gen = torch.Generator().manual_seed(cfg.seed)
    field = ADADIVField(shape0.dim, opts["hidden"], opts["layers"], opts["w0"], opts["band"], generator=gen)
    dtype = _DTYPES[cfg.dtype]
    field.warm_start_s = _start_as_source(field, shape0.implicit, warm_start, cfg.batch_size, 1.25 * box, dtype, gen)

    def loss_fn(model, step, generator):
        x, s, which = spacetime_batch(shape0, shape1, cfg.batch_size, generator, dtype=dtype, box=box,
                                      time_range=(lo, hi), times=(0.0, 1.0))
        dev = next(model.parameters()).device
        return adadiv_loss(model, g0, g1, x.to(dev), s.to(dev), which.to(dev))

    return field, loss_fn, opts


def _start_as_source(field: ADADIVField, g0, steps: int, n: int, box: float, dtype, gen) -> float:
    """Fit f(., t) to g0 at uniform (x, t), ``steps`` Adam steps at 1e-3 on the CPU: the authors' start
    f(., t) = g0 (module docstring). Returns the seconds it took."""
    import time

    start = time.perf_counter()
    field.to(dtype=dtype)
    opt = torch.optim.Adam(field.implicit.parameters(), lr=1e-3)
    for _ in range(steps):
        x = (torch.rand(n, field.dim, generator=gen, dtype=dtype) * 2 - 1) * box
        t = torch.rand(n, generator=gen, dtype=dtype)
        with torch.no_grad():
            y = g0(x)
        loss = (field.net(x, t) - y).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return time.perf_counter() - start
