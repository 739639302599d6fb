"""morph_losses is the authors' objective: the same values and gradients as the plain transcription of
their loss (tests/reference_losses.py) on one fixed batch, in float64, on a flow that really deforms; and
the morph batch is theirs: counts, boxes and times against reference_losses.authors_batch_layout, written
from their src/dataset.py and train.py, not from efis_nb's sampler."""
import pytest
import torch
from reference_losses import authors_batch_layout, authors_loss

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


# ------------------------------------------------------------------ the batch (issue 26 item 9)
@pytest.mark.parametrize("n", [20000, 3000, 1001, 333, 50])
def test_morph_batch_counts_are_the_authors(n):
    s0, s1 = shapes.get("sphere"), shapes.get("rounded_box")
    b = sample_morph_batch(s0, s1, n, seed=2, reg_bound=3.0, dtype=D, device="cpu")
    ref = authors_batch_layout(n, size=3.0)
    ours = {"pc_for": b.x0, "pc_bac": b.x1, "sign_for": b.xu0, "sign_bac": b.xu1, "timepts": b.xr,
            "mid_surf_time": b.ts0}
    for name, (count, _, _) in ref.items():
        assert len(ours[name]) == count, (name, len(ours[name]), count)
    assert b.n0.shape == b.x0.shape and b.n1.shape == b.x1.shape and b.tr.shape == (ref["timepts"][0],)
    assert b.ts1.shape == b.ts0.shape
    assert sum(ref[k][0] for k in ("pc_for", "pc_bac", "sign_for", "sign_bac", "timepts")) <= n


def test_morph_batch_boxes_and_times_are_the_authors():
    """Large enough for the statistics: uniform boxes of the authors' half-widths (moments of U(-h, h):
    mean 0, variance h^2 / 3), uniform times in [0, 1], surface points on their shapes, and S1's point i
    carried to 1 - m_i where S0's point i goes to m_i."""
    n, size = 20000, 3.0
    s0, s1 = shapes.get("sphere"), shapes.get("rounded_box")
    b = sample_morph_batch(s0, s1, n, seed=3, reg_bound=size, dtype=D, device="cpu")
    ref = authors_batch_layout(n, size=size)
    for name, x in (("sign_for", b.xu0), ("sign_bac", b.xu1), ("timepts", b.xr)):
        h = ref[name][1]
        m = len(x)
        assert float(x.abs().max()) <= h and float(x.abs().max()) > 0.98 * h, name
        se_mean, se_var = h / (3 * m) ** 0.5, h**2 * (4 / 45 / m) ** 0.5      # standard errors of U(-h, h)
        assert float(x.mean(0).abs().max()) < 5 * se_mean, name
        assert float((x.pow(2).mean(0) - h**2 / 3).abs().max()) < 5 * se_var, name
    for t in (b.tr, b.ts0):                                                     # U(0, 1) times
        m = len(t)
        assert 0.0 <= float(t.min()) and float(t.max()) <= 1.0
        assert abs(float(t.mean()) - 0.5) < 5 * (1 / 12 / m) ** 0.5
        assert abs(float(t.var()) - 1 / 12) < 5 * (1 / 180 / m) ** 0.5
    assert torch.equal(b.ts1, 1.0 - b.ts0)                                      # their pc_bac by -mid_surf_time
    assert float(s0.implicit(b.x0).abs().max()) < 2e-3 and float(s1.implicit(b.x1).abs().max()) < 2e-3  # meshes
    assert float(s1.implicit(b.x0).abs().mean()) > 1e-2                         # each side on its own shape
    # the sign points do not follow the regulariser box: the authors draw them in [-1, 1]^3 at any size
    assert ref["sign_for"][1] == 1.0 and float(b.xu0.abs().max()) <= 1.0
