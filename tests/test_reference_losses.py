"""morph_losses is the authors' objective: the same values and gradients as the plain transcription of
their loss (tests/reference_losses.py) on one fixed batch, in float64, on a flow that really deforms."""
import pytest
import torch
from reference_losses import authors_loss

from efis_nb import EFISFlow
from efis_nb.baselines.neural_flow import NeuralFlow
from efis_nb.losses.terms import LossWeights, morph_losses, sample_morph_batch
from efis_nb.surfaces import shapes

D = torch.float64


def _case(flow):
    s0, s1 = shapes.get("sphere"), shapes.get("rounded_box")
    lm = (torch.tensor([[0.0, 0.0, 0.5], [0.5, 0.0, 0.0]], dtype=D),
          torch.tensor([[0.0, 0.1, 0.6], [0.6, 0.0, 0.1]], dtype=D))
    batch = sample_morph_batch(s0, s1, 300, seed=4, landmarks=lm, reg_bound=3.0, dtype=D, device="cpu")
    return flow, s0.implicit, s1.implicit, batch


@pytest.mark.parametrize("model", ["efis", "neural_flow"])
def test_morph_losses_equals_the_authors_formulas(model):
    torch.manual_seed(0)
    if model == "efis":
        flow = EFISFlow(dim=3, preset="ci").to(D).perturb_(0.2, torch.Generator().manual_seed(1))
    else:
        flow = NeuralFlow(dim=3, preset="ci").to(D).perturb_(0.2, torch.Generator().manual_seed(1))
    flow, g0, g1, b = _case(flow)
    w = LossWeights()
    total, terms = morph_losses(flow, g0, g1, b, w)
    ref_total, ref = authors_loss(flow, g0, g1, b, w)
    assert set(terms) == set(ref)
    for k in ref:                       # every term away from zero, so the comparison means something
        assert float(ref[k].detach()) > 1e-6, (k, float(ref[k].detach()))
        assert torch.allclose(terms[k], ref[k], rtol=1e-6, atol=0), (k, float(terms[k]), float(ref[k]))
    assert torch.allclose(total, ref_total, rtol=1e-6, atol=0)
    params = [p for p in flow.parameters() if p.requires_grad]
    grads = torch.autograd.grad(total, params)
    ref_grads = torch.autograd.grad(ref_total, params)
    num = sum(float((a - r).pow(2).sum()) for a, r in zip(grads, ref_grads)) ** 0.5
    den = sum(float(r.pow(2).sum()) for r in ref_grads) ** 0.5
    assert den > 1e-3 and num <= 1e-6 * den, (num, den)


def test_the_near_surface_samples_are_detached():
    """The isometry samples phi((x, t0), ts) are data (the authors detach them): the loss's gradient is
    not the one where the samples move with the parameters."""
    torch.manual_seed(0)
    flow = EFISFlow(dim=3, preset="ci").to(D).perturb_(0.2, torch.Generator().manual_seed(1))
    flow, g0, g1, b = _case(flow)
    w = LossWeights(dirichlet=0, neumann=0, sign=0, vol=0, time=0, landmarks=0)
    _, terms = morph_losses(flow, g0, g1, b, w)
    params = [p for p in flow.parameters() if p.requires_grad]
    g_total = torch.autograd.grad(terms["iso"], params)
    from efis_nb.losses.terms import isometry_loss
    pts = torch.cat([flow(b.x0, 0.0, b.ts0), flow(b.x1, 1.0, b.ts1 - 1.0)])     # differentiable samples
    ts = torch.cat([b.ts0, b.ts1])
    fixed = isometry_loss(flow, b.xr, b.tr) + isometry_loss(flow, pts.detach(), ts)
    assert torch.allclose(fixed, terms["iso"], rtol=1e-10)
    for a, c in zip(g_total, torch.autograd.grad(fixed, params)):              # the samples are data
        assert torch.allclose(a, c, rtol=1e-8, atol=1e-12 * float(c.abs().max()))
    # had the samples moved with the parameters, the near-surface part's gradient would differ a lot
    g_fixed = torch.autograd.grad(isometry_loss(flow, pts.detach(), ts), params)
    g_moving = torch.autograd.grad(isometry_loss(flow, pts, ts), params)
    norm = lambda gs: sum(float(g.pow(2).sum()) for g in gs) ** 0.5               # noqa: E731
    assert norm([a - c for a, c in zip(g_fixed, g_moving)]) > 0.5 * norm(g_moving)      # measured: 0.99
