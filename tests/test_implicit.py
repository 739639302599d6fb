"""Tests of efis_nb.surfaces.implicit: exact values, eikonal property, oracles, CSG, transforms, SIREN, MeshSDF."""
import math

import numpy as np
import pytest
import torch
import trimesh
from matplotlib.path import Path as MplPath

from efis_nb.surfaces import implicit as I
from efis_nb.surfaces import siren

DT = torch.float64


def _t(a):
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def _grad_norm(g, x):
    x = x.clone().requires_grad_(True)
    (gr,) = torch.autograd.grad(g(x).sum(), x)
    return gr.norm(dim=1)


def _rand(n, d, seed, bound=1.0):
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(n, d, generator=gen, dtype=DT) * 2 - 1) * bound


# ---------------------------------------------------------------- exact values at known points

@pytest.mark.parametrize("g, points, values", [
    (I.Sphere(0.5, centre=(0.1, 0.2, 0.3)), [[0.1, 0.2, 0.3], [0.6, 0.2, 0.3], [0.1, 0.2, 1.8]],
     [-0.5, 0.0, 1.0]),
    (I.Circle(0.4, centre=(0.1, -0.1)), [[0.1, -0.1], [0.1, 0.3], [-0.9, -0.1]], [-0.4, 0.0, 0.6]),
    (I.Box((0.5, 0.3, 0.2)), [[0, 0, 0], [0.5, 0, 0], [0.7, 0, 0], [0.6, 0.4, 0.3], [0.45, 0, 0]],
     [-0.2, 0.0, 0.2, math.sqrt(0.03), -0.05]),
    (I.Box((0.5, 0.25), centre=(1.0, 0.0)), [[1, 0], [1, 0.25], [1.8, 0.65]], [-0.25, 0.0, 0.5]),
    (I.RoundedBox((0.5, 0.5, 0.5), 0.1), [[0, 0, 0], [0.5, 0, 0], [0.4 + 0.1 / 3 ** 0.5] * 3, [0.5] * 3],
     [-0.5, 0.0, 0.0, 0.1 * 3 ** 0.5 - 0.1]),
    (I.Torus(0.5, 0.2), [[0.5, 0, 0], [0, -0.5, 0], [0, 0, 0], [0.5, 0, 0.3], [0.3, 0, 0]],
     [-0.2, -0.2, 0.3, 0.1, 0.0]),
    (I.Capsule((0, 0, -0.5), (0, 0, 0.5), 0.25), [[0, 0, 0], [0, 0, 1.0], [0.25, 0, 0.3], [1, 0, 0]],
     [-0.25, 0.25, 0.0, 0.75]),
    (I.Cylinder(0.4, 0.5), [[0, 0, 0], [0, 0, 0.7], [0.6, 0, 0.7], [0.4, 0, 0.2], [0, 0.3, 0.45]],
     [-0.4, 0.2, math.sqrt(0.08), 0.0, -0.05]),
    (I.Polygon([[-0.5, -0.3], [0.5, -0.3], [0.5, 0.3], [-0.5, 0.3]]),
     [[0, 0], [0.7, 0], [0.6, 0.4], [0.4, 0]], [-0.3, 0.2, math.sqrt(0.02), -0.1]),
])
def test_known_values(g, points, values):
    np.testing.assert_allclose(g(_t(points)).numpy(), values, atol=1e-12)


def test_star_tips_and_notches_on_surface_and_centre_depth():
    n, r_out = 5, 0.8
    for r_in in (0.35, 0.7):
        g = I.Star(n, r_out, r_in)
        th = math.pi / 2 + np.arange(2 * n) * math.pi / n
        r = np.where(np.arange(2 * n) % 2 == 0, r_out, r_in)
        corners = _t(np.stack([r * np.cos(th), r * np.sin(th)], 1))
        np.testing.assert_allclose(g(corners).numpy(), 0, atol=1e-12)
        # centre: distance to the edge tip0 -> notch0 (all edges alike by symmetry); the foot of the
        # perpendicular lies past the notch for a thin star, inside the edge for a fat one
        a, b = np.array([0, r_out]), r_in * np.array([math.cos(th[1]), math.sin(th[1])])
        e = b - a
        t = -(a @ e) / (e @ e)
        d = r_in if t >= 1 else abs(e[0] * a[1] - e[1] * a[0]) / np.linalg.norm(e)
        assert (t >= 1) == (r_in == 0.35)
        assert float(g(_t([[0.0, 0.0]]))) == pytest.approx(-d, abs=1e-12)


# ---------------------------------------------------------------- |grad g| = 1 for exact SDFs

def _away(x, keep):
    x = x[keep]
    assert len(x) > 100
    return x


@pytest.mark.parametrize("name", ["sphere", "box_out", "box_in", "torus", "capsule", "cylinder_out", "circle",
                                  "polygon_out", "rounded_box", "glyph_out"])
def test_unit_gradient(name):
    x3, x2 = _rand(2000, 3, 0), _rand(2000, 2, 1)
    if name == "sphere":
        g, x = I.Sphere(0.4), _away(x3, x3.norm(dim=1) > 0.05)
    elif name == "box_out":
        g = I.Box((0.5, 0.3, 0.2))
        x = _away(x3, g(x3) > 0.01)
    elif name == "box_in":
        g = I.Box((0.5, 0.3, 0.2))
        x = _away(x3 * 0.5, g(x3 * 0.5) < -0.01)
    elif name == "torus":
        g = I.Torus(0.5, 0.2)
        rho = x3[:, :2].norm(dim=1)
        x = _away(x3, (torch.sqrt((rho - 0.5) ** 2 + x3[:, 2] ** 2) > 0.05) & (rho > 0.05))
    elif name == "capsule":
        g = I.Capsule((0, -0.3, -0.4), (0.2, 0.3, 0.4), 0.2)
        x = _away(x3, (g(x3) + 0.2) > 0.05)
    elif name == "cylinder_out":
        g = I.Cylinder(0.4, 0.5)
        x = _away(x3, g(x3) > 0.01)
    elif name == "circle":
        g, x = I.Circle(0.5, (0.1, 0.1)), _away(x2, (x2 - 0.1).norm(dim=1) > 0.05)
    elif name == "polygon_out":
        g = I.Star(5, 0.8, 0.35)
        x = _away(x2, g(x2) > 0.01)
    elif name == "rounded_box":
        g = I.RoundedBox((0.5, 0.4, 0.3), 0.1)
        x = _away(x3, g(x3) > 0.01)
    else:
        g = I.Glyph("B", size=1.2)
        x = _away(x2, g(x2) > 0.01)
    assert (_grad_norm(g, x) - 1).abs().max() < 1e-6


# ---------------------------------------------------------------- polygon against a brute-force oracle

def _oracle(loops, p, fill):
    d = np.full(len(p), np.inf)
    for v in loops:
        a, b = v, np.roll(v, -1, 0)
        for ai, bi in zip(a, b):
            e = bi - ai
            t = np.clip(((p - ai) @ e) / (e @ e), 0, 1)
            d = np.minimum(d, np.linalg.norm(p - ai - t[:, None] * e, axis=1))
    if fill == "evenodd":
        inside = np.zeros(len(p), dtype=bool)
        for v in loops:
            inside ^= MplPath(v).contains_points(p)
    else:   # both loops have the same orientation here: nonzero = union
        inside = np.zeros(len(p), dtype=bool)
        for v in loops:
            inside |= MplPath(v).contains_points(p)
    return np.where(inside, -d, d)


def test_polygon_matches_bruteforce_evenodd_with_hole():
    rng = np.random.default_rng(0)
    th = np.sort(rng.uniform(0, 2 * np.pi, 23))
    outer = np.stack([np.cos(th), np.sin(th)], 1) * rng.uniform(0.6, 0.95, (23, 1))
    hole = np.stack([np.cos(-th[::3]), np.sin(-th[::3])], 1) * 0.25 + [0.05, -0.02]
    p = rng.uniform(-1.1, 1.1, (3000, 2))
    want = _oracle([outer, hole], p, "evenodd")
    got = I.Polygon([outer, hole])( _t(p)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert (want < 0).sum() > 500 and (want > 0).sum() > 500


def test_polygon_fill_rules_on_overlapping_loops():
    sq1 = np.array([[-0.6, -0.4], [0.2, -0.4], [0.2, 0.4], [-0.6, 0.4]])
    sq2 = sq1 + [0.4, 0.0]                         # same orientation, overlapping in x in [-0.2, 0.2]
    p = np.random.default_rng(1).uniform(-1, 1, (2000, 2))
    for fill in ("evenodd", "nonzero"):
        got = I.Polygon([sq1, sq2], fill=fill)(_t(p)).numpy()
        np.testing.assert_allclose(got, _oracle([sq1, sq2], p, fill), atol=1e-12)
    assert float(I.Polygon([sq1, sq2], fill="evenodd")(_t([[0.0, 0.0]]))) > 0
    assert float(I.Polygon([sq1, sq2], fill="nonzero")(_t([[0.0, 0.0]]))) < 0


def test_polygon_orientation_independent_and_closing_vertex_dropped():
    sq = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    p = _rand(500, 2, 3)
    ref = I.Box((0.5, 0.5))(p)
    for loop in (sq, sq[::-1], np.vstack([sq, sq[:1]])):
        for fill in ("evenodd", "nonzero"):
            torch.testing.assert_close(I.Polygon(loop, fill=fill)(p), ref, atol=1e-12, rtol=0)


def test_glyph_O_has_a_hole_and_fits_size():
    g = I.Glyph("O", size=1.5)
    assert g.a.max(0).values.sub(g.a.min(0).values).max().item() == pytest.approx(1.5)
    assert float(g(_t([[0.0, 0.0]]))) > 0.1               # the centre of the O is outside
    xs = torch.linspace(-1, 1, 401, dtype=DT)
    v = g(torch.stack([xs, torch.zeros_like(xs)], 1))
    signs = torch.sign(v)
    assert int((signs[1:] != signs[:-1]).sum()) == 4       # outside | ring | hole | ring | outside
    assert v.min() < -0.05


def test_glyph_A_and_B_holes():
    a, b = I.Glyph("A"), I.Glyph("B")
    # points well inside the bounding box on the vertical centre line, sign pattern from bottom to top
    ys = torch.linspace(-0.74, 0.74, 593, dtype=DT)
    vb = b(torch.stack([torch.full_like(ys, -0.05), ys], 1))
    sb = torch.sign(vb[vb.abs() > 1e-3])
    assert int((sb[1:] != sb[:-1]).sum()) == 4             # two holes of B along its middle
    assert len(a.a) > 10 and bool((a(_t([[0.0, 0.9]])) > 0).all())


# ---------------------------------------------------------------- CSG

def _pair():
    return I.Sphere(0.5), I.Sphere(0.4, centre=(0.6, 0.0, 0.0))


def test_sharp_csg_values_and_operators():
    a, b = _pair()
    x = _rand(1000, 3, 4)
    ga, gb = a(x), b(x)
    torch.testing.assert_close((a | b)(x), torch.minimum(ga, gb), rtol=0, atol=0)
    torch.testing.assert_close((a & b)(x), torch.maximum(ga, gb), rtol=0, atol=0)
    torch.testing.assert_close((a - b)(x), torch.maximum(ga, -gb), rtol=0, atol=0)
    torch.testing.assert_close(I.union(a, b)(x), (a | b)(x), rtol=0, atol=0)
    torch.testing.assert_close(I.intersection(a, b)(x), (a & b)(x), rtol=0, atol=0)
    torch.testing.assert_close(I.difference(a, b)(x), (a - b)(x), rtol=0, atol=0)
    c = I.Box((0.2, 0.2, 0.2), centre=(0, 0.6, 0))
    want = torch.minimum(torch.minimum(ga, gb), c(x))
    torch.testing.assert_close(I.union(a, b, c)(x), want, rtol=0, atol=0)
    # points known to be inside / outside
    p = _t([[-0.4, 0, 0], [0.9, 0, 0], [0.3, 0, 0], [0, 0.45, 0]])
    assert ((a | b)(p) < 0).tolist() == [True, True, True, True]
    assert ((a & b)(p) < 0).tolist() == [False, False, True, False]
    assert ((a - b)(p) < 0).tolist() == [True, False, False, True]


def test_smooth_csg_bounds_and_far_equality():
    a, b = _pair()
    x = _rand(3000, 3, 5)
    k = 0.2
    ga, gb = a(x), b(x)
    su, si = I.smooth_union(a, b, k)(x), I.smooth_intersection(a, b, k)(x)
    sd = I.smooth_difference(a, b, k)(x)
    assert (su <= torch.minimum(ga, gb)).all() and (si >= torch.maximum(ga, gb)).all()
    assert (sd >= torch.maximum(ga, -gb)).all()
    far = (ga - gb).abs() >= k
    assert far.sum() > 100 and (~far).sum() > 100
    torch.testing.assert_close(su[far], torch.minimum(ga, gb)[far], rtol=0, atol=1e-15)
    assert (su[~far] < torch.minimum(ga, gb)[~far]).all()
    # largest deviation k/4 where a = b
    assert float((torch.minimum(ga, gb) - su).max()) <= k / 4 + 1e-15
    torch.testing.assert_close(I.union(a, b, k=k)(x), su, rtol=0, atol=0)


def test_csg_dimension_mismatch_raises():
    with pytest.raises(ValueError, match="one dimension"):
        I.Sphere() | I.Circle()
    with pytest.raises(TypeError, match="at least two Implicit"):
        I.union(I.Sphere())
    with pytest.raises(ValueError, match="k: expected"):
        I.union(I.Sphere(), I.Box(), k=-1)


# ---------------------------------------------------------------- transforms

def test_transforms_of_a_sphere_match_analytic():
    x = _rand(1000, 3, 6)
    c = np.array([0.2, -0.1, 0.3])
    torch.testing.assert_close(I.Sphere(0.3).translate(c)(x), I.Sphere(0.3, c)(x), rtol=0, atol=1e-15)
    angles = (0.3, -0.7, 1.1)
    R = I.Rotate(I.Sphere(0.3), angles).R.numpy()
    want = I.Sphere(0.3, R @ c)(x)
    torch.testing.assert_close(I.Sphere(0.3, c).rotate(angles)(x), want, rtol=0, atol=1e-14)
    torch.testing.assert_close(I.Sphere(0.3, c).rotate(R)(x), want, rtol=0, atol=1e-14)
    torch.testing.assert_close(I.Sphere(0.3, c).scale(2.0)(x), I.Sphere(0.6, 2 * c)(x), rtol=0, atol=1e-15)
    # rotation about z by 90 degrees swaps a box's x and y extents; 2D angle likewise
    turned = I.Box((0.5, 0.2, 0.1)).rotate((0, 0, math.pi / 2))
    torch.testing.assert_close(turned(x), I.Box((0.2, 0.5, 0.1))(x), rtol=0, atol=1e-14)
    x2 = _rand(500, 2, 7)
    turned = I.Box((0.5, 0.2)).rotate(math.pi / 2)
    torch.testing.assert_close(turned(x2), I.Box((0.2, 0.5))(x2), rtol=0, atol=1e-14)
    # scaling keeps an SDF exact
    assert (_grad_norm(I.Torus(0.5, 0.2).scale(1.5), x[x[:, :2].norm(dim=1) > 0.1]) - 1).abs().max() < 1e-6


def test_rotation_direction_3d():
    # Rz(+90 deg) maps the +x axis to +y: a sphere at +x moves to +y
    g = I.Sphere(0.1, (0.5, 0, 0)).rotate((0, 0, math.pi / 2))
    assert float(g(_t([[0.0, 0.5, 0.0]]))) == pytest.approx(-0.1, abs=1e-12)


def test_bad_rotation_and_scale_raise():
    with pytest.raises(ValueError, match="orthogonal matrix with det"):
        I.Sphere().rotate(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="Euler angles"):
        I.Sphere().rotate((0.1, 0.2))
    with pytest.raises(ValueError, match="positive"):
        I.Sphere().scale(-2)
    with pytest.raises(ValueError, match=r"offset: expected a finite vector of shape \(3,\)"):
        I.Sphere().translate((1.0, 2.0))


# ---------------------------------------------------------------- RBF

def test_rbf_sign_and_lipschitz():
    sigma, level = 0.2, 0.5
    g = I.RBFImplicit([[0.0, 0.0, 0.0]], [1.0], sigma=sigma, level=level)
    r_star = sigma * math.sqrt(2 * math.log(1 / level))    # exp(-r^2 / 2 sigma^2) = level
    dirs = torch.nn.functional.normalize(_rand(200, 3, 8), dim=1)
    assert (g(dirs * r_star * 0.95) < 0).all() and (g(dirs * r_star * 1.05) > 0).all()
    torch.testing.assert_close(g(dirs * r_star), torch.zeros(200, dtype=DT), rtol=0, atol=1e-12)
    # two blobs: both centres inside, the far corner outside
    g2 = I.RBFImplicit([[-0.4, 0, 0], [0.4, 0, 0]], [1.0, 0.8], sigma=0.25, level=0.4)
    assert (g2(_t([[-0.4, 0, 0], [0.4, 0, 0]])) < 0).all() and float(g2(_t([[1.0, 1.0, 1.0]]))) > 0
    x, y = _rand(2000, 3, 9), _rand(2000, 3, 10)
    assert ((g2(x) - g2(y)).abs() <= g2.lipschitz_bound * (x - y).norm(dim=1) + 1e-12).all()
    with pytest.raises(ValueError, match=r"centres \(K, d\) and weights \(K,\)"):
        I.RBFImplicit(np.zeros((3, 2)), np.ones(2))


# ---------------------------------------------------------------- input validation and dtype

@pytest.mark.parametrize("bad, match", [
    (torch.zeros(4, 2, dtype=DT), r"expected points of shape \(N, 3\), given shape \(4, 2\)"),
    (torch.zeros(3, dtype=DT), r"expected points of shape \(N, 3\), given shape \(3,\)"),
    (torch.tensor([[0.0, float("nan"), 0.0]], dtype=DT), "without NaN"),
    (torch.zeros(4, 3, dtype=torch.int64), "floating-point"),
    (np.zeros((4, 3)), "torch.Tensor"),
])
def test_bad_inputs_raise(bad, match):
    for g in (I.Sphere(), I.Sphere() | I.Box(), I.Torus().translate((0.1, 0, 0))):
        with pytest.raises((ValueError, TypeError), match=match):
            g(bad)


@pytest.mark.parametrize("make, match", [
    (lambda: I.Sphere(-1.0), "radius: expected a positive"),
    (lambda: I.Box((0.5, -0.1)), "half_extents: expected positive"),
    (lambda: I.RoundedBox((0.5, 0.2), 0.3), "radius: expected at most"),
    (lambda: I.Torus(0.2, 0.5), "minor: expected less than major"),
    (lambda: I.Capsule((0, 0, 0), (0, 0, 0)), "distinct end points"),
    (lambda: I.Polygon([[0, 0], [1, 0]]), "at least 3 distinct vertices"),
    (lambda: I.Polygon(np.zeros((4, 3))), r"shape \(M, 2\)"),
    (lambda: I.Polygon([[0, 0], [1, 0], [0, 1]], fill="odd"), "fill: expected"),
    (lambda: I.Star(5, 0.3, 0.5), "r_in < r_out"),
    (lambda: I.Glyph(""), "non-empty string"),
])
def test_bad_parameters_raise(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_dtype_follows_input_and_gradients_flow():
    for g in (I.Sphere(), I.Torus().rotate((0.1, 0.2, 0.3)), I.RBFImplicit(np.zeros((1, 3)), [1.0]),
              I.union(I.Box(), I.Capsule(), k=0.1)):
        x = _rand(10, 3, 11).float().requires_grad_(True)
        v = g(x)
        assert v.dtype == torch.float32 and v.shape == (10,)
        (gr,) = torch.autograd.grad(v.sum(), x)
        assert torch.isfinite(gr).all() and gr.abs().sum() > 0


# ---------------------------------------------------------------- SIREN

SPHERE = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
FIT = {"hidden": 32, "layers": 2, "w0": 15.0, "batch": 256, "lr": 1e-3, "steps": 400, "tol": 5e-3,
       "normalise": False, "dtype": DT, "pool": 4000, "progress": False}


@pytest.fixture(scope="module")
def fitted():
    return siren.fit_siren_sdf(SPHERE, seed=0, **FIT)


def test_siren_fit_reaches_tolerance(fitted):
    sdf, rep = fitted
    assert rep["converged"] and rep["steps"] < FIT["steps"]
    assert rep["surface_error"] < FIT["tol"]
    assert set(rep) >= {"surface_error", "eikonal_error", "normal_error", "steps", "converged"}
    assert 0 <= rep["eikonal_error"] < 0.5 and 0 <= rep["normal_error"] < 0.05
    # near the surface the fit is the sphere's distance; the centre is inside, far points outside
    gen = torch.Generator().manual_seed(12)
    dirs = torch.nn.functional.normalize(torch.randn(2000, 3, generator=gen, dtype=DT), dim=1)
    radii = 0.5 + 0.05 * (torch.rand(2000, 1, generator=gen, dtype=DT) * 2 - 1)
    x = dirs * radii
    with torch.no_grad():
        assert (sdf(x) - I.Sphere(0.5)(x)).abs().mean() < 0.02
        assert float(sdf(torch.zeros(1, 3, dtype=DT))) < 0
        assert (sdf(dirs * 0.4) < 0).all() and (sdf(dirs * 0.6) > 0).all()


def test_siren_seed_reproduces():
    small = dict(FIT, steps=10, tol=0.0)
    a, ra = siren.fit_siren_sdf(SPHERE, seed=3, **small)
    b, rb = siren.fit_siren_sdf(SPHERE, seed=3, **small)
    c, _ = siren.fit_siren_sdf(SPHERE, seed=4, **small)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    assert ra == rb and ra["steps"] == 10 and not ra["converged"]
    assert not torch.equal(a.linears[0].weight, c.linears[0].weight)


def test_siren_fit_normalises_mesh_and_sign_supervision():
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=2.0)
    mesh.apply_translation((3.0, 0.0, 0.0))
    sdf, rep = siren.fit_siren_sdf(mesh, seed=0, **dict(FIT, normalise=True, extent=0.8, steps=5, tol=0.0,
                                                    sign_supervision=True))
    # the bounding box centre goes to 0 and its largest half side (2, up to faceting) to 0.8
    half = (mesh.bounds[1] - mesh.bounds[0]).max() / 2
    torch.testing.assert_close(sdf.norm_centre, torch.as_tensor(mesh.bounds.mean(0), dtype=DT))
    assert float(sdf.norm_scale) == pytest.approx(half / 0.8)
    assert set(rep["losses"]) == {"surface", "normal", "eikonal", "off", "sign"}
    assert all(math.isfinite(v) for v in rep["losses"].values()) and rep["steps"] == 5
    with pytest.raises(ValueError, match="unknown"):
        siren.fit_siren_sdf(mesh, weights={"dirichlet": 1.0}, **dict(FIT, steps=1))
    with pytest.raises(TypeError, match="trimesh.Trimesh"):
        siren.fit_siren_sdf(np.zeros((3, 3)), **FIT)


def test_siren_architecture_and_normalisation():
    g = siren.SirenSDF(3, hidden=16, layers=3, w0=60.0, centre=(1.0, 2.0, 3.0), scale=2.0,
                   generator=torch.Generator().manual_seed(0))
    assert [lin.in_features for lin in g.linears] == [3, 16, 16, 16] and g.linears[-1].out_features == 1
    assert g.linears[0].weight.abs().max() <= 1 / 3
    assert g.linears[1].weight.abs().max() <= math.sqrt(6 / 16) / 60
    x = _rand(5, 3, 13).to(g.linears[0].weight.dtype) + torch.tensor([1.0, 2.0, 3.0])
    torch.testing.assert_close(g.normalise(x), (x - torch.tensor([1.0, 2.0, 3.0])) / 2)
    torch.testing.assert_close(g.mesh_sdf(x), 2 * g(g.normalise(x)))
    paper = siren.SirenSDF()
    assert (paper.hidden, paper.layers, paper.w0) == (128, 6, 60.0)


def test_save_load_round_trip_and_errors(fitted, tmp_path):
    sdf, _ = fitted
    path = siren.save_siren(sdf, tmp_path / "sub" / "sphere.pt")
    assert path.is_file() and not list(path.parent.glob("*.tmp"))
    back = siren.load_siren(path)
    x = _rand(300, 3, 14)
    with torch.no_grad():
        assert torch.equal(back(x), sdf(x))
    assert (back.w0, back.hidden, back.layers) == (sdf.w0, sdf.hidden, sdf.layers)
    torch.testing.assert_close(back.norm_centre, sdf.norm_centre.to(back.norm_centre.dtype))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        siren.load_siren(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint" * 10)
    with pytest.raises(ValueError, match="is not a SirenSDF checkpoint"):
        siren.load_siren(garbage)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="expected format"):
        siren.load_siren(other)
    with pytest.raises(TypeError, match="expected a SirenSDF"):
        siren.save_siren(I.Sphere(), tmp_path / "x.pt")


# ---------------------------------------------------------------- MeshSDF

def test_mesh_sdf_matches_sphere_within_faceting():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    # the mesh lies between the spheres of radius r_in (its faces' distance to 0) and 0.5, so its SDF
    # differs from the sphere's by at most 0.5 - r_in
    r_in = float(np.min(np.abs(np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles[:, 0]))))
    bound = 0.5 - r_in
    assert 0 < bound < 0.01
    x = _rand(800, 3, 15)
    want = I.Sphere(0.5)(x)
    for sign in ("contains", "winding"):
        got = I.MeshSDF(mesh, sign=sign)(x)
        assert got.dtype == DT and got.shape == (800,)
        assert (got - want).abs().max() <= bound + 1e-9
        far = want.abs() > 2 * bound
        assert torch.equal(torch.sign(got[far]), torch.sign(want[far]))


def test_mesh_sdf_errors_and_winding_on_open_mesh():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    holed = trimesh.Trimesh(mesh.vertices, mesh.faces[1:], process=False)
    with pytest.raises(ValueError, match="not watertight"):
        I.MeshSDF(holed)
    g = I.MeshSDF(holed, sign="winding")           # one missing face: the winding number still signs
    v = g(_t([[0.0, 0.0, 0.0], [0.9, 0.0, 0.0]]))
    assert v[0] < 0 < v[1]
    with pytest.raises(TypeError, match="trimesh.Trimesh"):
        I.MeshSDF("mesh.obj")
    with pytest.raises(ValueError, match=r"given shape \(2, 2\)"):
        I.MeshSDF(mesh)(torch.zeros(2, 2, dtype=DT))
