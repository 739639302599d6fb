"""Device, dtype and environment switches shared by the library and the notebooks.

Environment variables (all optional):

``EFIS_PRESET``
    ``ci`` (smallest runs, used by ``make test``), ``laptop`` (the notebooks' default) or ``paper``
    (the paper's sizes, for a GPU). Read by :func:`env_preset`.
``EFIS_DEVICE``
    Force a device (``cpu``, ``cuda``, ``cuda:1``...). Default: CUDA when present, else CPU.
``EFIS_PROGRESS``
    ``0`` hides every progress bar of the package (tqdm's own ``TQDM_DISABLE`` does not reach
    notebook bars, see notebooks/README.md).

Warnings raised by the package print as one line, ``TrainingWarning: step 51: loss exploded ...``,
without the source path and line of the default format (:func:`short_warnings`, installed on import).
"""
from __future__ import annotations

import os
import sys
import warnings

import torch

PRESETS = ("ci", "laptop", "paper")


def default_device() -> torch.device:
    """The device to compute on: ``$EFIS_DEVICE`` if set, else CUDA when available, else CPU."""
    name = os.environ.get("EFIS_DEVICE")
    if name:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def env_preset(default: str = "laptop") -> str:
    """The preset named by ``$EFIS_PRESET`` (``ci``, ``laptop`` or ``paper``), else ``default``."""
    preset = os.environ.get("EFIS_PRESET", default).strip().lower()
    if preset not in PRESETS:
        raise ValueError(f"EFIS_PRESET must be one of {PRESETS}, got {preset!r}")
    return preset


def progress_disabled() -> bool:
    """True when ``$EFIS_PROGRESS`` is ``0``/``false``/``off``: pass as ``disable=`` to tqdm."""
    return os.environ.get("EFIS_PROGRESS", "1").strip().lower() in ("0", "false", "off", "no")


def as_tensor(x, *, like: torch.Tensor | None = None, dtype=None, device=None) -> torch.Tensor:
    """``torch.as_tensor`` that follows the dtype/device of ``like`` unless told otherwise."""
    if like is not None:
        dtype = dtype or like.dtype
        device = device or like.device
    return torch.as_tensor(x, dtype=dtype, device=device)


def progress(iterable=None, **kwargs):
    """A ``tqdm.auto`` progress bar that ``$EFIS_PROGRESS=0`` hides (what the package's own bars use).

    ``kwargs`` go to tqdm (``desc``, ``total``, ``unit``...); ``leave`` defaults to False.
    """
    from tqdm.auto import tqdm

    kwargs.setdefault("leave", False)
    kwargs["disable"] = bool(kwargs.get("disable", False)) or progress_disabled()
    return tqdm(iterable, **kwargs)


_PACKAGE = __name__.split(".")[0]                      # "efis_nb"


def _raised_by_package() -> bool:
    """Whether the warning being formatted was raised by a module of this package.

    ``formatwarning`` runs inside the ``warnings.warn`` call, so the first frame above it that is not
    in the ``warnings`` module is the one that called ``warnings.warn``.
    """
    frame = sys._getframe(2)
    while frame is not None and frame.f_globals.get("__name__") == "warnings":
        frame = frame.f_back
    name = frame.f_globals.get("__name__", "") if frame is not None else ""
    return name == _PACKAGE or name.startswith(_PACKAGE + ".")


def short_warnings() -> None:
    """Print the package's warnings as one line, ``Category: message``, without a source path.

    The default format names the file and line that the warning is attributed to and repeats that line
    of code (``/home/.../train.py:924: TrainingWarning: ...`` then ``  res = trainer.fit()``): a path of the
    machine that ran the code, which then sits in every committed notebook output. This wraps
    ``warnings.formatwarning`` so that warnings raised by a module of efis_nb (or of a warning class
    defined in it) print as ``TrainingWarning: step 51: loss exploded ...``; every other warning keeps
    the format it had. Idempotent; installed when ``efis_nb`` is imported.
    """
    current = warnings.formatwarning
    if getattr(current, "_efis_short", False):
        return

    def formatwarning(message, category, filename, lineno, line=None):
        if (getattr(category, "__module__", "").startswith(_PACKAGE + ".") or _raised_by_package()):
            return f"{category.__name__}: {message}\n"
        return current(message, category, filename, lineno, line)

    formatwarning._efis_short = True
    warnings.formatwarning = formatwarning
