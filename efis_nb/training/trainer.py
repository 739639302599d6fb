"""The generic training loop: progress, loss history, guards, best weights, checkpoints and resume.

Two levels of API:

* :class:`Trainer` optimises *any* ``nn.Module`` against a loss closure
  ``loss_fn(model, step, generator) -> (total, terms)``: ``total`` is a 0-d tensor to minimise, ``terms``
  a dict of named scalars (tensors or floats) shown in the progress bar and stored in the history. The
  closure draws its fresh batch for step ``step`` from ``generator`` (a CPU ``torch.Generator`` seeded by
  ``config.seed``), so the batch of step k depends only on the generator state: this is what makes a
  resumed run *exactly* the continuation of an uninterrupted one. Morphing, editing and landmark tasks
  only differ by their closure.
* :func:`morph` trains an :class:`~efis_nb.flow.efis_flow.EFISFlow` from a source to a target shape with the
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

Checkpoints (:mod:`efis_nb.training.checkpoint`: :func:`save_checkpoint`, :func:`load_checkpoint`, re-exported
here) hold everything needed to rebuild the flow and continue the run bit for bit; they are written
atomically and always loadable on a CPU. With a checkpoint path, :meth:`Trainer.fit` writes one every
``checkpoint_every_s`` seconds of training (60 in every preset, about 25 ms for the laptop flow and 50 ms
for the paper flow measured here), every ``checkpoint_every`` steps when set, and when it stops for any
reason: end, time budget, Ctrl-C, SIGTERM (handled between two steps) or divergence.

Stop requests. SIGTERM reaches :meth:`Trainer.fit` only in the main thread. Code that trains in another
thread (a Dask worker's task, :mod:`efis_nb.runs.collection`) asks for the same clean stop with
:func:`stop_requests`: ``with stop_requests(check):`` makes every ``fit`` of that thread call ``check()``
between two steps (at most every 0.2 s) and stop as on that signal once it returns a signal number.
"""
from __future__ import annotations

import contextlib
import copy
import math
import signal
import statistics
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from efis_nb.training.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    _check_model_matches,
    _model_description,
    _plain,
    _to_cpu,
    load_checkpoint,
    save_checkpoint,
)
from efis_nb.training.settings import _DTYPES, TrainConfig, train_config
from efis_nb.util.device import check_device, default_device, progress_disabled
from efis_nb.util.version import __version__

__all__ = ['Trainer', 'TrainResult', 'TrainingWarning', 'TrainingDiverged', 'history_arrays', 'stop_requests']


LossFn = Callable[[nn.Module, int, torch.Generator], "tuple[torch.Tensor, dict]"]
Callback = Callable[[int, "Trainer"], Any]


class TrainingWarning(RuntimeWarning):
    """A training step was rejected (non-finite or exploding loss/gradients) and rolled back."""


class TrainingDiverged(RuntimeError):
    """Training kept failing after ``max_rollbacks`` rollbacks."""


#: The stop checks of each thread (:func:`stop_requests`), polled by :meth:`Trainer.fit`.
_STOP_CHECKS = threading.local()
#: Seconds between two polls of the stop checks.
STOP_POLL_S = 0.2


@contextlib.contextmanager
def stop_requests(check: Callable[[], int | None]):
    """Within the block, every :meth:`Trainer.fit` of this thread stops between two steps, as on a signal,
    once ``check()`` returns that signal's number (e.g. ``signal.SIGTERM``): the checkpoint is written,
    ``terminated_by`` is the signal and the run resumes bit for bit. ``check`` is polled at most every
    :data:`STOP_POLL_S` seconds (it may read a file: :mod:`efis_nb.runs.collection` stops its workers so)."""
    if not callable(check):
        raise TypeError(f"stop_requests: expected a callable returning a signal number or None, got {check!r}")
    stack = getattr(_STOP_CHECKS, "stack", None)
    if stack is None:
        stack = _STOP_CHECKS.stack = []
    stack.append(check)
    try:
        yield
    finally:
        stack.remove(check)


def _requested_stop() -> int | None:
    for check in list(getattr(_STOP_CHECKS, "stack", ())):
        signum = check()
        if signum:
            return int(signum)
    return None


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
        self.device = check_device(config.device, "train.device") if config.device else default_device()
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
        # a time budget that ends before the steps do: the bar counts its seconds (the postfix gives the step)
        timed = cfg.time_budget_s is not None and cfg.steps - self.step > 1000
        bar = tqdm(total=round(cfg.time_budget_s) if timed else cfg.steps, initial=0 if timed else self.step,
                   desc="train", unit="s" if timed else "it", leave=True, dynamic_ncols=True,
                   bar_format=TIMED_BAR_FORMAT if timed else None, disable=progress_disabled())
        postfix_every = 10 if timed else max(1, cfg.steps // 200)
        threads = torch.get_num_threads()
        if cfg.num_threads is not None:
            torch.set_num_threads(cfg.num_threads)
        signals: list[int] = []
        on_term = threading.current_thread() is threading.main_thread()
        if on_term:   # SIGTERM stops between two steps, like the time budget, so resuming stays exact
            previous_handler = signal.signal(signal.SIGTERM, lambda signum, frame: signals.append(signum))
        last_save, last_poll = time.perf_counter(), -math.inf   # a stop already requested: no step
        polled = bool(getattr(_STOP_CHECKS, "stack", None))
        try:
            while self.step < cfg.steps:
                if polled and not signals and time.perf_counter() - last_poll >= STOP_POLL_S:
                    last_poll = time.perf_counter()
                    requested = _requested_stop()
                    if requested:
                        signals.append(requested)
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
                if restart_step is not None and not self.restarted and (
                        self.step >= restart_step or (cfg.time_budget_s is not None and time.perf_counter() - start
                                                      >= cfg.restart_at * cfg.time_budget_s)):
                    self._restart()     # at restart_at of the steps, or of the time budget if that comes first
                self.elapsed_s = elapsed0 + time.perf_counter() - start
                self._one_step()
                stop = self.schedule.after_step(self)          # Schedule: restart, reload, early stops
                self.step += 1
                if timed:
                    bar.update(min(round(time.perf_counter() - start), bar.total) - bar.n)
                else:
                    bar.update(1)
                if stop is not None:                           # Schedule: early stop
                    self.stop_reason = stop
                    self._event("stop", stop)
                    break
                if self.history and (self.step % postfix_every == 0 or self.step == cfg.steps):
                    bar.set_postfix({**({"step": self.step} if timed else {}), **_postfix(self.history[-1])},
                                    refresh=False)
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

    def begin_phase(self, name: str, lr: float | None = None) -> None:
        """The loss changes its definition from the next step on (a method trained in phases, e.g. INSD's
        velocity, then implicit, then fine-tuning): forget the best weights and the guard's running median
        (a loss of another phase is neither better nor an explosion), and set the learning rate to ``lr``
        if given. Recorded in ``events`` (kind ``"phase"``)."""
        self.best_loss, self.best_step, self.best_state = math.inf, None, None
        self._recent.clear()
        if lr is not None:
            self._set_lr(float(lr))
        self._event("phase", f"phase {name!r} from step {self.step}" + ("" if lr is None else f", lr {float(lr):.3g}"))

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


#: The bar of a time-budgeted run counts seconds: its rate ("1.00s/s") says nothing and is left out.
TIMED_BAR_FORMAT = "{l_bar}{bar}| {n_fmt}/{total_fmt} s [{elapsed}<{remaining}{postfix}]"


def short_number(v: float) -> str:
    """A loss value in at most 7 characters: two significant digits (``0.012``, ``1.2e-05``)."""
    return f"{float(v):.2g}"


def _postfix(record: dict) -> dict:
    """The progress bar's postfix: the total loss only, two digits (every term is in the history).

    One short field keeps the bar's text on one line in a notebook (JupyterLab at 1280 px with the file
    browser open wrapped the old postfix of every loss term, mid-number)."""
    return {"loss": short_number(record["total"])} if "total" in record else {}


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
