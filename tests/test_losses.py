"""Morphing losses (Sec. 5, 5.1): zero at known minimisers, positive elsewhere, shared = per-term."""
import math

import numpy as np
import pytest
import torch
import trimesh

from efis_nb import EFISFlow
from efis_nb.losses import thin_shell
from efis_nb.losses.terms import (
    LossWeights,
    MorphBatch,
    bend_stretch_terms,
    dirichlet_loss,
    isometry_loss,
    keyframe_loss,
    landmark_loss,
    morph_losses,
    neumann_loss,
    sample_morph_batch,
    sign_loss,
    time_loss,
    volume_loss,
)
from efis_nb.surfaces.implicit import Sphere

# Tiny tensors: one thread avoids the thread-pool spin that costs 10x on a loaded 2-core machine.
D = torch.float64
R = 0.5
SHIFT = (0.15, -0.05, 0.1)


def sphere_samples(n, seed, radius=R, centre=(0.0, 0.0, 0.0)):
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, 3, generator=g, dtype=D)
    v = v / v.norm(dim=1, keepdim=True)
    return radius * v + torch.tensor(centre, dtype=D), v


def make_batch(centre1=(0.0, 0.0, 0.0), landmarks=True, seed=0, same_landmarks=False):
    g = torch.Generator().manual_seed(seed + 100)
    x0, n0 = sphere_samples(64, seed)
    x1, n1 = sphere_samples(48, seed + 1, centre=centre1)
    xu0 = (2 * torch.rand(80, 3, generator=g, dtype=D) - 1)
    xu1 = (2 * torch.rand(70, 3, generator=g, dtype=D) - 1)
    xr = 3 * (2 * torch.rand(40, 3, generator=g, dtype=D) - 1)
    tr = torch.rand(40, generator=g, dtype=D)
    ts0, ts1 = torch.rand(64, generator=g, dtype=D), torch.rand(48, generator=g, dtype=D)
    lm = (x0[:6].clone(), (x0 if same_landmarks else x1)[:6].clone()) if landmarks else None
    return MorphBatch(x0, n0, x1, n1, xu0, xu1, xr, tr, ts0, ts1, lm)


def identity_flow():
    torch.manual_seed(0)
    return EFISFlow(dim=3, preset="ci").to(D)


def perturbed_flow(seed=1, scale=0.05):
    return identity_flow().perturb_(scale, torch.Generator().manual_seed(seed))


def shifted_case():
    """A perturbed flow, a sphere g0 and its shifted copy g1, and a batch drawn from the two."""
    return perturbed_flow(), Sphere(R), Sphere(R, centre=SHIFT), make_batch(centre1=SHIFT)


def entropy(p):
    return -(p * torch.log(p) + (1 - p) * torch.log1p(-p))


ALL = ("dirichlet", "neumann", "sign", "iso", "vol", "time", "landmarks")


def test_identity_flow_same_shape_is_at_the_floor():
    flow, g = identity_flow(), Sphere(R)
    b = make_batch(same_landmarks=True)
    _, terms = morph_losses(flow, g, g, b)
    assert set(terms) == set(ALL)
    assert terms["dirichlet"] < 1e-28          # x on {g = 0} up to the sampling round-off
    assert terms["neumann"] < 1e-14
    assert terms["landmarks"] == 0.0           # identical pairs, identity flow: exactly
    for k in ("iso", "vol", "time"):           # psi_t = id exactly at initialisation
        assert terms[k] == 0.0, k
    floor = entropy(torch.sigmoid(5 * g(torch.cat([b.xu0, b.xu1])))).mean()   # soft targets: BCE floor = entropy
    assert abs(terms["sign"] - floor) < 1e-12
    assert floor > 0.1


def test_every_term_positive_when_flow_or_target_differs():
    g0, g1 = Sphere(R), Sphere(R, centre=SHIFT)
    _, terms = morph_losses(perturbed_flow(), g0, g0, make_batch())
    for k in ALL:
        assert terms[k] > 1e-6, (k, float(terms[k]))
    # identity flow, shifted target: the data terms see it, the regularisers do not
    b = make_batch(centre1=SHIFT, landmarks=False)
    _, terms = morph_losses(identity_flow(), g0, g1, b)
    floor = torch.cat([entropy(torch.sigmoid(5 * g0(b.xu0))), entropy(torch.sigmoid(5 * g1(b.xu1)))]).mean()
    assert terms["dirichlet"] > 1e-3 and terms["neumann"] > 1e-3 and terms["sign"] > floor + 1e-3
    assert "landmarks" not in terms


def test_dirichlet_matches_brute_force():
    flow, g0, g1, b = shifted_case()
    x0, x1 = b.x0[:7], b.x1[:5]
    c = torch.tensor(SHIFT, dtype=D)
    s0 = sum((torch.linalg.norm(flow(x0[i:i + 1], 0.0, 1.0)[0] - c) - R) ** 2 for i in range(7)) / 7
    s1 = sum((torch.linalg.norm(flow(x1[i:i + 1], 1.0, -1.0)[0]) - R) ** 2 for i in range(5)) / 5
    assert torch.allclose(dirichlet_loss(flow, g0, g1, x0, x1), s0 + s1, rtol=1e-12, atol=0)


def test_shared_passes_equal_per_term_evaluation():
    flow, g0, g1, b = shifted_case()
    _, terms = morph_losses(flow, g0, g1, b)
    adv, ts = torch.cat([flow(b.x0, 0.0, b.ts0), flow(b.x1, 1.0, b.ts1 - 1.0)]), torch.cat([b.ts0, b.ts1])
    ref = {
        "dirichlet": dirichlet_loss(flow, g0, g1, b.x0, b.x1),
        "neumann": neumann_loss(flow, g0, g1, b.x0, b.n0, b.x1, b.n1),
        "sign": sign_loss(flow, g0, g1, b.xu0, b.xu1),
        "landmarks": landmark_loss(flow, *b.landmarks),
        "iso": isometry_loss(flow, b.xr, b.tr) + isometry_loss(flow, adv, ts),
        "vol": volume_loss(flow, b.xr, b.tr),
        "time": time_loss(flow, b.xr, b.tr),
    }
    for k in ALL:
        assert torch.allclose(terms[k], ref[k], rtol=1e-10, atol=1e-300), (k, float(terms[k]), float(ref[k]))


def test_reductions_are_the_authors():
    """Landmarks: a mean over the K x (d + 1) space-time entries (the authors' (K, d + 1) tensors, time
    column included); isometry: a mean over the d x d entries; sign: one mean over both halves. Checked
    against the per-element sums on a perturbed flow."""
    flow, g0, g1, b = shifted_case()
    a, c = b.landmarks
    k, d = a.shape
    per_pair = ((flow(a, 0.0, 1.0) - c).pow(2).sum(1) + (flow(c, 1.0, -1.0) - a).pow(2).sum(1)).mean()
    assert per_pair > 1e-4
    assert torch.allclose(landmark_loss(flow, a, c), per_pair / (d + 1), rtol=1e-12)
    # not the K x d mean (4/3 of it in 3D), which this test would tell apart
    assert not torch.allclose(landmark_loss(flow, a, c), per_pair / d, rtol=1e-3)
    J = flow.jacobian(b.xr, b.tr)
    frob = (J.transpose(1, 2) @ J - torch.eye(d, dtype=D)).pow(2).sum((1, 2)).mean()
    assert torch.allclose(isometry_loss(flow, b.xr, b.tr), frob / d**2, rtol=1e-12)
    m0, m1 = len(b.xu0), len(b.xu1)
    assert m0 != m1                                    # so that one mean differs from a mean of means
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    h0 = bce(5 * g1(flow(b.xu0, 0.0, 1.0)), torch.sigmoid(5 * g0(b.xu0)))      # mean from S0's side
    h1 = bce(5 * g0(flow(b.xu1, 1.0, -1.0)), torch.sigmoid(5 * g1(b.xu1)))     # mean from S1's side
    assert torch.allclose(sign_loss(flow, g0, g1, b.xu0, b.xu1), (m0 * h0 + m1 * h1) / (m0 + m1), rtol=1e-12)


class _PsiOnly(torch.nn.Module):
    """An EFISFlow seen through the plain psi interface only (no psi_inv_derivatives), as a Neural Flow."""

    def __init__(self, flow):
        super().__init__()
        self.flow, self.dim = flow, flow.dim

    def forward(self, x, t0, t):
        return self.flow(x, t0, t)

    def psi(self, x, t):
        return self.flow.psi(x, t)

    def psi_inv(self, y, t):
        return self.flow.psi_inv(y, t)

    def psi_derivatives(self, x, t, with_dt=True):
        return self.flow.psi_derivatives(x, t, with_dt=with_dt)


def test_fused_and_per_way_paths_agree():
    """EFISFlow takes the fused calls; other flows the per-way ones: same terms, same gradients."""
    flow, g0, g1, b = shifted_case()
    total, terms = morph_losses(flow, g0, g1, b)
    total_ref, ref = morph_losses(_PsiOnly(flow), g0, g1, b)
    assert list(terms) == list(ref) == list(ALL)
    for k in ALL:
        assert torch.allclose(terms[k], ref[k], rtol=1e-10, atol=1e-300), k
    params = list(flow.parameters())
    for a, c in zip(torch.autograd.grad(total, params), torch.autograd.grad(total_ref, params)):
        assert torch.allclose(a, c, rtol=1e-8, atol=1e-12)


def test_gradients_of_shared_total_equal_per_term_gradients():
    flow = perturbed_flow()
    g0, g1 = Sphere(R), Sphere(R, centre=SHIFT)
    b = make_batch(centre1=SHIFT, landmarks=False)
    b = MorphBatch(b.x0, b.n0, b.x1, b.n1, b.xu0, b.xu1, b.xr, b.tr)   # no advected points: regularisers on (xr, tr)
    w = LossWeights()
    total, _ = morph_losses(flow, g0, g1, b, w)
    grads = torch.autograd.grad(total, list(flow.parameters()))
    ref = (w.dirichlet * dirichlet_loss(flow, g0, g1, b.x0, b.x1)
           + w.neumann * neumann_loss(flow, g0, g1, b.x0, b.n0, b.x1, b.n1)
           + w.sign * sign_loss(flow, g0, g1, b.xu0, b.xu1) + w.iso * isometry_loss(flow, b.xr, b.tr)
           + w.vol * volume_loss(flow, b.xr, b.tr) + w.time * time_loss(flow, b.xr, b.tr))
    ref_grads = torch.autograd.grad(ref, list(flow.parameters()))
    norm = math.sqrt(sum(float(r.pow(2).sum()) for r in ref_grads))
    assert norm > 1e-3
    for gr, rr in zip(grads, ref_grads):
        assert torch.allclose(gr, rr, rtol=1e-8, atol=1e-10 * norm)


def test_neumann_gradient_is_trained_through():
    """The Neumann term alone must give non-zero parameter gradients (create_graph on grad_x)."""
    flow, g0, g1, b = shifted_case()
    w = LossWeights(dirichlet=0, neumann=1, sign=0, iso=0, vol=0, time=0, landmarks=0)
    total, terms = morph_losses(flow, g0, g1, b, w)
    assert list(terms) == ["neumann"]
    grads = torch.autograd.grad(total, list(flow.parameters()), allow_unused=True)
    assert sum(float(gr.abs().sum()) for gr in grads if gr is not None) > 1e-6


def test_no_grad_evaluation_gives_same_values():
    flow, g0, g1, b = shifted_case()
    total, terms = morph_losses(flow, g0, g1, b)
    with torch.no_grad():
        total_ng, terms_ng = morph_losses(flow, g0, g1, b)
    assert not total_ng.requires_grad and total.requires_grad
    for k in terms:
        assert torch.allclose(terms[k].detach(), terms_ng[k], rtol=1e-12, atol=0)


def test_zero_weights_switch_terms_off_and_skip_work():
    flow, g0, g1, b = shifted_case()
    w_all = LossWeights()
    _, full = morph_losses(flow, g0, g1, b, w_all)
    for k in ALL:
        w = LossWeights(**{**w_all.as_dict(), k: 0.0})
        total, terms = morph_losses(flow, g0, g1, b, w)
        assert k not in terms and set(terms) == set(ALL) - {k}
        expect = sum(w_all.as_dict()[j] * full[j] for j in terms)
        assert torch.allclose(total, expect, rtol=1e-10)

    calls = {"psi_inv_derivatives": 0, "psi_derivatives": 0, "psi_inv": 0, "psi": 0}

    def counting(name):
        fn = getattr(flow, name)

        def wrapped(*a, **kw):
            calls[name] += 1
            return fn(*a, **kw)
        return wrapped

    for name in calls:
        setattr(flow, name, counting(name))
    regs_off = LossWeights(iso=0, vol=0, time=0)
    morph_losses(flow, g0, g1, b, regs_off)
    # both ways share each call (per-point times): the surface points through psi_inv with their
    # Jacobian, the rest through psi_inv, the surface points forward with J_psi_to, the rest forward
    assert calls == {"psi_inv_derivatives": 1, "psi_derivatives": 1, "psi_inv": 1, "psi": 1}
    for name in calls:
        calls[name] = 0
    morph_losses(flow, g0, g1, b)   # everything: the advected samples (no autograd), one forward-mode call
    assert calls == {"psi_inv_derivatives": 1, "psi_derivatives": 2, "psi_inv": 1, "psi": 2}
    for name in calls:
        calls[name] = 0
    only_regs = LossWeights(dirichlet=0, neumann=0, sign=0, landmarks=0)
    morph_losses(flow, g0, g1, b, only_regs)
    # the advected samples (psi_inv then psi, no autograd), then one forward-mode pass
    assert calls == {"psi_inv_derivatives": 0, "psi_derivatives": 1, "psi_inv": 1, "psi": 1}
    with pytest.raises(ValueError, match="zero"):
        morph_losses(flow, g0, g1, MorphBatch(b.x0, b.n0, b.x1, b.n1, b.xu0, b.xu1, b.xr, b.tr),
                     LossWeights(0, 0, 0, 0, 0, 0, 1.0))


def test_sign_kl_option_removes_the_floor_not_the_gradient():
    g0, g1 = Sphere(R), Sphere(R, centre=SHIFT)
    b = make_batch(centre1=SHIFT)
    ident = identity_flow()
    assert abs(sign_loss(ident, g0, g0, b.xu0, b.xu1, kl=True)) < 1e-14          # at the minimiser: 0, not H
    flow = perturbed_flow()
    bce, kl = sign_loss(flow, g0, g1, b.xu0, b.xu1), sign_loss(flow, g0, g1, b.xu0, b.xu1, kl=True)
    floor = torch.cat([entropy(torch.sigmoid(5 * g0(b.xu0))), entropy(torch.sigmoid(5 * g1(b.xu1)))]).mean()
    assert torch.allclose(bce - kl, floor, rtol=1e-12) and kl > 1e-4
    params = list(flow.parameters())
    for a, c in zip(torch.autograd.grad(bce, params), torch.autograd.grad(kl, params)):
        assert torch.allclose(a, c, rtol=1e-12, atol=1e-15)
    _, terms = morph_losses(flow, g0, g1, b, sign_kl=True)
    assert torch.allclose(terms["sign"], kl, rtol=1e-10)


def test_neumann_orientation_option():
    flow, g = identity_flow(), Sphere(R)
    b = make_batch()
    assert neumann_loss(flow, g, g, b.x0, -b.n0, b.x1, -b.n1) < 1e-14
    flipped = neumann_loss(flow, g, g, b.x0, -b.n0, b.x1, -b.n1, orientation_agnostic=False)
    assert abs(flipped - 4.0) < 1e-12     # 1 - cos = 2 on each side


def test_batch_validation_and_weights():
    b = make_batch()
    with pytest.raises(ValueError, match="n0"):
        MorphBatch(b.x0, b.n0[:-1], b.x1, b.n1, b.xu0, b.xu1, b.xr, b.tr)
    with pytest.raises(ValueError, match="together"):
        MorphBatch(b.x0, b.n0, b.x1, b.n1, b.xu0, b.xu1, b.xr, b.tr, ts0=b.ts0)
    with pytest.raises(ValueError, match="tr"):
        MorphBatch(b.x0, b.n0, b.x1, b.n1, b.xu0, b.xu1, b.xr, b.tr[:-1])
    with pytest.raises(ValueError, match="ts1"):
        MorphBatch(b.x0, b.n0, b.x1, b.n1, b.xu0, b.xu1, b.xr, b.tr, b.ts0, b.ts1[:-1])
    with pytest.raises(ValueError, match="NaN"):
        MorphBatch(b.x0, b.n0, b.x1, b.n1, b.xu0.clone().fill_(float("nan")), b.xu1, b.xr, b.tr)
    with pytest.raises(ValueError, match="iso"):
        LossWeights(iso=-1.0)
    assert LossWeights().as_dict() == {"dirichlet": 1e4, "neumann": 1e2, "sign": 1e2, "iso": 1e1, "vol": 1.0,
                                       "time": 1e1, "landmarks": 1e4, "keyframes": 1e4, "bending": 0.0,
                                       "stretching": 0.0}
    b32 = b.to(dtype=torch.float32)
    assert b32.x0.dtype == torch.float32 and b32.landmarks[1].dtype == torch.float32
    with pytest.raises(ValueError, match="2D"):
        morph_losses(EFISFlow(dim=2, preset="ci").to(D), Sphere(R), Sphere(R), b)


def test_sample_morph_batch_split_and_determinism():
    m0 = trimesh.creation.icosphere(subdivisions=3, radius=R)
    m1 = trimesh.creation.box(extents=(0.8, 0.6, 0.7))
    lm = (np.zeros((3, 3)), np.ones((3, 3)) * 0.1)
    b = sample_morph_batch(m0, m1, 1001, seed=3, landmarks=lm, reg_bound=3.0, dtype=D, device="cpu")
    # the authors' split: ceil(0.45 n) surface and floor(0.45 n) off-surface points, halved per shape
    assert (len(b.x0), len(b.x1), len(b.xu0), len(b.xu1), len(b.xr)) == (225, 225, 225, 225, 1001 - 451 - 450)
    assert b.x0.dtype == D and b.landmarks[0].shape == (3, 3)
    r = b.x0.norm(dim=1)
    assert float(r.max()) <= R + 1e-9 and float(r.min()) > 0.98 * R        # on the icosphere
    assert torch.allclose(b.x1.abs().max(0).values, torch.tensor([0.4, 0.3, 0.35], dtype=D), atol=0.02)
    assert float(b.xu0.abs().max()) <= 1.0 and float(b.xu1.abs().max()) <= 1.0
    assert 2.5 < float(b.xr.abs().max()) <= 3.0                              # the random-time box [-3, 3]^3
    assert 0 <= float(b.tr.min()) and float(b.tr.max()) <= 1
    assert torch.allclose(b.ts0 + b.ts1, torch.ones(225, dtype=D))          # S1 samples go to 1 - m
    assert torch.allclose(b.n0.norm(dim=1), torch.ones(225, dtype=D))
    again = sample_morph_batch(m0, m1, 1001, seed=3, reg_bound=3.0, dtype=D, device="cpu")
    assert torch.equal(again.x0, b.x0) and torch.equal(again.ts0, b.ts0) and torch.equal(again.xr, b.xr)
    gen = torch.Generator().manual_seed(3)
    first = sample_morph_batch(m0, m1, 100, generator=gen, dtype=D, device="cpu")
    second = sample_morph_batch(m0, m1, 100, generator=gen, dtype=D, device="cpu")
    assert not torch.equal(first.x0, second.x0)
    with pytest.raises(ValueError, match=">= 10"):
        sample_morph_batch(m0, m1, 5)


# ------------------------------------------------------------------ keyframes (Eq. 14 over a sequence)
def _keyframe_case(F=4, K=7, seed=3):
    flow = perturbed_flow(seed=2, scale=0.1)
    g = torch.Generator().manual_seed(seed)
    times = torch.sort(torch.rand(F, generator=g, dtype=D)).values
    pts = 0.6 * (2 * torch.rand(F, K, 3, generator=g, dtype=D) - 1)
    return flow, times, pts


def test_keyframe_loss_with_two_keyframes_is_eq14():
    flow, _, pts = _keyframe_case(F=2)
    kf = keyframe_loss(flow, [0.0, 1.0], pts)
    lm = landmark_loss(flow, pts[0], pts[1])
    assert lm > 1e-3
    assert torch.allclose(kf, lm, rtol=1e-12, atol=0)


def test_keyframe_loss_matches_pairwise_sum():
    flow, times, pts = _keyframe_case(F=4)
    F_ = len(times)
    pairs = [(i, j) for i in range(F_) for j in range(i + 1, F_)]
    d = pts.shape[2]             # means over the K x (d + 1) space-time entries: the K x d mean times d / (d + 1)
    both = sum(((flow(pts[i], times[i], times[j] - times[i]) - pts[j]) ** 2).mean()
               + ((flow(pts[j], times[j], times[i] - times[j]) - pts[i]) ** 2).mean() for i, j in pairs) * d / (d + 1)
    one = sum(((flow(pts[i], times[i], times[j] - times[i]) - pts[j]) ** 2).mean() for i, j in pairs) * d / (d + 1)
    assert torch.allclose(keyframe_loss(flow, times, pts), both / len(pairs), rtol=1e-10, atol=0)
    assert torch.allclose(keyframe_loss(flow, times, pts, both_ways=False), one / len(pairs), rtol=1e-10, atol=0)


def test_keyframe_loss_zero_on_the_flows_own_trajectories():
    flow, times, pts = _keyframe_case(F=5)
    with torch.no_grad():
        track = torch.stack([flow(pts[0], times[0], t - times[0]) for t in times])   # phi((x, t_0), t - t_0)
    assert float(keyframe_loss(flow, times, track).detach()) < 1e-24          # the group law, in float64
    moved = track.clone()
    moved[2] += 0.01
    value = keyframe_loss(flow, times, moved)
    assert value > 1e-6
    value.backward()
    assert sum(float(p.grad.abs().sum()) for p in flow.parameters() if p.grad is not None) > 0


def test_keyframe_loss_validation():
    flow, times, pts = _keyframe_case(F=3)
    with pytest.raises(ValueError, match="distinct"):
        keyframe_loss(flow, [0.0, 0.5, 0.5], pts)
    with pytest.raises(ValueError, match="at least 2"):
        keyframe_loss(flow, [0.0], pts[:1])
    with pytest.raises(ValueError, match=r"\(F, K, 3\)"):
        keyframe_loss(flow, times, pts[..., :2])
    with pytest.raises(ValueError, match="shape"):
        keyframe_loss(flow, times[:2], pts)


def test_morph_losses_keyframe_term():
    flow, g0, g1, b = shifted_case()
    _, times, pts = _keyframe_case(F=3)
    kb = MorphBatch(b.x0, b.n0, b.x1, b.n1, b.xu0, b.xu1, b.xr, b.tr, b.ts0, b.ts1, b.landmarks, (times, pts))
    total, terms = morph_losses(flow, g0, g1, kb)
    total0, terms0 = morph_losses(flow, g0, g1, b)
    assert set(terms) == set(terms0) | {"keyframes"}
    assert torch.allclose(terms["keyframes"], keyframe_loss(flow, times, pts), rtol=1e-12)
    assert torch.allclose(total, total0 + 1e4 * terms["keyframes"], rtol=1e-10)
    only = LossWeights(0, 0, 0, 0, 0, 0, 0, keyframes=2.0)
    total_k, terms_k = morph_losses(flow, g0, g1, kb, only)
    assert set(terms_k) == {"keyframes"} and torch.allclose(total_k, 2.0 * terms["keyframes"])
    assert kb.to(dtype=torch.float32).keyframes[1].dtype == torch.float32


# ------------------------------------------------------------------ bending / stretching as regularisers
def _bend_case():
    flow = perturbed_flow(seed=4, scale=0.08)
    g0, g1 = Sphere(R).to(D), Sphere(R, centre=SHIFT).to(D)
    return flow, g0, g1, make_batch(centre1=SHIFT, seed=5)


def test_bend_stretch_off_by_default_and_on_by_weight():
    flow, g0, g1, b = _bend_case()
    _, terms = morph_losses(flow, g0, g1, b)
    assert "bending" not in terms and "stretching" not in terms
    w = LossWeights(bending=0.1, stretching=10.0)
    total, terms_bs = morph_losses(flow, g0, g1, b, w, bend_stretch_points=16)
    expect = bend_stretch_terms(flow, g0, g1, b, n_points=16)
    for k in ("bending", "stretching"):
        assert terms_bs[k] > 1e-8
        assert torch.allclose(terms_bs[k], expect[k], rtol=1e-10)
    assert torch.allclose(total, sum(w.as_dict()[k] * v for k, v in terms_bs.items()), rtol=1e-10)
    total.backward()
    assert sum(float(p.grad.abs().sum()) for p in flow.parameters() if p.grad is not None) > 0


def test_bend_stretch_zero_for_the_identity_flow():
    flow = identity_flow()
    g0, g1 = Sphere(R).to(D), Sphere(R, centre=SHIFT).to(D)
    out = bend_stretch_terms(flow, g0, g1, make_batch(centre1=SHIFT), n_points=12)
    assert float(out["bending"].detach()) < 1e-20 and float(out["stretching"].detach()) < 1e-20


def test_bend_stretch_sides_match_editing_and_a_direct_stretching():
    """S0's side is editing_energies as it is; S1's side, through the time-reversed flow, equals the
    stretching of D(x) = phi((x, t), 1 - t) at x = phi((x1, 1), t - 1) computed here by plain autograd."""
    flow, g0, g1, b = _bend_case()
    n = 6
    both = bend_stretch_terms(flow, g0, g1, b, n_points=n, weighting="none", reduction="frobenius")
    e0 = thin_shell.editing_energies(flow, g0, b.x0[:n], b.ts0[:n], weighting="none")
    direct = []
    for y, t in zip(b.x1[:n], b.ts1[:n]):
        x = flow(y[None], 1.0, t - 1.0)[0].detach()
        D_fn = lambda p: flow(p[None], t, 1.0 - t)[0]                                   # back to S1 at time 1
        J = torch.autograd.functional.jacobian(D_fn, x)                                 # (3, 3)
        grad_gt = torch.autograd.functional.jacobian(lambda p: g1(D_fn(p)[None])[0], x)
        nrm = grad_gt / grad_gt.norm()
        P = torch.eye(3, dtype=D) - torch.outer(nrm, nrm)
        direct.append(((P @ (torch.eye(3, dtype=D) - J.T @ J) @ P) ** 2).sum())
    s1 = torch.stack(direct).mean()
    assert s1 > 1e-6
    assert torch.allclose(both["stretching"], e0["stretching_mean"] + s1, rtol=1e-8)
    with pytest.raises(ValueError, match="n_points"):
        bend_stretch_terms(flow, g0, g1, b, n_points=0)


def test_bend_stretch_reduced_as_editing():
    """One convention in morphing and editing, the authors': a mean over the N x d x d entries, i.e. the
    per-point squared Frobenius norm over d^2; ``reduction="frobenius"`` is the per-point norm (9x in 3D)."""
    flow, g0, g1, b = _bend_case()
    n = 6
    entries = bend_stretch_terms(flow, g0, g1, b, n_points=n)
    frob = bend_stretch_terms(flow, g0, g1, b, n_points=n, reduction="frobenius")
    # the authors' ((w M)**2).mean() over (N, 3, 3) matrices, from S0's side, written out here
    geom = thin_shell.edit_geometry(flow, g0, b.x0[:n], b.ts0[:n], "advected")
    w = thin_shell.change_of_variables_weight(geom, "paper")
    P = geom.P
    M = P @ (torch.eye(3, dtype=D) - geom.J_D.transpose(1, 2) @ geom.J_D) @ P          # (N, 3, 3)
    side0 = (w[:, None, None] * M.pow(2)).mean()                                         # w L, mean over entries
    assert side0 > 1e-8 and entries["stretching"] - side0 > 1e-8                         # both sides count
    for k in ("bending", "stretching"):
        assert entries[k] > 1e-10
        assert torch.allclose(frob[k], 9.0 * entries[k], rtol=1e-12)
    # S1's side equals the time-reversed S0 formula; S0's side is the written-out entries mean
    s0_frob = thin_shell.editing_energies(flow, g0, b.x0[:n], b.ts0[:n])["stretching_mean"]
    assert torch.allclose(side0, s0_frob / 9.0, rtol=1e-8)
    # and the editing loss's convention is the same
    from efis_nb.edit.task import EditConfig
    assert EditConfig().reduction == "entries"
    with pytest.raises(ValueError, match="reduction"):
        bend_stretch_terms(flow, g0, g1, b, n_points=n, reduction="sum")
