"""Headless use: ``python -m efis_nb`` (also installed as ``efis-nb``).

``python -m efis_nb morph CONFIG.yaml [--out RUN_DIR] [--preset ci|laptop|paper] [--force]``
    Train the morph of a YAML run config (efis_nb.config) and write into RUN_DIR (default
    ``out/<name>``): ``config.yaml`` (the resolved config), ``checkpoint.pt``, ``meshes/<mode>_t<t>.ply``
    (3D: triangle meshes; 2D: the contours as PLY vertices + edges) and ``metrics.json`` (Chamfer and
    Hausdorff at t = 1 of the forward field against the target and at t = 0 of the backward field
    against the source, topology over t per component, E_inv / E_group, landmark errors, training time,
    final losses, the SDF fit reports of mesh shapes), ``filmstrip.png`` (the first mode at the
    reconstruction times) and, for mesh shapes, ``sdf_fit.json``. A pair of different topology is
    refused before the folder is made.
    A RUN_DIR that holds a different run is an error (``--force`` overwrites it); the same run is
    resumed from its checkpoint, or reported as done (``--force`` trains it again from scratch).

``python -m efis_nb reconstruct RUN_DIR [--modes forw backw meanw] [--times 0 0.5 1] [--res 64]``
    Mesh a trained run into ``RUN_DIR/meshes`` (defaults: the run config's reconstruction section).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from efis_nb._atomic import atomic_write
from efis_nb.mesh_io import MeshError

__all__ = ["main", "run_morph", "reconstruct_run", "RunFolderError"]

_OUTPUTS = ("checkpoint.pt", "config.yaml", "metrics.json", "sdf_source.pt", "sdf_target.pt", "sdf_fit.json",
            "filmstrip.png")


class RunFolderError(RuntimeError):
    """The output folder holds something else than this run."""


# ---------------------------------------------------------------------------------------------------- morph
def run_morph(config, out=None, *, preset: str | None = None, force: bool = False) -> Path:
    """Train (or resume) the run of ``config`` (a YAML path or a RunConfig) into ``out``.

    Returns the run folder. Raises :class:`RunFolderError` when ``out`` holds a different run (unless
    ``force``), KeyboardInterrupt after saving the checkpoint when interrupted.
    """
    from efis_nb.config import RunConfig, load_run_config, save_run_config
    from efis_nb.device import progress_disabled
    from efis_nb.train import build_morph_trainer, load_checkpoint

    rc = config if isinstance(config, RunConfig) else load_run_config(config)
    if preset is not None:
        rc = rc.with_preset(preset)
    run_dir = Path(out) if out is not None else Path("out") / rc.name
    resolved = rc.resolved()
    from efis_nb.train import check_shapes
    check_shapes(*rc.shape_args(), sdf=rc.sdf)    # a pair no flow can morph: refused before any folder or fit
    state = _prepare_run_dir(run_dir, resolved, force)
    ckpt_path = run_dir / "checkpoint.pt"
    if state == "done":
        ckpt = load_checkpoint(ckpt_path)
        print(f"{run_dir}: this run is complete ({ckpt['step']} steps, {ckpt['stop_reason']}); "
              "nothing to do (--force trains it again)")
        return run_dir
    save_run_config(resolved, run_dir / "config.yaml")
    source, target = rc.shape_args()
    trainer, _, _, _ = build_morph_trainer(
        source, target, rc.preset, flow=rc.flow, weights=rc.weights, config=rc.train,
        landmarks=rc.landmark_pairs("train"),
        checkpoint=ckpt_path, sdf=rc.sdf, sdf_cache=(run_dir / "sdf_source.pt", run_dir / "sdf_target.pt"))
    if state == "resume":
        trainer.resume(ckpt_path)
        print(f"{run_dir}: resuming from step {trainer.step} of {rc.train.steps}")
    result = trainer.fit()
    if progress_disabled():   # otherwise the trainer has printed it under its progress bar
        print(f"{run_dir}: {trainer.summary}")
    if result.interrupted:
        print(f"{run_dir}: interrupted; the checkpoint is saved, run the same command to resume")
        raise KeyboardInterrupt
    paths = reconstruct_run(run_dir, write_metrics=True)
    print(f"{run_dir}: wrote {len(paths)} meshes into {run_dir / 'meshes'}, filmstrip.png and metrics.json")
    return run_dir


def _prepare_run_dir(run_dir: Path, resolved: dict, force: bool) -> str:
    """``"new"``, ``"resume"`` or ``"done"``; under ``force`` clears our outputs and starts anew (also for the
    same run: ``--force`` retrains a complete or unfinished run instead of skipping or resuming it)."""
    from efis_nb.config import read_yaml
    from efis_nb.train import load_checkpoint

    if not run_dir.exists():
        run_dir.mkdir(parents=True)
        return "new"
    if not run_dir.is_dir():
        raise RunFolderError(f"{run_dir} exists and is not a folder")
    cfg_file = run_dir / "config.yaml"
    if cfg_file.is_file():
        existing = read_yaml(cfg_file)
        if existing == resolved and not force:
            ckpt_path = run_dir / "checkpoint.pt"
            if not ckpt_path.is_file():
                return "new"
            ckpt = load_checkpoint(ckpt_path)
            complete = ckpt["step"] >= resolved["train"]["steps"]
            return "done" if complete and (run_dir / "metrics.json").is_file() else "resume"
        if existing != resolved and not force:
            diff = _differences(existing, resolved)
            raise RunFolderError(
                f"{run_dir} holds a different run (config.yaml differs in {'; '.join(diff[:6])}"
                f"{'; ...' if len(diff) > 6 else ''}). Choose another --out, or pass --force to overwrite it.")
        _clear_outputs(run_dir)
        return "new"
    if any(run_dir.iterdir()) and not force:
        raise RunFolderError(f"{run_dir} exists, is not empty and is not an efis_nb run folder (no config.yaml). "
                             "Choose another --out, or pass --force to write into it.")
    _clear_outputs(run_dir)
    return "new"


def _clear_outputs(run_dir: Path) -> None:
    """Remove this package's outputs only (never anything else in the folder)."""
    for name in _OUTPUTS:
        p = run_dir / name
        if p.is_file():
            p.unlink()
    meshes = run_dir / "meshes"
    if meshes.is_dir():
        for p in meshes.glob("*.ply"):
            p.unlink()


def _flatten(d, prefix=""):
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        if not d and prefix:
            out[prefix[:-1]] = {}
    else:
        out[prefix[:-1]] = d
    return out


def _differences(old, new) -> list[str]:
    a, b = _flatten(old), _flatten(new)
    return [f"{k}: {a.get(k, '(absent)')!r} there, {b.get(k, '(absent)')!r} now"
            for k in sorted(set(a) | set(b)) if a.get(k, "(absent)") != b.get(k, "(absent)")]


# ---------------------------------------------------------------------------------------------------- reconstruct
def reconstruct_run(run_dir, *, modes=None, times=None, res: int | None = None, bound: float | None = None,
                    write_metrics: bool = False) -> list[Path]:
    """Mesh a trained run folder: ``meshes/<mode>_t<t:.2f>.ply`` for every mode and time.

    Defaults come from the run's ``config.yaml`` reconstruction section. With ``write_metrics`` also
    writes ``metrics.json``. Returns the paths written.
    """
    import torch

    from efis_nb import fields
    from efis_nb.config import MODES, ReconstructionConfig, RunConfig, read_yaml
    from efis_nb.device import default_device
    from efis_nb.train import load_checkpoint, load_flow, load_shape

    run_dir = Path(run_dir)
    cfg_file, ckpt_path = run_dir / "config.yaml", run_dir / "checkpoint.pt"
    for p in (cfg_file, ckpt_path):
        if not p.is_file():
            raise FileNotFoundError(f"{run_dir} is not a trained run folder: {p.name} is missing")
    rc = RunConfig.from_dict(read_yaml(cfg_file), base_dir=run_dir, where=str(cfg_file))
    rec = rc.reconstruction
    rec = ReconstructionConfig(times=list(times) if times is not None else rec.times,
                               res=int(res) if res is not None else rec.res,
                               modes=list(modes) if modes is not None else rec.modes,
                               bound=float(bound) if bound is not None else rec.bound)
    device = torch.device(rc.train.device) if rc.train.device else default_device()
    flow = load_flow(ckpt_path, map_location=device).eval()
    source, target = rc.shape_args()
    s0 = load_shape(source, sdf=rc.sdf, sdf_cache=run_dir / "sdf_source.pt")
    s1 = load_shape(target, sdf=rc.sdf, sdf_cache=run_dir / "sdf_target.pt")
    g0, g1 = s0.implicit.to(device), s1.implicit.to(device)
    mesh_dir = run_dir / "meshes"
    mesh_dir.mkdir(exist_ok=True)
    written, frames = [], {}
    metric_times = sorted(set(rec.times) | {0.0, 1.0}) if write_metrics else rec.times
    for mode in MODES:
        wanted = mode in rec.modes
        if not wanted and not (write_metrics and mode in ("forw", "backw")):
            continue
        field = fields.MorphField(flow, g0, g1, mode)
        ts = metric_times if wanted else [1.0 if mode == "forw" else 0.0]
        with torch.no_grad():
            seq = fields.mesh_sequence(field, ts, res=rec.res, bound=rec.bound, allow_empty=True)
        frames[mode] = dict(zip(ts, seq))
        if not wanted:
            continue
        for t in rec.times:
            path = mesh_dir / f"{mode}_t{t:.2f}.ply"
            _write_frame(frames[mode][t], path, rc.dim)
            written.append(path)
    _write_filmstrip(frames, rec, rc.dim, flow, g0, g1, run_dir / "filmstrip.png")
    if write_metrics:
        ckpt = load_checkpoint(ckpt_path)
        metrics = _metrics(rc, rec, flow, s0, s1, frames, ckpt)
        metrics["sdf_fit"] = {"source": s0.fit_report, "target": s1.fit_report}
        _write_json(metrics, run_dir / "metrics.json")
        if s0.fit_report or s1.fit_report:
            _write_json(metrics["sdf_fit"], run_dir / "sdf_fit.json")
    return written


def _write_filmstrip(frames, rec, dim, flow, g0, g1, path: Path) -> None:
    """One PNG of the first reconstruction mode at the reconstruction times (3D: the meshes made)."""
    import matplotlib.pyplot as plt

    from efis_nb import fields, viz2d, viz3d
    mode = rec.modes[0]
    if dim == 3:
        fig = viz3d.show_meshes([frames[mode][t] for t in rec.times], [f"{mode}, t = {t:.2f}" for t in rec.times],
                                bound=rec.bound)
    else:
        fig = viz2d.filmstrip(fields.MorphField(flow, g0, g1, mode), rec.times, res=rec.res, bound=rec.bound)
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=80))
    plt.close(fig)


def _write_frame(frame, path: Path, dim: int) -> None:
    from efis_nb import meshing
    if dim == 3:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # an empty frame is reported in metrics.json
            meshing.export_ply(frame, path)
    else:
        _export_curves_ply(frame, path)


def _export_curves_ply(curves, path: Path) -> None:
    """2D contours as an ASCII PLY of vertices (z = 0) and edges, written atomically."""
    verts, edges, base = [], [], 0
    for c in curves:
        c = np.asarray(c, dtype=float)
        closed = len(c) > 2 and np.allclose(c[0], c[-1])
        pts = c[:-1] if closed else c
        m = len(pts)
        verts.append(pts)
        idx = np.arange(m) + base
        nxt = np.roll(idx, -1) if closed else idx[1:]
        edges.append(np.stack([idx[:len(nxt)], nxt], 1))
        base += m
    V = np.concatenate(verts) if verts else np.zeros((0, 2))
    E = np.concatenate(edges) if edges else np.zeros((0, 2), dtype=int)
    lines = ["ply", "format ascii 1.0", "comment efis_nb 2D contours (z = 0)", f"element vertex {len(V)}",
             "property float x", "property float y", "property float z", f"element edge {len(E)}",
             "property int vertex1", "property int vertex2", "end_header"]
    lines += [f"{x:.7g} {y:.7g} 0" for x, y in V] + [f"{a} {b}" for a, b in E]
    _atomic_write(path, "\n".join(lines) + "\n")


def _atomic_write(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text), binary=False)


def _write_json(data: dict, path: Path) -> None:
    _atomic_write(path, json.dumps(data, indent=2, allow_nan=True) + "\n")


def _surface_points(shape, frame_or_none=None) -> np.ndarray:
    """Points of a shape's explicit surface (3D: mesh vertices are not uniform, so sample) or a frame."""
    if shape.dim == 3:
        return shape.mesh
    return np.concatenate([np.asarray(c) for c in shape.polyline])


def _frame_points(frame, dim):
    if dim == 3:
        return frame if len(frame.faces) else None
    return np.concatenate([np.asarray(c) for c in frame]) if frame else None


def _distances(frame, shape, dim) -> dict:
    from efis_nb import metrics
    pred = _frame_points(frame, dim)
    if pred is None:
        return {"chamfer": math.nan, "hausdorff": math.nan, "note": "empty reconstruction"}
    ref = _surface_points(shape)
    return {"chamfer": metrics.chamfer_distance(pred, ref, n_samples=30000),
            "hausdorff": metrics.hausdorff_distance(pred, ref, n_samples=30000)}


def _topology(frame, dim) -> dict:
    """3D: :func:`efis_nb.metrics.surface_topology` (components, genus of each, boundary edges);
    2D: (solid regions, holes) from the orientation of closed contours."""
    from efis_nb import metrics
    if dim == 3:   # per component: {"components": n, "genus": [one per component], "boundary_edges": ...}
        return metrics.surface_topology(frame)
    solids = holes = 0
    for c in frame:
        c = np.asarray(c)
        if len(c) > 2 and np.allclose(c[0], c[-1]):
            area = 0.5 * np.sum(c[:-1, 0] * c[1:, 1] - c[1:, 0] * c[:-1, 1])
            solids, holes = (solids + 1, holes) if area > 0 else (solids, holes + 1)
    return {"solids": solids, "holes": holes}


def _landmark_metrics(rc, flow) -> dict | None:
    """Mean squared landmark error (Table 3) both ways, on the trained and the held-out pairs."""
    import torch

    from efis_nb import metrics
    if rc.landmarks is None:
        return None
    ref = next(flow.parameters())
    out = {"definition": "metrics.landmark_error: mean_k |phi((a_k, 0), 1) - b_k|^2, and back from b"}
    for which in ("train", "held_out"):
        pairs = rc.landmark_pairs(which)
        if pairs is None:
            continue
        a, b = (torch.as_tensor(p, dtype=ref.dtype, device=ref.device) for p in pairs)
        with torch.no_grad():
            fwd, bwd = flow(a, 0.0, 1.0), flow(b, 1.0, -1.0)
        out[which] = {"pairs": len(a), "forward": metrics.landmark_error(fwd, b),
                      "backward": metrics.landmark_error(bwd, a)}
    return out


def _metrics(rc, rec, flow, s0, s1, frames, ckpt) -> dict:
    from efis_nb import metrics
    history = ckpt["history"]
    last = history[-1] if history else {}
    out = {
        "name": rc.name, "dim": rc.dim, "source": rc.source, "target": rc.target, "preset": rc.preset,
        "steps": ckpt["step"], "steps_planned": rc.train.steps, "stop_reason": ckpt["stop_reason"],
        "training_time_s": ckpt["elapsed_s"], "best_loss": ckpt["best_loss"], "best_step": ckpt["best_step"],
        "final_losses": {k: v for k, v in last.items() if k not in ("step", "time_s")},
        "events": ckpt["events"],
        "flow_parameters": flow.num_parameters(),
        "E_inv": metrics.inversion_error(flow, n=5000), "E_group": metrics.group_error(flow, n=5000),
        "chamfer_definition": "metrics.chamfer_distance: mean squared nearest distance, both ways summed",
        "forw_t1_vs_target": _distances(frames["forw"][1.0], s1, rc.dim),
        "backw_t0_vs_source": _distances(frames["backw"][0.0], s0, rc.dim),
        "reconstruction": {"res": rec.res, "bound": rec.bound, "modes": rec.modes, "times": rec.times},
        "landmarks": _landmark_metrics(rc, flow),
        "topology": {mode: [{"t": t, **_topology(fr, rc.dim)} for t, fr in sorted(frames[mode].items())]
                     for mode in rec.modes},
    }
    return out


# ---------------------------------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m efis_nb",
                                description="EFIS (explicit flows for implicit surfaces): headless runs.")
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser("morph", help="train the morph of a YAML run config into a run folder")
    m.add_argument("config", help="YAML run config (see configs/ and efis_nb.config)")
    m.add_argument("--out", help="run folder (default: out/<config name>)")
    m.add_argument("--preset", choices=("ci", "laptop", "paper"), help="override the config's training preset")
    m.add_argument("--force", action="store_true", help="overwrite a run folder that holds a different run, or train the same run again from scratch")
    r = sub.add_parser("reconstruct", help="mesh a trained run folder into RUN/meshes")
    r.add_argument("run", help="run folder written by 'morph'")
    r.add_argument("--modes", nargs="+", choices=("forw", "backw", "meanw"))
    r.add_argument("--times", nargs="+", type=float)
    r.add_argument("--res", type=int)
    r.add_argument("--bound", type=float)
    return p


def main(argv=None) -> int:
    """Entry point of ``python -m efis_nb`` / ``efis-nb``; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "morph":
            from efis_nb.config import load_run_config
            try:
                rc = load_run_config(args.config)
                if args.preset is not None:
                    rc = rc.with_preset(args.preset)
            except (ValueError, TypeError) as e:   # invalid config: the message says what and where
                print(f"efis-nb: error: {e}", file=sys.stderr)
                return 2
            run_morph(rc, args.out, force=args.force)
        else:
            paths = reconstruct_run(args.run, modes=args.modes, times=args.times, res=args.res, bound=args.bound)
            for p in paths:
                print(p)
    except (RunFolderError, FileNotFoundError, MeshError) as e:   # MeshError: unusable mesh, topology mismatch
        print(f"efis-nb: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
