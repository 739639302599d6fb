"""Space-time fields (Eq. 18-19, Sec. 5.2), advection (Sec. 6.2), pairwise-to-any (Sec. 7)."""
import math

import numpy as np
import pytest
import torch
import trimesh

from efis_nb import EFISFlow, meshing
from efis_nb.fields import (
    MorphField,
    PairwiseMorph,
    advect,
    blend,
    compose_pairwise,
    f0,
    f1,
    mesh_sequence,
    trajectories,
)
from efis_nb.implicit import Circle, Sphere

D = torch.float64


def flow3(seed=1, scale=0.05, dim=3):
    torch.manual_seed(seed)
    flow = EFISFlow(dim=dim, preset="ci").to(D)
    return flow.perturb_(scale, torch.Generator().manual_seed(seed)) if scale else flow


def points(n=50, seed=0, dim=3):
    return 2 * torch.rand(n, dim, generator=torch.Generator().manual_seed(seed), dtype=D) - 1


G0, G1 = Sphere(0.5), Sphere(0.4, centre=(0.1, 0.0, -0.1))


def test_f0_f1_exact_at_their_end_times():
    flow, x = flow3(), points()
    assert torch.equal(f0(flow, G0, x, 0.0), G0(x))
    assert torch.equal(f1(flow, G1, x, 1.0), G1(x))
    field = MorphField(flow, G0, G1)                       # meanw
    assert torch.equal(field(x, 0.0), G0(x)) and torch.equal(field(x, 1.0), G1(x))
    t = torch.tensor([0.0, 0.5, 1.0] * 16 + [0.0, 1.0], dtype=D)   # per-point, some at the ends
    v = field(x, t)
    assert torch.equal(v[t == 0], G0(x)[t == 0]) and torch.equal(v[t == 1], G1(x)[t == 1])
    # away from the end times the flow really moves the points
    assert (f0(flow, G0, x, 0.7) - G0(x)).abs().max() > 1e-3


def test_fields_follow_equations_18_19_and_blend():
    flow, x, t = flow3(), points(), 0.3
    assert torch.allclose(f0(flow, G0, x, t), G0(flow(x, t, -t)), rtol=0, atol=1e-14)
    assert torch.allclose(f1(flow, G1, x, t), G1(flow(x, t, 1 - t)), rtol=0, atol=1e-14)
    field = MorphField(flow, G0, G1, mode="meanw")
    expect = 0.7 * f0(flow, G0, x, t) + 0.3 * f1(flow, G1, x, t)
    assert torch.allclose(field(x, t), expect, rtol=0, atol=1e-14)
    assert torch.allclose(MorphField(flow, G0, G1, "forw")(x, t), f0(flow, G0, x, t), rtol=0, atol=0)
    assert torch.allclose(MorphField(flow, G0, G1, "backw")(x, t), f1(flow, G1, x, t), rtol=0, atol=0)
    per_point = field(x, torch.full((len(x),), t, dtype=D))
    assert torch.allclose(per_point, field(x, t), rtol=0, atol=1e-13)
    assert torch.allclose(blend(torch.ones(3), torch.zeros(3), 0.25), torch.full((3,), 0.75))
    assert torch.allclose(field.at(t)(x), field(x, t), rtol=0, atol=0)


def test_f0_vanishes_on_the_advected_surface():
    """Eq. (3)/(18): the zero set of f0(., t) is phi((S0, 0), t)."""
    flow = flow3(scale=0.1)
    v = torch.randn(40, 3, generator=torch.Generator().manual_seed(2), dtype=D)
    x0 = 0.5 * v / v.norm(dim=1, keepdim=True)
    for t in (0.25, 0.5, 1.0):
        xt = flow(x0, 0.0, t)
        assert (xt - x0).abs().max() > 1e-3
        assert f0(flow, G0, xt, t).abs().max() < 1e-12


def test_identity_flow_leaves_the_implicits():
    flow, x = flow3(scale=0), points()
    for t in (0.2, 0.9):
        assert torch.allclose(f0(flow, G0, x, t), G0(x), rtol=0, atol=0)
        assert torch.allclose(f1(flow, G1, x, t), G1(x), rtol=0, atol=0)


def test_advect_points_and_meshes():
    flow = flow3()
    x = points(30) * 0.6
    assert torch.allclose(advect(x, flow, 0.6), flow(x, 0.0, 0.6), rtol=0, atol=0)
    assert torch.allclose(advect(x, flow, 0.2, t0=1.0), flow(x, 1.0, -0.8), rtol=0, atol=0)
    assert advect(x, flow, 0.4, t0=0.4) is x                      # zero step: the points themselves
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    v_before = mesh.vertices.copy()
    moved = advect(mesh, flow, 1.0)
    assert isinstance(moved, trimesh.Trimesh) and moved is not mesh
    assert np.array_equal(moved.faces, mesh.faces)
    assert np.array_equal(mesh.vertices, v_before)                # input untouched
    expect = flow(torch.as_tensor(v_before, dtype=D), 0.0, 1.0).detach().numpy()
    assert np.allclose(moved.vertices, expect, rtol=0, atol=1e-14)
    assert np.abs(moved.vertices - v_before).max() > 1e-3
    arr = advect(v_before, flow, 1.0, chunk=7)                    # numpy in, numpy out, chunked
    assert isinstance(arr, np.ndarray) and np.allclose(arr, expect, rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        advect(np.zeros((4, 2)), flow, 0.5)


def test_trajectories():
    flow = flow3()
    x = points(20) * 0.7
    times = [0.0, 0.25, 0.5, 1.0]
    tr = trajectories(x, flow, times)
    assert tr.shape == (4, 20, 3)
    assert torch.equal(tr[0], x)
    for k, t in enumerate(times[1:], start=1):
        assert torch.allclose(tr[k], flow(x, 0.0, t), rtol=0, atol=1e-13)
    back = trajectories(x.numpy(), flow, [1.0, 0.5], t0=1.0)
    assert isinstance(back, np.ndarray) and np.array_equal(back[0], x.numpy())
    assert np.allclose(back[1], flow(x, 1.0, -0.5).detach().numpy(), rtol=0, atol=1e-13)


def test_compose_pairwise():
    f_1, f_2 = flow3(seed=1), flow3(seed=2)
    chi = compose_pairwise(f_1, f_2)
    x = points(40) * 0.8
    assert torch.equal(chi(x, 0.0), x)                            # identity at t = 0
    one = f_1(f_2(x, 1.0, -1.0), 0.0, 1.0)                        # S2 -> S0 -> S1 at t = 1
    assert torch.allclose(chi(x, 1.0), one, rtol=0, atol=1e-13)
    for t in (0.3, 0.8):
        y = chi(x, t)
        assert (y - x).abs().max() > 1e-3
        assert torch.allclose(chi.inverse(y, t), x, rtol=0, atol=1e-12)
        # space-time reading: the inverse of chi_{1->2} is chi_{2->1}
        assert torch.allclose(compose_pairwise(f_2, f_1)(x, t), chi.inverse(x, t), rtol=0, atol=1e-12)
    restart = compose_pairwise(f_1, f_2, restart=True)
    assert torch.equal(restart(x, 0.0), x)
    assert torch.allclose(restart(x, 1.0), chi(x, 1.0), rtol=0, atol=1e-13)
    assert (restart(x, 0.5) - chi(x, 0.5)).abs().max() > 1e-4     # the two readings differ in between
    y = restart(x, 0.6)
    assert torch.allclose(restart.inverse(y, 0.6), x, rtol=0, atol=1e-12)
    assert (compose_pairwise(f_2, f_1, restart=True)(x, 0.6) - restart.inverse(x, 0.6)).abs().max() > 1e-4
    # the same flow twice: the space-time composition is the identity morph at every t
    same = PairwiseMorph(f_1, f_1)
    assert torch.allclose(same(x, 0.5), x, rtol=0, atol=1e-12)
    field = chi.field(G1)
    assert torch.equal(field(x, 0.0), G1(x))
    assert torch.allclose(field.at(1.0)(x), G1(one), rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="2D"):
        compose_pairwise(f_1, flow3(dim=2))


def test_mesh_sequence_radius_cache_and_2d(monkeypatch):
    flow = flow3(scale=0)                                      # identity flow: the blend is analytic
    field = MorphField(flow, Sphere(0.4), Sphere(0.6))         # (1-t)(|x|-0.4) + t(|x|-0.6): radius 0.4+0.2t
    times = [0.0, 0.5, 1.0]
    cache = {}
    meshes = mesh_sequence(field, times, res=32, bound=1.0, progress=False, cache=cache)
    assert len(meshes) == 3 and len(cache) == 3
    for t, m in zip(times, meshes):
        assert isinstance(m, trimesh.Trimesh) and m.is_watertight
        r = np.linalg.norm(m.vertices, axis=1)
        assert abs(r.mean() - (0.4 + 0.2 * t)) < 5e-3, (t, r.mean())
        assert abs(m.volume - 4 / 3 * math.pi * (0.4 + 0.2 * t) ** 3) / m.volume < 0.03

    def fail(*a, **k):
        raise AssertionError("cached frames must not be re-meshed")
    monkeypatch.setattr(meshing, "extract_mesh", fail)
    again = mesh_sequence(field, times, res=32, bound=1.0, progress=False, cache=cache)
    assert all(a is b for a, b in zip(again, meshes))
    monkeypatch.undo()

    flow2 = flow3(scale=0, dim=2)
    curves = mesh_sequence(MorphField(flow2, Circle(0.3), Circle(0.7)), [0.5], res=64, bound=1.0, progress=False)
    r = np.linalg.norm(curves[0][0], axis=1)
    assert len(curves[0]) == 1 and abs(r.mean() - 0.5) < 5e-3


def test_field_argument_errors():
    flow = flow3()
    with pytest.raises(ValueError, match="mode"):
        MorphField(flow, G0, G1, mode="average")
    with pytest.raises(ValueError, match="2D"):
        MorphField(flow, Circle(0.5), G1)
    with pytest.raises(ValueError, match=r"\(50,\)"):
        MorphField(flow, G0, G1)(points(), torch.zeros(7, dtype=D))


def test_blend_with_shared_inverse_equals_the_two_fields():
    """meanw evaluates psi_t^{-1}(x) once for f0 and f1; it must equal (1 - t) f0 + t f1 exactly."""
    from efis_nb.fields import MorphField
    from efis_nb.implicit import Sphere

    flow = EFISFlow(dim=3, preset="ci").double().perturb_(0.3, torch.Generator().manual_seed(3))
    field = MorphField(flow, Sphere(0.5), Sphere(0.3))
    x = torch.rand(50, 3, dtype=torch.float64) * 2 - 1
    for t in (0.3, torch.linspace(0, 1, 50, dtype=torch.float64)):
        ref = blend(field.f0(x, t), field.f1(x, t), t)
        assert torch.allclose(field(x, t), ref, rtol=0, atol=1e-12)
    assert (field.f0(x, 0.3) - field.f1(x, 0.3)).abs().max() > 1e-3   # the two fields differ: non-trivial
