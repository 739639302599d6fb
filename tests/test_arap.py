"""ARAP baseline (efis_nb.edit.arap, libigl): constraints, rigid invariance, sequences, bad input."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from efis_nb.edit import arap
from efis_nb.surfaces import shapes


@pytest.fixture(scope="module")
def bar():
    m = shapes.get("bar", res=32).mesh
    h = shapes.editing_handles("bar", "twist", 90)
    return m, arap.nearest_vertices(m, h["handles"]), h["targets"]


def _rigid(x):
    Q = Rotation.from_euler("xyz", [20, 30, 40], degrees=True).as_matrix()
    return x @ Q.T + np.array([0.1, -0.2, 0.05])


def test_handles_land_exactly_and_faces_kept(bar):
    m, idx, targets = bar
    r = arap.arap_deform(m, idx, targets, max_iter=10)
    assert r.handle_error < 1e-9
    assert np.array_equal(r.mesh.faces, m.faces) and r.mesh.is_watertight
    moved = np.linalg.norm(r.mesh.vertices - m.vertices, axis=1)
    assert moved.max() > 0.1          # the twist moved the shape


def test_rigid_motion_is_a_fixed_point_and_the_solve_converges_to_it(bar):
    m, idx, _ = bar
    want = _rigid(m.vertices)
    r = arap.arap_deform(m, idx, want[idx], max_iter=3, initial=want)
    assert np.abs(r.mesh.vertices - want).max() < 1e-4
    errs = [np.abs(arap.arap_deform(m, idx, want[idx], max_iter=k).mesh.vertices - want).max() for k in (5, 40)]
    assert errs[1] < 0.7 * errs[0]


def test_sequence_interpolates_the_constraints(bar):
    m, idx, targets = bar
    key = np.stack([m.vertices[idx], targets])
    frames = arap.arap_sequence(m, idx, [0.0, 1.0], key, [0.0, 0.5, 1.0], max_iter=5)
    assert len(frames) == 3
    assert np.abs(frames[0].vertices - m.vertices).max() < 1e-5       # rest constraints: rest pose (solver round-off)
    np.testing.assert_allclose(frames[1].vertices[idx], 0.5 * (key[0] + key[1]), atol=1e-12)
    np.testing.assert_allclose(frames[2].vertices[idx], targets, atol=1e-12)


def test_bad_inputs_say_what_was_expected(bar):
    m, idx, targets = bar
    with pytest.raises(ValueError, match=r"handle_pos must be \(18, 3\)"):
        arap.arap_deform(m, idx, targets[:-1])
    with pytest.raises(ValueError, match="index the mesh"):
        arap.arap_deform(m, np.array([len(m.vertices)]), targets[:1])
    with pytest.raises(ValueError, match="NaN"):
        arap.arap_deform(m, idx, np.full_like(targets, np.nan))
    with pytest.raises(TypeError, match="trimesh"):
        arap.arap_deform(m.vertices, idx, targets)
    with pytest.raises(ValueError, match="share a nearest vertex"):
        arap.nearest_vertices(m, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="energy"):
        arap.arap_deform(m, idx, targets, energy="bogus")


def test_edge_strain_zero_for_rigid_and_s_minus_one_for_a_scaling(bar):
    m, idx, targets = bar
    assert arap.edge_strain(m, _rigid(np.asarray(m.vertices))).max() < 1e-12
    assert np.allclose(arap.edge_strain(m, 1.3 * np.asarray(m.vertices)), 0.3, atol=1e-12)
    r = arap.arap_deform(m, idx, targets, max_iter=10)
    assert arap.edge_strain(m, r.mesh).max() > 1e-3
    with pytest.raises(ValueError, match="rest mesh's shape"):
        arap.edge_strain(m, np.zeros((3, 3)))
