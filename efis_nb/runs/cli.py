"""Headless use: ``python -m efis_nb`` (also installed as ``efis-nb``). The run-folder logic lives in
:mod:`efis_nb.runs.jobs`; this module only parses arguments and turns expected errors into one line.

``python -m efis_nb morph CONFIG.yaml [--out RUN_DIR] [--preset ci|laptop|paper] [--force] [--strict]``
    Train the morph of a YAML run config (efis_nb.runs.config) and write into RUN_DIR (default
    ``out/<name>``): ``config.yaml`` (the resolved config), ``checkpoint.pt`` (also written every minute
    of training, on Ctrl-C and on SIGTERM), ``meshes/<mode>_t<t>.ply`` (3D: triangle meshes; 2D: the
    contours as PLY vertices + edges), ``metrics.json`` (Chamfer and Hausdorff at t = 1 of the forward
    field against the target and at t = 0 of the backward field against the source, topology over t per
    component, E_inv / E_group, landmark errors, training time, final losses, the SDF fit reports of mesh
    shapes), ``filmstrip.png`` (the first mode at the reconstruction times), for mesh shapes
    ``sdf_fit.json``, and ``manifest.json`` (what the run wrote: the only files ``--force`` ever
    deletes). A pair of different topology is refused before the folder is made. A RUN_DIR that holds a different run is an error
    (``--force`` overwrites it); the same run is resumed from its checkpoint, or reported as done
    (``--force`` trains it again from scratch). See :mod:`efis_nb.runs.jobs`. The last line printed is the
    morph's verdict (:mod:`efis_nb.morphing.verdict`, also in metrics.json): "verdict: passed" or "verdict:
    FAILED: ..." with what failed and what to try; with ``--strict`` a failed verdict exits with status 3.

``python -m efis_nb edit CONFIG.yaml [--out RUN_DIR] [--preset ci|laptop|paper] [--force]``
    Train the thin-shell edit (Sec. 8, App. C) of a YAML edit config (a shape, handle pairs x0 -> x1:
    a handle set of the bar or the tube, explicit points or a .npz/.json file; the format is in
    efis_nb.runs.config, examples in configs/edit/) into RUN_DIR (default ``out/<name>``), with the run-folder
    guarantees of ``morph`` (resume, lock, ``--force``, manifest.json, nothing left by a run refused
    before training): ``config.yaml``, ``checkpoint.pt``, ``sdf_source.pt`` (mesh files),
    ``meshes/edit_t<t>.ply`` (the edited shape S~_t at the reconstruction times), ``metrics.json``
    (handle errors both ways, bending and stretching at t = 1, topology over t, E_inv / E_group, training
    time), ``filmstrip.png``. Handles off the surface are a warning on stderr. See
    :func:`efis_nb.runs.jobs.run_edit`.

``python -m efis_nb reconstruct RUN_DIR [--modes forw backw meanw] [--times 0 0.5 1] [--res 64] [--strict]``
    Mesh a trained run into ``RUN_DIR/meshes`` (defaults: the run config's reconstruction section) and
    write its metrics.json again, with a morph's verdict as the last line (``--strict``: status 3 when it
    fails); an edit run folder is meshed as ``meshes/edit_t<t>.ply`` (``--modes`` does not apply to it).
    Given a collection's ``index.json`` (or its folder), meshes every done flow of the collection.

``python -m efis_nb collection CONFIG.yaml [--out DIR] [--scheduler tcp://host:8786] [--workers N] [--preset ...]``
    Train every canonical -> shape flow of a collection config (Sec. 7) as Dask tasks, each an ordinary
    run folder ``DIR/<canonical>_to_<shape>`` (default DIR: ``out/<name>``), on an embedded LocalCluster
    (``--workers``, default one per core, or one per GPU) or on a running scheduler; writes
    ``DIR/index.json``. Exits 2 with one line when a shape was refused or failed (the others complete).
    See :mod:`efis_nb.runs.collection`.

The preset is the config's (or ``--preset``'s); ``EFIS_PRESET`` and ``EFIS_DEVICE`` are checked first
by every command: a value that is not a preset, or a device this torch cannot use (``EFIS_DEVICE=cuda``
without CUDA), is an expected error.

Expected errors (bad config, bad folder, unreadable mesh, damaged checkpoint, divergence...) print one
line ``efis-nb: error: ...`` and exit with status 2; ``--debug`` shows their traceback. Ctrl-C exits 130
and SIGTERM 143, both after saving the checkpoint.
"""
from __future__ import annotations

import argparse
import sys

from efis_nb.morphing.verdict import STRICT_EXIT
from efis_nb.runs.folder import RunError, RunFolderError, RunInterrupted
from efis_nb.runs.jobs import _print_verdict, read_verdict, reconstruct_run, run_edit, run_morph
from efis_nb.util.device import check_environment

__all__ = ["main", "run_morph", "run_edit", "reconstruct_run", "RunFolderError"]


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)   # SUPPRESS: also accepted before the command
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the traceback of an error")
    common.add_argument("--allow-large-grid", action="store_true",
                        help="mesh even when the grid's estimated memory exceeds the memory available")
    p = argparse.ArgumentParser(prog="python -m efis_nb",
                                description="EFIS (explicit flows for implicit surfaces): headless runs.")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = p.add_subparsers(dest="command", required=True)
    for command, what, where, help_ in (
            ("morph", "run", "configs/", "train the morph of a YAML run config into a run folder"),
            ("edit", "edit", "configs/edit/", "train the thin-shell edit of a YAML edit config into a run folder "
                                              "(Sec. 8)")):
        c = sub.add_parser(command, parents=[common], help=help_)
        c.add_argument("config", help=f"YAML {what} config (see {where} and efis_nb.runs.config)")
        c.add_argument("--out", help="run folder (default: out/<config name>)")
        c.add_argument("--preset", choices=("ci", "laptop", "paper"), help="override the config's "
                       + ("training" if command == "morph" else "edit") + " preset")
        c.add_argument("--force", action="store_true",
                       help=f"overwrite a run folder that holds a different run, or train the same {what} again "
                            "from scratch (only files this package wrote are deleted)")
        if command == "morph":
            c.add_argument("--strict", action="store_true",
                           help=f"exit with status {STRICT_EXIT} when the morph's verdict fails (metrics.json: end "
                                "distances or the topology of a frame out of bounds), for scripts")
    r = sub.add_parser("reconstruct", parents=[common], help="mesh a trained run folder into RUN/meshes")
    r.add_argument("run", help="run folder written by 'morph' or 'edit'")
    r.add_argument("--modes", nargs="+", choices=("forw", "backw", "meanw"))
    r.add_argument("--times", nargs="+", type=float)
    r.add_argument("--res", type=int)
    r.add_argument("--bound", type=float)
    r.add_argument("--strict", action="store_true",
                   help=f"exit with status {STRICT_EXIT} when the morph's verdict fails")
    c = sub.add_parser("collection", parents=[common],
                       help="train the flows canonical -> shape of a collection config on Dask (Sec. 7)")
    c.add_argument("config", help="YAML collection config (see configs/collections/genus0.yaml, efis_nb.runs.collection)")
    c.add_argument("--out", help="collection folder (default: out/<name>)")
    c.add_argument("--scheduler", help="address of a running Dask scheduler, e.g. tcp://host:8786 "
                                       "(default: an embedded LocalCluster)")
    c.add_argument("--workers", type=int, help="LocalCluster workers (default: one per core, or one per GPU)")
    c.add_argument("--preset", choices=("ci", "laptop", "paper"), help="override the config's training preset")
    return p


#: Errors that are the user's to fix (a message saying what and where), not bugs.
_EXPECTED = (RunError, ValueError, TypeError, OSError)


def main(argv=None) -> int:
    """Entry point of ``python -m efis_nb`` / ``efis-nb``; returns the exit status."""
    import yaml

    args = _parser().parse_args(argv)
    try:
        check_environment()     # EFIS_PRESET / EFIS_DEVICE: a bad value is an error even where unused
        if args.command == "morph":
            run_dir = run_morph(args.config, args.out, preset=args.preset, force=args.force,
                                allow_large_grid=args.allow_large_grid)
            return _strict(args, run_dir)
        elif args.command == "edit":
            run_edit(args.config, args.out, preset=args.preset, force=args.force,
                     allow_large_grid=args.allow_large_grid)
        elif args.command == "collection":
            from efis_nb.runs.collection import run_collection
            if args.workers is not None and args.workers < 1:
                raise ValueError(f"--workers must be at least 1, got {args.workers}")
            index = run_collection(args.config, args.out, scheduler=args.scheduler, workers=args.workers,
                                   preset=args.preset)
            if index["failed"]:
                raise RunError(f"{len(index['failed'])} of {len(index['tasks'])} flows did not complete: "
                               f"{', '.join(index['failed'])} (their errors are in the index)")
        elif _is_collection(args.run):
            from efis_nb.runs.collection import reconstruct_collection
            for p in reconstruct_collection(args.run, modes=args.modes, times=args.times, res=args.res,
                                            bound=args.bound, allow_large_grid=args.allow_large_grid):
                print(p)
        else:
            paths = reconstruct_run(args.run, modes=args.modes, times=args.times, res=args.res, bound=args.bound,
                                    allow_large_grid=args.allow_large_grid, write_metrics=True)
            for p in paths:
                print(p)
            _print_verdict(args.run)
            return _strict(args, args.run)
    except RunInterrupted as e:
        return e.exit_code
    except KeyboardInterrupt:
        return 130
    except (*_EXPECTED, yaml.YAMLError) as e:
        if args.debug:
            raise
        message = " ".join(str(e).split()) or type(e).__name__
        print(f"efis-nb: error: {message}", file=sys.stderr)
        return 2
    return 0


def _strict(args, run_dir) -> int:
    """``--strict``: :data:`STRICT_EXIT` when the run's verdict failed (its line is already printed), else 0."""
    if not getattr(args, "strict", False):
        return 0
    v = read_verdict(run_dir)
    return STRICT_EXIT if v is not None and not v["passed"] else 0


def _is_collection(path) -> bool:
    """A collection's index.json, or a folder holding one that is not itself a run folder."""
    from pathlib import Path

    from efis_nb.runs.collection import INDEX
    from efis_nb.runs.folder import MANIFEST
    p = Path(path)
    return (p.is_file() and p.suffix == ".json") or (p.is_dir() and (p / INDEX).is_file()
                                                     and not (p / MANIFEST).is_file())


if __name__ == "__main__":
    sys.exit(main())
