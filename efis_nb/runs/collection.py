"""Collections: N flows from one canonical shape to N shapes, trained as independent tasks on Dask (Sec. 7).

Pairwise-to-any (Sec. 7) needs one flow S0 -> S_i per shape; the N(N - 1)/2 morphs between them then come
by composition (:func:`efis_nb.morphing.fields.compose_pairwise`). At the paper preset each flow is hours on a GPU,
so the N trainings run as independent tasks on `Dask distributed`: an embedded ``LocalCluster`` by
default, or any running cluster by its scheduler address (e.g. one started by ``dask-jobqueue`` on
SLURM / PBS, README "Many shapes").

A collection config (``python -m efis_nb collection configs/NAME.yaml``)::

    name: genus0                  # the collection folder: out/<name> (--out overrides)
    canonical: sphere             # S0, t = 0 of every flow (built-in name, mesh path or prepared:NAME)
    shapes: [rounded_box, blob]   # the S_i, t = 1 (same kinds of names); a run folder per shape
    preset: laptop                # as in a run config (efis_nb.runs.config), shared by every flow:
    train: {}                     #   train / flow / weights / sdf / landmarks / reconstruction
    reconstruction: {times: [0, 0.5, 1], res: 48, modes: [forw]}

``landmarks`` is shared too, in its vertex form only in practice (``{vertices: fps, fraction: 0.01}``):
each flow then takes 1% of the canonical mesh's vertices as landmarks, paired with the same vertices of
its shape, which needs meshes that correspond vertex by vertex (the poses of the articulated figure, or
FAUST); a shape whose mesh does not is refused with the reason. This is Figs. 16-17: poses through a
posed canonical with 1% landmarks.

Each task is an ordinary run folder ``out/<name>/<canonical>_to_<shape>`` made by
:func:`efis_nb.runs.jobs.run_morph` (atomic writes, resumable, locked), so a task whose worker is killed is
rescheduled by Dask and resumes from its checkpoint; a shape that is refused (e.g. another genus than the
canonical) or fails is reported and does not stop the others. ``out/<name>/index.json`` lists every flow,
its run folder, state (``done``, ``refused``, ``failed``), metrics and volume scale; it is rewritten
atomically after each task, and :func:`load_collection` (the notebook) and ``python -m efis_nb reconstruct
out/<name>/index.json`` read it.

One driver at a time: :func:`run_collection` holds the collection folder's lock (``.efis_nb.lock``,
:class:`efis_nb.runs.folder.FolderLock`), so a second ``collection`` command on the same folder gets the
lock error at once. Stopping: SIGTERM or Ctrl-C (SIGINT) of the driver writes the stop request
``out/<name>/.efis_nb.stop``; every task polls it between two training steps
(:func:`efis_nb.training.trainer.stop_requests`), saves its checkpoint and returns as ``pending``, and a task
not yet started returns ``pending`` without starting. The driver waits for them (at most
:data:`STOP_GRACE_S` seconds; a second signal stops at once), writes the index with those flows under
``pending``, closes the cluster, says in one line how to resume (run the same command) and exits with
128 + the signal's number (143, 130), as a morph does.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

from efis_nb.runs.folder import FolderLock
from efis_nb.util.atomic import atomic_write

__all__ = ["CollectionConfig", "Collection", "COLLECTION_KEYS", "INDEX", "load_collection_config",
           "run_collection", "load_collection", "reconstruct_collection", "local_cluster"]

INDEX = "index.json"
#: The stop request a stopped driver writes into the collection folder (the signal's name); tasks poll it.
STOP_FILE = ".efis_nb.stop"
#: Seconds a stopped driver waits for the running flows to save their checkpoints and return.
STOP_GRACE_S = 120.0
_INDEX_FORMAT = "efis_nb.runs.collection"
#: Top-level keys of a collection config.
COLLECTION_KEYS = ("name", "canonical", "shapes", "preset", "train", "flow", "weights", "sdf", "landmarks",
                   "reconstruction")
_SHARED = ("preset", "train", "flow", "weights", "sdf", "landmarks", "reconstruction")


@dataclasses.dataclass
class CollectionConfig:
    """A validated collection: its name, the canonical shape, and one run config (a dict) per shape.

    ``tasks`` maps a task name (``<canonical>_to_<shape>``, the run folder's name) to the run config's
    dict (:class:`efis_nb.runs.config.RunConfig` input, validated when the task is built: a shape whose run
    config is invalid is *refused*, listed in ``refused`` with its message, and the others go on).
    """

    name: str
    canonical: str
    shapes: list
    tasks: dict
    refused: dict
    base_dir: Path
    path: Path | None = None


def _label(spec: str) -> str:
    from efis_nb.runs.folder import safe_name
    text = str(spec)
    if text.startswith("prepared:"):
        text = text.split(":", 1)[1]
    stem = Path(text).stem if ("/" in text or "." in text) else text
    return safe_name(stem.replace(" ", "_"), f"shape {spec!r}")


def load_collection_config(path_or_dict, *, base_dir=None, preset: str | None = None) -> CollectionConfig:
    """Read and check a collection YAML (or dict); see the module docstring for its keys."""
    from efis_nb.runs.config import RunConfig, check_keys, read_yaml
    from efis_nb.runs.folder import safe_name

    path = None
    if isinstance(path_or_dict, dict):
        data, where = path_or_dict, "collection config"
        base = Path(base_dir) if base_dir is not None else Path.cwd()
    else:
        path = Path(path_or_dict)
        if not path.is_file():
            raise FileNotFoundError(f"collection config not found: {path}")
        data, where, base = read_yaml(path), str(path), path.resolve().parent
    check_keys(data, COLLECTION_KEYS, ("canonical", "shapes"), where)
    canonical, shapes = data["canonical"], data["shapes"]
    if not isinstance(canonical, str) or not canonical:
        raise TypeError(f"{where}: canonical must be a shape name or mesh path, got {canonical!r}")
    if (not isinstance(shapes, list) or not shapes
            or not all(isinstance(s, str) and s for s in shapes)):
        raise TypeError(f"{where}: shapes must be a non-empty list of shape names or mesh paths, got {shapes!r}")
    name = data.get("name", path.stem if path is not None else "collection")
    name = safe_name(name, f"{where}: name (the collection folder's name under out/)")
    shared = {k: data[k] for k in _SHARED if k in data}
    align = shared.get("train", {}).get("align", "none") if isinstance(shared.get("train"), dict) else "none"
    if align != "none":       # every flow starts from the one canonical shape in one pose (Sec. 7)
        raise ValueError(f"{where}: train.align must be 'none' in a collection (every flow starts from the "
                         f"canonical shape in one pose, Sec. 7), got {align!r}")
    if preset is not None:
        shared["preset"] = preset
    c_label = _label(canonical)
    tasks, refused, seen = {}, {}, {}
    for spec in shapes:
        task = f"{c_label}_to_{_label(spec)}"
        if task in seen:
            raise ValueError(f"{where}: shapes {seen[task]!r} and {spec!r} give the same run folder name {task!r}")
        seen[task] = spec
        run = {"name": task, "source": canonical, "target": spec, **shared}
        try:                                       # refused here: the others still run
            RunConfig.from_dict(run, base_dir=base, where=f"{where}: shape {spec!r}")
        except (TypeError, ValueError, OSError) as e:
            refused[task] = " ".join(str(e).split())
            continue
        tasks[task] = run
    return CollectionConfig(name=name, canonical=canonical, shapes=list(shapes), tasks=tasks, refused=refused,
                            base_dir=base, path=path)


# ------------------------------------------------------------------------------------------------ the task
def _stop_signal(stop_file: Path) -> int | None:
    """The signal number a stopped driver wrote into ``stop_file`` (SIGTERM when unreadable), or None."""
    try:
        name = stop_file.read_text().strip()
    except FileNotFoundError:
        return None
    except OSError:
        return int(signal.SIGTERM)
    return int(getattr(signal, name, signal.SIGTERM)) if name.startswith("SIG") else int(signal.SIGTERM)


def _train_task(task: str, run: dict, base_dir: str, out: str, threads: int | None,
                stop_file: str | None = None) -> dict:
    """One flow, on a Dask worker: run_morph into ``out`` (resuming a checkpoint a killed worker left).

    Returns the task's index entry; errors of the shape (refused pair, divergence...) are caught and
    returned as state ``refused`` / ``failed`` so that Dask does not retry a task that would fail again.
    Once ``stop_file`` exists (the driver was stopped), training stops between two steps with its
    checkpoint saved, and a task that has not started does not start: both return state ``pending``.
    """
    os.environ["EFIS_PROGRESS"] = "0"          # one progress bar, the client's (tasks counted)
    import torch

    from efis_nb.runs.config import RunConfig
    from efis_nb.runs.folder import RunError, RunInterrupted
    from efis_nb.runs.jobs import run_morph
    from efis_nb.training.checkpoint import load_checkpoint
    from efis_nb.training.trainer import stop_requests

    if threads:
        torch.set_num_threads(int(threads))
    _pick_gpu()
    out_path = Path(out)
    entry = {"name": task, "source": run["source"], "target": run["target"], "run": out_path.name,
             "state": "failed", "error": None, "resumed_from_step": None, "worker_pid": os.getpid()}
    t0 = time.perf_counter()
    log = io.StringIO()
    stop_path = Path(stop_file) if stop_file else None
    ckpt_path = out_path / "checkpoint.pt"

    def checkpoint_step() -> int | None:
        try:
            return int(load_checkpoint(ckpt_path)["step"]) if ckpt_path.is_file() else None
        except (ValueError, OSError, KeyError):
            return None

    if stop_path is not None and _stop_signal(stop_path) is not None:   # stopped before it started
        entry.update(state="pending", stopped_at_step=checkpoint_step(), wall_s=0.0, log="")
        if not out_path.exists():
            entry["run"] = None
        return entry
    try:
        entry["resumed_from_step"] = checkpoint_step()
        rc = RunConfig.from_dict(run, base_dir=base_dir, where=f"shape {run['target']!r}")
        check = (lambda: _stop_signal(stop_path)) if stop_path is not None else (lambda: None)
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log), stop_requests(check):
            run_morph(rc, out_path)                                          # (output returned, not printed)
        entry["state"] = "done"
    except RunInterrupted:   # the driver was stopped: the checkpoint is saved, the next command resumes it
        entry["state"], entry["stopped_at_step"] = "pending", checkpoint_step()
    except (RunError, ValueError, TypeError, OSError) as e:   # the shape's problem: reported, not retried
        # refused: nothing was trained (the pair or a file was refused before any folder); failed: later
        entry["state"] = "refused" if not (out_path / "checkpoint.pt").is_file() else "failed"
        if not out_path.exists():
            entry["run"] = None
        entry["error"] = f"{type(e).__name__}: {' '.join(str(e).split())}"
    except Exception as e:                                     # a bug: reported with its type
        entry["error"] = f"{type(e).__name__}: {' '.join(str(e).split())}"
    entry["wall_s"] = time.perf_counter() - t0
    # the worker's absolute paths are its own: messages name the run folder relative to the collection
    here = str(out_path.parent) + os.sep
    entry["log"] = log.getvalue().replace(here, "")[-4000:]
    if entry["error"]:
        entry["error"] = entry["error"].replace(here, "")
    entry.update(_run_summary(out_path))
    return entry


def _pick_gpu() -> None:
    """On a LocalCluster with GPUs, worker k uses GPU k (one task per GPU)."""
    import torch
    if not torch.cuda.is_available():
        return
    try:
        from distributed import get_worker
        name = get_worker().name
    except (ImportError, ValueError):
        return
    if isinstance(name, int):
        torch.cuda.set_device(name % torch.cuda.device_count())


def _run_summary(run_dir: Path) -> dict:
    """metrics.json's headline numbers and the checkpoint's volume scale, for the index."""
    out = {"metrics": None, "volume_scale": None}
    mfile = run_dir / "metrics.json"
    if mfile.is_file():
        try:
            m = json.loads(mfile.read_text())
            keep = ("steps", "stop_reason", "training_time_s", "best_loss", "E_inv", "E_group",
                    "forw_t1_vs_target", "backw_t0_vs_source", "flow_parameters")
            out["metrics"] = {k: m.get(k) for k in keep}
        except (OSError, ValueError):
            pass
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.is_file():
        try:
            from efis_nb.training.checkpoint import load_checkpoint
            out["volume_scale"] = load_checkpoint(ckpt)["meta"].get("volume_scale")
        except (ValueError, OSError, KeyError):
            pass
    return out


# ------------------------------------------------------------------------------------------------ the runner
def local_cluster(workers: int | None = None, *, threads_per_task: int = 1):
    """An embedded ``distributed.LocalCluster``: one task per worker process.

    Workers: one per GPU when CUDA is available (each task on its own GPU), else ``workers`` or the
    number of cores divided by ``threads_per_task`` (torch threads per task, 1 by default: the small
    presets lose much more to shared cores than they gain from threads).
    """
    import torch
    from distributed import LocalCluster
    if workers is None:
        workers = torch.cuda.device_count() if torch.cuda.is_available() else max(
            1, (os.cpu_count() or 1) // max(1, threads_per_task))
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                        env={"OMP_NUM_THREADS": str(threads_per_task), "MKL_NUM_THREADS": str(threads_per_task)})


def run_collection(config, out=None, *, scheduler: str | None = None, workers: int | None = None,
                   preset: str | None = None, client=None, progress: bool = True, retries: int = 2) -> dict:
    """Train every shape -> canonical flow of ``config`` as Dask tasks; returns the index (also written).

    Parameters
    ----------
    config : path of a collection YAML, a dict, or a :class:`CollectionConfig`
    out : collection folder (default ``out/<name>``); run folders go inside it
    scheduler : address of a running Dask scheduler (``tcp://host:8786``); default: an embedded
        :func:`local_cluster` with ``workers`` workers
    preset : overrides the config's training preset
    client : an existing ``distributed.Client`` (tests, notebooks); takes precedence over ``scheduler``
    progress : a tqdm bar counting finished tasks (also off with ``$EFIS_PROGRESS=0``)
    retries : Dask retries of a task that raised (a killed worker's task is rescheduled regardless)

    Returns
    -------
    dict, the index: ``{"name", "canonical", "tasks": [{name, run, state, error, metrics, ...}], ...}``;
    ``index["failed"]`` lists the tasks that failed or were refused, ``index["pending"]`` those not run to
    the end because the driver was stopped (then :class:`efis_nb.runs.folder.RunInterrupted` is raised, after
    the index is written; run again to resume them).

    Raises
    ------
    RunLocked : another driver holds the collection folder
    RunInterrupted : stopped by SIGTERM / SIGINT (``exit_code`` 143 / 130), the index written
    """
    cc = config if isinstance(config, CollectionConfig) else load_collection_config(config, preset=preset)
    root = Path(out) if out is not None else Path("out") / cc.name
    root.mkdir(parents=True, exist_ok=True)
    with FolderLock(root, "collection folder"):      # one driver per collection folder
        return _drive(cc, root, scheduler=scheduler, workers=workers, client=client, progress=progress,
                      retries=retries)


class _StopRequest:
    """SIGTERM / SIGINT of the driver (main thread only): the first writes :data:`STOP_FILE` (the tasks
    poll it) and is remembered; a second one means "stop waiting"."""

    def __init__(self, root: Path):
        self.file = root / STOP_FILE
        self.signum: int | None = None
        self.count = 0
        self._previous: dict = {}

    def __enter__(self) -> _StopRequest:
        with contextlib.suppress(FileNotFoundError):
            self.file.unlink()                         # a request left by a driver that was killed
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGTERM, signal.SIGINT):
                self._previous[s] = signal.signal(s, self._handler)
        return self

    def _handler(self, signum, frame) -> None:
        self.count += 1
        if self.signum is None:
            self.signum = signum
            atomic_write(self.file, lambda f: f.write(signal.Signals(signum).name + "\n"), binary=False)

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        with contextlib.suppress(FileNotFoundError):
            self.file.unlink()


@contextlib.contextmanager
def _quiet_engine():
    """Dask's own log lines (nanny restarts, workers closing, a lost worker) off stderr while it runs: the
    outcome of every task is in the index and in the summary lines."""
    loggers = [logging.getLogger(n) for n in ("distributed", "distributed.nanny", "distributed.worker",
                                              "distributed.scheduler", "distributed.core")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


def _ignore_stop_signals() -> None:
    """In a worker of our own LocalCluster: leave SIGINT / SIGTERM to the driver. A Ctrl-C in a terminal
    reaches the whole process group, and a worker killed by it loses its task's steps since the last
    checkpoint; the driver asks the tasks to stop instead (:class:`_StopRequest`). A worker still exits when
    the driver goes away (Dask's workers watch their parent)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _worker_plugin():
    from distributed import WorkerPlugin

    class IgnoreStopSignals(WorkerPlugin):
        """:func:`_ignore_stop_signals` on every worker, restarted ones included."""
        name = "efis-nb-ignore-stop-signals"

        def setup(self, worker):
            _ignore_stop_signals()

    return IgnoreStopSignals()


def _drive(cc: CollectionConfig, root: Path, *, scheduler, workers, client, progress, retries) -> dict:
    """:func:`run_collection` within the folder's lock."""
    from distributed import Client
    from tqdm.auto import tqdm

    from efis_nb.runs.folder import RunInterrupted
    from efis_nb.util.device import progress_disabled

    entries = {t: {"name": t, "source": cc.canonical, "target": r["target"], "run": t, "state": "pending",
                   "error": None} for t, r in cc.tasks.items()}
    for t, msg in cc.refused.items():
        entries[t] = {"name": t, "source": cc.canonical, "target": t.split("_to_", 1)[1], "run": None,
                      "state": "refused", "error": msg}
    order = [t for t in (f"{_label(cc.canonical)}_to_{_label(s)}" for s in cc.shapes)]
    t_start = time.perf_counter()

    def write_index():
        index = {"format": _INDEX_FORMAT, "version": 1, "name": cc.name, "canonical": cc.canonical,
                 "config": str(cc.path) if cc.path else None, "wall_s": time.perf_counter() - t_start,
                 "tasks": [entries[t] for t in order],
                 "failed": [t for t in order if entries[t]["state"] not in ("done", "pending")],
                 "pending": [t for t in order if entries[t]["state"] == "pending"]}
        atomic_write(root / INDEX, lambda f: f.write(json.dumps(index, indent=2, default=str)), binary=False)
        return index

    write_index()
    own_client = own_cluster = None
    with _StopRequest(root) as stop, _quiet_engine():
        try:
            if client is None:
                if scheduler is not None:
                    own_client = client = Client(scheduler)
                else:
                    own_cluster = local_cluster(workers)
                    own_client = client = Client(own_cluster)
                    client.register_plugin(_worker_plugin())
            futures = {}
            for t, run in cc.tasks.items():
                fut = client.submit(_train_task, t, run, str(cc.base_dir), str((root / t).resolve()), 1,
                                    str(stop.file.resolve()), key=f"efis-{cc.name}-{t}-{time.time_ns()}",
                                    retries=retries, pure=False)
                futures[fut] = t
            bar = tqdm(total=len(order), desc=f"collection {cc.name}", unit="flow",
                       disable=(not progress) or progress_disabled())
            bar.update(len(cc.refused))
            remaining, deadline = set(futures), None
            while remaining:
                finished = [f for f in remaining if f.done()]
                for fut in finished:
                    remaining.discard(fut)
                    t = futures[fut]
                    try:
                        entries[t] = fut.result()
                    except Exception as e:   # KilledWorker after too many deaths, a lost scheduler...
                        entries[t] = {**entries[t], "state": "failed", "error": f"{type(e).__name__}: {e}",
                                      **_run_summary(root / t)}
                    bar.update(1)
                    bar.set_postfix(done=sum(e["state"] == "done" for e in entries.values()),
                                    failed=sum(e["state"] in ("failed", "refused") for e in entries.values()))
                    write_index()
                if stop.signum is not None:
                    if deadline is None:   # the tasks see the request within a step; the queued ones do not start
                        deadline = time.monotonic() + STOP_GRACE_S
                        bar.clear()
                        print(f"{cc.name}: stopping on {signal.Signals(stop.signum).name}: the running flows save "
                              f"their checkpoints (at most {STOP_GRACE_S:g} s; a second signal stops at once)",
                              file=sys.stderr, flush=True)
                    if stop.count > 1 or time.monotonic() > deadline:
                        break
                if not finished:
                    time.sleep(0.05)
            bar.close()
        finally:
            if own_client is not None:
                own_client.close()
            if own_cluster is not None:
                own_cluster.close()
    index = write_index()
    for t in order:
        e = entries[t]
        summary = [ln for ln in (e.get("log") or "").splitlines() if " steps in " in ln or "complete" in ln]
        detail = e["error"] or (summary[-1].split(": ", 1)[-1] if summary else "")
        if e["state"] == "pending" and stop.signum is not None:
            step = e.get("stopped_at_step")
            detail = "not started" if step is None else f"stopped at step {step}, checkpoint saved"
        print(f"{cc.name}: {t}: {e['state']}" + (f" ({detail})" if detail else ""))
    n_done = sum(entries[t]["state"] == "done" for t in order)
    if stop.signum is not None:
        name = signal.Signals(stop.signum).name
        print(f"{cc.name}: stopped by {name}: {n_done} of {len(order)} flows done, {len(index['pending'])} "
              f"pending; run the same command to resume (index {root / INDEX})")
        raise RunInterrupted(f"{cc.name}: stopped by {name}", 128 + int(stop.signum))
    print(f"{cc.name}: {n_done} of {len(order)} flows done; index {root / INDEX}")
    return index


# ------------------------------------------------------------------------------------------------ loading
def _index_path(path) -> Path:
    p = Path(path)
    p = p / INDEX if p.is_dir() else p
    if not p.is_file():
        raise FileNotFoundError(f"collection index not found: {p} (written by 'python -m efis_nb collection')")
    return p


def read_index(path) -> dict:
    """The index of a collection folder (or its ``index.json``), checked."""
    p = _index_path(path)
    try:
        index = json.loads(p.read_text())
    except ValueError as e:
        raise ValueError(f"{p} is not a collection index (invalid JSON: {e})") from e
    if not isinstance(index, dict) or index.get("format") != _INDEX_FORMAT:
        raise ValueError(f"{p} is not a collection index: expected format tag {_INDEX_FORMAT!r}")
    _check_tasks(index.get("tasks"), p)
    return index


def _check_tasks(tasks, p: Path) -> None:
    """The index's task entries: dicts with a ``target`` and a ``state``, whose ``run`` is None (nothing
    was made) or one safe folder name inside the collection folder (:func:`efis_nb.runs.folder.safe_name`:
    no ``..``, ``/``, absolute or hidden paths), as written by :func:`run_collection`."""
    from efis_nb.runs.folder import safe_name
    if not isinstance(tasks, list):
        raise ValueError(f"{p} is not a collection index: expected a list of tasks, given "
                         f"{type(tasks).__name__}")
    for i, e in enumerate(tasks):
        if not isinstance(e, dict) or not isinstance(e.get("target"), str) or not isinstance(e.get("state"), str):
            raise ValueError(f"{p}: task {i}: expected an entry with a 'target' and a 'state', given {e!r:.200}")
        if e.get("run") is None and e["state"] == "done":
            raise ValueError(f"{p}: task {i} ({e['target']!r}): expected the run folder of a done flow, given none")
        if e.get("run") is not None:
            safe_name(e["run"], f"{p}: task {i} ({e['target']!r}): run (a folder inside the collection folder)")


class Collection:
    """The trained flows of a collection, for composing any pair (Sec. 7).

    >>> col = load_collection("out/genus0")                     # doctest: +SKIP
    >>> field = col.field("rounded_box", "blob", mode="meanw")   # doctest: +SKIP
    """

    def __init__(self, path):
        self.index_path = _index_path(path)
        self.root = self.index_path.parent
        self.index = read_index(self.index_path)
        self.tasks = {e["target"]: e for e in self.index["tasks"]}
        self._flows, self._shapes = {}, {}

    @property
    def names(self) -> list:
        """The shapes whose flow is done (targets as given in the config)."""
        return [s for s, e in self.tasks.items() if e["state"] == "done"]

    def _entry(self, name: str) -> dict:
        if name not in self.tasks:
            raise KeyError(f"{name!r} is not in this collection; shapes: {list(self.tasks)}")
        e = self.tasks[name]
        if e["state"] != "done":
            raise ValueError(f"the flow to {name!r} is not trained (state {e['state']}: {e['error']})")
        return e

    def run_dir(self, name: str) -> Path:
        return self.root / self._entry(name)["run"]

    def flow(self, name: str):
        """The best weights of the flow canonical -> ``name`` (an EFISFlow, eval mode)."""
        if name not in self._flows:
            from efis_nb.training.checkpoint import load_flow
            self._flows[name] = load_flow(self.run_dir(name) / "checkpoint.pt").eval().requires_grad_(False)
        return self._flows[name]

    def shape(self, name: str):
        """The target Shape of the flow to ``name``, as its flow saw it (rescaled when its run equalised volumes)."""
        if name not in self._shapes:
            from efis_nb.morphing.task import apply_volume_scale
            from efis_nb.runs.config import RunConfig, read_yaml
            from efis_nb.surfaces.spec import load_shape
            run = self.run_dir(name)
            rc = RunConfig.from_dict(read_yaml(run / "config.yaml"), base_dir=run, where=str(run / "config.yaml"))
            shape = load_shape(rc.shape_args()[1], sdf=rc.sdf, preset=rc.preset)
            vs = self._entry(name).get("volume_scale")
            if vs and vs.get("scaled") == 1:       # the canonical source's scale is handled by canonical_alpha
                shape = apply_volume_scale(None, shape, vs)[1]
            self._shapes[name] = shape
        return self._shapes[name]

    def pair(self, a: str, b: str, **kwargs):
        """chi_{a->b} (:func:`efis_nb.morphing.fields.compose_pairwise`), alpha from the two runs' volume scales."""
        from efis_nb.morphing.fields import canonical_alpha, compose_pairwise
        alpha = canonical_alpha(self._entry(a).get("volume_scale"), self._entry(b).get("volume_scale"))
        return compose_pairwise(self.flow(a), self.flow(b), alpha=alpha, **kwargs)

    def field(self, a: str, b: str, mode: str = "meanw", **kwargs):
        """The composed morph a (t = 0) -> b (t = 1) as a space-time field (modes forw / backw / meanw)."""
        return self.pair(a, b, **kwargs).field(self.shape(a).implicit, self.shape(b).implicit, mode=mode)

    def table(self) -> list:
        """One row per task: name, state, Chamfer at t = 1, training time, error."""
        rows = []
        for e in self.index["tasks"]:
            m = e.get("metrics") or {}
            ch = (m.get("forw_t1_vs_target") or {}).get("chamfer")
            rows.append({"shape": e["target"], "state": e["state"], "chamfer_t1": ch,
                         "training_time_s": m.get("training_time_s"), "error": e["error"]})
        return rows


def load_collection(path) -> Collection:
    """A :class:`Collection` from a collection folder or its ``index.json``."""
    return Collection(path)


def reconstruct_collection(path, **kwargs) -> list:
    """:func:`efis_nb.runs.jobs.reconstruct_run` for every done flow of a collection; returns the paths written."""
    from efis_nb.runs.jobs import reconstruct_run
    col = load_collection(path)
    paths = []
    for name in col.names:
        paths += reconstruct_run(col.run_dir(name), **kwargs)
    return paths
