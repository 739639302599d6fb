"""The headless edit (``python -m efis_nb edit``): edit configs (efis_nb.runs.config) and edit run folders
(efis_nb.runs.jobs.run_edit) with the guarantees of ``morph``: files written, done / --force / a different run,
a SIGTERM mid-training resumed bit for bit, the lock, one-line errors that leave no folder, reconstruct.

Tiny runs (ci preset, a few dozen steps, coarse grids); the kill test signals the child once its first
automatic checkpoint is on disk (polled, never a fixed sleep).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
import yaml
from _cli import cli_env, write

from efis_nb.runs import folder, jobs
from efis_nb.runs.cli import main
from efis_nb.runs.config import EDIT_KEYS, EditRunConfig, load_edit_config, load_run_config
from efis_nb.surfaces import shapes
from efis_nb.training.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
EDIT_CONFIGS = ROOT / "configs" / "edit"

TINY = {
    "name": "tiny_edit",
    "shape": "bar",
    "handles": {"kind": "twist", "angle": 90},
    "preset": "ci",
    "train": {"steps": 25, "batch_size": 120},
    "reconstruction": {"times": [0, 0.5, 1], "res": 40},
}
#: long enough that a SIGTERM sent right after the first checkpoint (step 5) lands mid-training
KILLED = {**TINY, "name": "killed_edit", "train": {"steps": 150, "batch_size": 80, "checkpoint_every": 5},
          "reconstruction": {"times": [0, 1], "res": 24}}


def _one_error_line(err: str) -> str:
    err = err.strip()
    assert err.startswith("efis-nb: error: ") and "\n" not in err, err
    return err


# ------------------------------------------------------------------------------------------ configs
def test_shipped_edit_configs_validate_and_round_trip():
    found = {p.name for p in EDIT_CONFIGS.glob("*.yaml")}
    assert found >= {"bar_twist.yaml", "bar_bend.yaml", "tube_twist.yaml"}
    expected = {"bar_twist.yaml": ("bar", "twist"), "bar_bend.yaml": ("bar", "bend"),
                "tube_twist.yaml": ("tube", "twist")}
    for name, (shape, kind) in expected.items():
        ec = load_edit_config(EDIT_CONFIGS / name)
        h = shapes.editing_handles(shape, kind, 90)
        assert ec.shape == {"name": shape} and ec.name == Path(name).stem and ec.preset == "laptop"
        np.testing.assert_array_equal(np.asarray(ec.handles), h["handles"])
        np.testing.assert_array_equal(np.asarray(ec.targets), h["targets"])
        resolved = ec.resolved()
        assert set(resolved) <= set(EDIT_KEYS)
        assert EditRunConfig.from_dict(resolved, where="resolved").resolved() == resolved   # valid input, same meaning
        with pytest.raises(ValueError, match="this is an edit config"):
            load_run_config(EDIT_CONFIGS / name)
    # a bend moves the end faces off their planes; a twist keeps them (x unchanged)
    twist, bend = (np.asarray(load_edit_config(EDIT_CONFIGS / n).targets) for n in ("bar_twist.yaml", "bar_bend.yaml"))
    assert np.allclose(np.abs(twist[:, 0]), 0.8) and not np.allclose(np.abs(bend[:, 0]), 0.8)


def test_the_handle_forms_give_the_same_pairs(tmp_path):
    h = shapes.editing_handles("bar", "bend", 60)
    np.savez(tmp_path / "h.npz", **h)
    (tmp_path / "h.json").write_text(json.dumps({k: v.tolist() for k, v in h.items()}))
    forms = [{"handles": {"shape": "bar", "kind": "bend", "angle": 60}},
             {"handles": {"kind": "bend", "angle": 60}},                    # the handle set's shape: the config's
             {"handles": h["handles"].tolist(), "targets": h["targets"].tolist()},
             {"handles": "h.npz"}, {"handles": "h.json"}]
    for form in forms:
        ec = load_edit_config(write(tmp_path / "e.yaml", {"shape": "bar", **form}))
        np.testing.assert_array_equal(np.asarray(ec.handles), h["handles"])
        np.testing.assert_array_equal(np.asarray(ec.targets), h["targets"])
    ec = load_edit_config(write(tmp_path / "e.yaml", {"shape": "bar", "handles": {"kind": "twist"}, "preset": "ci",
                                                      "train": {"steps": 7}, "edit": {"time_weight": "authors"}}))
    assert ec.train.steps == 7 and ec.train.flow_preset == "ci" and ec.edit.lambda_T == 1.0
    assert ec.with_preset("paper").train.batch_size == 3000 and ec.with_preset("paper").train.steps == 7


# ------------------------------------------------------------------------------------------ CLI
@pytest.mark.slow
def test_cli_edit_writes_run_and_guards_the_folder(tmp_path, capsys):
    cfg = write(tmp_path / "tiny.yaml", TINY)
    out = tmp_path / "run"
    assert main(["edit", str(cfg), "--out", str(out)]) == 0
    for name in ("config.yaml", "checkpoint.pt", "metrics.json", "filmstrip.png", folder.MANIFEST):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "meshes").glob("*.ply")) == ["edit_t0.00.ply", "edit_t0.50.ply",
                                                                      "edit_t1.00.ply"]
    bar = shapes.get("bar")
    h = shapes.editing_handles("bar", "twist", 90)
    for t in ("0.00", "0.50", "1.00"):
        mesh = trimesh.load(out / "meshes" / f"edit_t{t}.ply", force="mesh")
        assert isinstance(mesh, trimesh.Trimesh) and mesh.is_watertight and len(mesh.faces) > 500, t
    # S~_0 = S exactly: the t = 0 mesh lies on {g = 0} up to marching cubes' error (a cell is 0.06)
    v0 = torch.as_tensor(trimesh.load(out / "meshes" / "edit_t0.00.ply", force="mesh").vertices)
    assert bar.implicit(v0).abs().max().item() < 0.01
    # S~_1 is edited: its ends were turned, so it is not S any more
    v1 = torch.as_tensor(trimesh.load(out / "meshes" / "edit_t1.00.ply", force="mesh").vertices)
    assert bar.implicit(v1).abs().max().item() > 0.03

    m = json.loads((out / "metrics.json").read_text())
    assert m["task"] == "edit" and m["steps"] == 25 and m["stop_reason"] == "completed" and m["training_time_s"] > 0
    moved = np.linalg.norm(h["targets"] - h["handles"], axis=1)
    assert m["handles"]["count"] == 18 and m["handles"]["displacement"]["max"] == pytest.approx(moved.max())
    for way in ("forward", "backward"):   # trained: far closer than where the identity leaves them
        assert m["handles"][way]["max"] < 0.25 * moved.mean(), m["handles"][way]
        assert len(m["handles"][way]["per_handle"]) == 18
    assert m["handles"]["off_surface_max"] < 1e-6
    e = m["energies_t1"]
    assert np.isfinite(e["bending"]) and e["stretching"] > 1e-6 and e["samples"] == jobs.EDIT_ENERGY_SAMPLES
    assert m["E_inv"] < 1e-8 and m["E_group"] < 1e-8
    assert [f["t"] for f in m["topology"]] == [0.0, 0.5, 1.0] and m["topology_constant"] is True
    assert all(f["components_checked"] == 1 and f["genus_checked"] == [0] for f in m["topology"])
    assert set(m["final_losses"]) >= {"total", "handles", "bending", "stretching", "time"}
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["meta"]["task"] == "edit" and ckpt["meta"]["shape"] == {"name": "bar"} and ckpt["step"] == 25
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["train"]["steps"] == 25 and np.allclose(saved["targets"], h["targets"])
    assert json.loads((out / folder.MANIFEST).read_text())["files"][:2] == ["config.yaml", "checkpoint.pt"]

    # the same config again: reported as done, nothing rewritten
    stamp = (out / "checkpoint.pt").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["edit", str(cfg), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "this run is complete; nothing to do" in said and "meshing it again" not in said
    assert (out / "checkpoint.pt").stat().st_mtime_ns == stamp
    # metrics gone: re-meshed, not retrained
    (out / "metrics.json").unlink()
    assert main(["edit", str(cfg), "--out", str(out)]) == 0
    assert "meshing it again" in capsys.readouterr().out and (out / "metrics.json").is_file()
    assert (out / "checkpoint.pt").stat().st_mtime_ns == stamp
    # --force: trained again from scratch (the same seed: the same weights)
    before = load_checkpoint(out / "checkpoint.pt")["model_state"]
    assert main(["edit", str(cfg), "--out", str(out), "--force"]) == 0
    assert "this run is complete" not in capsys.readouterr().out
    assert (out / "checkpoint.pt").stat().st_mtime_ns != stamp
    after = load_checkpoint(out / "checkpoint.pt")
    assert after["step"] == 25 and all(torch.equal(before[k], after["model_state"][k]) for k in before)

    # a different edit into the same folder: refused, naming the difference; --force replaces it
    other = write(tmp_path / "other.yaml", {**TINY, "handles": {"kind": "twist", "angle": 60}})
    assert main(["edit", str(other), "--out", str(out)]) == 2
    err = _one_error_line(capsys.readouterr().err)
    assert "holds a different run" in err and "targets" in err and "--force" in err
    assert main(["edit", str(other), "--out", str(out), "--force"]) == 0
    assert np.allclose(yaml.safe_load((out / "config.yaml").read_text())["targets"],
                       shapes.editing_handles("bar", "twist", 60)["targets"])
    # a folder that is not a run folder is refused
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    assert main(["edit", str(cfg), "--out", str(tmp_path / "busy")]) == 2
    assert "not an efis_nb run folder" in _one_error_line(capsys.readouterr().err)

    # reconstruct on the edit folder: other times and resolution; --modes does not apply
    capsys.readouterr()
    assert main(["reconstruct", str(out), "--times", "0.25", "--res", "32"]) == 0
    assert capsys.readouterr().out.split() == [str(out / "meshes" / "edit_t0.25.ply")]
    assert trimesh.load(out / "meshes" / "edit_t0.25.ply", force="mesh").is_watertight
    assert main(["reconstruct", str(out), "--modes", "forw"]) == 2
    assert "is an edit run" in _one_error_line(capsys.readouterr().err)


@pytest.mark.slow
def test_edit_killed_by_sigterm_resumes_bit_identically_and_is_locked_meanwhile(tmp_path, capsys):
    ref_dir = tmp_path / "ref"
    cfg = write(tmp_path / "killed.yaml", KILLED)
    assert main(["edit", str(cfg), "--out", str(ref_dir / "run")]) == 0       # the uninterrupted run
    reference = load_checkpoint(ref_dir / "run" / "checkpoint.pt")
    out = tmp_path / "run"
    ckpt = out / "checkpoint.pt"
    proc = subprocess.Popen([sys.executable, "-m", "efis_nb", "edit", str(cfg), "--out", str(out)], cwd=tmp_path,
                            env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while not ckpt.exists():
        if proc.poll() is not None:
            pytest.fail(f"the edit ended (rc {proc.returncode}) before its first checkpoint:\n{proc.communicate()}")
        time.sleep(0.005)
    capsys.readouterr()
    assert main(["edit", str(cfg), "--out", str(out)]) == 2                  # a second process is locked out
    assert f"is locked by pid {proc.pid}" in _one_error_line(capsys.readouterr().err)
    os.kill(proc.pid, signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 143, (stdout, stderr)
    saved = load_checkpoint(ckpt)
    assert 5 <= saved["step"] < 150 and saved["stop_reason"].startswith("stopped by SIGTERM")
    assert f"stopped by SIGTERM at step {saved['step']} of 150" in stdout
    assert not (out / "metrics.json").exists() and not (out / folder.LOCK).exists()
    rerun = subprocess.run([sys.executable, "-m", "efis_nb", "edit", str(cfg), "--out", str(out)], cwd=tmp_path,
                           env=cli_env(), capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    assert f"resuming from step {saved['step']} of 150" in rerun.stdout
    done = load_checkpoint(ckpt)
    assert done["step"] == reference["step"] == 150
    for key in ("model_state", "best_state"):
        for k in reference[key]:
            assert torch.equal(done[key][k], reference[key][k]), (key, k)
    assert [h["total"] for h in done["history"]] == [h["total"] for h in reference["history"]]
    assert json.loads((out / "metrics.json").read_text())["steps"] == 150                # written by the child
    assert (out / "filmstrip.png").stat().st_size > 1000
    assert all(trimesh.load(out / "meshes" / f"edit_t{t}.ply", force="mesh").is_watertight for t in ("0.00", "1.00"))


def _open_box(path: Path) -> str:
    m = trimesh.creation.box(extents=(1.0, 0.4, 0.4))
    m.update_faces(np.arange(len(m.faces)) != 0)
    m.export(path)
    return path.name


@pytest.mark.parametrize("data, pattern", [
    ({**TINY, "trian": {}}, r"unknown key\(s\) \['trian'\]; valid keys: \['name', 'shape'"),
    ({**TINY, "shape": "barr"}, r"shape: unknown built-in shape 'barr'"),
    ({**TINY, "shape": "circle", "handles": [[0.5, 0.0]], "targets": [[0.6, 0.0]]}, r"edit runs are 3D"),
    ({**TINY, "shape": "meshes/none.ply"}, r"shape: mesh file not found: .*meshes/none.ply"),
    ({**TINY, "shape": "open.ply", "handles": [[0.5, 0, 0]], "targets": [[0.6, 0, 0]]}, r"open\.ply"),
    ({**TINY, "handles": [[0.8, 0.0]], "targets": [[0.9, 0.0]]}, r"handles must be a non-empty list of 3D points"),
    ({**TINY, "handles": [[0.8, 0.0, 0.0]], "targets": [[0.9, 0.0, float("nan")]]}, r"targets must be .*finite"),
    ({**TINY, "handles": [[0.8, 0.0, 0.0], [0.8, 0.05, 0.0]], "targets": [[0.9, 0.0, 0.0]]},
     r"same number of points \(pairs\), got 2 and 1"),
    ({**TINY, "handles": [[float("nan"), 0.0, 0.0]], "targets": [[0.9, 0.0, 0.0]]}, r"handles must be .*finite"),
    ({**TINY, "handles": [[0.8, 0.0, 0.0]], "targets": [[50.0, 0.0, 0.0]]},
     r"1 target\(s\) lie outside the box \[-1.2, 1.2\]\^3 where the edited shape is trained and meshed, e.g. "
     r"target 0 at \[50.0, 0.0, 0.0\]"),
    ({**TINY, "handles": [[0.8, 0.0, 0.0], [0.0, 3.0, 0.0]], "targets": [[0.8, 0.0, 0.0], [0.0, 0.5, 0.0]]},
     r"1 handle\(s\) lie outside the box .*handle 1 at \[0.0, 3.0, 0.0\]"),
    ({**TINY, "handles": [[0.8, 0.0, 0.0]]}, r"missing 'targets'"),
    ({**TINY, "handles": {"kind": "twirl"}}, r"handles: kind must be 'twist' or 'bend'"),
    ({**TINY, "handles": {"kind": "twist", "angle": 400}}, r"handles: angle must be in \(0, 180\]"),
    ({**TINY, "shape": "sphere"}, r"handles: editing handles exist for 'bar' and 'tube', got 'sphere'"),
    ({**TINY, "handles": "none.npz"}, r"handle file not found: .*none.npz"),
    ({**TINY, "handles": "pickled.npy"}, r"is not a \.npz .* or \.json file with the arrays 'handles' and 'targets'"),
    ({**TINY, "handles": "wrong.npz"}, r"wrong\.npz is not a \.npz .*it holds \['points'\]"),
    ({**TINY, "edit": {"bendin": 1.0}}, r"edit: unknown EditConfig field\(s\) \['bendin'\]"),
    ({**TINY, "edit": {"handles": 0.0}}, r"EditConfig.handles must be > 0"),
    ({**TINY, "train": {"step": 3}}, r"train: unknown TrainConfig field\(s\) \['step'\]"),
    ({**TINY, "preset": "fast"}, r"preset must be one of \['ci', 'laptop', 'paper'\]"),
    ({**TINY, "reconstruction": {"modes": ["forw"]}}, r"reconstruction: unknown key\(s\) \['modes'\]"),
    ({"source": "sphere", "target": "torus"}, r"this is a morph config"),
    ("shape: bar\nhandles: [unclosed\n", r"not valid YAML"),
])
def test_bad_edit_inputs_are_one_line_and_leave_no_folder(tmp_path, capsys, data, pattern):
    np.save(tmp_path / "pickled.npy", shapes.editing_handles("bar"), allow_pickle=True)   # the authors' kind
    np.savez(tmp_path / "wrong.npz", points=np.zeros((3, 3)))
    _open_box(tmp_path / "open.ply")
    cfg = write(tmp_path / "bad.yaml", data)
    out = tmp_path / "out" / "run"
    assert main(["edit", str(cfg), "--out", str(out)]) == 2
    import re
    err = _one_error_line(capsys.readouterr().err)
    assert re.search(pattern, err), err
    assert not out.exists() and not (tmp_path / "out").exists()


def test_handles_off_the_surface_are_a_warning_and_in_the_metrics(tmp_path, capsys):
    data = {**TINY, "handles": [[0.5, 0.5, 0.5]], "targets": [[0.6, 0.5, 0.5]], "train": {"steps": 2, "batch_size": 40},
            "reconstruction": {"times": [1], "res": 24}}
    out = tmp_path / "run"
    assert main(["edit", str(write(tmp_path / "off.yaml", data)), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"{out}: warning: the handles are not on S (max |g(x0)| = 0.51" in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["handles"]["off_surface_max"] == pytest.approx(float(shapes.get("bar").implicit(
        torch.tensor([[0.5, 0.5, 0.5]], dtype=torch.float64))), rel=1e-6)
    assert m["handles"]["off_surface_max"] > m["handles"]["off_surface_tolerance"]


@pytest.mark.slow
def test_a_mesh_file_edit_keeps_its_sdf_and_reconstruct_never_refits(tmp_path, monkeypatch, capsys):
    from efis_nb.surfaces import fitting
    (tmp_path / "meshes").mkdir()
    trimesh.creation.box(extents=(1.8, 0.36, 0.36)).subdivide().subdivide().export(tmp_path / "meshes" / "slab.ply")
    data = {"name": "slab", "shape": "meshes/slab.ply", "preset": "ci", "sdf": {"res": 40, "tol": 0.01},
            "handles": [[0.9, 0.0, 0.0], [0.9, 0.1, 0.0], [-0.9, 0.0, 0.0], [-0.9, 0.1, 0.0]],   # on the end faces
            "targets": [[0.9, 0.0, 0.05], [0.9, 0.1, 0.05], [-0.9, 0.0, 0.0], [-0.9, 0.1, 0.0]],
            "train": {"steps": 4, "batch_size": 80}, "reconstruction": {"times": [0, 1], "res": 24}}
    out = tmp_path / "run"
    assert main(["edit", str(write(tmp_path / "slab.yaml", data)), "--out", str(out)]) == 0
    assert "not on S" not in capsys.readouterr().err
    assert (out / "sdf_source.pt").is_file() and (out / "sdf_fit.json").is_file()
    resolved = yaml.safe_load((out / "config.yaml").read_text())
    assert resolved["shape"]["path"] == str((tmp_path / "meshes" / "slab.ply").resolve())
    assert len(resolved["shape"]["sha256"]) == 64 and resolved["sdf"] == {"method": "grid", "res": 40, "tol": 0.01}
    assert json.loads((out / "metrics.json").read_text())["sdf_fit"]["method"] == "grid"

    def no_fit(*args, **kwargs):
        raise AssertionError("reconstruct refitted the SDF")
    monkeypatch.setattr(fitting, "cached_fit", no_fit)
    monkeypatch.setenv("EFIS_CACHE", str(tmp_path / "empty_cache"))
    assert main(["reconstruct", str(out), "--times", "0.5"]) == 0
    assert trimesh.load(out / "meshes" / "edit_t0.50.ply", force="mesh").is_watertight
