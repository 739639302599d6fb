"""What every Table 2 backbone shares: the EFIS call interface and the parameter-count matching.

A backbone is an ``nn.Module`` with ``model(x, t0, t)``, ``model.inverse(y, t0, t)``, ``model.dim``,
``model.num_parameters()`` and ``model.perturb_(scale, generator)`` (see :mod:`efis_nb.baselines`).
At the ``ci`` and ``laptop`` presets a backbone's width is chosen so that its parameter count matches
EFIS's (:func:`_efis_parameters`, :func:`_closest_width`), as in Table 2.
"""
from __future__ import annotations

import functools

import torch

from efis_nb.flow.efis_flow import EFISFlow, FlowInputs


# ---------------------------------------------------------------------------------------------- common
class _Backbone(FlowInputs):
    """Input checks and bookkeeping shared by the baselines: those of EFISFlow (efis_nb.flow.efis_flow.FlowInputs)."""


@functools.cache
def _efis_parameters(dim: int, preset: str) -> int:
    """Parameter count of ``EFISFlow(dim, preset)``: the size the baselines are matched to."""
    with torch.random.fork_rng(devices=[]):        # counting must not advance the global generator
        return EFISFlow(dim, preset).num_parameters()


def _closest_width(count, target: int) -> int:
    """The width w >= 1 whose parameter count ``count(w)`` (increasing in w) is closest to ``target``."""
    lo, hi = 1, 2
    while count(hi) < target:
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if count(mid) < target else (lo, mid)
    return min((lo, hi), key=lambda w: abs(count(w) - target))
