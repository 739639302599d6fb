"""Tests of efis_nb.surfaces.meshing: exact grid positions, marching-cubes round trips, contours, export."""
import math
import os
import warnings

import numpy as np
import pytest
import torch
import trimesh

from efis_nb.surfaces import meshing, topology


def sphere_field(r=0.7, centre=(0.0, 0.0, 0.0)):
    c = torch.tensor(centre, dtype=torch.float64)
    return lambda x: torch.linalg.vector_norm(x - c.to(x.dtype), dim=1) - r


# ------------------------------------------------------------------------------------------ grid


@pytest.mark.parametrize("res", [2, 17, 64, 97])
def test_grid_coordinates_exact(res):
    b = 1.2
    x = meshing.grid_coordinates(res, b)
    assert x.shape == (res,)
    assert x[0] == -b and x[-1] == b                      # exact corners
    assert np.array_equal(x, -x[::-1])                    # exactly symmetric
    if res % 2 == 1:
        assert x[res // 2] == 0.0                         # exact centre
    i = np.arange(res)
    np.testing.assert_allclose(x, -b + 2 * b * i / (res - 1), rtol=0, atol=4e-16)
    assert np.all(np.diff(x) > 0)


def test_evaluate_grid_positions_exact_3d():
    res, b = 9, 1.2
    axis = meshing.grid_coordinates(res, b)
    for k in range(3):
        # chunk 100 does not divide 9^3 = 729: chunk boundaries fall mid-row
        g = meshing.evaluate_grid(lambda x, k=k: x[:, k], res, bound=b, dim=3, chunk=100,
                                  dtype=torch.float64, device="cpu")
        assert g.shape == (res, res, res) and g.dtype == np.float64
        shape = [1, 1, 1]
        shape[k] = res
        assert np.array_equal(g, np.broadcast_to(axis.reshape(shape), g.shape))
    pts = meshing.evaluate_grid(lambda x: x[:, 0] + 10 * x[:, 1] + 100 * x[:, 2], res, bound=b,
                                dtype=torch.float64, device="cpu")
    assert pts[0, 0, 0] == -111 * b
    assert pts[-1, -1, -1] == 111 * b
    assert pts[res // 2, res // 2, res // 2] == 0.0
    assert pts[-1, 0, 0] == b - 10 * b - 100 * b


def test_evaluate_grid_positions_exact_2d_and_float32():
    res, b = 33, 1.0
    axis32 = meshing.grid_coordinates(res, b).astype(np.float32)
    gx = meshing.evaluate_grid(lambda x: x[:, 0], res, bound=b, dim=2, device="cpu")
    gy = meshing.evaluate_grid(lambda x: x[:, 1], res, bound=b, dim=2, device="cpu")
    assert gx.dtype == np.float32 and gx.shape == (res, res)
    assert np.array_equal(gx, np.broadcast_to(axis32[:, None], gx.shape))
    assert np.array_equal(gy, np.broadcast_to(axis32[None, :], gy.shape))
    assert gx[0, 0] == -1.0 and gx[-1, 0] == 1.0 and gx[16, 5] == 0.0


def test_evaluate_grid_chunking_does_not_change_values():
    f = sphere_field()
    a = meshing.evaluate_grid(f, 20, chunk=7, dtype=torch.float64, device="cpu")
    b = meshing.evaluate_grid(f, 20, chunk=20**3, dtype=torch.float64, device="cpu")
    assert np.array_equal(a, b)


def test_evaluate_grid_runs_without_autograd_and_accepts_column_output():
    seen = []

    def field(x):
        seen.append((torch.is_grad_enabled(), x.shape[0]))
        return (x.norm(dim=1) - 0.5)[:, None]  # (N, 1) is accepted

    g = meshing.evaluate_grid(field, 10, chunk=300, device="cpu")
    assert g.shape == (10, 10, 10)
    assert all(not enabled for enabled, _ in seen)
    assert max(n for _, n in seen) <= 300 and sum(n for _, n in seen) == 1000


def test_evaluate_grid_bad_inputs():
    with pytest.raises(ValueError, match="NaN"):
        meshing.evaluate_grid(lambda x: torch.where(x[:, 0] > 0.5, float("nan"), 1.0), 8, device="cpu")
    with pytest.raises(ValueError, match="must map x of shape"):
        meshing.evaluate_grid(lambda x: x, 8, device="cpu")
    with pytest.raises(ValueError, match="res must be"):
        meshing.evaluate_grid(sphere_field(), 1)
    with pytest.raises(ValueError, match="dim must be 2 or 3"):
        meshing.evaluate_grid(sphere_field(), 8, dim=4)
    with pytest.raises(TypeError, match="callable"):
        meshing.evaluate_grid(np.zeros(3), 8)


def test_evaluate_grid_follows_module_parameters_dtype():
    lin = torch.nn.Linear(3, 1).double()
    g = meshing.evaluate_grid(lin, 6)
    assert g.dtype == np.float64


# ------------------------------------------------------------------------------- marching cubes


def _radius_error(mesh, r):
    return np.abs(np.linalg.norm(mesh.vertices, axis=1) - r)


def test_sphere_round_trip_and_convergence():
    r, b = 0.7, 1.2
    errors = {}
    for res in (32, 64):
        mesh = meshing.extract_mesh(sphere_field(r), res=res, bound=b, device="cpu")
        h = 2 * b / (res - 1)
        err = _radius_error(mesh, r)
        assert err.max() < h, (res, err.max(), h)  # below a voxel
        assert mesh.is_watertight and mesh.euler_number == 2
        assert abs(mesh.volume - 4 / 3 * math.pi * r**3) / (4 / 3 * math.pi * r**3) < 0.03
        # outward: face normals along the radial direction
        radial = mesh.triangles_center / np.linalg.norm(mesh.triangles_center, axis=1, keepdims=True)
        assert np.all((mesh.face_normals * radial).sum(1) > 0.5)
        errors[res] = err.mean()
    assert errors[64] < 0.5 * errors[32]


def test_mesh_world_coordinates_for_off_centre_sphere():
    c = (0.3, -0.2, 0.1)
    mesh = meshing.extract_mesh(sphere_field(0.4, c), res=48, bound=1.0, device="cpu")
    np.testing.assert_allclose(mesh.vertices.mean(0), c, atol=5e-3)
    assert np.abs(np.linalg.norm(mesh.vertices - np.array(c), axis=1) - 0.4).max() < 2.0 / 47


def test_normals_follow_field_gradient():
    # positive inside: normals point inward, the signed volume is negative; the "inside" (negative
    # values) is now the outer region, which reaches the box boundary
    with pytest.warns(UserWarning, match="cut by the grid box"):
        mesh = meshing.extract_mesh(lambda x: -sphere_field(0.6)(x), res=24, device="cpu")
    assert mesh.is_watertight and mesh.volume < 0


def test_extract_mesh_from_grid_equals_from_field():
    f = sphere_field(0.5)
    grid = meshing.evaluate_grid(f, 24, dtype=torch.float64, device="cpu")
    a = meshing.extract_mesh(grid, bound=1.2)
    b = meshing.extract_mesh(f, res=24, dtype=torch.float64, device="cpu")
    c = meshing.extract_mesh(torch.as_tensor(grid), bound=1.2)
    assert np.array_equal(a.faces, b.faces) and np.allclose(a.vertices, b.vertices)
    assert np.allclose(a.vertices, c.vertices)


def test_level_not_crossed_raises_or_warns():
    f = lambda x: x.norm(dim=1) + 1.0
    with pytest.raises(ValueError, match="level 0.0 is not crossed"):
        meshing.extract_mesh(f, res=16, device="cpu")
    with pytest.warns(UserWarning, match="not crossed"):
        mesh = meshing.extract_mesh(f, res=16, allow_empty=True, device="cpu")
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) == 0
    with pytest.raises(ValueError, match="not crossed"):
        meshing.extract_contours(lambda x: -x.norm(dim=1) - 1.0, res=16, device="cpu")


def test_surface_cut_by_the_box_warns():
    with pytest.warns(UserWarning, match="cut by the grid box"):
        mesh = meshing.extract_mesh(sphere_field(1.1), res=24, bound=1.0, device="cpu")
    assert not mesh.is_watertight
    with pytest.warns(UserWarning, match="cut by the grid box"):
        meshing.extract_contours(lambda x: x[:, 0], res=16, device="cpu")


def test_extract_mesh_bad_grids():
    g = np.ones((8, 8, 8))
    g[0, 0, 0] = -1
    g[3, 4, 5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        meshing.extract_mesh(g)
    with pytest.raises(ValueError, match="3D grid"):
        meshing.extract_mesh(np.ones((8, 8)))


# ------------------------------------------------------------------------------------ contours


def _signed_area(c):
    return 0.5 * np.sum(c[:-1, 0] * c[1:, 1] - c[1:, 0] * c[:-1, 1])


def test_contours_circle_round_trip_and_orientation():
    r, b = 0.6, 1.2
    errs = {}
    for res in (64, 128):
        curves = meshing.extract_contours(lambda x: x.norm(dim=1) - r, res=res, bound=b, device="cpu")
        assert len(curves) == 1
        c = curves[0]
        assert c.shape[1] == 2 and np.array_equal(c[0], c[-1])  # closed
        e = np.abs(np.linalg.norm(c, axis=1) - r)
        assert e.max() < 2 * b / (res - 1)
        assert _signed_area(c) > 0                              # counter-clockwise, inside on the left
        assert abs(_signed_area(c) - math.pi * r**2) / (math.pi * r**2) < 0.01
        errs[res] = e.mean()
    assert errs[128] < 0.5 * errs[64]


def test_contours_annulus_hole_is_clockwise():
    f = lambda x: torch.maximum(x.norm(dim=1) - 0.8, 0.4 - x.norm(dim=1))
    curves = meshing.extract_contours(f, res=96, bound=1.0, device="cpu")
    assert len(curves) == 2
    areas = sorted(_signed_area(c) for c in curves)
    assert areas[0] < 0 < areas[1]
    np.testing.assert_allclose(areas, [-math.pi * 0.16, math.pi * 0.64], rtol=0.01)


# -------------------------------------------------------------------------------------- export


def test_export_ply_binary_round_trip(tmp_path):
    mesh = meshing.extract_mesh(sphere_field(0.5), res=20, device="cpu")
    path = tmp_path / "sphere.ply"
    assert meshing.export_ply(mesh, path) == str(path)
    with open(path, "rb") as f:
        header = f.read(200)
    assert header.startswith(b"ply") and b"format binary_little_endian 1.0" in header
    back = trimesh.load(path, process=False)
    assert np.array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(back.vertices, mesh.vertices, rtol=0, atol=1e-6)
    assert os.listdir(tmp_path) == ["sphere.ply"]  # no temporary left behind
    meshing.export_ply(mesh, path)                   # overwrite works
    assert os.listdir(tmp_path) == ["sphere.ply"]


def test_export_ply_bad_inputs(tmp_path):
    mesh = trimesh.creation.icosphere(1)
    with pytest.raises(ValueError, match=r"must end in \.ply"):
        meshing.export_ply(mesh, tmp_path / "a.obj")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        meshing.export_ply(mesh, tmp_path / "missing" / "a.ply")
    with pytest.raises(TypeError, match="trimesh.Trimesh"):
        meshing.export_ply(np.zeros((3, 3)), tmp_path / "a.ply")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        meshing.export_ply(mesh, tmp_path / "ok.ply")


# ------------------------------------------------------------------------------------------ narrow band


def wavy_sphere(seed=0):
    """|x| - 0.6 plus a random smooth perturbation (slope below 2), float64."""
    g = torch.Generator().manual_seed(seed)
    w = 4.0 * torch.randn(6, 3, generator=g, dtype=torch.float64)
    b = torch.rand(6, generator=g, dtype=torch.float64) * 6.28
    a = 0.02 * torch.randn(6, generator=g, dtype=torch.float64)
    return lambda x: torch.linalg.vector_norm(x, dim=1) - 0.6 + torch.sin(x @ w.T + b) @ a


def test_refine_grid_meshes_as_the_full_finer_grid():
    f, b = wavy_sphere(), 1.2
    coarse = meshing.evaluate_grid(f, 17, b, dtype=torch.float64, device="cpu")
    fine, stats = meshing.refine_grid(f, coarse, b, 2, dtype=torch.float64, device="cpu")
    full = meshing.evaluate_grid(f, 65, b, dtype=torch.float64, device="cpu")
    assert fine.shape == full.shape == (65,) * 3 and stats["res"] == 65
    assert np.array_equal(fine[::4, ::4, ::4], coarse)                 # the coarse nodes are kept exactly
    assert np.array_equal(np.sign(fine), np.sign(full))                # interpolated far nodes keep the sign
    near = np.abs(full) < 0.1
    assert np.array_equal(fine[near], full[near])                      # evaluated, not interpolated, near 0
    assert sum(stats["evaluated"]) < 0.5 * 65 ** 3 and 1.0 < stats["max_slope"] < 2.0
    a, c = meshing.extract_mesh(fine, bound=b), meshing.extract_mesh(full, bound=b)
    assert np.array_equal(a.faces, c.faces) and np.array_equal(a.vertices, c.vertices)


def test_refine_grid_warns_when_the_field_is_too_steep_for_its_band():
    f = lambda x: 10.0 * (torch.linalg.vector_norm(x, dim=1) - 0.5)   # noqa: E731
    coarse = meshing.evaluate_grid(f, 9, 1.2, dtype=torch.float64, device="cpu")
    with pytest.warns(UserWarning, match="slope reaches .* raise band"):
        meshing.refine_grid(f, coarse, 1.2, 1, band=1.0, dtype=torch.float64, device="cpu")
    with pytest.raises(ValueError, match="levels must be an integer >= 1"):
        meshing.refine_grid(f, coarse, 1.2, 0)


def hair_and_speck():
    """A sphere (radius 0.45) with a hair of radius 0.3 h along (2, 1, 0) that the res-33 grid over
    [-1.2, 1.2]^3 (h = 0.075) sees at lone nodes only, and a separate speck of radius 0.3 h on a node."""
    h = 0.075
    d = torch.tensor([2.0, 1.0, 0.0], dtype=torch.float64) / 5 ** 0.5
    n = torch.tensor([0.6, 0.0, 0.0], dtype=torch.float64)            # a node on the hair's axis
    a, e = n - 0.4 * d, n + 0.02 * d
    q = torch.tensor([-0.6, 0.6, 0.6], dtype=torch.float64)           # a node, far from the sphere

    def f(x):
        x = x.double()
        s = torch.clamp((x - a) @ d, 0.0, float((e - a) @ d))
        hair = torch.linalg.vector_norm(x - a - s[:, None] * d, dim=1) - 0.3 * h
        speck = torch.linalg.vector_norm(x - q, dim=1) - 0.3 * h
        return torch.minimum(torch.minimum(torch.linalg.vector_norm(x, dim=1) - 0.45, hair), speck)
    return f


def test_field_topology_joins_a_thin_feature_and_keeps_a_real_piece():
    f = hair_and_speck()
    t = topology.field_topology(f, res=33)
    assert t["res"] == 33 and t["components"] == 3 and t["faces"][1:] == [8, 8]   # two lone-node pieces
    assert t["pieces_checked"] == 2 and len(t["pieces_joined"]) == 1
    (j,) = t["pieces_joined"]
    assert j["inside"] and j["faces"] == 8 and np.allclose(j["at"], [0.6, 0.0, 0.0], atol=0.05)   # the hair's
    assert t["components_checked"] == 2 and t["genus_checked"] == [0, 0]      # the speck is a real piece
    none = topology.field_topology(f, res=33, verify=0)
    assert none["pieces_checked"] == 0 and none["components_checked"] == 3
    fine = topology.field_topology(f, res=33, refine=1)
    assert fine["res"] == 65 and fine["band"]["evaluated"][0] < 65 ** 3 / 4
