"""The naive baseline of benchmarks/ computes the same maths as EFISFlow (else the timings mean nothing)."""
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from naive_flow import NaiveFlow  # noqa: E402

from efis_nb import EFISFlow  # noqa: E402


def test_naive_flow_matches_efis_flow():
    for dim in (2, 3):
        flow = EFISFlow(dim=dim, preset="ci").double().perturb_(0.3, torch.Generator().manual_seed(0))
        naive = NaiveFlow.like(flow)
        x = torch.rand(20, dim, dtype=torch.float64) * 2 - 1
        t0 = torch.full((20, 1), 0.2, dtype=torch.float64)
        t = torch.rand(20, 1, dtype=torch.float64)
        assert (flow(x, t0, t) - x).abs().max() > 1e-2
        assert torch.allclose(naive(x, t0, t), flow(x, t0, t), rtol=1e-10, atol=1e-10)
        y, ld, J, dt = flow.psi_derivatives(x, t)
        y2, ld2, J2, dt2 = naive.psi_derivatives(x, t)
        for a, b in ((y, y2), (ld, ld2), (J, J2), (dt, dt2)):
            assert torch.allclose(a, b, rtol=1e-9, atol=1e-10)
