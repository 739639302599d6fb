"""Landmark selection, correspondence errors, keyframe splits and the Table 3 / Table 4 runners."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from efis_nb import EFISFlow
from efis_nb.baselines import table4
from efis_nb.morphing import correspondence, metrics
from efis_nb.surfaces import distances, figure, sampling

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RES = 40            # a coarse figure keeps the runners' tests quick


@pytest.fixture(scope="module")
def poses():
    return {p: figure.figure_pose(p, res=RES) for p in ("rest", "walk", "arms_up", "turned")}


# ------------------------------------------------------------------------------------ selection
def test_farthest_point_order_on_a_line():
    x = np.arange(11, dtype=float)[:, None] * np.array([[1.0, 0.0, 0.0]])
    assert sampling.farthest_point_order(x, 4, start=0).tolist() == [0, 10, 5, 2]
    with pytest.raises(ValueError, match="k must"):
        sampling.farthest_point_order(x, 12)


def test_select_landmarks_methods():
    mesh = trimesh.creation.icosphere(3)                                # 642 vertices
    v = np.asarray(mesh.vertices)
    first, held_f = sampling.select_landmarks(mesh, 0.05, method="first", device="cpu")
    assert first.tolist() == list(range(32)) and len(held_f) == 610
    fps, held = sampling.select_landmarks(mesh, 0.05, seed=1, method="fps", device="cpu")
    rnd, _ = sampling.select_landmarks(mesh, 0.05, seed=1, method="random", device="cpu")
    assert torch.equal(torch.sort(torch.cat([fps, held])).values, torch.arange(642))

    def covering(idx):          # the largest distance of a vertex to its nearest landmark
        d = ((v[:, None] - v[idx.numpy()][None]) ** 2).sum(-1)
        return np.sqrt(d.min(1)).max()
    assert covering(fps) < 0.75 * covering(rnd)                         # FPS spreads them out
    small, _ = sampling.select_landmarks(mesh, 0.01, seed=1, method="fps", device="cpu")
    assert set(small.tolist()) <= set(fps.tolist())                      # nested shares (Fig. 10)
    with pytest.raises(ValueError, match="needs the mesh"):
        sampling.select_landmarks(100, 0.1, method="fps")
    with pytest.raises(ValueError, match="method"):
        sampling.select_landmarks(mesh, 0.1, method="best")


# ------------------------------------------------------------------------------------ metrics
def test_correspondence_error_and_sequence_distances():
    g = np.random.default_rng(0)
    a, b = g.normal(size=(50, 3)), g.normal(size=(50, 3))
    e = metrics.correspondence_error(a, b)
    sq = ((a - b) ** 2).sum(1)
    assert e["n"] == 50 and np.isclose(e["mean"], sq.mean()) and np.isclose(e["std"], sq.std())
    assert np.isclose(e["max"], sq.max()) and np.isclose(e["rms"], np.sqrt(sq.mean()))
    m = trimesh.creation.icosphere(2)
    moved = m.copy()
    moved.vertices = np.asarray(m.vertices) * 1.1
    s = metrics.sequence_distances([m, moved], [m, m], n_samples=4000)
    assert s["chamfer"][0] < 0.2 * s["chamfer"][1] and s["hausdorff"][1] > 0.09      # sampling floor vs 10%
    assert np.isclose(s["chamfer_x1e3"], 1e3 * s["chamfer"].mean())
    assert s["chamfer"][1] == distances.chamfer_distance(moved, m, n_samples=4000, seed=1)      # frame i: seed + i
    assert s["hausdorff"][1] == distances.hausdorff_distance(moved, m, n_samples=4000, seed=1)
    with pytest.raises(ValueError, match="same length"):
        metrics.sequence_distances([m], [m, m])


# ------------------------------------------------------------------------------------ figure
def test_figure_new_poses_path_and_extremities(poses):
    rest, turned = poses["rest"], poses["turned"]
    # turned: the rest mesh rotated by 180 degrees about the vertical axis through the root joint
    v, w = np.asarray(rest.mesh.vertices), np.asarray(turned.mesh.vertices)
    pivot = figure.Figure(res=RES)._bones["torso"]["joint"]
    expect = (v - pivot) * np.array([-1.0, 1.0, -1.0]) + pivot
    assert np.abs(w - expect).max() < 1e-6
    with warnings.catch_warnings():
        warnings.simplefilter("error")                                  # no folded face
        figure.figure_pose("step_up", res=RES)
    mid = figure.path_pose(["rest", "arms_up", "walk"], 0.25)
    assert mid["shoulder_l"] == pytest.approx(0.5 * figure.POSES["arms_up"]["shoulder_l"])
    assert figure.path_pose(["rest", "arms_up", "walk"], 1.0) == figure.Figure._angles("walk")
    with pytest.raises(ValueError, match="knots"):
        figure.path_pose(["rest", "walk"], 0.5, knots=[0.0, 0.5])
    ext = figure.figure_extremities(RES)
    assert v[ext["head"], 1] == pytest.approx(v[:, 1].max(), abs=0.03)
    assert v[ext["foot_l"], 1] == pytest.approx(v[:, 1].min(), abs=0.03)
    assert v[ext["hand_l"], 0] > 0.3 and v[ext["hand_r"], 0] < -0.3


# ------------------------------------------------------------------------------------ splits
def test_held_out_error_of_the_identity_flow(poses):
    rest, walk = poses["rest"], poses["walk"]
    tr, held = correspondence.split_vertices(rest, 0.02)
    assert len(tr) == round(0.02 * len(rest.mesh.vertices)) and not np.intersect1d(tr, held).size
    flow = EFISFlow(dim=3, preset="ci").double()                      # starts at the identity exactly
    e = correspondence.held_out_error(flow, rest, walk, held, both_ways=True)
    a, b = correspondence.vertex_pairs(rest, walk, held)
    assert np.isclose(e["mean"], ((a - b) ** 2).sum(1).mean(), rtol=1e-12)
    assert np.isclose(e["backward"]["mean"], e["mean"], rtol=1e-12)
    with pytest.raises(ValueError, match="vertex by vertex"):
        correspondence.vertex_pairs(rest, trimesh.creation.icosphere(1), [0])


def test_keyframe_split_and_supervision(poses):
    key, other = table4.keyframe_split(21, 5)
    assert key.tolist() == [0, 5, 10, 15, 20] and len(other) == 16
    key, other = table4.keyframe_split(23, 5)
    assert key.tolist() == [0, 5, 10, 15, 20, 22]
    frames = [poses["rest"], poses["arms_up"], poses["walk"]]
    kt, kp = table4.sequence_supervision(frames, [0.0, 0.5, 1.0], [3, 7], [0, 2])
    assert kt.tolist() == [0.0, 1.0] and kp.shape == (2, 2, 3)
    assert np.array_equal(kp[1], np.asarray(poses["walk"].mesh.vertices)[[3, 7]])
    with pytest.raises(ValueError, match="every"):
        table4.keyframe_split(10, 0)


def test_bend_bulge_sequence_is_smooth_non_rigid_and_exact():
    """The non-rigid Table 4 sequence: D_0 = id, D_t^{-1} o D_t = id, every frame's vertices on its own zero
    set (exact correspondences, vertex i in every frame), and the motion stretches edges (not rigid)."""
    from efis_nb.edit import arap
    from efis_nb.surfaces import shapes

    times = [0.0, 0.5, 1.0]
    frames = table4.bend_bulge_sequence(times, "bar", res=32)
    bar = shapes.get("bar", res=32)
    assert all(np.array_equal(f.mesh.faces, bar.mesh.faces) for f in frames)
    np.testing.assert_array_equal(frames[0].mesh.vertices, bar.mesh.vertices)
    x = torch.rand(500, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 2 - 1
    for f in frames:
        g = f.implicit
        np.testing.assert_allclose(g.inverse_map(g.forward_map(x)).numpy(), x.numpy(), atol=1e-12)
        with torch.no_grad():
            assert float(g(torch.as_tensor(f.mesh.vertices)).abs().max()) < 1e-6
            np.testing.assert_allclose(g(g.forward_map(x)).numpy(), bar.implicit(x).numpy(), atol=1e-12)
    # the middle swells by 1 + t * bulge across, the ends bend up: lengths change, well beyond a rigid motion
    strain = arap.edge_strain(frames[0].mesh, frames[2].mesh)
    assert np.median(strain) > 0.02 and strain.max() > 0.5, (np.median(strain), strain.max())
    side = frames[2].implicit.forward_map(torch.tensor([[0.0, 0.1, 0.0], [0.8, 0.0, 0.0]], dtype=torch.float64))
    assert side[0, 1] == pytest.approx(0.18) and side[1, 2] == pytest.approx(0.6 * (0.64 - 0.64 / 3))
    with pytest.raises(ValueError, match="positive scale"):
        table4.BendBulge(bar.implicit, 1.0, bulge=-1.5)


# ------------------------------------------------------------------------------------ runners
def test_table3_runner_same_held_out_set_and_landmarks_fitted(poses):
    tab = correspondence.table3(poses["rest"], [poses["walk"]], columns=["isometry", "isometry + landmarks"],
                   fraction=0.02, preset="ci", steps=40, progress=False)
    row = tab[poses["walk"].name]
    a, b = row["isometry"], row["isometry + landmarks"]
    assert len(a.train_idx) == 0 and len(b.train_idx) > 0
    assert np.array_equal(a.held_idx, b.held_idx) and not np.intersect1d(b.held_idx, b.train_idx).size
    assert b.error["n"] == len(b.held_idx)
    # the trained landmarks themselves end closer to their targets than without them
    on_lm = [correspondence.held_out_error(r.flow, poses["rest"], poses["walk"], b.train_idx)["mean"] for r in (a, b)]
    assert on_lm[1] < on_lm[0]
    text = correspondence.format_table3(tab)
    assert "isometry + landmarks" in text and "faust 1-9" in text


def test_sequence_runner(poses):
    times = np.linspace(0.0, 1.0, 6)
    frames = figure.figure_path(["rest", "arms_up"], times, res=RES)
    out = table4.sequence_experiment(frames, times, every=5, n_tracked=30, preset="ci", steps=10, n_samples=2000,
                                progress=False)
    assert out["key_frames"].tolist() == [0, 5] and out["other_frames"].tolist() == [1, 2, 3, 4]
    assert set(out["methods"]) == {"EFIS (keyframes)", "EFIS (end poses)", "ARAP (keyframes)"}
    for m in out["methods"].values():
        assert np.isfinite(m["chamfer"]).all() and len(m["hausdorff"]) == 4
    assert "ARAP" in table4.format_table4(out)


@pytest.mark.filterwarnings("ignore:level 0.0 is not crossed:UserWarning")
@pytest.mark.filterwarnings("ignore:the surface is cut by the grid box:UserWarning")
def test_sequence_runner_with_the_field_methods():
    """The peers of Table 4 train on the ends with the keyframes and are measured on their zero sets; an
    untrained field's empty frames count as infinitely far and the table says how many."""
    times = np.linspace(0.0, 1.0, 6)
    frames = figure.figure_path(["rest", "arms_up"], times, res=RES)
    out = table4.sequence_experiment(frames, times, every=5, n_tracked=30, preset="ci", steps=5, n_samples=1000,
                                     progress=False, arap=False, peers=("lipmlp", "insd"), mesh_res=32,
                                     peer_overrides={"lipmlp": {"steps": 1, "lr": 1e-12}, "insd": {"steps": 40}})
    assert list(out["methods"]) == ["EFIS (keyframes)", "EFIS (end poses)", "LipMLP (keyframes)", "INSD (keyframes)"]
    insd = out["runs"]["INSD (keyframes)"]
    assert insd.method == "insd" and len(insd.history) == 40
    assert insd.options["keyframe_times"] == [0.0, 1.0] and insd.options["n_correspondences"] == 30
    lip = out["methods"]["LipMLP (keyframes)"]
    assert lip["empty_frames"] == 0 and np.isfinite(lip["chamfer"]).all() and len(lip["chamfer"]) == 4
    assert out["runs"]["LipMLP (keyframes)"].options["correspondences"].startswith("implicit")
    with pytest.raises(ValueError, match="unknown peers"):
        table4.sequence_experiment(frames, times, peers=("arap",), preset="ci", steps=1)
    with pytest.raises(ValueError, match="not among the peers"):
        table4.sequence_experiment(frames, times, peers=("nise",), peer_overrides={"insd": {}}, preset="ci", steps=1)


@pytest.mark.filterwarnings("ignore:the surface is cut by the grid box:UserWarning")
@pytest.mark.filterwarnings("ignore:level 0.0 is not crossed:UserWarning")
def test_sequence_runner_counts_a_frame_without_zero_set_as_infinitely_far(monkeypatch):
    """A field whose zero set is empty at a frame: that frame is infinitely far, the others are measured, the
    mean is inf and the table says how many frames had none."""
    import trimesh

    from efis_nb.morphing import fields

    times = np.linspace(0.0, 1.0, 6)
    frames = figure.figure_path(["rest", "arms_up"], times, res=RES)
    real = fields.mesh_sequence

    def first_empty(*args, **kwargs):
        out = real(*args, **kwargs)
        return [trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))] + out[1:]

    monkeypatch.setattr(fields, "mesh_sequence", first_empty)
    out = table4.sequence_experiment(frames, times, every=5, n_tracked=30, preset="ci", steps=2, n_samples=500,
                                     progress=False, arap=False, peers=("lipmlp",), mesh_res=32,
                                     peer_overrides={"lipmlp": {"steps": 5}})
    lip = out["methods"]["LipMLP (keyframes)"]
    assert lip["empty_frames"] == 1 and np.isinf(lip["chamfer"][0]) and np.isfinite(lip["chamfer"][1:]).all()
    assert np.isinf(lip["chamfer_x1e3"]) and np.isinf(lip["hausdorff_x1e2"])
    assert "no zero set at 1 of 4 frames" in table4.format_table4(out, paper=False)
    assert out["methods"]["EFIS (keyframes)"]["empty_frames"] == 0


# ------------------------------------------------------------------------------------ config / CLI
def test_vertex_landmark_config_validation(tmp_path):
    from efis_nb.runs.config import RunConfig
    base = {"source": "figure_rest", "target": "figure_walk"}
    rc = RunConfig.from_dict({**base, "landmarks": {"vertices": "fps", "fraction": 0.01}})
    assert rc.landmarks == {"vertices": "fps", "fraction": 0.01, "seed": 0}
    assert RunConfig.from_dict(rc.resolved()).landmarks == rc.landmarks                 # round trip
    with pytest.raises(ValueError, match="vertices must be one of"):
        RunConfig.from_dict({**base, "landmarks": {"vertices": "all"}})
    with pytest.raises(ValueError, match="fraction"):
        RunConfig.from_dict({**base, "landmarks": {"vertices": "fps", "fraction": 1.5}})
    with pytest.raises(ValueError, match="unknown key"):
        RunConfig.from_dict({**base, "landmarks": {"vertices": "fps", "held_out": 1}})
    bad = RunConfig.from_dict({"source": "sphere", "target": "figure_walk",
                               "landmarks": {"vertices": "fps", "fraction": 0.01}})
    with pytest.raises(ValueError, match="correspond"):
        bad.landmark_pairs("train")


@pytest.mark.slow
def test_shipped_figure_landmark_config_through_the_cli(tmp_path):
    """The shipped Table 3 row, ci preset, through the CLI: the held-out error lands in metrics.json."""
    from efis_nb.runs.cli import main
    from efis_nb.runs.config import load_run_config
    cfg = CONFIGS / "figure_rest_to_walk_landmarks.yaml"
    rc = load_run_config(cfg)
    a, b = rc.landmark_pairs("train")
    ha, hb = rc.landmark_pairs("held_out")
    n_v = len(a) + len(ha)
    assert len(a) == round(0.01 * n_v) and a.shape[1] == 3
    out = tmp_path / "run"
    assert main(["morph", str(cfg), "--out", str(out), "--preset", "ci"]) == 0
    m = json.loads((out / "metrics.json").read_text())["landmarks"]
    assert m["train"]["pairs"] == len(a) and m["held_out"]["pairs"] == len(ha)
    identity = float(((ha - hb) ** 2).sum(1).mean())
    assert m["held_out"]["forward"] < 0.5 * identity, (m, identity)


def test_morph_pair_measures_against_the_shapes_trained_on(poses):
    """With equalise_volumes (the paper preset's default) one shape is rescaled: the error uses that shape."""
    import dataclasses

    from efis_nb.surfaces.implicit import Scale
    walk = poses["walk"]
    mesh = walk.mesh.copy()
    mesh.vertices = np.asarray(mesh.vertices) * 0.85
    small = dataclasses.replace(walk, implicit=Scale(walk.implicit, 0.85), mesh=mesh)   # a smaller walk pose
    run = correspondence.morph_pair(poses["rest"], small, fraction=0.02, preset="ci", steps=3, equalise_volumes=True)
    src = run.result.source
    assert not np.allclose(np.asarray(src.mesh.vertices), np.asarray(poses["rest"].mesh.vertices))  # rescaled
    again = correspondence.held_out_error(run.flow, src, run.result.target, run.held_idx)
    assert again["mean"] == pytest.approx(run.error["mean"], rel=1e-12)
    unscaled = correspondence.held_out_error(run.flow, poses["rest"], small, run.held_idx)
    assert unscaled["mean"] != pytest.approx(run.error["mean"], rel=1e-3)
