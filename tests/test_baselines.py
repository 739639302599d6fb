"""The comparison backbones of Sec. 9 / Table 2 (efis_nb/baselines/table2.py), in float64 on small models.

What each backbone should and should not satisfy (module docstring of efis_nb.baselines.table2):
Neural Flow: identity at t = 0 and inverse exact, group law exact when evaluated as the paper does
(F_{t0+t} o F_{t0}^{-1}), broken as a trajectory map F(x, t); NODE: flow laws up to the solver
tolerance, at a cost in velocity evaluations; iResNet: flow laws up to the fixed-point error, residuals
1/coeff-contractive; NCF: a flow exactly. Every model is perturbed first, and each test checks that it
really moves points.
Costs are compared by counting evaluations, never by wall-clock time.
"""
import functools
import itertools
import math

import pytest
import torch

from efis_nb import EFISFlow
from efis_nb.baselines.iresnet import IResNetFlow
from efis_nb.baselines.ncf import NeuralConjugateFlow
from efis_nb.baselines.neural_flow import NeuralFlow
from efis_nb.baselines.node import NODEFlow
from efis_nb.baselines.table2 import (
    PAPER_TABLE2,
    TABLE2_MODELS,
    compare_backbones,
    format_table,
    similar_size_models,
)

N = 64


def points(dim, n=N, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, dim, generator=g, dtype=torch.float64) * 2 - 1


def times_ts(n=N, seed=2):
    """t uniform in [0, 1] and s with t + s in [0, 1] (the domain of Eq. 21)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(n, generator=g, dtype=torch.float64)
    s = torch.rand(n, generator=g, dtype=torch.float64) * (1 - t)
    return t, s


def sq(a, b):
    """Mean squared distance, the Monte Carlo form of Eq. (20, 21)."""
    return float(((a - b) ** 2).sum(dim=1).mean().detach())


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def neural_flow(dim, scale=0.5, seed=0, **kw):
    torch.manual_seed(seed)
    return NeuralFlow(dim, "ci", n_layers=4, width=16, **kw).double().perturb_(scale, gen(seed))


def node(dim=2, tol=1e-6, seed=0, **kw):
    """A small tanh NODE (solver properties; the authors' SIREN velocity is built in the sizing tests)."""
    torch.manual_seed(seed)
    kw = {"activation": "tanh", **kw}
    return NODEFlow(dim, width=16, depth=2, rtol=tol, atol=tol, **kw).double().perturb_(1.0, gen(seed))


def iresnet(dim=2, seed=0, **kw):
    torch.manual_seed(seed)
    return IResNetFlow(dim, n_blocks=3, width=16, depth=2, **kw).double().perturb_(2.0, gen(seed))


# ---------------------------------------------------------------------------------------------- Neural Flow
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("time_embedding", ["linear", "tanh"])
def test_neural_flow_laws_in_both_evaluations(dim, time_embedding):
    traj = neural_flow(dim, evaluation="trajectory", time_embedding=time_embedding)
    flow = neural_flow(dim, time_embedding=time_embedding)              # the paper's evaluation
    flow.load_state_dict(traj.state_dict())
    x = points(dim)
    t, s = times_ts()
    y = traj(x, 0.0, t)
    assert (y - x).norm(dim=1).mean() > 0.05, "the perturbed Neural Flow barely moves points"
    assert torch.equal(traj(x, 0.0, 0.0), x), "u(0) = 0 must make F(., 0) the identity exactly"
    assert torch.allclose(flow(x, 0.0, t), y, rtol=0, atol=1e-14)       # from t0 = 0 both are F(x, t)
    assert sq(traj.inverse(y, 0.0, t), x) < 1e-20                       # E_inv at round-off
    e_group = sq(traj(traj(x, 0.0, t), t, s), traj(x, 0.0, t + s))      # F(F(x,t),s) vs F(x,t+s)
    assert e_group > 1e-4, f"F(x, t) has no group law, yet E_group = {e_group:.2e}"
    assert torch.equal(traj(x, 0.7, t), traj(x, 0.0, t))                # t0 is ignored by F(x, t)
    # F_{t0+t} o F_{t0}^{-1}: a flow by construction (Table 2's NF column), E_group at round-off
    assert sq(flow(flow(x, 0.0, t), t, s), flow(x, 0.0, t + s)) < 1e-24
    assert sq(flow.inverse(flow(x, 0.3, t), 0.3, t), x) < 1e-24
    assert sq(flow(x, 0.7, 0.0), x) < 1e-26


def test_neural_flow_linear_time_factor_is_the_papers():
    """Eq. (A10) with u(t) = t: the layer's log-scale is t s(x_I, t), so log det F(., t) = t sum s, and the
    model has exactly EFIS's parameters (Table 2: 421,302 for both)."""
    m = neural_flow(3)
    x = points(3, n=16)
    layer = m.layers[0]
    t = torch.full((16, 1), 0.4, dtype=torch.float64)
    s_, _, _, _ = layer._nets(torch.cat([x[:, layer._I], t], dim=1))
    assert torch.allclose(layer(x, t)[1], 0.4 * s_.sum(1), rtol=1e-12)
    e = EFISFlow(3, "ci", n_layers=4, width=16)
    assert m.num_parameters() == e.num_parameters()
    assert neural_flow(3, time_embedding="tanh").num_parameters() > e.num_parameters()


def test_neural_flow_logdet_matches_autograd_jacobian():
    m = neural_flow(3)
    x = points(3, n=8)
    t = torch.full((8,), 0.6, dtype=torch.float64)
    y, logdet = m.F(x, t)
    J = torch.stack([torch.autograd.functional.jacobian(lambda p: m.F(p[None], 0.6)[0][0], xi) for xi in x])
    assert torch.allclose(logdet, torch.linalg.slogdet(J)[1], atol=1e-10)
    x_back, logdet_inv = m.F_inv(y, t)
    assert torch.allclose(x_back, x, atol=1e-12)
    assert torch.allclose(logdet_inv, -logdet, atol=1e-10)


# ---------------------------------------------------------------------------------------------- NODE
def test_node_identity_at_zero_and_flow_laws_improve_with_tolerance():
    loose = node(tol=1e-4)
    tight = node(tol=1e-10)
    tight.load_state_dict(loose.state_dict())                            # same velocity field
    x = points(2)
    t, s = times_ts()
    assert torch.equal(loose(x, 0.3, 0.0), x)                            # zero velocity over zero time
    errors, nfes = {}, {}
    for name, m in (("loose", loose), ("tight", tight)):
        y = m(x, 0.0, t)
        nfes[name] = m.nfe
        assert (y - x).norm(dim=1).mean() > 0.05
        errors[name] = (sq(m.inverse(y, 0.0, t), x), sq(m(m(x, 0.0, t), t, s), m(x, 0.0, t + s)))
    e_inv, e_group = errors["tight"]
    assert e_inv < 1e-16 and e_group < 1e-16, errors                     # tolerance 1e-10 -> ~1e-18
    assert e_inv < 1e-3 * errors["loose"][0] and e_group < 1e-3 * errors["loose"][1], errors
    assert nfes["tight"] > nfes["loose"] > 2, nfes                       # EFIS: 2 network passes


def test_node_adjoint_gradients_match_direct_backprop():
    direct = node(tol=1e-10)
    adj = node(tol=1e-10, adjoint=True)
    adj.load_state_dict(direct.state_dict())
    x = points(2, n=32)
    t = torch.linspace(0.1, 1.0, 32, dtype=torch.float64)
    grads = []
    for m in (direct, adj):
        xg = x.clone().requires_grad_(True)
        m(xg, 0.0, t).pow(2).sum().backward()
        grads.append([xg.grad] + [p.grad for p in m.parameters()])
    for a, b in zip(*grads):
        assert torch.allclose(a, b, atol=1e-6, rtol=1e-6)
    t_grad = t.clone().requires_grad_(True)
    with pytest.raises(ValueError, match="adjoint"):
        adj(x, 0.0, t_grad)


# ---------------------------------------------------------------------------------------------- iResNet
def _jacobian_spectral_norm(g, x, n_iter=60):
    """Largest singular value of d g / dx at each point (N,), by power iteration on J^T J (autograd)."""
    v = torch.randn(x.shape, generator=gen(5), dtype=x.dtype)
    v = v / v.norm(dim=1, keepdim=True)
    for _ in range(n_iter):
        xg = x.detach().requires_grad_(True)
        _, Jv = torch.autograd.functional.jvp(g, xg, v)
        _, JtJv = torch.autograd.functional.vjp(g, xg, Jv)
        v = JtJv / JtJv.norm(dim=1, keepdim=True)
    _, Jv = torch.autograd.functional.jvp(g, x, v)
    return Jv.norm(dim=1)


def test_iresnet_residuals_are_contractions():
    m = iresnet(3, coeff=0.9)
    m.eval()
    x = points(3, n=32)
    t = torch.full((32, 1), 0.4, dtype=torch.float64)
    bounds = m.lipschitz_bounds()
    assert all(0.0 < b <= 0.9 * (1 + 1e-6) for b in bounds), bounds
    for block, bound in zip(m.blocks, bounds):
        sigma = _jacobian_spectral_norm(functools.partial(block.g, t=t), x)
        assert float(sigma.max()) <= bound * (1 + 1e-9), (float(sigma.max()), bound)
        assert float(sigma.max()) > 1e-3, "the perturbed residual is (nearly) zero"


def test_iresnet_lipschitz_bound_is_attained_and_below_one():
    """A residual where the bound is tight: g = c tanh(gamma) A^T A x / ||A||^2 (ELU in its linear part)."""
    torch.manual_seed(0)
    m = IResNetFlow(2, n_blocks=1, width=5, depth=1, coeff=0.9).double().eval()
    first, last = m.blocks[0].linears
    A = torch.randn(5, 2, generator=gen(4), dtype=torch.float64)
    with torch.no_grad():
        first.parametrizations.weight.original.copy_(torch.cat([A, torch.zeros(5, 1, dtype=A.dtype)], 1))
        first.bias.fill_(10.0)                             # pre-activations > 0 on [-1, 1]^2: ELU' = 1
        last.parametrizations.weight.original.copy_(A.T)
        last.bias.zero_()
        m.blocks[0].gain.fill_(20.0)                       # tanh(gamma) = 1 to round-off
    m.refresh_spectral_norms_()
    x = points(2, n=16)
    t = torch.full((16, 1), 0.5, dtype=torch.float64)
    sigma = _jacobian_spectral_norm(functools.partial(m.blocks[0].g, t=t), x)
    assert torch.allclose(sigma, torch.full_like(sigma, 0.9), atol=1e-9), sigma
    assert m.lipschitz_bounds()[0] == pytest.approx(0.9, abs=1e-9)


def test_iresnet_errors_decrease_with_fixed_point_iterations():
    x = points(2)
    t, s = times_ts()
    base = iresnet(2, tol=0.0)
    e_inv, e_group = [], []
    for n_iter in (1, 3, 10, 40):
        m = iresnet(2, n_iter=n_iter, tol=0.0)
        m.load_state_dict(base.state_dict())
        y = m(x, 0.0, t)
        assert m.fixed_point_iterations == [n_iter] * 3
        e_inv.append(sq(m.inverse(y, 0.0, t), x))
        e_group.append(sq(m(m(x, 0.0, t), t, s), m(x, 0.0, t + s)))
    assert sq(m(x, 0.0, t), x) > 1e-3, "the perturbed iResNet barely moves points"
    for errs in (e_inv, e_group):
        assert all(b < a for a, b in itertools.pairwise(errs)), errs
        assert errs[0] > 1e-6 and errs[-1] < 1e-20, errs
    # with the default tolerance the iteration stops early, at round-off
    m = iresnet(2)
    m.load_state_dict(base.state_dict())
    y = m(x, 0.0, t)
    assert max(m.fixed_point_iterations) < m.n_iter and sq(m.inverse(y, 0.0, t), x) < 1e-24


def test_iresnet_authors_settings():
    """The authors' iResNet (src/models/iResNet.py): 6 blocks of spectral-normalised Linear(44, 256),
    Linear(256, 256), Linear(256, 3) on a 5-frequency encoding of (x, t), no gain factor (an untrained
    random draw, not the identity), one power iteration per layer evaluation from random vectors (the
    legacy ``nn.utils.spectral_norm`` hook in training mode), exactly 15 fixed-point iterations."""
    torch.manual_seed(0)
    m = IResNetFlow.authors(3)
    assert (len(m.blocks), m.width, m.depth, m.pos_enc_freq, m.n_iter, m.tol) == (6, 256, 2, 5, 15, 0.0)
    assert (m.gain, m.power_iteration, m.coeff, m.authors_draw) == (False, "per_call", 1.0, True)
    assert [tuple(lin.weight.shape) for lin in m.blocks[0].linears] == [(256, 44), (256, 256), (3, 256)]
    assert m.num_parameters() == 6 * (44 * 256 + 256 + 256 * 256 + 256 + 256 * 3 + 3) == 468_498
    small = IResNetFlow.authors(2, "ci", width=12).double()
    assert small.perturb_(2.0, gen(0)) is small                          # nothing to perturb: a draw
    x = points(2, n=16)
    sn = small.blocks[0].linears[1].parametrizations.weight[0]
    u0 = sn._u.clone()
    y = small(x, 0.0, 0.6)
    assert small.fixed_point_iterations == [15] * 6 and sq(y, x) > 1e-6          # not the identity
    assert not torch.equal(sn._u, u0)                                    # the power iteration advanced
    # random start, one step per evaluation: sigma is underestimated at first, then converges
    W = small.blocks[0].linears[1].parametrizations.weight.original.detach()
    sigma = float(torch.linalg.matrix_norm(W, ord=2))
    fresh = IResNetFlow.authors(2, "ci", width=12).double()
    lin = fresh.blocks[0].linears[1]
    with torch.no_grad():
        lin.parametrizations.weight.original.copy_(W)
        first = float(torch.linalg.matrix_norm(lin.weight, ord=2))       # after one step
        for _ in range(200):
            last = float(torch.linalg.matrix_norm(lin.weight, ord=2))
    assert first > last * (1 + 1e-6) and abs(last - 1.0) < 1e-6 and sigma > 0
    cached = IResNetFlow.authors(2, "ci", width=12, gain=True, power_iteration="cached")
    assert cached.num_parameters() == small.num_parameters() + 6 and not cached.authors_draw
    with pytest.raises(ValueError, match="power_iteration"):
        IResNetFlow(2, "ci", power_iteration="twice")


def test_iresnet_with_gains_is_contractive():
    """The gained, cached reading (settings="perturbed" of Table 2): 1-Lipschitz encoding and exact spectral
    norms, so the perturbed blocks stay contractions."""
    small = IResNetFlow.authors(2, "ci", width=12, gain=True, power_iteration="cached").double()
    small = small.perturb_(2.0, gen(0)).eval()
    x = points(2, n=16)
    t = torch.full((16, 1), 0.3, dtype=torch.float64)
    for block, bound in zip(small.blocks, small.lipschitz_bounds()):
        sigma = _jacobian_spectral_norm(functools.partial(block.g, t=t), x)
        assert 1e-3 < float(sigma.max()) <= bound * (1 + 1e-9) < 1.0
    y = small(x, 0.0, 0.6)
    assert small.fixed_point_iterations == [15] * 6 and sq(y, x) > 1e-3


def test_neural_conjugate_flow_is_a_flow_of_conjugate_affine_motions():
    torch.manual_seed(0)
    m = NeuralConjugateFlow(3, "ci", n_layers=4, width=16).double().perturb_(0.5, gen(0))
    x = points(3)
    t, s = times_ts()
    y = m(x, 0.0, t)
    assert (y - x).norm(dim=1).mean() > 0.05
    assert sq(m(m(x, 0.0, t), t, s), m(x, 0.0, t + s)) < 1e-24          # exp((s + t) A) = exp(sA) exp(tA)
    assert sq(m.inverse(y, 0.0, t), x) < 1e-24
    assert sq(m(x, 0.4, 0.0), x) < 1e-26
    # H conjugates: H(phi(x, t)) = exp(tA) H(x), an affine motion in H's coordinates (closed form for
    # one time: exp(tA) = sum_k (tA)^k / k!)
    d = 3
    A = torch.cat([torch.cat([m.M, m.b[:, None]], 1), torch.zeros(1, d + 1, dtype=torch.float64)])
    E = sum(torch.linalg.matrix_power(0.6 * A, k) / float(math.factorial(k)) for k in range(25))
    hx = m.H(x)
    assert torch.allclose(m.H(m(x, 0.0, 0.6)), hx @ E[:d, :d].T + E[:d, d], atol=1e-12)
    assert torch.allclose(m.H_inv(hx), x, atol=1e-13)


def test_neural_conjugate_flow_authors_settings():
    """The authors' NCF (src/models/NCF.py, StaticRealNVP.py): H a static RealNVP of 12 couplings whose two
    SIRENs take the masked position (fan-in 3, 3 outputs, w0 60, every layer SIREN-drawn) in their mask
    order xz; y; yz; x; xy; z, and A = [[M, b], [0, 0]], M = xavier_normal / (10 d), b = N(0, 1) / 10: a
    random draw and still a flow exactly."""
    torch.manual_seed(0)
    m = NeuralConjugateFlow.authors(3)
    assert m.authors_draw and m.num_parameters() == 12 * 2 * (4 * 128 + 129 * 128 + 129 * 3) + 12 == 417_876
    assert [layer.kept for layer in m.layers[:6]] == [(0, 2), (1,), (1, 2), (0,), (0, 1), (2,)]
    assert [tuple(float(v) for v in layer.mask) for layer in m.layers[:2]] == [(1.0, 0.0, 1.0), (0.0, 1.0, 0.0)]
    lay = m.layers[0]
    assert (lay.s[0].in_features, lay.s[-1].out_features, lay.w0) == (3, 3, 60.0)
    w_in, b_in, w_out = (p.detach() for p in (lay.s[0].weight, lay.s[0].bias, lay.s[-1].weight))
    assert float(w_in.abs().max()) <= 1 / 3 and float(b_in.abs().max()) <= 3 ** -0.5
    bound = math.sqrt(6 / 128) / 60
    assert bound / 2 < float(w_out.abs().max()) <= bound                 # the last layer drawn too
    Ms = torch.stack([NeuralConjugateFlow.authors(3, "ci").M.detach() for _ in range(200)])
    assert abs(float(Ms.std()) - math.sqrt(2 / 6) / 30) < 0.1 * math.sqrt(2 / 6) / 30  # xavier std / (10 d)
    d = m.double()
    x = points(3)
    t, s = times_ts()
    assert d.perturb_(0.5, gen(0)) is d
    y = d(x, 0.0, t)
    assert (y - x).norm(dim=1).mean() > 0.01                             # not the identity
    assert sq(d(d(x, 0.0, t), t, s), d(x, 0.0, t + s)) < 1e-24 and sq(d.inverse(y, 0.0, t), x) < 1e-24
    assert torch.allclose(d.H_inv(d.H(x)), x, atol=1e-13)
    with pytest.raises(ValueError, match="H must be"):
        NeuralConjugateFlow(3, "ci", H="static")


def test_node_authors_integrate_every_point_to_the_first_points_time():
    """The authors' NODE.forward: the state (x, t0), d/ds = (v, 1), over [0, t_1] for every point, t_1 the
    first point's time; so it equals the per-point NODE given t_1 everywhere, and the inverse from the
    time the output is at (t0 + t_1) undoes it."""
    auth = NODEFlow.authors(2, width=16, depth=2, activation="tanh", rtol=1e-10, atol=1e-10).double()
    auth.perturb_(1.0, gen(0))
    per = NODEFlow(2, width=16, depth=2, activation="tanh", rtol=1e-10, atol=1e-10).double()
    per.load_state_dict(auth.state_dict())
    assert (auth.adjoint, auth.times, per.times) == (True, "first_point", "per_point")
    x = points(2, n=16)
    g = gen(5)
    t0 = torch.rand(16, generator=g, dtype=torch.float64)
    t = torch.rand(16, generator=g, dtype=torch.float64)
    y = auth(x, t0, t)
    assert torch.allclose(y, per(x, t0, torch.full_like(t, float(t[0]))), atol=1e-8)
    assert (y - per(x, t0, t)).norm(dim=1).max() > 1e-3                  # not each point's own time
    assert sq(auth.inverse(y, t0, t), x) < 1e-16
    assert torch.equal(auth(x, 0.3, torch.zeros(16, dtype=torch.float64)), x)   # their t = 0 branch
    direct = NODEFlow.authors(2, width=16, depth=2, activation="tanh", rtol=1e-10, atol=1e-10,
                              adjoint=False).double()
    direct.load_state_dict(auth.state_dict())
    assert torch.allclose(direct(x, t0, t), y, atol=1e-12)
    with pytest.raises(ValueError, match="times"):
        NODEFlow(2, "ci", times="own")


# ---------------------------------------------------------------------------------------------- sizes, table
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("preset", ["ci", "laptop"])
def test_similar_size_models_match_efis_parameter_count(dim, preset):
    models = similar_size_models(dim, preset)
    assert list(models) == list(TABLE2_MODELS) == ["EFIS", "iResNet", "NeuralFlow", "NCF", "NODE", "Adjoint-NODE"]
    n_ref = EFISFlow(dim, preset).num_parameters()
    for name, m in models.items():
        assert m.dim == dim
        assert abs(m.num_parameters() - n_ref) <= 0.1 * n_ref, (name, m.num_parameters(), n_ref)
        # the authors' iResNet and NCF are random draws; the others start as the identity map
        x = points(dim, n=8).float()
        y = m(x, 0.0, 0.7).detach()
        if name in ("iResNet", "NCF"):
            assert float((y - x).abs().max()) > 1e-4, name
        else:
            assert torch.allclose(y, x, atol=1e-6), name
        assert getattr(m, "authors_draw", False) == (name in ("iResNet", "NCF")), name
    node, adj = models["NODE"], models["Adjoint-NODE"]
    assert (node.rtol, node.atol, node.method, adj.adjoint, node.adjoint) == (1e-7, 1e-9, "dopri5", True, False)
    assert node.times == adj.times == "first_point"
    old = similar_size_models(dim, preset, settings="perturbed")
    for name, m in old.items():
        assert torch.allclose(m(x, 0.0, 0.7), x, atol=1e-6), name          # every model the identity
    assert old["NODE"].times == "per_point" and old["iResNet"].gain
    with pytest.raises(ValueError, match="settings"):
        similar_size_models(dim, preset, settings="paper")
    assert node.velocity.activation == "sine" and len(node.velocity.hidden) == 6 and node.velocity.w0 == 30
    assert models["iResNet"].pos_enc_freq == 5 and models["iResNet"].n_iter == 15


def test_paper_preset_baselines_have_the_authors_sizes():
    models = similar_size_models(3, "paper", models=("NODE", "iResNet", "NeuralFlow", "NCF"))
    assert models["NODE"].velocity.width == 256 and models["NODE"].num_parameters() == 331011
    assert models["iResNet"].width == 256
    assert models["NeuralFlow"].num_parameters() == EFISFlow(3, "paper").num_parameters()
    assert set(PAPER_TABLE2) == set(TABLE2_MODELS)


def test_compare_backbones_rows_and_robust_orderings():
    torch.manual_seed(0)
    models = {"EFIS": EFISFlow(2, "ci", n_layers=4, width=16).double().perturb_(0.5, gen(0)),
              "NeuralFlow": neural_flow(2),
              "NeuralFlow (F(x, t))": neural_flow(2, evaluation="trajectory"),
              "NODE": node(2),
              "iResNet": iresnet(2),
              "iResNet (2 it.)": iresnet(2, n_iter=2)}
    rows = compare_backbones(models, dim=2, n=200, seed=0, repeats=1)
    assert [r["model"] for r in rows] == list(models)
    by = {r["model"]: r for r in rows}
    keys = {"model", "parameters", "E_inv", "E_inv_std", "E_group", "E_group_std", "forward_ms",
            "forward_ms_std", "autodiff_ms",
            "autodiff_ms_std", "saved_mb", "peak_mb", "nfe", "displacement", "device", "dtype"}
    for r in rows:
        assert keys <= set(r), keys - set(r)
        assert r["parameters"] == models[r["model"]].num_parameters()
        for k in ("forward_ms", "autodiff_ms", "saved_mb", "displacement"):
            assert math.isfinite(r[k]) and r[k] > 0, (r["model"], k, r[k])
        assert math.isfinite(r["E_inv"]) and math.isfinite(r["E_group"]) and r["E_inv"] >= 0
        assert r["dtype"] == "float64" and r["peak_mb"] is None                       # CPU
    assert by["EFIS"]["E_group"] < 1e-3 * by["NeuralFlow (F(x, t))"]["E_group"]
    assert by["EFIS"]["E_inv"] < 1e-3 * by["iResNet (2 it.)"]["E_inv"]
    assert by["NODE"]["nfe"] > 2 and by["EFIS"]["nfe"] is None                       # EFIS: 2 passes
    assert by["NeuralFlow"]["E_group"] < 1e-20                                       # as a flow: exact
    table = format_table(rows)
    lines = table.splitlines()
    assert len(lines) == 2 + len(rows) and all(name in table for name in models)
    with_paper = format_table(rows, paper=True).splitlines()
    # one "paper (V100)" line under each model of the paper's table (EFIS, NeuralFlow, NODE, iResNet)
    assert len(with_paper) == len(lines) + 4 and sum("paper (V100)" in ln for ln in with_paper) == 4
    assert "1.15e-07" in with_paper[3]                                               # EFIS E_inv, 11.46e-8


def test_adjoint_node_saves_less_for_backward():
    x_models = {"NODE": node(), "adjoint NODE": node(adjoint=True)}
    x_models["adjoint NODE"].load_state_dict(x_models["NODE"].state_dict())
    rows = compare_backbones(x_models, dim=2, n=100, seed=0, repeats=1)
    assert rows[1]["saved_mb"] < 0.1 * rows[0]["saved_mb"], rows


# ---------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("make", [lambda: neural_flow(2), lambda: node(2), lambda: iresnet(2)],
                         ids=["NeuralFlow", "NODE", "iResNet"])
def test_bad_arguments_raise_clear_errors(make):
    m = make()
    x = points(2, n=5)
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        m(points(3, n=5), 0.0, 0.5)
    bad = x.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        m(bad, 0.0, 0.5)
    with pytest.raises(ValueError, match="NaN"):
        m.inverse(x, 0.0, torch.full((5,), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\(5,\) or \(5, 1\)"):
        m(x, 0.0, torch.zeros(4, dtype=torch.float64))
    with pytest.raises(TypeError, match="dtype"):
        m(x.float(), 0.0, 0.5)


def test_bad_constructor_and_comparison_arguments():
    with pytest.raises(ValueError, match="coeff"):
        IResNetFlow(2, "ci", coeff=1.5)
    with pytest.raises(ValueError, match="n_iter"):
        IResNetFlow(2, "ci", n_iter=0)
    with pytest.raises(ValueError, match="rtol"):
        NODEFlow(2, "ci", rtol=0.0)
    with pytest.raises(ValueError, match="preset"):
        NeuralFlow(2, "huge")
    with pytest.raises(ValueError, match="dim=3"):
        compare_backbones({"nf": neural_flow(2)}, dim=3, n=10, repeats=1)
    with pytest.raises(KeyError, match="compare_backbones"):
        format_table([{"model": "x"}])
    with pytest.raises(RuntimeError, match="parameters"):
        similar_size_models(2, "ci", options={"NODE": {"width": 8}})
    with pytest.raises(KeyError, match="unknown models"):
        similar_size_models(2, "ci", perturb={"NDE": 0.1})
    with pytest.raises(KeyError, match="unknown models"):
        similar_size_models(2, "ci", models=("EFIS", "Flow++"))


def test_similar_size_models_are_reproducible():
    a = similar_size_models(2, "ci", perturb=0.3, seed=7)
    torch.rand(3)                                       # the global generator plays no part
    b = similar_size_models(2, "ci", perturb=0.3, seed=7)
    for name in a:
        sa, sb = a[name].state_dict(), b[name].state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa), name


def test_neural_flow_psi_interface_trains_with_morph_losses():
    """psi_derivatives equals torch.func references, and the paper's losses run on a Neural Flow."""
    from efis_nb.losses.terms import morph_losses, sample_morph_batch
    from efis_nb.surfaces import shapes

    nf = NeuralFlow(dim=2, preset="ci").double().perturb_(0.3, torch.Generator().manual_seed(0))
    x = torch.rand(12, 2, dtype=torch.float64) * 2 - 1
    t = torch.rand(12, dtype=torch.float64)
    _, logdet, J, dt = nf.psi_derivatives(x, t)
    full = torch.func.jacrev(lambda X: nf.psi(X, t)[0])(x)
    idx = torch.arange(12)
    assert torch.allclose(J, full[idx, :, idx, :], rtol=1e-10, atol=1e-12)
    _, d_ref = torch.func.jvp(lambda s: nf.psi(x, s)[0], (t,), (torch.ones_like(t),))
    assert torch.allclose(dt, d_ref, rtol=1e-10, atol=1e-12)
    assert torch.allclose(logdet, torch.linalg.slogdet(J)[1], rtol=1e-8, atol=1e-10)
    assert (J - torch.eye(2, dtype=J.dtype)).abs().max() > 1e-2
    s0, s1 = shapes.get("circle"), shapes.get("star")
    batch = sample_morph_batch(s0, s1, 64, seed=0, dtype=torch.float64)
    total, terms = morph_losses(nf, s0.implicit, s1.implicit, batch)
    total.backward()
    assert torch.isfinite(total) and set(terms) >= {"dirichlet", "iso", "time"}
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in nf.parameters())
