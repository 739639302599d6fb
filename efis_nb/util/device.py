"""Device, dtype and environment switches shared by the library and the notebooks.

Environment variables (all optional):

``EFIS_PRESET``
    ``ci`` (smallest runs, used by ``make test``), ``laptop`` (the notebooks' default) or ``paper``
    (the paper's sizes, for a GPU). Read by :func:`env_preset`; any other non-empty value is a ValueError
    (the command line checks it even where the config or ``--preset`` names the preset).
``EFIS_DEVICE``
    Force a device (``cpu``, ``cuda``, ``cuda:1``...). Default: CUDA when present, else CPU. A device this
    torch cannot use (``cuda`` without CUDA, ``cuda:3`` of two GPUs) is a ValueError saying what is
    available (:func:`check_device`).
``EFIS_ALLOW_LARGE``
    ``1`` lifts the bounds on the size of the work a config may ask for (``train.steps``,
    ``train.batch_size``, the number of ``reconstruction.times``: :func:`allow_large`), for a big machine.
``EFIS_PROGRESS``
    ``0`` hides every progress bar of the package (tqdm's own ``TQDM_DISABLE`` does not reach
    notebook bars, see notebooks/README.md).

Warnings raised by the package print as one line, ``TrainingWarning: step 51: loss exploded ...``,
without the source path and line of the default format (:func:`short_warnings`, installed on import).
"""
from __future__ import annotations

import functools
import os
import sys
import warnings

import torch

PRESETS = ("ci", "laptop", "paper")


def available_devices() -> list[str]:
    """The devices this torch can compute on: ``cpu``, then ``cuda:0`` ... and ``mps`` where present."""
    out = ["cpu"]
    if torch.cuda.is_available():
        out += [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        out.append("mps")
    return out


def check_device(name, where: str = "device") -> torch.device:
    """``torch.device(name)`` after checking that this torch can compute there, else ValueError.

    The message says what was asked (``where``: ``EFIS_DEVICE``, ``train.device``...) and which devices
    are available, so that ``EFIS_DEVICE=cuda`` on a torch without CUDA fails when the device is chosen,
    not deep in the first ``.to(device)``.
    """
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"{where}: expected a device such as 'cpu', 'cuda' or 'cuda:1', given {name!r}; "
                         f"available here: {', '.join(available_devices())}") from None
    if dev.type == "cpu":
        return dev
    available = available_devices()
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            why = ("this torch is built without CUDA" if torch.version.cuda is None
                   else f"this torch (CUDA {torch.version.cuda}) sees no GPU")
            raise ValueError(f"{where}: asked for {name!r}, but {why}; available here: {', '.join(available)}")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{where}: asked for {name!r}, but there are {torch.cuda.device_count()} CUDA "
                             f"device(s); available here: {', '.join(available)}")
        return dev
    if dev.type == "mps" and "mps" in available:
        return dev
    raise ValueError(f"{where}: asked for {name!r}, which this torch cannot compute on; available here: "
                     f"{', '.join(available)}")


def default_device() -> torch.device:
    """The device to compute on: ``$EFIS_DEVICE`` if set (checked, :func:`check_device`: ValueError when this
    torch cannot use it), else CUDA when available, else CPU."""
    name = os.environ.get("EFIS_DEVICE", "").strip()
    if name:
        return _checked_env_device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@functools.lru_cache(maxsize=8)
def _checked_env_device(name: str) -> torch.device:
    return check_device(name, "EFIS_DEVICE")


def env_preset(default: str = "laptop") -> str:
    """The preset named by ``$EFIS_PRESET`` (``ci``, ``laptop`` or ``paper``), else ``default``.

    An unset or empty variable gives ``default``; any other value that is not a preset is a ValueError
    (also where a preset is chosen otherwise: the command line checks it, :func:`check_environment`).
    """
    preset = os.environ.get("EFIS_PRESET", "").strip().lower() or default
    if preset not in PRESETS:
        raise ValueError(f"EFIS_PRESET: expected one of {', '.join(PRESETS)}, given "
                         f"{os.environ.get('EFIS_PRESET', default)!r}")
    return preset


def check_environment() -> None:
    """Check the switches ``EFIS_PRESET`` and ``EFIS_DEVICE`` (ValueError for a value that is not a preset,
    or a device this torch cannot use), whether or not this run reads them: a typo is never ignored."""
    env_preset()
    default_device()


def allow_large() -> bool:
    """True when ``$EFIS_ALLOW_LARGE`` is ``1``/``true``/``on``/``yes``: the size bounds of the configs
    (:data:`efis_nb.training.settings.LIMITS`, ``reconstruction.times``) are lifted."""
    return os.environ.get("EFIS_ALLOW_LARGE", "0").strip().lower() in ("1", "true", "on", "yes")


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
