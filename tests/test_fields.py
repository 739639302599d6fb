"""Space-time fields (Eq. 18-19, Sec. 5.2), advection (Sec. 6.2), pairwise-to-any (Sec. 7)."""
import math

import numpy as np
import pytest
import torch
import trimesh

from efis_nb import EFISFlow
from efis_nb.morphing.fields import (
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
from efis_nb.surfaces import meshing
from efis_nb.surfaces.implicit import Circle, Sphere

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
    from efis_nb.morphing.fields import MorphField
    from efis_nb.surfaces.implicit import Sphere

    flow = EFISFlow(dim=3, preset="ci").double().perturb_(0.3, torch.Generator().manual_seed(3))
    field = MorphField(flow, Sphere(0.5), Sphere(0.3))
    x = torch.rand(50, 3, dtype=torch.float64) * 2 - 1
    for t in (0.3, torch.linspace(0, 1, 50, dtype=torch.float64)):
        ref = blend(field.f0(x, t), field.f1(x, t), t)
        assert torch.allclose(field(x, t), ref, rtol=0, atol=1e-12)
    assert (field.f0(x, 0.3) - field.f1(x, 0.3)).abs().max() > 1e-3   # the two fields differ: non-trivial


# ---------------------------------------------------------------------------------------- pairwise fields (Sec. 7)
from efis_nb.morphing.fields import (
    PairwiseField,
    canonical_alpha,
    canonical_correspondences,
    transitivity_error,
)

G2 = Sphere(0.45, centre=(-0.1, 0.05, 0.0))


def test_pairwise_modes_forw_backw_meanw():
    f_1, f_2 = flow3(seed=1, scale=0.3), flow3(seed=2, scale=0.3)
    chi, x = compose_pairwise(f_1, f_2), points(60) * 0.8
    forw, backw, meanw = (chi.field(G1, G2, mode=m) for m in ("forw", "backw", "meanw"))
    assert isinstance(meanw, PairwiseField) and chi.field(G1).mode == "forw"
    assert torch.equal(forw(x, 0.0), G1(x))                                  # S1 exactly at t = 0
    assert torch.allclose(backw(x, 1.0), G2(x), rtol=0, atol=1e-12)          # S2 at t = 1 (round-off)
    assert torch.equal(meanw(x, 0.0), G1(x))
    assert torch.allclose(meanw(x, 1.0), G2(x), rtol=0, atol=1e-12)
    for t in (0.3, 0.7):
        # backw = g2(phi_2(phi_1(phi_2((x, 1), -t), t - 1), 1)), written out with the flows' own calls
        y = f_2(x, 1.0, -t)
        ref = G2(f_2(f_1(y, 1.0 - t, t - 1.0), 0.0, 1.0))
        assert torch.allclose(backw(x, t), ref, rtol=0, atol=1e-13)
        # = g2(chi^{-1}(chi(x, t), 1)): carry to S1's frame, then S1 -> S2
        assert torch.allclose(backw(x, t), G2(chi.carry(chi(x, t), 1.0)), rtol=0, atol=1e-9)
        assert torch.allclose(meanw(x, t), (1 - t) * forw(x, t) + t * backw(x, t), rtol=0, atol=1e-14)
        assert (forw(x, t) - backw(x, t)).abs().max() > 1e-3                # non-trivial: they differ
    tt = torch.linspace(0, 1, 60, dtype=D)                                   # per-point times, ends exact
    v = meanw(x, tt)
    assert torch.equal(v[0:1], G1(x[0:1])) and torch.allclose(v[-1:], G2(x[-1:]), rtol=0, atol=1e-12)
    # restart variant: backw by the composite chi^{-1}(chi(x, t), 1) is still g2 at t = 1
    r = compose_pairwise(f_1, f_2, restart=True).field(G1, G2, mode="backw")
    assert torch.allclose(r(x, 1.0), G2(x), rtol=0, atol=1e-11)
    with pytest.raises(ValueError, match="needs g2"):
        chi.field(G1, mode="meanw")
    with pytest.raises(ValueError, match="mode"):
        chi.field(G1, G2, mode="both")


class _ScaledFlow(torch.nn.Module):
    """c flow(x / c): the same flow in a world scaled by c (so its canonical frame is c S0)."""

    def __init__(self, flow, c):
        super().__init__()
        self.flow, self.c, self.dim = flow, c, flow.dim

    def forward(self, x, t0, t):
        return self.c * self.flow(x / self.c, t0, t)


def test_pairwise_alpha_maps_one_canonical_frame_into_the_other():
    f_1, f_2, c = flow3(seed=3, scale=0.3), flow3(seed=4, scale=0.3), 1.3
    x = points(40) * 0.8
    base = compose_pairwise(f_1, f_2)
    scaled = compose_pairwise(f_1, _ScaledFlow(f_2, c), alpha=1 / c)      # flow_2 lives in c times the frame
    for t in (0.4, 1.0):
        assert torch.allclose(scaled(x, t), base(x / c, t), rtol=0, atol=1e-12)
        assert torch.allclose(scaled.carry(x, t), c * base.carry(x, t), rtol=0, atol=1e-12)
        assert torch.allclose(scaled.inverse(scaled(x, t), t), x, rtol=0, atol=1e-10)
    assert (compose_pairwise(f_1, _ScaledFlow(f_2, c))(x, 0.4) - base(x / c, 0.4)).abs().max() > 1e-2
    # alpha from the runs' recorded scales: a canonical rescaled by a_k puts run k in frame a_k S0
    assert canonical_alpha({"alpha": 0.8, "scaled": 0}, {"alpha": 0.9, "scaled": 1}) == pytest.approx(0.8)
    assert canonical_alpha(None, {"alpha": 0.5, "scaled": 0}) == pytest.approx(2.0)
    assert canonical_alpha(None, None) == 1.0
    with pytest.raises(ValueError, match="volume_scale"):
        canonical_alpha({"alpha": 0.8}, None)
    with pytest.raises(ValueError, match="alpha"):
        compose_pairwise(f_1, f_2, alpha=0.0)


def test_transitivity_through_one_canonical_in_float64():
    """carry_{B->C}(carry_{A->B}(x, 1), 1) = carry_{A->C}(x, 1) up to round-off (Sec. 7)."""
    fa, fb, fc = (flow3(seed=s, scale=0.1) for s in (5, 6, 7))   # maps move points by up to ~0.7
    x = points(200) * 0.8
    ab, bc, ac = compose_pairwise(fa, fb), compose_pairwise(fb, fc), compose_pairwise(fa, fc)
    err = transitivity_error(lambda p: ab.carry(p, 1.0), lambda p: bc.carry(p, 1.0),
                             lambda p: ac.carry(p, 1.0), x)
    assert err.max() < 1e-12
    # the same in the pull-back direction: chi_{A->B} o chi_{B->C} = chi_{A->C} at t = 1
    assert torch.allclose(ab(bc(x, 1.0), 1.0), ac(x, 1.0), rtol=0, atol=1e-12)
    # the check is sensitive: the maps move points by O(0.1), and the wrong order of composition fails
    assert (ac.carry(x, 1.0) - x).norm(dim=-1).max() > 1e-2
    assert (bc(ab(x, 1.0), 1.0) - ac(x, 1.0)).norm(dim=-1).max() > 1e-3
    # a third, unrelated flow in place of phi_B on one side breaks it: the canonical must be shared
    bc_other = compose_pairwise(flow3(seed=8, scale=0.1), fc)
    assert transitivity_error(lambda p: ab.carry(p, 1.0), lambda p: bc_other.carry(p, 1.0),
                              lambda p: ac.carry(p, 1.0), x).max() > 1e-3
    # in the space-time reading this holds at every t (phi_B((., 1 - t), t) and its inverse cancel);
    # restarting phi_1 at time 0 (restart=True) keeps it only at t = 1
    assert (bc.carry(ab.carry(x, 0.5), 0.5) - ac.carry(x, 0.5)).norm(dim=-1).max() < 1e-12
    rab, rbc, rac = (compose_pairwise(p, q, restart=True) for p, q in ((fa, fb), (fb, fc), (fa, fc)))
    assert (rbc.carry(rab.carry(x, 1.0), 1.0) - rac.carry(x, 1.0)).norm(dim=-1).max() < 1e-12
    assert (rbc.carry(rab.carry(x, 0.5), 0.5) - rac.carry(x, 0.5)).norm(dim=-1).max() > 1e-3


def test_canonical_correspondences_are_the_pairwise_carry():
    """Vertex i of the canonical mesh advected by flow_a and by flow_b: chi_{a->b}.carry maps one onto the other."""
    from efis_nb.surfaces.shapes import get
    mesh0 = get("figure_t_pose", res=48).mesh
    fa, fb = flow3(seed=9, scale=0.3), flow3(seed=10, scale=0.3)
    ma, mb = canonical_correspondences(mesh0, [fa.double(), fb.double()])
    assert np.array_equal(ma.faces, mesh0.faces) and len(mb.vertices) == len(mesh0.vertices)
    carried = compose_pairwise(fa, fb).carry(torch.as_tensor(ma.vertices), 1.0).detach().numpy()
    assert np.abs(carried - mb.vertices).max() < 1e-10
    assert np.abs(ma.vertices - mb.vertices).max() > 1e-2                     # the two shapes differ
    with pytest.raises(ValueError, match="at least one"):
        canonical_correspondences(mesh0, [])


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:pose .* fold over")
def test_correspondences_between_two_poses_through_a_posed_canonical():
    """Figs. 16-17 in small: T-pose canonical, 1% landmarks, flows to two poses (exact correspondences)."""
    from efis_nb.morphing.task import morph
    from efis_nb.surfaces.shapes import get

    c, a, b = (get(f"figure_{p}", res=48) for p in ("t_pose", "walk", "wave"))
    idx = np.random.default_rng(0).choice(len(c.mesh.vertices), len(c.mesh.vertices) // 100, replace=False)
    flows = [morph(c, s, preset="ci", landmarks=(c.mesh.vertices[idx], s.mesh.vertices[idx])).flow for s in (a, b)]
    ma, mb = canonical_correspondences(c.mesh, flows)
    exact = np.linalg.norm(a.mesh.vertices - b.mesh.vertices, axis=1).mean()   # how far vertex i moves A -> B
    # vertex i of the advected canonical lands near vertex i of each pose, and A -> B through the canonical
    # carries pose A's vertex i near pose B's vertex i: far better than the poses' own displacement
    for m, s in ((ma, a), (mb, b)):
        assert np.linalg.norm(m.vertices - s.mesh.vertices, axis=1).mean() < 0.25 * exact
    with torch.no_grad():
        ab = compose_pairwise(*flows).carry(torch.as_tensor(a.mesh.vertices, dtype=torch.float32), 1.0).numpy()
    assert np.linalg.norm(ab - b.mesh.vertices, axis=1).mean() < 0.25 * exact


def test_reversed_flow_and_isometry_energy():
    from efis_nb.morphing.fields import ReversedFlow, isometry_energy
    f, x = flow3(seed=11, scale=0.3), points(30) * 0.8
    r = ReversedFlow(f)
    for t0, t in ((0.0, 1.0), (0.3, 0.4), (1.0, -0.7)):
        assert torch.allclose(r(x, t0, t), f(x, 1 - t0, -t), rtol=0, atol=0)
    assert torch.allclose(r(r(x, 0.0, 1.0), 1.0, -1.0), x, rtol=0, atol=1e-12)       # its own inverse
    # a reversed flow as the canonical: S_c -> S_a read from S_c, so chi goes S_a -> S_c -> S_b
    fa, fb = flow3(seed=12, scale=0.1), flow3(seed=13, scale=0.1)                     # S_a -> S_c, S_b -> S_c
    chi = compose_pairwise(ReversedFlow(fa), ReversedFlow(fb))
    assert torch.allclose(chi.carry(x, 1.0), fb(fa(x, 0.0, 1.0), 1.0, -1.0), rtol=0, atol=1e-12)
    # isometry energy: 0 for a rotation, 3 (s^2 - 1)^2 for a uniform scaling by s, > 0 for a real flow
    R = torch.linalg.qr(torch.randn(3, 3, dtype=D, generator=torch.Generator().manual_seed(0)))[0]
    e_rot = isometry_energy(lambda p, t: p @ R.T * 1.0 + t, x, [0.0, 0.5])
    assert np.allclose(e_rot, 0.0, atol=1e-24)
    e_s = isometry_energy(lambda p, t: (1 + t) * p, x, [0.0, 0.5, 1.0])
    assert np.allclose(e_s, [3 * ((1 + t) ** 2 - 1) ** 2 for t in (0.0, 0.5, 1.0)], rtol=1e-12, atol=1e-24)
    e_f = isometry_energy(lambda p, t: f(p, 0.0, t), x, [0.0, 1.0])
    assert e_f[0] < 1e-20 and e_f[1] > 1e-3
