"""Run folders: where a headless run writes, how it resumes, what it may delete, and its reports.

The CLI (``python -m efis_nb morph / edit / reconstruct``) and the notebooks share this module. A morph
(:func:`run_morph`) and a thin-shell edit (:func:`run_edit`, Sec. 8) are trained into run folders by the
same code (:func:`_train_in_folder`), with the same guarantees; they differ in their Trainer, their meshes
and their metrics (:func:`_reconstruct` / :func:`_metrics` and :func:`_reconstruct_edit` /
:func:`_edit_metrics`), and :func:`reconstruct_run` tells them apart by their config.yaml.

A run folder ``RUN`` (``--out``, default ``out/<config name>``) holds

* ``manifest.json``   the files this package wrote there (relative paths). Only those are ever deleted
  (``--force``, a run replaced after it diverged, a run that failed before training), never a file
  that merely shares a name with ours, and never through a symbolic link;
* ``config.yaml``     the resolved run config (:meth:`efis_nb.config.RunConfig.resolved`);
* ``checkpoint.pt``   the training state, written every ``train.checkpoint_every_s`` seconds (and every
  ``train.checkpoint_every`` steps when set), at the end, on Ctrl-C, on SIGTERM and on divergence;
* ``sdf_source.pt`` / ``sdf_target.pt``  the fitted SDFs (grid or SIREN) of mesh-file shapes (an edit has
  only its ``sdf_source.pt``), the run's
  own record: ``reconstruct`` meshes with them and never refits, whatever the fit cache holds;
* ``meshes/<mode>_t<t>.ply`` (an edit: ``meshes/edit_t<t>.ply``, the edited shape S~_t) and
  ``metrics.json`` after training (see :func:`reconstruct_run`);
* ``.efis_nb.lock``   while a process works in the folder: an exclusive lock (``fcntl.flock``) and that
  process's pid. A second process gets :class:`RunLocked` ("locked by pid N"); the lock of a process
  that died is taken over, with a message.

What happens to an existing folder (:meth:`RunFolder.prepare`): the same config resumes from its
checkpoint, or is reported as complete (re-meshed when meshes or metrics are missing); a different
config is refused (``--force`` replaces it), except that a run that diverged is replaced by a changed
config; the same config of a diverged run is refused rather than diverging again. A folder that is not
a run folder is refused unless ``force``, and then our outputs must not collide with its files.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import re
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from efis_nb._atomic import atomic_write

__all__ = ["run_morph", "run_edit", "reconstruct_run", "RunFolder", "RunError", "RunFolderError", "RunLocked",
           "RunInterrupted", "safe_name", "grid_memory_bytes", "available_memory_bytes", "MANIFEST", "LOCK"]

MANIFEST = "manifest.json"
LOCK = ".efis_nb.lock"
_MANIFEST_FORMAT = "efis_nb.run"
#: The files a morph run writes besides meshes/ (claimed in the manifest before they are written).
_OUTPUTS = ("config.yaml", "checkpoint.pt", "sdf_source.pt", "sdf_target.pt", "metrics.json", "sdf_fit.json",
            "filmstrip.png")
#: The same for an edit run (one shape, so one fitted SDF at most).
_EDIT_OUTPUTS = ("config.yaml", "checkpoint.pt", "sdf_source.pt", "metrics.json", "sdf_fit.json", "filmstrip.png")
#: Surface samples (seeded) of S at which metrics.json evaluates an edit's energies at t = 1.
EDIT_ENERGY_SAMPLES = 4000
_NAME = re.compile(r"\w[\w .+-]*")


class RunError(RuntimeError):
    """An expected error of a run (bad folder, locked, diverged...): the CLI prints it as one line."""


class RunFolderError(RunError):
    """The output folder holds something else than this run, or something we must not touch."""


class RunLocked(RunFolderError):
    """Another live process holds the run folder's lock."""


class RunInterrupted(KeyboardInterrupt):
    """Training stopped by Ctrl-C (exit status 130) or SIGTERM (143) after saving the checkpoint."""

    def __init__(self, message: str, exit_code: int = 130):
        super().__init__(message)
        self.exit_code = exit_code


def safe_name(name, what: str = "name") -> str:
    """``name`` if it is one safe path component (letters, digits, spaces, ``_ . + -``; starting with a
    letter, digit or ``_``), else ValueError: a run or shape name never points outside its parent folder
    (no ``/``, no ``..``, not absolute, not empty, not hidden)."""
    if not isinstance(name, str) or not _NAME.fullmatch(name) or name != name.strip():
        raise ValueError(f"{what} must be a single file name of letters, digits, spaces, '_', '.', '+' or "
                         f"'-' starting with a letter, digit or '_' (no '/', no '..', not absolute, not "
                         f"empty), got {name!r}")
    return name


# ---------------------------------------------------------------------------------------------------- memory
def grid_memory_bytes(res: int, dim: int) -> int:
    """Estimated peak memory of meshing one frame on a ``res``^dim grid: the float64 values (8 B per
    node) and marching cubes' work arrays (about as much again)."""
    return 16 * int(res) ** int(dim)


def available_memory_bytes() -> int | None:
    """Memory available to a new allocation (``MemAvailable`` of /proc/meminfo, else the free physical
    pages), or None when unknown."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    with contextlib.suppress(AttributeError, OSError, ValueError):
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    return None


def check_grid(res: int, dim: int, allow_large: bool = False, where: str = "reconstruction.res") -> None:
    """Refuse a meshing grid whose estimated memory exceeds what the machine has (unless ``allow_large``)."""
    need, have = grid_memory_bytes(res, dim), available_memory_bytes()
    if allow_large or have is None or need <= have:
        return
    lower = int((have / 16) ** (1 / dim))
    raise RunError(f"{where} = {res} needs about {need / 2**30:.1f} GiB to mesh one {dim}D frame "
                   f"({res}^{dim} grid nodes), but only {have / 2**30:.1f} GiB is available: use a res of "
                   f"at most {lower}, or pass --allow-large-grid to try anyway")


# ---------------------------------------------------------------------------------------------------- folder
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class RunFolder:
    """A run folder: create it, lock it, and write, resume and delete only what it lists as ours.

    Use as a context manager (``with RunFolder(path) as run:``), which takes the lock, or call
    :meth:`open` / :meth:`release`.
    """

    def __init__(self, path, *, create: bool = True):
        self.path = Path(path)
        self.create = create
        self.created = False          # this process made the folder (so may remove it when unused)
        self._lock_fd: int | None = None
        self.files: list[str] = []

    # ------------------------------------------------------------------ lock
    def open(self) -> RunFolder:
        if self.path.exists() and not self.path.is_dir():
            raise RunFolderError(f"{self.path} exists and is not a folder")
        if not self.path.exists():
            if not self.create:
                raise FileNotFoundError(f"run folder not found: {self.path}")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            try:
                self.path.mkdir()
                self.created = True
            except FileExistsError:
                pass
        self._lock()
        try:
            self.files = self._read_manifest() or []
        except BaseException:
            self.release()
            raise
        return self

    def __enter__(self) -> RunFolder:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.release()

    def _lock(self) -> None:
        import fcntl
        path = self.path / LOCK
        if path.is_symlink():
            raise RunFolderError(f"{path} is a symbolic link; remove it (efis_nb never writes through links)")
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = ""
                for _ in range(100):   # the holder writes its pid right after locking
                    holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
                    if holder:
                        break
                    time.sleep(0.01)
                os.close(fd)
                holder = holder or "?"
                raise RunLocked(f"{self.path} is locked by pid {holder}, another efis_nb process working "
                                "in this run folder; wait for it to finish (or stop it), or choose another "
                                "--out") from None
            try:   # the file we locked must still be the one at the path (a releaser may have removed it)
                same = os.path.samestat(os.fstat(fd), os.stat(path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = os.read(fd, 64).decode(errors="replace").strip()
        if old.isdigit() and int(old) != os.getpid():
            alive = _pid_alive(int(old))
            print(f"{self.path}: took over the lock of pid {old}, "
                  f"{'which no longer holds it' if alive else 'which is no longer running'}", file=sys.stderr)
        os.lseek(fd, 0, os.SEEK_SET)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    def release(self) -> None:
        """Remove the lock file and unlock (idempotent)."""
        if self._lock_fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path / LOCK)
        os.close(self._lock_fd)
        self._lock_fd = None

    # ------------------------------------------------------------------ manifest
    def _read_manifest(self) -> list[str] | None:
        p = self.path / MANIFEST
        if not p.exists() and not p.is_symlink():
            return None
        if p.is_symlink() or not p.is_file():
            raise RunFolderError(f"{p} is not a regular file; this is not a run folder efis_nb can use")
        try:
            data = json.loads(p.read_text())
            files = data["files"]
            if data.get("format") != _MANIFEST_FORMAT or not all(isinstance(f, str) for f in files):
                raise ValueError("unexpected content")
        except (ValueError, KeyError, TypeError) as e:
            raise RunFolderError(f"{p} is damaged ({e}); move the folder away or choose another --out") from e
        return [f for f in files if self._inside(f)]

    def _inside(self, rel: str) -> bool:
        parts = Path(rel).parts
        return bool(parts) and not Path(rel).is_absolute() and ".." not in parts

    def is_run(self) -> bool:
        return (self.path / MANIFEST).is_file()

    def _write_manifest(self) -> None:
        data = {"format": _MANIFEST_FORMAT, "version": 1, "files": self.files}
        atomic_write(self.path / MANIFEST, lambda f: f.write(json.dumps(data, indent=1) + "\n"), binary=False)

    def _no_links(self, rel: str) -> Path:
        """``RUN/rel``, checking that no component inside the run folder is a symbolic link."""
        p = self.path
        for part in Path(rel).parts:
            p = p / part
            if p.is_symlink():
                raise RunFolderError(f"{p} is a symbolic link; efis_nb writes only inside the run folder and "
                                     "never through links: remove the link or choose another --out")
        return p

    def claim(self, rel: str, *, folder: bool = False) -> Path:
        """Record ``rel`` (a file, or with ``folder`` a directory, created here) as ours, before writing it.

        Refuses a path through a symbolic link, and an existing file that is not ours."""
        if not self._inside(rel):
            raise ValueError(f"run outputs are relative paths inside the run folder, got {rel!r}")
        p = self._no_links(rel)
        entry = rel.rstrip("/") + ("/" if folder else "")
        if folder:
            if p.exists() and not p.is_dir():
                raise RunFolderError(f"{p} exists and is not a folder; move it away or choose another --out")
            if not p.exists():
                if entry not in self.files:
                    self.files.append(entry)
                    self._write_manifest()
                p.mkdir(parents=True, exist_ok=True)
            return p
        if entry not in self.files:
            if p.exists():
                raise RunFolderError(f"{p} exists and was not written by this run (it is not in "
                                     f"{MANIFEST}); efis_nb will not overwrite it: move it away or choose "
                                     "another --out")
            self.files.append(entry)
            self._write_manifest()
        return p

    def owns(self, rel: str) -> bool:
        return rel in self.files

    def clean_tmp(self) -> list[Path]:
        """Remove orphan temporary files of our killed atomic writes (``.NAME.*.tmp`` next to our files)."""
        removed = []
        for rel in [*self.files, MANIFEST]:
            if rel.endswith("/"):
                continue
            p = self.path / rel
            try:
                parent = self._no_links(str(Path(rel).parent)) if Path(rel).parent != Path(".") else self.path
            except RunFolderError:
                continue
            if not parent.is_dir():
                continue
            for tmp in parent.glob(f".{glob_escape(p.name)}.*.tmp"):
                if tmp.is_file() and not tmp.is_symlink():
                    tmp.unlink()
                    removed.append(tmp)
        return removed

    def clear(self) -> None:
        """Delete the files and (empty) folders this run wrote, nothing else, never through links."""
        self.clean_tmp()
        for rel in sorted(self.files, key=lambda r: (r.endswith("/"), -len(Path(r).parts))):
            try:
                p = self._no_links(rel.rstrip("/"))
            except RunFolderError:
                continue
            if rel.endswith("/"):
                with contextlib.suppress(OSError):
                    if p.is_dir():
                        p.rmdir()            # only if empty: a user's file in it keeps it
            elif p.is_file():
                p.unlink()
        self.files = []
        self._write_manifest()

    def discard(self) -> None:
        """Undo a run that failed before training: our files, the manifest, and the folder if we made it."""
        self.clear()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path / MANIFEST)
        self.release()
        if self.created:
            with contextlib.suppress(OSError):
                self.path.rmdir()

    # ------------------------------------------------------------------ state
    def prepare(self, resolved: dict, force: bool = False) -> str:
        """Decide what a morph or edit run does here: ``"new"``, ``"resume"``, ``"remesh"`` or ``"done"``.

        ``"new"`` clears what an earlier run of ours left (under ``force``, after a divergence replaced by
        a changed config). Raises :class:`RunFolderError` for a folder that holds a different run or
        foreign files in our way, and for the unchanged config of a run that diverged.
        """
        from efis_nb.checkpoint import load_checkpoint
        from efis_nb.config import read_yaml

        others = [p.name for p in self.path.iterdir() if p.name != LOCK]
        if not self.is_run():
            if others and not force:
                raise RunFolderError(f"{self.path} exists, is not empty and is not an efis_nb run folder (no "
                                     f"{MANIFEST}). Choose another --out, or pass --force to write into it "
                                     "(files that are not ours are never touched)")
            self._check_no_collisions(resolved)
            self._write_manifest()
            return "new"
        self.clean_tmp()
        cfg_file, ckpt_path = self.path / "config.yaml", self.path / "checkpoint.pt"
        existing = None
        if self.owns("config.yaml") and cfg_file.is_file():
            try:
                existing = read_yaml(cfg_file)
            except Exception as e:   # yaml errors, unsafe tags, unreadable file
                if not force:
                    raise RunFolderError(f"{cfg_file} is not a valid run config ({type(e).__name__}: "
                                         f"{str(e).splitlines()[0][:200]}); pass --force to start this run "
                                         "again from scratch") from e
        ckpt = None
        if existing is not None and self.owns("checkpoint.pt") and ckpt_path.is_file():
            try:
                ckpt = load_checkpoint(ckpt_path)
            except ValueError as e:
                if not force:
                    raise RunFolderError(f"{e}; pass --force to train this run again from scratch") from e
        diverged = ckpt is not None and str(ckpt["stop_reason"] or "").startswith("diverged")
        if existing is None or force:
            return self._fresh(resolved)
        if existing != resolved:
            if diverged:
                print(f"{self.path}: replacing a run that diverged (at step {ckpt['step']}) with the changed "
                      "config", file=sys.stderr)
                return self._fresh(resolved)
            diff = _differences(existing, resolved)
            raise RunFolderError(
                f"{self.path} holds a different run (config.yaml differs in {'; '.join(diff[:6])}"
                f"{'; ...' if len(diff) > 6 else ''}). Choose another --out, or pass --force to overwrite it")
        if ckpt is None:
            return "new"
        if diverged:
            raise RunFolderError(f"{self.path}: this run diverged ({ckpt['stop_reason']}); the same config "
                                 "would diverge again. Change the config (e.g. a lower train.lr) and rerun, "
                                 "or pass --force to train it again from scratch")
        if ckpt["step"] < resolved["train"]["steps"]:
            return "resume"
        _, meshes = _planned_outputs(resolved)
        if all((self.path / m).is_file() for m in [*meshes, "metrics.json"]):
            return "done"
        return "remesh"

    def _fresh(self, resolved) -> str:
        self._check_no_collisions(resolved)    # before deleting anything: a refusal leaves all as it was
        self.clear()
        return "new"

    def _check_no_collisions(self, resolved) -> None:
        """Before training: none of our outputs may land on a file that is not ours, or go through a link."""
        files, meshes = _planned_outputs(resolved)
        for rel in [*files, *meshes]:
            p = self._no_links(rel)
            if rel not in self.files and (p.exists() or p.is_symlink()):
                raise RunFolderError(f"{p} exists and was not written by an efis_nb run (it is not in "
                                     f"{MANIFEST}); efis_nb will not overwrite it: move it away or choose "
                                     "another --out")


def _planned_outputs(resolved: dict) -> tuple[list[str], list[str]]:
    """The files (besides meshes/) and the meshes a run of this resolved config writes: a morph's
    ``meshes/<mode>_t<t>.ply`` for its modes, an edit's ``meshes/edit_t<t>.ply``."""
    from efis_nb.config import is_edit_config
    rec = resolved["reconstruction"]
    if is_edit_config(resolved):
        return list(_EDIT_OUTPUTS), [f"meshes/edit_t{t:.2f}.ply" for t in rec["times"]]
    return list(_OUTPUTS), [f"meshes/{m}_t{t:.2f}.ply" for m in rec["modes"] for t in rec["times"]]


def glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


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
    from efis_nb.config import RunConfig, load_run_config
    from efis_nb.train import build_morph_trainer

    rc = config if isinstance(config, RunConfig) else load_run_config(config)
    if preset is not None:
        rc = rc.with_preset(preset)
    name = safe_name(rc.name, f"{rc.path or 'run config'}: name (the run folder's name under out/)")
    run_dir = Path(out) if out is not None else Path("out") / name
    resolved = rc.resolved()
    check_grid(rc.reconstruction.res, rc.dim, allow_large_grid)
    from efis_nb.train import check_shapes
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


def _train_in_folder(run_dir: Path, resolved: dict, *, force: bool, build, claims, allow_large_grid: bool) -> Path:
    """What a morph and an edit run share: lock and prepare the folder (:meth:`RunFolder.prepare`), write
    the resolved config, ``build(run)`` the Trainer (checkpoint at ``RUN/checkpoint.pt``), resume it, fit
    it, turn Ctrl-C / SIGTERM into :class:`RunInterrupted` and divergence into :class:`RunError`, then
    mesh the run and write its metrics (:func:`reconstruct_run`). ``claims``: the files the build may
    write. A run that fails before training leaves nothing behind."""
    from efis_nb.config import save_run_config
    from efis_nb.device import progress_disabled
    from efis_nb.train import TrainingDiverged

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
            return run_dir
        if state == "remesh":
            print(f"{run_dir}: this run is complete but its meshes or metrics are missing; meshing it again")
            paths = reconstruct_run(run_dir, write_metrics=True, allow_large_grid=allow_large_grid, _run=run)
            print(f"{run_dir}: wrote {len(paths)} meshes into {run_dir / 'meshes'}, filmstrip.png and metrics.json")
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
        try:
            result = trainer.fit()
        except TrainingDiverged as e:
            raise RunError(f"{run_dir}: {e} The checkpoint ({ckpt_path}, marked diverged) keeps the best "
                           f"weights. Change the config (e.g. train.lr, now {lr:g}) and rerun, or "
                           "pass --force to start again") from e
        if progress_disabled():   # otherwise the trainer has printed it under its progress bar
            print(f"{run_dir}: {trainer.summary}")
        if result.interrupted or trainer.terminated_by is not None:
            by_term = trainer.terminated_by is not None
            how = "stopped by SIGTERM" if by_term else "interrupted"
            print(f"{run_dir}: {how} at step {trainer.step} of {steps}; the checkpoint is saved, "
                  "run the same command to resume")
            raise RunInterrupted(f"{run_dir}: {how}", 143 if by_term else 130)
        paths = reconstruct_run(run_dir, write_metrics=True, allow_large_grid=allow_large_grid, _run=run)
        print(f"{run_dir}: wrote {len(paths)} meshes into {run_dir / 'meshes'}, filmstrip.png and metrics.json")
    return run_dir


# ---------------------------------------------------------------------------------------------------- edit
def run_edit(config, out=None, *, preset: str | None = None, force: bool = False,
             allow_large_grid: bool = False) -> Path:
    """Train (or resume) the thin-shell edit of ``config`` (a YAML edit config or an
    :class:`~efis_nb.config.EditRunConfig`) into ``out`` (default ``out/<name>``), as :func:`run_morph`
    does for a morph: the same folder guarantees (manifest, lock, resume, ``force``, nothing left behind
    by a run that fails before training) and errors.

    Training is :func:`efis_nb.edit.build_edit_trainer`'s (Sec. 8, App. C). Writes ``config.yaml``,
    ``checkpoint.pt``, ``sdf_source.pt`` (mesh files: the run's fitted SDF), ``meshes/edit_t<t>.ply``
    (the edited shape S~_t = {g(phi((x, t), -t)) = 0} at the reconstruction times), ``metrics.json``
    (:func:`reconstruct_run`) and ``filmstrip.png``. Handles off the surface (|g(x0)| > 0.02) are
    reported on stderr (``RUN: warning: ...``), as :class:`efis_nb.edit.EditWarning`, and in metrics.json.
    """
    from efis_nb.config import EditRunConfig, load_edit_config
    from efis_nb.edit import EditWarning, build_edit_trainer

    ec = config if isinstance(config, EditRunConfig) else load_edit_config(config)
    if preset is not None:
        ec = ec.with_preset(preset)
    name = safe_name(ec.name, f"{ec.path or 'edit config'}: name (the run folder's name under out/)")
    run_dir = Path(out) if out is not None else Path("out") / name
    resolved = ec.resolved()
    check_grid(ec.reconstruction.res, 3, allow_large_grid)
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


def _check_mesh_shape(spec, sdf: dict) -> None:
    """Load and check the mesh of a mesh-file or prepared shape (ValueError / OSError when unusable)."""
    from efis_nb.train import _check_sdf_options, _source_mesh, shape_identity
    ident = shape_identity(spec)
    if "path" in ident or "prepared" in ident:
        _check_sdf_options(dict(sdf))
        _source_mesh(ident, dict(sdf))




# ---------------------------------------------------------------------------------------------------- reconstruct
def reconstruct_run(run_dir, *, modes=None, times=None, res: int | None = None, bound: float | None = None,
                    write_metrics: bool = False, allow_large_grid: bool = False, _run=None) -> list[Path]:
    """Mesh a trained run folder: ``meshes/<mode>_t<t:.2f>.ply`` for every mode and time (an edit run:
    ``meshes/edit_t<t:.2f>.ply``, the edited shape; ``modes`` does not apply).

    Defaults come from the run's ``config.yaml`` reconstruction section. With ``write_metrics`` also
    writes ``metrics.json``. Takes the run folder's lock; refuses a grid larger than the memory
    available (unless ``allow_large_grid``). Returns the paths written.
    """
    from efis_nb.config import EditRunConfig, ReconstructionConfig, RunConfig, is_edit_config, read_yaml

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

    from efis_nb import fields
    from efis_nb.checkpoint import load_checkpoint, load_flow
    from efis_nb.config import MODES
    from efis_nb.device import default_device

    run_dir, ckpt_path = run.path, run.path / "checkpoint.pt"
    device = torch.device(rc.train.device) if rc.train.device else default_device()
    flow = load_flow(ckpt_path, map_location=device).eval()
    source, target = rc.shape_args()
    s0 = _run_shape(source, rc.sdf, run_dir / "sdf_source.pt")
    s1 = _run_shape(target, rc.sdf, run_dir / "sdf_target.pt")
    g0, g1 = s0.implicit.to(device), s1.implicit.to(device)
    run.claim("meshes", folder=True)
    written, frames, topology = [], {}, {}
    metric_times = sorted(set(rec.times) | {0.0, 1.0}) if write_metrics else rec.times
    for mode in MODES:
        wanted = mode in rec.modes
        if not wanted and not (write_metrics and mode in ("forw", "backw")):
            continue
        field = fields.MorphField(flow, g0, g1, mode)
        ts = metric_times if wanted else [1.0 if mode == "forw" else 0.0]
        with torch.no_grad():
            if rc.dim == 3:
                frames[mode], topo = _mesh_frames(field, ts, rec, check=write_metrics and wanted)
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
    _write_filmstrip(frames, rec, rc.dim, flow, g0, g1, run.claim("filmstrip.png"))
    if write_metrics:
        ckpt = load_checkpoint(ckpt_path)
        metrics = _metrics(rc, rec, flow, s0, s1, frames, ckpt, topology)
        metrics["sdf_fit"] = {"source": s0.fit_report, "target": s1.fit_report}
        _write_json(metrics, run.claim("metrics.json"))
        if s0.fit_report or s1.fit_report:
            _write_json(metrics["sdf_fit"], run.claim("sdf_fit.json"))
    return written


def _reconstruct_edit(run: RunFolder, ec, rec, write_metrics: bool) -> list[Path]:
    """:func:`reconstruct_run` of an edit run: S~_t = {g~_t = 0}, g~_t(x) = g(phi((x, t), -t))
    (:class:`efis_nb.edit.EditField`) at ``rec.times``; with ``write_metrics`` also at t = 0 and 1, with the
    topology of every frame, and metrics.json (:func:`_edit_metrics`)."""
    import torch

    from efis_nb.checkpoint import load_checkpoint, load_flow
    from efis_nb.device import default_device
    from efis_nb.edit import EditField
    from efis_nb.train import _implicit_on

    run_dir, ckpt_path = run.path, run.path / "checkpoint.pt"
    device = torch.device(ec.train.device) if ec.train.device else default_device()
    flow = load_flow(ckpt_path, map_location=device).eval()
    shape = _run_shape(ec.shape_arg(), ec.sdf, run_dir / "sdf_source.pt")
    g = _implicit_on(shape.implicit, device)   # a built-in shape's implicit is shared: never moved in place
    run.claim("meshes", folder=True)
    times = sorted(set(rec.times) | {0.0, 1.0}) if write_metrics else rec.times
    with torch.no_grad():
        frames, topology = _mesh_frames(EditField(flow, g), times, rec, check=write_metrics)
    written = []
    for t in rec.times:
        path = run.claim(f"meshes/edit_t{t:.2f}.ply")
        _write_frame(frames[t], path, 3)
        written.append(path)
    ref = next(flow.parameters())
    with torch.no_grad():   # the handles carried along, phi((x0, 0), t), drawn in each panel
        x0 = torch.as_tensor(ec.handles, dtype=ref.dtype, device=ref.device)
        moved = [flow(x0, 0.0, float(t)).cpu().numpy() for t in rec.times]
    from efis_nb import viz3d
    fig = viz3d.show_meshes([frames[t] for t in rec.times], [f"edit, t = {t:.2f}" for t in rec.times],
                            bound=rec.bound, points=moved)
    _save_figure(fig, run.claim("filmstrip.png"))
    if write_metrics:
        metrics = _edit_metrics(ec, rec, flow, shape, frames, topology, load_checkpoint(ckpt_path))
        _write_json(metrics, run.claim("metrics.json"))
        if shape.fit_report:
            _write_json(metrics["sdf_fit"], run.claim("sdf_fit.json"))
    return written


def _run_shape(spec, sdf: dict, sdf_file: Path):
    """The Shape a run trained on: built-in and prepared shapes as they are; a mesh file's mesh (cleaned,
    repaired as the config says, normalised) with the run's own fitted g from ``sdf_file`` (never refitted,
    whatever the fit cache holds)."""
    from efis_nb import fitting, mesh_io, shapes
    from efis_nb.train import _source_mesh, load_shape, shape_identity
    ident = shape_identity(spec)
    if "path" not in ident:
        return load_shape(spec, sdf=sdf)
    if not sdf_file.is_file():
        raise RunFolderError(f"{sdf_file} is missing: the run's fitted SDF of {ident['path']} (written when it "
                             "trained); without it the meshes would not be of the implicit the flow was trained "
                             "on. Train the run again (--force)")
    g, fit = fitting.load_sdf(sdf_file)
    mesh, report, _ = _source_mesh(ident, dict(sdf or {}))
    normalised, _ = mesh_io.normalise(mesh)
    path = Path(ident["path"])
    return shapes.Shape(name=path.stem, dim=3, implicit=g, mesh=normalised, genus=report.genus,
                        description=f"mesh file {path} ({fit['method']} SDF of the run)", fit_report=fit)


def _mesh_frames(field, times, rec, check: bool):
    """3D frames of ``field`` at ``times`` (marching cubes at ``rec.res``) and, with ``check``, the topology
    of each (:func:`efis_nb.metrics.field_topology` from the same grid, refined ``rec.topology_refine``
    times in a narrow band, small pieces checked 8x finer)."""
    from tqdm.auto import tqdm

    from efis_nb import meshing, metrics
    from efis_nb.device import progress_disabled
    frames, topology = {}, {}
    for t in tqdm(list(times), desc="meshing" + (" + topology" if check else ""), unit="frame", leave=False,
                  disable=progress_disabled()):
        at = field.at(float(t))
        grid = meshing.evaluate_grid(at, rec.res, rec.bound, progress=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")       # an empty frame is reported in metrics.json
            frames[t] = meshing.extract_mesh(grid, bound=rec.bound, allow_empty=True)
        if check:
            topology[t] = metrics.field_topology(at, grid, bound=rec.bound, refine=rec.topology_refine)
    return frames, topology


def _write_filmstrip(frames, rec, dim, flow, g0, g1, path: Path) -> None:
    """One PNG of the first reconstruction mode at the reconstruction times (3D: the meshes made)."""
    from efis_nb import fields, viz2d, viz3d
    mode = rec.modes[0]
    if dim == 3:
        fig = viz3d.show_meshes([frames[mode][t] for t in rec.times], [f"{mode}, t = {t:.2f}" for t in rec.times],
                                bound=rec.bound)
    else:
        fig = viz2d.filmstrip(fields.MorphField(flow, g0, g1, mode), rec.times, res=rec.res, bound=rec.bound)
    _save_figure(fig, path)


def _save_figure(fig, path: Path) -> None:
    import matplotlib.pyplot as plt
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


# ---------------------------------------------------------------------------------------------------- reports
def _surface_points(shape) -> np.ndarray:
    """Points of a shape's explicit surface (3D: the mesh, sampled by the metrics; 2D: the contours)."""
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
    """3D: components with the genus of each; 2D: (solid regions, holes) from the orientation of closed contours."""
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


def _metrics(rc, rec, flow, s0, s1, frames, ckpt, topology=None) -> dict:
    from efis_nb import metrics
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
        "chamfer_definition": "metrics.chamfer_distance: mean squared nearest distance, both ways summed",
        "forw_t1_vs_target": _distances(frames["forw"][1.0], s1, rc.dim),
        "backw_t0_vs_source": _distances(frames["backw"][0.0], s0, rc.dim),
        "reconstruction": {"res": rec.res, "bound": rec.bound, "modes": rec.modes, "times": rec.times,
                           "topology_refine": rec.topology_refine},
        "landmarks": _landmark_metrics(rc, flow),
        "topology": {mode: [{"t": t, **((topology or {}).get(mode, {}).get(t) or _topology(fr, rc.dim))}
                            for t, fr in sorted(frames[mode].items())] for mode in rec.modes},
    }


def _edit_metrics(ec, rec, flow, shape, frames, topology, ckpt) -> dict:
    """metrics.json of an edit run: training, handle errors both ways (Eq. 14), the energies of App. C at
    t = 1 over the edited surface, E_inv / E_group, and the topology of S~_t over t."""
    import time as _time

    import torch

    from efis_nb import editing, metrics, sampling
    from efis_nb.edit import HANDLE_OFF_SURFACE, handle_errors
    from efis_nb.train import _implicit_on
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
    e = editing.editing_energies(flow, _implicit_on(g, ref.device), y, 1.0, weighting="area", points="advected")
    energies = {"bending": float(e["bending_mean"].detach()), "stretching": float(e["stretching_mean"].detach()),
                "samples": EDIT_ENERGY_SAMPLES, "time_s": _time.perf_counter() - start,
                "definition": "editing.editing_energies at t = 1: means over fresh samples y of S of the "
                              "per-point bending (Eq. A7) and stretching (Eq. A8) of S~_1 at x = D^-1(y), "
                              "times the exact area ratio (weighting='area'), whatever the training used"}
    topo = [{"t": t, **(topology.get(t) or _topology(fr, 3))} for t, fr in sorted(frames.items())]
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
