"""The morph task (Sec. 5): an EFIS flow from a source to a target shape, in one call.

:func:`morph` loads and checks both shapes (:func:`efis_nb.surfaces.spec.load_shape`), optionally equalises
their volumes (:func:`equalise_volumes`), builds the flow (:class:`efis_nb.flow.efis_flow.EFISFlow`) and a
:class:`efis_nb.training.trainer.Trainer` whose loss closure is :func:`efis_nb.losses.terms.morph_losses`
(Eq. 11-17 on a fresh batch of :func:`efis_nb.losses.terms.sample_morph_batch` per step), trains, and
returns a :class:`MorphResult` (the flow, the shapes, the history, :meth:`MorphResult.field` for f0, f1
and their blend). :func:`build_morph_trainer` stops before training (run folders resume through it).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from efis_nb.surfaces.spec import _implicit_on, check_shapes, load_shape, shape_identity
from efis_nb.training.checkpoint import (
    _plain,
)
from efis_nb.training.settings import _DTYPES, TrainConfig, train_config
from efis_nb.training.trainer import Callback, Trainer
from efis_nb.util.device import check_device, default_device

__all__ = ['MorphResult', 'morph', 'build_morph_trainer']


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

    def verdict(self, *, times=None, res: int = 96, bound: float = 1.2, refine: int = 0):
        """Did the morph come out right? :func:`efis_nb.morphing.verdict.assess`, the verdict that
        ``python -m efis_nb morph`` writes into metrics.json and prints as its last line: the end distances
        against limits from the shapes' sizes and their own implicits' floors, and the checked topology of
        the forward field at ``times`` (default 0, 0.1, ..., 1) against the source's. A notebook shows it
        as a table; ``str(v)`` is its line. Returns a :class:`efis_nb.morphing.verdict.Verdict` (details in
        ``v.details``)."""
        from efis_nb.morphing.verdict import assess
        run = {"stop_reason": self.stop_reason, "steps": self.trainer.step, "steps_planned": self.config.steps,
               "preset": self.config.flow_preset,
               "time_budget_s": self.config.time_budget_s, "training_time_s": self.elapsed_s,
               "aligned": bool((self.trainer.meta or {}).get("alignment"))}
        v, v.details = assess(self.flow, self.source, self.target, times=times, res=res, bound=bound,
                              refine=refine, g0=self.trainer.g0, g1=self.trainer.g1, run=run)
        return v

    def field(self, mode: str = "meanw"):
        """The space-time implicit field of the morph (``"forw"``: f0, ``"backw"``: f1, ``"meanw"``: the
        blend of Sec. 5.2), a :class:`efis_nb.morphing.fields.MorphField`."""
        from efis_nb.morphing.fields import MorphField
        return MorphField(self.flow, self.trainer.g0, self.trainer.g1, mode)


def inside_volume(g, dim: int, *, res: int | None = None, bound: float = 1.0) -> float:
    """Volume of {g < 0} in [-bound, bound]^d by counting the nodes of a ``res``^d grid (the authors'
    ``eval_mass_sdf``: (2 bound)^d * count / res^d). Default ``res``: 128 in 3D, 512 in 2D."""
    from efis_nb.surfaces import meshing
    res = (128 if dim == 3 else 512) if res is None else int(res)
    with torch.no_grad():
        values = meshing.evaluate_grid(g, res, bound, dim=dim, progress=False)
    return float((2.0 * bound) ** dim * np.count_nonzero(values < 0) / res ** dim)


def equalise_volumes(shape0, shape1, *, res: int | None = None, tol: float = 1e-3, max_iter: int = 10):
    """Rescale the shape with the larger inside about the origin until both insides have the same volume.

    The authors' ``util.scale_volume``, which their ``train.py`` applies before every morph: volumes of
    {g < 0} counted on a grid over [-1, 1]^d (:func:`inside_volume`), the larger shape replaced by
    g'(x) = alpha g(x / alpha) (:class:`efis_nb.surfaces.implicit.Scale`, an SDF stays an SDF) with its mesh or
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
    from efis_nb.surfaces.implicit import Scale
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
    shape0, shape1 = apply_volume_scale(shape0, shape1, {"alpha": alpha, "scaled": scaled})
    return shape0, shape1, alpha, scaled


def apply_volume_scale(shape0, shape1, volume_scale: dict | None):
    """The pair as a flow trained with :func:`equalise_volumes` saw it: ``volume_scale`` is what that run
    recorded (``{"alpha": a, "scaled": 0 or 1}``, the checkpoint's ``meta["volume_scale"]``; None: no
    rescaling). The scaled shape's implicit becomes g'(x) = a g(x / a), its mesh or polyline is scaled by a.
    Used after training (``reconstruct``, collections) so that the frames and metrics are those of the
    shapes the flow morphs. Returns ``(shape0, shape1)`` (new objects where rescaled)."""
    from efis_nb.surfaces.implicit import Scale
    if not volume_scale or float(volume_scale.get("alpha", 1.0)) == 1.0:
        return shape0, shape1
    alpha, which = float(volume_scale["alpha"]), volume_scale.get("scaled")
    if which not in (0, 1) or not (alpha > 0 and math.isfinite(alpha)):
        raise ValueError(f"volume_scale must be {{'alpha': a > 0, 'scaled': 0 or 1}}, got {volume_scale!r}")
    big = shape0 if which == 0 else shape1
    mesh = None if big.mesh is None else big.mesh.copy()
    if mesh is not None:
        mesh.vertices = np.asarray(mesh.vertices) * alpha
    poly = None if big.polyline is None else [np.asarray(c) * alpha for c in big.polyline]
    new = dataclasses.replace(big, implicit=Scale(big.implicit, alpha).requires_grad_(False), mesh=mesh,
                              polyline=poly, description=f"{big.description} (scaled by {alpha:.4f} to "
                                                         f"equal volume)")
    return (new, shape1) if which == 0 else (shape0, new)


def morph(source, target, preset: str = "laptop", *, flow: dict | None = None, weights=None,
          landmarks=None, keyframes=None, callbacks: Sequence[Callback] = (), checkpoint=None, resume: bool = False,
          sdf: dict | None = None, topology: str = "auto", **overrides) -> MorphResult:
    """Train a flow that morphs ``source`` (S0, g0) into ``target`` (S1, g1): the losses of Sec. 5.

    Parameters
    ----------
    source, target : str or Shape
        Built-in shape names (:func:`efis_nb.surfaces.shapes.names`), mesh file paths, or Shape objects.
    preset : str
        Training preset ``"paper"``, ``"laptop"`` (default) or ``"ci"`` (see :data:`TRAIN_PRESETS`).
    flow : dict, optional
        EFISFlow overrides (``n_layers``, ``width``...) on top of ``config.flow_preset``.
    weights : LossWeights or dict, optional
        Loss weights (default: the paper's, :class:`efis_nb.losses.terms.LossWeights`).
    landmarks : optional
        Landmark pairs for Eq. (14), handed to :func:`efis_nb.losses.terms.sample_morph_batch`.
    keyframes : (times (F,), points (F, K, d)), optional
        Points tracked over keyframe times in [0, 1] for the keyframe term (Eq. 14 over a sequence,
        :func:`efis_nb.losses.terms.keyframe_loss`, weight ``weights.keyframes``), in every batch.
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
    from efis_nb.flow.efis_flow import EFISFlow
    from efis_nb.losses.terms import LossWeights, morph_losses, sample_morph_batch

    ident0, ident1 = shape_identity(source), shape_identity(target)
    if topology is not None:
        check_shapes(source, target, sdf=sdf, topology=topology)   # before any fitting (Sec. 10)
    shape0 = load_shape(source, sdf=sdf, preset=preset, sdf_cache=None if sdf_cache is None else sdf_cache[0])
    shape1 = load_shape(target, sdf=sdf, preset=preset, sdf_cache=None if sdf_cache is None else sdf_cache[1])
    if shape0.dim != shape1.dim:
        raise ValueError(f"source and target must have the same dimension, got {shape0.dim}D "
                         f"({getattr(shape0, 'name', source)}) and {shape1.dim}D ({getattr(shape1, 'name', target)})")
    real = any("path" in i or "prepared" in i for i in (ident0, ident1))    # mesh files: REAL_SHAPE_TRAINING
    cfg = train_config(preset, real_shapes=real, **overrides) if config is None else config.replace(**overrides)
    alignment = None
    if cfg.align != "none":                # the source's pose (a deliberate difference, morphing.alignment)
        from efis_nb.morphing.alignment import alignment_for, apply_alignment, move_points
        alignment = alignment_for(cfg.align, shape0, shape1)
        if keyframes is not None:
            raise ValueError("keyframes with align: the keyframes are given in the source's pose; train "
                             "with align='none'")
        shape0 = apply_alignment(shape0, alignment)
        if landmarks is not None:
            landmarks = (move_points(landmarks[0], alignment), landmarks[1])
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
    trainer_device = check_device(cfg.device, "train.device") if cfg.device else default_device()
    dtype = _DTYPES[cfg.dtype]
    if cfg.flow_init == "authors":             # their SIREN draw and 500-step init_id (a resume overwrites it)
        from efis_nb.training.warmup import identity_warmup_
        model = model.to(device=trainer_device, dtype=dtype)
        identity_warmup_(model, "morph", generator=torch.Generator().manual_seed(cfg.seed))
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
                            bend_stretch_weighting=cfg.bend_stretch_weighting,
                            bend_stretch_reduction=cfg.bend_stretch_reduction)

    meta = {"task": "morph", "source": ident0, "target": ident1,
            "weights": _plain(dataclasses.asdict(w)), "flow_overrides": _plain(dict(flow or {})),
            "landmarks": landmarks is not None, "keyframes": keyframes is not None}
    if alignment is not None:
        meta["alignment"] = alignment
    if volume_scale is not None:
        meta["volume_scale"] = volume_scale
    trainer = Trainer(model, loss_fn, cfg, callbacks=callbacks, checkpoint_path=checkpoint, meta=meta)
    trainer.schedule.weights = w.as_dict()            # Schedule's early stop compares weighted terms
    # for callbacks (live plots of the morph): the shapes and weights of the task
    trainer.source, trainer.target, trainer.weights = shape0, shape1, w
    trainer.g0, trainer.g1 = g0, g1
    return trainer, shape0, shape1, w
