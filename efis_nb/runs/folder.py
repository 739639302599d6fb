"""Run folders: where a headless run writes, how it resumes, what it may delete (morphs and edits).

What is trained into a folder and how it is meshed is :mod:`efis_nb.runs.jobs`; this module keeps the folder safe.

A run folder ``RUN`` (``--out``, default ``out/<config name>``) holds

* ``manifest.json``   the files this package wrote there (relative paths). Only those are ever deleted
  (``--force``, a run replaced after it diverged, a run that failed before training), never a file
  that merely shares a name with ours, and never through a symbolic link;
* ``config.yaml``     the resolved run config (:meth:`efis_nb.runs.config.RunConfig.resolved`);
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
checkpoint, or is reported as complete (re-meshed when meshes are missing or metrics.json is missing or
not readable JSON); a different
config is refused (``--force`` replaces it), except that a run that diverged is replaced by a changed
config; the same config of a diverged run is refused rather than diverging again. A folder that is not
a run folder is refused unless ``force``, and then our outputs must not collide with its files.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import sys
import time
from pathlib import Path

from efis_nb.util.atomic import atomic_write

__all__ = ['FolderLock', 'RunFolder', 'RunError', 'RunFolderError', 'RunLocked', 'RunInterrupted', 'safe_name',
           'check_grid']



MANIFEST = "manifest.json"
LOCK = ".efis_nb.lock"
_MANIFEST_FORMAT = "efis_nb.run"
#: The files a morph run writes besides meshes/ (claimed in the manifest before they are written).
_OUTPUTS = ("config.yaml", "checkpoint.pt", "sdf_source.pt", "sdf_target.pt", "metrics.json", "sdf_fit.json",
            "filmstrip.png")
#: The same for an edit run (one shape, so one fitted SDF at most).
_EDIT_OUTPUTS = ("config.yaml", "checkpoint.pt", "sdf_source.pt", "metrics.json", "sdf_fit.json", "filmstrip.png")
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


def _is_json_object(path: Path) -> bool:
    """Whether ``path`` is a regular file holding one JSON object (a garbled, truncated, empty or
    unreadable metrics.json is not: the run is meshed again and the file rewritten)."""
    if path.is_symlink() or not path.is_file():
        return False
    try:
        return isinstance(json.loads(path.read_text(encoding="utf-8")), dict)
    except (OSError, ValueError):      # UnicodeDecodeError and JSONDecodeError are ValueErrors
        return False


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


class FolderLock:
    """The exclusive lock of a folder (``.efis_nb.lock``: ``fcntl.flock`` and the holder's pid), taken by a
    run folder (:class:`RunFolder`) and by a collection folder (:func:`efis_nb.runs.collection.run_collection`).
    A second process gets :class:`RunLocked`, naming the holder's pid; the lock of a process that died is
    free (the kernel drops it) and is taken over with a one-line note."""

    def __init__(self, path, what: str = "run folder"):
        self.path = Path(path)
        self.what = what
        self.fd: int | None = None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> FolderLock:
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
                                f"in this {self.what}; wait for it to finish (or stop it), or choose another "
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
        self.fd = fd
        return self

    def release(self) -> None:
        """Remove the lock file and unlock (idempotent)."""
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path / LOCK)
        os.close(self.fd)
        self.fd = None


class RunFolder:
    """A run folder: create it, lock it, and write, resume and delete only what it lists as ours.

    Use as a context manager (``with RunFolder(path) as run:``), which takes the lock, or call
    :meth:`open` / :meth:`release`.
    """

    def __init__(self, path, *, create: bool = True):
        self.path = Path(path)
        self.create = create
        self.created = False          # this process made the folder (so may remove it when unused)
        self._lock = FolderLock(self.path, "run folder")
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
        self._lock.acquire()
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

    def release(self) -> None:
        """Remove the lock file and unlock (idempotent)."""
        self._lock.release()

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
        from efis_nb.runs.config import read_yaml
        from efis_nb.training.checkpoint import load_checkpoint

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
        if all((self.path / m).is_file() for m in meshes) and _is_json_object(self.path / "metrics.json"):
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
    from efis_nb.runs.config import is_edit_config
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
