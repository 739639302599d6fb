"""efis_nb: Explicit flows for implicit surfaces (EFIS, SIGGRAPH 2026), as a teaching library.

The public API is small; the modules are listed in README.md, one line each. The names below are the
ones a notebook needs most; everything else is reached through its module (``efis_nb.shapes.get``,
``efis_nb.meshing.extract_mesh``, ...).
"""
__version__ = "0.1.0"

from . import (baselines, edit, editing, fields, figure, implicit, losses, meshing, metrics, sampling, shapes,
               train)
from .device import default_device, env_preset, short_warnings
from .fields import MorphField, advect, compose_pairwise, trajectories
from .flow import EFISFlow, FlowConfig
from .losses import LossWeights
from .train import Trainer, load_checkpoint, load_flow, morph, train_config

short_warnings()                 # the package's warnings print as one line, without a source path

__all__ = [
    "EFISFlow", "FlowConfig", "LossWeights", "MorphField", "Trainer", "__version__", "advect",
    "baselines", "compose_pairwise", "default_device", "edit", "editing", "env_preset", "fields", "figure",
    "implicit",
    "load_checkpoint", "load_flow", "losses", "meshing", "metrics", "morph", "sampling", "shapes",
    "train", "train_config", "trajectories",
]
