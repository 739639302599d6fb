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
"""
from __future__ import annotations

import os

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
