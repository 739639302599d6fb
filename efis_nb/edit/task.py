"""Thin-shell editing (Sec. 8, App. C): train a flow that moves handles x0 -> x1 while S follows as a shell.

Only the source S = {g = 0} and K handle pairs (x0 on S, x1 where it must go) are given. :func:`edit`
trains an :class:`~efis_nb.flow.efis_flow.EFISFlow` phi with

    L = lambda_lm L_lm + lambda_bend L_bend + lambda_stretch L_stretch + lambda_T L_T

* L_lm, Eq. (14), both directions: phi((x0, 0), 1) = x1 and phi((x1, 1), -1) = x0
  (:func:`efis_nb.losses.terms.landmark_loss`: a mean over K x (d + 1) entries, the authors' reduction:
  their handles are (K, d + 1) space-time tensors, time 0 for x0 and 1 for x1, whose time column's
  difference is 0 after advection, so the term is d / (d + 1) of a mean over the K x d coordinates);
* L_bend (Eq. A7) and L_stretch (Eq. A8) of :mod:`efis_nb.losses.thin_shell`, with the weight w of Eq. (A9),
  at samples y of S, at t = 1 or at a uniform time per sample (Fig. 21, :attr:`EditConfig.energy_times`);
* L_T, Eq. (17): mean |d psi_t(x) / dt|^2 at uniform (x, t) in [-1, 1]^d x [0, 1]
  (:func:`efis_nb.losses.terms.time_loss`).

The edited shape at time t is S~_t = {g~_t = 0}, g~_t(x) = g(phi((x, t), -t)) (= f0 of Eq. 18 with
g0 = g): :meth:`EditResult.field`, a space-time field for meshing, the scrubber and filmstrips.

Weights (:class:`EditConfig`): lambda_lm = 1e4 (Sec. 8 via Sec. 6.3, and the authors' "D"),
lambda_bend = 0.1, lambda_stretch = 10 (Sec. 8, the authors' "B", "S"), and lambda_T: the paper writes 10,
the authors' editing configs (experiments/edition/morph_bar.yaml, morph_tube.yaml) use 1.0. We use the
paper's 10 by default (``time_weight="paper"``) because the issue asks to follow the paper unless measured
worse; ``time_weight="authors"`` gives 1.0 (notebook 05 measures both on the same edit).

What the paper leaves open, and what we do (each choice against the equations)
------------------------------------------------------------------------------
The authors' code (src/losses/loss_edition.py, src/dataset.py ``sample_edition``, train.py) decides where
the paper is silent; where it differs from the paper's equations we follow the paper and keep theirs as
a named option:

* **Where the energies are evaluated.** Eq. (A9): over the edited surface S~, through x = D^{-1}(y),
  y in S (``points="advected"``, default). The authors evaluate at the rest samples y themselves
  (``points="rest"``).
* **Where w enters.** Eq. (A9): w multiplies the per-point energy (``weighting="paper"``, default); the
  authors square w M, i.e. w^2 L (``weighting="authors"``). See :mod:`efis_nb.losses.thin_shell`.
* **At which times.** "Intermediate times (and not only t = 1)" (Sec. 8): the authors draw one time
  t ~ U(0, 1) per surface sample whenever the time term is on (``energy_times="all"``, default).
  ``"final"`` evaluates at t = 1 only (the Fig. 20/21 ablation).
* **Reduction.** App. C writes ||.||_F^2; the authors take the mean over the d x d entries of the
  matrices, ((w M)^2).mean(), i.e. ||.||_F^2 / d^2, and the weights 0.1 and 10 were tuned with it. As in
  :mod:`efis_nb.losses.terms` (isometry), we keep the authors' reduction so the paper's weights have the
  paper's effect (``reduction="entries"``, default); ``"frobenius"`` is the plain ||.||_F^2 mean. The
  bending-stretching morphing regulariser (:func:`efis_nb.losses.terms.bend_stretch_terms`) uses the same
  convention and the same weights (:data:`efis_nb.losses.thin_shell.REDUCTIONS`).
* **How many samples** (:attr:`EditConfig.batch_split`, :func:`edit_batch_counts`). The authors' train.py
  never calls their ``dataset.sample_edition``: every step draws ``dataset[e]``, the morphing batch of
  ``SpaceTimePointCloudNI`` with its defaults ``fraction_on_surface = fraction_off_surface = 0.45``. Of a
  batch of B points (B = 3000 in their edit configs) that is ceil(0.45 B) surface samples, of which the
  closure passes the first half to the energies (0.225 B: 675), floor(0.45 B) box points that the
  editing loss ignores, and the remaining B - ceil(0.45 B) - floor(0.45 B) (0.1 B: 300) uniform
  space-time points for Eq. (17) in [-1, 1]^3 x [0, 1] (their ``size: 1``): ``batch_split="authors"``.
  Default ``"sample_edition"``: the split of their (unused) ``sample_edition``, half the batch on S, of
  which the energies take half (0.25 B), and the other half (0.5 B) for Eq. (17): the same energy
  samples for a batch of the same size and 5x the time term's points (a lower-variance Eq. 17 for the
  same number of energy evaluations, which are the expensive part). Measured (ci preset bar twist, 90
  degrees, batch 400, 100 steps, one seed): handles reached to a mean / max of 1.40e-3 / 2.31e-3 with
  ``"sample_edition"`` and 1.83e-3 / 3.09e-3 with ``"authors"``, bending at t = 1 6.67 and 6.64,
  stretching 0.090 and 0.091, 7.8 s and 7.5 s of training: close, the default slightly better on the
  handles, so it stays (not measured at the paper preset). Before issue 26 this docstring
  called that split the authors'; it is not what their training ran. ``energy_share`` /
  ``time_share`` override either split. Surface samples are uniform by area (theirs concentrate towards
  face centroids, see :mod:`efis_nb.losses.terms`).
* **Training.** Adam with the authors' schedule (:class:`efis_nb.training.trainer.Schedule`: best weights on a
  2.5 % gain, restart at lr/10 at 80 % or once the best loss is below 1, reload on a 20x explosion;
  no early stop, which their editing loss never triggers since it has no Dirichlet term); paper preset:
  batch 3000, lr 5e-5, 45001 steps (their tube config; the bar config's ``n_epochs: 45`` reads as a
  typo). The paper preset starts as the authors' (``flow_init="authors"``: a SIREN draw and their edit
  ``init_id``, :mod:`efis_nb.training.warmup`); laptop and ci start at the identity exactly (the choice
  measured on morphs, :class:`~efis_nb.training.settings.TrainConfig` ``flow_init``; not measured on edits); no
  jitter of the surface samples (theirs: N(0, (0.002 / (step + 1))^2), below 2e-5 after 100 steps).
* **Their t = 1 branch.** Without the time term their code evaluates phi((y, 0), -1) (time 0 to -1),
  not D = phi((x, 1), -1); their configs always have the time term, so that branch never ran. Our
  ``energy_times="final"`` uses D of App. C.

Headless: ``python -m efis_nb edit CONFIG.yaml`` trains an edit from a YAML edit config (format in
:mod:`efis_nb.runs.config`, examples in configs/edit/) into a run folder (:func:`efis_nb.runs.jobs.run_edit`, through
:func:`build_edit_trainer`).

Checkpoints, resume, seeds: as :func:`efis_nb.morphing.task.morph` (the same :class:`~efis_nb.training.trainer.Trainer`):
written atomically, loadable on a CPU, ``resume=True`` continues bit for bit, ``seed`` fixes the flow's
initialisation and every batch. This module reuses train.py's public pieces and changes nothing there.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from efis_nb.losses import thin_shell
from efis_nb.losses.terms import landmark_loss, time_loss
from efis_nb.morphing.fields import SpaceTimeField, f0
from efis_nb.surfaces.spec import shape_identity
from efis_nb.training.checkpoint import _plain
from efis_nb.training.settings import AUTHORS_SCHEDULE, TrainConfig, _check_known
from efis_nb.training.trainer import Trainer
from efis_nb.util.device import check_device, default_device

__all__ = ["AffineFlow", "EDIT_BATCH_SPLITS", "EDIT_PRESETS", "EditBatch", "EditConfig", "EditField", "EditResult",
           "EditWarning", "TIME_WEIGHTS",
           "build_edit_trainer", "edit", "edit_batch_counts", "edit_config", "edit_losses", "handle_errors",
           "sample_edit_batch"]

#: |g(x0)| above which a handle is reported as off the surface (an :class:`EditWarning`).
HANDLE_OFF_SURFACE = 0.02


class EditWarning(UserWarning):
    """Something in an edit's input looks unintended (handles off the surface)."""


#: lambda_T of the time term (Eq. 17) in an edit: the paper's Sec. 8 value and the authors' configs'.
TIME_WEIGHTS = {"paper": 10.0, "authors": 1.0}
ENERGY_TIMES = ("all", "final")
REDUCTIONS = thin_shell.REDUCTIONS
#: The named edit batch splits (:attr:`EditConfig.batch_split`, :func:`edit_batch_counts`).
EDIT_BATCH_SPLITS = ("sample_edition", "authors")

#: Training presets of an edit (overrides of :class:`efis_nb.training.settings.TrainConfig`), the authors' schedule
#: in each. ``paper``: the authors' editing configs (paper flow, batch 3000, lr 5e-5, 45001 steps).
#: ``laptop``: flow preset "laptop" (6 layers, 2 x 64), batch 1000 (250 energy samples, 500 time points),
#: 200 steps at lr 1e-3: the bar's 90-degree twist reached its handles to 1.4e-3 in 300 steps (87 s on
#: the shared 2-core CPU at load 3.8), 200 keep notebook 05 within its budget. ``ci``: flow preset "ci",
#: batch 400, 100 steps (the bar's bend and twist reached their handles to 3.3e-3 and 2.1e-3; 150 steps
#: gave 1.7e-3 in 20 s on a quiet machine).
EDIT_PRESETS: dict[str, dict] = {
    "paper": dict(AUTHORS_SCHEDULE, steps=45001, batch_size=3000, lr=5e-5, weight_decay=1e-5, grad_clip=1.0,
                  flow_preset="paper", callback_every=500, checkpoint_every=1000, flow_init="authors"),
    "laptop": dict(AUTHORS_SCHEDULE, steps=200, batch_size=1000, lr=1e-3, flow_preset="laptop", num_threads=1),
    "ci": dict(AUTHORS_SCHEDULE, steps=100, batch_size=400, lr=1e-3, flow_preset="ci", callback_every=25,
               num_threads=1),
}


def edit_config(preset: str = "laptop", **overrides) -> TrainConfig:
    """The :class:`~efis_nb.training.settings.TrainConfig` of an edit preset (``"paper"``, ``"laptop"``, ``"ci"``)."""
    if preset not in EDIT_PRESETS:
        raise ValueError(f"unknown edit preset {preset!r}; expected one of {sorted(EDIT_PRESETS)}")
    _check_known(overrides, TrainConfig, "TrainConfig")
    return TrainConfig(**{**EDIT_PRESETS[preset], **overrides})


@dataclass
class EditConfig:
    """The editing loss: weights and the choices of App. C (module docstring), paper values by default.

    Attributes
    ----------
    handles : float        lambda_lm, Eq. (14) on the handle pairs (paper and authors: 1e4).
    bending : float        lambda_bend, Eq. (A7) (Sec. 8: 0.1). 0 switches the term off.
    stretching : float     lambda_stretch, Eq. (A8) (Sec. 8: 10). 0 switches it off.
    time_weight : str | float  lambda_T of Eq. (17): ``"paper"`` (10, Sec. 8, default), ``"authors"``
                           (1.0, their editing configs) or a number; 0 switches the term off.
    energy_times : str     ``"all"`` (default: t ~ U(0, 1) per sample, Fig. 21 and the authors) or
                           ``"final"`` (t = 1 only).
    weighting : str        how w of Eq. (A9) enters (:data:`efis_nb.losses.thin_shell.WEIGHTINGS`; ``"paper"``).
    points : str           ``"advected"`` (Eq. A9, default) or ``"rest"`` (the authors' code).
    reduction : str        ``"entries"`` (the authors' mean over the d x d entries, default) or
                           ``"frobenius"`` (||.||_F^2 per point, App. C as written).
    batch_split : str      how a batch of B points is shared (:data:`EDIT_BATCH_SPLITS`, module docstring):
                           ``"sample_edition"`` (default: B/4 energy samples on S, B/2 time-term points, the
                           split of the authors' unused ``sample_edition``) or ``"authors"`` (what their
                           train.py draws: ceil(0.45 B) // 2 = 0.225 B energy samples and
                           B - ceil(0.45 B) - floor(0.45 B) = 0.1 B time-term points).
    energy_share, time_share : float | None  explicit shares of the batch for the energy samples on S and
                           for the time term's uniform points (rounded); None (default): ``batch_split``'s.
    time_bound : float     half-width of the box of the time term's points (authors' edit configs: 1).
    """

    handles: float = 1e4
    bending: float = 0.1
    stretching: float = 10.0
    time_weight: str | float = "paper"
    energy_times: str = "all"
    weighting: str = "paper"
    points: str = "advected"
    reduction: str = "entries"
    batch_split: str = "sample_edition"
    energy_share: float | None = None
    time_share: float | None = None
    time_bound: float = 1.0

    def __post_init__(self):
        for name in ("handles", "bending", "stretching", "energy_share", "time_share", "time_bound"):
            v = getattr(self, name)
            if v is None and name in ("energy_share", "time_share"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"EditConfig.{name} must be a finite number >= 0, given {v!r}")
            setattr(self, name, float(v))
        if not self.handles > 0:
            raise ValueError("EditConfig.handles must be > 0: without the handle term (Eq. 14) nothing is edited")
        self.lambda_T                                      # validates time_weight
        for name, allowed in (("energy_times", ENERGY_TIMES), ("weighting", thin_shell.WEIGHTINGS),
                              ("points", thin_shell.POINTS), ("reduction", REDUCTIONS),
                              ("batch_split", EDIT_BATCH_SPLITS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"EditConfig.{name} must be one of {allowed}, given {getattr(self, name)!r}")
        if (self.energy_share is None) != (self.time_share is None):
            raise ValueError("EditConfig.energy_share and time_share are given together (or neither, for "
                             f"batch_split's), given {self.energy_share} and {self.time_share}")
        if self.energy_share is not None and not (0 < self.energy_share and 0 < self.time_share
                                                  and self.energy_share + self.time_share <= 1):
            raise ValueError(f"EditConfig.energy_share and time_share must be > 0 and sum to at most 1, given "
                             f"{self.energy_share} and {self.time_share}")
        if not self.time_bound > 0:
            raise ValueError(f"EditConfig.time_bound must be > 0, given {self.time_bound}")

    @property
    def lambda_T(self) -> float:
        """lambda_T as a number (``time_weight`` resolved)."""
        w = self.time_weight
        if isinstance(w, str):
            if w not in TIME_WEIGHTS:
                raise ValueError(f"EditConfig.time_weight must be one of {sorted(TIME_WEIGHTS)} or a number >= 0, "
                                 f"given {w!r}")
            return TIME_WEIGHTS[w]
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
            raise ValueError(f"EditConfig.time_weight must be 'paper', 'authors' or a number >= 0, given {w!r}")
        return float(w)

    def replace(self, **overrides) -> EditConfig:
        _check_known(overrides, EditConfig, "EditConfig")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _edit_config(config) -> EditConfig:
    if config is None:
        return EditConfig()
    if isinstance(config, EditConfig):
        return config
    if isinstance(config, dict):
        _check_known(config, EditConfig, "EditConfig")
        return EditConfig(**config)
    raise TypeError(f"config must be an EditConfig or a dict of its fields, given {type(config).__name__}")


# ---------------------------------------------------------------------------------------------- batch
@dataclass
class EditBatch:
    """One batch of an edit (d = dimension, K handles).

    y : (Ne, d) samples on S;  t : (Ne,) their edit times, or the float 1.0 (``energy_times="final"``);
    xr : (Nt, d), tr : (Nt,) uniform space-time points of the time term;  x0, x1 : (K, d) handles, targets.
    """

    y: torch.Tensor
    t: torch.Tensor | float
    xr: torch.Tensor
    tr: torch.Tensor
    x0: torch.Tensor
    x1: torch.Tensor


def _handle_pairs(handles, targets, dim: int):
    if isinstance(handles, dict):
        if targets is not None:
            raise ValueError("give the handles as a dict {'handles', 'targets'} or as two arrays, not both")
        missing = {"handles", "targets"} - set(handles)
        if missing:
            raise ValueError(f"a handle dict needs the keys 'handles' and 'targets' (NFGP format), missing {sorted(missing)}")
        handles, targets = handles["handles"], handles["targets"]
    if targets is None:
        raise ValueError("targets are missing: edit(shape, handles, targets) or edit(shape, {'handles': ..., "
                         "'targets': ...})")
    a = np.asarray(handles.detach().cpu() if isinstance(handles, torch.Tensor) else handles, dtype=np.float64)
    b = np.asarray(targets.detach().cpu() if isinstance(targets, torch.Tensor) else targets, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != dim or a.shape[0] < 1:
        raise ValueError(f"handles must be (K, {dim}) points with K >= 1, given shape {a.shape}")
    if b.shape != a.shape:
        raise ValueError(f"targets must have the handles' shape {a.shape}, given {b.shape}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("handles or targets contain NaN or infinite values")
    check_handle_box(a, b)
    return a, b


def check_handle_box(handles, targets) -> None:
    """A ValueError when a handle x0 or target x1 ((K, d) arrays) lies outside the reconstruction box
    [-RECON_BOUND, RECON_BOUND]^d (:mod:`efis_nb.surfaces.boxes`), where the edited shape is trained and meshed."""
    from efis_nb.surfaces.boxes import RECON_BOUND
    a, b = np.asarray(handles, dtype=np.float64), np.asarray(targets, dtype=np.float64)
    dim, box = a.shape[1], f"[-{RECON_BOUND:g}, {RECON_BOUND:g}]"
    for what, pts in (("handle", a), ("target", b)):
        far = np.flatnonzero(np.abs(pts).max(axis=1) > RECON_BOUND)
        if len(far):
            k = int(far[0])
            raise ValueError(f"{len(far)} {what}(s) lie outside the box {box}^{dim} where "
                             f"the edited shape is trained and meshed, e.g. {what} {k} at "
                             f"{np.round(pts[k], 4).tolist()}; shapes lie in [-0.9, 0.9]^{dim} (a mesh file is "
                             "normalised into it): give the points in those coordinates")


def edit_batch_counts(n: int, config: EditConfig | None = None) -> tuple[int, int]:
    """(energy samples on S, time-term points) of an edit batch of ``n`` points (:attr:`EditConfig.batch_split`).

    ``"authors"``: their train.py's counts, ceil(0.45 n) // 2 and n - ceil(0.45 n) - floor(0.45 n)
    (``_create_training_data`` with one mesh, then the closure's first half of the surface samples);
    ``"sample_edition"``: their ``sample_edition``'s, ceil(n / 2) // 2 and n - ceil(n / 2); explicit
    ``energy_share`` / ``time_share``: their rounded products with n. Each count at least 1.
    """
    cfg = _edit_config(config)
    if isinstance(n, bool) or int(n) != n or n < 4:
        raise ValueError(f"n must be an integer >= 4 (energy samples and time points), given {n!r}")
    n = int(n)
    if cfg.energy_share is not None:
        n_e, n_t = round(cfg.energy_share * n), round(cfg.time_share * n)
    elif cfg.batch_split == "authors":
        n_on, n_off = math.ceil(0.45 * n), math.floor(0.45 * n)
        n_e, n_t = n_on // 2, n - n_on - n_off
    else:
        n_on = math.ceil(0.5 * n)
        n_e, n_t = n_on // 2, n - n_on
    return max(1, n_e), max(1, n_t)


def sample_edit_batch(shape, handles, targets, n: int, config: EditConfig | None = None, *,
                      generator: torch.Generator | None = None, dtype=torch.float32, device=None) -> EditBatch:
    """Draw the samples of one edit step: points uniform by area on S with their edit times, uniform
    space-time points, as many as :func:`edit_batch_counts` says, and the handle pairs.

    ``shape``: a Shape with a mesh (3D) or polyline (2D); ``handles``, ``targets``: (K, d) arrays;
    ``generator``: a CPU generator advanced in place (default: seed 0).
    """
    from efis_nb.surfaces import sampling

    cfg = _edit_config(config)
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    n_e, n_t = edit_batch_counts(n, cfg)
    kw = {"dtype": dtype, "device": device}
    y, _ = sampling.sample_surface(shape, n_e, gen, **kw)
    d = y.shape[1]
    t = sampling.sample_times(n_e, gen, **kw) if cfg.energy_times == "all" else 1.0
    xr = sampling.sample_volume(n_t, d, cfg.time_bound, gen, **kw)
    tr = sampling.sample_times(n_t, gen, **kw)
    a, b = _handle_pairs(handles, targets, d)
    x0 = torch.as_tensor(a).to(device=y.device, dtype=dtype)
    x1 = torch.as_tensor(b).to(device=y.device, dtype=dtype)
    return EditBatch(y, t, xr, tr, x0, x1)


# ---------------------------------------------------------------------------------------------- loss
def edit_losses(flow, g, batch: EditBatch, config: EditConfig | None = None) -> tuple[torch.Tensor, dict]:
    """The editing loss (module docstring) on one batch: ``(total, terms)``.

    ``terms`` holds the unweighted ``handles`` (Eq. 14), ``bending`` (A7), ``stretching`` (A8) and
    ``time`` (17) values (a term whose weight is 0 is neither computed nor reported); ``total`` is
    sum_k lambda_k term_k, a 0-d tensor differentiable w.r.t. the flow's parameters.
    """
    cfg = _edit_config(config)
    terms = {"handles": landmark_loss(flow, batch.x0, batch.x1)}
    total = cfg.handles * terms["handles"]
    if cfg.bending > 0 or cfg.stretching > 0:
        e = thin_shell.editing_energies(flow, g, batch.y, batch.t, weighting=cfg.weighting, points=cfg.points)
        scale = thin_shell.reduction_scale(flow.dim, cfg.reduction)
        for key, lam in (("bending", cfg.bending), ("stretching", cfg.stretching)):
            if lam > 0:
                terms[key] = scale * e[f"{key}_mean"]
                total = total + lam * terms[key]
    if cfg.lambda_T > 0:
        terms["time"] = time_loss(flow, batch.xr, batch.tr)
        total = total + cfg.lambda_T * terms["time"]
    return total, terms


# ---------------------------------------------------------------------------------------------- results
class EditField(SpaceTimeField):
    """The edited shape over time: f(x, t) = g(phi((x, t), -t)) = g~_t(x) (Eq. 18 with g0 = g, App. C).

    ``field.at(t)`` is the implicit of S~_t; S~_0 = S exactly, S~_1 is the edit.
    """

    def __init__(self, flow, g):
        super().__init__()
        if not callable(g):
            raise TypeError(f"g must be a callable implicit (N, d) -> (N,), given {type(g).__name__}")
        self.flow, self.g, self.dim = flow, g, flow.dim

    def forward(self, x: torch.Tensor, t) -> torch.Tensor:
        return f0(self.flow, self.g, x, t)


@dataclass
class EditResult:
    """What :func:`edit` returns.

    flow : EFISFlow (best weights);  shape : the source Shape;  handles, targets : (K, d) float64 arrays;
    config : TrainConfig;  edit_config : EditConfig;  history, best_loss, best_step, stop_reason,
    interrupted, elapsed_s, events, trainer : as in :class:`efis_nb.training.trainer.TrainResult`.
    """

    flow: nn.Module
    shape: Any
    handles: np.ndarray
    targets: np.ndarray
    config: TrainConfig
    edit_config: EditConfig
    history: list
    best_loss: float
    best_step: int | None
    stop_reason: str
    interrupted: bool
    elapsed_s: float
    events: list
    trainer: Trainer = field(repr=False)

    def field(self) -> EditField:
        """The edited shape over time, g~_t(x) = g(phi((x, t), -t)) (an :class:`EditField`)."""
        return EditField(self.flow, self.trainer.g)

    def handle_errors(self) -> dict:
        """Distances |phi((x0, 0), 1) - x1| and |phi((x1, 1), -1) - x0| per handle, (K,) arrays."""
        return handle_errors(self.flow, self.handles, self.targets)


def handle_errors(flow, handles, targets) -> dict:
    """``{"forward": |phi((x0, 0), 1) - x1|, "backward": |phi((x1, 1), -1) - x0|}``, (K,) float64 arrays."""
    ref = next(iter(list(flow.parameters()) + list(flow.buffers())), None)
    dtype, device = (ref.dtype, ref.device) if ref is not None else (torch.float32, torch.device("cpu"))
    a, b = _handle_pairs(handles, targets, flow.dim)
    x0, x1 = (torch.as_tensor(v, dtype=dtype, device=device) for v in (a, b))
    with torch.no_grad():
        fw = (flow(x0, 0.0, 1.0) - x1).norm(dim=1)
        bw = (flow(x1, 1.0, -1.0) - x0).norm(dim=1)
    return {"forward": fw.double().cpu().numpy(), "backward": bw.double().cpu().numpy()}


# ---------------------------------------------------------------------------------------------- exact flows
class AffineFlow(nn.Module):
    """An exact affine flow psi_t(x) = expm(t G) x + t b, with the API :mod:`efis_nb.losses.thin_shell` and the time
    term use (``flow(x, t0, t)``, ``psi_derivatives``, ``psi_inv_derivatives``, ``dpsi_dt``, ``dim``).

    phi((x, t0), t) = psi_{t0+t}(psi_{t0}^{-1}(x)) is then x -> expm(t G) x + (affine part): a rigid motion
    for every t when G is skew-symmetric (:meth:`rigid`), a non-isometric one otherwise (e.g.
    :meth:`scaling`). For checking the energies on motions with known answers (notebook 05, tests).
    Times: floats or one per point, (N,) or (N, 1). float64.
    """

    def __init__(self, G, b):
        super().__init__()
        G = torch.as_tensor(G, dtype=torch.float64)
        b = torch.as_tensor(b, dtype=torch.float64)
        if G.dim() != 2 or G.shape[0] != G.shape[1] or b.shape != G.shape[:1]:
            raise ValueError(f"G must be (d, d) and b (d,), given {tuple(G.shape)} and {tuple(b.shape)}")
        self.register_buffer("G", G)
        self.register_buffer("b", b)
        self.dim = G.shape[0]

    @classmethod
    def rigid(cls, axis=(0.0, 0.0, 1.0), degrees: float = 90.0, translation=(0.0, 0.0, 0.0)) -> AffineFlow:
        """A rotation by ``degrees`` about ``axis`` (through the origin) and a translation, at t = 1 (3D)."""
        k = torch.as_tensor(axis, dtype=torch.float64)
        k = k / k.norm() * math.radians(degrees)
        G = torch.zeros(3, 3, dtype=torch.float64)
        G[0, 1], G[0, 2], G[1, 2] = -k[2], k[1], -k[0]
        return cls(G - G.T, translation)

    @classmethod
    def scaling(cls, factors=(1.4, 1.2, 1.3)) -> AffineFlow:
        """x -> diag(factors) x at t = 1 (an anisotropic scaling: it stretches, it does not bend)."""
        f = torch.as_tensor(factors, dtype=torch.float64)
        return cls(torch.diag(f.log()), torch.zeros_like(f))

    def _A(self, t, n):
        t = torch.as_tensor(t, dtype=self.G.dtype, device=self.G.device).reshape(-1, 1, 1).expand(n, 1, 1)
        return torch.linalg.matrix_exp(t * self.G), t[:, :, 0]

    def _psi(self, x, t):
        A, t = self._A(t, x.shape[0])
        return (A @ x[..., None])[..., 0] + t * self.b

    def _psi_inv(self, y, t):
        A, t = self._A(t, y.shape[0])
        return torch.linalg.solve(A, (y - t * self.b)[..., None])[..., 0]

    def forward(self, x, t0, t):
        t0 = torch.as_tensor(t0, dtype=x.dtype, device=x.device)
        return self._psi(self._psi_inv(x, t0), t0 + torch.as_tensor(t, dtype=x.dtype, device=x.device))

    def psi_derivatives(self, x, t, with_dt=True):
        A, _ = self._A(t, x.shape[0])
        return self._psi(x, t), x.new_zeros(x.shape[0]), A, (self.dpsi_dt(x, t) if with_dt else None)

    def psi_inv_derivatives(self, y, t):
        A, _ = self._A(t, y.shape[0])
        return self._psi_inv(y, t), y.new_zeros(y.shape[0]), torch.linalg.inv(A)

    def dpsi_dt(self, x, t):
        """d/dt (expm(t G) x + t b) = G expm(t G) x + b, (N, d)."""
        A, _ = self._A(t, x.shape[0])
        return (self.G @ A @ x[..., None])[..., 0] + self.b


# ---------------------------------------------------------------------------------------------- entry point
def _load_shape(spec, preset, sdf=None, sdf_cache=None):
    from efis_nb.surfaces import shapes
    from efis_nb.surfaces.spec import load_shape
    if isinstance(spec, str) and spec in shapes.names():
        return shapes.get(spec)
    # a mesh file: its SDF fitted (and cached) per preset and options, a copy written to sdf_cache if given
    return load_shape(spec, sdf=sdf, preset=preset, sdf_cache=sdf_cache)


def build_edit_trainer(shape, handles, targets=None, preset: str = "laptop", *, config=None,
                       flow: dict | None = None, callbacks: Sequence = (), checkpoint=None,
                       train: TrainConfig | None = None, sdf: dict | None = None, sdf_cache=None, **overrides):
    """The :class:`~efis_nb.training.trainer.Trainer` that :func:`edit` runs: ``(trainer, shape, handles, targets,
    edit_config)``. The trainer also carries ``shape``, ``g``, ``handles``, ``targets`` and
    ``edit_config`` for callbacks. ``sdf`` (:data:`efis_nb.surfaces.spec.SDF_OPTIONS`) and ``sdf_cache`` (a file
    that receives a copy of the fitted SDF, a run folder's record) apply to mesh-file shapes only."""
    from efis_nb.flow.efis_flow import EFISFlow
    from efis_nb.surfaces.spec import _implicit_on
    from efis_nb.training.settings import _DTYPES

    ident = shape_identity(shape)
    src = _load_shape(shape, preset, sdf, sdf_cache)
    a, b = _handle_pairs(handles, targets, src.dim)
    cfg_e = _edit_config(config)
    cfg = edit_config(preset, **overrides) if train is None else train.replace(**overrides)
    with torch.no_grad():
        off = float(src.implicit(torch.as_tensor(a, dtype=torch.float64)).abs().max())
    if off > HANDLE_OFF_SURFACE:
        warnings.warn(f"the handles are not on S (max |g(x0)| = {off:.3g} > {HANDLE_OFF_SURFACE:g}); Sec. 8 puts "
                      "them on the surface. A mesh file is normalised into [-0.9, 0.9]^3 when loaded: give the "
                      "handles in those coordinates (load it with efis_nb.surfaces.spec.load_shape and use shape.mesh)",
                      EditWarning, stacklevel=3)
    with torch.random.fork_rng(devices=[]):   # the SIREN initialisation, reproducible from the seed
        torch.manual_seed(cfg.seed)
        model = EFISFlow(dim=src.dim, preset=cfg.flow_preset, **(flow or {}))
    device = check_device(cfg.device, "train.device") if cfg.device else default_device()
    dtype = _DTYPES[cfg.dtype]
    if cfg.flow_init == "authors":             # their SIREN draw and 500-step init_id (edit variant)
        from efis_nb.training.warmup import identity_warmup_
        model = model.to(device=device, dtype=dtype)
        identity_warmup_(model, "edit", generator=torch.Generator().manual_seed(cfg.seed))
    g = _implicit_on(src.implicit, device)

    def loss_fn(model, step, generator):
        batch = sample_edit_batch(src, a, b, cfg.batch_size, cfg_e, generator=generator, dtype=dtype, device=device)
        return edit_losses(model, g, batch, cfg_e)

    meta = {"task": "edit", "shape": ident, "handles": a.tolist(), "targets": b.tolist(),
            "edit_config": _plain(cfg_e.to_dict()), "flow_overrides": _plain(dict(flow or {}))}
    trainer = Trainer(model, loss_fn, cfg, callbacks=callbacks, checkpoint_path=checkpoint, meta=meta)
    trainer.shape, trainer.g, trainer.handles, trainer.targets, trainer.edit_config = src, g, a, b, cfg_e
    return trainer, src, a, b, cfg_e


def edit(shape, handles, targets=None, preset: str = "laptop", *, config=None, flow: dict | None = None,
         callbacks: Sequence = (), checkpoint=None, resume: bool = False, **overrides) -> EditResult:
    """Edit ``shape`` so that each handle x0 goes to its target x1 at t = 1, the rest following as a thin shell.

    Parameters
    ----------
    shape : str or Shape
        A built-in shape name (e.g. ``"bar"``, ``"tube"``), a mesh file (normalised into [-0.9, 0.9]^3 and
        given a fitted SDF, as in :func:`efis_nb.surfaces.spec.load_shape`: handles are in those coordinates) or a
        Shape (with its implicit g). Handles off the surface (|g(x0)| > 0.02) give an :class:`EditWarning`.
    handles, targets : (K, d) arrays, or ``handles`` a dict ``{"handles", "targets"}`` (NFGP format, as
        :func:`efis_nb.surfaces.shapes.editing_handles` returns) and ``targets`` None.
    preset : ``"paper"``, ``"laptop"`` (default) or ``"ci"`` (:data:`EDIT_PRESETS`).
    config : EditConfig or dict of its fields (weights and the App. C choices; default: the paper's).
    flow : EFISFlow overrides on top of the preset's flow.
    callbacks, checkpoint, resume : as :func:`efis_nb.morphing.task.morph`.
    **overrides : any :class:`~efis_nb.training.settings.TrainConfig` field (``steps=``, ``seed=``, ``lr=``...).

    Returns
    -------
    EditResult

    Examples
    --------
    >>> h = shapes.editing_handles("bar", "twist", 90)                  # doctest: +SKIP
    >>> result = edit("bar", h, preset="laptop")                       # doctest: +SKIP
    >>> result.handle_errors()["forward"].max()                        # doctest: +SKIP
    """
    trainer, src, a, b, cfg_e = build_edit_trainer(shape, handles, targets, preset, config=config, flow=flow,
                                                   callbacks=callbacks, checkpoint=checkpoint, **overrides)
    if resume and checkpoint is not None and Path(checkpoint).exists():
        trainer.resume(checkpoint)
    res = trainer.fit()
    return EditResult(flow=res.model, shape=src, handles=a, targets=b, config=trainer.config, edit_config=cfg_e,
                      history=res.history, best_loss=res.best_loss, best_step=res.best_step,
                      stop_reason=res.stop_reason, interrupted=res.interrupted, elapsed_s=res.elapsed_s,
                      events=res.events, trainer=trainer)
