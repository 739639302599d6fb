"""Evaluation metrics (Sec. 9): E_inv, E_group, Chamfer, Hausdorff, landmarks, topology over time."""
import math

import numpy as np
import pytest
import torch
import trimesh

from efis_nb import EFISFlow
from efis_nb.morphing.metrics import group_error, inversion_error, landmark_error, volume_over_time
from efis_nb.surfaces.distances import chamfer_distance, hausdorff_distance
from efis_nb.surfaces.topology import assert_topology_constant, topology_over_time

D = torch.float64


def efis(dim, seed=0):
    torch.manual_seed(seed)
    return EFISFlow(dim=dim, preset="ci").to(D).perturb_(0.1, torch.Generator().manual_seed(seed))


class NotAFlow:
    """F((x, t0), t) = x + t^2 v: identity at t = 0, but no group law and no inverse by -t."""

    def __init__(self, dim):
        self.dim = dim
        self.v = torch.linspace(0.2, 0.5, dim, dtype=D)

    def __call__(self, x, t0, t):
        t = torch.as_tensor(t, dtype=x.dtype)
        t = t[:, None] if t.dim() == 1 else t
        return x + t ** 2 * self.v

    def inverse(self, y, t0, t):
        t = torch.as_tensor(t, dtype=y.dtype)
        return y - (t[:, None] if t.dim() == 1 else t) ** 2 * self.v


@pytest.mark.parametrize("dim", [2, 3])
def test_efis_flow_errors_are_round_off(dim):
    flow = efis(dim)
    assert inversion_error(flow, n=500) < 1e-20
    assert group_error(flow, n=500) < 1e-20
    # the flow really deforms space, so these are not trivially zero
    x = torch.zeros(4, dim, dtype=D)
    assert (flow(x, 0.0, 1.0) - x).abs().max() > 1e-3


def test_errors_of_a_map_that_is_not_a_flow():
    F = NotAFlow(3)
    v2 = float((F.v ** 2).sum())
    # inverse by -t: F(F(x, t), -t) - x = 2 t^2 v, so E_inv = 4 |v|^2 E[t^4] = 4 |v|^2 / 5
    e_inv = inversion_error(F, n=20000, dtype=D)
    assert abs(e_inv - 0.8 * v2) < 0.05 * v2
    # with its own inverse it is exact
    assert inversion_error(F, n=500, dtype=D, inverse=F.inverse) < 1e-28
    # group law: (t^2 + s^2 - (t + s)^2) v = -2 t s v; E[t^2 s^2] on the triangle t + s <= 1 is 1/90
    e_group = group_error(F, n=20000, dtype=D)
    assert abs(e_group - 4 * v2 / 90) < 0.08 * (4 * v2 / 90)
    per_sample = group_error(F, n=100, dtype=D, reduce=False)
    assert per_sample.shape == (100,) and float(per_sample.min()) >= 0
    with pytest.raises(ValueError, match="dim"):
        inversion_error(lambda x, t0, t: x, n=10)


def test_flow_errors_are_deterministic_in_seed():
    F = NotAFlow(2)
    assert group_error(F, n=300, seed=4, dtype=D) == group_error(F, n=300, seed=4, dtype=D)
    assert group_error(F, n=300, seed=4, dtype=D) != group_error(F, n=300, seed=5, dtype=D)


def test_chamfer_and_hausdorff_analytic():
    g = np.stack(np.meshgrid(*[np.linspace(-1, 1, 5)] * 3, indexing="ij"), -1).reshape(-1, 3)   # spacing 0.5
    assert chamfer_distance(g, g) == 0.0 and hausdorff_distance(g, g) == 0.0
    shift = np.array([0.01, -0.02, 0.015])
    s2 = float((shift ** 2).sum())
    assert abs(chamfer_distance(g, g + shift) - 2 * s2) < 1e-15      # each point's nearest is its copy
    assert abs(hausdorff_distance(g, torch.as_tensor(g + shift)) - math.sqrt(s2)) < 1e-12
    # sphere samples and the same samples scaled by 1.1: every nearest distance is exactly 0.1 r
    v = np.random.default_rng(0).normal(size=(2000, 3))
    p = 0.5 * v / np.linalg.norm(v, axis=1, keepdims=True)
    assert abs(hausdorff_distance(p, 1.1 * p) - 0.05) < 1e-12
    assert abs(chamfer_distance(p, 1.1 * p) - 2 * 0.05 ** 2) < 1e-12
    # one far outlier: Hausdorff sees it, Chamfer only by 1/N
    q = np.vstack([g, [[3.0, 0.0, 0.0]]])
    assert abs(hausdorff_distance(g, q) - 2.0) < 1e-12
    assert abs(chamfer_distance(g, q) - 4.0 / len(q)) < 1e-12


def test_chamfer_between_meshes():
    a = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    b = trimesh.creation.icosphere(subdivisions=4, radius=0.6)
    c = chamfer_distance(a, b, n_samples=4000)
    assert abs(c - 2 * 0.1 ** 2) < 2e-3            # concentric spheres: nearest distance about 0.1
    assert abs(hausdorff_distance(a, b, n_samples=4000) - 0.1) < 0.02
    assert chamfer_distance(a, a.copy(), n_samples=4000) < 2e-3
    with pytest.raises(ValueError, match="dimension"):
        chamfer_distance(np.zeros((3, 2)), np.zeros((3, 3)))


def test_landmark_error():
    target = np.arange(12, dtype=float).reshape(4, 3)
    pred = target + np.array([[1, 0, 0], [0, 2, 0], [0, 0, 0], [1, 1, 1]])
    assert landmark_error(pred, target) == (1 + 4 + 0 + 3) / 4
    assert np.array_equal(landmark_error(pred, target, reduce=False), [1, 4, 0, 3])
    with pytest.raises(ValueError, match="same shape"):
        landmark_error(pred[:3], target)


def test_volume_and_topology_over_time():
    radii = [0.3, 0.4, 0.5]
    spheres = [trimesh.creation.icosphere(subdivisions=3, radius=r) for r in radii]
    vol = volume_over_time(spheres)
    assert np.allclose(vol, [4 / 3 * math.pi * r ** 3 for r in radii], rtol=0.02)
    assert topology_over_time(spheres) == [(1, 0)] * 3
    assert_topology_constant(spheres)
    torus = trimesh.creation.torus(major_radius=0.5, minor_radius=0.2)
    assert topology_over_time([torus]) == [(1, 1)]
    with pytest.raises(AssertionError, match=r"mesh 2 and mesh 3 \(t = 0.5 -> 0.75\).*\(1, 0\) -> \(1, 1\)"):
        assert_topology_constant(spheres + [torus], times=[0.0, 0.25, 0.5, 0.75])
    two = trimesh.util.concatenate([spheres[0], torus.apply_translation([2.0, 0, 0])])
    assert topology_over_time([two]) == [(2, 1)]
    with pytest.raises(AssertionError, match="mesh 0 and mesh 1"):
        assert_topology_constant([spheres[0], two])
    open_mesh = trimesh.Trimesh(spheres[0].vertices, spheres[0].faces[:-3])
    with pytest.raises(ValueError, match="mesh 1 is not"):
        topology_over_time([spheres[0], open_mesh])
    with pytest.raises(ValueError, match="mesh 0 is not watertight"):
        volume_over_time([open_mesh])


def test_mean_curvature_of_analytic_level_sets():
    """H = div(n) / (d - 1): 1 / R on spheres and circles, the torus formula, and the same H for any
    implicit with the same level set (here a squared, scaled one that is not a distance)."""
    from efis_nb.surfaces import implicit as imp
    from efis_nb.surfaces.curvature import mean_curvature

    u = torch.nn.functional.normalize(torch.randn(64, 3, dtype=D, generator=torch.Generator().manual_seed(0)), dim=1)
    for g in (imp.Sphere(0.4), lambda x: 3.0 * ((x * x).sum(1) - 0.16)):
        assert torch.allclose(mean_curvature(g, 0.4 * u), torch.full((64,), 2.5, dtype=D), atol=1e-10)
    c = torch.nn.functional.normalize(torch.randn(16, 2, dtype=D), dim=1)
    assert torch.allclose(mean_curvature(imp.Circle(0.5), 0.5 * c), torch.full((16,), 2.0, dtype=D), atol=1e-10)
    R, r = 0.5, 0.2
    x = torch.tensor([[R + r, 0.0, 0.0], [R - r, 0.0, 0.0], [0.0, R, r]], dtype=D)
    want = torch.tensor([(R + 2 * r) / (2 * r * (R + r)), (R - 2 * r) / (2 * r * (R - r)), 1 / (2 * r)], dtype=D)
    assert torch.allclose(mean_curvature(imp.Torus(R, r), x), want, atol=1e-10)
    with pytest.raises(ValueError, match=r"expected floating points \(N, 2\) or \(N, 3\)"):
        mean_curvature(imp.Sphere(0.4), torch.zeros(5, 4, dtype=D))


def test_curvature_roughness_sees_the_noise_of_a_noisy_sphere():
    from efis_nb.surfaces import shapes
    from efis_nb.surfaces.curvature import curvature_roughness

    sphere, noisy = shapes.get("sphere"), shapes.get("noisy_sphere")
    smooth = curvature_roughness(sphere.implicit, sphere.mesh, n=500)
    rough = curvature_roughness(noisy.implicit, noisy.mesh, n=500)
    assert smooth < 1e-8 and rough > 1.0, (smooth, rough)    # round-off against the bumps (about 2.6)
    with pytest.raises(TypeError, match="expected a trimesh.Trimesh"):
        curvature_roughness(sphere.implicit, sphere.mesh.vertices)
