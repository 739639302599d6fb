"""YAML run configurations for headless experiments (``python -m efis_nb morph / edit CONFIG.yaml``).

A run config names the two shapes, the presets and any overrides, and how to reconstruct the result::

    name: sphere_to_roundedbox          # optional, defaults to the file's stem
    source: sphere                      # a built-in shape (efis_nb.surfaces.shapes.names()), a mesh file path
    target: rounded_box                 #   (relative to this file's folder), or prepared:NAME, a shape of
                                        #   data_scripts/prepare.py in data/prepared/NAME (or its folder)
    dim: 3                              # optional: checked against the shapes
    preset: laptop                      # training preset: ci, laptop or paper (efis_nb.morphing.task)
    train: {steps: 600, lr: 3.0e-3}     # any TrainConfig field
    flow: {n_layers: 6}                 # any EFISFlow option (FlowConfig field but dim)
    weights: {dirichlet: 1.0e+4}        # any LossWeights field (default: the paper's weights)
    sdf: {method: grid, res: 128}       # mesh files only: SDF fitting options (efis_nb.surfaces.spec.SDF_OPTIONS;
                                        #   method grid (ci, laptop) or siren (paper), repair: watertight...)
    landmarks:                          # optional corresponding points for Eq. (14), K pairs
      source: [[0.0, 0.0, 0.5], ...]    #   K points near S0
      target: [[0.1, 0.0, 0.6], ...]    #   their correspondences near S1
      held_out: 1                       #   the last pairs are not trained on: metrics.json reports
                                        #   their error (Table 3) besides the trained pairs' (default 0)
    landmarks:                          # or, for shapes whose meshes correspond vertex by vertex (the
      vertices: fps                     #   figure's poses, FAUST registrations): a share of the vertices
      fraction: 0.01                    #   as pairs (fps, first or random: sampling.select_landmarks),
      seed: 0                           #   every other vertex held out (Table 3's protocol)
    reconstruction:                     # what the CLI meshes after training
      times: [0, 0.25, 0.5, 0.75, 1]
      res: 64
      modes: [forw, backw, meanw]
      bound: 1.2
      topology_refine: 0                #   3D: narrow-band halvings of the grid for metrics.json's
                                        #   topology (2: res 64 -> 253; efis_nb.surfaces.topology.field_topology)

Edit configs (``python -m efis_nb edit CONFIG.yaml``, :class:`EditRunConfig`; examples in configs/edit/)
name one shape and the handle pairs of a thin-shell edit (Sec. 8, App. C, :mod:`efis_nb.edit.task`)::

    name: bar_twist                     # optional, defaults to the file's stem
    shape: bar                          # a built-in 3D shape, a mesh file path (relative to this file's
                                        #   folder; normalised into [-0.9, 0.9]^3, handles in those
                                        #   coordinates) or prepared:NAME, as source/target above
    handles: {shape: bar, kind: twist, angle: 90}
                                        # a handle set of efis_nb.surfaces.shapes.editing_handles: kind twist or
                                        #   bend, angle in degrees (default 90), shape bar or tube
                                        #   (default: the config's shape)
    handles: [[0.8, 0.0, 0.0], ...]     # or K explicit points x0 on S ...
    targets: [[0.8, 0.1, 0.0], ...]     #   ... and where each goes at t = 1, x1 (K points)
    handles: my_handles.npz             # or an NFGP-style file (relative to this file's folder) holding
                                        #   the (K, 3) arrays 'handles' and 'targets': .npz (numpy.savez,
                                        #   read without pickles) or .json ({"handles": [...], "targets":
                                        #   [...]}). A pickled .npy dict is refused: np.savez(path, **d)
    preset: laptop                      # edit preset: ci, laptop or paper (efis_nb.edit.task.EDIT_PRESETS)
    train: {steps: 400}                 # any TrainConfig field
    flow: {}                            # any EFISFlow option
    edit: {time_weight: authors}        # any EditConfig field (weights, App. C choices; default: the paper's)
    sdf: {res: 128}                     # mesh files only, as above
    reconstruction:                     # times, res, bound, topology_refine as above (no modes: an edit
      times: [0, 0.25, 0.5, 0.75, 1]    #   has one field, the edited shape g~_t(x) = g(phi((x, t), -t)))
      res: 64

Handles must be K x 3 finite points, as many targets as handles; handles off the surface
(|g(x0)| > 0.02) are warned about when training starts (:class:`efis_nb.edit.task.EditWarning`). An edit
config given to ``morph`` (or a morph config to ``edit``) is an error that says which command to use
(:func:`is_edit_config`: a config with ``shape`` and no ``source``/``target`` is an edit).

Validation is strict: unknown keys are errors naming the key and the valid ones, a missing mesh file
is an error naming the path, wrong types are errors. :meth:`RunConfig.resolved` gives the fully resolved
configuration (every training field, shapes as ``{name: ...}`` or ``{path: ..., sha256: ...}``), which is
itself a valid run config: the CLI writes it as ``RUN_DIR/config.yaml`` and compares it to decide whether
a run folder holds the same run. :meth:`EditRunConfig.resolved` does the same for an edit (every
TrainConfig and EditConfig field, the handles as explicit points, so that a changed handle file or
handle set is a different run).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from efis_nb.morphing import correspondence
from efis_nb.surfaces.boxes import RECON_BOUND
from efis_nb.surfaces.spec import SDF_OPTIONS, file_sha256
from efis_nb.training.checkpoint import _plain
from efis_nb.training.settings import TRAIN_PRESETS, TrainConfig, train_config
from efis_nb.util.atomic import atomic_write

__all__ = ["RunConfig", "ReconstructionConfig", "load_run_config", "save_run_config", "RUN_KEYS", "MODES",
           "EditRunConfig", "load_edit_config", "is_edit_config", "EDIT_KEYS"]

#: Top-level keys of a run config.
RUN_KEYS = ("name", "source", "target", "dim", "preset", "train", "flow", "weights", "sdf", "landmarks",
            "reconstruction")
#: Reconstruction modes (Sec. 5.2): f0 (forw), f1 (backw), their blend (meanw).
MODES = ("forw", "backw", "meanw")
#: Top-level keys of an edit config (``python -m efis_nb edit``), of its handle set, of its reconstruction.
EDIT_KEYS = ("name", "shape", "preset", "handles", "targets", "train", "flow", "edit", "sdf", "reconstruction")
HANDLE_SET_KEYS = ("shape", "kind", "angle")
EDIT_RECONSTRUCTION_KEYS = ("times", "res", "bound", "topology_refine")


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-3`` as a float (YAML 1.1 wants ``1.0e-3``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                    |\.[0-9_]+(?:[eE][-+][0-9]+)?
                    |[-+]?\.(?:inf|Inf|INF)
                    |\.(?:nan|NaN|NAN))$""", re.VERBOSE),
    list("-+0123456789."))


#: At most this many ``reconstruction.times`` (frames meshed per mode) unless ``EFIS_ALLOW_LARGE=1``.
MAX_TIMES = 1000


@dataclass
class ReconstructionConfig:
    """What to mesh after training: ``modes`` x ``times`` on a ``res``^d grid over [-bound, bound]^d.

    ``topology_refine`` (3D): the topology in metrics.json is that of the zero set meshed at res
    (res - 1) 2^topology_refine + 1 in a narrow band (:func:`efis_nb.surfaces.topology.field_topology`), so that
    parts thinner than a cell of ``res`` are not reported as topology changes; 0: at ``res``.
    At most :data:`MAX_TIMES` times (unless ``EFIS_ALLOW_LARGE=1``); ``res`` is bounded by the memory
    available (:func:`efis_nb.runs.folder.check_grid`, ``--allow-large-grid``).
    """

    times: list = field(default_factory=lambda: [0.0, 0.25, 0.5, 0.75, 1.0])
    res: int = 64
    modes: list = field(default_factory=lambda: list(MODES))
    bound: float = RECON_BOUND
    topology_refine: int = 0

    def __post_init__(self):
        if not isinstance(self.times, (list, tuple)) or not self.times:
            raise TypeError(f"reconstruction.times must be a non-empty list of numbers in [0, 1], "
                            f"got {self.times!r}")
        from efis_nb.util.device import allow_large
        if len(self.times) > MAX_TIMES and not allow_large():
            raise ValueError(f"reconstruction.times: expected at most {MAX_TIMES} times (frames to mesh), given "
                             f"{len(self.times)}; set EFIS_ALLOW_LARGE=1 to lift this bound")
        times = []
        for t in self.times:
            if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0.0 <= t <= 1.0:
                raise ValueError(f"reconstruction.times must hold numbers in [0, 1], got {t!r}")
            times.append(float(t))
        self.times = times
        if isinstance(self.res, bool) or not isinstance(self.res, int) or self.res < 8:
            raise TypeError(f"reconstruction.res must be an int >= 8, got {self.res!r}")
        if isinstance(self.modes, str):
            self.modes = [self.modes]
        if not isinstance(self.modes, (list, tuple)) or not self.modes:
            raise TypeError(f"reconstruction.modes must be a non-empty list of {list(MODES)}, got {self.modes!r}")
        bad = [m for m in self.modes if m not in MODES]
        if bad:
            raise ValueError(f"unknown reconstruction mode(s) {bad}; valid modes: {list(MODES)}")
        self.modes = list(self.modes)
        if (isinstance(self.bound, bool) or not isinstance(self.bound, (int, float)) or not self.bound > 0
                or not math.isfinite(self.bound)):
            raise TypeError(f"reconstruction.bound must be a positive finite number, got {self.bound!r}")
        self.bound = float(self.bound)
        if (isinstance(self.topology_refine, bool) or not isinstance(self.topology_refine, int)
                or not 0 <= self.topology_refine <= 3):
            raise TypeError(f"reconstruction.topology_refine must be an int in 0..3, got {self.topology_refine!r}")


@dataclass
class RunConfig:
    """A validated run configuration (see the module docstring for the YAML keys).

    Attributes
    ----------
    name : str
    source, target : dict      ``{"name": builtin}`` or ``{"path": absolute path, "sha256": hex}``.
    dim : int                  2 or 3, from the shapes.
    preset : str               training preset.
    train : TrainConfig        the resolved training configuration (preset + overrides).
    train_overrides : dict     the overrides as given.
    flow : dict                EFISFlow overrides.
    weights : dict             LossWeights overrides.
    sdf : dict                 SIREN fitting options for mesh-file shapes.
    reconstruction : ReconstructionConfig
    landmarks : dict | None    ``{"source": K x d list, "target": K x d list, "held_out": int}``, or
                               ``{"vertices": method, "fraction": float, "seed": int}`` (vertex pairs).
    path : Path | None         the YAML file it was read from.
    """

    name: str
    source: dict
    target: dict
    dim: int
    preset: str
    train: TrainConfig
    train_overrides: dict
    flow: dict
    weights: dict
    sdf: dict
    reconstruction: ReconstructionConfig
    landmarks: dict | None = None
    path: Path | None = None

    @classmethod
    def from_dict(cls, data: dict, *, base_dir=None, name: str | None = None,
                  where: str = "run config") -> RunConfig:
        """Validate a plain dict (as read from YAML); relative mesh paths are taken from ``base_dir``."""
        if is_edit_config(data):
            raise ValueError(f"{where}: this is an edit config (it has 'shape' and no 'source'/'target'): run it "
                             "with `python -m efis_nb edit`")
        check_keys(data, RUN_KEYS, ("source", "target"), where, hint=" (a built-in shape name or a mesh path)")
        base = Path(base_dir) if base_dir is not None else Path.cwd()
        source = _shape_spec(data["source"], base, f"{where}: source")
        target = _shape_spec(data["target"], base, f"{where}: target")
        dims = {k: _spec_dim(s) for k, s in (("source", source), ("target", target))}
        if dims["source"] != dims["target"]:
            raise ValueError(f"{where}: source and target must have the same dimension, got "
                             f"{dims['source']}D and {dims['target']}D")
        dim = data.get("dim", dims["source"])
        if isinstance(dim, bool) or not isinstance(dim, int) or dim not in (2, 3):
            raise TypeError(f"{where}: dim must be 2 or 3, got {dim!r}")
        if dim != dims["source"]:
            raise ValueError(f"{where}: dim is {dim} but the shapes are {dims['source']}D")
        real = any("path" in s or "prepared" in s for s in (source, target))     # REAL_SHAPE_TRAINING applies
        preset, train, train_over, flow = _preset_train_flow(
            data, where, TRAIN_PRESETS, functools.partial(train_config, real_shapes=real), dim)
        weights = _mapping(data.get("weights"), f"{where}: weights")
        from efis_nb.losses.terms import LossWeights
        valid_w = [f.name for f in dataclasses.fields(LossWeights)]
        bad_w = [k for k in weights if k not in valid_w]
        if bad_w:
            raise ValueError(f"{where}: weights: unknown key(s) {bad_w}; valid keys: {valid_w}")
        for k, v in weights.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TypeError(f"{where}: weights.{k} must be a number, got {v!r}")
        sdf = _sdf_options(data.get("sdf"), where)
        reconstruction = _reconstruction(data.get("reconstruction"), where,
                                         [f.name for f in dataclasses.fields(ReconstructionConfig)])
        landmarks = _landmarks(data.get("landmarks"), dim, f"{where}: landmarks")
        run_name = data.get("name", name or "run")
        if not isinstance(run_name, str) or not run_name:
            raise TypeError(f"{where}: name must be a non-empty string, got {run_name!r}")
        return cls(name=run_name, source=source, target=target, dim=dim, preset=preset, train=train,
                   train_overrides=train_over, flow=flow, weights=dict(weights), sdf=sdf,
                   reconstruction=reconstruction, landmarks=landmarks)

    def with_preset(self, preset: str) -> RunConfig:
        """The same run with another training preset (the file's overrides still apply)."""
        data = self.to_input_dict()
        data["preset"] = preset
        out = RunConfig.from_dict(data, where=str(self.path or "run config"))
        out.path = self.path
        return out

    def to_input_dict(self) -> dict:
        """The config as given (overrides only), with shapes resolved."""
        out = {"name": self.name, "source": dict(self.source), "target": dict(self.target), "dim": self.dim,
               "preset": self.preset, "train": dict(self.train_overrides), "flow": dict(self.flow),
               "weights": dict(self.weights), "sdf": dict(self.sdf),
               "reconstruction": dataclasses.asdict(self.reconstruction)}
        if self.landmarks is not None and "vertices" in self.landmarks:
            out["landmarks"] = dict(self.landmarks)
        elif self.landmarks is not None:
            out["landmarks"] = {k: (list(map(list, v)) if k != "held_out" else v) for k, v in self.landmarks.items()}
        return out

    def resolved(self) -> dict:
        """Fully resolved plain dict: every TrainConfig field, shapes with path + sha256. Valid input."""
        out = self.to_input_dict()
        out["train"] = self.train.to_dict()
        if any("path" in s for s in (self.source, self.target)):   # the fitting method the preset picks
            from efis_nb.surfaces.fitting import method_for_preset
            out["sdf"] = {"method": method_for_preset(self.preset), **out["sdf"]}
        return _plain(out)

    def landmark_pairs(self, which: str = "train"):
        """``(x0_lm, x1_lm)`` as (K, d) float arrays: the trained pairs (``"train"``), the held-out ones
        (``"held_out"``), or None when the config has none of that kind."""
        if which not in ("train", "held_out"):
            raise ValueError(f"which must be 'train' or 'held_out', got {which!r}")
        if self.landmarks is None:
            return None
        if "vertices" in self.landmarks:
            return self._vertex_pairs(which)
        a, b = np.asarray(self.landmarks["source"], float), np.asarray(self.landmarks["target"], float)
        k = len(a) - self.landmarks["held_out"]
        sl = slice(0, k) if which == "train" else slice(k, None)
        return (a[sl], b[sl]) if len(a[sl]) else None

    def _vertex_pairs(self, which: str):
        """Vertex-index landmarks: the ``fraction`` of S0's vertices chosen by the method are trained on,
        the others held out; pairs are the same vertex of both (normalised) meshes."""
        from efis_nb.surfaces.spec import load_shape
        source, target = self.shape_args()
        s0 = load_shape(source, sdf=self.sdf, preset=self.preset)
        s1 = load_shape(target, sdf=self.sdf, preset=self.preset)
        lm = self.landmarks
        try:
            tr, held = correspondence.split_vertices(s0, lm["fraction"], method=lm["vertices"], seed=lm["seed"])
            idx = tr if which == "train" else held
            return correspondence.vertex_pairs(s0, s1, idx) if len(idx) else None
        except (TypeError, ValueError) as e:
            raise ValueError(f"landmarks: vertices: {e} (vertex landmarks need two meshes whose vertices "
                             f"correspond one to one, e.g. two poses of the figure)") from e

    def shape_args(self) -> tuple[str, str]:
        """``(source, target)`` as accepted by :func:`efis_nb.morphing.task.morph` (names or mesh paths)."""
        return _spec_arg(self.source), _spec_arg(self.target)


def check_keys(data, valid, required, where: str, hint: str = "") -> None:
    """Refuse a config mapping that is not a dict, has a key outside ``valid`` or lacks one of ``required``."""
    if not isinstance(data, dict):
        raise TypeError(f"{where}: expected a mapping of {list(valid)}, got {type(data).__name__}")
    unknown = [k for k in data if k not in valid]
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; valid keys: {list(valid)}")
    for key in required:
        if key not in data:
            raise ValueError(f"{where}: missing required key {key!r}{hint}")


def _landmarks(value, dim: int, where: str) -> dict | None:
    """Validate ``{source: K x d, target: K x d, held_out: h}`` (0 <= h < K) into plain lists."""
    if value is None:
        return None
    value = _mapping(value, where)
    if "vertices" in value:
        from efis_nb.surfaces.sampling import LANDMARK_METHODS
        unknown = [k for k in value if k not in ("vertices", "fraction", "seed")]
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown} for vertex landmarks; valid keys: "
                             "['vertices', 'fraction', 'seed']")
        if value["vertices"] not in LANDMARK_METHODS:
            raise ValueError(f"{where}: vertices must be one of {list(LANDMARK_METHODS)} (how the landmark "
                             f"vertices are chosen), got {value['vertices']!r}")
        frac = value.get("fraction", 0.01)
        if isinstance(frac, bool) or not isinstance(frac, (int, float)) or not 0 < frac < 1:
            raise ValueError(f"{where}: fraction must be a number in (0, 1) (share of the vertices trained on), "
                             f"got {frac!r}")
        seed = value.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise TypeError(f"{where}: seed must be an int, got {seed!r}")
        return {"vertices": value["vertices"], "fraction": float(frac), "seed": seed}
    unknown = [k for k in value if k not in ("source", "target", "held_out")]
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; valid keys: ['source', 'target', 'held_out']")
    pts = {}
    for key in ("source", "target"):
        if key not in value:
            raise ValueError(f"{where}: missing {key!r} (a list of {dim}D points)")
        pts[key] = _point_list(value[key], dim, f"{where}: {key}")
    if len(pts["source"]) != len(pts["target"]):
        raise ValueError(f"{where}: source and target must list the same number of points (pairs), got "
                         f"{len(pts['source'])} and {len(pts['target'])}")
    held = value.get("held_out", 0)
    if isinstance(held, bool) or not isinstance(held, int) or not 0 <= held < len(pts["source"]):
        raise ValueError(f"{where}: held_out must be an int in [0, {len(pts['source']) - 1}] (at least one "
                         f"pair is trained on), got {held!r}")
    return {"source": pts["source"], "target": pts["target"], "held_out": held}


def _point_list(rows, dim: int, where: str) -> list:
    """A non-empty list of ``dim``-D points with finite coordinates, as plain floats (else ValueError)."""
    ok = (isinstance(rows, list) and rows and all(
        isinstance(r, list) and len(r) == dim
        and all(not isinstance(c, bool) and isinstance(c, (int, float)) and math.isfinite(c) for c in r)
        for r in rows))
    if not ok:
        shown = repr(rows) if len(repr(rows)) <= 300 else repr(rows)[:300] + "..."
        raise ValueError(f"{where} must be a non-empty list of {dim}D points with finite "
                         f"coordinates, e.g. [[{', '.join(['0.0'] * dim)}]], got {shown}")
    return [[float(c) for c in r] for r in rows]


def _sdf_options(value, where: str) -> dict:
    """The ``sdf:`` section (SDF fitting of mesh files, :data:`efis_nb.surfaces.spec.SDF_OPTIONS`), validated."""
    sdf = _mapping(value, f"{where}: sdf")
    bad_s = [k for k in sdf if k not in SDF_OPTIONS]
    if bad_s:
        raise ValueError(f"{where}: sdf: unknown key(s) {bad_s}; valid keys: {list(SDF_OPTIONS)}")
    for k, v in sdf.items():
        if k == "sign_supervision":
            if not isinstance(v, bool):
                raise TypeError(f"{where}: sdf.sign_supervision must be true or false, got {v!r}")
        elif k in ("method", "repair"):
            from efis_nb.surfaces.fitting import SDF_METHODS
            from efis_nb.surfaces.mesh_io import REPAIRS
            valid = SDF_METHODS if k == "method" else (None, *REPAIRS)
            if v not in valid:
                raise ValueError(f"{where}: sdf.{k} must be one of {list(valid)}, got {v!r}")
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TypeError(f"{where}: sdf.{k} must be a number, got {v!r}")
    return sdf


def _reconstruction(value, where: str, valid: list) -> ReconstructionConfig:
    """The ``reconstruction:`` section with the keys ``valid`` (a subset of ReconstructionConfig's fields)."""
    recon = _mapping(value, f"{where}: reconstruction")
    bad_r = [k for k in recon if k not in valid]
    if bad_r:
        raise ValueError(f"{where}: reconstruction: unknown key(s) {bad_r}; valid keys: {valid}")
    try:
        return ReconstructionConfig(**recon)
    except (TypeError, ValueError) as e:
        raise type(e)(f"{where}: {e}") from e


def _preset_train_flow(data: dict, where: str, presets, make_train, dim: int) -> tuple:
    """``(preset, TrainConfig, train overrides, flow overrides)`` of a run or edit config, each checked:
    the preset is one of ``presets`` (default ``"laptop"``), ``make_train(preset, **train)`` builds the
    training settings and the flow overrides must build an EFISFlow config of dimension ``dim``."""
    from efis_nb.flow.efis_flow import make_config

    preset = data.get("preset", "laptop")
    if preset not in presets:
        raise ValueError(f"{where}: preset must be one of {sorted(presets)}, got {preset!r}")
    train_over = _mapping(data.get("train"), f"{where}: train")
    try:
        train = make_train(preset, **train_over)
    except (TypeError, ValueError) as e:
        raise type(e)(f"{where}: train: {e}") from e
    flow = _mapping(data.get("flow"), f"{where}: flow")
    try:
        make_config(dim, train.flow_preset, **flow)
    except (TypeError, ValueError) as e:
        raise type(e)(f"{where}: flow: {e}") from e
    return preset, train, train_over, flow


def _spec_arg(spec: dict) -> str:
    return spec["name"] if "name" in spec else spec["prepared"] if "prepared" in spec else spec["path"]


def _mapping(value, where: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise TypeError(f"{where}: expected a mapping, got {type(value).__name__} ({value!r})")
    bad = [k for k in value if not isinstance(k, str)]
    if bad:
        raise TypeError(f"{where}: keys must be strings, got {bad}")
    return dict(value)


def _shape_spec(value, base: Path, where: str) -> dict:
    """``{"name": builtin}``, ``{"path": abs, "sha256": hex}`` or ``{"prepared": folder, "sha256": hex of
    its mesh.ply}`` from a YAML value."""
    from efis_nb.surfaces import shapes
    from efis_nb.surfaces.spec import PREPARED_PREFIX, _prepared_folder
    if isinstance(value, dict):
        unknown = [k for k in value if k not in ("name", "path", "prepared", "sha256")]
        if unknown or sum(k in value for k in ("name", "path", "prepared")) != 1:
            raise ValueError(f"{where}: expected a shape name, a mesh path, prepared:NAME, {{name: ...}}, "
                             f"{{path: ..., sha256: ...}} or {{prepared: folder, sha256: ...}}, got {value!r}")
        if "name" in value:
            value = value["name"]
        else:
            key = "path" if "path" in value else "prepared"
            arg = value["path"] if key == "path" else PREPARED_PREFIX + str(value["prepared"])
            spec = _shape_spec(arg, base, where)
            if "sha256" in value and spec.get("sha256") != value["sha256"]:
                raise ValueError(f"{where}: mesh file {spec.get('path', spec.get('prepared'))} has changed: "
                                 f"sha256 {spec['sha256']}, expected {value['sha256']}")
            return spec
    if not isinstance(value, (str, os.PathLike)):
        raise TypeError(f"{where}: expected a built-in shape name or a mesh file path, got {value!r}")
    value = str(value)
    if value in shapes.names():
        return {"name": value}
    if value.startswith(PREPARED_PREFIX):
        name = value[len(PREPARED_PREFIX):]
        given = Path(name).expanduser()
        if ("/" in name or os.sep in name) and not given.is_absolute():
            value = PREPARED_PREFIX + str(base / given)
        try:
            folder = _prepared_folder(value)
        except FileNotFoundError as e:
            raise FileNotFoundError(f"{where}: {e}") from e
        return {"prepared": str(folder), "sha256": file_sha256(folder / "mesh.ply")}
    path = Path(value).expanduser()
    path = path if path.is_absolute() else base / path
    if path.is_dir() and (path / "mesh.ply").is_file():
        return {"prepared": str(path.resolve()), "sha256": file_sha256(path / "mesh.ply")}
    if path.suffix or "/" in value or os.sep in value:
        if not path.is_file():
            from efis_nb.surfaces.spec import not_a_mesh_file
            raise not_a_mesh_file(path, where)
        return {"path": str(path.resolve()), "sha256": file_sha256(path)}
    raise ValueError(f"{where}: unknown built-in shape {value!r}; built-in shapes: {shapes.names()} "
                     "(or give a mesh file path, or prepared:NAME)")


def _spec_dim(spec: dict) -> int:
    from efis_nb.surfaces import shapes
    if "name" in spec:
        return shapes.get(spec["name"]).dim
    return 3  # mesh files are triangle meshes


# ---------------------------------------------------------------------------------------------------- edits
def is_edit_config(data) -> bool:
    """Whether a config mapping is an edit config (``shape:``, no ``source``/``target``)."""
    return isinstance(data, dict) and "shape" in data and "source" not in data and "target" not in data


def _handle_pairs(data: dict, shape: dict, base: Path, where: str) -> tuple[list, list]:
    """The (K, 3) handles x0 and targets x1 of an edit config (module docstring), as plain lists."""
    h, w = data["handles"], f"{where}: handles"
    if isinstance(h, dict):
        if "targets" in data:
            raise ValueError(f"{where}: targets: a handle set ({{shape, kind, angle}}) makes its own targets; "
                             "remove 'targets', or give the handles as a list of points")
        check_keys(h, HANDLE_SET_KEYS, ("kind",), w, hint=" ('twist' or 'bend')")
        name = h.get("shape", shape.get("name"))
        angle = h.get("angle", 90.0)
        if isinstance(angle, bool) or not isinstance(angle, (int, float)):
            raise TypeError(f"{w}.angle must be a number of degrees, got {angle!r}")
        if name is None:
            raise ValueError(f"{w}: shape is needed when the edited shape is not a built-in one: the handle "
                             "sets exist for 'bar' and 'tube' (efis_nb.surfaces.shapes.editing_handles)")
        from efis_nb.surfaces import shapes
        try:
            pairs = shapes.editing_handles(name, h["kind"], angle)
        except ValueError as e:
            raise ValueError(f"{w}: {e}") from e
        a, b = pairs["handles"].tolist(), pairs["targets"].tolist()
    elif isinstance(h, str):
        if "targets" in data:
            raise ValueError(f"{where}: targets: a handle file holds its own targets; remove 'targets'")
        a, b = _handle_file(base / Path(h).expanduser(), w)
    elif isinstance(h, list):
        if "targets" not in data:
            raise ValueError(f"{where}: missing 'targets' (one target point per handle) next to the list "
                             "of handles")
        a, b = h, data["targets"]
    else:
        raise TypeError(f"{w}: expected a handle set {{shape: bar, kind: twist, angle: 90}}, a list of 3D "
                        f"points (with targets) or the path of a .npz/.json file, got {h!r}")
    a, b = _point_list(a, 3, w), _point_list(b, 3, f"{where}: targets")
    if len(a) != len(b):
        raise ValueError(f"{where}: handles and targets must list the same number of points (pairs), got "
                         f"{len(a)} and {len(b)}")
    from efis_nb.edit.task import check_handle_box
    try:
        check_handle_box(a, b)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    return a, b


def _handle_file(path: Path, where: str) -> tuple:
    """``handles`` and ``targets`` (K x 3) of an NFGP-style handle file: .npz (no pickles) or .json."""
    import json
    import zipfile
    if not path.is_file():
        raise FileNotFoundError(f"{where}: handle file not found: {path}")
    expected = ("a .npz (numpy.savez) or .json file with the arrays 'handles' and 'targets' (K x 3 each, "
                "NFGP format)")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        elif path.suffix == ".json":
            data = json.loads(path.read_text())
        else:
            raise ValueError(f"unsupported suffix {path.suffix!r}")
        if not isinstance(data, dict) or not {"handles", "targets"} <= set(data):
            raise ValueError(f"it holds {sorted(data) if isinstance(data, dict) else type(data).__name__}")
        return [np.asarray(data[k], dtype=float).tolist() for k in ("handles", "targets")]
    except (OSError, ValueError, TypeError, zipfile.BadZipFile) as e:
        raise ValueError(f"{where}: {path} is not {expected} ({' '.join(str(e).split())[:200]})") from e


@dataclass
class EditRunConfig:
    """A validated edit config (``python -m efis_nb edit``; the YAML keys are in the module docstring).

    Attributes
    ----------
    name : str
    shape : dict               ``{"name": builtin}``, ``{"path": ..., "sha256": ...}`` or ``{"prepared": ...}``.
    preset : str               edit preset (:data:`efis_nb.edit.task.EDIT_PRESETS`).
    train : TrainConfig        the preset + ``train`` overrides;  train_overrides : dict, as given.
    flow : dict                EFISFlow overrides.
    edit : EditConfig          the editing loss (:class:`efis_nb.edit.task.EditConfig`);  edit_overrides : dict.
    sdf : dict                 SDF fitting options of a mesh-file shape.
    handles, targets : list    (K, 3) points x0 on S and where they go, x1.
    reconstruction : ReconstructionConfig  times, res, bound, topology_refine (its ``modes`` do not apply:
                               an edit has one field, the edited shape g~_t).
    """

    name: str
    shape: dict
    preset: str
    train: TrainConfig
    train_overrides: dict
    flow: dict
    edit: Any
    edit_overrides: dict
    sdf: dict
    handles: list
    targets: list
    reconstruction: ReconstructionConfig
    path: Path | None = None
    dim: int = 3

    @classmethod
    def from_dict(cls, data: dict, *, base_dir=None, name: str | None = None,
                  where: str = "edit config") -> EditRunConfig:
        """Validate a plain dict (as read from YAML); relative paths are taken from ``base_dir``."""
        from efis_nb.edit.task import EDIT_PRESETS, EditConfig, edit_config
        if isinstance(data, dict) and ("source" in data or "target" in data) and "shape" not in data:
            raise ValueError(f"{where}: this is a morph config (it has 'source'/'target'): run it with "
                             "`python -m efis_nb morph`, or give the edited shape as 'shape'")
        check_keys(data, EDIT_KEYS, ("shape", "handles"), where,
                   hint=" (see efis_nb.runs.config: a shape name or mesh path, and the handle pairs)")
        base = Path(base_dir) if base_dir is not None else Path.cwd()
        shape = _shape_spec(data["shape"], base, f"{where}: shape")
        if _spec_dim(shape) != 3:
            raise ValueError(f"{where}: shape: edit runs are 3D (the bar, the tube, mesh files), "
                             f"{shape['name']!r} is {_spec_dim(shape)}D; edit 2D shapes in Python with "
                             "efis_nb.edit.task.edit")
        handles, targets = _handle_pairs(data, shape, base, where)
        preset, train, train_over, flow = _preset_train_flow(data, where, EDIT_PRESETS, edit_config, 3)
        edit_over = _mapping(data.get("edit"), f"{where}: edit")
        try:
            edit = EditConfig().replace(**edit_over)
        except (TypeError, ValueError) as e:
            raise type(e)(f"{where}: edit: {e}") from e
        sdf = _sdf_options(data.get("sdf"), where)
        reconstruction = _reconstruction(data.get("reconstruction"), where, list(EDIT_RECONSTRUCTION_KEYS))
        run_name = data.get("name", name or "edit")
        if not isinstance(run_name, str) or not run_name:
            raise TypeError(f"{where}: name must be a non-empty string, got {run_name!r}")
        return cls(name=run_name, shape=shape, preset=preset, train=train, train_overrides=train_over, flow=flow,
                   edit=edit, edit_overrides=edit_over, sdf=sdf, handles=handles, targets=targets,
                   reconstruction=reconstruction)

    def with_preset(self, preset: str) -> EditRunConfig:
        """The same edit with another preset (the file's overrides still apply)."""
        data = self.to_input_dict()
        data["preset"] = preset
        out = EditRunConfig.from_dict(data, where=str(self.path or "edit config"))
        out.path = self.path
        return out

    def to_input_dict(self) -> dict:
        """The config as given (overrides only), with the shape and the handle pairs resolved."""
        rec = dataclasses.asdict(self.reconstruction)
        return {"name": self.name, "shape": dict(self.shape), "preset": self.preset,
                "handles": [list(p) for p in self.handles], "targets": [list(p) for p in self.targets],
                "train": dict(self.train_overrides), "flow": dict(self.flow), "edit": dict(self.edit_overrides),
                "sdf": dict(self.sdf), "reconstruction": {k: rec[k] for k in EDIT_RECONSTRUCTION_KEYS}}

    def resolved(self) -> dict:
        """Fully resolved plain dict: every TrainConfig and EditConfig field, the shape with its sha256,
        the handles as points. Valid input, compared by the CLI to tell the same run from another."""
        out = self.to_input_dict()
        out["train"] = self.train.to_dict()
        out["edit"] = self.edit.to_dict()
        if "name" not in self.shape:   # the fitting method the preset picks
            from efis_nb.surfaces.fitting import method_for_preset
            out["sdf"] = {"method": method_for_preset(self.preset), **out["sdf"]}
        return _plain(out)

    def shape_arg(self) -> str:
        """The shape as accepted by :func:`efis_nb.edit.task.edit` (a name, a mesh path or a prepared folder)."""
        return _spec_arg(self.shape)


def load_edit_config(path) -> EditRunConfig:
    """Read and validate a YAML edit config; paths (mesh, handle file) are relative to the file's folder."""
    data, path = _read_config_file(path, "edit config")
    ec = EditRunConfig.from_dict(data if data is not None else {}, base_dir=path.parent, name=path.stem,
                                 where=str(path))
    ec.path = path
    return ec


def _read_config_file(path, what: str):
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return yaml.load(_read_text(path), Loader=_Loader), path
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML: {e}") from e


def load_run_config(path) -> RunConfig:
    """Read and validate a YAML run config; mesh paths are relative to the file's folder."""
    data, path = _read_config_file(path, "run config")
    rc = RunConfig.from_dict(data if data is not None else {}, base_dir=path.parent, name=path.stem,
                             where=str(path))
    rc.path = path
    return rc


def save_run_config(data: dict | RunConfig, path) -> Path:
    """Write a (resolved) run config as YAML, atomically."""
    if isinstance(data, RunConfig):
        data = data.resolved()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda f: f.write(yaml.safe_dump(_plain(data), sort_keys=False)), binary=False)


def _read_text(path: Path) -> str:
    """The UTF-8 text of a config file; ValueError naming the file for a binary one."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: expected a YAML text file (UTF-8), given bytes that are not text "
                         f"({e.reason} at byte {e.start})") from None


def read_yaml(path) -> Any:
    """YAML with the float fix of this module (``1e-3`` is a float); a binary file is a ValueError naming it."""
    return yaml.load(_read_text(Path(path)), Loader=_Loader)
