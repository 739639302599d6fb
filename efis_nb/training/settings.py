"""Training settings: :class:`TrainConfig`, its presets (``ci``, ``laptop``, ``paper``) and their checks.

One dataclass holds every optimisation setting of a run (steps, batch, learning rate and schedule, guards,
checkpoint cadence, dtype, threads, the flow preset, the bending-stretching weighting); :func:`train_config`
gives a preset with overrides, each value checked against its field's type. The paper preset follows the
authors' code (Adam, lr 5e-5, weight decay 1e-5, clip 1.0, 45001 steps of batch 20000,
:data:`AUTHORS_SCHEDULE`).
"""
from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ['ALIGNMENTS', 'FLOW_INITS', 'LIMITS', 'REAL_SHAPE_TRAINING', 'TRAIN_PRESETS', 'TrainConfig',
           'train_config']

#: Upper bounds of the work one config may ask for (about 20 and 50 times the paper's 45001 steps and
#: batch 20000): a typo such as ``steps: 100000000000`` is refused instead of training until killed.
#: ``EFIS_ALLOW_LARGE=1`` lifts them (:func:`efis_nb.util.device.allow_large`).
LIMITS = {"steps": 1_000_000, "batch_size": 1_000_000}


# ---------------------------------------------------------------------------------------------------- config
#: How a flow starts (:attr:`TrainConfig.flow_init`).
FLOW_INITS = ("exact", "authors")

#: The source's pose before a morph (:attr:`TrainConfig.align`, :mod:`efis_nb.morphing.alignment`).
ALIGNMENTS = ("none", "principal_axes")


@dataclass
class TrainConfig:
    """Every knob of a training run; the defaults are the ``laptop`` preset (but ``num_threads``).

    Attributes
    ----------
    steps : int                 number of optimisation steps (one fresh batch each; paper: 45001; at most
                                ``LIMITS["steps"]`` unless ``EFIS_ALLOW_LARGE=1``).
    batch_size : int            points per batch, handed to the loss closure (paper: 20000; at most
                                ``LIMITS["batch_size"]`` unless ``EFIS_ALLOW_LARGE=1``).
    lr : float                  Adam learning rate (paper: 5e-5).
    weight_decay : float        Adam's L2 weight decay (paper: 1e-5).
    grad_clip : float | None    global gradient-norm clip (paper: 1.0); None disables it.
    restart_at : float | None   fraction of ``steps`` (or of ``time_budget_s``, when that comes first) at
                                which the best weights are reloaded and Adam is re-created at
                                ``lr * restart_lr_factor`` (paper: 0.8); None disables it.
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
                                regularisers (Eq. 15-17) are evaluated (:func:`efis_nb.losses.terms.sample_morph_batch`).
                                Paper text: 1; the authors' configs: 3 for most shapes (1 for armadillo-blob).
    bend_stretch_points : int | None  surface samples of each shape at which the bending and stretching
                                regularisers are evaluated when their weights are positive (App. C energies
                                as morphing regularisers, :func:`efis_nb.losses.terms.bend_stretch_terms`); None: all.
                                Default 128: they cost d + 1 reverse passes through g and d through the flow.
    bend_stretch_weighting : str  the change-of-variables weight of Eq. (A9) for them
                                (:data:`efis_nb.losses.thin_shell.WEIGHTINGS`; default "paper").
    bend_stretch_reduction : str  their reduction (:data:`efis_nb.losses.thin_shell.REDUCTIONS`): "entries"
                                (default, the authors' mean over the d x d entries, as editing) or "frobenius".
    flow_init : str             how the flow starts (:data:`FLOW_INITS`): ``"exact"``, zero last layers, psi_t = id
                                exactly; ``"authors"``, their start, a SIREN draw of every layer followed by
                                their 500-step identity warm-up ``init_id``
                                (:func:`efis_nb.training.warmup.identity_warmup_`). Paper preset: "authors";
                                laptop and ci: "exact", measured better (issue 26 item 1) on the demo morph
                                sphere -> rounded box, best total loss and forward Chamfer at t = 1: ci (100
                                steps) seeds 0, 1, 2: exact 0.631, 0.619, 0.755 and 9.72e-5, 9.69e-5,
                                9.85e-5; authors 0.824, 0.861, 0.876 and 9.88e-5, 1.02e-4, 1.01e-4 (final
                                isometry 0.011 against 0.018 at seed 0); laptop (200 steps, seed 0): exact
                                0.521 at step 163, 9.57e-5, Hausdorff 0.0221; authors 0.556 at step 190,
                                9.41e-5, 0.0221; all passed their verdicts. The warm-up itself: 7.5 s (ci)
                                and 12.6 s (laptop flow) on this CPU; after it mean |phi - x| = 5.7e-5 and
                                3.2e-5 but mean |psi_t - x| = 0.22 and 0.21 (ci, laptop flows, seed 0).
    align : str                 the source's pose before a morph (:data:`ALIGNMENTS`, a
                                deliberate difference from the paper, which morphs the shapes as given):
                                ``"none"`` (default), ``"principal_axes"`` (S0 turned onto S1's principal axes of
                                inertia). Not a default: with the default command, a rocker arm -> the torus
                                went from Hausdorff 0.33 to 0.026 turned, a cow with a tilted hole -> the torus
                                from 0.032 to 0.29 (:mod:`efis_nb.morphing.alignment`).
    equalise_volumes : bool     before a morph, rescale the larger shape about the origin until both
                                insides have the same volume (:func:`equalise_volumes`; the authors always do
                                it for morphing, ``util.scale_volume``).
    seed : int                  seeds the batch generator (and, in :func:`morph`, the flow's SIREN
                                initialisation; the flow still starts at the identity exactly).
    flow_preset : str           EFISFlow preset used by :func:`morph` ("paper", "laptop", "ci").
    device : str | None         "cpu", "cuda", ...; None -> :func:`efis_nb.util.device.default_device`.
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
    bend_stretch_reduction: str = "entries"
    flow_init: str = "exact"
    align: str = "none"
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
        from efis_nb.util.device import allow_large
        for name, most in LIMITS.items():
            if getattr(self, name) > most and not allow_large():
                raise ValueError(f"TrainConfig.{name} must be at most {most:_} (the paper's preset: "
                                 f"{TRAIN_PRESETS['paper'][name]:_}), got {getattr(self, name):_}; set "
                                 "EFIS_ALLOW_LARGE=1 to lift this bound on a machine that can take it")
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
        from efis_nb.losses.thin_shell import REDUCTIONS, WEIGHTINGS
        if self.bend_stretch_weighting not in WEIGHTINGS:
            raise ValueError(f"TrainConfig.bend_stretch_weighting must be one of {list(WEIGHTINGS)}, "
                             f"got {self.bend_stretch_weighting!r}")
        if self.flow_init not in FLOW_INITS:
            raise ValueError(f"TrainConfig.flow_init must be one of {list(FLOW_INITS)}, got {self.flow_init!r}")
        if self.bend_stretch_reduction not in REDUCTIONS:
            raise ValueError(f"TrainConfig.bend_stretch_reduction must be one of {list(REDUCTIONS)}, "
                             f"got {self.bend_stretch_reduction!r}")
        if self.align not in ALIGNMENTS:
            raise ValueError(f"TrainConfig.align must be one of {list(ALIGNMENTS)}, got {self.align!r}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"TrainConfig.dtype must be one of {sorted(_DTYPES)}, got {self.dtype!r}")
        from efis_nb.flow.efis_flow import PRESETS as _FLOW_PRESETS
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
                  checkpoint_every=1000, flow_init="authors"),
    "laptop": dict(AUTHORS_SCHEDULE, num_threads=1),
    "ci": dict(AUTHORS_SCHEDULE, steps=100, batch_size=400, lr=1e-3, flow_preset="ci", callback_every=25,
               num_threads=1),
}


#: What a morph of real shapes (mesh files, prepared shapes) gets on top of its preset, for the settings the
#: user did not give. Two unrelated real shapes need far more than the 200 steps that morph the built-in
#: shapes: the laptop preset trains until the schedule's early stop (converged) or ``time_budget_s``, sized
#: so that the whole ``python -m efis_nb morph`` (two fits, training, meshing and checking 11 frames) fits
#: in 10 minutes on a 2-core CPU (BENCHMARKS.md, "Real pairs"); the restart of the schedule comes at 80 % of
#: the budget. ``steps`` and ``time_budget_s`` go together: a config that gives either keeps its own.
#: ``lr`` 3e-4 instead of the built-in shapes' 1e-3: on fandisk -> homer at 1500 steps it gave Chamfer
#: 2.7e-4 / 6.0e-4 and Hausdorff 0.081 / 0.133 against 4.8e-4 / 7.0e-4 and 0.114 / 0.133 (BENCHMARKS.md).
REAL_SHAPE_TRAINING: dict[str, dict] = {
    "laptop": dict(steps=50000, time_budget_s=360.0, lr=3e-4),
}


def train_config(preset: str = "laptop", *, real_shapes: bool = False, **overrides) -> TrainConfig:
    """The :class:`TrainConfig` of a preset (``"paper"``, ``"laptop"``, ``"ci"``) with overrides.

    ``real_shapes``: the morph has a shape from a mesh file: :data:`REAL_SHAPE_TRAINING` applies to the
    settings not in ``overrides``.

    >>> train_config("ci", steps=20).steps
    20
    >>> train_config("laptop", real_shapes=True).time_budget_s
    360.0
    """
    if preset not in TRAIN_PRESETS:
        raise ValueError(f"unknown training preset {preset!r}; expected one of {sorted(TRAIN_PRESETS)}")
    _check_known(overrides, TrainConfig, "TrainConfig")
    base = dict(TRAIN_PRESETS[preset])
    if real_shapes:
        extra = dict(REAL_SHAPE_TRAINING.get(preset, {}))
        if {"steps", "time_budget_s"} & set(overrides):
            extra.pop("steps", None)
            extra.pop("time_budget_s", None)
        base.update(extra)
    return TrainConfig(**{**base, **overrides})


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
