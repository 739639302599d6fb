"""The data behind the 3D views: keyframes, padding of the live mode, payload, figures, snapshots.

What the browser shows is tested in tests/test_browser.py; here, that the arrays handed to k3d are the
meshes of efis_nb.surfaces.meshing / efis_nb.morphing.fields, keyed by the right times, and that the live mode sends
arrays of constant size, vertices before indices, in one message.
"""
import math
import threading
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
import torch
import trimesh

from efis_nb import EFISFlow
from efis_nb.morphing import fields
from efis_nb.surfaces import meshing
from efis_nb.surfaces.implicit import RoundedBox, Sphere
from efis_nb.viz import frames3d, live3d, scrub3d, stills3d

RES = 20


@pytest.fixture(scope="module")
def flow():
    torch.manual_seed(0)
    f = EFISFlow(dim=3, preset="ci").double()
    f.perturb_(0.1, torch.Generator().manual_seed(1))
    return f.requires_grad_(False)


@pytest.fixture(scope="module")
def field(flow):
    return fields.MorphField(flow, Sphere(0.5), RoundedBox((0.45, 0.35, 0.3), 0.1), mode="meanw")


def _k3d_array(a):
    return np.asarray(a)


def test_time_key_parses_back_and_rejects_nan():
    assert frames3d.time_key(0.05) == "0.0500"
    assert float(frames3d.time_key(1 / 3)) == pytest.approx(1 / 3, abs=5e-5)
    with pytest.raises(ValueError, match="finite"):
        frames3d.time_key(float("nan"))


def test_times_are_validated():
    with pytest.raises(ValueError, match="increasing"):
        frames3d.mesh_keyframes([], [0.5, 0.2])
    with pytest.raises(ValueError, match="equal keyframe keys"):
        frames3d.mesh_keyframes([], [0.0, 1e-6])
    with pytest.raises(ValueError, match="one mesh per time"):
        frames3d.mesh_keyframes([trimesh.creation.icosphere()], [0.0, 1.0])


def test_scrubber_keyframes_are_the_meshing_output(field):
    times = [0.0, 0.5, 1.0]
    expected = fields.mesh_sequence(field, times, res=RES, progress=False)
    sc = scrub3d.scrub(field, times, res=RES, show_shapes=False, progress=False)
    assert sc.plot.time_interpolation is False
    assert list(sc.keyframes["morph"].vertices) == ["0.0000", "0.5000", "1.0000"]
    mesh = sc.plot.objects[0]
    # k3d's keys are the frame indices: plot.time is the frame index k, frame k the mesh at times[k]
    assert sorted(mesh.vertices) == sorted(mesh.indices) == ["0", "1", "2"]
    for k, (t, m) in enumerate(zip(times, expected)):
        V, I = _k3d_array(mesh.vertices[str(k)]), _k3d_array(mesh.indices[str(k)])
        assert V is sc.keyframes["morph"].vertices[frames3d.time_key(t)]
        assert V.dtype == np.float32 and I.dtype == np.uint32
        np.testing.assert_allclose(V, m.vertices, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(I, m.faces)
    # the frames differ: a real morph, not one mesh repeated
    assert len(expected[0].vertices) != len(expected[2].vertices)
    # the blend is exactly g0 at t = 0 and g1 at t = 1 (Sec. 5.2)
    m0 = meshing.extract_mesh(field.g0, res=RES, dtype=torch.float64)
    m1 = meshing.extract_mesh(field.g1, res=RES, dtype=torch.float64)
    np.testing.assert_array_equal(sc.meshes[0].faces, m0.faces)
    np.testing.assert_allclose(sc.meshes[0].vertices, m0.vertices, atol=1e-12)
    np.testing.assert_allclose(sc.meshes[2].vertices, m1.vertices, atol=1e-12)
    # the slider is linked to plot.time in the browser, over the frames' time range
    assert sc.time_link.source == (sc.slider, "index") and sc.time_link.target == (sc.plot, "time")
    assert sc.slider.options == (("0.000", 0.0), ("0.500", 0.5), ("1.000", 1.0)) and sc.plot.time == 0.0


def _descendants(w):
    yield w
    for c in getattr(w, "children", ()):
        yield from _descendants(c)


def test_scrubber_plays_in_the_browser(field):
    """Play -> slider -> plot.time are linked in the browser (jslink, jsdlink): the widget tree holds an
    ipywidgets.Play and an integer frame-index slider (a SelectionSlider over the times: its readout is t)."""
    import ipywidgets
    import traitlets

    times = [0.0, 0.25, 0.5, 1.0]
    sc = scrub3d.scrub(field, times, res=RES, show_shapes=False, progress=False, time_speed=0.5)
    tree = list(_descendants(sc))
    plays = [w for w in tree if isinstance(w, ipywidgets.Play)]
    sliders = [w for w in tree if isinstance(w, ipywidgets.SelectionSlider)]
    assert plays == [sc.play] and sliders == [sc.slider]
    assert not any(isinstance(w, (ipywidgets.FloatSlider, ipywidgets.ToggleButton)) for w in tree)
    assert isinstance(sc.slider.traits()["index"], traitlets.Int) and isinstance(sc.play.traits()["value"],
                                                                                 traitlets.Int)
    assert sc.link._model_name == "LinkModel"                           # two-way, in the browser (jslink)
    assert sc.link.source == (sc.play, "value") and sc.link.target == (sc.slider, "index")
    assert sc.time_link._model_name == "DirectionalLinkModel"           # one-way (jsdlink)
    assert (sc.play.min, sc.play.max, sc.play.step) == (0, 3, 1)
    # the readout shows t; value is times[index]; frame k is what plot.time = k shows
    assert [label for label, _ in sc.slider.options] == ["0.000", "0.250", "0.500", "1.000"]
    assert sc.slider.index == 0 and sc.slider.value == 0.0 and sc.frame_index() == 0
    assert sc.show(0.6) == 2 and sc.slider.value == 0.5 and sc.frame_index() == 2
    # 0.5 model time per second over frames 1/3 apart on average: 667 ms a frame; k3d's own animation
    # (its menu, a snapshot) runs at the same speed in frames per second
    assert sc.play.interval == 667 and sc.plot.time_speed == pytest.approx(1.5)
    # labels get a fourth digit only where three would repeat one
    assert scrub3d._time_labels([0.0, 0.0004, 1.0]) == ["0.0000", "0.0004", "1.0000"]


def test_scrub_modes_follow_f0_and_f1(field):
    times = [0.0, 1.0]
    forw = scrub3d.scrub(field, times, res=RES, mode="forw", show_shapes=False, progress=False)
    backw = scrub3d.scrub(field, times, res=RES, mode="backw", show_shapes=False, progress=False)
    # f0(., 0) = g0 exactly, f1(., 1) = g1 exactly; f0(., 1) = g0 o phi((x, 1), -1) is not g1 for this flow
    m0 = meshing.extract_mesh(field.g0, res=RES, dtype=torch.float64)
    np.testing.assert_allclose(forw.meshes[0].vertices, m0.vertices, atol=1e-12)
    m1 = meshing.extract_mesh(field.g1, res=RES, dtype=torch.float64)
    np.testing.assert_allclose(backw.meshes[1].vertices, m1.vertices, atol=1e-12)
    assert len(forw.meshes[1].vertices) != len(m1.vertices)


def test_payload_is_the_sum_of_the_arrays_sent(field, flow):
    times = np.linspace(0, 1, 3)
    pts = np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]])
    sc = scrub3d.scrub(field, times, res=RES, show_shapes=True, trajectories=pts, progress=False)
    arrays = sum(v.nbytes + i.nbytes for v, i in zip(sc.keyframes["morph"].vertices.values(),
                                                     sc.keyframes["morph"].indices.values()))
    assert arrays == sum(len(m.vertices) * 12 + len(m.faces) * 12 for m in sc.meshes)
    # faint source and target, the lines (N*T vertices, N*(T-1) segments) and moving points come on top
    m0, m1 = (meshing.extract_mesh(g, res=RES) for g in (field.g0, field.g1))
    ends = sum(len(m.vertices) * 12 + len(m.faces) * 12 for m in (m0, m1))
    lines = 2 * 3 * 12 + 2 * 2 * 8
    points = 3 * 2 * 12
    assert sc.payload_bytes == arrays + ends + lines + points
    assert f"{sc.payload_bytes / 1e6:.2f} MB" in sc.info.value


@pytest.mark.parametrize("res", [32, 48])
def test_payload_estimate_matches_a_sphere(res):
    r = 0.6
    m = meshing.extract_mesh(Sphere(r), res=res)
    actual = frames3d.mesh_keyframes([m], [0.0]).nbytes
    est = frames3d.estimate_payload(1, res, area=4 * math.pi * r ** 2)
    assert 0.8 < est / actual < 1.25, (est, actual)
    assert frames3d.estimate_payload(21, res, area=4 * math.pi * r ** 2) == pytest.approx(21 * est, abs=21)


def test_trajectories_and_landmarks_follow_the_flow(field, flow):
    times = np.linspace(0, 1, 4)
    pts = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.5], [0.1, 0.2, -0.4]])
    targets = pts + 0.1
    sc = scrub3d.scrub(field, times, res=RES, show_field=False, show_shapes=False, trajectories=pts,
                     landmarks=(pts, targets), progress=False)
    moving = sc.keyframes["trajectory points"].vertices
    np.testing.assert_array_equal(moving["0.0000"], pts.astype(np.float32))
    with torch.no_grad():
        end = flow(torch.as_tensor(pts), 0.0, 1.0).numpy()
    np.testing.assert_allclose(moving["1.0000"], end, atol=1e-6)
    np.testing.assert_allclose(sc.keyframes["landmarks"].vertices["1.0000"], end, atol=1e-6)
    on_screen = next(o for o in sc.plot.objects if o.name == "moving points")
    assert sorted(on_screen.positions) == ["0", "1", "2", "3"]         # keyed by frame index, as plot.time
    np.testing.assert_array_equal(on_screen.positions["3"], moving["1.0000"])
    lines = next(o for o in sc.plot.objects if o.name == "trajectories")
    assert _k3d_array(lines.vertices).shape == (3 * 4, 3)
    seg = _k3d_array(lines.indices).reshape(-1, 2)
    assert seg.shape == (3 * 3, 2) and (seg[:, 1] - seg[:, 0] == 1).all()
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        scrub3d.scrub(field, times, res=RES, show_field=False, landmarks=np.zeros((3, 2)), progress=False)


def test_advected_mesh_keeps_connectivity(field, flow):
    src = meshing.extract_mesh(field.g0, res=RES)
    times = [0.0, 0.5, 1.0]
    kf = frames3d.advected_keyframes(src, flow, times)
    assert isinstance(kf.indices, np.ndarray)
    np.testing.assert_array_equal(kf.indices, src.faces)
    np.testing.assert_array_equal(kf.vertices["0.0000"], src.vertices.astype(np.float32))
    moved = fields.advect(src, flow, 1.0)
    np.testing.assert_allclose(kf.vertices["1.0000"], moved.vertices, atol=1e-6)
    assert np.abs(moved.vertices - src.vertices).max() > 1e-2      # the flow really moves it
    sc = scrub3d.scrub(field, times, res=RES, show_field=False, show_shapes=False, advected_mesh=src, progress=False)
    obj = next(o for o in sc.plot.objects if o.name == "advected mesh")
    assert sorted(obj.vertices) == ["0", "1", "2"]                  # frame indices, as plot.time
    np.testing.assert_array_equal(_k3d_array(obj.indices), src.faces)
    assert sc.meshes is None


def test_pad_mesh_keeps_capacity_and_valid_part():
    m = trimesh.creation.icosphere(subdivisions=1)
    V, I = frames3d.pad_mesh(m.vertices, m.faces, 100, 120)
    assert V.shape == (100, 3) and I.shape == (120, 3) and V.dtype == np.float32 and I.dtype == np.uint32
    np.testing.assert_array_equal(V[:len(m.vertices)], m.vertices.astype(np.float32))
    np.testing.assert_array_equal(I[:len(m.faces)], m.faces)
    assert (V[len(m.vertices):] == V[0]).all()            # bounding box unchanged
    assert (I[len(m.faces):] == 0).all()                  # degenerate triangles
    with pytest.raises(ValueError, match="exceeds the capacity"):
        frames3d.pad_mesh(m.vertices, m.faces, 10, 120)
    with pytest.raises(ValueError, match="face indices"):
        frames3d.pad_mesh(m.vertices[:5], m.faces, 100, 120)


def test_live_view_sends_constant_sizes_vertices_first(field):
    lv = live3d.live(field, t=0.2, res=RES, show_shapes=False)
    sent = []
    lv.mesh._send = lambda msg, buffers=None: sent.append(msg)
    caps = (lv.vertex_capacity, lv.face_capacity)
    for t in (0.7, 0.4):
        rec = lv.update(t)
        expected = meshing.extract_mesh(field.at(t), res=RES)
        V, I = _k3d_array(lv.mesh.vertices), _k3d_array(lv.mesh.indices)
        assert V.shape == (caps[0], 3) and I.shape == (caps[1], 3)
        np.testing.assert_allclose(V[:len(expected.vertices)], expected.vertices, atol=1e-6)
        np.testing.assert_array_equal(I[:len(expected.faces)], expected.faces)
        assert (I[len(expected.faces):] == 0).all()
        assert rec["faces"] == len(expected.faces) and rec["marching_cubes_ms"] >= 0
    assert (lv.vertex_capacity, lv.face_capacity) == caps
    assert len(sent) == 2 and all(list(m["state"]) == ["vertices", "indices"] for m in sent)
    assert "marching cubes" in lv.info.value
    # update() from code moves the slider to its t, without a second re-meshing
    assert lv.slider.value == 0.4 and lv.requests == 0 and len(sent) == 2
    # moving the slider is a request, meshed by a worker thread; switching the mode re-meshes f1
    lv.slider.value = 0.6
    lv.wait(60)
    assert len(sent) == 3 and lv.timings[-1]["t"] == 0.6 and (lv.requests, lv.computed) == (1, 1)
    lv.modes.value = "backw"
    lv.wait(60)
    assert len(sent) == 4
    backw = fields.MorphField(field.flow, field.g0, field.g1, "backw")
    np.testing.assert_array_equal(lv.last_mesh.faces, meshing.extract_mesh(backw.at(0.6), res=RES).faces)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        lv.update(1.5)


def test_live_view_says_computing_and_drops_stale_requests(field):
    """Slider moves while a mesh is being made replace each other: after a burst only the first and
    the last are meshed, the view says "computing" until then, and ends at the last request's t."""
    lv = live3d.live(field, t=0.2, res=RES, show_shapes=False)
    assert lv.res == RES and "efis-computing" not in lv._dom_classes
    started, release = threading.Event(), threading.Event()
    make = lv._make

    def slow_make(t):                                   # the first mesh waits until the burst is queued
        started.set()
        release.wait(30)
        return make(t)

    lv._make = slow_make
    burst = np.linspace(0.3, 0.9, 20)
    lv.slider.value = float(burst[0])
    assert started.wait(30)                             # the worker is meshing the first request
    for t in burst[1:]:
        lv.slider.value = float(t)
    assert "computing" in lv.info.value and "efis-computing" in lv._dom_classes
    release.set()
    lv.wait(60)
    assert lv.requests == 20 and lv.computed == 2                       # the first one and the last one
    assert [r["t"] for r in lv.timings[1:]] == [burst[0], burst[-1]]
    assert "computing" not in lv.info.value and "efis-computing" not in lv._dom_classes
    assert "18 stale ones dropped" in lv.info.value
    np.testing.assert_array_equal(lv.last_mesh.faces, meshing.extract_mesh(field.at(burst[-1]), res=RES).faces)


def test_live_view_default_resolution_follows_the_device(field):
    assert live3d.default_live_res("cpu") == live3d.LIVE_RES["cpu"] == 64
    assert live3d.default_live_res("cuda") == live3d.LIVE_RES["cuda"]


def test_widgets_carry_a_png_poster_and_one_plain_line(field, flow):
    """Without a kernel (GitHub, nbconvert) a widget's output shows its image/png and text/plain."""
    import base64
    import io

    from PIL import Image

    from efis_nb.viz.poster import STATIC_LINE

    sc = scrub3d.scrub(field, [0.0, 0.5, 1.0], res=RES, show_shapes=False, progress=False)
    adv = scrub3d.scrub(field, [0.0, 1.0], res=RES, show_field=False, show_shapes=False, progress=False,
                      advected_mesh=trimesh.creation.icosphere(subdivisions=2, radius=0.5),
                      trajectories=np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]))
    lv = live3d.live(field, t=0.3, res=RES, show_shapes=False)
    for w in (sc, adv, lv):
        bundle = w._repr_mimebundle_()
        assert bundle["text/plain"] == STATIC_LINE and "\n" not in STATIC_LINE
        assert "application/vnd.jupyter.widget-view+json" in bundle          # the live widget still comes first
        img = np.asarray(Image.open(io.BytesIO(base64.b64decode(bundle["image/png"]))).convert("RGB"))
        assert img.shape[0] >= 200 and img.shape[1] >= 200
        drawn = (np.abs(img.astype(int) - 255).sum(-1) > 60).mean()          # not a blank picture
        assert 0.02 < drawn < 0.9, drawn
    # the poster follows the slider: another frame, another picture
    first = sc._repr_mimebundle_()["image/png"]
    sc.slider.value = 1.0
    assert sc.frame_index() == 2 and sc._repr_mimebundle_()["image/png"] != first


def test_compare_modes_colours_f0_and_f1_by_their_distance(field):
    fig = stills3d.compare_modes(field, 0.5, res=RES)
    f0, f1 = fig.meshes["forw"], fig.meshes["backw"]
    # the distances are those of the vertices to the other mesh's surface (exact, point to triangle)
    d = fig.distances["forw"]
    assert d.shape == (len(f0.vertices),) and (d >= 0).all() and d.max() > 1e-3
    far = int(np.argmax(d))
    tri = trimesh.proximity.closest_point(f1, f0.vertices[far:far + 1])[1][0]
    assert tri == pytest.approx(d[far], rel=1e-9)
    # no vertex of f1 is closer to f0 than a sampled point of f0 allows (a lower bound can fail)
    samples = f0.sample(20000, return_index=False)
    nearest = np.min(np.linalg.norm(f1.vertices[:200, None] - samples[None], axis=-1), axis=1)
    assert (fig.distances["backw"][:200] <= nearest + 1e-9).all()
    assert len(fig.axes) == 4                                             # three meshes and a colour bar
    with pytest.raises(TypeError, match="MorphField"):
        stills3d.compare_modes(lambda x, t: x[:, 0], 0.5)


def test_filmstrip_and_show_meshes_return_figures(field):
    from matplotlib.figure import Figure
    fig = stills3d.filmstrip(field, [0.0, 0.5, 1.0], res=16)
    assert isinstance(fig, Figure) and len(fig.axes) == 3
    assert [ax.get_title() for ax in fig.axes] == ["t = 0.00", "t = 0.50", "t = 1.00"]
    assert len(fig.axes[0].collections) == 1 and fig._suptitle is None
    titled = stills3d.filmstrip(None, [0.0, 1.0], meshes=[trimesh.creation.icosphere()] * 2, title="a -> b")
    assert titled._suptitle.get_text() == "a -> b"
    # the row's title sits above the panels' titles, never over them
    renderer = titled.canvas.get_renderer()
    assert titled._suptitle.get_window_extent(renderer).y0 >= max(
        ax.title.get_window_extent(renderer).y1 for ax in titled.axes)
    with pytest.raises(ValueError, match="one mesh per time"):
        stills3d.filmstrip(field, [0.0, 1.0], meshes=[trimesh.creation.icosphere()])
    with pytest.raises(ValueError, match="one title"):
        stills3d.show_meshes([trimesh.creation.icosphere()], ["a", "b"])
    with pytest.raises(ValueError, match="dim 3"):
        stills3d.filmstrip(lambda x, t: x[:, 0], [0.0, 1.0])
    matplotlib.pyplot.close("all")


def test_save_snapshot_writes_standalone_html(field, tmp_path):
    sc = scrub3d.scrub(field, [0.0, 1.0], res=12, show_shapes=False, progress=False)
    path = scrub3d.save_snapshot(sc, tmp_path / "morph.html")
    text = Path(path).read_text(encoding="utf-8")
    assert text.lstrip().lower().startswith("<!doctype html") and len(text) > 10_000
    with pytest.raises(ValueError, match=".html"):
        scrub3d.save_snapshot(sc, tmp_path / "morph.png")
    with pytest.raises(TypeError, match="k3d.Plot"):
        scrub3d.save_snapshot(object(), tmp_path / "x.html")


@pytest.mark.parametrize("t", [0.0, 0.3, 0.8])
def test_band_grid_gives_the_dense_mesh(field, t):
    res = 33
    at = field.at(t)
    grid, fraction = frames3d.band_grid(at, res, step=8)
    dense = meshing.evaluate_grid(at, res)
    # signs agree everywhere, and every exactly-evaluated node equals the dense value
    assert (np.sign(grid) == np.sign(dense)).all()
    a, b = meshing.extract_mesh(grid), meshing.extract_mesh(dense)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-9)
    assert fraction < 0.6                       # it did skip most of the grid
    with pytest.raises(ValueError, match="power of two"):
        frames3d.band_grid(at, res, step=3)


def test_band_grid_is_exact_near_an_analytic_sphere():
    r, res = 0.55, 40
    grid, fraction = frames3d.band_grid(Sphere(r), res, bound=1.2, step=8)
    x = meshing.grid_coordinates(res, 1.2)
    X = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1)
    sdf = np.linalg.norm(X, axis=-1) - r
    near = np.abs(sdf) < 2 * 2.4 / (res - 1)           # nodes within two cells of the surface
    np.testing.assert_allclose(grid[near], sdf[near], atol=1e-6)
    assert (np.sign(grid) == np.sign(sdf)).all()
    assert fraction < 0.35


def test_num_threads_is_restored(field):
    before = torch.get_num_threads()
    meshes = frames3d.mesh_frames(field, [0.5], res=12, progress=False, num_threads=1)
    assert torch.get_num_threads() == before and len(meshes[0].faces) > 0
    with pytest.raises(ValueError, match="num_threads"):
        frames3d.mesh_frames(field, [0.5], res=12, progress=False, num_threads=0)
    assert torch.get_num_threads() == before


def test_show_values_colours_the_mesh_by_vertex_and_has_a_poster():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    values = np.linalg.norm(mesh.vertices - [0.0, 0.0, 1.0], axis=1)
    view = scrub3d.show_values(mesh, values, label="distance")
    k3d_mesh = view.plot.objects[0]
    np.testing.assert_allclose(np.asarray(k3d_mesh.attribute), values, rtol=1e-6)   # one value per vertex
    assert list(k3d_mesh.color_range) == pytest.approx([0.0, values.max()])
    assert np.asarray(k3d_mesh.indices).shape == mesh.faces.shape
    bundle = view._repr_mimebundle_()
    assert "image/png" in bundle and bundle["text/plain"].startswith("live widget")
    with pytest.raises(ValueError, match=r"one per vertex, shape \(162,\)"):
        scrub3d.show_values(mesh, values[:-1])
    with pytest.raises(ValueError, match="NaN"):
        scrub3d.show_values(mesh, np.full(len(mesh.vertices), np.nan))
