"""Trained runs in run folders: a morph (:func:`run_morph`) or an edit (:func:`run_edit`, Sec. 8), and meshing.

The CLI and the notebooks share this module. Both kinds of run are trained into a run folder by the same
code (:func:`_train_in_folder`) with the folder's guarantees (:mod:`efis_nb.runs.folder`: manifest, lock,
resume, ``--force``); they differ in their Trainer, their meshes and their metrics (:func:`_reconstruct` /
:func:`_metrics` and :func:`_reconstruct_edit` / :func:`_edit_metrics`), and :func:`reconstruct_run`
tells them apart by their config.yaml. A morph writes the forward, backward and blended fields at the
reconstruction times (``meshes/<mode>_t<t>.ply``), an edit the edited shape S~_t
(``meshes/edit_t<t>.ply``); both write ``metrics.json`` and ``filmstrip.png`` (:mod:`efis_nb.runs.outputs`).
"""
from __future__ import annotations

import signal
import sys
import warnings
from pathlib import Path

import numpy as np

from efis_nb.losses import thin_shell
from efis_nb.morphing import metrics
from efis_nb.morphing.verdict import distances_to, mesh_frames, mesh_topology, seed_points
from efis_nb.runs.folder import (
    MANIFEST,
    RunError,
    RunFolder,
    RunFolderError,
    RunInterrupted,
    check_grid,
    safe_name,
)
from efis_nb.runs.outputs import (
    _check_mesh_shape,
    _run_shape,
    _save_figure,
    _write_filmstrip,
    _write_frame,
    _write_json,
)
from efis_nb.viz import stills3d

__all__ = ['read_verdict', 'reconstruct_run', 'run_edit', 'run_morph']



# ---------------------------------------------------------------------------------------------------- morph
def run_morph(config, out=None, *, preset: str | None = None, force: bool = False,
              allow_large_grid: bool = False) -> Path:
    """Train (or resume) the run of ``config`` (a YAML path or a RunConfig) into ``out``.

    ``out`` defaults to ``out/<name>`` (``name`` must be one safe file name, :func:`safe_name`). Returns
    the run folder. Raises :class:`RunFolderError` when ``out`` holds a different run (unless ``force``),
    :class:`RunLocked` when another process works there, :class:`RunError` when training diverged (the
    checkpoint, marked diverged, keeps the best weights) or a grid is too large, and
    :class:`RunInterrupted` after saving the checkpoint on Ctrl-C or SIGTERM. A run that fails before
    training leaves nothing behind (no half-made folder).
    """
    from efis_nb.morphing.task import build_morph_trainer
    from efis_nb.runs.config import RunConfig, load_run_config

    rc = config if isinstance(config, RunConfig) else load_run_config(config)
    if preset is not None:
        rc = rc.with_preset(preset)
    name = safe_name(rc.name, f"{rc.path or 'run config'}: name (the run folder's name under out/)")
    run_dir = Path(out) if out is not None else Path("out") / name
    resolved = rc.resolved()
    check_grid(rc.reconstruction.res, rc.dim, allow_large_grid)
    _check_devices(rc.train.device)
    from efis_nb.surfaces.spec import check_shapes
    # before any folder or fit, and only here (training is told not to check again): unreadable, NaN,
    # open or pinched meshes (after the config's opt-in repair), and a pair no flow can morph
    check_shapes(*rc.shape_args(), sdf=rc.sdf)

    def build(run: RunFolder):
        source, target = rc.shape_args()
        trainer, _, _, _ = build_morph_trainer(
            source, target, rc.preset, flow=rc.flow, weights=rc.weights, config=rc.train,
            landmarks=rc.landmark_pairs("train"), checkpoint=run.path / "checkpoint.pt", sdf=rc.sdf,
            sdf_cache=(run.path / "sdf_source.pt", run.path / "sdf_target.pt"), topology=None)
        return trainer

    return _train_in_folder(run_dir, resolved, force=force, build=build,
                            claims=("checkpoint.pt", "sdf_source.pt", "sdf_target.pt"),
                            allow_large_grid=allow_large_grid)




def _check_devices(device: str | None) -> None:
    """The run's device (``train.device``, else ``$EFIS_DEVICE``, else the default) is one this torch can
    use, and ``$EFIS_PRESET`` is a preset: checked before any folder is made (ValueError)."""
    from efis_nb.util.device import check_device, check_environment
    check_environment()
    if device:
        check_device(device, "train.device")


# ---------------------------------------------------------------------------------------------------- reconstruct
def reconstruct_run(run_dir, *, modes=None, times=None, res: int | None = None, bound: float | None = None,
                    write_metrics: bool = False, allow_large_grid: bool = False, _run=None) -> list[Path]:
    """Mesh a trained run folder: ``meshes/<mode>_t<t:.2f>.ply`` for every mode and time (an edit run:
    ``meshes/edit_t<t:.2f>.ply``, the edited shape; ``modes`` does not apply).

    Defaults come from the run's ``config.yaml`` reconstruction section. With ``write_metrics`` also
    writes ``metrics.json``. Takes the run folder's lock; refuses a grid larger than the memory
    available (unless ``allow_large_grid``). Returns the paths written.
    """
    from efis_nb.runs.config import EditRunConfig, ReconstructionConfig, RunConfig, is_edit_config, read_yaml

    run_dir = Path(run_dir)
    cfg_file, ckpt_path = run_dir / "config.yaml", run_dir / "checkpoint.pt"
    for p in (cfg_file, ckpt_path):
        if not p.is_file():
            raise FileNotFoundError(f"{run_dir} is not a trained run folder: {p.name} is missing")
    if not (run_dir / MANIFEST).is_file():
        raise RunFolderError(f"{run_dir} is not an efis_nb run folder: {MANIFEST} is missing")
    try:
        data = read_yaml(cfg_file)
    except Exception as e:
        raise RunFolderError(f"{cfg_file} is not a valid run config ({type(e).__name__}: "
                             f"{str(e).splitlines()[0][:200]})") from e
    edit = is_edit_config(data)
    if edit and modes is not None:
        raise ValueError(f"{run_dir} is an edit run: it has one field, the edited shape "
                         "(meshes/edit_t<t>.ply); --modes does not apply")
    rc = (EditRunConfig if edit else RunConfig).from_dict(data, base_dir=run_dir, where=str(cfg_file))
    rec = rc.reconstruction
    rec = ReconstructionConfig(times=list(times) if times is not None else rec.times,
                               res=res if res is not None else rec.res,
                               modes=list(modes) if modes is not None else rec.modes,
                               bound=bound if bound is not None else rec.bound,
                               topology_refine=rec.topology_refine)
    check_grid(rec.res, rc.dim, allow_large_grid, where="res")
    mesh = _reconstruct_edit if edit else _reconstruct
    if _run is not None:
        return mesh(_run, rc, rec, write_metrics)
    with RunFolder(run_dir, create=False) as run:
        return mesh(run, rc, rec, write_metrics)


def _reconstruct(run: RunFolder, rc, rec, write_metrics: bool) -> list[Path]:
    import torch

    from efis_nb.morphing import fields
    from efis_nb.morphing.alignment import apply_alignment
    from efis_nb.morphing.task import apply_volume_scale
    from efis_nb.runs.config import MODES
    from efis_nb.training.checkpoint import load_checkpoint, load_flow
    from efis_nb.util.device import check_device, default_device

    run_dir, ckpt_path = run.path, run.path / "checkpoint.pt"
    device = check_device(rc.train.device, "train.device") if rc.train.device else default_device()
    flow = load_flow(ckpt_path, map_location=device).eval()
    source, target = rc.shape_args()
    s0 = _run_shape(source, rc.sdf, run_dir / "sdf_source.pt")
    s1 = _run_shape(target, rc.sdf, run_dir / "sdf_target.pt")
    ckpt = load_checkpoint(ckpt_path)
    # a run that turned its source (train.align) or equalised volumes (train.equalise_volumes) morphs that
    # pair: mesh and judge that one
    meta = ckpt.get("meta") or {}
    s0, s1 = apply_volume_scale(apply_alignment(s0, meta.get("alignment")), s1, meta.get("volume_scale"))
    g0, g1 = s0.implicit.to(device), s1.implicit.to(device)
    run.claim("meshes", folder=True)
    written, frames, topology = [], {}, {}
    metric_times = sorted(set(rec.times) | {0.0, 1.0}) if write_metrics else rec.times
    points = (seed_points(s0.mesh), seed_points(s1.mesh)) if rc.dim == 3 else None
    for mode in MODES:
        wanted = mode in rec.modes
        judged = write_metrics and mode == "forw"     # the verdict checks every forward frame
        if not (wanted or judged) and not (write_metrics and mode == "backw"):
            continue
        field = fields.MorphField(flow, g0, g1, mode)
        ts = metric_times if (wanted or judged) else [0.0]
        with torch.no_grad():
            if rc.dim == 3:
                frames[mode], topo = mesh_frames(
                    field, ts, res=rec.res, bound=rec.bound, check=write_metrics and (wanted or judged),
                    refine=rec.topology_refine, seeds=lambda t, field=field: fields.frame_seeds(field, t, *points))
                if topo:
                    topology[mode] = topo
            else:
                seq = fields.mesh_sequence(field, ts, res=rec.res, bound=rec.bound, allow_empty=True)
                frames[mode] = dict(zip(ts, seq))
        if not wanted:
            continue
        for t in rec.times:
            path = run.claim(f"meshes/{mode}_t{t:.2f}.ply")
            _write_frame(frames[mode][t], path, rc.dim)
            written.append(path)
    _write_filmstrip(frames, rec, rc.dim, flow, g0, g1, run.claim("filmstrip.png"), shapes=(s0, s1))
    if write_metrics:
        metrics = _metrics(rc, rec, flow, s0, s1, frames, ckpt, topology)
        metrics["sdf_fit"] = {"source": s0.fit_report, "target": s1.fit_report}
        metrics["verdict"] = _judge(rc, rec, metrics, s0, s1, g0, g1, points, ckpt).to_dict()
        _write_json(metrics, run.claim("metrics.json"))
        if s0.fit_report or s1.fit_report:
            _write_json(metrics["sdf_fit"], run.claim("sdf_fit.json"))
    return written


def _judge(rc, rec, metrics, s0, s1, g0, g1, points, ckpt):
    """:func:`efis_nb.morphing.verdict.judge` of a morph run: its end distances against limits from the shapes'
    sizes and floors (g1 and g0 themselves meshed on the same grid, against S1 and S0), the forward frames'
    checked topology against the source's."""
    from efis_nb.morphing import verdict
    floors, sizes = verdict.floors(g0, g1, s0, s1, res=rec.res, bound=rec.bound, points=points)
    run = {"stop_reason": ckpt.get("stop_reason"), "steps": ckpt.get("step"), "steps_planned": rc.train.steps,
           "preset": rc.preset, "time_budget_s": rc.train.time_budget_s, "training_time_s": ckpt.get("elapsed_s"),
           "aligned": bool((ckpt.get("meta") or {}).get("alignment"))}
    ends = {k: metrics[k] for k in ("forw_t1_vs_target", "backw_t0_vs_source")}
    return verdict.judge(ends, floors, sizes, metrics["topology"]["forw"], verdict.expected_topology(s0), run=run)


def _landmark_metrics(rc, flow, volume_scale: dict | None = None, alignment: dict | None = None) -> dict | None:
    """Mean squared landmark error (Table 3) both ways, on the trained and the held-out pairs, placed as the
    flow was trained (the run's ``alignment`` and ``volume_scale``)."""
    import torch

    from efis_nb.morphing.alignment import move_points

    if rc.landmarks is None:
        return None
    ref = next(flow.parameters())
    out = {"definition": "metrics.landmark_error: mean_k |phi((a_k, 0), 1) - b_k|^2, and back from b"}
    for which in ("train", "held_out"):
        pairs = rc.landmark_pairs(which)
        if pairs is None:
            continue
        pairs = (move_points(pairs[0], alignment), pairs[1])                # the source's pose as trained
        a, b = (torch.as_tensor(p, dtype=ref.dtype, device=ref.device) for p in pairs)
        if volume_scale and float(volume_scale.get("alpha", 1.0)) != 1.0:   # as the flow was trained
            a, b = (a * volume_scale["alpha"], b) if volume_scale["scaled"] == 0 else (a, b * volume_scale["alpha"])
        with torch.no_grad():
            fwd, bwd = flow(a, 0.0, 1.0), flow(b, 1.0, -1.0)
        out[which] = {"pairs": len(a), "forward": metrics.landmark_error(fwd, b),
                      "backward": metrics.landmark_error(bwd, a)}
    return out


def _metrics(rc, rec, flow, s0, s1, frames, ckpt, topology=None) -> dict:
    meta = ckpt.get("meta") or {}
    history = ckpt["history"]
    last = history[-1] if history else {}
    return {
        "name": rc.name, "dim": rc.dim, "source": rc.source, "target": rc.target, "preset": rc.preset,
        "steps": ckpt["step"], "steps_planned": rc.train.steps, "stop_reason": ckpt["stop_reason"],
        "training_time_s": ckpt["elapsed_s"], "best_loss": ckpt["best_loss"], "best_step": ckpt["best_step"],
        "final_losses": {k: v for k, v in last.items() if k not in ("step", "time_s")},
        "events": ckpt["events"],
        "flow_parameters": flow.num_parameters(),
        "E_inv": metrics.inversion_error(flow, n=5000), "E_group": metrics.group_error(flow, n=5000),
        "chamfer_definition": "distances.chamfer_distance: mean squared nearest distance, both ways summed",
        "forw_t1_vs_target": distances_to(frames["forw"][1.0], s1),
        "backw_t0_vs_source": distances_to(frames["backw"][0.0], s0),
        "reconstruction": {"res": rec.res, "bound": rec.bound, "modes": rec.modes, "times": rec.times,
                           "topology_refine": rec.topology_refine},
        "landmarks": _landmark_metrics(rc, flow, meta.get("volume_scale"), meta.get("alignment")),
        "volume_scale": meta.get("volume_scale"),
        "alignment": meta.get("alignment"),
        "topology": {mode: [{"t": t, **((topology or {}).get(mode, {}).get(t) or mesh_topology(fr, rc.dim))}
                            for t, fr in sorted(frames[mode].items())]
                     for mode in [*rec.modes, *(["forw"] if "forw" not in rec.modes else [])]},
    }


#: Surface samples (seeded) of S at which metrics.json evaluates an edit's energies at t = 1.
EDIT_ENERGY_SAMPLES = 4000


# ---------------------------------------------------------------------------------------------------- edit
def run_edit(config, out=None, *, preset: str | None = None, force: bool = False,
             allow_large_grid: bool = False) -> Path:
    """Train (or resume) the thin-shell edit of ``config`` (a YAML edit config or an
    :class:`~efis_nb.runs.config.EditRunConfig`) into ``out`` (default ``out/<name>``), as :func:`run_morph`
    does for a morph: the same folder guarantees (manifest, lock, resume, ``force``, nothing left behind
    by a run that fails before training) and errors.

    Training is :func:`efis_nb.edit.task.build_edit_trainer`'s (Sec. 8, App. C). Writes ``config.yaml``,
    ``checkpoint.pt``, ``sdf_source.pt`` (mesh files: the run's fitted SDF), ``meshes/edit_t<t>.ply``
    (the edited shape S~_t = {g(phi((x, t), -t)) = 0} at the reconstruction times), ``metrics.json``
    (:func:`reconstruct_run`) and ``filmstrip.png``. Handles off the surface (|g(x0)| > 0.02) are
    reported on stderr (``RUN: warning: ...``), as :class:`efis_nb.edit.task.EditWarning`, and in metrics.json.
    """
    from efis_nb.edit.task import EditWarning, build_edit_trainer
    from efis_nb.runs.config import EditRunConfig, load_edit_config

    ec = config if isinstance(config, EditRunConfig) else load_edit_config(config)
    if preset is not None:
        ec = ec.with_preset(preset)
    name = safe_name(ec.name, f"{ec.path or 'edit config'}: name (the run folder's name under out/)")
    run_dir = Path(out) if out is not None else Path("out") / name
    resolved = ec.resolved()
    check_grid(ec.reconstruction.res, 3, allow_large_grid)
    _check_devices(ec.train.device)
    _check_mesh_shape(ec.shape_arg(), ec.sdf)   # before any folder or fit: unreadable, open, NaN meshes

    def build(run: RunFolder):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", EditWarning)
            trainer, _, _, _, _ = build_edit_trainer(
                ec.shape_arg(), ec.handles, ec.targets, ec.preset, config=ec.edit, flow=ec.flow, train=ec.train,
                checkpoint=run.path / "checkpoint.pt", sdf=ec.sdf, sdf_cache=run.path / "sdf_source.pt")
        for w in caught:
            if issubclass(w.category, EditWarning):
                print(f"{run_dir}: warning: {' '.join(str(w.message).split())}", file=sys.stderr)
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        return trainer

    return _train_in_folder(run_dir, resolved, force=force, build=build, claims=("checkpoint.pt", "sdf_source.pt"),
                            allow_large_grid=allow_large_grid)


def _reconstruct_edit(run: RunFolder, ec, rec, write_metrics: bool) -> list[Path]:
    """:func:`reconstruct_run` of an edit run: S~_t = {g~_t = 0}, g~_t(x) = g(phi((x, t), -t))
    (:class:`efis_nb.edit.task.EditField`) at ``rec.times``; with ``write_metrics`` also at t = 0 and 1, with the
    topology of every frame, and metrics.json (:func:`_edit_metrics`)."""
    import torch

    from efis_nb.edit.task import EditField
    from efis_nb.morphing import fields
    from efis_nb.surfaces.spec import _implicit_on
    from efis_nb.training.checkpoint import load_checkpoint, load_flow
    from efis_nb.util.device import check_device, default_device

    run_dir, ckpt_path = run.path, run.path / "checkpoint.pt"
    device = check_device(ec.train.device, "train.device") if ec.train.device else default_device()
    flow = load_flow(ckpt_path, map_location=device).eval()
    shape = _run_shape(ec.shape_arg(), ec.sdf, run_dir / "sdf_source.pt")
    g = _implicit_on(shape.implicit, device)   # a built-in shape's implicit is shared: never moved in place
    run.claim("meshes", folder=True)
    times = sorted(set(rec.times) | {0.0, 1.0}) if write_metrics else rec.times
    with torch.no_grad():
        points = seed_points(shape.mesh)    # S~_t = phi((S, 0), t): S carried by the flow seeds each grid
        frames, topology = mesh_frames(EditField(flow, g), times, res=rec.res, bound=rec.bound, check=write_metrics,
                                       refine=rec.topology_refine, seeds=lambda t: fields.advect(points, flow, t, 0.0))
    written = []
    for t in rec.times:
        path = run.claim(f"meshes/edit_t{t:.2f}.ply")
        _write_frame(frames[t], path, 3)
        written.append(path)
    ref = next(flow.parameters())
    with torch.no_grad():   # the handles carried along, phi((x0, 0), t), drawn in each panel
        x0 = torch.as_tensor(ec.handles, dtype=ref.dtype, device=ref.device)
        moved = [flow(x0, 0.0, float(t)).cpu().numpy() for t in rec.times]
    fig = stills3d.show_meshes([frames[t] for t in rec.times], [f"edit, t = {t:.2f}" for t in rec.times],
                            bound=rec.bound, points=moved)
    _save_figure(fig, run.claim("filmstrip.png"))
    if write_metrics:
        metrics = _edit_metrics(ec, rec, flow, shape, frames, topology, load_checkpoint(ckpt_path))
        _write_json(metrics, run.claim("metrics.json"))
        if shape.fit_report:
            _write_json(metrics["sdf_fit"], run.claim("sdf_fit.json"))
    return written


def _edit_metrics(ec, rec, flow, shape, frames, topology, ckpt) -> dict:
    """metrics.json of an edit run: training, handle errors both ways (Eq. 14), the energies of App. C at
    t = 1 over the edited surface, E_inv / E_group, and the topology of S~_t over t."""
    import time as _time

    import torch

    from efis_nb.edit.task import HANDLE_OFF_SURFACE, handle_errors
    from efis_nb.surfaces import sampling
    from efis_nb.surfaces.spec import _implicit_on
    history = ckpt["history"]
    last = history[-1] if history else {}
    a, b = np.asarray(ec.handles), np.asarray(ec.targets)
    err = handle_errors(flow, a, b)
    g = shape.implicit
    with torch.no_grad():
        gp = next(iter(list(g.parameters()) + list(g.buffers())), None)
        kw = {"dtype": gp.dtype, "device": gp.device} if gp is not None else {"dtype": torch.float64}
        off = float(g(torch.as_tensor(a, **kw)).abs().max())
    ref = next(flow.parameters())
    start = _time.perf_counter()
    y, _ = sampling.sample_surface(shape, EDIT_ENERGY_SAMPLES, seed=ec.train.seed + 1, dtype=ref.dtype,
                                   device=ref.device)
    e = thin_shell.editing_energies(flow, _implicit_on(g, ref.device), y, 1.0, weighting="area", points="advected")
    energies = {"bending": float(e["bending_mean"].detach()), "stretching": float(e["stretching_mean"].detach()),
                "samples": EDIT_ENERGY_SAMPLES, "time_s": _time.perf_counter() - start,
                "definition": "thin_shell.editing_energies at t = 1: means over fresh samples y of S of the "
                              "per-point bending (Eq. A7) and stretching (Eq. A8) of S~_1 at x = D^-1(y), "
                              "times the exact area ratio (weighting='area'), whatever the training used"}
    topo = [{"t": t, **(topology.get(t) or mesh_topology(fr, 3))} for t, fr in sorted(frames.items())]
    seen = {(f.get("components_checked", f.get("components")), str(f.get("genus_checked", f.get("genus"))))
            for f in topo}

    def stats(v):
        return {"mean": float(np.mean(v)), "max": float(np.max(v)), "per_handle": [float(x) for x in v]}
    return {
        "task": "edit", "name": ec.name, "dim": 3, "shape": ec.shape, "preset": ec.preset,
        "steps": ckpt["step"], "steps_planned": ec.train.steps, "stop_reason": ckpt["stop_reason"],
        "training_time_s": ckpt["elapsed_s"], "best_loss": ckpt["best_loss"], "best_step": ckpt["best_step"],
        "final_losses": {k: v for k, v in last.items() if k not in ("step", "time_s")},
        "events": ckpt["events"],
        "flow_parameters": flow.num_parameters(),
        "edit_config": ec.edit.to_dict(),
        "handles": {"count": len(a),
                    "definition": "edit.handle_errors: |phi((x0, 0), 1) - x1| (forward) and "
                                  "|phi((x1, 1), -1) - x0| (backward) per handle",
                    "forward": stats(err["forward"]), "backward": stats(err["backward"]),
                    "displacement": stats(np.linalg.norm(b - a, axis=1)),
                    "off_surface_max": off, "off_surface_tolerance": HANDLE_OFF_SURFACE},
        "energies_t1": energies,
        "E_inv": metrics.inversion_error(flow, n=5000), "E_group": metrics.group_error(flow, n=5000),
        "reconstruction": {"res": rec.res, "bound": rec.bound, "times": rec.times,
                           "topology_refine": rec.topology_refine},
        "topology": topo, "topology_constant": len(seen) == 1,
        "sdf_fit": shape.fit_report,
    }


def _train_in_folder(run_dir: Path, resolved: dict, *, force: bool, build, claims, allow_large_grid: bool) -> Path:
    """What a morph and an edit run share: lock and prepare the folder (:meth:`RunFolder.prepare`), write
    the resolved config, ``build(run)`` the Trainer (checkpoint at ``RUN/checkpoint.pt``), resume it, fit
    it, turn Ctrl-C / SIGTERM into :class:`RunInterrupted` and divergence into :class:`RunError`, then
    mesh the run and write its metrics (:func:`reconstruct_run`). ``claims``: the files the build may
    write. A run that fails before training leaves nothing behind."""
    from efis_nb.runs.config import save_run_config
    from efis_nb.training.trainer import TrainingDiverged
    from efis_nb.util.device import progress_disabled

    steps, lr = resolved["train"]["steps"], resolved["train"]["lr"]
    with RunFolder(run_dir) as run:
        try:
            state = run.prepare(resolved, force)
        except BaseException:
            if run.created:
                run.discard()
            raise
        if state == "done":
            print(f"{run_dir}: this run is complete; nothing to do (--force trains it again)")
            _print_verdict(run_dir)
            return run_dir
        if state == "remesh":
            print(f"{run_dir}: this run is complete but its meshes or metrics.json are missing or unreadable; "
                  "meshing it again")
            paths = reconstruct_run(run_dir, write_metrics=True, allow_large_grid=allow_large_grid, _run=run)
            print(f"{run_dir}: wrote {len(paths)} meshes into {run_dir / 'meshes'}, filmstrip.png and metrics.json")
            _print_verdict(run_dir)
            return run_dir
        ckpt_path = run.path / "checkpoint.pt"
        try:
            save_run_config(resolved, run.claim("config.yaml"))
            for name in claims:
                run.claim(name)
            trainer = build(run)
            if state == "resume":
                trainer.resume(ckpt_path)
        except BaseException:
            if state == "new":
                run.discard()
            raise
        if state == "resume":
            print(f"{run_dir}: resuming from step {trainer.step} of {steps}")
        turn = (getattr(trainer, "meta", None) or {}).get("alignment")
        if turn:          # train.align: the morph starts from the turned source (efis_nb.morphing.alignment)
            print(f"{run_dir}: the source is turned onto the target's principal axes first (train.align: "
                  f"{turn['how']}; Chamfer {turn['chamfer_as_given']:.3g} as given, {turn['chamfer_aligned']:.3g} "
                  "turned); train.align: none keeps its pose")
        try:
            result = trainer.fit()
        except TrainingDiverged as e:
            raise RunError(f"{run_dir}: {e} The checkpoint ({ckpt_path}, marked diverged) keeps the best "
                           f"weights. Change the config (e.g. train.lr, now {lr:g}) and rerun, or "
                           "pass --force to start again") from e
        if progress_disabled():   # otherwise the trainer has printed it under its progress bar
            print(f"{run_dir}: {trainer.summary}")
        if result.interrupted or trainer.terminated_by is not None:
            by = trainer.terminated_by
            how = f"stopped by {signal.Signals(by).name}" if by is not None else "interrupted"
            print(f"{run_dir}: {how} at step {trainer.step} of {steps}; the checkpoint is saved, "
                  "run the same command to resume")
            raise RunInterrupted(f"{run_dir}: {how}", 128 + int(by) if by is not None else 130)
        paths = reconstruct_run(run_dir, write_metrics=True, allow_large_grid=allow_large_grid, _run=run)
        print(f"{run_dir}: wrote {len(paths)} meshes into {run_dir / 'meshes'}, filmstrip.png and metrics.json")
    _print_verdict(run_dir)
    return run_dir


def read_verdict(run_dir) -> dict | None:
    """The ``verdict`` block of a morph run's metrics.json (:mod:`efis_nb.morphing.verdict`), or None (an edit
    run, or no readable metrics.json)."""
    import json
    try:
        data = json.loads((Path(run_dir) / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    v = data.get("verdict") if isinstance(data, dict) else None
    return v if isinstance(v, dict) and "passed" in v else None


def _print_verdict(run_dir) -> None:
    """The run's verdict as the command's last line (with what to try when it failed)."""
    v = read_verdict(run_dir)
    if v is None:
        return
    tips = "" if v["passed"] or not v.get("advice") else "; try: " + "; ".join(v["advice"])
    print(f"{run_dir}: {v['message']}{tips}")
