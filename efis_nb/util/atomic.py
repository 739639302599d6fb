"""Atomic file writes, shared by every writer of the package (checkpoints, SDFs, PLY, HTML, JSON).

The data goes to a temporary file ``.NAME.XXXX.tmp`` in the target's folder, is flushed to disk, and is
moved into place with ``os.replace``: an interruption never leaves a half-written file under the final
name (a killed process may leave the temporary file; :meth:`efis_nb.runs.folder.RunFolder.clean_tmp` removes
those of a run folder on the next run). The file gets the permissions of any file the user creates
(0666 minus the umask), not ``mkstemp``'s 0600.
"""
from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def _umask() -> int:
    """The process umask (read without changing it where /proc tells it)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path, write: Callable, binary: bool = True) -> Path:
    """Call ``write(f)`` on a temporary file next to ``path``, then rename it to ``path``.

    A failed write (a full disk, a quota) removes the temporary file and raises an OSError that names
    ``path`` (``[Errno 28] No space left on device; could not write: 'RUN/checkpoint.pt'``), the file
    before it being left as it was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.errno is not None and e.filename is None:   # disk full, quota...
            raise OSError(e.errno, f"{e.strerror}; could not write", str(path)) from e
        if isinstance(e, RuntimeError) and "PytorchStreamWriter" in str(e):        # torch.save's own words
            raise OSError(f"could not write {path}: {' '.join(str(e).split())[:200]}") from e
        raise
    return path
