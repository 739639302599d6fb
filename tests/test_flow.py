"""The flow's contract (efis_nb/flow/efis_flow.py docstring), checked in float64 on flows that really deform space.

Every check runs on flows whose zero-initialised last layers were randomised (``perturb_``): on the
identity initialisation the identity, group-law and inverse checks would pass trivially, so each test
also asserts that the flow moves points by a clear margin.
"""
import dataclasses
import math

import pytest
import torch

from efis_nb import EFISFlow
from efis_nb.flow.coupling import PAPER_MASKS_3D, default_masks
from efis_nb.flow.efis_flow import PRESETS

# (dim, preset overrides, perturbation scale): the paper network and a smaller one, in 2D and 3D.
CASES = [
    (2, dict(preset="paper"), 0.05),   # larger scales make Jacobians of ~1e3 at w0 = 60: ill-conditioned
    (3, dict(preset="paper"), 0.05),
    (2, dict(preset="laptop"), 0.2),
    (3, dict(preset="ci", n_layers=7, width=24, depth=3), 0.15),
]
IDS = [f"{d}d-{o['preset']}" for d, o, _ in CASES]
N = 40


def make_flow(dim, overrides, scale, seed=0):
    torch.manual_seed(seed)                  # the SIREN initialisation draws from the global generator
    flow = EFISFlow(dim=dim, **overrides).double()
    flow.perturb_(scale, torch.Generator().manual_seed(seed))
    return flow


def points(dim, n=N, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, dim, generator=g, dtype=torch.float64) * 2 - 1


def times(n, lo, hi, seed):
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)


def block_diagonal_jacobian(fn, x):
    """Per-point Jacobians (N, d, d) of a pointwise map, from torch.func.jacrev over the batch."""
    full = torch.func.jacrev(fn)(x)                     # (N, d, N, d)
    idx = torch.arange(x.shape[0])
    return full[idx, :, idx, :]


@pytest.fixture(params=CASES, ids=IDS)
def case(request):
    dim, overrides, scale = request.param
    return make_flow(dim, overrides, scale), points(dim)


def test_perturbed_flow_deforms_space(case):
    flow, x = case
    for t in (0.0, 0.5, 1.0):
        moved = (flow.psi(x, t)[0] - x).norm(dim=1)
        assert moved.mean() > 0.05, "psi_t is (nearly) the identity: the checks below would be trivial"
    assert (flow(x, 0.0, 1.0) - x).norm(dim=1).mean() > 0.05


def test_identity_initialisation_is_exact():
    for dim in (2, 3):
        flow = EFISFlow(dim=dim, preset="ci").double()
        x = points(dim)
        for t in (-0.5, 0.0, 0.3, 1.0, 2.0):
            y, logdet = flow.psi(x, t)
            assert torch.equal(y, x)
            assert torch.equal(logdet, torch.zeros_like(logdet))


def test_identity_at_t0(case):
    """phi(p, 0) = p."""
    flow, x = case
    for t0 in (0.0, 0.37, 1.0):
        assert (flow(x, t0, 0.0) - x).abs().max() < 1e-10


def test_group_law(case):
    """phi(phi(p, s), t) = phi(p, s + t), with scalar and per-point times."""
    flow, x = case
    n = x.shape[0]
    for t0, s, t in [(0.0, 0.3, 0.5), (0.2, -0.15, 0.7), (1.0, -0.6, -0.4)]:
        lhs = flow(flow(x, t0, s), t0 + s, t)
        rhs = flow(x, t0, s + t)
        assert (lhs - rhs).abs().max() < 1e-10
    t0, s, t = times(n, 0, 1, 2), times(n, -0.5, 0.5, 3), times(n, -0.5, 0.5, 4)
    lhs = flow(flow(x, t0, s), t0 + s, t)
    assert (lhs - flow(x, t0, s + t)).abs().max() < 1e-10


def test_inverse(case):
    """phi^{-1}(p, t) = phi(p, -t), and psi_t^{-1}(psi_t(x)) = x."""
    flow, x = case
    n = x.shape[0]
    t0, t = times(n, 0, 1, 5), times(n, -1, 1, 6)
    assert (flow(flow(x, t0, t), t0 + t, -t) - x).abs().max() < 1e-10
    y, _ = flow.psi(x, t)
    assert (flow.psi_inv(y, t)[0] - x).abs().max() < 1e-10


def test_logdet_matches_torch_func_jacobian(case):
    flow, x = case
    t = 0.6
    J_ref = block_diagonal_jacobian(lambda X: flow.psi(X, t)[0], x)
    _, logdet = flow.psi(x, t)
    sign, logabs = torch.linalg.slogdet(J_ref)
    assert (sign > 0).all(), "coupling flows preserve orientation"
    assert (logdet - logabs).abs().max() < 1e-8 * max(1.0, logabs.abs().max().item())
    assert logabs.abs().max() > 1e-3, "log-det is trivially zero: the check would be vacuous"
    # inverse log-det at y equals minus the forward one at x
    y = flow.psi(x, t)[0]
    _, logdet_inv = flow.psi_inv(y, t)
    assert (logdet_inv + logdet).abs().max() < 1e-10
    # phi's log-det: log|det J_psi_{t0+t}(z)| - log|det J_psi_{t0}(z)| at z = psi_{t0}^{-1}(x). (The
    # Jacobian of the composition itself is too ill-conditioned at w0 = 60 for slogdet to be a reference.)
    _, ld_phi = flow.phi(x, 0.2, 0.5, with_logdet=True)
    z = flow.psi_inv(x, 0.2)[0].detach()
    ld_ref = (torch.linalg.slogdet(block_diagonal_jacobian(lambda X: flow.psi(X, 0.7)[0], z))[1]
              - torch.linalg.slogdet(block_diagonal_jacobian(lambda X: flow.psi(X, 0.2)[0], z))[1])
    assert (ld_phi - ld_ref).abs().max() < 1e-8 * max(1.0, ld_ref.abs().max().item())


def test_jacobian_matches_torch_func(case):
    flow, x = case
    t = times(x.shape[0], 0, 1, 7)
    J_ref = block_diagonal_jacobian(lambda X: flow.psi(X, t)[0], x)
    J = flow.jacobian(x, t)
    assert J.shape == (x.shape[0], flow.dim, flow.dim)
    assert (J - J_ref).abs().max() < 1e-9 * max(1.0, J_ref.abs().max().item())
    assert (J_ref - torch.eye(flow.dim, dtype=J.dtype)).abs().max() > 1e-2


def test_dpsi_dt_matches_forward_mode(case):
    flow, x = case
    t = times(x.shape[0], 0, 1, 8)
    _, d_ref = torch.func.jvp(lambda s: flow.psi(x, s)[0], (t,), (torch.ones_like(t),))
    assert (flow.dpsi_dt(x, t) - d_ref).abs().max() < 1e-9 * max(1.0, d_ref.abs().max().item())
    y, logdet, J, dy_dt = flow.psi_derivatives(x, t)
    assert (dy_dt - d_ref).abs().max() < 1e-9 * max(1.0, d_ref.abs().max().item())
    y_ref, ld_ref = flow.psi(x, t)
    assert torch.allclose(y, y_ref, rtol=0, atol=1e-12) and torch.allclose(logdet, ld_ref, rtol=0, atol=1e-12)
    assert d_ref.abs().max() > 1e-2
    # without the time direction: same y, log-det and J (the x; y; z layers skip their time column)
    y2, ld2, J2, none = flow.psi_derivatives(x, t, with_dt=False)
    assert none is None
    assert (J2 - J).abs().max() < 1e-12 * max(1.0, J.abs().max().item())
    assert torch.equal(y2, y) and torch.equal(ld2, logdet)


def test_no_grad_evaluation_equals_the_recorded_one(case):
    """Without autograd the layers write into a shared workspace: same numbers as the recorded path."""
    flow, x = case
    t = times(x.shape[0], 0, 1, 13)
    with torch.no_grad():
        fast = (flow(x, 0.2, t), *flow.psi(x, t), *flow.psi_inv(x, t))
    ref = (flow(x, 0.2, t), *flow.psi(x, t), *flow.psi_inv(x, t))
    assert all(r.requires_grad for r in ref)
    for a, b in zip(fast, ref):
        assert torch.allclose(a, b.detach(), rtol=0, atol=1e-12)
    assert (fast[0] - x).abs().max() > 1e-2


def test_inverse_jacobian_matches_torch_func(case):
    flow, x = case
    t = times(x.shape[0], 0, 1, 11)
    J_ref = block_diagonal_jacobian(lambda Y: flow.psi_inv(Y, t)[0], x)
    z, logdet, J_inv = flow.psi_inv_derivatives(x, t)
    assert J_inv.shape == (x.shape[0], flow.dim, flow.dim)
    assert (J_inv - J_ref).abs().max() < 1e-9 * max(1.0, J_ref.abs().max().item())
    z_ref, ld_ref = flow.psi_inv(x, t)
    assert (z - z_ref).abs().max() < 1e-12 and (logdet - ld_ref).abs().max() < 1e-12
    # it is the inverse of the forward Jacobian at z
    J = flow.jacobian(z, t)
    eye = torch.eye(flow.dim, dtype=J.dtype)
    assert (J @ J_inv - eye).abs().max() < 1e-9 * max(1.0, J.abs().max().item() * J_inv.abs().max().item())
    assert (J_ref - eye).abs().max() > 1e-2


def test_inverse_derivatives_train_through_parameters():
    flow = make_flow(3, dict(preset="ci"), 0.3)
    y = points(3, n=16)
    t = times(16, 0, 1, 12)
    params = list(flow.parameters())
    J_ref = block_diagonal_jacobian(lambda Y: flow.psi_inv(Y, t)[0], y)
    g_ref = torch.autograd.grad(J_ref.square().sum(), params)
    g = torch.autograd.grad(flow.psi_inv_derivatives(y, t)[2].square().sum(), params)
    for a, b in zip(g, g_ref):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-10)
    assert sum(b.abs().sum() for b in g_ref) > 0


@pytest.mark.parametrize("with_bias", [True, False])
def test_narrow_product_backward_and_double_backward(with_bias):
    """The narrow output product's hand-written backward ((g^T a)^T for the weight) matches autograd's,
    to first and second order."""
    from efis_nb.flow.coupling import _NarrowProduct

    gen = torch.Generator().manual_seed(3)
    a = torch.randn(2, 6, 5, dtype=torch.float64, generator=gen, requires_grad=True)
    w = torch.randn(2, 5, 2, dtype=torch.float64, generator=gen, requires_grad=True)
    b = torch.randn(2, 1, 2, dtype=torch.float64, generator=gen, requires_grad=True) if with_bias else None
    inputs = (b, a, w) if with_bias else (a, w)

    def f(*args):
        return _NarrowProduct.apply(*(args if with_bias else (None, *args)))

    assert torch.autograd.gradcheck(f, inputs)
    assert torch.autograd.gradgradcheck(f, inputs)
    assert torch.autograd.gradcheck(f, inputs, check_forward_ad=True, check_backward_ad=False)
    ref = torch.bmm(a, w) + (b if with_bias else 0.0)
    assert torch.allclose(f(*inputs), ref, rtol=1e-14, atol=0)


def test_sincos_backward_and_double_backward():
    """The fused (sin, cos) of the forward-mode path differentiates like torch.sin / torch.cos, twice."""
    from efis_nb.flow.coupling import _SinCos

    z = torch.randn(7, 5, dtype=torch.float64, requires_grad=True)

    def f(z):
        s, c = _SinCos.apply(z)
        return (s * z).sum() + (c.square() * z).sum()

    def f_ref(z):
        return (torch.sin(z) * z).sum() + (torch.cos(z).square() * z).sum()

    assert torch.autograd.gradcheck(lambda z: _SinCos.apply(z), (z,))
    assert torch.autograd.gradgradcheck(lambda z: _SinCos.apply(z), (z,))
    (g,) = torch.autograd.grad(f(z), z, create_graph=True)
    (g_ref,) = torch.autograd.grad(f_ref(z), z, create_graph=True)
    assert torch.allclose(g, g_ref, rtol=1e-12, atol=1e-12)
    (h,) = torch.autograd.grad(g.sum(), z)
    (h_ref,) = torch.autograd.grad(g_ref.sum(), z)
    assert torch.allclose(h, h_ref, rtol=1e-12, atol=1e-12)


def test_derivatives_train_through_parameters():
    """Gradients w.r.t. parameters of losses on J and d/dt equal those of an autograd reference."""
    flow = make_flow(3, dict(preset="ci"), 0.3)
    x = points(3, n=16)
    t = times(16, 0, 1, 9)

    def reference_loss():
        J = block_diagonal_jacobian(lambda X: flow.psi(X, t)[0], x)
        _, dt = torch.func.jvp(lambda s: flow.psi(x, s)[0], (t,), (torch.ones_like(t),))
        return (J.square().sum() + dt.square().sum())

    params = [p for p in flow.parameters()]
    g_ref = torch.autograd.grad(reference_loss(), params)
    _, _, J, dt = flow.psi_derivatives(x, t)
    g = torch.autograd.grad(J.square().sum() + dt.square().sum(), params)
    for a, b in zip(g, g_ref):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-10)
    assert sum(b.abs().sum() for b in g_ref) > 0


def test_per_point_times_equal_scalar_times():
    flow = make_flow(2, dict(preset="ci"), 0.3)
    x = points(2)
    t0 = times(N, 0, 1, 10)
    t = times(N, -0.5, 0.5, 11)
    y = flow(x, t0, t)
    for i in (0, 17, N - 1):
        yi = flow(x[i:i + 1], float(t0[i]), float(t[i]))
        # batched vs single-row BLAS summation order, amplified by the flow's Jacobians (up to ~1e2 here):
        # round-off reaches ~5e-11 for some weights; a wrong per-point time would differ by ~1e-1
        assert torch.allclose(y[i:i + 1], yi, rtol=0, atol=1e-9)
    assert torch.equal(flow(x, t0[:, None], t[:, None]), y)


def test_float32_roundtrip_is_accurate():
    flow = EFISFlow(dim=3, preset="laptop").perturb_(0.2, torch.Generator().manual_seed(0))
    x = points(3).float()
    err = (flow(flow(x, 0.0, 1.0), 1.0, -1.0) - x).abs().max()
    assert err < 1e-4


def test_paper_preset_parameter_count():
    # 411,684 in 3D: Table 2 lists 421,302 for the authors' masked-input variant (see efis_nb/flow/efis_flow.py).
    assert EFISFlow(dim=3, preset="paper").num_parameters() == 411_684
    assert abs(EFISFlow(dim=3, preset="paper").num_parameters() - 421_302) / 421_302 < 0.03
    cfg = EFISFlow(dim=3, preset="paper").config
    assert (cfg.n_layers, cfg.width, cfg.depth, cfg.w0) == (12, 128, 2, 60.0)
    assert default_masks(3, 12) == PAPER_MASKS_3D * 2
    assert default_masks(2, 4) == ((0,), (1,), (0,), (1,))


def test_mask_order_paper_preset_follows_the_authors():
    """The authors' archi [full, 2, 2] (RealNVP.py: masks [1,0,1,1], [0,1,0,1], [0,1,1,1], [1,0,0,1],
    [1,1,0,1], [0,0,1,1], 1 = kept, the last entry time): xz; y; yz; x; xy; z, twice, at the paper preset;
    the paper text's order at laptop and ci (measured the same, PRESETS); 2D is x; y either way."""
    full = [[1, 0, 1, 1], [0, 1, 0, 1], [0, 1, 1, 1], [1, 0, 0, 1], [1, 1, 0, 1], [0, 0, 1, 1]]
    theirs = tuple(tuple(i for i in range(3) if m[i] == 1) for m in full * 2)
    assert tuple(layer.kept for layer in EFISFlow(3, "paper").layers) == theirs
    assert default_masks(3, 12, "authors") == theirs
    assert tuple(layer.kept for layer in EFISFlow(3, "laptop").layers) == PAPER_MASKS_3D
    assert tuple(layer.kept for layer in EFISFlow(3, "ci", mask_order="authors").layers) == theirs[:6]
    assert default_masks(2, 4, "authors") == default_masks(2, 4)
    # a config saved before the option rebuilds in the order it was built in
    old = dataclasses.asdict(EFISFlow(3, "paper").config)
    del old["mask_order"]
    assert tuple(layer.kept for layer in EFISFlow.from_config(old).layers) == PAPER_MASKS_3D * 2
    with pytest.raises(ValueError, match="mask_order"):
        EFISFlow(3, "ci", mask_order="random")


def test_the_authors_layout_rebuilds_table_2s_count():
    # Their coupling layer: s and v nets each (masked x, t) -> d values, SIRENs 2 x 128, plus two frozen
    # mask tensors of d + 1 entries held as parameters; 12 layers. 421,032 = Table 2's 421,302, two digits
    # swapped (efis_nb/flow/efis_flow.py, PRESETS).
    from torch import nn

    class AuthorsLayer(nn.Module):
        def __init__(self, d=3, w=128):
            super().__init__()
            self.s = nn.Sequential(nn.Linear(d + 1, w), nn.Linear(w, w), nn.Linear(w, d))
            self.v = nn.Sequential(nn.Linear(d + 1, w), nn.Linear(w, w), nn.Linear(w, d))
            self.mask = nn.Parameter(torch.zeros(d + 1), requires_grad=False)
            self.mask_inv = nn.Parameter(torch.ones(d + 1), requires_grad=False)

    layers = nn.ModuleList(AuthorsLayer() for _ in range(12))
    total = sum(p.numel() for p in layers.parameters())
    trainable = sum(p.numel() for p in layers.parameters() if p.requires_grad)
    assert (trainable, total) == (420_936, 421_032)
    assert sorted(str(total)) == sorted("421302") and total != 421_302
    assert trainable - EFISFlow(dim=3, preset="paper").num_parameters() == 9_252


def test_analytic_count_formula():
    # Each s or v net: (|I|+1 -> W) + (depth-1) x (W -> W) + (W -> |J|), weights and biases.
    for dim, preset in [(2, "laptop"), (3, "ci"), (4, "ci")]:
        flow = EFISFlow(dim=dim, preset=preset)
        c = flow.config
        expect = 0
        for kept in c.resolved_masks():
            i, j = len(kept) + 1, dim - len(kept)
            expect += 2 * ((i + 1) * c.width + (c.depth - 1) * (c.width + 1) * c.width + (c.width + 1) * j)
        assert flow.num_parameters() == expect


def test_any_dimension():
    flow = make_flow(4, dict(preset="ci"), 0.3)
    x = points(4)
    assert (flow(flow(x, 0.0, 0.4), 0.4, 0.5) - flow(x, 0.0, 0.9)).abs().max() < 1e-10
    assert (flow(x, 0.0, 0.9) - x).abs().max() > 1e-2


def test_from_config_rebuilds_same_architecture():
    flow = make_flow(3, dict(preset="ci", w0=12.0), 0.3)
    clone = EFISFlow.from_config(flow.config).double()
    clone.load_state_dict(flow.state_dict())
    x = points(3)
    assert torch.equal(clone(x, 0.1, 0.5), flow(x, 0.1, 0.5))


@pytest.mark.parametrize("bad, match", [
    (lambda: torch.zeros(5, 2, dtype=torch.float64), r"shape \(N, 3\).*got \(5, 2\)"),
    (lambda: torch.zeros(5, dtype=torch.float64), r"shape \(N, 3\).*got \(5,\)"),
    (lambda: torch.tensor([[0.0, float("nan"), 0.0]], dtype=torch.float64), "NaN"),
    (lambda: torch.zeros(5, 3, dtype=torch.float32), "dtype"),
    (lambda: [[0.0, 0.0, 0.0]], "torch.Tensor"),
])
def test_bad_points_raise_clear_errors(bad, match):
    flow = EFISFlow(dim=3, preset="ci").double()
    with pytest.raises((ValueError, TypeError), match=match):
        flow(bad(), 0.0, 1.0)


def test_bad_times_and_options_raise_clear_errors():
    flow = EFISFlow(dim=2, preset="ci").double()
    x = points(2, n=5)
    with pytest.raises(ValueError, match=r"shape \(5,\) or \(5, 1\).*got shape \(4,\)"):
        flow(x, 0.0, torch.zeros(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="t0 contains NaN"):
        flow(x, float("nan"), 1.0)
    with pytest.raises(ValueError, match="dim >= 2"):
        EFISFlow(dim=1)
    with pytest.raises(ValueError, match="unknown flow preset"):
        EFISFlow(dim=2, preset="huge")
    with pytest.raises(TypeError, match="unknown EFISFlow option.*widht"):
        EFISFlow(dim=2, widht=3)
    with pytest.raises(ValueError, match="non-empty proper subset"):
        EFISFlow(dim=2, masks=[(0, 1)])
    with pytest.raises(ValueError, match="one kept block per layer: expected 3, got 2"):
        EFISFlow(dim=2, n_layers=3, masks=[(0,), (1,)])
    assert set(PRESETS) == {"paper", "laptop", "ci"}
    assert math.isfinite(flow.num_parameters())
