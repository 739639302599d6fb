"""Thin-shell editing energies (App. C, Eq. A7-A9), float64.

Every derivative of efis_nb.losses.thin_shell (J_D, grad/Hessian of g and of g~ = g o D, n, P) is checked against
plain autograd evaluated one point at a time on EFISFlows whose zero-initialised last layers were
randomised (``perturb_``), in 2D and 3D, and so are the parameter gradients of the energies. Then the
properties of the energies: both vanish for a rigid motion, bending vanishes for any affine map while
stretching does not, both grow for a non-isometric flow, and closed forms for a uniform scaling.
"""
from __future__ import annotations

import math

import pytest
import torch
from torch.autograd.functional import hessian, jacobian

from efis_nb.flow.efis_flow import EFISFlow
from efis_nb.losses import thin_shell
from efis_nb.surfaces import implicit

DT = torch.float64


def _flow(dim, seed=0, scale=0.05):
    with torch.random.fork_rng():          # the initial weights too are seeded: tests do not depend on their order
        torch.manual_seed(seed)
        flow = EFISFlow(dim=dim, preset="ci", n_layers=4, width=16).to(DT)
    return flow.perturb_(scale, torch.Generator().manual_seed(seed))


def _torus_points(n, seed=0, R=0.5, r=0.2):
    gen = torch.Generator().manual_seed(seed)
    u, v = (2 * math.pi * torch.rand(2, n, generator=gen, dtype=DT))
    return torch.stack([(R + r * v.cos()) * u.cos(), (R + r * v.cos()) * u.sin(), r * v.sin()], dim=1)


def _circle_points(n, seed=0, radius=0.5, dim=2):
    y = torch.randn(n, dim, generator=torch.Generator().manual_seed(seed), dtype=DT)
    return radius * y / y.norm(dim=1, keepdim=True)


CASES = {"2d": (2, implicit.Circle(0.5), lambda n: _circle_points(n, dim=2)),
         "3d": (3, implicit.Torus(0.5, 0.2), lambda n: _torus_points(n))}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("t", [1.0, 0.4])
def test_derivatives_match_plain_autograd_per_point(case, t):
    dim, g, sample = CASES[case]
    flow = _flow(dim)
    y = sample(6)
    geom = thin_shell.edit_geometry(flow, g, y, t)
    x = flow(y, 0.0, t)
    assert torch.allclose(geom.x, x, atol=1e-12, rtol=0)
    # the flow really deforms: x is far from y, D(x) comes back to y (group law)
    assert (x - y).norm(dim=1).min() > 1e-3
    assert torch.allclose(geom.D, y, atol=1e-10, rtol=0)

    def D1(p):
        return flow(p[None], t, -t)[0]

    def gt1(p):
        return g(D1(p)[None])[0]

    def g1(p):
        return g(p[None])[0]

    for k in range(y.shape[0]):
        xk = x[k].detach()
        J = jacobian(D1, xk)
        assert torch.allclose(geom.J_D[k], J, atol=1e-10, rtol=1e-9)
        dk = D1(xk).detach()
        assert torch.allclose(geom.grad_g[k], jacobian(g1, dk), atol=1e-10, rtol=1e-9)
        assert torch.allclose(geom.H_g[k], hessian(g1, dk), atol=1e-9, rtol=1e-8)
        grad_gt = jacobian(gt1, xk)
        assert torch.allclose(geom.grad_gt[k], grad_gt, atol=1e-10, rtol=1e-9)
        H_gt = hessian(gt1, xk)
        assert torch.allclose(geom.H_gt[k], H_gt, atol=1e-8, rtol=1e-8)
        n = grad_gt / grad_gt.norm()
        assert torch.allclose(geom.n[k], n, atol=1e-10, rtol=0)
        assert torch.allclose(geom.P[k], torch.eye(dim, dtype=DT) - torch.outer(n, n), atol=1e-10, rtol=0)
        # Eq. (A7), (A8) and the weight (A9) from these references
        P = geom.P[k]
        bend = ((P @ (H_gt - J.T @ hessian(g1, dk) @ J) @ P) ** 2).sum()
        stretch = ((P @ (torch.eye(dim, dtype=DT) - J.T @ J) @ P) ** 2).sum()
        ng = jacobian(g1, dk) / jacobian(g1, dk).norm()
        w = torch.linalg.det(J @ P + torch.outer(ng, n)).abs() ** -2
        assert torch.allclose(thin_shell.bending(geom)[k], bend, atol=1e-8, rtol=1e-7)
        assert torch.allclose(thin_shell.stretching(geom)[k], stretch, atol=1e-10, rtol=1e-9)
        assert torch.allclose(thin_shell.change_of_variables_weight(geom)[k], w, atol=1e-10, rtol=1e-9)
    # the energies are not trivially small on this flow (the comparisons above could fail)
    assert thin_shell.bending(geom).max() > 1e-4 and thin_shell.stretching(geom).max() > 1e-4


def _naive_energies():
    """benchmarks/bench_editing.py's plain double-autograd version (one copy of it, also the benchmark's
    baseline): bending + stretching means, weighting "paper", through the whole batch."""
    import sys
    from pathlib import Path

    bench = str(Path(__file__).resolve().parents[1] / "benchmarks")
    sys.path.insert(0, bench)
    try:
        from bench_editing import naive_energies
    finally:
        sys.path.remove(bench)
    return naive_energies


def test_parameter_gradients_match_double_autograd():
    dim, g, sample = CASES["3d"]
    flow = _flow(dim, seed=1)
    y = sample(5)
    params = [p for p in flow.parameters() if p.requires_grad]
    e = thin_shell.editing_energies(flow, g, y, 1.0)
    ref_b, ref_s = _naive_energies()(flow, g, y, 1.0)
    assert torch.allclose(e["bending_mean"], ref_b, rtol=1e-8) and torch.allclose(e["stretching_mean"], ref_s,
                                                                                    rtol=1e-9)
    loss, ref = e["bending_mean"] + 10 * e["stretching_mean"], ref_b + 10 * ref_s
    got = torch.autograd.grad(loss, params, allow_unused=True)
    want = torch.autograd.grad(ref, params, allow_unused=True)
    zero = lambda a, p: torch.zeros_like(p) if a is None else a  # noqa: E731
    got = torch.cat([zero(a, p).flatten() for a, p in zip(got, params)])
    want = torch.cat([zero(a, p).flatten() for a, p in zip(want, params)])
    assert want.abs().max() > 1e-3
    assert torch.allclose(got, want, atol=1e-9 * want.abs().max(), rtol=1e-7)


class AffineFlow(torch.nn.Module):
    """A flow-like map with psi_t(x) = A(t) x + t b (A(t) invertible), the API editing needs.

    ``A_of_t`` maps a float t to a (d, d) matrix; D = psi_0 o psi_1^{-1} is then affine.
    """

    def __init__(self, A_of_t, b):
        super().__init__()
        self.A_of_t, self.b = A_of_t, torch.as_tensor(b, dtype=DT)
        self.dim = self.b.shape[0]

    def _psi(self, x, t):
        return x @ self.A_of_t(t).T + t * self.b

    def _psi_inv(self, y, t):
        return (y - t * self.b) @ torch.linalg.inv(self.A_of_t(t)).T

    def forward(self, x, t0, t):
        return self._psi(self._psi_inv(x, t0), t0 + t)

    def psi_derivatives(self, x, t, with_dt=True):
        J = self.A_of_t(t).expand(x.shape[0], self.dim, self.dim)
        return self._psi(x, t), x.new_zeros(x.shape[0]), J, None

    def psi_inv_derivatives(self, y, t):
        J = torch.linalg.inv(self.A_of_t(t)).expand(y.shape[0], self.dim, self.dim)
        return self._psi_inv(y, t), y.new_zeros(y.shape[0]), J


def _rotation(t, dim):
    A = torch.zeros(dim, dim, dtype=DT)
    A[0, 1], A[1, 0] = 1.3, -1.3
    if dim == 3:
        A[1, 2], A[2, 1] = 0.7, -0.7
    return torch.linalg.matrix_exp(t * A)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("weighting", thin_shell.WEIGHTINGS)
def test_rigid_motion_has_zero_energies(case, weighting):
    dim, g, sample = CASES[case]
    y = sample(64)
    flow = AffineFlow(lambda t: _rotation(t, dim), [0.3, -0.2, 0.1][:dim])
    for t in (1.0, 0.5):
        e = thin_shell.editing_energies(flow, g, y, t, weighting=weighting)
        assert (e["geometry"].x - y).norm(dim=1).min() > 0.05          # the shape really moved
        assert e["bending"].abs().max() < 1e-10 and e["stretching"].abs().max() < 1e-10
        assert torch.allclose(e["w"], torch.ones_like(e["w"]), atol=1e-10, rtol=0)


@pytest.mark.parametrize("case", sorted(CASES))
def test_affine_map_bends_nothing_but_stretches(case):
    """H_D = 0 for an affine D, so Eq. (A7) vanishes; an anisotropic scaling stretches (A8 > 0)."""
    dim, g, sample = CASES[case]
    y = sample(64)
    S = torch.diag(torch.tensor([1.4, 1.2, 1.3][:dim], dtype=DT))
    flow = AffineFlow(lambda t: torch.eye(dim, dtype=DT) + t * (S - torch.eye(dim, dtype=DT)), [0.1] * dim)
    e = thin_shell.editing_energies(flow, g, y, 1.0)
    assert e["bending"].abs().max() < 1e-10
    assert e["stretching"].min() > 1e-3


@pytest.mark.parametrize("dim", [2, 3])
def test_uniform_scaling_closed_forms(dim):
    """D(x) = x / s: stretching (d-1)(1 - 1/s^2)^2; |det(J_D P + n_g n^T)| = s^-(d-1), the area ratio."""
    s = 1.5
    g = implicit.Circle(0.5) if dim == 2 else implicit.Sphere(0.5)
    y = _circle_points(32, dim=dim)
    flow = AffineFlow(lambda t: (1 + (s - 1) * t) * torch.eye(dim, dtype=DT), [0.0] * dim)
    e = thin_shell.editing_energies(flow, g, y, 1.0)
    assert torch.allclose(e["geometry"].x, s * y, atol=1e-12, rtol=0)
    assert torch.allclose(e["stretching"] / e["w"], torch.full_like(e["w"], (dim - 1) * (1 - s ** -2) ** 2),
                          atol=1e-12, rtol=0)
    geom = e["geometry"]
    for weighting, power in (("paper", 2), ("area", 1), ("authors", 4), ("none", 0)):
        w = thin_shell.change_of_variables_weight(geom, weighting)
        assert torch.allclose(w, torch.full_like(w, s ** (power * (dim - 1))), rtol=1e-12)
    # "area" is the exact change of variables: mean over S of w times |S| is |S~| = s^(d-1) |S|
    assert torch.allclose(thin_shell.change_of_variables_weight(geom, "area").mean(), torch.tensor(s ** (dim - 1),
                                                                                               dtype=DT))


@pytest.mark.parametrize("case", sorted(CASES))
def test_energies_grow_for_a_non_isometric_flow(case):
    dim, g, sample = CASES[case]
    y = sample(32)
    small, large = _flow(dim, scale=0.02), _flow(dim, scale=0.06)
    e0 = thin_shell.editing_energies(small, g, y, 0.0)           # D = id at t = 0: nothing to pay
    assert e0["bending"].abs().max() < 1e-10 and e0["stretching"].abs().max() < 1e-10
    es, el = (thin_shell.editing_energies(f, g, y, 1.0) for f in (small, large))
    for key in ("bending_mean", "stretching_mean"):
        assert es[key] > 1e-6 and el[key] > 2 * es[key]


def test_points_rest_evaluates_at_the_samples():
    dim, g, sample = CASES["3d"]
    flow, y = _flow(dim), sample(8)
    geom = thin_shell.edit_geometry(flow, g, y, 0.7, points="rest")
    assert torch.equal(geom.x, y)
    assert torch.allclose(geom.D, flow(y, 0.7, -0.7), atol=1e-12, rtol=0)


def test_one_time_per_point_is_each_time_alone():
    dim, g, sample = CASES["3d"]
    flow, y = _flow(dim), sample(6)
    t = torch.linspace(0.1, 1.0, 6, dtype=DT)
    e = thin_shell.editing_energies(flow, g, y, t)
    for k in (0, 3, 5):
        ek = thin_shell.editing_energies(flow, g, y[k:k + 1], float(t[k]))
        for key in ("bending", "stretching", "w"):
            assert torch.allclose(e[key][k], ek[key][0], rtol=1e-10, atol=1e-14)
    e_rest = thin_shell.editing_energies(flow, g, y, t[:, None], points="rest")
    assert torch.allclose(e_rest["geometry"].D, flow(y, t, -t), atol=1e-12, rtol=0)


def test_shapes_and_dtype():
    dim, g, sample = CASES["3d"]
    flow, y = _flow(dim), sample(7)
    e = thin_shell.editing_energies(flow, g, y)
    for key in ("bending", "stretching", "w"):
        assert e[key].shape == (7,) and e[key].dtype == DT
    assert e["bending_mean"].shape == () and e["stretching_mean"].shape == ()
    geom = e["geometry"]
    for name in ("J_D", "H_g", "H_gt", "P"):
        assert getattr(geom, name).shape == (7, 3, 3)
    for name in ("x", "D", "grad_g", "grad_gt", "n", "n_g"):
        assert getattr(geom, name).shape == (7, 3)
    with torch.no_grad():                               # derivatives are still taken under no_grad
        e2 = thin_shell.editing_energies(flow, g, y)
    assert torch.allclose(e2["bending"], e["bending"].detach(), rtol=1e-12)
    assert not e2["bending"].requires_grad and not e2["geometry"].H_gt.requires_grad


def test_bad_inputs_say_what_was_expected():
    dim, g, sample = CASES["3d"]
    flow, y = _flow(dim), sample(4)
    with pytest.raises(ValueError, match=r"shape \(N, 3\).*given \(4, 2\)"):
        thin_shell.editing_energies(flow, g, y[:, :2])
    with pytest.raises(ValueError, match=r"shape \(N, 3\).*given list"):
        thin_shell.editing_energies(flow, g, y.tolist())
    with pytest.raises(ValueError, match="finite float"):
        thin_shell.editing_energies(flow, g, y, float("nan"))
    with pytest.raises(ValueError, match=r"one time per point, shape \(4,\) or \(4, 1\).*given .*\(3,\)"):
        thin_shell.editing_energies(flow, g, y, torch.ones(3))
    with pytest.raises(ValueError, match=r"weighting must be one of .*'paper'.*given 'nfgp'"):
        thin_shell.editing_energies(flow, g, y, weighting="nfgp")
    with pytest.raises(ValueError, match="points must be one of"):
        thin_shell.edit_geometry(flow, g, y, points="surface")
    with pytest.raises(TypeError, match="g must be an implicit"):
        thin_shell.editing_energies(flow, 3.0, y)
    with pytest.raises(TypeError, match="flow must be an EFISFlow"):
        thin_shell.editing_energies(object(), g, y)
    with pytest.raises(ValueError, match=r"g must map points \(N, d\) to values \(N,\)"):
        thin_shell.editing_energies(flow, lambda p: p, y)
    with pytest.raises(TypeError, match="floating-point"):
        thin_shell.editing_energies(flow, g, torch.zeros(4, 3, dtype=torch.long))


def test_benchmark_naive_version_and_script(tmp_path):
    """benchmarks/bench_editing.py's double-autograd version computes the same energies (else its timings
    mean nothing), and the script runs end to end on a tiny size (no timing is asserted)."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    naive_energies = _naive_energies()
    dim, g, sample = CASES["3d"]
    flow, y = _flow(dim, seed=2), sample(8)
    e = thin_shell.editing_energies(flow, g, y, 1.0)
    b, s = naive_energies(flow, g, y, 1.0)
    assert e["bending_mean"] > 1e-4 and torch.allclose(e["bending_mean"], b, rtol=1e-9)
    assert torch.allclose(e["stretching_mean"], s, rtol=1e-10)
    env = {**os.environ, "EFIS_BENCH_RESULTS": str(tmp_path)}
    subprocess.run([sys.executable, "bench_editing.py", "--n", "16", "--preset", "ci", "--repeats", "1",
                    "--no-memory"], cwd=bench, env=env, check=True, capture_output=True, timeout=600)
    out = json.loads((tmp_path / "editing_ci_n16.json").read_text())
    assert set(out["rows"]) == {"energies", "step"} and out["rows"]["step"]["speedup_vs_naive_per_turn"] > 0
