"""The morphing losses of EFIS (Sec. 5, 5.1): one function per term, weights in one dataclass.

Notation
--------
g0, g1 : implicits of S0 and S1 (negative inside, zero on the surface), ``g(x)``: (N, d) -> (N,).
phi((x, t0), t) = psi_{t0+t}(psi_{t0}^{-1}(x))  (Eq. 4), ``flow(x, t0, t)``.
psi_t : the time-parameterised diffeomorphism, ``flow.psi(x, t)`` / ``flow.psi_inv(y, t)``.
Every term is a Monte Carlo estimate of an integral of the paper, reduced the way the authors' code
(``src/losses/loss_morphing.py``) reduces it, so that the paper's weights have the paper's effect.

Terms (keys of the ``terms`` dict of :func:`morph_losses`, and fields of :class:`LossWeights`):

==============  =====  ==========================================================  ===========  ===========
key             Eq.    integrand                                                   reduction    samples
==============  =====  ==========================================================  ===========  ===========
``dirichlet``   (11)   g1(phi((x,0),1))^2  ;  g0(phi((y,1),-1))^2                   mean + mean  x0 ; x1
``neumann``     (12)   1 - |cos(n_x, grad_x g1(phi((x,0),1)))|  ; the same from S1   mean + mean  x0 ; x1
``sign``        (13)   BCE(sigma(g1(phi((x,0),1))), sigma(g0(x))) ; the same back    one mean     xu0 ; xu1
``landmarks``   (14)   (phi((a,0),1) - b)_k^2  ;  (phi((b,1),-1) - a)_k^2            mean + mean  pairs
                       (k over the d coordinates and the time column, see below)
``keyframes``   (14')  (phi((x_i,t_i),t_j-t_i) - x_j)_k^2, both ways, pairs i < j     mean per pair  keyframes
``bending``     (A7)   w |P (H_g~ - J_D^T H_g J_D) P|_F^2 from S0 ; the same from S1  mean + mean  x0 ; x1
``stretching``  (A8)   w |P (I - J_D^T J_D) P|_F^2 from S0 ; the same from S1          mean + mean  x0 ; x1
                       (both: |.|_F^2 / d^2, a mean over the d x d entries, as editing)
``iso``         (15)   ((J_psi_t J_psi_t^T - I)_ij)^2                                mean + mean  (xr,tr) ; adv
``vol``         (16)   (log det J_psi_t(x))^2                                        mean         (xr,tr)
``time``        (17)   |d psi_t(x) / dt|^2                                           mean         (xr,tr)
==============  =====  ==========================================================  ===========  ===========

sigma(g) = sigmoid(5 g) (Sec. 5). "mean + mean": a mean over each of the two sample sets, summed. "one
mean": a single mean over both halves together (half the strength of mean + mean at equal sizes).
Landmarks: a mean over K x (d + 1) entries, the authors' reduction: their landmark tensors are space-time
points (x, t), with the time column 0 for a and 1 for b, and their flow returns (phi, t0 + t), so the
time column's difference is exactly 0 after advection but it counts in the mean. That is d / (d + 1) of
a mean over the K x d coordinates (3/4 in 3D, 2/3 in 2D) and (d + 1) times weaker than a mean over pairs
of squared norms (the paper's sum).
Isometry: a mean over the d x d entries (not their Frobenius sum, d^2 times stronger), at the random-time
points (xr, tr) plus, as a second mean, at "adv": the surface samples of both shapes carried along the
flow to a random time, phi((x0, 0), ts0) at ts0 and phi((x1, 1), ts1 - 1) at ts1 (the authors take
ts1 = 1 - ts0), *detached* so that the regulariser's gradient does not move its samples. Volume and time
are evaluated at (xr, tr) only: uniform points of the box [-B, B]^d (authors' configs: B = 3 mostly, 1
for some; the paper writes [-1, 1]^d) with uniform times. The interior/exterior points xu0, xu1 are
uniform in [-1, 1]^d, a separate draw for each direction, as in the authors' data set.

Where the authors' code decides and we follow it (the paper is silent or differs)
--------------------------------------------------------------------------------
* the reductions above; the near-surface isometry samples (both shapes, detached, evaluated at the
  advected point itself, psi_t at x_t); time and volume at the box points only (their ``"V"`` and
  ``"T"`` branch); Neumann up to the normal's sign (``orientation_agnostic``, see :func:`neumann_loss`);
* the landmark term: their morphing landmark loss crashes (it names undefined variables), so we take
  the reduction it was written with, which is also the one their editing handle term runs
  (``src/losses/loss_edition.py``): ``((lms[1] - flot(lms[0], 1)["model_out"])**2).mean()`` plus the same
  back, on (K, d + 1) space-time tensors, i.e. a mean over K x (d + 1) entries of both directions,
  weighted by lambda_lm (theirs reuses lambda_D = 1e4, the same value).

Bending-stretching as morphing regularisers (Table 3, "Bend.-Stretch." columns)
--------------------------------------------------------------------------------
The paper's Table 3 also morphs with the thin-shell energies of App. C (:mod:`efis_nb.losses.thin_shell`) in place
of the isometry term; the authors' released code has no such morphing branch, so this is our reading.
Weights ``bending`` and ``stretching`` (0 by default: the default objective is unchanged). From S0: the
samples x0 carried to their time ts0, x = phi((x0, 0), ts0), with D = phi((x, ts0), -ts0) and g = g0
(exactly :func:`efis_nb.losses.thin_shell.editing_energies` with ``points="advected"``); from S1 the same with the
time reversed, x = phi((x1, 1), ts1 - 1), D = phi((x, ts1), 1 - ts1) back to S1 and g = g1 (a time-reversed
view of the flow, :class:`_TimeReversed`, which losses/thin_shell.py evaluates unchanged). Each side is a mean over
its points (the first ``bend_stretch_points`` of each, the energies cost d + 1 reverse passes through g
and d through the flow's forward-mode gradient), with the change-of-variables weight of Eq. (A9)
(``bend_stretch_weighting``, default the paper's). Editing weights of the paper: bending 0.1, stretching 10.
Reduction: the authors' editing one, a mean over the N x d x d matrix entries (the per-point ||.||_F^2
divided by d^2), the same as :mod:`efis_nb.edit.task` so that the same weights mean the same thing in both
places (``bend_stretch_reduction="entries"``, default); ``"frobenius"`` keeps the per-point ||.||_F^2
(9x in 3D, what this module used before issue 26).

Keyframes (a generalisation of Eq. 14 to a sequence, Table 4)
--------------------------------------------------------------
With K tracked points x_i at F keyframe times t_1 < ... < t_F, the term is

    L_kf = 1/P sum_{i<j} [ mean_k (phi((x_i, t_i), t_j - t_i) - x_j)_k^2 + mean_k (phi((x_j, t_j), t_i - t_j) - x_i)_k^2 ]

with P = F (F - 1) / 2 pairs and the means over K x (d + 1) entries (the d coordinates and the zero
time column), as in the landmark term: for two keyframes at t = 0 and 1 it *is* Eq. (14) as reduced here
(tests check it). The second (backward) half is
what Eq. (14) has and the issue's one-way sum leaves out; ``both_ways=False`` in :func:`keyframe_loss`
gives the one-way sum. By the group law every pair (i, j) constrains the same psi's, so the term needs
psi_{t_i}^{-1} once per keyframe and psi_{t_j} once per ordered pair.

Deliberate deviations, each with its reason
-------------------------------------------
* Shared passes. :func:`morph_losses` evaluates the same numbers in a few batched calls with per-point
  times (:func:`_fused_terms`), Neumann gradients by forward-mode Jacobians instead of a double backward,
  Dirichlet directly at phi((x, 0), 1) instead of through a middle time (equal by the group law): a
  training step 2.5-3.7x faster than the plain way in BENCHMARKS.md's runs (measured on the objective
  before it was made the authors'; the structure of the passes is the same).
  tests/test_reference_losses.py checks it against a plain transcription of the authors' formulas
  (tests/reference_losses.py) to 1e-6 in float64, values and gradients.
* Sign term reported as a KL divergence (``sign_kl=True`` in :func:`efis_nb.morphing.task.morph`): the BCE minus
  the targets' entropy, the same gradient, but its floor is 0 instead of the batch's entropy (0.39 nats
  for the demo's sphere and rounded box, 39 in the weighted total), which would otherwise dominate the
  total that best-weight tracking and the schedule compare. The default of :func:`morph_losses` is the
  authors' BCE.
* Surface samples are uniform by area (:func:`efis_nb.surfaces.sampling.sample_surface`); the authors' mesh
  sampler draws faces by area but barycentric weights w / sum(w), w ~ U(0, 1)^3, which concentrates
  points towards face centroids (their own comment: "not an uniform mesh sampler"). They also jitter the
  surface points (and their times) by N(0, (0.002 / (step + 1))^2), below 2e-5 after 100 steps; we do not.
* The start: at the laptop and ci presets the flow starts at the identity exactly (zero last layers, see
  :mod:`efis_nb.flow.efis_flow`), measured better than the authors' start; the paper preset runs theirs,
  a SIREN draw of every layer followed by their 500-step identity warm-up ``init_id``
  (``TrainConfig.flow_init``, :mod:`efis_nb.training.warmup`).

The public per-term functions (:func:`dirichlet_loss` ...) take the flow and evaluate it the plain
way, one term at a time.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from efis_nb.losses import thin_shell

__all__ = [
    "SIGN_SHARPNESS",
    "LossWeights",
    "MorphBatch",
    "advected_surface_points",
    "bend_stretch_terms",
    "dirichlet_loss",
    "isometry_loss",
    "keyframe_loss",
    "landmark_loss",
    "morph_losses",
    "neumann_loss",
    "sample_morph_batch",
    "sign_loss",
    "time_loss",
    "volume_loss",
]

Implicit = Callable[[torch.Tensor], torch.Tensor]

#: sigma(g) = sigmoid(SIGN_SHARPNESS * g), the smooth sign of the interior/exterior loss (Sec. 5).
SIGN_SHARPNESS = 5.0


# ---------------------------------------------------------------------------------------- weights
@dataclass
class LossWeights:
    """Weights lambda_k of the morphing loss sum_k lambda_k L_k (paper values, Sec. 6.1 and 6.2).

    A weight of 0 switches its term off: it is neither computed nor reported (ablations, Fig. 24).
    With the reductions of this module (the authors'), these values weigh the terms as in the paper.

    Attributes
    ----------
    dirichlet : float   lambda_D, Eq. (11). Paper: 1e4.
    neumann : float     lambda_N, Eq. (12). Paper: 1e2.
    sign : float        lambda_S, interior/exterior, Eq. (13). Paper: 1e2.
    iso : float         lambda_iso, isometry, Eq. (15). Paper: 1e1.
    vol : float         lambda_vol, volume, Eq. (16). Paper: 1.
    time : float        lambda_T, time regularisation, Eq. (17). Paper: 1e1.
    landmarks : float   lambda_lm, Eq. (14). Paper: 1e4 (only used when the batch has landmarks).
    keyframes : float   weight of the keyframe term (Eq. 14 over a sequence, see the module docstring):
                        lambda_lm's 1e4 by default (only used when the batch has keyframes).
    bending : float     bending energy (App. C, Eq. A7) as a morphing regulariser; 0 (off) by default.
                        Paper's editing weight: 0.1 (Table 3's "Bend.-Stretch." columns).
    stretching : float  stretching energy (Eq. A8) as a morphing regulariser; 0 (off) by default.
                        Paper's editing weight: 10.
    """

    dirichlet: float = 1e4
    neumann: float = 1e2
    sign: float = 1e2
    iso: float = 1e1
    vol: float = 1.0
    time: float = 1e1
    landmarks: float = 1e4
    keyframes: float = 1e4
    bending: float = 0.0
    stretching: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"LossWeights.{f.name} must be a finite number >= 0, got {v!r}")
            setattr(self, f.name, float(v))

    def as_dict(self) -> dict[str, float]:
        """``{name: weight}`` for every term."""
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------------------------- batch
@dataclass
class MorphBatch:
    """One Monte Carlo batch of the morphing losses (all tensors of one dtype, on one device).

    Attributes
    ----------
    x0, n0 : (N0, d)   points on S0 and their unit normals (Dirichlet, Neumann from S0).
    x1, n1 : (N1, d)   points on S1 and their unit normals (Dirichlet, Neumann from S1).
    xu0 : (M0, d)      points of the box [-1, 1]^d for the interior/exterior loss from S0's side,
                       BCE(sigma(g1(phi((x, 0), 1))), sigma(g0(x))).
    xu1 : (M1, d)      the same from S1's side, BCE(sigma(g0(phi((x, 1), -1))), sigma(g1(x))).
    xr : (R, d)        random-time points, uniform in [-B, B]^d, for the regularisers (Eq. 15-17).
    tr : (R,)          their times, uniform in [0, 1].
    ts0 : (N0,) or None  times to which the S0 samples are carried for the near-surface isometry:
                       the points phi((x0, 0), ts0) at time ts0 (Sec. 5.1: "applying the flow to points
                       sampled on the initial surface").
    ts1 : (N1,) or None  the same for the S1 samples: phi((x1, 1), ts1 - 1) at time ts1.
    landmarks : (x0_lm, x1_lm) or None
                       K corresponding pairs, each (K, d): x0_lm on S0, x1_lm on S1 (Eq. 14).
    keyframes : (times, points) or None
                       K points tracked over F keyframes: times (F,) distinct, points (F, K, d), where
                       points[i] are the positions at times[i] (the keyframe term, Table 4).

    Times may also be given as (N, 1); they are stored as (N,).
    """

    x0: torch.Tensor
    n0: torch.Tensor
    x1: torch.Tensor
    n1: torch.Tensor
    xu0: torch.Tensor
    xu1: torch.Tensor
    xr: torch.Tensor
    tr: torch.Tensor
    ts0: torch.Tensor | None = None
    ts1: torch.Tensor | None = None
    landmarks: tuple[torch.Tensor, torch.Tensor] | None = None
    keyframes: tuple[torch.Tensor, torch.Tensor] | None = None

    def __post_init__(self):
        if not isinstance(self.x0, torch.Tensor) or self.x0.ndim != 2:
            raise ValueError(f"MorphBatch.x0 must be a (N0, d) tensor, got "
                             f"{getattr(self.x0, 'shape', type(self.x0).__name__)}")
        d = self.x0.shape[1]
        ref = self.x0
        for name in ("x0", "n0", "x1", "n1", "xu0", "xu1", "xr"):
            _check_points(f"MorphBatch.{name}", getattr(self, name), d, ref)
        for a, b in (("x0", "n0"), ("x1", "n1")):
            if getattr(self, a).shape != getattr(self, b).shape:
                raise ValueError(f"MorphBatch.{b} must have the shape of {a}, {tuple(getattr(self, a).shape)}, "
                                 f"got {tuple(getattr(self, b).shape)}")
        self.tr = _check_times("MorphBatch.tr", self.tr, self.xr.shape[0], ref)
        if (self.ts0 is None) != (self.ts1 is None):
            raise ValueError("MorphBatch.ts0 and MorphBatch.ts1 must be given together (the times the S0 and "
                             f"S1 samples are carried to), got ts0={'None' if self.ts0 is None else 'tensor'}, "
                             f"ts1={'None' if self.ts1 is None else 'tensor'}")
        if self.ts0 is not None:
            self.ts0 = _check_times("MorphBatch.ts0", self.ts0, self.x0.shape[0], ref)
            self.ts1 = _check_times("MorphBatch.ts1", self.ts1, self.x1.shape[0], ref)
        if self.landmarks is not None:
            if not isinstance(self.landmarks, (tuple, list)) or len(self.landmarks) != 2:
                raise ValueError("MorphBatch.landmarks must be a pair (x0_lm, x1_lm) of (K, d) tensors, got "
                                 f"{type(self.landmarks).__name__}")
            a, b = self.landmarks
            _check_points("MorphBatch.landmarks[0]", a, d, ref)
            _check_points("MorphBatch.landmarks[1]", b, d, ref)
            if a.shape != b.shape:
                raise ValueError(f"landmark pairs must match: x0_lm has shape {tuple(a.shape)}, "
                                 f"x1_lm {tuple(b.shape)}")
            self.landmarks = (a, b)
        if self.keyframes is not None:
            self.keyframes = _check_keyframes("MorphBatch.keyframes", self.keyframes, d, ref)

    @property
    def dim(self) -> int:
        return self.x0.shape[1]

    def to(self, device=None, dtype=None) -> MorphBatch:
        """A copy with every tensor moved to ``device`` / cast to ``dtype``."""
        def mv(t):
            return None if t is None else t.to(device=device, dtype=dtype)
        lm = None if self.landmarks is None else (mv(self.landmarks[0]), mv(self.landmarks[1]))
        kf = None if self.keyframes is None else (mv(self.keyframes[0]), mv(self.keyframes[1]))
        return MorphBatch(*(mv(getattr(self, f)) for f in _TENSOR_FIELDS), landmarks=lm, keyframes=kf)


_TENSOR_FIELDS = ("x0", "n0", "x1", "n1", "xu0", "xu1", "xr", "tr", "ts0", "ts1")


def sample_morph_batch(shape0, shape1, n: int, *, seed=None, generator: torch.Generator | None = None,
                       landmarks=None, keyframes=None, bound: float = 1.0, reg_bound: float = 1.0,
                       fractions=(0.45, 0.45), dtype: torch.dtype = torch.float32,
                       device=None) -> MorphBatch:
    """Draw a :class:`MorphBatch` of ``n`` points in all, split as the authors' data set does.

    With n_on = ceil(0.45 n), n_off = floor(0.45 n) and the rest n - n_on - n_off (about 10%):

    * surface: n_on // 2 points uniform by area on each shape, with normals
      (:func:`efis_nb.surfaces.sampling.sample_surface`), and one uniform time m per S0 point: ts0 = m and
      ts1 = 1 - m, the times the near-surface isometry carries them to (the authors' ``mid_surf_time``);
    * off-surface: n_off // 2 points uniform in ``[-bound, bound]^d`` for each direction of the
      interior/exterior loss (the authors draw them in [-1, 1]^d whatever their config's size);
    * random-time: the rest, uniform in ``[-reg_bound, reg_bound]^d`` with uniform times in [0, 1], for
      the regularisers (the authors' ``int_times``, in their config's ``size`` box: 3 in most configs).

    Parameters
    ----------
    shape0, shape1 : Shape or trimesh.Trimesh (3D) / closed curves (2D)
        Anything :func:`efis_nb.surfaces.sampling.sample_surface` accepts.
    n : int
        Total number of samples (at least 10).
    seed : int, optional
        Seed of a fresh generator. Give ``seed`` or ``generator`` (a CPU generator advanced in
        place, for a stream of batches); with neither, seed 0.
    landmarks : (x0_lm, x1_lm), optional
        (K, d) arrays or tensors of corresponding points, included as they are in every batch.
    keyframes : (times, points), optional
        (F,) keyframe times and (F, K, d) tracked positions, included as they are in every batch.
    bound : float
        Half-width of the interior/exterior box (authors and paper: 1).
    reg_bound : float
        Half-width of the random-time box (paper text: 1; authors' configs: 3 or 1).
    fractions : (surface, off-surface)
        Shares of ``n`` (authors: 0.45, 0.45); the random-time share is the rest and must be positive.
    dtype, device
        Of the returned tensors (default device: ``efis_nb.util.device.default_device()``).

    Returns
    -------
    MorphBatch
    """
    from efis_nb.surfaces import sampling

    if seed is not None and generator is not None:
        raise ValueError("give seed or generator, not both")
    gen = generator if generator is not None else torch.Generator().manual_seed(0 if seed is None else int(seed))
    if isinstance(n, bool) or int(n) != n or n < 10:
        raise ValueError(f"n must be an integer >= 10 (the batch is split into surface, off-surface and "
                         f"random-time points), got {n!r}")
    n = int(n)
    if len(fractions) != 2 or not (fractions[0] > 0 and fractions[1] > 0 and fractions[0] + fractions[1] < 1):
        raise ValueError(f"fractions must be (surface, off-surface) shares, positive, summing to less than 1 "
                         f"(the rest are random-time points), got {tuple(fractions)}")
    n_on = math.ceil(float(fractions[0]) * n)
    n_off = math.floor(float(fractions[1]) * n)
    n_surf, n_unif = max(1, n_on // 2), max(1, n_off // 2)
    n_time = max(1, n - n_on - n_off)
    dim0, dim1 = _shape_dim(shape0), _shape_dim(shape1)
    if dim0 is not None and dim1 is not None and dim0 != dim1:
        raise ValueError(f"shape0 and shape1 must have the same dimension, got {dim0} and {dim1}")

    kw = {"dtype": dtype, "device": device}
    x0, n0 = sampling.sample_surface(shape0, n_surf, gen, **kw)
    x1, n1 = sampling.sample_surface(shape1, n_surf, gen, **kw)
    d = x0.shape[1]
    xu0 = sampling.sample_volume(n_unif, d, bound, gen, **kw)
    xu1 = sampling.sample_volume(n_unif, d, bound, gen, **kw)
    xr = sampling.sample_volume(n_time, d, reg_bound, gen, **kw)
    tr = sampling.sample_times(n_time, gen, **kw)
    m = sampling.sample_times(n_surf, gen, **kw)
    lm = None
    if landmarks is not None:
        a, b = landmarks
        lm = (torch.as_tensor(a).to(device=x0.device, dtype=dtype),
              torch.as_tensor(b).to(device=x0.device, dtype=dtype))
    kf = None
    if keyframes is not None:
        if not isinstance(keyframes, (tuple, list)) or len(keyframes) != 2:
            raise ValueError("keyframes must be a pair (times (F,), points (F, K, d)), got "
                             f"{type(keyframes).__name__}")
        kf = tuple(torch.as_tensor(np.asarray(v, dtype=np.float64) if not isinstance(v, torch.Tensor) else v)
                   .to(device=x0.device, dtype=dtype) for v in keyframes)
    return MorphBatch(x0, n0, x1, n1, xu0, xu1, xr, tr, m, 1.0 - m, lm, kf)


def advected_surface_points(flow, batch: MorphBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """The near-surface isometry samples: [phi((x0, 0), ts0); phi((x1, 1), ts1 - 1)] and [ts0; ts1].

    Evaluated without autograd (the authors detach them): (N0 + N1, d) points and (N0 + N1,) times.
    """
    if batch.ts0 is None:
        raise ValueError("the batch has no times ts0, ts1 for its surface samples")
    with torch.no_grad():                         # psi_t(psi_{t0}^{-1}(x)): phi for any flow with psi
        z = flow.psi_inv(*_stack([(batch.x0, 0.0), (batch.x1, 1.0)]))[0]
        ts = torch.cat([batch.ts0, batch.ts1])
        return flow.psi(z, ts)[0], ts


# ---------------------------------------------------------------------------------------- per-term (plain)
def dirichlet_loss(flow, g0: Implicit, g1: Implicit, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """Dirichlet loss, Eq. (11): mean g1(phi((x0, 0), 1))^2 + mean g0(phi((x1, 1), -1))^2.

    phi((x, 0), 1) is evaluated directly (psi_1 o psi_0^{-1}); the authors go through a middle time,
    which the group law makes equal at twice the cost.

    Parameters
    ----------
    flow : EFISFlow
    g0, g1 : implicits of S0, S1
    x0 : (N0, d) points on S0;  x1 : (N1, d) points on S1

    Returns
    -------
    0-d tensor
    """
    return _dirichlet(g1(flow(x0, 0.0, 1.0)), g0(flow(x1, 1.0, -1.0)))


def neumann_loss(flow, g0: Implicit, g1: Implicit, x0: torch.Tensor, n0: torch.Tensor, x1: torch.Tensor,
                 n1: torch.Tensor, *, orientation_agnostic: bool = True) -> torch.Tensor:
    """Neumann loss, Eq. (12): mean 1 - cos(n_x, grad_x [g1(phi((x, 0), 1))]) over S0, plus the same
    with g0(phi((y, 1), -1)) over S1.

    The gradient is the spatial gradient of the deformed implicit f1(x, 0) (Eq. 19) at x, through the
    flow; it is the normal the deformed target implies at x.

    Parameters
    ----------
    flow : EFISFlow
    g0, g1 : implicits
    x0, n0 : (N0, d) points on S0 and unit normals;  x1, n1 : (N1, d) on S1
    orientation_agnostic : bool
        True (default, as the authors' code): the predicted normal is flipped to agree with the given
        one before the cosine, i.e. the integrand is 1 - |cos|, so normals with inconsistent
        orientation (scanned meshes) do no harm. False: the signed 1 - cos of Eq. (12), which also
        penalises inverted normals.

    Returns
    -------
    0-d tensor
    """
    grad0 = _spatial_grad(lambda x: g1(flow(x, 0.0, 1.0)), x0)
    grad1 = _spatial_grad(lambda x: g0(flow(x, 1.0, -1.0)), x1)
    return _neumann(grad0, n0, orientation_agnostic) + _neumann(grad1, n1, orientation_agnostic)


def sign_loss(flow, g0: Implicit, g1: Implicit, xu0: torch.Tensor, xu1: torch.Tensor | None = None, *,
              sharpness: float = SIGN_SHARPNESS, kl: bool = False) -> torch.Tensor:
    """Interior/exterior loss, Eq. (13), both directions, one BCE mean over both halves (the authors'):

    BCE over [sigma(g1(phi((xu0, 0), 1))); sigma(g0(phi((xu1, 1), -1)))] against [sigma(g0(xu0)); sigma(g1(xu1))]

    with sigma(g) = sigmoid(sharpness * g) (paper: 5) standing for the sign. The target is soft, so
    the minimum is not 0 but the mean binary entropy of the targets, reached when the advected signs
    equal the targets. Computed from logits (``binary_cross_entropy_with_logits``), which is the same
    value without the log(sigmoid) round-off.

    Parameters
    ----------
    flow : EFISFlow
    g0, g1 : implicits
    xu0, xu1 : (M0, d), (M1, d) points of the box for each direction (``xu1=None``: the same as xu0)
    kl : bool
        False (default): the BCE of Eq. (13). True: BCE minus the entropy of the targets, i.e. the KL
        divergence KL(target || prediction) >= 0, zero at the minimum. The gradient w.r.t. the flow is
        the same; the value loses the floor, which depends on the batch (0.39 for the demo's shapes of size
        about 1 in [-1, 1]^d, so 39 at lambda_S = 100 in the total) and otherwise dominates the
        total loss late in training, and with it best-loss checkpoint selection.

    Returns
    -------
    0-d tensor
    """
    xu1 = xu0 if xu1 is None else xu1
    with torch.no_grad():                         # the targets are data, not trained
        s0, s1 = g0(xu0), g1(xu1)
    return _sign(g1(flow(xu0, 0.0, 1.0)), g0(flow(xu1, 1.0, -1.0)), s0, s1, sharpness, kl)


def landmark_loss(flow, x0_lm: torch.Tensor, x1_lm: torch.Tensor) -> torch.Tensor:
    """Landmark loss, Eq. (14): mean of (phi((a, 0), 1) - b)^2 over the K x (d + 1) space-time entries,
    plus the same for (phi((b, 1), -1) - a)^2.

    The paper sums squared norms over pairs. The authors take a mean over their (K, d + 1) space-time
    tensors (points with their time column; the advected time t0 + t equals the target's, so that
    column's difference is 0): sum_k |phi((a_k, 0), 1) - b_k|^2 / (K (d + 1)) per direction. This keeps
    lambda_lm independent of K and is what we follow: d / (d + 1) of a mean over the K x d coordinates
    (3/4 in 3D, 2/3 in 2D). The same reduction is the handle term of :mod:`efis_nb.edit.task`.

    Parameters
    ----------
    flow : EFISFlow
    x0_lm, x1_lm : (K, d) corresponding points a on S0 and b on S1

    Returns
    -------
    0-d tensor
    """
    return _landmarks(flow(x0_lm, 0.0, 1.0), flow(x1_lm, 1.0, -1.0), x0_lm, x1_lm)


def keyframe_loss(flow, times, points, *, both_ways: bool = True) -> torch.Tensor:
    """Keyframe loss, Eq. (14) over a sequence (Table 4): for keyframes t_1 < ... < t_F of K tracked points,

    1/P sum_{i<j} [ mean (phi((x_i, t_i), t_j - t_i) - x_j)^2 + mean (phi((x_j, t_j), t_i - t_j) - x_i)^2 ]

    over the K x (d + 1) space-time entries (the time column contributes 0), P = F (F - 1) / 2 (see the
    module docstring). Two keyframes at t = 0 and 1 give :func:`landmark_loss` exactly.

    Evaluated in two batched calls: z_i = psi_{t_i}^{-1}(x_i) for every keyframe (F K points), then
    psi_{t_j}(z_i) for every ordered pair i != j (F (F - 1) K points): phi((x, t_i), t_j - t_i) =
    psi_{t_j}(psi_{t_i}^{-1}(x)) (Eq. 4).

    Parameters
    ----------
    flow : EFISFlow (or any flow with ``psi`` and ``psi_inv`` taking per-point times)
    times : (F,) tensor or sequence of floats, distinct, F >= 2
    points : (F, K, d) tensor, points[i] the positions at times[i]
    both_ways : bool
        True (default): both directions of every pair, as Eq. (14). False: only i -> j for i < j (the
        one-way sum), still divided by P.

    Returns
    -------
    0-d tensor
    """
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"points must be a (F, K, d) tensor, got {type(points).__name__}")
    if not isinstance(times, torch.Tensor):
        times = torch.as_tensor(np.asarray(times, dtype=np.float64), dtype=points.dtype, device=points.device)
    times, points = _check_keyframes("keyframes", (times, points), flow.dim, points)
    return _keyframes(flow, times, points, both_ways)


def isometry_loss(flow, x: torch.Tensor, t) -> torch.Tensor:
    """Isometry regularisation, Eq. (15): mean over points and d x d entries of (J^T J - I)^2, J = J_psi_t(x).

    (The authors write J J^T - I, whose entries have the same squared sum: J^T J and J J^T share their
    eigenvalues.)

    Parameters
    ----------
    flow : EFISFlow
    x : (N, d);  t : scalar or (N,) times

    Returns
    -------
    0-d tensor
    """
    return _isometry(flow.jacobian(x, t))


def volume_loss(flow, x: torch.Tensor, t) -> torch.Tensor:
    """Volume regularisation, Eq. (16): mean (log det J_psi_t(x))^2, the log-det being the analytic
    sum of the coupling log-scales (Sec. 5.1).

    Parameters
    ----------
    flow : EFISFlow
    x : (N, d);  t : scalar or (N,) times

    Returns
    -------
    0-d tensor
    """
    return _volume(flow.psi(x, t)[1])


def time_loss(flow, x: torch.Tensor, t) -> torch.Tensor:
    """Time regularisation, Eq. (17): mean |d psi_t(x) / dt|^2 at fixed x (forward mode in t).

    Parameters
    ----------
    flow : EFISFlow
    x : (N, d);  t : scalar or (N,) times

    Returns
    -------
    0-d tensor
    """
    return _time(flow.dpsi_dt(x, t))


# ---------------------------------------------------------------------------------------- all terms, shared passes
def morph_losses(flow, g0: Implicit, g1: Implicit, batch: MorphBatch, weights: LossWeights | None = None, *,
                 orientation_agnostic: bool = True, sharpness: float = SIGN_SHARPNESS, sign_kl: bool = False,
                 bend_stretch_points: int | None = None, bend_stretch_weighting: str = "paper",
                 bend_stretch_reduction: str = "entries") -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The morphing loss sum_k lambda_k L_k (Sec. 5, 5.1) with the network passes shared.

    The terms and their reductions are those of the module docstring (the authors' effective
    objective). Passes: for an :class:`~efis_nb.flow.efis_flow.EFISFlow` both ways (S0 at t = 0 to t = 1, and S1
    back) and the regularisers share a few batched calls with per-point times (see
    :func:`_fused_terms`); the Neumann gradient comes from forward-mode Jacobians (no double backward
    through the flow). Other flows with the psi interface (a Neural Flow) take two batched calls per way
    and an autograd Neumann gradient (:func:`_per_way_terms`); tests check that both paths agree.

    Parameters
    ----------
    flow : EFISFlow
    g0, g1 : implicits of S0 and S1 (keep their parameters frozen: only the flow is trained)
    batch : MorphBatch
    weights : LossWeights, optional (paper values by default)
    orientation_agnostic : bool
        Neumann normals up to sign (default, as the authors); see :func:`neumann_loss`.
    sharpness : float
        sigma(g) = sigmoid(sharpness g) in Eq. (13) (paper: 5).
    sign_kl : bool
        Report the sign term as a KL divergence (its BCE minus the targets' entropy): same gradient,
        floor 0 instead of a batch-dependent entropy; see :func:`sign_loss` (``kl``).
    bend_stretch_points : int, optional
        The bending and stretching terms (when weighted) use the first this many surface samples of
        each shape (default: all of them); they need the batch's times ts0, ts1.
    bend_stretch_weighting : str
        The change-of-variables weight of Eq. (A9), one of :data:`efis_nb.losses.thin_shell.WEIGHTINGS` (default
        ``"paper"``).
    bend_stretch_reduction : str
        ``"entries"`` (default, the authors' mean over the d x d entries, as in editing) or ``"frobenius"``
        (:data:`efis_nb.losses.thin_shell.REDUCTIONS`).

    Returns
    -------
    total : 0-d tensor
        sum_k weights.k * terms[k], differentiable w.r.t. the flow parameters.
    terms : dict[str, 0-d tensor]
        Unweighted values of the terms computed: the keys of :class:`LossWeights` whose weight is
        positive (``landmarks`` only when the batch has landmarks).
    """
    w = LossWeights() if weights is None else weights
    if not isinstance(w, LossWeights):
        raise TypeError(f"weights must be a LossWeights, got {type(w).__name__}")
    if not isinstance(batch, MorphBatch):
        raise TypeError(f"batch must be a MorphBatch, got {type(batch).__name__}")
    if batch.dim != flow.dim:
        raise ValueError(f"batch points are {batch.dim}D but the flow is {flow.dim}D")
    on = {k: v > 0 for k, v in w.as_dict().items()}
    on["landmarks"] = on["landmarks"] and batch.landmarks is not None
    on["keyframes"] = on["keyframes"] and batch.keyframes is not None
    if not any(on.values()):
        raise ValueError("every loss weight is zero (or only landmarks / keyframes are weighted and the batch "
                         "has none): nothing to compute")
    shell = {k: on.pop(k) for k in ("keyframes", "bending", "stretching")}
    outer_grad = torch.is_grad_enabled()
    terms = {}
    if any(on.values()):
        if hasattr(flow, "psi_inv_derivatives"):
            terms = _fused_terms(flow, g0, g1, batch, on, orientation_agnostic, sharpness, sign_kl, outer_grad)
        else:
            terms = _per_way_terms(flow, g0, g1, batch, on, orientation_agnostic, sharpness, sign_kl,
                                   outer_grad)
    if shell["keyframes"]:
        terms["keyframes"] = _keyframes(flow, *batch.keyframes, True)
    if shell["bending"] or shell["stretching"]:
        terms.update(bend_stretch_terms(flow, g0, g1, batch, n_points=bend_stretch_points,
                                        weighting=bend_stretch_weighting, reduction=bend_stretch_reduction,
                                        which=tuple(k for k in ("bending", "stretching") if shell[k])))

    wd = w.as_dict()
    terms = {k: terms[k] for k in wd if k in terms}                                   # canonical order
    total = sum(wd[k] * v for k, v in terms.items())
    if not outer_grad:
        total = total.detach()
        terms = {k: v.detach() for k, v in terms.items()}
    return total, terms


def _per_way_terms(flow, g0, g1, batch, on, orientation_agnostic, sharpness, sign_kl,
                   outer_grad) -> dict[str, torch.Tensor]:
    """The terms for any flow with the psi interface (e.g. a Neural Flow): two batched passes per way
    (:func:`_one_way`), then one forward-mode call for the regularisers."""
    terms: dict[str, torch.Tensor] = {}
    surf = on["dirichlet"] or on["neumann"]
    # the Neumann gradients need autograd even when the caller evaluates under no_grad
    with torch.enable_grad() if on["neumann"] else contextlib.nullcontext():
        ways = []                                 # way 0: from S0 at t0 = 0 to t = 1; way 1: back from S1
        for side, (x_surf, xu, g_dst, t_from, t_to) in enumerate(((batch.x0, batch.xu0, g1, 0.0, 1.0),
                                                                  (batch.x1, batch.xu1, g0, 1.0, 0.0))):
            parts = {}
            if surf:
                parts["surf"] = x_surf.detach().requires_grad_(True) if on["neumann"] else x_surf
            if on["sign"]:
                parts["unif"] = xu
            if on["landmarks"]:
                parts["lm"] = batch.landmarks[side]
            ways.append(_one_way(flow, g_dst, parts, t_from, t_to, on["neumann"], outer_grad))
        if on["dirichlet"]:
            terms["dirichlet"] = _dirichlet(ways[0]["g_surf"], ways[1]["g_surf"])
        if on["neumann"]:
            terms["neumann"] = (_neumann(ways[0]["grad"], batch.n0, orientation_agnostic)
                                + _neumann(ways[1]["grad"], batch.n1, orientation_agnostic))
    if on["sign"]:
        with torch.no_grad():                     # the targets are data, not trained
            s0, s1 = g0(batch.xu0), g1(batch.xu1)
        terms["sign"] = _sign(ways[0]["g_unif"], ways[1]["g_unif"], s0, s1, sharpness, sign_kl)
    if on["landmarks"]:
        a, b = batch.landmarks
        terms["landmarks"] = _landmarks(ways[0]["y_lm"], ways[1]["y_lm"], a, b)
    if on["iso"] or on["vol"] or on["time"]:
        adv = advected_surface_points(flow, batch) if (on["iso"] and batch.ts0 is not None) else None
        terms.update(_regularisers(flow, batch, adv, on))
    return terms


def _fused_terms(flow, g0, g1, batch, on, orientation_agnostic, sharpness, sign_kl,
                 outer_grad) -> dict[str, torch.Tensor]:
    """The terms for an :class:`~efis_nb.flow.efis_flow.EFISFlow`, both ways in the same batched calls.

    Every call takes per-point times, so the two ways (from S0 at t = 0 to 1 and back from S1) share
    calls:

    1. ``psi_inv_derivatives`` on [x0 @ 0; x1 @ 1] (Neumann only): z = psi_from^{-1}(x) and
       J_inv = d psi_from^{-1}/dx at once;
    2. ``psi_inv`` on the other points: [xu0 @ 0; xu1 @ 1; landmarks] (and the surface points when
       there is no Neumann term);
    3. ``psi_derivatives(..., with_dt=False)`` on [z0 @ 1; z1 @ 0]: the surface images y with J_psi_to
       (no time direction, which halves the tangent products of the x; y; z layers);
    4. ``psi`` on the rest at t_to (uniform points, landmarks);
    5. without autograd, ``psi`` on [z0 @ ts0; z1 @ ts1]: the advected surface samples (detached), then
       ``psi_derivatives`` on [xr @ tr; advected @ ts]: J, log-det and d psi/dt for Eq. (15)-(17).

    Neumann by forward mode, no double backward through the flow: grad_x g(phi(x)) = J_phi^T grad g(y)
    with J_phi = J_psi_to(z) J_inv, so the gradient is J_inv^T (J_psi_to^T grad g(y)).
    """
    terms: dict[str, torch.Tensor] = {}
    surf, neu = on["dirichlet"] or on["neumann"], on["neumann"]
    lm = batch.landmarks if on["landmarks"] else None
    x0, x1 = batch.x0, batch.x1
    z: dict[str, torch.Tensor] = {}
    J_inv = None
    if neu:
        z_s, _, J_inv = flow.psi_inv_derivatives(*_stack([(x0, 0.0), (x1, 1.0)]))
        z["s0"], z["s1"] = torch.split(z_s, [x0.shape[0], x1.shape[0]])
    inv = {}                                                   # key: (points, t_from)
    if surf and not neu:
        inv.update(s0=(x0, 0.0), s1=(x1, 1.0))
    if on["sign"]:
        inv.update(u0=(batch.xu0, 0.0), u1=(batch.xu1, 1.0))
    if lm is not None:
        inv.update(lm0=(lm[0], 0.0), lm1=(lm[1], 1.0))
    z.update(_call(lambda x, t: flow.psi_inv(x, t)[0], inv))

    to = {"s0": 1.0, "s1": 0.0, "u0": 1.0, "u1": 0.0, "lm0": 1.0, "lm1": 0.0}   # t_to of each part
    y: dict[str, torch.Tensor] = {}
    if neu:     # images of the surface points with J_psi_to (spatial directions only: t_to is fixed)
        y_s, _, J_to, _ = flow.psi_derivatives(*_stack([(z["s0"], 1.0), (z["s1"], 0.0)]), with_dt=False)
        y["s0"], y["s1"] = torch.split(y_s, [x0.shape[0], x1.shape[0]])
    if on["iso"] or on["vol"] or on["time"]:
        adv = None
        if on["iso"] and batch.ts0 is not None:
            if "s0" in z:          # the surface latents are at hand: carry them to ts (no autograd)
                with torch.no_grad():
                    pts = flow.psi(*_stack([(z["s0"].detach(), batch.ts0), (z["s1"].detach(), batch.ts1)]))[0]
                adv = (pts, torch.cat([batch.ts0, batch.ts1]))
            else:
                adv = advected_surface_points(flow, batch)
        terms.update(_regularisers(flow, batch, adv, on))
    fwd = {k: (z[k], to[k]) for k in ("s0", "s1", "u0", "u1", "lm0", "lm1") if k in z and k not in y}
    y.update(_call(lambda x, t: flow.psi(x, t)[0], fwd))

    g: dict[str, torch.Tensor] = {}
    grads = {}
    for side, g_dst in (("0", g1), ("1", g0)):
        parts = {k: y[k + side] for k in ("s", "u") if k + side in y}
        if neu:
            with torch.enable_grad():
                ys = y["s" + side]
                ys = ys if ys.requires_grad else ys.detach().requires_grad_(True)
                parts["s"] = ys
                g.update({k + side: v for k, v in _batched(g_dst, parts).items()})
                (dg,) = torch.autograd.grad(g["s" + side].sum(), ys, create_graph=outer_grad)
            grads[side] = dg
        else:
            g.update({k + side: v for k, v in _batched(g_dst, parts).items()})
    if on["dirichlet"]:
        terms["dirichlet"] = _dirichlet(g["s0"], g["s1"])
    if neu:
        v = J_to.transpose(1, 2) @ torch.cat([grads["0"], grads["1"]]).unsqueeze(2)     # J_psi_to^T grad g
        grad = (J_inv.transpose(1, 2) @ v).squeeze(2)                                   # J_inv^T (...)
        gr0, gr1 = torch.split(grad, [x0.shape[0], x1.shape[0]])
        terms["neumann"] = (_neumann(gr0, batch.n0, orientation_agnostic)
                            + _neumann(gr1, batch.n1, orientation_agnostic))
    if on["sign"]:
        with torch.no_grad():                     # the targets are data, not trained
            s0, s1 = g0(batch.xu0), g1(batch.xu1)
        terms["sign"] = _sign(g["u0"], g["u1"], s0, s1, sharpness, sign_kl)
    if lm is not None:
        terms["landmarks"] = _landmarks(y["lm0"], y["lm1"], *lm)
    return terms


class _TimeReversed:
    """The flow with time reversed, phi_rev((x, t0), t) = phi((x, 1 - t0), -t), so psi_rev_t = psi_{1-t}.

    Only the part of the API that :mod:`efis_nb.losses.thin_shell` uses: with it, D_rev = phi_rev((x, t), -t) =
    phi((x, 1 - t), t) carries a point back to S1 at time 1, which makes the App. C energies from S1's side
    the editing energies of the reversed flow. Spatial Jacobians are those of psi_{1-t} (no d/dt).
    """

    def __init__(self, flow):
        self.flow, self.dim = flow, flow.dim

    def __call__(self, x, t0, t):
        return self.flow(x, _one_minus(t0), _neg(t))

    def psi_inv_derivatives(self, y, t):
        return self.flow.psi_inv_derivatives(y, _one_minus(t))

    def psi_derivatives(self, x, t, with_dt: bool = True):
        if with_dt:
            raise ValueError("_TimeReversed gives spatial derivatives only (with_dt=False)")
        return self.flow.psi_derivatives(x, _one_minus(t), with_dt=False)


def _one_minus(t):
    return 1.0 - t


def _neg(t):
    return -t


def bend_stretch_terms(flow, g0: Implicit, g1: Implicit, batch: MorphBatch, *, n_points: int | None = None,
                       weighting: str = "paper", reduction: str = "entries",
                       which=("bending", "stretching")) -> dict[str, torch.Tensor]:
    """Bending (Eq. A7) and stretching (Eq. A8) of App. C as morphing regularisers (module docstring).

    From S0: :func:`efis_nb.losses.thin_shell.editing_energies` (flow, g0) at the samples x0 and their times ts0
    (``points="advected"``: x = phi((x0, 0), ts0)); from S1: the same for the time-reversed flow, g1, the
    samples x1 and times 1 - ts1. Each side's mean over its points, summed ("mean + mean"), reduced as
    ``reduction`` says (default ``"entries"``: the authors' mean over the N x d x d entries, the per-point
    ||.||_F^2 / d^2, as the editing loss).

    Parameters
    ----------
    flow : EFISFlow;  g0, g1 : implicits (twice differentiable);  batch : MorphBatch with ts0, ts1
    n_points : int, optional   the first this many samples of each shape (default: all)
    weighting : str            Eq. (A9)'s weight, :data:`efis_nb.losses.thin_shell.WEIGHTINGS`
    reduction : str            :data:`efis_nb.losses.thin_shell.REDUCTIONS` (``"entries"`` or ``"frobenius"``)
    which : tuple              the terms to return, among ``"bending"``, ``"stretching"``

    Returns
    -------
    dict name -> 0-d tensor
    """
    if batch.ts0 is None:
        raise ValueError("the bending and stretching terms need the batch's surface times ts0, ts1 "
                         "(sample_morph_batch draws them)")
    if n_points is not None and (isinstance(n_points, bool) or int(n_points) != n_points or n_points < 1):
        raise ValueError(f"n_points must be a positive int or None, got {n_points!r}")
    k = slice(None) if n_points is None else slice(0, int(n_points))
    scale = thin_shell.reduction_scale(flow.dim, reduction)
    out = {name: 0.0 for name in which}
    for f, g, y, t in ((flow, g0, batch.x0[k], batch.ts0[k]), (_TimeReversed(flow), g1, batch.x1[k],
                                                               1.0 - batch.ts1[k])):
        e = thin_shell.editing_energies(f, g, y, t, weighting=weighting, points="advected")
        for name in which:
            out[name] = out[name] + scale * e[f"{name}_mean"]
    return out


def _regularisers(flow, batch, adv, on) -> dict[str, torch.Tensor]:
    """Eq. (15)-(17) from one forward-mode call at [xr @ tr; adv] (adv: detached (points, times) or None).

    Volume and time at (xr, tr) only; isometry as the mean there plus the mean at the advected samples.
    """
    xr, tr = batch.xr, batch.tr
    n = xr.shape[0]
    if adv is not None:
        xr, tr = torch.cat([xr, adv[0]]), torch.cat([tr, adv[1]])
    _, logdet, J, dy_dt = flow.psi_derivatives(xr, tr, with_dt=on["time"])
    terms = {}
    if on["iso"]:
        terms["iso"] = _isometry(J[:n]) + (_isometry(J[n:]) if adv is not None else 0.0)
    if on["vol"]:
        terms["vol"] = _volume(logdet[:n])
    if on["time"]:
        terms["time"] = _time(dy_dt[:n])
    return terms


def _stack(parts) -> tuple[torch.Tensor, torch.Tensor]:
    """Concatenate (points (n, d), time: float or (n,) tensor) pairs into points (N, d), times (N,)."""
    parts = list(parts)
    xs = [p for p, _ in parts]
    ts = [t if isinstance(t, torch.Tensor) else xs[i].new_full((xs[i].shape[0],), t)
          for i, (_, t) in enumerate(parts)]
    if len(parts) == 1:
        return xs[0], ts[0]
    return torch.cat(xs), torch.cat(ts)


def _call(fn, parts: dict[str, tuple[torch.Tensor, object]]) -> dict[str, torch.Tensor]:
    """``fn(points, times)`` once on the concatenation of ``parts`` (key: (points, time)), split back."""
    if not parts:
        return {}
    sizes = [p.shape[0] for p, _ in parts.values()]
    return dict(zip(parts, torch.split(fn(*_stack(parts.values())), sizes)))


def _one_way(flow, g_dst, parts: dict[str, torch.Tensor], t_from: float, t_to: float, neumann: bool,
             create_graph: bool) -> dict[str, torch.Tensor]:
    """phi((x, t_from), t_to - t_from) = psi_{t_to}(psi_{t_from}^{-1}(x)) for every part in two batched
    passes, g_dst at the surface and uniform images, and grad_x g_dst(phi(x)) for the Neumann term.

    Returns a dict with ``z_<part>`` (latent points), ``y_<part>`` (images), ``g_surf``, ``g_unif``
    and ``grad`` where they apply. The ``adv`` part only goes through the first pass.
    """
    out = {}
    if not parts:
        return out
    z = _batched(lambda x: flow.psi_inv(x, t_from)[0], parts)                     # psi_{t_from}^{-1}(x)
    out.update({f"z_{k}": v for k, v in z.items()})
    z.pop("adv", None)
    if neumann and hasattr(flow, "psi_derivatives"):
        # Neumann by forward mode (no double backward through the flow): with z = psi_from^{-1}(x),
        # grad_x g(phi(x)) = J_phi^T grad g(y), J_phi = J_psi_to(z) J_psi_from(z)^{-1}.
        zs = z.pop("surf")
        y_s, _, J_to, _ = flow.psi_derivatives(zs, t_to)
        J_from = flow.psi_derivatives(zs, t_from)[2]
        with torch.enable_grad():
            yg = y_s if y_s.requires_grad else y_s.detach().requires_grad_(True)
            g_s = g_dst(yg)
            (dg,) = torch.autograd.grad(g_s.sum(), yg, create_graph=create_graph)
        v = (J_to.transpose(1, 2) @ dg.unsqueeze(2))                                # J_to^T grad g
        out["grad"] = torch.linalg.solve(J_from.transpose(1, 2), v).squeeze(2)       # J_from^{-T} v
        out["z_surf"], out["y_surf"], surf_g = zs, y_s, g_s
    else:
        surf_g = None
    y = _batched(lambda x: flow.psi(x, t_to)[0], z)                                # psi_{t_to}(z)
    out.update({f"y_{k}": v for k, v in y.items()})
    gy = _batched(g_dst, {k: y[k] for k in ("surf", "unif") if k in y})
    out.update({f"g_{k}": v for k, v in gy.items()})
    if surf_g is not None:
        out["g_surf"] = surf_g
    elif neumann:
        (out["grad"],) = torch.autograd.grad(gy["surf"].sum(), parts["surf"], create_graph=create_graph)
    return out


# ---------------------------------------------------------------------------------------- kernels (private)
def _dirichlet(g1_y0: torch.Tensor, g0_y1: torch.Tensor) -> torch.Tensor:
    return g1_y0.pow(2).mean() + g0_y1.pow(2).mean()


def _neumann(grad: torch.Tensor, normal: torch.Tensor, orientation_agnostic: bool) -> torch.Tensor:
    cos = F.cosine_similarity(grad, normal, dim=-1, eps=1e-12)                          # (N,)
    if orientation_agnostic:
        cos = cos.abs()            # flip the predicted normal to agree with the given one
    return (1.0 - cos).mean()


def _sign(pred0: torch.Tensor, pred1: torch.Tensor, target0: torch.Tensor, target1: torch.Tensor,
          sharpness: float, kl: bool = False) -> torch.Tensor:
    """One BCE mean over both directions (the authors' ``BCELoss`` on the concatenation), from logits."""
    logits = sharpness * torch.cat([pred0, pred1])
    target_g = torch.cat([target0, target1])
    target = torch.sigmoid(sharpness * target_g)
    bce = F.binary_cross_entropy_with_logits(logits, target)
    if kl:   # minus the entropy of the soft targets (a constant for the flow): KL(target || prediction)
        bce = bce - F.binary_cross_entropy_with_logits(sharpness * target_g, target).detach()
    return bce


def _space_time_mean(diff: torch.Tensor) -> torch.Tensor:
    """Mean of diff^2 over N x (d + 1) entries, diff (N, d) the spatial part of a space-time difference whose
    time column is 0 (the authors' reduction of their (N, d + 1) landmark tensors)."""
    return diff.pow(2).sum() / (diff.shape[0] * (diff.shape[1] + 1))


def _landmarks(y0: torch.Tensor, y1: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return _space_time_mean(y0 - b) + _space_time_mean(y1 - a)      # means over the K x (d + 1) entries


def _keyframes(flow, times: torch.Tensor, points: torch.Tensor, both_ways: bool) -> torch.Tensor:
    """See :func:`keyframe_loss`; times (F,), points (F, K, d), checked."""
    F_, K, d = points.shape
    z = flow.psi_inv(points.reshape(F_ * K, d), times.repeat_interleave(K))[0].reshape(F_, K, d)
    i, j = torch.triu_indices(F_, F_, 1, device=points.device)             # the P pairs i < j
    if both_ways:
        i, j = torch.cat([i, j]), torch.cat([j, i])
    y = flow.psi(z[i].reshape(-1, d), times[j].repeat_interleave(K))[0]    # psi_{t_j}(psi_{t_i}^{-1}(x_i))
    n_pairs = F_ * (F_ - 1) / 2
    return _space_time_mean(y - points[j].reshape(-1, d)) * (len(i) / n_pairs)


def _isometry(J: torch.Tensor) -> torch.Tensor:
    d = J.shape[-1]
    JtJ = J.transpose(-1, -2) @ J                                                      # (N, d, d)
    eye = torch.eye(d, dtype=J.dtype, device=J.device)
    return (JtJ - eye).pow(2).mean()                                  # mean over N x d x d entries


def _volume(logdet: torch.Tensor) -> torch.Tensor:
    return logdet.pow(2).mean()


def _time(dy_dt: torch.Tensor) -> torch.Tensor:
    return dy_dt.pow(2).sum(-1).mean()


def _spatial_grad(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """grad_x fn(x) for fn: (N, d) -> (N,), (N, d); a graph is kept only if the caller records one."""
    create = torch.is_grad_enabled()
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(fn(xg).sum(), xg, create_graph=create)
    return grad


def _batched(fn, parts: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Apply ``fn`` once to the concatenation of ``parts`` (along dim 0) and split its output back."""
    if not parts:
        return {}
    keys = list(parts)
    sizes = [parts[k].shape[0] for k in keys]
    out = fn(torch.cat([parts[k] for k in keys]) if len(keys) > 1 else parts[keys[0]])
    return dict(zip(keys, torch.split(out, sizes)))


def _check_points(name: str, x, d: int, ref: torch.Tensor) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (N, {d}), got {type(x).__name__}")
    if x.ndim != 2 or x.shape[1] != d:
        raise ValueError(f"{name} must have shape (N, {d}), got {tuple(x.shape)}")
    if x.dtype != ref.dtype or x.device != ref.device:
        raise TypeError(f"{name} is {x.dtype} on {x.device} but MorphBatch.x0 is {ref.dtype} on {ref.device}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or infinite values")


def _check_keyframes(name: str, kf, d: int, ref: torch.Tensor):
    if not isinstance(kf, (tuple, list)) or len(kf) != 2:
        raise ValueError(f"{name} must be a pair (times (F,), points (F, K, d)), got {type(kf).__name__}")
    times, points = kf
    if not isinstance(points, torch.Tensor) or points.ndim != 3 or points.shape[2] != d:
        got = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
        raise ValueError(f"{name}: points must be a (F, K, {d}) tensor, got {got}")
    F_ = points.shape[0]
    if F_ < 2 or points.shape[1] < 1:
        raise ValueError(f"{name}: need at least 2 keyframes of at least 1 point, got points of shape "
                         f"{tuple(points.shape)}")
    times = _check_times(f"{name} times", times, F_, ref)
    if points.dtype != ref.dtype or points.device != ref.device:
        raise TypeError(f"{name}: points are {points.dtype} on {points.device}, expected {ref.dtype} on {ref.device}")
    if not torch.isfinite(points).all():
        raise ValueError(f"{name}: points contain NaN or infinite values")
    if torch.unique(times).numel() != F_:
        raise ValueError(f"{name}: keyframe times must be distinct, got {times.tolist()}")
    return times, points


def _check_times(name: str, t, n: int, ref: torch.Tensor) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a tensor of shape ({n},), got {type(t).__name__}")
    if t.shape == (n, 1):
        t = t[:, 0]
    if t.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) or ({n}, 1) to match its {n} points, got {tuple(t.shape)}")
    if t.dtype != ref.dtype or t.device != ref.device:
        raise TypeError(f"{name} is {t.dtype} on {t.device} but MorphBatch.x0 is {ref.dtype} on {ref.device}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return t


def _shape_dim(shape) -> int | None:
    if hasattr(shape, "dim") and isinstance(shape.dim, int):
        return shape.dim
    if hasattr(shape, "vertices"):
        return 3
    return None
