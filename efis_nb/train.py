"""Training loop: presets, progress, loss history, guards, best weights, checkpoints and resume.

Two levels of API:

* :class:`Trainer` optimises *any* ``nn.Module`` against a loss closure
  ``loss_fn(model, step, generator) -> (total, terms)``: ``total`` is a 0-d tensor to minimise, ``terms``
  a dict of named scalars (tensors or floats) shown in the progress bar and stored in the history. The
  closure draws its fresh batch for step ``step`` from ``generator`` (a CPU ``torch.Generator`` seeded by
  ``config.seed``), so the batch of step k depends only on the generator state: this is what makes a
  resumed run *exactly* the continuation of an uninterrupted one. Morphing, editing and landmark tasks
  only differ by their closure.
* :func:`morph` trains an :class:`~efis_nb.flow.EFISFlow` from a source to a target shape with the
  morphing losses of Sec. 5 (Eq. 11-17) in one call and returns a :class:`MorphResult`.

Optimisation follows the authors' implementation (see the ``paper`` preset): Adam with L2 weight decay,
a global gradient-norm clip, one fresh batch per step, and their schedule (:class:`Schedule`, in every
preset): best weights kept on a 2.5 % improvement, a restart from the best weights at a tenth of the
learning rate at 80 % of the steps or once the best loss is below 1, a reload of the best at half the
learning rate when the loss exceeds 20 times the best, and an early stop once the weighted Dirichlet and
time terms are below 0.01 and 0.1.

Guard. A step is rejected when the loss is not finite, when the gradient norm is not finite, or when
the loss exceeds ``explosion_factor`` times the median of the last ``guard_window`` accepted losses.
The model and the optimiser are then rolled back to the last good state (the parameters of the most
recent snapshot, taken every ``snapshot_every`` accepted steps *before* their update, i.e. at parameters
whose loss and gradients were checked), the learning rate is multiplied by ``rollback_lr_factor`` and a
:class:`TrainingWarning` says what happened at which step. After ``max_rollbacks`` rollbacks the run stops
with :class:`TrainingDiverged` (the best weights are put back into the model first).

Checkpoints (:mod:`efis_nb.checkpoint`: :func:`save_checkpoint`, :func:`load_checkpoint`, re-exported
here) hold everything needed to rebuild the flow and continue the run bit for bit; they are written
atomically and always loadable on a CPU. With a checkpoint path, :meth:`Trainer.fit` writes one every
``checkpoint_every_s`` seconds of training (60 in every preset, about 25 ms for the laptop flow and 50 ms
for the paper flow measured here), every ``checkpoint_every`` steps when set, and when it stops for any
reason: end, time budget, Ctrl-C, SIGTERM (handled between two steps) or divergence.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import os
import signal
import statistics
import threading
import time
import types
import typing
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from efis_nb import __version__
from efis_nb.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    _check_model_matches,
    _model_description,
    _plain,
    _to_cpu,
    load_checkpoint,
    load_flow,
    save_checkpoint,
)
from efis_nb.device import default_device, progress_disabled

__all__ = [
    "TrainConfig",
    "TRAIN_PRESETS",
    "train_config",
    "Trainer",
    "TrainResult",
    "TrainingWarning",
    "TrainingDiverged",
    "MorphResult",
    "morph",
    "build_morph_trainer",
    "check_shapes",
    "TopologyWarning",
    "load_shape",
    "shape_identity",
    "save_checkpoint",
    "load_checkpoint",
    "load_flow",
    "history_arrays",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
]

LossFn = Callable[[nn.Module, int, torch.Generator], "tuple[torch.Tensor, dict]"]
Callback = Callable[[int, "Trainer"], Any]


class TrainingWarning(RuntimeWarning):
    """A training step was rejected (non-finite or exploding loss/gradients) and rolled back."""


class TrainingDiverged(RuntimeError):
    """Training kept failing after ``max_rollbacks`` rollbacks."""


# ---------------------------------------------------------------------------------------------------- config
@dataclass
class TrainConfig:
    """Every knob of a training run; the defaults are the ``laptop`` preset (but ``num_threads``).

    Attributes
    ----------
    steps : int                 number of optimisation steps (one fresh batch each; paper: 45001).
    batch_size : int            points per batch, handed to the loss closure (paper: 20000).
    lr : float                  Adam learning rate (paper: 5e-5).
    weight_decay : float        Adam's L2 weight decay (paper: 1e-5).
    grad_clip : float | None    global gradient-norm clip (paper: 1.0); None disables it.
    restart_at : float | None   fraction of ``steps`` at which the best weights are reloaded and Adam is
                                re-created at ``lr * restart_lr_factor`` (paper: 0.8); None disables it.
    restart_lr_factor : float   (paper: 0.1).
    restart_below : float | None  also restart (once) as soon as the best total loss is below this
                                (authors: 1.0, their "sufficient quality ... switching to overfitting").
    best_improvement : float    before the restart, a step's weights become the best only when its loss is
                                below best / (1 + best_improvement) (authors: 0.025, their threshold
                                1.025; after the restart any improvement counts, as theirs).
    reload_factor : float | None  when a step's loss exceeds this times the best loss, reload the best
                                weights and re-create Adam at ``lr * reload_lr_factor`` (authors: 20).
    reload_lr_factor : float    (authors: 0.5).
    stop_dirichlet, stop_time : float | None  stop early when the *weighted* Dirichlet term is below
                                ``stop_dirichlet`` and the weighted time term below ``stop_time`` (authors:
                                0.01 and 0.1; morphing tasks only, see :class:`Schedule`).
    min_lr : float | None       stop ("failed to converge") when the learning rate falls below (authors: 1e-9).
    regulariser_bound : float   half-width B of the box [-B, B]^d of the random-time points where the
                                regularisers (Eq. 15-17) are evaluated (:func:`efis_nb.losses.sample_morph_batch`).
                                Paper text: 1; the authors' configs: 3 for most shapes (1 for armadillo-blob).
    bend_stretch_points : int | None  surface samples of each shape at which the bending and stretching
                                regularisers are evaluated when their weights are positive (App. C energies
                                as morphing regularisers, :func:`efis_nb.losses.bend_stretch_terms`); None: all.
                                Default 128: they cost d + 1 reverse passes through g and d through the flow.
    bend_stretch_weighting : str  the change-of-variables weight of Eq. (A9) for them
                                (:data:`efis_nb.editing.WEIGHTINGS`; default "paper").
    equalise_volumes : bool     before a morph, rescale the larger shape about the origin until both
                                insides have the same volume (:func:`equalise_volumes`; the authors always do
                                it for morphing, ``util.scale_volume``).
    seed : int                  seeds the batch generator (and, in :func:`morph`, the flow's SIREN
                                initialisation; the flow still starts at the identity exactly).
    flow_preset : str           EFISFlow preset used by :func:`morph` ("paper", "laptop", "ci").
    device : str | None         "cpu", "cuda", ...; None -> :func:`efis_nb.device.default_device`.
    dtype : str                 "float32" (default) or "float64".
    num_threads : int | None    torch CPU threads during ``fit`` (restored afterwards); None leaves
                                torch's setting. The ci and laptop presets use 1: their small networks
                                gain little from more threads and lose a lot (10x and more, measured)
                                when the cores are shared with other processes.
    time_budget_s : float | None  stop cleanly after this many seconds of training in one ``fit``.
    checkpoint_every : int | None  write the checkpoint every this many steps (when a path is given);
                                the checkpoint is always written at the end of ``fit`` (also when
                                interrupted, stopped by SIGTERM or diverged).
    checkpoint_every_s : float | None  also write it when this many seconds of training passed since the
                                last one (default 60, every preset: a killed run loses at most a minute).
    callback_every : int        call the callbacks every this many steps (and after the last one).
    explosion_factor : float | None  reject a step whose loss exceeds this times the running median.
    guard_window : int          number of recent accepted losses in the running median.
    guard_warmup : int          accepted steps before the explosion test starts.
    snapshot_every : int        accepted steps between snapshots of the last good state.
    max_rollbacks : int         rollbacks allowed before :class:`TrainingDiverged`.
    rollback_lr_factor : float  learning-rate factor applied at each rollback.
    """

    steps: int = 200
    batch_size: int = 1000
    lr: float = 1e-3
    weight_decay: float = 1e-5
    grad_clip: float | None = 1.0
    restart_at: float | None = 0.8
    restart_lr_factor: float = 0.1
    restart_below: float | None = None
    best_improvement: float = 0.0
    reload_factor: float | None = None
    reload_lr_factor: float = 0.5
    stop_dirichlet: float | None = None
    stop_time: float | None = None
    min_lr: float | None = None
    regulariser_bound: float = 1.0
    bend_stretch_points: int | None = 128
    bend_stretch_weighting: str = "paper"
    equalise_volumes: bool = False
    seed: int = 0
    flow_preset: str = "laptop"
    device: str | None = None
    dtype: str = "float32"
    num_threads: int | None = None
    time_budget_s: float | None = None
    checkpoint_every: int | None = None
    checkpoint_every_s: float | None = 60.0
    callback_every: int = 50
    explosion_factor: float | None = 100.0
    guard_window: int = 50
    guard_warmup: int = 10
    snapshot_every: int = 10
    max_rollbacks: int = 5
    rollback_lr_factor: float = 0.5

    def __post_init__(self):
        _check_field_types(self)
        positive_int = ("steps", "batch_size", "callback_every", "guard_window", "snapshot_every")
        for name in positive_int:
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "restart_lr_factor", "rollback_lr_factor", "reload_lr_factor", "regulariser_bound"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("grad_clip", "time_budget_s", "explosion_factor", "checkpoint_every_s", "restart_below",
                     "reload_factor", "stop_dirichlet", "stop_time", "min_lr"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0 or None, got {v}")
        if self.best_improvement < 0:
            raise ValueError(f"TrainConfig.best_improvement must be >= 0, got {self.best_improvement}")
        if self.weight_decay < 0:
            raise ValueError(f"TrainConfig.weight_decay must be >= 0, got {self.weight_decay}")
        if self.restart_at is not None and not 0 < self.restart_at < 1:
            raise ValueError(f"TrainConfig.restart_at must be in (0, 1) or None, got {self.restart_at}")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ValueError(f"TrainConfig.checkpoint_every must be >= 1 or None, got {self.checkpoint_every}")
        if self.num_threads is not None and self.num_threads < 1:
            raise ValueError(f"TrainConfig.num_threads must be >= 1 or None, got {self.num_threads}")
        if self.guard_warmup < 0 or self.max_rollbacks < 0:
            raise ValueError("TrainConfig.guard_warmup and max_rollbacks must be >= 0, got "
                             f"{self.guard_warmup} and {self.max_rollbacks}")
        if self.bend_stretch_points is not None and self.bend_stretch_points < 1:
            raise ValueError(f"TrainConfig.bend_stretch_points must be >= 1 or None, got {self.bend_stretch_points}")
        from efis_nb.editing import WEIGHTINGS
        if self.bend_stretch_weighting not in WEIGHTINGS:
            raise ValueError(f"TrainConfig.bend_stretch_weighting must be one of {list(WEIGHTINGS)}, "
                             f"got {self.bend_stretch_weighting!r}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"TrainConfig.dtype must be one of {sorted(_DTYPES)}, got {self.dtype!r}")
        from efis_nb.flow import PRESETS as _FLOW_PRESETS
        if self.flow_preset not in _FLOW_PRESETS:
            raise ValueError(f"TrainConfig.flow_preset must be one of {sorted(_FLOW_PRESETS)}, "
                             f"got {self.flow_preset!r}")

    def replace(self, **overrides) -> TrainConfig:
        """A copy with some fields changed (unknown fields are errors naming the valid ones)."""
        _check_known(overrides, TrainConfig, "TrainConfig")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_DTYPES = {"float32": torch.float32, "float64": torch.float64}

#: Training presets (overrides of the :class:`TrainConfig` defaults).
#:
#: ``paper``: the authors' setting (paper network, batch 20000, 45001 steps, Adam 5e-5, weight decay 1e-5,
#: clip 1.0, best-reload + lr/10 restart at 80 %); days on a CPU, hours on a GPU. Its checkpoint is also
#: written every 1000 steps. Every preset writes it every minute of training (``checkpoint_every_s``).
#: ``laptop``: flow preset "laptop" (6 layers, 2 x 64), batch 1000, 200 steps, Adam 1e-3, one thread.
#: Re-measured with the authors' objective and schedule (``make demo``, on the shared 2-core CPU at a
#: load average of about 7): 200 steps in 36.8 s, Chamfer of the res-64 meshes 9.5e-5 (forward, t = 1)
#: and 9.7e-5 (backward, t = 0), at the sampling floor of the measure (about 9e-5); no retuning needed.
#: ``ci``: flow preset "ci" (6 layers, 2 x 32), batch 400, 100 steps: the smallest run that still shows
#: the effect, for tests and ``EFIS_PRESET=ci`` notebooks.
#: Every preset has the authors' schedule (:data:`AUTHORS_SCHEDULE`). The random-time box: the paper
#: preset uses the authors' most common config, [-3, 3]^3; laptop and ci the paper's text, [-1, 1]^d
#: (the demo morph measured the same with 3: Chamfer 9.44e-5 / 9.75e-5 against 9.36e-5 / 9.71e-5). Volume
#: equalisation: on at the paper preset, as the authors always do; off at laptop and ci, so that the
#: notebooks' shapes (and the metrics against them) are the shapes they name (the demo's sphere would
#: be shrunk by 0.92 to the rounded box's inside volume).
#: The authors' schedule (their train.py, see :class:`Schedule`), part of every preset. The plain
#: :class:`TrainConfig` defaults leave it off (best on any improvement, no early restart, reload or stop),
#: which is what a generic ``Trainer`` on another loss gets.
AUTHORS_SCHEDULE: dict = dict(restart_at=0.8, restart_lr_factor=0.1, restart_below=1.0, best_improvement=0.025,
                              reload_factor=20.0, reload_lr_factor=0.5, stop_dirichlet=0.01, stop_time=0.1,
                              min_lr=1e-9)

TRAIN_PRESETS: dict[str, dict] = {
    "paper": dict(AUTHORS_SCHEDULE, steps=45001, batch_size=20000, lr=5e-5, weight_decay=1e-5, grad_clip=1.0,
                  flow_preset="paper", callback_every=500, regulariser_bound=3.0, equalise_volumes=True,
                  checkpoint_every=1000),
    "laptop": dict(AUTHORS_SCHEDULE, num_threads=1),
    "ci": dict(AUTHORS_SCHEDULE, steps=100, batch_size=400, lr=1e-3, flow_preset="ci", callback_every=25,
               num_threads=1),
}


def train_config(preset: str = "laptop", **overrides) -> TrainConfig:
    """The :class:`TrainConfig` of a preset (``"paper"``, ``"laptop"``, ``"ci"``) with overrides.

    >>> train_config("ci", steps=20).steps
    20
    """
    if preset not in TRAIN_PRESETS:
        raise ValueError(f"unknown training preset {preset!r}; expected one of {sorted(TRAIN_PRESETS)}")
    _check_known(overrides, TrainConfig, "TrainConfig")
    return TrainConfig(**{**TRAIN_PRESETS[preset], **overrides})


def _check_known(overrides: dict, cls, what: str) -> None:
    valid = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise TypeError(f"unknown {what} field(s) {unknown}; valid fields: {valid}")


def _type_ok(value, tp) -> bool:
    """Whether ``value`` fits the (resolved) annotation ``tp``: int, float, str, bool, X | None."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    return True  # containers etc. are validated by their owners


def _type_name(tp) -> str:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    return "None" if tp is type(None) else getattr(tp, "__name__", str(tp))


def _check_field_types(obj) -> None:
    """Type-check and normalise (int -> float, numpy -> python) the fields of a dataclass instance."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value, tp = getattr(obj, f.name), hints[f.name]
        if not _type_ok(value, tp):
            raise TypeError(f"{type(obj).__name__}.{f.name} must be {_type_name(tp)}, "
                            f"got {value!r} ({type(value).__name__})")
        if isinstance(value, (np.integer, np.floating)):
            value = value.item()
        if isinstance(value, int) and not isinstance(value, bool) and _accepts_float_only(tp):
            value = float(value)
        object.__setattr__(obj, f.name, value)


def _accepts_float_only(tp) -> bool:
    args = typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else (tp,)
    return float in args and int not in args


# ---------------------------------------------------------------------------------------------------- schedule
class Schedule:
    """The authors' training schedule (their ``train.py``), decided once per step from the config.

    Rules, with the :data:`AUTHORS_SCHEDULE` values (every preset) and where the authors' code has them:

    1. Best weights. A step's weights become the best when its loss is below
       ``best / (1 + best_improvement)`` (theirs: ``best_loss > 1.025 * loss``), not during the first four
       steps (their ``e > 3``); after the restart any improvement counts (their threshold becomes 1).
       Difference kept: we store the weights the loss was evaluated at; theirs are stored after the
       optimiser step that followed, one update later than the loss they are filed under.
    2. Restart (their ``reload_quality``, "switching to overfitting"), once: at ``restart_at`` of the
       steps (``Trainer.fit``'s own check) or as soon as the best loss is below ``restart_below``
       (theirs: 1): reload the best weights, Adam anew at ``lr * restart_lr_factor``.
       Note: :func:`morph` reports the sign term as a KL divergence, whose floor is 0, where the authors'
       BCE total has the targets' entropy as floor (lambda_S x 0.39 = 39 for the demo shapes), below
       which 1 cannot be reached; so with KL reporting this rule can fire where theirs never would.
       Measured on the laptop demo morph (sphere -> rounded box, 200 steps): it fired at step 108,
       against step 160 (the 80 % rule) with ``restart_below=None``, and both ended at the same quality
       (30000-sample Chamfer of the flow's own output, forward / backward: 9.36e-5 / 9.71e-5 and
       9.36e-5 / 9.73e-5).
    3. Explosion reload (their ``reload_explosion``): after step 10, a loss above ``reload_factor`` times
       the best reloads the best weights and re-creates Adam at ``lr * reload_lr_factor`` (theirs: 20, 1/2;
       without best weights they stop).
    4. Early stop: the *weighted* Dirichlet term below ``stop_dirichlet`` and the weighted time term below
       ``stop_time`` (theirs: 0.01, 0.1). Needs ``schedule.weights``, a dict of the loss weights, which
       :func:`build_morph_trainer` sets; other tasks do not stop this way.
    5. Stop when the learning rate falls below ``min_lr`` (theirs: 1e-9, "failed to converge").

    Their NaN stop is left to :class:`Trainer`'s guard (rollback, then :class:`TrainingDiverged`).
    """

    BEST_AFTER = 3               # no best weights during steps 0..3 (the authors' e > 3)
    RELOAD_AFTER = 10            # no explosion reload during steps 0..10 (the authors' e > 10)

    def __init__(self, config: TrainConfig):
        self.config = config
        self.weights: dict | None = None            # loss weights, for the early stop (morphing)

    def is_best(self, trainer: Trainer, value: float, step: int) -> bool:
        """Whether the weights at which ``value`` was evaluated become the best (rule 1)."""
        if self.config.best_improvement == 0.0:        # plain: any improvement, from the first step
            return value < trainer.best_loss
        if step <= self.BEST_AFTER:
            return False
        factor = 1.0 if trainer.restarted else 1.0 + self.config.best_improvement
        return value * factor < trainer.best_loss

    def after_step(self, trainer: Trainer) -> str | None:
        """Rules 2-5 after step ``trainer.step``; returns a stop message, or None to go on."""
        cfg = self.config
        rec = trainer.history[-1] if trainer.history and trainer.history[-1]["step"] == trainer.step else None
        if rec is None:                                 # the step was rolled back by the guard
            return None
        if (cfg.restart_below is not None and not trainer.restarted and trainer.best_state is not None
                and trainer.best_loss < cfg.restart_below):
            trainer._restart()
        w = self.weights
        if (w is not None and cfg.stop_dirichlet is not None and cfg.stop_time is not None
                and "dirichlet" in rec and "time" in rec
                and w["dirichlet"] * rec["dirichlet"] < cfg.stop_dirichlet and w["time"] * rec["time"] < cfg.stop_time):
            return (f"converged at step {trainer.step}: weighted Dirichlet {w['dirichlet'] * rec['dirichlet']:.3g} "
                    f"< {cfg.stop_dirichlet:g} and weighted time {w['time'] * rec['time']:.3g} < {cfg.stop_time:g}")
        if (cfg.reload_factor is not None and trainer.step > self.RELOAD_AFTER
                and rec["total"] > cfg.reload_factor * trainer.best_loss):
            if trainer.best_state is None:
                return f"loss {rec['total']:.4g} exploded at step {trainer.step} before any best weights"
            old = trainer._reload_best(cfg.reload_lr_factor)
            trainer._event("reload", f"step {trainer.step}: loss {rec['total']:.4g} > {cfg.reload_factor:g} x the "
                                     f"best {trainer.best_loss:.4g}; reloaded the best weights (step "
                                     f"{trainer.best_step}) and restarted Adam at lr {old:.3g} -> {trainer.lr:.3g}")
        if cfg.min_lr is not None and trainer.lr < cfg.min_lr:
            return f"failed to converge: learning rate {trainer.lr:.3g} < {cfg.min_lr:g} at step {trainer.step}"
        return None


# ---------------------------------------------------------------------------------------------------- trainer
@dataclass
class TrainResult:
    """What :meth:`Trainer.fit` returns.

    Attributes
    ----------
    model : nn.Module       the trained model, holding the best weights.
    history : list of dict  one record per accepted step: ``step``, ``total``, the loss terms, ``lr``,
                            ``grad_norm``, ``time_s`` (see :func:`history_arrays` for plotting).
    best_loss, best_step    best total loss seen and the step it was evaluated at.
    steps : int             number of steps done so far (over resumed runs too).
    stop_reason : str       "completed", a time-budget message, or an interruption message.
    interrupted : bool      True when stopped by KeyboardInterrupt.
    elapsed_s : float       training time, summed over resumed runs.
    events : list of dict   rollbacks, restarts and stops: ``{"step", "event", "message"}``.
    """

    model: nn.Module
    history: list
    best_loss: float
    best_step: int | None
    steps: int
    stop_reason: str
    interrupted: bool
    elapsed_s: float
    events: list


class Trainer:
    """Optimise ``model`` against ``loss_fn(model, step, generator) -> (total, terms)``.

    Parameters
    ----------
    model : nn.Module
        Moved to ``config.device`` and ``config.dtype``.
    loss_fn : callable
        ``loss_fn(model, step, generator)`` returns ``(total, terms)``: ``total`` a 0-d tensor, ``terms``
        a dict of named scalars. It must draw all its randomness from ``generator`` (a CPU
        ``torch.Generator``) for runs to be reproducible and resumable.
    config : TrainConfig, optional
        Default: the ``laptop`` preset.
    callbacks : sequence of callables
        ``fn(step, trainer)`` called every ``config.callback_every`` steps and after the last step
        (e.g. a live plot of ``trainer.history``).
    checkpoint_path : path, optional
        Where :func:`save_checkpoint` writes (every ``config.checkpoint_every`` steps, every
        ``config.checkpoint_every_s`` seconds, and at the end).
    meta : dict, optional
        JSON-like description of the task stored in checkpoints (shapes' identity, loss weights...).

    Examples
    --------
    >>> model = torch.nn.Linear(2, 1)
    >>> def loss_fn(model, step, generator):
    ...     x = torch.rand(64, 2, generator=generator)
    ...     err = ((model(x)[:, 0] - x.sum(1)) ** 2).mean()
    ...     return err, {"mse": err}
    >>> result = Trainer(model, loss_fn, train_config("ci", steps=50)).fit()   # doctest: +SKIP
    """

    def __init__(self, model: nn.Module, loss_fn: LossFn, config: TrainConfig | None = None, *,
                 callbacks: Sequence[Callback] = (), checkpoint_path=None, meta: dict | None = None):
        if not isinstance(model, nn.Module):
            raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        if not callable(loss_fn):
            raise TypeError(f"loss_fn must be callable as loss_fn(model, step, generator), got {loss_fn!r}")
        config = train_config("laptop") if config is None else config
        if not isinstance(config, TrainConfig):
            raise TypeError(f"config must be a TrainConfig (see train_config), got {type(config).__name__}")
        for cb in callbacks:
            if not callable(cb):
                raise TypeError(f"callbacks must be callables fn(step, trainer), got {cb!r}")
        self.config = config
        self.device = torch.device(config.device) if config.device else default_device()
        self.dtype = _DTYPES[config.dtype]
        self.model = model.to(device=self.device, dtype=self.dtype)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        if not self.params:
            raise ValueError("the model has no trainable parameters")
        self.loss_fn = loss_fn
        self.callbacks = list(callbacks)
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        self.meta = dict(meta or {})
        self.generator = torch.Generator(device="cpu").manual_seed(config.seed)
        self.lr = config.lr
        self.optimizer = self._make_optimizer(self.lr)
        self.step = 0                       # number of steps done (accepted or rolled back)
        self.history: list[dict] = []
        self.events: list[dict] = []
        self.best_loss = math.inf
        self.best_step: int | None = None
        self.best_state: dict | None = None
        self.restarted = False
        self.rollbacks = 0
        self.accepted = 0
        self.elapsed_s = 0.0
        self.stop_reason: str | None = None
        self.interrupted = False
        self.terminated_by: int | None = None   # the signal (SIGTERM) received during the last fit
        self._recent: deque = deque(maxlen=config.guard_window)
        self._snapshot = self._take_snapshot()
        self._live_state: dict | None = None   # training state kept aside while the best is shown
        self.schedule = Schedule(config)       # the authors' schedule (see Schedule)
        self.summary = ""                      # one line about the last fit, printed at its end

    # ------------------------------------------------------------------ public
    def fit(self) -> TrainResult:
        """Run (or continue) training up to ``config.steps`` steps; restore the best weights at the end.

        Stops early, cleanly, on the time budget, on KeyboardInterrupt or on SIGTERM (what batch
        schedulers and ``docker stop`` send; handled between two steps when ``fit`` runs in the main
        thread; ``interrupted=True`` and ``terminated_by`` is the signal); the checkpoint (when a path
        is set) is written in every case. Raises :class:`TrainingDiverged` after too many rollbacks,
        after writing the checkpoint, whose ``stop_reason`` then starts with ``"diverged"`` and whose
        best weights are kept. Calling ``fit`` again continues from the training state, not from the
        restored best weights. Resuming is bit-exact from checkpoints written between steps (periodic,
        time budget, end of run, an interrupt raised by a callback); a Ctrl-C that lands inside a step
        may leave that step's update half applied.
        """
        cfg = self.config
        if self._live_state is not None:
            self.model.load_state_dict(self._live_state)
            self._live_state = None
        self.stop_reason, self.interrupted, self.terminated_by = None, False, None
        diverged = None
        restart_step = None if cfg.restart_at is None else round(cfg.restart_at * cfg.steps)
        start = time.perf_counter()
        elapsed0 = self.elapsed_s
        bar = tqdm(total=cfg.steps, initial=self.step, desc="train", leave=True, dynamic_ncols=True,
                   disable=progress_disabled())
        postfix_every = max(1, cfg.steps // 200)
        threads = torch.get_num_threads()
        if cfg.num_threads is not None:
            torch.set_num_threads(cfg.num_threads)
        signals: list[int] = []
        on_term = threading.current_thread() is threading.main_thread()
        if on_term:   # SIGTERM stops between two steps, like the time budget, so resuming stays exact
            previous_handler = signal.signal(signal.SIGTERM, lambda signum, frame: signals.append(signum))
        last_save = time.perf_counter()
        try:
            while self.step < cfg.steps:
                if signals:
                    self.terminated_by, self.interrupted = signals[0], True
                    self.stop_reason = (f"stopped by {signal.Signals(signals[0]).name} after {self.step} of "
                                        f"{cfg.steps} steps")
                    self._event("stop", self.stop_reason)
                    break
                if cfg.time_budget_s is not None and time.perf_counter() - start >= cfg.time_budget_s:
                    self.stop_reason = (f"time budget of {cfg.time_budget_s:g} s reached after "
                                        f"{self.step} of {cfg.steps} steps")
                    self._event("stop", self.stop_reason)
                    break
                if restart_step is not None and not self.restarted and self.step >= restart_step:
                    self._restart()
                self.elapsed_s = elapsed0 + time.perf_counter() - start
                self._one_step()
                stop = self.schedule.after_step(self)          # Schedule: restart, reload, early stops
                self.step += 1
                bar.update(1)
                if stop is not None:                           # Schedule: early stop
                    self.stop_reason = stop
                    self._event("stop", stop)
                    break
                if self.history and (self.step % postfix_every == 0 or self.step == cfg.steps):
                    bar.set_postfix(_postfix(self.history[-1]), refresh=False)
                if self.checkpoint_path is not None and self.step < cfg.steps and (
                        (cfg.checkpoint_every is not None and self.step % cfg.checkpoint_every == 0)
                        or (cfg.checkpoint_every_s is not None
                            and time.perf_counter() - last_save >= cfg.checkpoint_every_s)):
                    self.elapsed_s = elapsed0 + time.perf_counter() - start
                    save_checkpoint(self.checkpoint_path, self)
                    last_save = time.perf_counter()
                if self.callbacks and (self.step % cfg.callback_every == 0 or self.step == cfg.steps):
                    for cb in self.callbacks:
                        cb(self.step, self)
        except KeyboardInterrupt:
            self.interrupted = True
            self.stop_reason = f"interrupted by the user after {self.step} of {cfg.steps} steps"
            self._event("stop", self.stop_reason)
        except TrainingDiverged as e:   # saved below (marked diverged, best weights kept), then re-raised
            diverged = e
            self.stop_reason = f"diverged at step {self.step} of {cfg.steps} steps: {e}"
        finally:
            bar.close()
            torch.set_num_threads(threads)
            if on_term:
                signal.signal(signal.SIGTERM, previous_handler)
            if signals and self.terminated_by is None:   # after the last step: training is complete,
                self.terminated_by = signals[0]          # but the caller is still told to stop
            self.elapsed_s = elapsed0 + time.perf_counter() - start
        if self.stop_reason is None:
            self.stop_reason = "completed"
        if self.checkpoint_path is not None:
            save_checkpoint(self.checkpoint_path, self)
        if diverged is not None:
            self.summary = self.stop_reason
            raise diverged
        message = f"{self.step} of {cfg.steps} steps in {self.elapsed_s:.1f} s ({self.stop_reason})"
        if self._restore_best():
            message += f"; restored the best weights (step {self.best_step}, total loss {self.best_loss:.4g})"
        self.summary = message
        if not progress_disabled():
            tqdm.write(message)
        return self.result()

    def result(self) -> TrainResult:
        """The current :class:`TrainResult` (model, history, best loss, stop reason...)."""
        return TrainResult(model=self.model, history=self.history, best_loss=self.best_loss,
                           best_step=self.best_step, steps=self.step, stop_reason=self.stop_reason or "",
                           interrupted=self.interrupted, elapsed_s=self.elapsed_s, events=self.events)

    def state_dict(self) -> dict:
        """Everything needed to continue the run exactly (tensors moved to the CPU)."""
        model_state = self._live_state if self._live_state is not None else self.model.state_dict()
        flow_config, model_class = _model_description(self.model)
        return _to_cpu({
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "package_version": __version__,
            "model_class": model_class,
            "flow_config": flow_config,
            "train_config": self.config.to_dict(),
            "meta": copy.deepcopy(self.meta),
            "seed": self.config.seed,
            "step": self.step,
            "model_state": model_state,
            "optimizer_state": self.optimizer.state_dict(),
            "best_state": self.best_state,
            "best_loss": self.best_loss,
            "best_step": self.best_step,
            "history": self.history,
            "events": self.events,
            "generator_state": self.generator.get_state(),
            "guard": {"lr": self.lr, "rollbacks": self.rollbacks, "accepted": self.accepted,
                      "restarted": self.restarted, "recent": list(self._recent),
                      "snapshot": self._snapshot},
            "elapsed_s": self.elapsed_s,
            "stop_reason": self.stop_reason,
        })

    def resume(self, path, map_location="cpu") -> Trainer:
        """Load a checkpoint written by :func:`save_checkpoint` into this trainer, to continue the run.

        The model must have the checkpoint's architecture (differing flow-config keys are named in the
        error) and the training configuration must match, except for the run-time keys ``steps``,
        ``time_budget_s``, ``checkpoint_every``, ``callback_every``, ``device`` and ``num_threads``. With the same
        configuration, ``fit`` then continues exactly as the uninterrupted run would have.
        """
        ckpt = load_checkpoint(path, map_location=map_location)
        _check_model_matches(self.model, ckpt, path)
        mine, theirs = self.config.to_dict(), dict(ckpt["train_config"])
        differing = sorted(k for k in mine if k not in _RUNTIME_KEYS and mine[k] != theirs.get(k))
        if differing:
            details = ", ".join(f"{k}: checkpoint {theirs.get(k)!r} vs trainer {mine[k]!r}" for k in differing)
            raise ValueError(f"cannot resume {path}: its training configuration differs in {details}. "
                             "Build the Trainer with the checkpoint's configuration "
                             "(TrainConfig(**load_checkpoint(path)['train_config'])) or start a new run.")
        if self.meta and ckpt["meta"] and _plain(self.meta) != _plain(ckpt["meta"]):
            raise ValueError(f"cannot resume {path}: it was written for a different task "
                             f"(checkpoint meta {ckpt['meta']!r}, trainer meta {self.meta!r})")
        try:
            self.model.load_state_dict(ckpt["model_state"])
        except (RuntimeError, TypeError, AttributeError) as e:   # crafted or damaged weights
            raise ValueError(f"cannot resume {path}: its weights do not fit the model "
                             f"({' '.join(str(e).split())[:300]})") from e
        guard = ckpt["guard"]
        self.lr = guard["lr"]
        self.optimizer = self._make_optimizer(self.lr)
        self.optimizer.load_state_dict(ckpt["optimizer_state"])
        self.generator.set_state(ckpt["generator_state"])
        self.step = int(ckpt["step"])
        self.history = list(ckpt["history"])
        self.events = list(ckpt["events"])
        self.best_loss, self.best_step = float(ckpt["best_loss"]), ckpt["best_step"]
        self.best_state = ckpt["best_state"]
        self.rollbacks, self.accepted = int(guard["rollbacks"]), int(guard["accepted"])
        self.restarted = bool(guard["restarted"])
        self._recent = deque(guard["recent"], maxlen=self.config.guard_window)
        self._snapshot = guard["snapshot"]
        self.elapsed_s = float(ckpt["elapsed_s"])
        self.stop_reason = ckpt["stop_reason"]
        self._live_state = None
        return self

    # ------------------------------------------------------------------ internals
    def _make_optimizer(self, lr: float) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.params, lr=lr, weight_decay=self.config.weight_decay)

    def _set_lr(self, lr: float) -> None:
        self.lr = lr
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def _event(self, kind: str, message: str) -> None:
        self.events.append({"step": self.step, "event": kind, "message": message})

    def _take_snapshot(self) -> dict:
        return {"step": self.step, "model": _clone_state(self.model.state_dict()),
                "optimizer": copy.deepcopy(self.optimizer.state_dict())}

    def _one_step(self) -> None:
        cfg, step = self.config, self.step
        self.optimizer.zero_grad(set_to_none=True)
        out = self.loss_fn(self.model, step, self.generator)
        if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[0], torch.Tensor)
                and out[0].numel() == 1 and isinstance(out[1], dict)):
            raise TypeError("loss_fn(model, step, generator) must return (total, terms) with total a "
                            f"0-d tensor and terms a dict, got {type(out).__name__}: {out!r:.200}")
        total, terms = out
        value = float(total.detach())
        problem = None
        if not math.isfinite(value):
            problem = f"non-finite loss ({value})"
        elif (cfg.explosion_factor is not None and len(self._recent) >= max(1, cfg.guard_warmup)):
            median = statistics.median(self._recent)
            if value > cfg.explosion_factor * median:
                problem = (f"loss exploded ({value:.4g} > {cfg.explosion_factor:g} x the running median "
                           f"{median:.4g})")
        grad_norm = math.nan
        if problem is None:
            total.backward()
            max_norm = cfg.grad_clip if cfg.grad_clip is not None else math.inf
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.params, max_norm))
            if not math.isfinite(grad_norm):
                problem = f"non-finite gradient norm ({grad_norm})"
        if problem is not None:
            self._rollback(step, problem)
            return
        # the parameters at which this loss was evaluated are good: best / snapshot them before the update
        if self.schedule.is_best(self, value, step):        # Schedule: best weights
            self.best_loss, self.best_step = value, step
            self.best_state = _clone_state(self.model.state_dict())
        if self.accepted % cfg.snapshot_every == 0:
            self._snapshot = self._take_snapshot()
        self.optimizer.step()
        self.accepted += 1
        self._recent.append(value)
        record = {"step": step, "total": value}
        for k, v in terms.items():
            record[str(k)] = float(v.detach()) if isinstance(v, torch.Tensor) else float(v)
        record.update(lr=self.lr, grad_norm=grad_norm, time_s=self.elapsed_s)
        self.history.append(record)

    def _rollback(self, step: int, problem: str) -> None:
        cfg = self.config
        self.optimizer.zero_grad(set_to_none=True)
        self.rollbacks += 1
        if self.rollbacks > cfg.max_rollbacks:
            restored = self._restore_best()
            msg = (f"training diverged: {problem} at step {step}, after {cfg.max_rollbacks} rollbacks "
                   f"(learning rate now {self.lr:.3g}). ")
            msg += (f"The best weights (step {self.best_step}, total loss {self.best_loss:.4g}) were put back "
                    "into the model. " if restored else "")
            msg += "Try a lower lr, a smaller batch-to-weight ratio, or check the loss for NaN sources."
            self._event("diverged", msg)
            raise TrainingDiverged(msg)
        snap = self._snapshot
        self.model.load_state_dict(snap["model"])
        self.optimizer.load_state_dict(copy.deepcopy(snap["optimizer"]))
        old = self.lr
        self._set_lr(old * cfg.rollback_lr_factor)
        msg = (f"step {step}: {problem}; rolled back to the last good state (parameters of step "
               f"{snap['step']}) and lowered the learning rate {old:.3g} -> {self.lr:.3g} "
               f"(rollback {self.rollbacks} of at most {cfg.max_rollbacks})")
        self._event("rollback", msg)
        warnings.warn(msg, TrainingWarning, stacklevel=4)

    def _reload_best(self, lr_factor: float) -> float:
        """Reload the best weights (if any), re-create Adam at lr * lr_factor, take a fresh rollback
        snapshot; returns the old lr. Shared by the restart and the schedule's explosion reload."""
        old = self.lr
        if self.best_state is not None:
            self.model.load_state_dict(self.best_state)
        self.lr = old * lr_factor
        self.optimizer = self._make_optimizer(self.lr)
        self._snapshot = self._take_snapshot()
        return old

    def _restart(self) -> None:
        """The authors' schedule: reload the best weights and re-create Adam at lr * restart_lr_factor."""
        self._reload_best(self.config.restart_lr_factor)
        self.restarted = True
        self._event("restart", f"step {self.step}: reloaded the best weights (step {self.best_step}, total "
                               f"loss {self.best_loss:.4g}) and restarted Adam at lr {self.lr:.3g}")

    def _restore_best(self) -> bool:
        """Put the best weights into the model, keeping the training state aside for a later fit."""
        if self.best_state is None:
            return False
        if self._live_state is None:
            self._live_state = _clone_state(self.model.state_dict())
        self.model.load_state_dict(self.best_state)
        return True


_RUNTIME_KEYS = frozenset({"steps", "time_budget_s", "checkpoint_every", "checkpoint_every_s",
                           "callback_every", "device", "num_threads"})


def _postfix(record: dict) -> dict:
    skip = {"step", "lr", "grad_norm", "time_s"}
    return {k: f"{v:.3g}" for k, v in record.items() if k not in skip}


def _clone_state(state: dict) -> dict:
    return {k: v.detach().clone() for k, v in state.items()}


def history_arrays(history: list[dict]) -> dict[str, np.ndarray]:
    """A list of history records as a dict of arrays (missing values are NaN), for plotting.

    >>> h = history_arrays(result.history)                            # doctest: +SKIP
    >>> plt.semilogy(h["step"], h["total"])                          # doctest: +SKIP
    """
    keys: list[str] = []
    for rec in history:
        keys.extend(k for k in rec if k not in keys)
    return {k: np.array([rec.get(k, np.nan) for rec in history], dtype=float) for k in keys}


# ---------------------------------------------------------------------------------------------------- morph
@dataclass
class MorphResult:
    """What :func:`morph` returns.

    Attributes
    ----------
    flow : EFISFlow         the trained flow phi (best weights), S0 at t = 0 -> S1 at t = 1.
    history : list of dict  per-step loss records (see :func:`history_arrays`).
    config : TrainConfig    the resolved training configuration.
    best_loss, best_step    best total loss and its step.
    source, target : Shape  the two shapes (g0 = source.implicit, g1 = target.implicit).
    weights : LossWeights   the loss weights used.
    stop_reason, interrupted, elapsed_s, events, trainer  as in :class:`TrainResult`.
    """

    flow: nn.Module
    history: list
    config: TrainConfig
    best_loss: float
    best_step: int | None
    source: Any
    target: Any
    weights: Any
    stop_reason: str
    interrupted: bool
    elapsed_s: float
    events: list
    trainer: Trainer = field(repr=False)

    def field(self, mode: str = "meanw"):
        """The space-time implicit field of the morph (``"forw"``: f0, ``"backw"``: f1, ``"meanw"``: the
        blend of Sec. 5.2), a :class:`efis_nb.fields.MorphField`."""
        from efis_nb.fields import MorphField
        return MorphField(self.flow, self.trainer.g0, self.trainer.g1, mode)


def _implicit_on(g: nn.Module, device: torch.device) -> nn.Module:
    """``g`` itself if all its tensors are on ``device``, else a copy moved there (built-in shapes
    share their implicits, which must not be moved under other users' feet)."""
    tensors = list(g.parameters()) + list(g.buffers())
    if all(t.device == device for t in tensors):
        return g
    return copy.deepcopy(g).to(device)


PREPARED_PREFIX = "prepared:"
#: Where ``prepared:NAME`` looks for the folders of ``data_scripts/prepare.py`` (relative to the
#: working directory; an absolute or relative folder path works too).
PREPARED_ROOT = "data/prepared"


def _prepared_folder(text: str) -> Path | None:
    """The folder of a prepared shape named ``prepared:NAME`` or given as a folder path, else None."""
    if text.startswith(PREPARED_PREFIX):
        name = text[len(PREPARED_PREFIX):]
        folder = Path(name).expanduser() if os.sep in name or "/" in name else Path(PREPARED_ROOT) / name
        if not (folder / "mesh.ply").is_file():
            raise FileNotFoundError(
                f"no prepared shape {name!r} at {folder} (no mesh.ply); make it with "
                f"`python data_scripts/prepare.py mesh YOUR_MESH.ply --name {Path(name).name}`")
        return folder.resolve()
    path = Path(text).expanduser()
    if path.is_dir() and (path / "mesh.ply").is_file():
        return path.resolve()
    return None


def shape_identity(spec) -> dict:
    """A JSON-like identity of a shape for checkpoints and run folders.

    ``{"name": ...}`` for a built-in shape, ``{"path": absolute, "sha256": hex}`` for a mesh file,
    ``{"prepared": folder, "sha256": hex of its mesh.ply}`` for a shape prepared by
    ``data_scripts/prepare.py`` (``"prepared:NAME"`` or the folder's path), ``{"object": name}`` for a
    Shape object built in memory (which a checkpoint cannot rebuild).
    """
    from efis_nb import shapes
    if isinstance(spec, (str, os.PathLike)):
        text = os.fspath(spec)
        if text in shapes.names():
            return {"name": text}
        folder = _prepared_folder(text)
        if folder is not None:
            return {"prepared": str(folder), "sha256": file_sha256(folder / "mesh.ply")}
        path = Path(text).expanduser()
        if path.is_file():
            return {"path": str(path.resolve()), "sha256": file_sha256(path)}
        if path.suffix or os.sep in text:
            raise FileNotFoundError(f"mesh file not found: {path}")
        raise ValueError(f"unknown shape {text!r}: not a built-in shape ({shapes.names()}), "
                         "not prepared:NAME and not a mesh file path")
    if not (hasattr(spec, "implicit") and hasattr(spec, "dim")):
        raise TypeError(f"a shape must be a built-in name, a mesh file path or a Shape, got {type(spec).__name__}")
    return {"object": str(getattr(spec, "name", type(spec).__name__))}


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


#: Options of the SDF fitting of mesh files (:data:`efis_nb.fitting.SDF_DEFAULTS`) a run may set.
SDF_OPTIONS = ("method", "res", "hidden", "layers", "w0", "steps", "batch", "lr", "tol", "seed",
               "sign_supervision", "check_res", "check_refine", "check_verify", "repair")


def _source_mesh(ident: dict, options: dict):
    """The checked mesh of a mesh-file or prepared identity, cleaned (and repaired when asked):
    ``(mesh, MeshReport, repair info or None)``. Raises ValueError with what to do when unusable.
    Read and checked once per process and file version (:func:`efis_nb.mesh_io.load_checked`): the pair
    check, the fit and the meshing of one command share it."""
    from efis_nb import mesh_io
    if "prepared" in ident:
        return mesh_io.load_checked(Path(ident["prepared"]) / "mesh.ply")
    return mesh_io.load_checked(Path(ident["path"]), options.get("repair") or None)


def check_shapes(source, target, *, sdf: dict | None = None, topology: str = "refuse"):
    """Refuse a pair no flow can morph, before any fitting: :func:`efis_nb.shapes.check_pair` on the
    (cleaned, repaired when asked) meshes of mesh files, prepared shapes and built-in shapes.

    ``topology``: ``"refuse"`` raises :class:`efis_nb.shapes.TopologyMismatch` (a ValueError) for
    different genus or components; ``"warn"`` warns instead (:class:`TopologyWarning`), for teaching
    what a flow cannot do; ``"auto"`` refuses when a mesh file or prepared shape is involved (a fit
    would follow) and warns for built-in and in-memory shapes. Raises ValueError for a mesh that is
    unusable (open, pinched), FileNotFoundError for a missing file. Returns the two reports of
    ``check_pair`` (None after a warning).
    """
    from efis_nb import shapes
    if topology not in ("refuse", "warn", "auto"):
        raise ValueError(f"topology: expected 'refuse', 'warn' or 'auto', given {topology!r}")
    items, meshes = [], False
    for spec in (source, target):
        ident = shape_identity(spec)
        if "object" in ident:
            items.append(spec)
        elif "name" in ident:
            items.append(shapes.get(ident["name"]))
        else:
            opts = {**(sdf or {})}
            _check_sdf_options(opts)
            _, report, _ = _source_mesh(ident, opts)
            items.append(report)               # checked once when loaded: check_pair takes the report
            meshes = True
    dims = [getattr(s, "dim", 3) for s in items]
    if dims[0] != dims[1]:
        return None   # load_shape's callers report the dimension mismatch
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # check_mesh's warnings were or will be shown when loading
            return shapes.check_pair(*items)
    except shapes.TopologyMismatch as e:
        if topology == "refuse" or (topology == "auto" and meshes):
            raise
        warnings.warn(f"{e}; training anyway (topology={topology!r}): expect the morph to fail",
                      TopologyWarning, stacklevel=3)
        return None


class TopologyWarning(UserWarning):
    """Source and target differ in topology, and training was asked to go on (to show it fails)."""


def _check_sdf_options(options: dict) -> None:
    unknown = sorted(set(options) - set(SDF_OPTIONS))
    if unknown:
        raise TypeError(f"unknown SDF fitting option(s) {unknown}; valid options: {list(SDF_OPTIONS)}")


def load_shape(spec, *, sdf: dict | None = None, preset: str | None = None, sdf_cache=None,
               cache: bool = True):
    """A :class:`efis_nb.shapes.Shape` from a built-in name, a mesh file, a prepared shape or a Shape.

    A mesh file (PLY, OBJ, OFF, STL) is cleaned (:func:`efis_nb.mesh_io.clean_mesh`), repaired if
    ``sdf["repair"]`` asks, checked (watertight, manifold), normalised into [-0.9, 0.9]^3 and given its
    g by :func:`efis_nb.fitting.cached_fit`: the grid SDF for the ``ci``/``laptop`` presets, the paper's
    SIREN for ``paper`` (``sdf["method"]`` overrides), fitted once per mesh and options in the cache
    folder (:func:`efis_nb.fitting.cache_dir`). A prepared shape (``"prepared:NAME"`` or its folder)
    reuses the SDF that ``data_scripts/prepare.py`` fitted. The Shape's ``fit_report`` is the fit report
    (with ``cleaning`` and ``repair`` for mesh files).

    Parameters
    ----------
    sdf : dict of :data:`SDF_OPTIONS`.  preset : training preset, picks the fitting method.
    sdf_cache : path, optional; a copy of the fitted SDF file is written there (a run folder's record).
    cache : reuse / fill the cache folder (default True).
    """
    from efis_nb import fitting, mesh_io, shapes
    ident = shape_identity(spec)
    if "object" in ident:
        return spec
    if "name" in ident:
        return shapes.get(ident["name"])
    if "prepared" in ident:
        return shapes.load_prepared(ident["prepared"])
    options = dict(sdf or {})
    _check_sdf_options(options)
    path = Path(ident["path"])
    mesh, report, repair = _source_mesh(ident, options)
    normalised, _ = mesh_io.normalise(mesh)
    g, fit = fitting.cached_fit(normalised, options, preset=preset, progress=not progress_disabled(),
                                name=str(path), mesh_topology={"components": report.n_components,
                                                               "genus": report.component_genus})
    fit.update(cleaning=report.cleaning, repair=repair, mesh=report.summary())
    if sdf_cache is not None:
        fitting.save_sdf(g, fit, sdf_cache)
    return shapes.Shape(name=path.stem, dim=3, implicit=g, mesh=normalised, genus=report.genus,
                        description=f"mesh file {path} ({fit['method']} SDF)", fit_report=fit)


def inside_volume(g, dim: int, *, res: int | None = None, bound: float = 1.0) -> float:
    """Volume of {g < 0} in [-bound, bound]^d by counting the nodes of a ``res``^d grid (the authors'
    ``eval_mass_sdf``: (2 bound)^d * count / res^d). Default ``res``: 128 in 3D, 512 in 2D."""
    from efis_nb import meshing
    res = (128 if dim == 3 else 512) if res is None else int(res)
    with torch.no_grad():
        values = meshing.evaluate_grid(g, res, bound, dim=dim, progress=False)
    return float((2.0 * bound) ** dim * np.count_nonzero(values < 0) / res ** dim)


def equalise_volumes(shape0, shape1, *, res: int | None = None, tol: float = 1e-3, max_iter: int = 10):
    """Rescale the shape with the larger inside about the origin until both insides have the same volume.

    The authors' ``util.scale_volume``, which their ``train.py`` applies before every morph: volumes of
    {g < 0} counted on a grid over [-1, 1]^d (:func:`inside_volume`), the larger shape replaced by
    g'(x) = alpha g(x / alpha) (:class:`efis_nb.implicit.Scale`, an SDF stays an SDF) with its mesh or
    polyline scaled by alpha, alpha < 1 refined by alpha <- alpha (V_small / V(alpha))^(1/d) until
    |V(alpha) - V_small| <= ``tol`` (theirs: 1e-3, by a damped search; the grid count moves in steps, so
    the closest alpha of ``max_iter`` tries is kept). A volume-preserving regulariser
    (Eq. 16) then does not fight the morph.

    Returns
    -------
    shape0, shape1 : Shape   the pair, one of them rescaled (new objects; the inputs are not modified)
    alpha : float            the scale (1.0 when the volumes already agree)
    scaled : int             0 or 1, which shape was rescaled
    """
    from efis_nb.implicit import Scale
    d = shape0.dim
    v0, v1 = inside_volume(shape0.implicit, d, res=res), inside_volume(shape1.implicit, d, res=res)
    if min(v0, v1) <= 0:
        raise ValueError(f"cannot equalise volumes: the inside of {'S0' if v0 <= 0 else 'S1'} has no grid node "
                         f"in [-1, 1]^{d} (volumes {v0:.4g}, {v1:.4g})")
    scaled = 0 if v0 > v1 else 1
    big, target = (shape0, v1) if scaled == 0 else (shape1, v0)
    alpha, vol = 1.0, max(v0, v1)
    best = (abs(vol - target), alpha)
    for _ in range(max_iter):          # the grid count moves in steps: keep the closest alpha seen
        if best[0] <= tol:
            break
        alpha *= (target / vol) ** (1.0 / d)
        vol = inside_volume(Scale(big.implicit, alpha), d, res=res)
        best = min(best, (abs(vol - target), alpha))
    alpha = best[1]
    if alpha == 1.0:
        return shape0, shape1, 1.0, scaled
    mesh = None if big.mesh is None else big.mesh.copy()
    if mesh is not None:
        mesh.vertices = np.asarray(mesh.vertices) * alpha
    poly = None if big.polyline is None else [np.asarray(c) * alpha for c in big.polyline]
    new = dataclasses.replace(big, implicit=Scale(big.implicit, alpha).requires_grad_(False), mesh=mesh,
                              polyline=poly, description=f"{big.description} (scaled by {alpha:.4f} to "
                                                         f"equal volume)")
    return (new, shape1, alpha, 0) if scaled == 0 else (shape0, new, alpha, 1)


def morph(source, target, preset: str = "laptop", *, flow: dict | None = None, weights=None,
          landmarks=None, keyframes=None, callbacks: Sequence[Callback] = (), checkpoint=None, resume: bool = False,
          sdf: dict | None = None, topology: str = "auto", **overrides) -> MorphResult:
    """Train a flow that morphs ``source`` (S0, g0) into ``target`` (S1, g1): the losses of Sec. 5.

    Parameters
    ----------
    source, target : str or Shape
        Built-in shape names (:func:`efis_nb.shapes.names`), mesh file paths, or Shape objects.
    preset : str
        Training preset ``"paper"``, ``"laptop"`` (default) or ``"ci"`` (see :data:`TRAIN_PRESETS`).
    flow : dict, optional
        EFISFlow overrides (``n_layers``, ``width``...) on top of ``config.flow_preset``.
    weights : LossWeights or dict, optional
        Loss weights (default: the paper's, :class:`efis_nb.losses.LossWeights`).
    landmarks : optional
        Landmark pairs for Eq. (14), handed to :func:`efis_nb.losses.sample_morph_batch`.
    keyframes : (times (F,), points (F, K, d)), optional
        Points tracked over keyframe times in [0, 1] for the keyframe term (Eq. 14 over a sequence,
        :func:`efis_nb.losses.keyframe_loss`, weight ``weights.keyframes``), in every batch.
    callbacks : sequence of ``fn(step, trainer)``
    checkpoint : path, optional
        Checkpoint file written during and after training; with ``resume=True`` and an existing file the
        run continues from it.
    sdf : dict, optional
        SDF fitting options for mesh-file shapes (see :func:`load_shape`).
    topology : str
        What a pair of different genus or components does (:func:`check_shapes`): ``"auto"`` (default)
        refuses it when a mesh file or prepared shape is involved, before any fitting, and warns for
        built-in shapes (notebook 01 trains one to show that no flow can do it); ``"refuse"``, ``"warn"``.
    **overrides
        Any :class:`TrainConfig` field (``steps=``, ``lr=``, ``batch_size=``, ``time_budget_s=``...).

    Returns
    -------
    MorphResult

    Examples
    --------
    >>> result = morph("sphere", "rounded_box", preset="laptop")      # doctest: +SKIP
    >>> f = result.field("meanw")                                     # doctest: +SKIP
    """
    trainer, shape0, shape1, w = build_morph_trainer(source, target, preset, flow=flow, weights=weights,
                                                     landmarks=landmarks, keyframes=keyframes,
                                                     callbacks=callbacks,
                                                     checkpoint=checkpoint, sdf=sdf, topology=topology,
                                                     **overrides)
    if resume and checkpoint is not None and Path(checkpoint).exists():
        trainer.resume(checkpoint)
    res = trainer.fit()
    return MorphResult(flow=res.model, history=res.history, config=trainer.config, best_loss=res.best_loss,
                       best_step=res.best_step, source=shape0, target=shape1, weights=w,
                       stop_reason=res.stop_reason, interrupted=res.interrupted, elapsed_s=res.elapsed_s,
                       events=res.events, trainer=trainer)


def build_morph_trainer(source, target, preset: str = "laptop", *, flow: dict | None = None, weights=None,
                        landmarks=None, keyframes=None, callbacks: Sequence[Callback] = (), checkpoint=None,
                        config: TrainConfig | None = None, sdf: dict | None = None, sdf_cache=None,
                        topology: str | None = "auto", **overrides):
    """The :class:`Trainer` that :func:`morph` runs, with its shapes and weights (for custom loops).

    ``sdf`` / ``sdf_cache`` (a pair of paths): SDF fitting of mesh-file shapes, see :func:`load_shape`;
    the pair is checked first (:func:`check_shapes` with ``topology``, default ``"auto"``: a mismatch
    involving a mesh file is refused before any fitting, one of built-in shapes is a warning;
    ``None``: not checked here, the caller has run ``check_shapes``, as ``runs.run_morph`` does before
    it makes the run folder).
    Returns ``(trainer, source_shape, target_shape, weights)``; the trainer also carries ``source``,
    ``target``, ``weights`` and the implicits ``g0``, ``g1`` on its device, for callbacks.
    """
    from efis_nb.flow import EFISFlow
    from efis_nb.losses import LossWeights, morph_losses, sample_morph_batch

    ident0, ident1 = shape_identity(source), shape_identity(target)
    if topology is not None:
        check_shapes(source, target, sdf=sdf, topology=topology)   # before any fitting (Sec. 10)
    shape0 = load_shape(source, sdf=sdf, preset=preset, sdf_cache=None if sdf_cache is None else sdf_cache[0])
    shape1 = load_shape(target, sdf=sdf, preset=preset, sdf_cache=None if sdf_cache is None else sdf_cache[1])
    if shape0.dim != shape1.dim:
        raise ValueError(f"source and target must have the same dimension, got {shape0.dim}D "
                         f"({getattr(shape0, 'name', source)}) and {shape1.dim}D ({getattr(shape1, 'name', target)})")
    cfg = train_config(preset, **overrides) if config is None else config.replace(**overrides)
    volume_scale = None
    if cfg.equalise_volumes:               # the authors' util.scale_volume, before training
        shape0, shape1, alpha, which = equalise_volumes(shape0, shape1)
        volume_scale = {"alpha": alpha, "scaled": which}
        if landmarks is not None and alpha != 1.0:
            lm = [np.asarray(a, dtype=float) for a in landmarks]
            lm[which] = lm[which] * alpha
            landmarks = tuple(lm)
        if keyframes is not None and alpha != 1.0:
            raise ValueError("keyframes with equalise_volumes: the in-between keyframes have no single scale; "
                             "train with equalise_volumes=False")
    if weights is None:
        w = LossWeights()
    elif isinstance(weights, dict):
        w = LossWeights(**weights)
    elif isinstance(weights, LossWeights):
        w = weights
    else:
        raise TypeError(f"weights must be a LossWeights or a dict of its fields, got {type(weights).__name__}")
    with torch.random.fork_rng(devices=[]):   # the SIREN initialisation, reproducible from the seed
        torch.manual_seed(cfg.seed)
        model = EFISFlow(dim=shape0.dim, preset=cfg.flow_preset, **(flow or {}))
    trainer_device = torch.device(cfg.device) if cfg.device else default_device()
    dtype = _DTYPES[cfg.dtype]
    g0, g1 = _implicit_on(shape0.implicit, trainer_device), _implicit_on(shape1.implicit, trainer_device)

    def loss_fn(model, step, generator):
        # drawn on the CPU from the trainer's generator (so the same on every device), then moved
        batch = sample_morph_batch(shape0, shape1, cfg.batch_size, generator=generator, landmarks=landmarks,
                                   keyframes=keyframes, reg_bound=cfg.regulariser_bound, dtype=dtype,
                                   device=trainer_device)
        # sign term reported as a KL divergence: the same gradient as the paper's BCE (Eq. 13), but its
        # floor is 0 instead of the batch's target entropy (0.39 nats x weight 1e2 for the demo shapes),
        # which would otherwise drown the other terms in the total that best-weights tracking and the guard compare
        return morph_losses(model, g0, g1, batch, w, sign_kl=True, bend_stretch_points=cfg.bend_stretch_points,
                            bend_stretch_weighting=cfg.bend_stretch_weighting)

    meta = {"task": "morph", "source": ident0, "target": ident1,
            "weights": _plain(dataclasses.asdict(w)), "flow_overrides": _plain(dict(flow or {})),
            "landmarks": landmarks is not None, "keyframes": keyframes is not None}
    if volume_scale is not None:
        meta["volume_scale"] = volume_scale
    trainer = Trainer(model, loss_fn, cfg, callbacks=callbacks, checkpoint_path=checkpoint, meta=meta)
    trainer.schedule.weights = w.as_dict()            # Schedule's early stop compares weighted terms
    # for callbacks (live plots of the morph): the shapes and weights of the task
    trainer.source, trainer.target, trainer.weights = shape0, shape1, w
    trainer.g0, trainer.g1 = g0, g1
    return trainer, shape0, shape1, w
