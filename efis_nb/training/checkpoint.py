"""Checkpoints of training runs: written atomically, read on a CPU whatever device saved them.

A checkpoint is a ``torch.save`` dict with a format tag and version (:data:`CHECKPOINT_FORMAT`,
:data:`CHECKPOINT_VERSION`), the model class and flow config, the train config, the task description,
and the full state of a :class:`~efis_nb.training.trainer.Trainer` (model, optimizer, best weights, history,
generator, guard): enough to rebuild the flow (:func:`load_flow`) and to continue the run bit for bit
(:meth:`~efis_nb.training.trainer.Trainer.resume`). Files that are not checkpoints of this package, or that do
not match the model they are loaded into, are refused with an error saying which.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from torch import nn

from efis_nb.util.atomic import atomic_write
from efis_nb.util.version import __version__

__all__ = ["save_checkpoint", "load_checkpoint", "load_flow", "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION"]

#: Format tag and version written into every checkpoint of this package.
CHECKPOINT_FORMAT = "efis_nb.training.checkpoint"
CHECKPOINT_VERSION = 1


def _to_cpu(obj):
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().clone()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def _plain(obj):
    """Tuples -> lists, recursively (checkpoints and YAML hold plain containers)."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _model_description(model: nn.Module) -> tuple[dict | None, str]:
    cls = f"{type(model).__module__}.{type(model).__qualname__}"
    cfg = getattr(model, "config", None)
    if cfg is not None and dataclasses.is_dataclass(cfg):
        return _plain(dataclasses.asdict(cfg)), cls
    return None, cls


def _check_model_matches(model: nn.Module, ckpt: dict, path) -> None:
    mine, cls = _model_description(model)
    theirs = ckpt.get("flow_config")
    if cls != ckpt.get("model_class"):
        raise ValueError(f"checkpoint {path} holds a {ckpt.get('model_class')}, "
                         f"it cannot be loaded into a {cls}")
    if mine is None and theirs is None:
        return
    mine, theirs = mine or {}, theirs or {}
    differing = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    if differing:
        details = ", ".join(f"{k}: checkpoint {theirs.get(k)!r} vs model {mine.get(k)!r}" for k in differing)
        raise ValueError(f"checkpoint {path} was saved from a flow with a different configuration "
                         f"({details}); build the flow with EFISFlow.from_config(load_checkpoint(path)"
                         f"['flow_config']) or use load_flow(path)")


def save_checkpoint(path, trainer) -> Path:
    """Write ``trainer``'s full state to ``path`` atomically (temporary file in the same folder, then
    ``os.replace``), so an interruption never leaves a half-written checkpoint.

    The file holds: format tag and version, the model class and flow config, the train config, the task
    description (``meta``: shapes' identity, loss weights...), seed, step, model, optimizer and best
    states, history, events, generator state, guard state and elapsed time. Returns the path.
    """
    # duck-typed (no import of efis_nb.morphing.task, which builds on this module): a Trainer's state carries
    # the format tag, a plain module's state_dict does not
    state = trainer.state_dict() if callable(getattr(trainer, "state_dict", None)) else None
    if not (isinstance(state, dict) and state.get("format") == CHECKPOINT_FORMAT):
        raise TypeError(f"save_checkpoint expects an efis_nb.training.trainer.Trainer, got {type(trainer).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda f: torch.save(state, f))


_REQUIRED_KEYS = ("version", "model_class", "flow_config", "train_config", "meta", "step", "model_state",
                  "optimizer_state", "best_state", "best_loss", "best_step", "history", "events",
                  "generator_state", "guard", "elapsed_s", "stop_reason")


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (on a CPU by default, whatever saved it).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` for a file that is not a
    checkpoint of this package (unreadable, no or wrong format tag, newer version, missing entries).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # re-raised with the path and what was expected
        raise ValueError(f"{path} is not an efis_nb checkpoint: torch.load could not read it "
                         f"({type(e).__name__}: {str(e)[:200]})") from e
    if not isinstance(ckpt, dict) or "format" not in ckpt:
        what = f"a dict with keys {sorted(ckpt)[:8]}" if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not an efis_nb checkpoint: expected a dict with format tag "
                         f"{CHECKPOINT_FORMAT!r}, got {what}")
    if ckpt["format"] != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not an efis_nb checkpoint: format tag {ckpt['format']!r}, "
                         f"expected {CHECKPOINT_FORMAT!r}")
    if not isinstance(ckpt.get("version"), int) or ckpt["version"] > CHECKPOINT_VERSION:
        raise ValueError(f"{path} has checkpoint version {ckpt.get('version')!r}; this efis_nb "
                         f"({__version__}) reads versions up to {CHECKPOINT_VERSION}")
    missing = [k for k in _REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise ValueError(f"{path} is an incomplete efis_nb checkpoint: missing {missing}")
    return ckpt


def load_flow(path, which: str = "best", map_location="cpu"):
    """Rebuild the :class:`~efis_nb.flow.efis_flow.EFISFlow` of a checkpoint with its ``"best"`` (default) or
    ``"last"`` (training state) weights, on ``map_location``. Weights that do not match the config, or
    hold NaN or infinite values, are a ValueError naming the file."""
    from efis_nb.flow.efis_flow import EFISFlow
    if which not in ("best", "last"):
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    ckpt = load_checkpoint(path, map_location=map_location)
    if ckpt["flow_config"] is None or not ckpt["model_class"].endswith("EFISFlow"):
        raise ValueError(f"{path} holds a {ckpt['model_class']}, not an EFISFlow")
    state = ckpt["best_state"] if which == "best" and ckpt["best_state"] is not None else ckpt["model_state"]
    # sizes checked against the weights on the meta device first: crafted metadata (a width of 1e9)
    # must not allocate anything
    try:
        with torch.device("meta"):
            probe = EFISFlow.from_config(ckpt["flow_config"])
    except (TypeError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: invalid flow_config {ckpt['flow_config']!r:.300}: {e}") from e
    expected = {k: tuple(v.shape) for k, v in probe.state_dict().items()}
    given = ({k: tuple(v.shape) for k, v in state.items() if isinstance(v, torch.Tensor)}
             if isinstance(state, dict) else {})
    if not given or given != expected:
        bad = sorted(k for k in set(expected) | set(given) if expected.get(k) != given.get(k))
        raise ValueError(f"{path}: its {'best' if state is ckpt['best_state'] else 'last'} weights do not "
                         f"match its flow_config ({len(bad)} of {len(expected)} tensors differ or are "
                         f"missing, e.g. {', '.join(f'{k}: {given.get(k)} vs {expected.get(k)}' for k in bad[:3])})")
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"{path}: its {'best' if state is ckpt['best_state'] else 'last'} weights hold NaN or "
                         f"infinite values ({len(bad)} of {len(state)} tensors, e.g. {bad[0]}): the checkpoint is "
                         "damaged; train the run again (--force)")
    flow = EFISFlow.from_config(ckpt["flow_config"])
    dtype = next(iter(state.values())).dtype
    flow = flow.to(dtype=dtype)
    flow.load_state_dict(state)
    return flow.to(map_location) if isinstance(map_location, (str, torch.device)) else flow
