"""efis_nb: Explicit flows for implicit surfaces (EFIS, SIGGRAPH 2026), as a teaching library.

The folders follow the paper, from the bottom up; README.md lists every module in one line:

* ``util/``       machinery used everywhere (device, environment switches, atomic writes)
* ``flow/``       Sec. 4: coupling layers and :class:`EFISFlow`
* ``surfaces/``   Sec. 3, 6: implicits, SIRENs, shapes, meshes, fitting, meshing, sampling, topology
* ``losses/``     Sec. 5, App. C: the loss terms (Eq. 11-17) and the thin-shell energies (A7-A9)
* ``training/``   the generic Trainer, its settings and presets, checkpoints
* ``morphing/``   Sec. 5-7: the morph task, space-time fields, metrics, correspondences
* ``edit/``       Sec. 8: the edit task and ARAP
* ``baselines/``  Sec. 9: the Table 2 backbones and the comparison tables
* ``viz/``        2D and 3D views, scrubbers, stills, posters
* ``runs/``       YAML configs, run folders, collections on Dask, the command line

Imports run one way, from ``runs`` and ``viz`` down to ``flow``, ``surfaces`` and ``util``
(tests/test_imports.py checks it). The names below are the few a notebook needs most.
"""
from efis_nb import edit, losses
from efis_nb.flow.efis_flow import EFISFlow, FlowConfig
from efis_nb.losses.terms import LossWeights
from efis_nb.morphing.fields import MorphField, advect, compose_pairwise, trajectories
from efis_nb.morphing.task import morph
from efis_nb.surfaces import figure  # noqa: F401  (registers the figure's poses as shapes "figure_<pose>")
from efis_nb.training.checkpoint import load_checkpoint, load_flow
from efis_nb.training.settings import train_config
from efis_nb.training.trainer import Trainer
from efis_nb.util.device import default_device, env_preset, short_warnings
from efis_nb.util.version import __version__

short_warnings()                 # the package's warnings print as one line, without a source path

__all__ = [
    "EFISFlow", "FlowConfig", "LossWeights", "MorphField", "Trainer", "__version__", "advect",
    "compose_pairwise", "default_device", "edit", "env_preset", "load_checkpoint", "load_flow", "losses",
    "morph", "train_config", "trajectories",
]
