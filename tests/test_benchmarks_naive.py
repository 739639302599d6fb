"""The naive baseline of benchmarks/ computes the same maths as EFISFlow (else the timings mean nothing)."""
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from naive_flow import NaiveFlow  # noqa: E402

from efis_nb import EFISFlow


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


def test_naive_step_computes_the_same_loss():
    """The naive training step (benchmarks/naive_step.py) is the same objective as morph_losses."""
    from naive_step import naive_losses

    from efis_nb.losses.terms import LossWeights, morph_losses, sample_morph_batch
    from efis_nb.surfaces import shapes

    torch.manual_seed(0)
    flow = EFISFlow(dim=3, preset="ci").double().perturb_(0.1, torch.Generator().manual_seed(0))
    naive = NaiveFlow.like(flow)
    s0, s1 = shapes.get("sphere"), shapes.get("rounded_box")
    batch = sample_morph_batch(s0, s1, 200, seed=0, dtype=torch.float64)
    w = LossWeights()
    total, terms = morph_losses(flow, s0.implicit, s1.implicit, batch, w)
    total_naive = naive_losses(naive, s0.implicit, s1.implicit, batch, w)
    assert terms["dirichlet"] > 1e-4 and terms["neumann"] > 1e-4     # the flow does not fit yet
    assert torch.allclose(total, total_naive, rtol=1e-9, atol=0)
    # (gradients are not compared entry by entry: the naive flow's separate s and v networks, fed
    # masked full inputs, lay out and scale their parameters differently; the objective is the same)


@pytest.mark.slow
def test_benchmark_scripts_run_end_to_end(tmp_path):
    """Smoke test: the flow and training-step scripts run on tiny sizes and write their JSON (no timing
    is asserted: timings are for BENCHMARKS.md, never limits in tests)."""
    import json
    import os
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    env = {**os.environ, "EFIS_BENCH_RESULTS": str(tmp_path)}
    for args in (["bench_flow.py", "--n", "64", "--repeats", "1", "--no-memory", "--no-compile"],
                 ["bench_train_step.py", "--batches", "64", "--repeats", "1", "--no-memory"]):
        subprocess.run([sys.executable, str(bench / args[0]), *args[1:]], cwd=bench, env=env, check=True,
                       capture_output=True, timeout=600)
    flow = json.loads((tmp_path / "flow_3d_n64.json").read_text())
    assert set(flow["results"]) == {"phi", "phi_fwd_bwd", "jac_dt"}
    phi = flow["results"]["phi"]
    assert phi["floor_median_ms"] > 0 and 0 < phi["floor_hot_median_ms"]
    assert phi["efis_over_floor_hot_per_turn"] > 0 and flow["results"]["jac_dt"]["speedup_vs_naive_per_turn"] > 0
    step = json.loads((tmp_path / "train_step.json").read_text())
    assert step["results"]["64"]["speedup"] > 0 and step["results"]["64"]["speedup_per_turn"] > 0
