"""Tests of efis_nb.surfaces.shapes: built-in shapes, the articulated figure, editing handles, real meshes."""
import math
import warnings

import numpy as np
import pytest
import torch
import trimesh

from efis_nb.surfaces import figure, shapes

# genus expected for each shape, independent of what the registry declares
GENUS_3D = {"sphere": 0, "noisy_sphere": 0, "rounded_box": 0, "blob": 0, "torus": 1, "square_ring": 1, "double_torus": 2,
            "bar": 0, "tube": 1, "figure_rest": 0, "figure_t_pose": 0, "figure_arms_up": 0,
            "figure_walk": 0, "figure_wave": 0, "figure_turned": 0, "figure_step_up": 0}
HOLES_2D = {"circle": 0, "disc": 0, "star": 0, "rounded_box_2d": 0, "annulus": 1, "letter_A": 1,
            "letter_B": 2, "letter_C": 0, "letter_D": 1, "letter_E": 0, "letter_O": 1, "letter_P": 1,
            "letter_S": 0}


def g64(shape, x):
    with torch.no_grad():
        return shape.implicit(torch.tensor(np.asarray(x), dtype=torch.float64)).numpy()


def test_names():
    n3, n2 = shapes.names(3), shapes.names(2)
    assert set(n3) == set(GENUS_3D) and set(n2) == set(HOLES_2D)
    assert shapes.names() == [n for n in shapes.names() if n in n3 or n in n2]
    assert len(shapes.names()) == len(n3) + len(n2)
    with pytest.raises(ValueError, match="dim must be"):
        shapes.names(4)
    with pytest.raises(KeyError, match="unknown shape 'teapot'"):
        shapes.get("teapot")


@pytest.mark.parametrize("name", sorted(GENUS_3D))
def test_3d_shapes(name):
    s = shapes.get(name)
    assert s.name == name and s.dim == 3 and s.implicit.dim == 3 and s.polyline is None
    m = s.mesh
    report = shapes.check_mesh(m, name)          # raises if not watertight
    assert m.is_watertight and report.n_components == 1
    assert report.genus == GENUS_3D[name] == s.genus
    assert report.volume > 0                     # outward normals
    assert np.abs(m.vertices).max() < 0.95       # inside [-1, 1]^3 with a margin
    assert np.abs(g64(s, m.vertices)).max() < 1e-6   # vertices on the zero level set
    # outward normals agree with the implicit's gradient
    c = torch.tensor(np.asarray(m.triangles_center), dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(s.implicit(c).sum(), c)
    dots = (torch.tensor(np.asarray(m.face_normals)) * grad).sum(1)
    assert (dots > 0).all()


@pytest.mark.parametrize("name", sorted(HOLES_2D))
def test_2d_shapes(name):
    s = shapes.get(name)
    assert s.dim == 2 and s.implicit.dim == 2 and s.mesh is None
    assert s.genus == HOLES_2D[name]
    areas = []
    for c in s.polyline:
        assert c.ndim == 2 and c.shape[1] == 2 and np.array_equal(c[0], c[-1])   # closed
        assert np.abs(g64(s, c)).max() < 1e-6
        assert np.abs(c).max() < 0.95
        areas.append(0.5 * np.sum(c[:-1, 0] * c[1:, 1] - c[1:, 0] * c[:-1, 1]))
    assert sum(a > 0 for a in areas) == 1                      # one solid part, counter-clockwise
    assert sum(a < 0 for a in areas) == HOLES_2D[name]         # holes clockwise
    # the enclosed area agrees with the implicit (Monte Carlo on a grid)
    t = np.linspace(-1, 1, 121)
    X, Y = np.meshgrid(t, t, indexing="ij")
    inside = (g64(s, np.stack([X.ravel(), Y.ravel()], 1)) < 0).mean() * (2 * 121 / 120) ** 2
    assert abs(sum(areas) - inside) < 0.03 * inside + 0.01
    # the implicit is negative just left of each curve (inside on the left), positive right of it
    for c in s.polyline:
        d = np.diff(c, axis=0)
        keep = np.linalg.norm(d, axis=1) > 1e-9
        mid, d = ((c[:-1] + c[1:]) / 2)[keep], d[keep]
        left = np.stack([-d[:, 1], d[:, 0]], 1) / np.linalg.norm(d, axis=1, keepdims=True)
        assert (g64(s, mid + 1e-4 * left) < 0).mean() > 0.99
        assert (g64(s, mid - 1e-4 * left) > 0).mean() > 0.99


def test_circle_and_sphere_are_exact():
    c = shapes.get("circle")
    assert np.abs(np.linalg.norm(c.polyline[0], axis=1) - 0.6).max() < 1e-12
    s = shapes.get("sphere")
    assert s.resolution is None and np.abs(np.linalg.norm(s.mesh.vertices, axis=1) - 0.6).max() < 1e-12


def test_cache_builds_once_and_returns_copies():
    a, b = shapes.get("torus"), shapes.get("torus")
    assert a.implicit is b.implicit                 # built once
    assert a.mesh is not b.mesh and np.array_equal(a.mesh.vertices, b.mesh.vertices)
    a.mesh.vertices += 1.0                           # modifying a copy leaves the cache intact
    assert np.array_equal(shapes.get("torus").mesh.vertices, b.mesh.vertices)
    coarse = shapes.get("torus", res=32)
    assert coarse.resolution == 32 and len(coarse.mesh.vertices) < len(b.mesh.vertices)
    assert shapes.check_mesh(coarse.mesh).genus == 1


def test_letters_beyond_the_list_and_bad_letters():
    s = shapes.get("letter_R")
    assert s.genus == 1
    with pytest.raises(ValueError, match="separate solid parts"):
        shapes.get("letter_i")
    with pytest.raises(KeyError, match="one character"):
        shapes.get("letter_AB")


# ----------------------------------------------------------------------------------------- figure


POSED = ["t_pose", "arms_up", "walk", "wave"]


def test_figure_same_connectivity_and_on_the_posed_surface():
    rest = figure.figure_pose("rest")
    with warnings.catch_warnings():
        warnings.simplefilter("error")               # named poses have no folded face
        posed = {p: figure.figure_pose(p) for p in POSED}
    for p, s in posed.items():
        assert np.array_equal(s.mesh.faces, rest.mesh.faces)
        assert s.mesh.vertices.shape == rest.mesh.vertices.shape
        assert np.abs(g64(s, s.mesh.vertices)).max() < 1e-3, p
        assert s.mesh.is_watertight and np.abs(s.mesh.vertices).max() < 0.95
        assert not np.allclose(s.mesh.vertices, rest.mesh.vertices)   # the pose moved something
    # the rest pose reproduces the rest mesh
    fig = figure._figure(128)
    assert np.array_equal(rest.mesh.vertices, fig.rest_mesh.vertices)
    # shapes.get("figure_<pose>") is the same figure
    assert np.array_equal(shapes.get("figure_walk").mesh.vertices, posed["walk"].mesh.vertices)


def test_figure_vertex_order_follows_the_bones():
    fig = figure._figure(128)
    rest = fig.rest_mesh.vertices
    w = fig.weights
    assert w.shape == (len(rest), len(fig.bone_names)) and np.allclose(w.sum(1), 1.0)
    angles = {"shoulder_l": 40.0, "elbow_l": 50.0, "hip_r": 20.0, "root": 15.0}
    posed = fig.pose(angles).mesh.vertices
    T = fig.transforms(angles)
    for bone in ("forearm_l", "thigh_r", "head"):
        bi = fig.bone_names.index(bone)
        rigid = w[:, bi] > 0.999                     # vertices well inside one bone's region
        assert rigid.sum() > 50
        R, t = T[bone]
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        # each such vertex moved with its bone (the projection only corrects blend regions)
        err = np.linalg.norm(rest[rigid] @ R.T + t - posed[rigid], axis=1)
        assert np.percentile(err, 95) < 2e-3 and err.max() < 2e-2, (bone, err.max())


def test_figure_joints_and_root_rotation():
    fig = figure._figure(128)
    j0, j1 = fig.joints("rest"), fig.joints({"root": 90.0})
    # a quarter turn about +y maps (x, y, z) to (z, y, -x)
    for k in j0:
        x, y, z = j0[k]
        assert np.allclose(j1[k], [z, y, -x], atol=1e-12)
    # arms_up raises the hands above the shoulders
    up = fig.joints("arms_up")
    assert up["forearm_l_end"][1] > up["upper_arm_l"][1]
    assert j0["forearm_l_end"][1] < j0["upper_arm_l"][1]


def test_interpolated_poses():
    mid = figure.interpolate_pose("rest", "walk", 0.5)
    assert mid["hip_l"] == pytest.approx(12.5) and mid["root"] == 0.0
    assert figure.interpolate_pose("rest", "walk", 1.0) == figure.Figure._angles("walk")
    seq = figure.figure_sequence("rest", "arms_up", [0.0, 0.5, 1.0])
    assert np.array_equal(seq[0].mesh.vertices, figure.figure_pose("rest").mesh.vertices)
    assert np.allclose(seq[2].mesh.vertices, figure.figure_pose("arms_up").mesh.vertices)
    assert np.abs(g64(seq[1], seq[1].mesh.vertices)).max() < 1e-3
    # the in-between pose lies between the end poses (the hand height is monotone)
    hand = np.argmax(figure._figure(128).weights[:, figure._figure(128).bone_names.index("forearm_l")])
    ys = [s.mesh.vertices[hand, 1] for s in seq]
    assert ys[0] < ys[1] < ys[2]


def test_figure_bad_inputs_and_folding_warning():
    with pytest.raises(ValueError, match="unknown joint angle"):
        figure.figure_pose({"tail": 10.0})
    with pytest.raises(KeyError, match="unknown pose"):
        figure.figure_pose("dance")
    with pytest.raises(ValueError, match="must be finite"):
        figure.figure_pose({"hip_l": float("nan")})
    with pytest.warns(UserWarning, match="fold over"):
        figure.figure_pose({"hip_l": 100.0, "knee_l": 100.0})


# --------------------------------------------------------------------------------------- editing


@pytest.mark.parametrize("name", ["bar", "tube"])
def test_twist_handles(name):
    h = shapes.editing_handles(name, kind="twist")
    P, Q = h["handles"], h["targets"]
    assert P.shape == Q.shape and P.ndim == 2 and P.shape[1] == 3 and P.dtype == np.float64
    assert np.abs(g64(shapes.get(name), P)).max() < 1e-9          # handles on the surface
    assert np.array_equal(P[:, 0], Q[:, 0])                         # twist about the x axis
    assert np.allclose(np.linalg.norm(P[:, 1:], axis=1), np.linalg.norm(Q[:, 1:], axis=1))
    left, right = P[:, 0] < 0, P[:, 0] > 0
    assert left.sum() == right.sum() > 0

    def turn(p, q):  # signed angle (degrees) from p to q in the yz plane, where defined
        keep = np.linalg.norm(p, axis=1) > 1e-9
        a = np.degrees(np.arctan2(q[keep, 1], q[keep, 0]) - np.arctan2(p[keep, 1], p[keep, 0]))
        return (a + 180) % 360 - 180

    assert np.allclose(turn(P[right, 1:], Q[right, 1:]), 45.0)
    assert np.allclose(turn(P[left, 1:], Q[left, 1:]), -45.0)
    # relative twist between the two ends: 90 degrees
    assert np.allclose(turn(Q[left, 1:], Q[right, 1:]), 90.0)


@pytest.mark.parametrize("name", ["bar", "tube"])
def test_bend_handles(name):
    h = shapes.editing_handles(name, kind="bend")
    P, Q = h["handles"], h["targets"]
    left, right = P[:, 0] < 0, P[:, 0] > 0
    # each end moves rigidly: distances within an end are kept
    for side in (left, right):
        dp = np.linalg.norm(P[side][:, None] - P[side][None], axis=-1)
        dq = np.linalg.norm(Q[side][:, None] - Q[side][None], axis=-1)
        assert np.allclose(dp, dq, atol=1e-12)

    def end_axis(X):  # direction of the bar axis at an end: the normal of the end-face points
        c = X - X.mean(0)
        return np.linalg.svd(c)[2][-1]

    a, b = end_axis(Q[left]), end_axis(Q[right])
    angle = np.degrees(np.arccos(abs(a @ b)))
    assert angle == pytest.approx(90.0, abs=1e-6)
    assert np.allclose(Q[:, 2], P[:, 2])                  # bending in the xy plane
    assert np.abs(Q).max() < 1.0 and Q[:, 1].mean() > 0.1  # bent upwards, still in the box
    with pytest.raises(ValueError, match="'bar' and 'tube'"):
        shapes.editing_handles("sphere")
    with pytest.raises(ValueError, match="kind must be"):
        shapes.editing_handles("bar", kind="squash")


# ------------------------------------------------------------------------------------ real meshes


@pytest.mark.parametrize("ext", ["ply", "obj", "off"])
def test_load_mesh_round_trip_keeps_vertex_order(tmp_path, ext):
    m = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(m.vertices))         # a vertex order trimesh would not choose
    inv = np.argsort(perm)
    m = trimesh.Trimesh(m.vertices[perm], inv[m.faces], process=False)
    path = tmp_path / f"s.{ext}"
    m.export(path)
    back = shapes.load_mesh(path)
    assert isinstance(back, trimesh.Trimesh)
    assert np.allclose(back.vertices, m.vertices, atol=1e-6) and np.array_equal(back.faces, m.faces)


def test_load_mesh_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no mesh file"):
        shapes.load_mesh(tmp_path / "missing.ply")
    (tmp_path / "pts.xyz").write_text("0 0 0\n")
    with pytest.raises(ValueError, match="unsupported mesh format"):
        shapes.load_mesh(tmp_path / "pts.xyz")
    (tmp_path / "empty.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError, match="no triangles"):
        shapes.load_mesh(tmp_path / "empty.obj")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(ValueError, match="could not read"):
        shapes.load_mesh(tmp_path / "bad.ply")


def test_normalise_and_undo():
    m = trimesh.creation.box(extents=(4.0, 2.0, 1.0))
    m.apply_translation((10.0, -3.0, 2.0))
    n, T = shapes.normalise(m, bound=1.0, margin=0.1)
    assert np.allclose(n.bounds, [[-0.9, -0.45, -0.225], [0.9, 0.45, 0.225]])
    assert np.allclose(T.inverse().apply(n.vertices), m.vertices)
    assert np.allclose(T.apply(m.vertices), n.vertices)
    assert np.allclose(trimesh.transform_points(m.vertices, T.matrix), n.vertices)
    assert np.allclose(m.bounds[0], [8.0, -4.0, 1.5])   # the input is untouched
    x = torch.tensor(m.vertices[:5], dtype=torch.float64)
    assert torch.allclose(T.apply(x), torch.tensor(n.vertices[:5]))
    with pytest.raises(ValueError, match="margin"):
        shapes.normalise(m, bound=1.0, margin=1.0)


def test_normalise_pair_shared_scale_and_feet():
    a = trimesh.creation.box(extents=(1.0, 2.0, 1.0))
    b = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b.apply_translation((3.0, 5.0, 0.0))
    an, bn, Ta, Tb = shapes.normalise_pair(a, b)
    assert Ta.scale == Tb.scale and np.array_equal(Ta.translation, Tb.translation)
    assert np.abs(np.concatenate([an.vertices, bn.vertices])).max() == pytest.approx(0.9)
    an, bn, Ta, Tb = shapes.normalise_pair(a, b, align_feet=True)
    assert an.bounds[0, 1] == pytest.approx(bn.bounds[0, 1])     # feet on one level
    assert Ta.scale == Tb.scale
    # the relative size is kept: b is half as tall as a
    assert np.ptp(bn.vertices[:, 1]) == pytest.approx(0.5 * np.ptp(an.vertices[:, 1]))
    assert np.allclose(Tb.inverse().apply(bn.vertices), b.vertices)
    assert np.allclose(Ta.inverse().apply(an.vertices), a.vertices)
    assert np.abs(np.concatenate([an.vertices, bn.vertices])).max() <= 0.9 + 1e-12


def test_check_mesh_errors_and_warnings():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    rep = shapes.check_mesh(sphere)
    assert (rep.genus, rep.n_components, rep.euler) == (0, 1, 2)
    torus = trimesh.creation.torus(major_radius=0.5, minor_radius=0.2)
    assert shapes.check_mesh(torus).genus == 1
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[:-3], process=False)
    with pytest.raises(ValueError, match="not watertight"):
        shapes.check_mesh(holed)
    two = trimesh.util.concatenate([sphere, sphere.copy().apply_translation((3.0, 0.0, 0.0))])
    with pytest.warns(UserWarning, match="2 connected components"):
        rep2 = shapes.check_mesh(two)
    assert rep2.n_components == 2 and rep2.genus == 0
    inverted = sphere.copy()
    inverted.invert()
    with pytest.warns(UserWarning, match="inward-facing"):
        shapes.check_mesh(inverted)
    with pytest.raises(ValueError, match="empty"):
        shapes.check_mesh(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)))


def test_check_pair():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    box = trimesh.creation.box()
    torus = trimesh.creation.torus(major_radius=0.5, minor_radius=0.2)
    ra, rb = shapes.check_pair(sphere, box)
    assert ra.genus == rb.genus == 0
    with pytest.raises(ValueError, match="genus mismatch: source has genus 0, target has genus 1"):
        shapes.check_pair(sphere, torus)
    with pytest.raises(ValueError, match="genus mismatch"):
        shapes.check_pair(shapes.get("circle"), shapes.get("annulus"))
    assert shapes.check_pair(shapes.get("torus"), shapes.get("tube"))[0].genus == 1
    two = trimesh.util.concatenate([sphere, sphere.copy().apply_translation((3.0, 0.0, 0.0))])
    with pytest.warns(UserWarning), pytest.raises(ValueError, match="component mismatch"):
        shapes.check_pair(two, sphere)
    assert math.isfinite(ra.volume)
    # reports of meshes checked before are taken as they are, not checked again
    rt = shapes.check_mesh(torus)
    assert shapes.check_pair(ra, rb) == (ra, rb)
    with pytest.raises(ValueError, match="genus mismatch: source has genus 0, target has genus 1"):
        shapes.check_pair(ra, rt)


def test_names_list_every_pose_of_the_figure():
    from efis_nb.surfaces import figure
    assert [n for n in shapes.names(3) if n.startswith("figure_")] == [f"figure_{p}" for p in figure.POSES]


# ------------------------------------------------------------------ shapes of any implicit (Fig. 25)
def test_from_implicit_rbf_sphere_and_circle():
    # one Gaussian, w = 1, level 0.5: exp(-r^2 / (2 sigma^2)) = 0.5 at r = sigma sqrt(2 ln 2), a sphere / circle
    from efis_nb.surfaces import implicit as imp
    sigma = 0.3
    radius = sigma * math.sqrt(2 * math.log(2))
    s3 = shapes.from_implicit(imp.RBFImplicit([[0.1, 0.0, -0.1]], [1.0], sigma=sigma, level=0.5), "rbf3", res=48)
    assert s3.dim == 3 and s3.genus == 0 and s3.mesh.is_watertight and s3.resolution == 48
    r = np.linalg.norm(np.asarray(s3.mesh.vertices) - [0.1, 0.0, -0.1], axis=1)
    assert np.abs(r - radius).max() < 1e-5 and s3.mesh.volume > 0
    s2 = shapes.from_implicit(imp.RBFImplicit([[0.0, 0.2]], [1.0], sigma=sigma, level=0.5), "rbf2", res=64)
    assert s2.dim == 2 and s2.genus == 0 and len(s2.polyline) == 1
    c = s2.polyline[0]
    assert np.array_equal(c[0], c[-1]) and shapes._signed_area(c) > 0          # closed, inside on the left
    assert np.abs(np.linalg.norm(c - [0.0, 0.2], axis=1) - radius).max() < 1e-5


def test_from_implicit_measures_genus_and_refuses_what_no_flow_can_morph():
    from efis_nb.surfaces import implicit as imp
    torus = shapes.from_implicit(imp.Torus(0.5, 0.2), "t", res=48)
    assert torus.genus == 1
    with pytest.raises(ValueError, match="genus 1, expected 0"):
        shapes.from_implicit(imp.Torus(0.5, 0.2), "t", res=48, genus=0)
    apart = imp.RBFImplicit([[-0.6, 0, 0], [0.6, 0, 0]], [1.0, 1.0], sigma=0.15, level=0.5)
    with pytest.raises(ValueError, match="2 separate parts"):
        shapes.from_implicit(apart, "two", res=48)
    with pytest.warns(UserWarning, match="cut by the grid box"), pytest.raises(ValueError, match="not closed"):
        shapes.from_implicit(imp.Sphere(1.3), "big", res=32)       # cut by the box
    with pytest.raises(ValueError, match="res must be"):
        shapes.from_implicit(imp.Sphere(0.5), "s", res=8)
