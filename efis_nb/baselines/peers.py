"""The morphing methods EFIS is measured against, under one interface (Fig. 6, Fig. 22, Tables 1 and 4).

:func:`fit_peer` trains one method on a pair of shapes, like :func:`efis_nb.morphing.task.morph` trains EFIS,
and returns a :class:`PeerResult`: ``result.field()`` is the morph's space-time implicit f(x, t), a
:class:`~efis_nb.morphing.fields.SpaceTimeField` that :func:`efis_nb.morphing.fields.mesh_sequence`, the metrics on
its meshes and the 2D filmstrips and scrubbers take as they take EFIS's; ``result.trajectories(points,
times)`` carries points where the method has a map; ``result.elapsed_s`` and ``result.history`` as for EFIS.

======================  ==========================================================  ============  ============
method                  what is trained (module)                                    f(x, t)       trajectories
======================  ==========================================================  ============  ============
``"neural_flow"``       NeuralFlow* (Fig. 6, App. E): the Neural Flow backbone       MorphField    yes (a flow)
                        with EFIS's losses (:mod:`~efis_nb.baselines.flow_peers`)
``"node"``              NODE morph (Fig. 22), EFIS's losses, 2D and 3D              MorphField    yes (ODE)
``"ncf"``               NCF morph (Fig. 22), EFIS's losses, even dimensions (2D)    MorphField    yes (a flow)
``"lipmlp"``            LipMLP (Liu et al. 2022) (:mod:`~efis_nb.baselines.lipmlp`)  the network   no
``"nise"``              NISE, vanilla (Novello et al. 2023) (:mod:`~efis_nb.baselines.nise`)  the network   no
``"adadiv"``            ADADIV (Buonomo et al. 2025) (:mod:`~efis_nb.baselines.adadiv`)  the implicit  no
``"insd"``              INSD (Sang et al. 2025) (:mod:`~efis_nb.baselines.insd`),    the implicit  no (Euler
                        needs correspondences                                                     path only)
======================  ==========================================================  ============  ============

The flow methods are built exactly as :func:`efis_nb.morphing.task.morph` builds EFIS
(:func:`efis_nb.morphing.task.build_morph_trainer`: the same shapes, volume equalisation, loss weights,
batches from the same seed, optimiser and the authors' schedule), with the backbone in place of the EFIS
flow; the backbone is initialised from the same seed. Their fields are
:class:`~efis_nb.morphing.fields.MorphField` s (modes ``forw``, ``backw``, ``meanw``, Sec. 5.2).
LipMLP, NISE and ADADIV train their own space-time networks with their own losses on the same shapes and
the same training preset (steps, batch, learning rate, seed; at ``paper`` their authors' settings), without
EFIS's schedule; their field is the implicit network itself (one mode). ADADIV equalises the two shapes'
volumes first, as its authors do (``equalise_volumes=False`` overrides it).

Correspondences (``landmarks=`` a pair of point sets, or ``keyframes=`` tracked points at times from 0 to 1)
are used as the EFIS paper says each method uses them (Table 4): the flow methods with EFIS's landmark or
keyframe term (Eq. 14, explicit); LipMLP, NISE and ADADIV implicitly, only through "corresponding points
should remain on the 0 level set" (a term w f(p, t)^2 at every point p of time t, w the method's own data
weight); INSD both ways (its match term and its on-surface term). INSD cannot run without them.

:data:`NOT_BUILT` lists methods of the paper's comparisons that are not built (none now);
``fit_peer`` raises ``NotImplementedError`` with its text for them.

Comparing them (notebook 06): :func:`compare_methods` gives one row per trained method (EFIS's
:class:`~efis_nb.morphing.task.MorphResult` included) with :func:`end_chamfer`, :func:`motion_share` (the Neural
Flow's inertia, Sec. 6.1), :func:`zero_set_over_t` (the topology of the method's own zero set and the area or
volume it encloses, over t), :func:`advected_distortion` (the strain of S0's mesh or curve carried by a flow),
whether trajectories and the group law exist and E_group (Eq. 21) where they do,
and the training time over EFIS's beside the paper's Table 1 ratio (:data:`PAPER_TABLE1`,
:func:`paper_time_ratios`); :func:`format_comparison` prints the rows as a table. 2D and 3D pairs alike.

Checkpoints and resuming are not supported for peers (the package's checkpoint format describes EFIS
flows); everything else of the :class:`~efis_nb.training.trainer.Trainer` (guards, best weights, time
budget, Ctrl-C) applies.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from efis_nb.baselines.flow_peers import FLOW_BACKBONES, morph_backbone
from efis_nb.morphing.fields import MODES, MorphField
from efis_nb.training.trainer import Callback, Trainer

__all__ = ["NOT_BUILT", "PAPER_TABLE1", "PAPER_TABLE1_SOURCE", "PEERS", "PeerResult", "advected_distortion",
           "compare_methods", "end_chamfer", "fit_peer", "format_comparison", "has_trajectories", "motion_share",
           "paper_time_ratios",
           "zero_level_curves", "zero_set_over_t"]

#: The methods :func:`fit_peer` trains.
PEERS = ("neural_flow", "node", "ncf", "lipmlp", "nise", "adadiv", "insd")

#: Methods of the paper's comparisons that are not built here, and why.
NOT_BUILT: dict[str, str] = {}

#: Where :data:`PAPER_TABLE1` comes from.
PAPER_TABLE1_SOURCE = ("EFIS paper, Table 1, 'Computation times for the experiments of Figures 5 and 7' (3D pairs, "
                       "each method at its own settings and step counts, measured on a Tesla V100)")

#: The paper's Table 1, in seconds: pair -> method -> training time. It has EFIS, NISE, LipMLP and ADADIV only
#: (no NeuralFlow*, NODE or NCF times). Typed from the paper (see :data:`PAPER_TABLE1_SOURCE`).
PAPER_TABLE1 = {
    "falcon-witch":    {"efis": 8139,  "nise": 3329,  "lipmlp": 2576, "adadiv": 9279},
    "armadillo-blob":  {"efis": 6045,  "nise": 2304,  "lipmlp": 6757, "adadiv": 5294},
    "bunny-fandisk":   {"efis": 23238, "nise": 10570, "lipmlp": 6160, "adadiv": 24425},
    "owls-fandisk":    {"efis": 18336, "nise": 8256,  "lipmlp": 5091, "adadiv": 19055},
    "submarine-horse": {"efis": 15287, "nise": 8163,  "lipmlp": 4518, "adadiv": 17746},
    "Faust1-5":        {"efis": 1533,  "nise": 1335,  "lipmlp": 3113, "adadiv": 3329},
}


def paper_time_ratios(method: str) -> dict:
    """The paper's Table 1 training time of ``method`` over EFIS's, per pair ({} where the table has no
    column for it: NeuralFlow*, NODE, NCF).

    >>> round(paper_time_ratios("nise")["falcon-witch"], 2)
    0.41
    >>> paper_time_ratios("ncf")
    {}
    """
    key = str(method).lower()
    return {pair: row[key] / row["efis"] for pair, row in PAPER_TABLE1.items() if key in row}


#: Training-setting overrides per method at the ``paper`` preset (the authors' own settings).
_PAPER_SETTINGS = {"lipmlp": {"steps": 200_000, "batch_size": 512, "lr": 1e-4},
                   "nise": {"lr": 1e-4}, "adadiv": {"lr": 5e-5}}

#: The field methods train with plain Adam: none of EFIS's schedule, weight decay or clipping.
_PLAIN_ADAM = {"restart_at": None, "restart_below": None, "best_improvement": 0.0, "reload_factor": None,
                   "stop_dirichlet": None, "stop_time": None, "min_lr": None, "weight_decay": 0.0, "grad_clip": None}

_FLOW_OPTIONS = {"neural_flow": ("time_embedding",), "ncf": (), "node": ("node_solver", "node_steps")}
_FIELD_OPTIONS = {"lipmlp": ("hidden", "layers", "alpha", "box", "activation"),
                  "nise": ("hidden", "layers", "w0", "speed", "time_range", "box"),
                  "adadiv": ("hidden", "layers", "w0", "band", "time_range", "box", "warm_start"),
                  "insd": ("hidden", "layers", "steps", "phases", "lr_halving", "near_sigma", "box", "consistent_lse")}

#: The weight of the implicit use of correspondences, w f(p, t)^2 (the method's own data weight).
_ZERO_LEVEL_WEIGHT = {"lipmlp": 1.0, "nise": 1e4, "adadiv": 1e4}


@dataclass
class PeerResult:
    """What :func:`fit_peer` returns.

    Attributes
    ----------
    method : str             one of :data:`PEERS`.
    model : nn.Module        the trained network (best weights): a flow (flow methods) or the field itself.
    history, config, best_loss, best_step, stop_reason, interrupted, elapsed_s, events, trainer
                             as in :class:`efis_nb.morphing.task.MorphResult`.
    source, target : Shape   the two shapes as trained (after volume equalisation, when on).
    g0, g1                   their implicits on the training device.
    options : dict           the method's resolved options (see its module).
    weights                  the EFIS loss weights (flow methods) or None.

    ``result.flow`` exists only for the flow methods (``hasattr(result, "flow")`` is False otherwise), so
    :func:`efis_nb.viz.view2d.filmstrip` and ``scrub`` treat a flow peer's result as a morph result (with
    trajectories and reference shapes) and take a field peer's ``result.field()`` as a plain field.
    """

    method: str
    model: nn.Module
    history: list
    config: Any
    best_loss: float
    best_step: int | None
    stop_reason: str
    interrupted: bool
    elapsed_s: float
    events: list
    source: Any
    target: Any
    g0: Any = field(repr=False)
    g1: Any = field(repr=False)
    options: dict = field(default_factory=dict)
    weights: Any = None
    trainer: Trainer = field(default=None, repr=False)

    @property
    def is_flow(self) -> bool:
        """True for the methods with a map x(t) (trajectories, group law): NeuralFlow*, NODE, NCF."""
        return self.method in FLOW_BACKBONES

    @property
    def flow(self) -> nn.Module:
        """The trained flow phi (flow methods only; AttributeError otherwise)."""
        if not self.is_flow:
            raise AttributeError(f"{self.method!r} has no flow: it trains a space-time field f(x, t) directly "
                                 "(use result.field())")
        return self.model

    def field(self, mode: str | None = "meanw"):
        """The morph's space-time implicit f(x, t): x (N, d), t -> (N,), with ``.at(t)`` and ``.dim``.

        Flow methods: a :class:`~efis_nb.morphing.fields.MorphField` of ``mode`` (``"forw"``: f0, Eq. 18;
        ``"backw"``: f1, Eq. 19; ``"meanw"``: the blend). Field methods have one field: ``mode`` must be
        ``"meanw"`` (the default, accepted so that code written for EFIS runs) or None.
        """
        if self.is_flow:
            return MorphField(self.model, self.g0, self.g1, "meanw" if mode is None else mode)
        if mode not in (None, "meanw"):
            if mode in MODES:
                raise ValueError(f"{self.method!r} trains one field f(x, t); the modes 'forw' and 'backw' "
                                 "(Eq. 18, 19) exist only for the flow methods")
            raise ValueError(f"mode must be one of {MODES} or None, got {mode!r}")
        return self.model

    @property
    def dim(self) -> int:
        """The dimension d of the morph."""
        return self.source.dim

    def at(self, t: float):
        """The slice x -> f(x, t) of :meth:`field` (so a result can be passed where a field is expected)."""
        return self.field().at(t)

    def trajectories(self, points, times: Sequence[float], t0: float = 0.0):
        """Positions (T, N, d) of points given at time t0, at each of ``times`` (flow methods only).

        See :func:`efis_nb.morphing.fields.trajectories`; LipMLP and NISE have no map and raise
        ``TypeError``."""
        if not self.is_flow:
            raise TypeError(f"{self.method!r} has no trajectories: it learns f(x, t) without a map x(t) "
                            "(the paper, Sec. 2: its trajectories are not explicit)")
        from efis_nb.morphing.fields import trajectories
        return trajectories(points, self.model, times, t0)


def fit_peer(method: str, source, target, preset: str = "laptop", *, options: dict | None = None,
             weights=None, landmarks=None, keyframes=None, callbacks: Sequence[Callback] = (),
             topology: str = "auto", sdf: dict | None = None, **overrides) -> PeerResult:
    """Train morphing method ``method`` from ``source`` (S0, t = 0) to ``target`` (S1, t = 1).

    Parameters
    ----------
    method : str
        One of :data:`PEERS` (``"neural_flow"``, ``"node"``, ``"ncf"``, ``"lipmlp"``, ``"nise"``, ``"adadiv"``,
        ``"insd"``).
    source, target : str or Shape
        As for :func:`efis_nb.morphing.task.morph` (built-in names, mesh paths, Shape objects).
    preset : ``"ci"``, ``"laptop"`` (default) or ``"paper"``
        The training preset (:data:`efis_nb.training.settings.TRAIN_PRESETS`); the flow backbones match
        the size of the preset's EFIS flow; LipMLP, NISE and ADADIV take their own sizes per preset and,
        at ``paper``, their authors' networks and learning rates (LipMLP also its steps and batch).
    options : dict, optional
        The method's options: NeuralFlow* ``time_embedding``; NODE ``node_solver``, ``node_steps``;
        LipMLP ``hidden``, ``layers``, ``alpha``, ``box``, ``activation``; NISE ``hidden``, ``layers``,
        ``w0``, ``speed``, ``time_range``, ``box``; ADADIV ``hidden``, ``layers``, ``w0``, ``band``,
        ``time_range``, ``box``, ``warm_start``; INSD ``hidden``, ``layers``, ``steps``, ``phases``,
        ``lr_halving``, ``near_sigma``, ``box``, ``consistent_lse`` (see each module's docstring).
    weights : LossWeights or dict, optional
        EFIS's loss weights, for the flow methods (default the paper's).
    landmarks : (x0 (K, d), x1 (K, d)), optional
        Corresponding points on S0 and S1 (module docstring: how each method uses them).
    keyframes : (times (F,), points (F, K, d)), optional
        Tracked points at times from 0 to 1 (Table 4). INSD needs ``landmarks`` or ``keyframes``.
    callbacks : sequence of ``fn(step, trainer)``
    topology, sdf : as for :func:`efis_nb.morphing.task.morph`.
    **overrides
        :class:`~efis_nb.training.settings.TrainConfig` fields (``steps=``, ``seed=``, ``lr=``...).

    Returns
    -------
    PeerResult

    Examples
    --------
    >>> res = fit_peer("lipmlp", "circle", "star", preset="ci")                    # doctest: +SKIP
    >>> fields.mesh_sequence(res.field(), [0, 0.5, 1], res=64)                      # doctest: +SKIP
    """
    from efis_nb.morphing.task import build_morph_trainer

    if not isinstance(method, str):
        raise TypeError(f"method must be a str, one of {PEERS}, got {type(method).__name__}")
    key = method.lower()
    if key in NOT_BUILT:
        raise NotImplementedError(NOT_BUILT[key])
    if key not in PEERS:
        raise ValueError(f"unknown morphing method {method!r}; expected one of {PEERS} "
                         f"(not built: {sorted(NOT_BUILT)})")
    options = dict(options or {})
    allowed = _FLOW_OPTIONS.get(key) or _FIELD_OPTIONS.get(key, ())
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise TypeError(f"unknown option(s) {unknown} for {key!r}; its options: {list(allowed)}")
    is_flow = key in FLOW_BACKBONES
    if not is_flow and weights is not None:
        raise ValueError(f"weights are EFIS's loss weights, for the flow methods {FLOW_BACKBONES}; "
                         f"{key!r} has its own loss (see its options)")
    settings = dict(_PAPER_SETTINGS.get(key, {})) if preset == "paper" else {}
    if not is_flow:
        settings.update(_PLAIN_ADAM)
    if key == "adadiv":                    # the authors rescale the shapes to equal volumes before ADADIV
        settings["equalise_volumes"] = True
    settings.update(overrides)
    if key == "insd" and landmarks is None and keyframes is None:
        raise ValueError("INSD needs correspondences: give landmarks=(x0 (K, d) on S0, x1 (K, d) on S1) or "
                         "keyframes=(times (F,), points (F, K, d)) (its velocity is trained to carry them)")
    flow_kw = {"landmarks": landmarks, "keyframes": keyframes} if is_flow else {}
    trainer0, shape0, shape1, w = build_morph_trainer(source, target, preset, weights=weights, sdf=sdf,
                                                      topology=topology, **flow_kw, **settings)
    cfg, g0, g1 = trainer0.config, trainer0.g0, trainer0.g1
    if not is_flow and (landmarks is not None or keyframes is not None) and (
            cfg.equalise_volumes or cfg.align != "none"):
        raise ValueError(f"{key!r} with correspondences needs the shapes as given (equalise_volumes "
                         f"{cfg.equalise_volumes}, align {cfg.align!r}): pass equalise_volumes=False and "
                         "align='none' (the points are given in the shapes' frame)")
    meta = {"task": "peer", "method": key, "source": trainer0.meta["source"], "target": trainer0.meta["target"],
            "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.items()}}
    if is_flow:
        with torch.random.fork_rng(devices=[]):          # initialised like efis_nb.morph's flow, from the seed
            torch.manual_seed(cfg.seed)
            model = morph_backbone(key, shape0.dim, cfg.flow_preset, **options)
        defaults = {"neural_flow": {"time_embedding": "linear"}, "ncf": {},
                    "node": {"node_solver": "rk4", "node_steps": 8}}[key]
        loss_fn, resolved = trainer0.loss_fn, {**defaults, **options}
    elif key == "lipmlp":
        from efis_nb.baselines.lipmlp import build_lipmlp
        model, loss_fn, resolved = build_lipmlp(shape0.dim, g0, g1, cfg, preset=preset, **options)
    elif key == "nise":
        from efis_nb.baselines.nise import build_nise
        model, loss_fn, resolved = build_nise(shape0, shape1, g0, g1, cfg, preset=preset, **options)
    elif key == "adadiv":
        from efis_nb.baselines.adadiv import build_adadiv
        model, loss_fn, resolved = build_adadiv(shape0, shape1, g0, g1, cfg, preset=preset, **options)
    else:
        from efis_nb.baselines.insd import build_insd
        model, loss_fn, resolved = build_insd(shape0, shape1, g0, g1, cfg, preset=preset, landmarks=landmarks,
                                              keyframes=keyframes, **options)
    if key in _ZERO_LEVEL_WEIGHT and (landmarks is not None or keyframes is not None):
        loss_fn = _with_zero_level(loss_fn, landmarks, keyframes, _ZERO_LEVEL_WEIGHT[key], shape0.dim, cfg.dtype)
        resolved = {**resolved, "correspondences": "implicit (f = 0 at the points)"}
    meta["correspondences"] = (None if landmarks is None and keyframes is None
                               else "landmarks" if landmarks is not None else "keyframes")
    trainer = Trainer(model, loss_fn, cfg, callbacks=callbacks, meta=meta)
    if hasattr(loss_fn, "bind"):                          # INSD's phases
        loss_fn.bind(trainer)
    if is_flow:
        trainer.schedule.weights = w.as_dict()            # the authors' early stop, as for EFIS
    trainer.source, trainer.target, trainer.g0, trainer.g1 = shape0, shape1, g0, g1
    res = trainer.fit()
    elapsed = res.elapsed_s + float(getattr(model, "warm_start_s", 0.0))     # ADADIV's start as the source
    return PeerResult(method=key, model=res.model, history=res.history, config=cfg, best_loss=res.best_loss,
                      best_step=res.best_step, stop_reason=res.stop_reason, interrupted=res.interrupted,
                      elapsed_s=elapsed, events=res.events, source=shape0, target=shape1, g0=g0, g1=g1,
                      options=resolved, weights=w if is_flow else None, trainer=trainer)


def _with_zero_level(loss_fn, landmarks, keyframes, weight: float, dim: int, dtype: str):
    """A field method's loss plus ``weight`` mean f(p, t)^2 over the corresponding points p of time t: the
    EFIS paper's implicit use of correspondences ("corresponding points should remain on the 0 level set")."""
    from efis_nb.baselines.insd import insd_keyframes
    from efis_nb.training.settings import _DTYPES

    times, points = insd_keyframes(landmarks, keyframes, dim=dim)
    F_, K = points.shape[:2]
    p = torch.as_tensor(points.reshape(F_ * K, dim), dtype=_DTYPES[dtype])
    t = torch.as_tensor(np.repeat(times, K), dtype=_DTYPES[dtype])

    def wrapped(model, step, generator):
        total, terms = loss_fn(model, step, generator)
        dev = next(model.parameters()).device
        zero = model(p.to(dev), t.to(dev)).pow(2).mean()
        return total + weight * zero, {**terms, "correspondences": zero}

    return wrapped


def end_chamfer(result, *, res: int = 128, bound: float = 1.2, n_samples: int = 10000) -> dict:
    """Chamfer and Hausdorff distances of a morph's own ends to the shapes: ``chamfer0``, ``hausdorff0`` at
    t = 0 against S0, ``chamfer1``, ``hausdorff1`` at t = 1 against S1, for a :class:`PeerResult` or an EFIS
    :class:`~efis_nb.morphing.task.MorphResult`.

    What is compared is what the method itself produces at each end. A flow's blended field equals g0 and
    g1 at the ends by construction, so for flows (EFIS and the flow peers) the end shapes are those the flow
    carries: f1 = g1(phi((x, 0), 1)) at t = 0 (S1 carried back, ``backw``) and f0 = g0(phi((x, 1), -1))
    at t = 1 (S0 carried forward, ``forw``). LipMLP and NISE have one field, fitted at both ends.
    Zero sets by :func:`efis_nb.morphing.fields.mesh_sequence` (contours in 2D, meshes in 3D), distances by
    :func:`efis_nb.surfaces.distances.chamfer_distance` against the shapes' polylines (2D) or meshes (3D);
    an end with no zero set gives inf.

    Returns
    -------
    dict with ``chamfer0``, ``chamfer1``, ``hausdorff0``, ``hausdorff1`` (floats).
    """
    from efis_nb.morphing.fields import mesh_sequence
    from efis_nb.surfaces import distances

    flow_like = getattr(result, "is_flow", None)
    flow_like = hasattr(result, "flow") if flow_like is None else flow_like
    f_start, f_end = (result.field("backw"), result.field("forw")) if flow_like else (result.field(),) * 2
    out = {}
    for k, (f, t, shape) in enumerate(((f_start, 0.0, result.source), (f_end, 1.0, result.target))):
        frame = mesh_sequence(f, [t], res=res, bound=bound, progress=False, allow_empty=True)[0]
        pts = _frame_points(frame)
        empty = pts is None or (not hasattr(pts, "vertices") and len(pts) == 0)
        ref = _shape_points(shape)
        out[f"chamfer{k}"] = float("inf") if empty else distances.chamfer_distance(pts, ref, n_samples=n_samples)
        out[f"hausdorff{k}"] = float("inf") if empty else distances.hausdorff_distance(pts, ref, n_samples=n_samples)
    return {k: out[k] for k in ("chamfer0", "chamfer1", "hausdorff0", "hausdorff1")}


def _frame_points(frame):
    if isinstance(frame, list):                     # 2D: a list of (M, 2) curves
        return np.concatenate(frame) if frame else None
    return frame if len(frame.vertices) else None   # 3D: a mesh (sampled by chamfer_distance)


def _shape_points(shape):
    if shape.dim == 2:
        return np.concatenate([np.asarray(c) for c in shape.polyline])
    return shape.mesh



# ------------------------------------------------------------------------------------------- comparison
def has_trajectories(result) -> bool:
    """True when a result has a map x(t) (EFIS's :class:`~efis_nb.morphing.task.MorphResult` and the flow peers),
    False for the field methods (LipMLP, NISE, ADADIV), which learn f(x, t) only."""
    flag = getattr(result, "is_flow", None)
    return hasattr(result, "flow") if flag is None else bool(flag)


def motion_share(result, t: float = 0.5, *, n_times: int = 21) -> float:
    """The share of the final displacement of S0's points reached at time t (Sec. 6.1, the Neural Flow's
    inertia): S0's first boundary curve (2D) or its mesh vertices (3D) carried by the result's flow to
    ``n_times`` times in [0, 1], :func:`efis_nb.morphing.metrics.motion_profile` of those positions, read at t.
    Constant speed along straight lines gives t; less means the shape stays back and moves late.

    Only for results with trajectories (:func:`has_trajectories`); the field methods raise ``TypeError``.
    """
    from efis_nb.morphing.fields import trajectories
    from efis_nb.morphing.metrics import motion_profile

    if not has_trajectories(result):
        raise TypeError(f"{getattr(result, 'method', type(result).__name__)!r} has no trajectories, so no motion "
                        "share: it learns f(x, t) without a map x(t)")
    if not 0.0 <= float(t) <= 1.0:
        raise ValueError(f"t must lie in [0, 1], got {t}")
    shape = result.source
    points = shape.polyline[0][:-1] if shape.dim == 2 else np.asarray(shape.mesh.vertices)
    times = np.linspace(0.0, 1.0, int(n_times))
    return float(np.interp(float(t), times, motion_profile(trajectories(points, result.flow, times))))


def _method_key(result) -> str:
    return getattr(result, "method", None) or "efis"


def compare_methods(results: dict, *, reference: str | None = None, reference_s: float | None = None,
                    res: int = 128, bound: float = 1.2,
                    n_samples: int = 10000, group_n: int = 2000, seed: int = 0, t_share: float = 0.5,
                    topology_times: Sequence[float] = (0.0, 0.25, 0.5, 0.75, 1.0),
                    distortion_times: Sequence[float] = (0.5, 1.0)) -> list[dict]:
    """One row per trained method of a comparison run (the table of notebook 06): quality, motion, flow laws
    and training time.

    Parameters
    ----------
    results : dict name -> result
        EFIS's :class:`~efis_nb.morphing.task.MorphResult` and :class:`PeerResult` s, trained on the same pair.
    reference : str, optional
        The entry the training times are divided by (default: the first EFIS result, else the first entry).
    reference_s : float, optional
        The reference time in seconds instead of that entry's ``elapsed_s`` (e.g. the mean of two EFIS runs,
        one before and one after the others, on a machine whose speed drifts).
    res, bound, n_samples : as for :func:`end_chamfer`.
    group_n, seed : points and seed of E_group (:func:`efis_nb.morphing.metrics.group_error`, Eq. 21).
    t_share : the time of :func:`motion_share`.
    topology_times : the times at which the method's own zero set is measured (:func:`zero_set_over_t`: its
        topology and the area (2D) or volume (3D) it encloses, over t).
    distortion_times : the times at which S0's mesh (3D) or first boundary curve (2D), carried by the flow, is
        measured against itself at t = 0 (:func:`advected_distortion`).

    Returns
    -------
    list of dict with ``name``, ``method`` (``"efis"`` or a :data:`PEERS` key), ``steps``, ``elapsed_s``,
    ``time_ratio``, ``chamfer0``, ``chamfer1``, ``hausdorff0``, ``hausdorff1``, ``trajectories`` (bool),
    ``motion_share`` (None without trajectories), ``group_law`` (bool: the method has a flow, so the group law
    is defined), ``E_group`` (None without), ``curves`` (at each of ``topology_times``, the zero set's topology:
    the number of curves in 2D, (components, genus) in 3D), ``volume`` (at each of ``topology_times``, the area
    (2D) or volume (3D) it encloses), ``distortion`` (:func:`advected_distortion` at ``distortion_times``: the
    edge strain of the advected mesh or curve and, in 3D, its triangles' area change; None without
    trajectories), ``paper_ratio`` (the paper's Table 1 ratio on falcon-witch, or None), ``paper_ratio_range``
    ((min, max) over Table 1's pairs, or None).
    """
    from efis_nb.morphing.metrics import group_error

    if not results:
        raise ValueError("compare_methods needs at least one result")
    if reference is None:
        reference = next((k for k, r in results.items() if _method_key(r) == "efis"), next(iter(results)))
    if reference not in results:
        raise KeyError(f"reference {reference!r} is not one of the results {list(results)}")
    ref_s = float(results[reference].elapsed_s if reference_s is None else reference_s)
    rows = []
    for name, r in results.items():
        key, traj = _method_key(r), has_trajectories(r)
        paper = paper_time_ratios(key)
        zs = zero_set_over_t(r, topology_times, res=res, bound=bound)
        row = {"name": name, "method": key, "steps": len(r.history), "elapsed_s": float(r.elapsed_s),
               "time_ratio": float(r.elapsed_s) / ref_s if ref_s > 0 else float("nan"),
               **end_chamfer(r, res=res, bound=bound, n_samples=n_samples), "trajectories": traj,
               "motion_share": motion_share(r, t_share) if traj else None, "group_law": traj,
               "E_group": group_error(r.flow, n=group_n, dim=r.source.dim, seed=seed) if traj else None,
               "curves": zs["topology"], "volume": [float(v) for v in zs["measure"]],
               "distortion": advected_distortion(r, distortion_times) if traj else None,
               "paper_ratio": (1.0 if key == "efis" else paper.get("falcon-witch")),
               "paper_ratio_range": ((min(paper.values()), max(paper.values())) if paper else
                                     ((1.0, 1.0) if key == "efis" else None))}
        rows.append(row)
    return rows


def zero_level_curves(result, times: Sequence[float] = (0.0, 0.25, 0.5, 0.75, 1.0), *, res: int = 128,
                      bound: float = 1.2) -> list[int]:
    """How many zero-level curves (2D) the morph's own field has at each time: the topology over t.

    The field is the one a method produces itself: for results with a flow ``forw``,
    f0 = g0(phi((x, t), -t)) (Eq. 18; the source carried, one curve at every t for a flow of a one-curve
    source, up to the grid), for the field methods their f(x, t). Contours by
    :func:`efis_nb.surfaces.meshing.extract_contours` on a ``res`` grid over [-bound, bound]^2, through
    :func:`zero_set_over_t` (the field must have ``dim`` 2, as every SpaceTimeField has); a time
    without a zero set counts 0, a curve cut by the box counts as one (neither prints a warning: the count is
    the answer).
    """
    if result.source.dim != 2:
        raise ValueError("zero_level_curves counts 2D curves; for 3D meshes use zero_set_over_t")
    return zero_set_over_t(result, times, res=res, bound=bound)["topology"]


def zero_set_over_t(result, times: Sequence[float] = (0.0, 0.25, 0.5, 0.75, 1.0), *, res: int = 128,
                    bound: float = 1.2) -> dict:
    """The morph's own zero set at each time, in 2D or 3D: its topology and the area or volume it encloses.

    The field is the one the method produces itself (as in :func:`zero_level_curves`): ``forw`` for results
    with a flow, f0 = g0(phi((x, t), -t)) (Eq. 18), the network f(x, t) for the field methods; its zero set by
    :func:`efis_nb.morphing.fields.mesh_sequence` on a ``res`` grid over [-bound, bound]^d.

    Returns
    -------
    dict with
    ``topology`` : list, one per time: 2D the number of curves (as :func:`zero_level_curves`), 3D
        ``(components, genus)`` (:func:`efis_nb.surfaces.topology.topology_over_time`); ``(0, 0)`` / 0 for an
        empty zero set; 3D ``None`` where the mesh is not closed (cut by the box), whose genus is undefined.
    ``measure`` : (T,) float array, the enclosed area (2D: the sum of the curves' signed areas, inside on the
        left, so holes subtract) or volume (3D: the mesh's, NaN where it is not closed); 0 for an empty zero set.
    ``frames`` : list, one per time: the zero set itself (2D a list of (M, 2) curves, 3D a trimesh.Trimesh,
        empty where there is none), for drawing.
    """
    import warnings

    from efis_nb.morphing.fields import mesh_sequence
    from efis_nb.surfaces.topology import topology_over_time

    f = result.field("forw") if has_trajectories(result) else result.field()
    dim = result.source.dim
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="level 0.0 is not crossed")
        warnings.filterwarnings("ignore", message="the surface is cut by the grid box")
        frames = mesh_sequence(f, [float(t) for t in times], res=res, bound=bound, progress=False, allow_empty=True)
    topo, measure = [], []
    for frame in frames:
        if dim == 2:
            topo.append(len(frame))
            measure.append(sum(0.5 * float(np.sum(c[:-1, 0] * c[1:, 1] - c[1:, 0] * c[:-1, 1])) for c in frame))
            continue
        if len(frame.faces) == 0:
            topo.append((0, 0))
            measure.append(0.0)
        elif frame.is_watertight:
            topo.append(topology_over_time([frame])[0])
            measure.append(float(frame.volume))
        else:
            topo.append(None)
            measure.append(float("nan"))
    return {"topology": topo, "measure": np.asarray(measure, dtype=float), "frames": frames}


def format_comparison(rows: list[dict], *, markdown: bool = True, t_share: float = 0.5) -> str:
    """The rows of :func:`compare_methods` as a Markdown table (``IPython.display.Markdown`` draws it) or, with
    ``markdown=False``, as aligned plain text. A method without a zero set at an end shows "no zero set";
    the paper's Table 1 ratio is given on falcon-witch, with its range over the table's six pairs. The zero set
    over t reads as the number of curves (2D) or components/genus (3D, "open" where a mesh is cut by the box),
    beside the area (2D) or volume (3D) it encloses. The advected mesh (3D) or curve (2D) of
    :func:`advected_distortion` reads, at each of its times, as "t=...: median/p90 edge strain" and in 3D ", median
    |log(A'/A)|"; "no map" for the field methods."""
    if not rows:
        raise ValueError("format_comparison needs at least one row")
    is_3d = any(c is None or isinstance(c, tuple) for r in rows for c in r["curves"])
    header = ["method", "steps", "training", "x ref.", "paper x EFIS (Table 1)", "Chamfer t=0", "Chamfer t=1",
              "Hausdorff t=0", "Hausdorff t=1", f"motion share at t={t_share:g}",
              "components/genus over t" if is_3d else "curves over t", "volume over t" if is_3d else "area over t",
              ("advected mesh: edge strain median/p90, |log(A'/A)| median" if is_3d else
               "advected curve: segment strain median/p90"),
              "trajectories", "group law: E_group"]

    def dist(v, fmt):
        return "no zero set" if not np.isfinite(v) else format(v, fmt)

    def paper(r):
        if r["paper_ratio_range"] is None:
            return "not in Table 1"
        if r["method"] == "efis":
            return "1"
        lo, hi = r["paper_ratio_range"]
        return f"{r['paper_ratio']:.2f} (falcon-witch); {lo:.2f}-{hi:.2f}"

    body = [[r["name"], str(r["steps"]), f"{r['elapsed_s']:.1f} s", f"{r['time_ratio']:.2f}", paper(r),
             dist(r["chamfer0"], ".2e"), dist(r["chamfer1"], ".2e"), dist(r["hausdorff0"], ".3f"),
             dist(r["hausdorff1"], ".3f"), "-" if r["motion_share"] is None else f"{r['motion_share']:.2f}",
             " ".join(_topology_text(c) for c in r["curves"]),
             " ".join("-" if not np.isfinite(v) else f"{v:.3f}" for v in r["volume"]),
             _distortion_text(r.get("distortion")),
             "yes" if r["trajectories"] else "no (f(x, t) only)",
             f"yes: {r['E_group']:.1e}" if r["group_law"] else "no (no map)"] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(h.replace("|", "\\|") for h in header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |" for cells in body]
        return "\n".join(lines)
    widths = [max(len(h), *(len(b[k]) for b in body)) for k, h in enumerate(header)]
    def fmt(cells):
        return "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()
    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *map(fmt, body)])


def _topology_text(c) -> str:
    if c is None:
        return "open"
    return f"{c[0]}/{c[1]}" if isinstance(c, tuple) else str(c)


def advected_distortion(result, times: Sequence[float] = (0.5, 1.0)) -> dict | None:
    """How much the flow distorts S0's own discretisation: its mesh (3D) or first boundary curve (2D) carried to
    each of ``times`` and compared, edge by edge and triangle by triangle, with itself at t = 0 (Sec. 6.2: the
    advected mesh is the morph's correspondence).

    The vertices x are carried by :func:`efis_nb.morphing.fields.trajectories`, x(t) = phi((x, 0), t), and the
    moved mesh keeps S0's faces. Measured against the rest mesh:

    * edge strain |l'/l - 1| of every edge (:func:`efis_nb.edit.arap.edge_strain`; in 2D of every segment of
      the closed curve), summarised by its median and 90th percentile: 0 for a rigid motion, |s - 1| for a
      scaling by s;
    * in 3D, the area change |log(A'/A)| of every triangle, summarised by its median: 0 for a rigid motion,
      2 |log s| for a scaling by s, whatever the edges do (a shear that keeps areas gives 0).

    Edges and triangles of zero rest length or area (none in the built-in meshes) are left out. Only for results
    with trajectories (:func:`has_trajectories`): the field methods have no map, and give None.

    Parameters
    ----------
    result : EFIS's :class:`~efis_nb.morphing.task.MorphResult` or a :class:`PeerResult`
    times : T floats in [0, 1]

    Returns
    -------
    None without trajectories, else a dict with ``times`` (T floats), ``strain_median``, ``strain_p90`` (T floats
    each), ``log_area_median`` (T floats in 3D, None in 2D) and ``n_edges``, ``n_faces`` (how many were
    measured; ``n_faces`` 0 in 2D).
    """
    from efis_nb.edit.arap import edge_strain
    from efis_nb.morphing.fields import trajectories

    if not has_trajectories(result):
        return None
    times = [float(t) for t in np.asarray(times, dtype=np.float64).reshape(-1)]
    if not times or not all(0.0 <= t <= 1.0 for t in times):
        raise ValueError(f"times must be a non-empty sequence of times in [0, 1], got {times}")
    shape = result.source
    if shape.dim == 2:
        points = np.asarray(shape.polyline[0][:-1], dtype=np.float64)          # the closed curve, (M, 2)
        edges = np.stack([np.arange(len(points)), np.roll(np.arange(len(points)), -1)], axis=1)
        faces = None
    else:
        mesh = shape.mesh
        points, faces = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
        edges = np.asarray(mesh.edges_unique)
    rest_len = np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1)
    keep_e = rest_len > 0
    if faces is not None:
        rest_area = _triangle_areas(points, faces)
        keep_f = rest_area > 0
    moved = trajectories(points, result.flow, times)                            # (T, V, d)
    out = {"times": times, "strain_median": [], "strain_p90": [], "log_area_median": [] if faces is not None else None,
           "n_edges": int(keep_e.sum()), "n_faces": 0 if faces is None else int(keep_f.sum())}
    for x in moved:
        x = np.asarray(x, dtype=np.float64)
        if faces is None:
            strain = np.abs(np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1) / np.where(keep_e, rest_len, 1.0)
                            - 1.0)[keep_e]
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                strain = edge_strain(mesh, x)[keep_e]
            ratio = _triangle_areas(x, faces)[keep_f] / rest_area[keep_f]
            with np.errstate(divide="ignore"):
                out["log_area_median"].append(float(np.median(np.abs(np.log(ratio)))))
        out["strain_median"].append(float(np.median(strain)))
        out["strain_p90"].append(float(np.percentile(strain, 90)))
    return out


def _triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    import trimesh

    return trimesh.triangles.area(vertices[faces])          # (F,) per-triangle areas


def _distortion_text(d) -> str:
    if d is None:
        return "no map"
    parts = []
    for k, t in enumerate(d["times"]):
        text = f"t={t:g}: {d['strain_median'][k]:.3f}/{d['strain_p90'][k]:.3f}"
        if d["log_area_median"] is not None:
            text += f", {d['log_area_median'][k]:.3f}"
        parts.append(text)
    return "; ".join(parts)
