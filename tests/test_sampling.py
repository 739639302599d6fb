"""Tests of efis_nb.surfaces.sampling: samples on the surface, uniform by area / length, reproducible."""
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import trimesh

from efis_nb.surfaces import implicit as imp
from efis_nb.surfaces import sampling


def binomial_ok(count, n, p, sigmas=5.0):
    """|count - n p| within ``sigmas`` binomial standard deviations."""
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p))


# --------------------------------------------------------------------------------- surface 3D


def test_surface_points_lie_in_their_faces():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.6)
    p, nrm, face = sampling.sample_surface(mesh, 4000, seed=1, return_index=True, dtype=torch.float64,
                                           device="cpu")
    assert p.shape == (4000, 3) and nrm.shape == (4000, 3) and face.shape == (4000,)
    assert p.dtype == torch.float64 and face.dtype == torch.int64
    tri = torch.tensor(np.asarray(mesh.triangles))[face]                 # (n, 3, 3)
    # barycentric coordinates of p in its face: all >= 0 and the point is in the face plane
    bary = trimesh.triangles.points_to_barycentric(tri.numpy(), p.numpy())
    assert bary.min() > -1e-9
    recon = (torch.as_tensor(bary)[:, :, None] * tri).sum(1)
    assert torch.allclose(recon, p, atol=1e-12)
    # normals: the unit face normals, outward
    assert torch.allclose(nrm.norm(dim=1), torch.ones(4000, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(nrm, torch.tensor(np.asarray(mesh.face_normals))[face], atol=1e-9)
    assert ((nrm * p).sum(1) > 0).all()


def test_face_choice_proportional_to_area():
    # box 2 x 1 x 0.5: the two faces with normal +-z hold 2 * 2 / 7 of the area
    mesh = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    n = 20000
    p, nrm = sampling.sample_surface(mesh, n, seed=3, dtype=torch.float64, device="cpu")
    total = 2 * (2 * 1 + 2 * 0.5 + 1 * 0.5)
    for axis, area in ((0, 1 * 0.5), (1, 2 * 0.5), (2, 2 * 1)):
        on = int((nrm[:, axis].abs() > 0.5).sum())
        assert binomial_ok(on, n, 2 * area / total), (axis, on)
    # samples lie on the box surface
    assert torch.allclose((p.abs() / torch.tensor([1.0, 0.5, 0.25], dtype=p.dtype)).max(1).values,
                          torch.ones(n, dtype=p.dtype), atol=1e-12)


def test_uniform_inside_a_triangle():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.2, 1.0, 0.0]])
    mesh = trimesh.Trimesh(v, [[0, 1, 2]], process=False)
    n = 20000
    p, _ = sampling.sample_surface(mesh, n, seed=5, dtype=torch.float64, device="cpu")
    bary = trimesh.triangles.points_to_barycentric(np.repeat(v[None], n, 0), p.numpy())
    # the corner triangle at vertex 0 cut by the midpoints has a quarter of the area
    corner = int((bary[:, 0] > 0.5).sum())
    assert binomial_ok(corner, n, 0.25)
    # the middle triangle (all barycentric coordinates < 1/2) too
    middle = int((bary.max(1) < 0.5).sum())
    assert binomial_ok(middle, n, 0.25)
    # the mean is the centroid (std of a coordinate < 0.5 -> 5 sigma < 0.02)
    assert np.allclose(p.numpy().mean(0), v.mean(0), atol=0.02)


def test_surface_samples_reproducible_and_seeded():
    mesh = trimesh.creation.icosphere(subdivisions=1)
    a = sampling.sample_surface(mesh, 100, seed=7, device="cpu")
    b = sampling.sample_surface(mesh, 100, seed=7, device="cpu")
    c = sampling.sample_surface(mesh, 100, seed=8, device="cpu")
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0], c[0])
    assert a[0].dtype == torch.float32
    gen = torch.Generator().manual_seed(7)
    d = sampling.sample_surface(mesh, 100, seed=gen, device="cpu")
    assert torch.equal(a[0], d[0])
    e = sampling.sample_surface(mesh, 100, seed=gen, device="cpu")  # the generator advanced
    assert not torch.equal(d[0], e[0])


def test_projected_samples_of_an_analytic_shape():
    g = imp.Sphere(0.6)
    shape = SimpleNamespace(name="coarse_sphere", dim=3, implicit=g,
                            mesh=trimesh.creation.icosphere(subdivisions=1, radius=0.6), polyline=None)
    p0, _ = sampling.sample_surface(shape, 500, seed=0, dtype=torch.float64, device="cpu")
    assert (p0.norm(dim=1) - 0.6).abs().max() > 1e-2  # flat faces of a coarse mesh
    p, nrm = sampling.sample_surface(shape, 500, seed=0, project=True, dtype=torch.float64, device="cpu")
    assert (p.norm(dim=1) - 0.6).abs().max() < 1e-12
    assert torch.allclose(nrm, p / p.norm(dim=1, keepdim=True), atol=1e-12)


# --------------------------------------------------------------------------------- surface 2D


def test_curve_samples_uniform_by_length_with_outward_normals():
    rect = np.array([[-1.0, -0.5], [1.0, -0.5], [1.0, 0.5], [-1.0, 0.5]])  # counter-clockwise, open
    n = 12000
    p, nrm, seg = sampling.sample_surface(rect, n, seed=2, return_index=True, dtype=torch.float64,
                                          device="cpu")
    assert p.shape == (n, 2) and int(seg.max()) == 3  # the closing segment was added
    long_sides = int(((seg == 0) | (seg == 2)).sum())
    assert binomial_ok(long_sides, n, 4.0 / 6.0)
    expected = torch.tensor([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(nrm, expected[seg])
    # on the rectangle boundary
    assert torch.allclose((p.abs() / torch.tensor([1.0, 0.5], dtype=p.dtype)).max(1).values,
                          torch.ones(n, dtype=p.dtype))
    # uniform along a side: the left half of the bottom side holds half of its samples
    bottom = p[seg == 0]
    assert binomial_ok(int((bottom[:, 0] < 0).sum()), len(bottom), 0.5)


def test_curve_list_with_hole():
    t = np.linspace(0, 2 * np.pi, 201)
    outer = np.stack([0.8 * np.cos(t), 0.8 * np.sin(t)], 1)           # counter-clockwise, closed
    inner = np.stack([0.4 * np.cos(-t), 0.4 * np.sin(-t)], 1)         # clockwise hole
    p, nrm = sampling.sample_surface([outer, inner], 6000, seed=0, dtype=torch.float64, device="cpu")
    r = p.norm(dim=1)
    on_inner = r < 0.6
    assert binomial_ok(int(on_inner.sum()), 6000, 1.0 / 3.0)         # length ratio 0.4 : 1.2
    radial = p / r[:, None]
    dots = (nrm * radial).sum(1)
    assert (dots[~on_inner] > 0.99).all() and (dots[on_inner] < -0.99).all()  # out of the region


# ------------------------------------------------------------------------------ volume / times


def test_volume_samples():
    x = sampling.sample_volume(20000, 3, bound=1.2, seed=4, dtype=torch.float64, device="cpu")
    assert x.shape == (20000, 3) and x.dtype == torch.float64
    assert x.abs().max() <= 1.2
    # mean 0, variance b^2 / 3 (5 sigma tolerances)
    assert x.mean(0).abs().max() < 5 * 1.2 / math.sqrt(3 * 20000)
    assert torch.allclose(x.var(0), torch.full((3,), 1.2**2 / 3, dtype=x.dtype), rtol=0.05)
    assert torch.equal(x, sampling.sample_volume(20000, 3, bound=1.2, seed=4, dtype=torch.float64,
                                                 device="cpu"))
    assert not torch.equal(x, sampling.sample_volume(20000, 3, bound=1.2, seed=5, dtype=torch.float64,
                                                     device="cpu"))
    y = sampling.sample_volume(10, 2, device="cpu")
    assert y.shape == (10, 2) and y.dtype == torch.float32 and y.abs().max() <= 1.0


def test_times():
    t = sampling.sample_times(10000, seed=1, device="cpu")
    assert t.shape == (10000,) and t.min() >= 0 and t.max() <= 1
    assert abs(float(t.mean()) - 0.5) < 5 * math.sqrt(1 / 12 / 10000)
    assert torch.equal(t, sampling.sample_times(10000, seed=1, device="cpu"))


# ---------------------------------------------------------------------------------- landmarks


def test_landmarks_disjoint_and_reproducible():
    train, held = sampling.select_landmarks(1000, 0.01, seed=3, device="cpu")
    assert train.dtype == torch.int64 and len(train) == 10 and len(held) == 990
    both = torch.cat([train, held])
    assert torch.equal(torch.sort(both).values, torch.arange(1000))   # disjoint, covering
    assert torch.all(train[1:] > train[:-1]) and torch.all(held[1:] > held[:-1])
    t2, h2 = sampling.select_landmarks(1000, 0.01, seed=3, device="cpu")
    assert torch.equal(train, t2) and torch.equal(held, h2)
    t3, _ = sampling.select_landmarks(1000, 0.01, seed=4, device="cpu")
    assert not torch.equal(train, t3)
    mesh = trimesh.creation.icosphere(1)                               # 42 vertices
    tm, hm = sampling.select_landmarks(mesh, 0.01, seed=0, device="cpu")
    assert len(tm) == 1 and len(hm) == 41                              # at least one landmark
    full, none = sampling.select_landmarks(50, 1.0, device="cpu")
    assert len(full) == 50 and len(none) == 0


# -------------------------------------------------------------------------------- projection


def test_project_to_surface_torus():
    g = imp.Torus(0.5, 0.2)
    x = sampling.sample_volume(300, 3, bound=0.9, seed=0, dtype=torch.float64, device="cpu")
    x = x[(torch.linalg.vector_norm(x[:, :2], dim=1) > 0.05)]  # away from the axis (medial set)
    y, nrm = sampling.project_to_surface(g, x, steps=3)
    assert g(y).abs().max() < 1e-12
    assert torch.allclose(nrm.norm(dim=1), torch.ones(len(y), dtype=y.dtype))


# --------------------------------------------------------------------------------- bad inputs


def test_bad_inputs():
    mesh = trimesh.creation.icosphere(1)
    with pytest.raises(ValueError, match="non-negative integer"):
        sampling.sample_surface(mesh, -1)
    with pytest.raises(TypeError, match="seed must be an int"):
        sampling.sample_volume(10, 3, seed=1.5)
    with pytest.raises(ValueError, match="empty mesh"):
        sampling.sample_surface(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)), 10)
    with pytest.raises(ValueError, match="project=True needs a Shape"):
        sampling.sample_surface(mesh, 10, project=True)
    with pytest.raises(ValueError, match="NaN"):
        sampling.sample_surface(np.array([[0.0, 0.0], [1.0, np.nan], [0.0, 1.0]]), 10)
    with pytest.raises(ValueError, match=r"shape \(M, 2\)"):
        sampling.sample_surface(np.zeros((5, 3)), 10)
    with pytest.raises(ValueError, match="fraction must lie in"):
        sampling.select_landmarks(100, 1.5)
    with pytest.raises(ValueError, match="bound must be"):
        sampling.sample_volume(10, 3, bound=-1.0)
