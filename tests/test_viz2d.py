"""Tests of efis_nb.viz.view2d: the Fig. 2 geometry (crossings in R^2, none in space-time), and that the
pictures show what they claim (frames equal the field on the grid, one panel per time, ...)."""
import math

import matplotlib

matplotlib.use("Agg")

import ipywidgets as widgets
import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch

from efis_nb import EFISFlow
from efis_nb.morphing.fields import MorphField, SpaceTimeField, trajectories
from efis_nb.surfaces.implicit import Circle, Star
from efis_nb.surfaces.meshing import evaluate_grid
from efis_nb.viz import view2d

RECT = np.array([[-0.45, -0.2], [0.45, -0.2], [0.45, 0.2], [-0.45, 0.2]])


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _flow(seed=0):
    gen = torch.Generator().manual_seed(seed)
    return EFISFlow(2, "ci", n_layers=4, width=16).double().perturb_(0.3, gen)


class _Still(SpaceTimeField):
    """A 2D space-time field without a flow: a circle that does not move."""

    dim = 2

    def forward(self, x, t):
        return x.norm(dim=1) - 0.5


def _field(mode="meanw", seed=0):
    return MorphField(_flow(seed), Circle(0.6), Star(5, 0.8, 0.4), mode)


# ------------------------------------------------------------------------------------------ Fig. 2
def test_rigid_motion_is_rigid_and_hits_its_end_pose():
    times = np.linspace(0.0, 1.0, 11)
    P = view2d.rigid_motion(RECT, times, angle=math.pi / 3, translation=(1.0, -0.5))
    assert P.shape == (11, 4, 2)
    np.testing.assert_allclose(P[0], RECT, atol=1e-15)
    c = RECT.mean(0)
    R = np.array([[math.cos(math.pi / 3), -math.sin(math.pi / 3)], [math.sin(math.pi / 3), math.cos(math.pi / 3)]])
    np.testing.assert_allclose(P[-1], (RECT - c) @ R.T + c + [1.0, -0.5], atol=1e-14)
    d0 = np.linalg.norm(RECT[:, None] - RECT[None], axis=-1)
    for Pk in P:                                                   # distances preserved at every t
        np.testing.assert_allclose(np.linalg.norm(Pk[:, None] - Pk[None], axis=-1), d0, atol=1e-13)


def test_rotation_plus_translation_crosses_in_the_plane_not_in_space_time():
    times = np.linspace(0.0, 1.0, 401)
    P = view2d.rigid_motion(RECT, times, angle=math.pi, translation=(1.2, 0.0))
    crossings = view2d.trajectory_crossings(P, times)
    assert len(crossings) >= 1
    for c in crossings:
        assert c["i"] < c["j"] and abs(c["t_i"] - c["t_j"]) > 0.05
        # the reported point lies on both trajectories at the reported times (exact motion)
        for key, n in (("t_i", c["i"]), ("t_j", c["j"])):
            exact = view2d.rigid_motion(RECT[n:n + 1], [c[key]], angle=math.pi, translation=(1.2, 0.0),
                                         centre=RECT.mean(0))[0, 0]
            assert np.linalg.norm(exact - c["point"]) < 1e-4
    # lifted to (x, y, t) the curves keep the points' mutual distance: never closer than the closest pair
    sep = view2d.spacetime_separation(P)
    dmin = min(np.linalg.norm(RECT[i] - RECT[j]) for i in range(4) for j in range(i + 1, 4))
    assert 0.99 * dmin < sep <= dmin + 1e-12


def test_pure_translation_has_no_crossings():
    times = np.linspace(0.0, 1.0, 101)
    P = view2d.rigid_motion(RECT, times, angle=0.0, translation=(1.0, 0.3))
    assert view2d.trajectory_crossings(P, times) == []


def test_crossing_of_two_straight_paths_matches_the_closed_form():
    # a goes (0, 0) -> (2, 2), b goes (2, 0) -> (0, 2), both linearly: they meet at (1, 1) at the same
    # time t = 0.5, which is no crossing of trajectories but a collision (separation 0 in space-time)
    times = np.linspace(0.0, 1.0, 5)
    a = np.stack([2 * times, 2 * times], -1)
    b = np.stack([2 - 2 * times, 2 * times], -1)
    P = np.stack([a, b], 1)
    assert view2d.trajectory_crossings(P, times) == []
    assert view2d.spacetime_separation(P) == pytest.approx(0.0, abs=1e-12)
    # b waits until t = 0.25, then moves: it passes (1, 1) at t = 0.625, after a (t = 0.5, a sample time,
    # so the crossing lies on two of a's segments and must be reported once)
    s = np.clip((times - 0.25) / 0.75, 0.0, 1.0)
    b_late = np.stack([2 - 2 * s, 2 * s], -1)
    P = np.stack([a, b_late], 1)
    cr = view2d.trajectory_crossings(P, times)
    assert len(cr) == 1
    np.testing.assert_allclose(cr[0]["point"], [1.0, 1.0], atol=1e-12)
    assert cr[0]["t_i"] == pytest.approx(0.5) and cr[0]["t_j"] == pytest.approx(0.625)
    # closest approach on [0.5, 0.75]: d(s) = (-1/3, 1/3) + s (7/6, -1/6), minimum at s = 8/25, |d|^2 = 0.08
    assert view2d.spacetime_separation(P) == pytest.approx(math.sqrt(0.08), abs=1e-12)


def test_plot_lifting_has_a_2d_and_a_3d_axis_and_marks_the_crossing():
    fig = view2d.plot_lifting(RECT, n_times=101)
    assert len(fig.axes) == 2 and fig.axes[1].name == "3d"
    assert len(fig.crossings) >= 1 and fig.trajectories.shape == (101, 4, 2)
    with pytest.raises(ValueError, match="do not cross"):
        view2d.plot_lifting(RECT, angle=0.0, highlight=(0, 1))


# ------------------------------------------------------------------------------------------ grids
def test_grid_deformation_draws_the_mapped_lines():
    shift = torch.tensor([0.3, -0.1], dtype=torch.float64)
    fig = view2d.plot_grid_deformation(lambda x, t: x + t * shift, [0.0, 1.0], n_lines=3, n_samples=5)
    assert len(fig.axes) == 2
    ax = fig.axes[1]
    lines = ax.get_lines()
    assert len(lines) == 2 * 6                    # 6 reference lines (grey) + 6 deformed lines
    ref, moved = lines[:6], lines[6:]
    for r, m in zip(ref, moved):
        np.testing.assert_allclose(m.get_xdata(), np.asarray(r.get_xdata()) + 0.3, atol=1e-12)
        np.testing.assert_allclose(m.get_ydata(), np.asarray(r.get_ydata()) - 0.1, atol=1e-12)


def test_grid_deformation_of_phi_is_the_identity_at_zero_but_psi_is_not():
    flow = _flow()
    for kind, moved in (("phi", False), ("psi", True)):
        fig = view2d.plot_grid_deformation(flow, [0.0], kind=kind, n_lines=5, n_samples=9)
        lines = fig.axes[0].get_lines()
        ref, out = lines[:10], lines[10:]
        diff = max(np.abs(np.asarray(o.get_xydata()) - np.asarray(r.get_xydata())).max() for r, o in zip(ref, out))
        assert (diff > 1e-3) if moved else (diff < 1e-12), (kind, diff)
    with pytest.raises(ValueError, match="kind"):
        view2d.plot_grid_deformation(flow, [0.0], kind="chi")


def test_motion_profile_is_the_share_of_the_final_displacement():
    times = np.linspace(0.0, 1.0, 11)
    rng = np.random.default_rng(0)
    x0, x1 = rng.normal(size=(7, 2)), rng.normal(size=(7, 2))
    linear = x0 + times[:, None, None] * (x1 - x0)                  # constant speed: m(t) = t
    late = x0 + times[:, None, None] ** 3 * (x1 - x0)               # moves late: m(t) = t^3
    np.testing.assert_allclose(view2d.motion_profile(linear), times, atol=1e-12)
    np.testing.assert_allclose(view2d.motion_profile(late), times ** 3, atol=1e-12)
    with pytest.raises(ValueError, match="do not move"):
        view2d.motion_profile(np.repeat(x0[None], 3, axis=0))


def test_advected_curves_and_motion_profiles_figures():
    times = [0.0, 0.5, 1.0]
    circle = np.stack([np.cos(np.linspace(0, 2 * np.pi, 20)), np.sin(np.linspace(0, 2 * np.pi, 20))], -1)
    moving = np.stack([circle * (1 + t) for t in times])                             # (3, 20, 2)
    fig = view2d.plot_advected_curves({"a": moving, "b": [moving, moving * 0.5]}, times,
                                     reference=([circle], [2 * circle]))
    assert len(fig.axes) == 2 * 3
    # panel (row a, t = 1) draws the curve at t = 1
    drawn = [ln.get_xydata() for ln in fig.axes[2].get_lines()]
    assert any(d.shape == moving[2].shape and np.allclose(d, moving[2]) for d in drawn)
    with pytest.raises(ValueError, match="3 times"):
        view2d.plot_advected_curves({"a": moving[:2]}, times)
    ax = view2d.plot_motion_profiles({"lin": np.array([0.0, 0.5, 1.0]), "late": np.array([0.0, 0.2, 1.0])}, times)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "lin: 0.50 at t = 0.5" in labels and "late: 0.20 at t = 0.5" in labels
    with pytest.raises(ValueError, match="shape"):
        view2d.plot_motion_profiles({"x": np.zeros(4)}, times)


# ------------------------------------------------------------------------------------------ fields over time
def test_scrubber_frames_are_the_field_on_the_grid():
    field = _field("forw")
    times = [0.0, 0.5, 1.0]
    w = view2d.scrub(field, times, res=17, bound=1.2, mode="forw", progress=False)
    assert w.frames.shape == (3, 17, 17) and len(w.images) == 3
    for k, t in enumerate(times):
        expected = evaluate_grid(field.at(t), 17, 1.2, dim=2)
        np.testing.assert_array_equal(w.frames[k], expected)
    # grid convention: frames[k, i, j] is f at (x_i, y_j)
    x = torch.tensor([[-1.2 + 2.4 * 3 / 16, -1.2 + 2.4 * 11 / 16]], dtype=torch.float64)
    with torch.no_grad():
        assert w.frames[1, 3, 11] == pytest.approx(float(field(x, 0.5)), abs=1e-12)
    # forw at t = 0 is g0 exactly
    np.testing.assert_array_equal(w.frames[0], evaluate_grid(field.g0, 17, 1.2, dim=2, dtype=torch.float64))
    assert w.slider.max == 2
    # Play drives the integer frame-index slider in the browser (jslink); the slider asks the kernel for the frame
    assert isinstance(w.slider, widgets.IntSlider) and isinstance(w.play, widgets.Play) and w.play.max == 2
    assert w.link.source == (w.play, "value") and w.link.target == (w.slider, "value")
    assert repr(w).startswith("Scrubber(3 frames, t = 0 .. 1, mode 'forw', 17x17 grid")
    first = w.image.value
    w.show(2)
    assert w.image.value == w.images[2] != first and w.slider.value == 2
    with pytest.raises(IndexError):
        w.show(3)


def test_scrubber_rebuilds_the_mode_and_advects_trajectories():
    field = _field("forw")
    times = [0.0, 0.25, 1.0]
    pts = np.array([[0.6, 0.0], [0.0, -0.6], [0.3, 0.3]])
    w = view2d.scrub(field, times, res=9, mode="backw", trajectories=pts, landmarks=(pts[:2], pts[1:]),
                    progress=False)
    np.testing.assert_array_equal(w.frames[-1], evaluate_grid(field.g1, 9, 1.2, dim=2, dtype=torch.float64))
    np.testing.assert_allclose(w.trajectories, trajectories(pts, field.flow, times), atol=0)
    np.testing.assert_array_equal(w.trajectories[0], pts)
    given = np.zeros((3, 2, 2))
    assert view2d.scrub(field, times, res=9, trajectories=given, progress=False).trajectories is not None
    with pytest.raises(ValueError, match="one frame per time"):
        view2d.scrub(field, times, res=9, trajectories=np.zeros((2, 2, 2)), progress=False)
    with pytest.raises(ValueError, match="mode"):
        view2d.scrub(field, times, res=9, mode="blend", progress=False)
    own = view2d.scrub(field, times, res=9, mode=None, progress=False)          # None: the field's own mode
    np.testing.assert_array_equal(own.frames[-1], evaluate_grid(field.at(1.0), 9, 1.2, dim=2))     # forw at t = 1
    assert np.abs(own.frames[-1] - w.frames[-1]).max() > 1e-3                                     # is not backw


def test_scrubber_renders_at_its_display_size_with_a_static_poster():
    """Frames are rendered at the pixel size they are shown at (no stretching), the slider sits above the
    picture at its width, and the output carries a PNG of the current frame plus one plain line."""
    import base64
    import io

    from PIL import Image

    from efis_nb.viz.poster import STATIC_LINE

    w = view2d.scrub(_field(), [0.0, 0.5, 1.0], res=17, size=300, progress=False)
    for png in w.images:
        assert Image.open(io.BytesIO(png)).size == (300, 300)
    assert (w.image.width, w.image.height) == ("300", "300") and w.image.layout.max_width == "100%"
    controls, picture = w.children
    assert picture is w.image and w.slider in controls.children and controls.layout.width == "300px"
    bundle = w._repr_mimebundle_()
    assert bundle["text/plain"] == STATIC_LINE
    # the poster is a contact sheet of the first, middle and last frames (the current one framed), at half
    # size, with the line written under them: wider than one frame, and it follows the slider
    sheet = Image.open(io.BytesIO(base64.b64decode(bundle["image/png"])))
    assert sheet.size[0] > 3 * 150 and sheet.size[1] > 150
    w.show(2)
    assert w._repr_mimebundle_()["image/png"] != bundle["image/png"]
    with pytest.raises(ValueError, match="pixels"):
        view2d.scrub(_field(), [0.0, 1.0], res=9, size=10, progress=False)


def test_motion_profile_works_in_3d():
    times = np.linspace(0.0, 1.0, 5)
    start = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    shift = np.array([0.0, 0.0, 2.0])
    P = start[None] + (times ** 2)[:, None, None] * shift                  # straight lines, speed grows with t
    np.testing.assert_allclose(view2d.motion_profile(P), times ** 2, atol=1e-15)
    with pytest.raises(ValueError, match=r"\(T, N, 2\) or \(T, N, 3\)"):
        view2d.motion_profile(np.zeros((3, 2, 4)))


def test_filmstrip_has_one_panel_per_time_and_a_colour_bar():
    field = _field()
    times = [0.0, 0.25, 0.5, 0.75, 1.0]
    fig = view2d.filmstrip(field, times, res=15, trajectories=np.array([[0.6, 0.0]]))
    assert len(fig.axes) == len(times) + 1
    assert fig.frames.shape == (5, 15, 15)
    # meanw is g0 at t = 0 and g1 at t = 1, exactly
    np.testing.assert_array_equal(fig.frames[0], evaluate_grid(field.g0, 15, 1.2, dim=2, dtype=torch.float64))
    np.testing.assert_array_equal(fig.frames[-1], evaluate_grid(field.g1, 15, 1.2, dim=2, dtype=torch.float64))


def test_compare_modes_shows_forw_backw_and_their_blend():
    field = _field()
    t = 0.3
    fig = view2d.compare_modes(field, t, res=13)
    assert len(fig.axes) == 4 and set(fig.frames) == {"forw", "backw", "meanw"}
    f0, f1, fm = fig.frames["forw"], fig.frames["backw"], fig.frames["meanw"]
    np.testing.assert_allclose(fm, (1 - t) * f0 + t * f1, atol=1e-12)
    assert np.abs(f0 - f1).max() > 1e-3            # an untrained flow: the two directions disagree
    with pytest.raises(TypeError, match="MorphResult or a MorphField"):
        view2d.compare_modes(_Still(), 0.5, res=9)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        view2d.rigid_motion(np.zeros((3, 3)), [0.0])
    with pytest.raises(ValueError, match=r"\(T, N, 2\)"):
        view2d.trajectory_crossings(np.zeros((4, 2)), [0, 1, 2, 3])
    with pytest.raises(ValueError, match="increasing"):
        view2d.trajectory_crossings(np.zeros((3, 2, 2)), [0.0, 0.5, 0.2])
    with pytest.raises(ValueError, match="at least 2"):
        view2d.spacetime_separation(np.zeros((3, 1, 2)))
    with pytest.raises(TypeError, match="space-time field"):
        view2d.filmstrip(Circle(0.5), [0.0], res=9)
    with pytest.raises(ValueError, match="need a field with a flow"):
        view2d.scrub(_Still(), [0.0, 1.0], res=9, trajectories=np.zeros((3, 2)), progress=False)
