"""Tests of the YAML run configs (efis_nb.runs.config) and the command line (python -m efis_nb)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
import yaml

from efis_nb.runs.cli import main
from efis_nb.runs.config import RUN_KEYS, RunConfig, load_run_config
from efis_nb.training.checkpoint import load_checkpoint

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def write(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return path


TINY = {
    "name": "tiny",
    "source": "circle",
    "target": "disc",
    "preset": "ci",
    "train": {"steps": 30, "batch_size": 160, "lr": 2e-3, "restart_at": None},
    "flow": {"n_layers": 4, "width": 16},
    "reconstruction": {"times": [0, 0.5, 1], "res": 48, "modes": ["forw", "meanw"]},
}


# ------------------------------------------------------------------------------------------ configs
def test_shipped_configs_validate():
    names = sorted(p.name for p in CONFIGS.glob("*.yaml"))
    assert {"sphere_to_roundedbox.yaml", "torus_to_ring.yaml", "circle_to_star_2d.yaml",
            "mesh_file_example.yaml"} <= set(names)
    for name in names:
        path = CONFIGS / name
        if name == "mesh_file_example.yaml" and not (CONFIGS / "meshes" / "blob.ply").exists():
            with pytest.raises(FileNotFoundError, match=r"mesh file not found: .*configs/meshes/blob.ply"):
                load_run_config(path)
            continue
        rc = load_run_config(path)
        resolved = rc.resolved()
        assert set(resolved) <= set(RUN_KEYS)
        again = RunConfig.from_dict(resolved, where="resolved").resolved()
        assert again == resolved   # the resolved form is itself a valid config, with the same meaning
    rc = load_run_config(CONFIGS / "circle_to_star_2d.yaml")
    assert rc.dim == 2 and rc.source == {"name": "circle"} and rc.train.flow_preset == "laptop"


def test_config_values_and_float_parsing(tmp_path):
    path = write(tmp_path / "a.yaml", "source: sphere\ntarget: torus\npreset: ci\ntrain: {lr: 1e-3, steps: 5}\n"
                                      "weights: {dirichlet: 1e3}\n")
    rc = load_run_config(path)
    assert rc.name == "a" and rc.train.lr == 1e-3 and rc.train.steps == 5 and rc.weights == {"dirichlet": 1e3}
    assert rc.dim == 3 and rc.train.batch_size == 400   # the ci preset's value
    assert rc.with_preset("paper").train.batch_size == 20000 and rc.with_preset("paper").train.steps == 5


@pytest.mark.parametrize("data, exc, pattern", [
    ({"source": "circle", "target": "disc", "trian": {}}, ValueError,
     r"unknown key\(s\) \['trian'\]; valid keys: \['name', 'source'"),
    ({"source": "circle", "target": "disc", "train": {"step": 3}}, TypeError,
     r"train: unknown TrainConfig field\(s\) \['step'\]; valid fields: \['steps'"),
    ({"source": "circle", "target": "disc", "flow": {"layers": 3}}, TypeError,
     r"flow: unknown EFISFlow option\(s\) \['layers'\]"),
    ({"source": "circle", "target": "disc", "weights": {"dirichlett": 1}}, ValueError,
     r"weights: unknown key\(s\) \['dirichlett'\]; valid keys: \['dirichlet'"),
    ({"source": "circle", "target": "disc", "reconstruction": {"resolution": 3}}, ValueError,
     r"reconstruction: unknown key\(s\) \['resolution'\]; valid keys: \['times', 'res', 'modes', 'bound', 'topology_refine'\]"),
    ({"source": "circle", "target": "disc", "train": {"steps": "10"}}, TypeError,
     r"TrainConfig.steps must be int, got '10'"),
    ({"source": "circle", "target": "disc", "reconstruction": {"res": "high"}}, TypeError,
     r"reconstruction.res must be an int >= 8, got 'high'"),
    ({"source": "circle", "target": "disc", "reconstruction": {"modes": ["forward"]}}, ValueError,
     r"unknown reconstruction mode\(s\) \['forward'\]"),
    ({"source": "circle", "target": "disc", "dim": 3}, ValueError, r"dim is 3 but the shapes are 2D"),
    ({"source": "circle", "target": "sphere"}, ValueError, r"same dimension, got 2D and 3D"),
    ({"source": "circel", "target": "disc"}, ValueError, r"unknown built-in shape 'circel'; built-in shapes: "),
    ({"source": "circle"}, ValueError, r"missing required key 'target'"),
    ({"source": "circle", "target": "disc", "train": [1, 2]}, TypeError, r"train: expected a mapping, got list"),
    ({"source": "circle", "target": "disc", "preset": "fast"}, ValueError, r"preset must be one of"),
    ({"source": "circle", "target": "disc", "landmarks": {"source": [[0.1, 0.2]]}}, ValueError,
     r"landmarks: missing 'target'"),
    ({"source": "circle", "target": "disc", "landmarks": {"source": [[0.1, 0.2, 0.3]], "target": [[0, 0]]}},
     ValueError, r"landmarks: source must be a non-empty list of 2D points"),
    ({"source": "circle", "target": "disc", "landmarks": {"source": [[0.1, 0.2]], "target": [[0, 0], [1, 1]]}},
     ValueError, r"same number of points \(pairs\), got 1 and 2"),
    ({"source": "circle", "target": "disc",
      "landmarks": {"source": [[0.1, 0.2]], "target": [[0, 0]], "held_out": 1}},
     ValueError, r"held_out must be an int in \[0, 0\]"),
    ({"source": "circle", "target": "disc", "landmarks": {"source": [[0, float("nan")]], "target": [[0, 0]]}},
     ValueError, r"finite coordinates"),
    ({"source": "circle", "target": "disc", "landmarks": {"points": []}}, ValueError,
     r"landmarks: unknown key\(s\) \['points'\]"),
])
def test_invalid_configs_are_clear_errors(tmp_path, data, exc, pattern):
    path = write(tmp_path / "bad.yaml", data)
    with pytest.raises(exc, match=pattern):
        load_run_config(path)


def test_mesh_file_paths(tmp_path):
    data = {"source": "sphere", "target": "meshes/ball.ply"}
    with pytest.raises(FileNotFoundError, match=f"mesh file not found: {tmp_path}/meshes/ball.ply"):
        load_run_config(write(tmp_path / "m.yaml", data))
    (tmp_path / "meshes").mkdir()
    trimesh.creation.icosphere(subdivisions=2, radius=0.5).export(tmp_path / "meshes" / "ball.ply")
    rc = load_run_config(write(tmp_path / "m.yaml", {**data, "sdf": {"steps": 10}}))
    assert rc.target["path"] == str((tmp_path / "meshes" / "ball.ply").resolve())
    assert len(rc.target["sha256"]) == 64 and rc.sdf == {"steps": 10}
    resolved = rc.resolved()
    trimesh.creation.icosphere(subdivisions=1, radius=0.5).export(tmp_path / "meshes" / "ball.ply")
    with pytest.raises(ValueError, match="has changed: sha256"):
        RunConfig.from_dict(resolved)
    with pytest.raises(ValueError, match=r"sdf: unknown key\(s\) \['epochs'\]"):
        load_run_config(write(tmp_path / "m2.yaml", {**data, "sdf": {"epochs": 3}}))


# ------------------------------------------------------------------------------------------ CLI
@pytest.mark.slow
def test_cli_morph_writes_run_and_guards_the_folder(tmp_path, capsys):
    cfg = write(tmp_path / "tiny.yaml", TINY)
    out = tmp_path / "run"
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    for name in ("checkpoint.pt", "config.yaml", "metrics.json"):
        assert (out / name).is_file(), name
    plys = sorted(p.name for p in (out / "meshes").glob("*.ply"))
    assert plys == ["forw_t0.00.ply", "forw_t0.50.ply", "forw_t1.00.ply",
                    "meanw_t0.00.ply", "meanw_t0.50.ply", "meanw_t1.00.ply"]
    head = (out / "meshes" / "forw_t0.50.ply").read_text().splitlines()
    n_vertices = int(next(line for line in head if line.startswith("element vertex")).split()[-1])
    assert head[0] == "ply" and n_vertices > 20
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == 30 and metrics["stop_reason"] == "completed" and metrics["training_time_s"] > 0
    identity = metrics["forw_t1_vs_target"]["chamfer"]
    assert 0 <= identity < 0.1 and np.isfinite(metrics["backw_t0_vs_source"]["chamfer"])
    assert metrics["E_inv"] < 1e-8 and metrics["E_group"] < 1e-8
    assert [f["t"] for f in metrics["topology"]["forw"]] == [0.0, 0.5, 1.0]
    assert all(f == {"t": f["t"], "solids": 1, "holes": 0} for f in metrics["topology"]["forw"])
    assert set(metrics["final_losses"]) >= {"total", "dirichlet", "sign"}
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["meta"]["source"] == {"name": "circle"} and ckpt["step"] == 30
    assert yaml.safe_load((out / "config.yaml").read_text())["train"]["steps"] == 30

    # the same config again: nothing to do, nothing rewritten
    stamp = (out / "checkpoint.pt").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    assert "this run is complete" in capsys.readouterr().out
    assert (out / "checkpoint.pt").stat().st_mtime_ns == stamp
    # ... unless forced: the same run trained again from scratch
    assert main(["morph", str(cfg), "--out", str(out), "--force"]) == 0
    assert "this run is complete" not in capsys.readouterr().out
    assert (out / "checkpoint.pt").stat().st_mtime_ns != stamp
    assert load_checkpoint(out / "checkpoint.pt")["step"] == 30
    stamp = (out / "checkpoint.pt").stat().st_mtime_ns

    # a different config into the same folder: refused, naming the difference
    other = write(tmp_path / "other.yaml", {**TINY, "train": {**TINY["train"], "steps": 31}})
    assert main(["morph", str(other), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "holds a different run" in err and "train.steps: 30 there, 31 now" in err and "--force" in err
    assert (out / "checkpoint.pt").stat().st_mtime_ns == stamp

    # --force overwrites it with the new run
    assert main(["morph", str(other), "--out", str(out), "--force"]) == 0
    assert load_checkpoint(out / "checkpoint.pt")["step"] == 31
    assert yaml.safe_load((out / "config.yaml").read_text())["train"]["steps"] == 31

    # a non-run folder is refused too
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    assert main(["morph", str(cfg), "--out", str(tmp_path / "busy")]) == 2
    assert "not an efis_nb run folder" in capsys.readouterr().err

    # reconstruct at other times / modes / resolution
    assert main(["reconstruct", str(out), "--modes", "backw", "--times", "0.25", "--res", "32"]) == 0
    assert (out / "meshes" / "backw_t0.25.ply").is_file()


def test_cli_morph_with_landmarks(tmp_path):
    """Landmark pairs from the YAML train Eq. (14); held-out pairs are reported, not trained on."""
    lm = {"source": [[0.5, 0.0], [0.0, 0.5], [-0.5, 0.0]], "target": [[0.3, 0.1], [0.0, 0.3], [-0.3, 0.0]],
          "held_out": 1}
    data = {**TINY, "landmarks": lm, "reconstruction": {"times": [0, 1], "res": 32, "modes": ["forw"]}}
    rc = load_run_config(write(tmp_path / "lm.yaml", data))
    a, b = rc.landmark_pairs("train")
    assert a.shape == (2, 2) and b.shape == (2, 2) and rc.landmark_pairs("held_out")[0].tolist() == [[-0.5, 0.0]]
    assert RunConfig.from_dict(rc.resolved()).landmarks == rc.landmarks          # round trip
    out = tmp_path / "run"
    assert main(["morph", str(tmp_path / "lm.yaml"), "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    m = metrics["landmarks"]
    assert m["train"]["pairs"] == 2 and m["held_out"]["pairs"] == 1
    before = float(np.mean(np.sum((a - b) ** 2, axis=1)))                      # identity flow's error
    assert m["train"]["forward"] < before, (m, before)                          # trained pairs moved
    assert "landmarks" in metrics["final_losses"]
    assert yaml.safe_load((out / "config.yaml").read_text())["landmarks"]["held_out"] == 1


def test_cli_resumes_an_unfinished_run(tmp_path, capsys):
    """A run stopped early (here: a checkpoint of 12 of 20 steps) is resumed by the same command."""
    cfg = write(tmp_path / "tiny.yaml", {**TINY, "train": {**TINY["train"], "steps": 20}})
    short = write(tmp_path / "short.yaml", {**TINY, "train": {**TINY["train"], "steps": 12}})
    out, ref = tmp_path / "run", tmp_path / "ref"
    assert main(["morph", str(cfg), "--out", str(ref)]) == 0
    assert main(["morph", str(short), "--out", str(out)]) == 0
    # turn the 12-step run into an unfinished 20-step run: same checkpoint, the 20-step config
    (out / "config.yaml").write_text((ref / "config.yaml").read_text())
    (out / "metrics.json").unlink()
    capsys.readouterr()
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    assert "resuming from step 12 of 20" in capsys.readouterr().out
    a, b = load_checkpoint(out / "checkpoint.pt"), load_checkpoint(ref / "checkpoint.pt")
    assert a["step"] == b["step"] == 20
    for k in b["model_state"]:   # bit-identical to the uninterrupted run
        assert torch.equal(a["model_state"][k], b["model_state"][k]), k


def test_cli_config_errors_exit_2(tmp_path, capsys):
    bad = write(tmp_path / "bad.yaml", {"source": "circle", "target": "disc", "bogus": 1})
    assert main(["morph", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "unknown key(s) ['bogus']" in capsys.readouterr().err
    assert main(["morph", str(tmp_path / "missing.yaml")]) == 2
    assert "run config not found" in capsys.readouterr().err
    assert main(["reconstruct", str(tmp_path)]) == 2
    assert "is not a trained run folder: config.yaml is missing" in capsys.readouterr().err


@pytest.mark.slow
def test_module_entry_point():
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-m", "efis_nb", "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "morph" in proc.stdout and "reconstruct" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "efis_nb", "morph"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "config" in proc.stderr


def test_expected_errors_are_one_line_bugs_keep_their_traceback(tmp_path, capsys, monkeypatch):
    import efis_nb.runs.cli as cli
    bad = write(tmp_path / "bad.yaml", "source: circle\ntarget: [unclosed\n")
    for argv in (["morph", str(bad)], ["--debug", "morph", str(bad)], ["morph", str(bad), "--debug"]):
        if "--debug" in argv:
            with pytest.raises(ValueError, match="not valid YAML"):
                main(argv)
        else:
            assert main(argv) == 2
            err = capsys.readouterr().err.strip()
            assert err.startswith("efis-nb: error: ") and "not valid YAML" in err and "\n" not in err

    def bug(*args, **kwargs):
        raise RuntimeError("a bug in efis_nb")
    monkeypatch.setattr(cli, "run_morph", bug)
    with pytest.raises(RuntimeError, match="a bug in efis_nb"):   # not disguised as a user error
        main(["morph", str(bad)])


def test_cli_run_that_equalised_volumes_is_meshed_and_judged_as_trained(tmp_path):
    """train.equalise_volumes rescales the larger shape before training (the authors' scale_volume): the
    frames, metrics and verdict must be of that rescaled pair, not of the shapes as named."""
    from efis_nb.surfaces import shapes
    cfg = write(tmp_path / "eq.yaml", {**TINY, "train": {**TINY["train"], "equalise_volumes": True}})
    out = tmp_path / "run"
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    vs = metrics["volume_scale"]
    assert vs["scaled"] == 0 and 0.5 < vs["alpha"] < 0.7, vs     # the circle (inside 1.13) shrunk to the disc's 0.38
    assert load_checkpoint(out / "checkpoint.pt")["meta"]["volume_scale"] == vs
    radius = float(np.linalg.norm(np.concatenate(shapes.get("circle").polyline), axis=1).max())
    frame = trimesh.load(out / "meshes" / "forw_t0.00.ply", process=False)
    r0 = float(np.linalg.norm(np.asarray(frame.vertices)[:, :2], axis=1).max())
    assert abs(r0 - vs["alpha"] * radius) < 0.02, (r0, vs["alpha"] * radius, radius)
    # t = 0 of the forward field is g0 exactly: against the rescaled source it is the grid's floor
    assert metrics["backw_t0_vs_source"]["chamfer"] < 1e-3 and metrics["verdict"]["checks"]
