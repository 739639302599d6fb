"""Run folders that survive kills, divergence, hostile files and careless paths (efis_nb.runs.jobs, the CLI).

The kill tests run the real command line in a child process and signal it by its own pid once its first
automatic checkpoint is on disk (polled, never a fixed sleep), then rerun the same command and compare
the result with an uninterrupted run bit for bit.
"""
from __future__ import annotations

import contextlib
import json
import os
import pickle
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

from efis_nb.runs import folder
from efis_nb.runs.cli import main
from efis_nb.runs.config import load_run_config, read_yaml, save_run_config
from efis_nb.training.checkpoint import load_checkpoint, load_flow

ROOT = Path(__file__).resolve().parents[1]

TINY = {
    "name": "tiny",
    "source": "circle",
    "target": "disc",
    "preset": "ci",
    "train": {"steps": 12, "batch_size": 160, "lr": 2e-3, "restart_at": None},
    "flow": {"n_layers": 4, "width": 16},
    "reconstruction": {"times": [0, 1], "res": 16, "modes": ["forw"]},
}
#: long enough that a signal sent right after the first checkpoint (step 25) lands mid-training;
#: the restart at 80 % is on, so the resumed run also crosses the schedule's restart
KILLED = {**TINY, "name": "killed", "train": {"steps": 160, "batch_size": 160, "lr": 2e-3, "checkpoint_every": 25}}


def _start(args, cwd) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "efis_nb", *args], cwd=cwd, env=cli_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(cond, proc: subprocess.Popen, what: str):
    """Poll ``cond()`` until true; fail (with the child's output) if the child ends first."""
    while not cond():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the run ended (rc {proc.returncode}) before {what}:\n{out}\n{err}")
        time.sleep(0.005)


def _same_state(a: dict, b: dict) -> None:
    assert a["step"] == b["step"]
    for key in ("model_state", "best_state"):
        assert a[key].keys() == b[key].keys()
        for k in a[key]:
            assert torch.equal(a[key][k], b[key][k]), (key, k)
    assert a["best_loss"] == b["best_loss"] and a["best_step"] == b["best_step"]
    sa, sb = a["optimizer_state"]["state"], b["optimizer_state"]["state"]
    for i in sa:
        for k in sa[i]:
            assert torch.equal(torch.as_tensor(sa[i][k]), torch.as_tensor(sb[i][k])), (i, k)
    assert [h["total"] for h in a["history"]] == [h["total"] for h in b["history"]]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run of KILLED (in this process), for the bit-for-bit comparisons."""
    d = tmp_path_factory.mktemp("reference")
    cfg = write(d / "killed.yaml", KILLED)
    assert main(["morph", str(cfg), "--out", str(d / "run")]) == 0
    return load_checkpoint(d / "run" / "checkpoint.pt")


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_run_resumes_bit_identically(tmp_path, reference, sig):
    cfg = write(tmp_path / "killed.yaml", KILLED)
    out = tmp_path / "run"
    ckpt = out / "checkpoint.pt"
    proc = _start(["morph", str(cfg), "--out", str(out)], tmp_path)
    _wait_for(ckpt.exists, proc, "its first automatic checkpoint")
    os.kill(proc.pid, sig)
    stdout, stderr = proc.communicate(timeout=300)
    saved = load_checkpoint(ckpt)
    assert 25 <= saved["step"] < 160, saved["step"]
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
        assert saved["step"] % 25 == 0 and saved["stop_reason"] is None   # the last automatic checkpoint
        assert (out / folder.LOCK).read_text().strip() == str(proc.pid)     # the dead run's lock is left
    else:   # handled like Ctrl-C: saved between two steps, a message, a non-zero status
        assert proc.returncode == 143, (stdout, stderr)
        assert saved["stop_reason"].startswith("stopped by SIGTERM")
        assert f"stopped by SIGTERM at step {saved['step']} of 160" in stdout and "to resume" in stdout
        assert not (out / folder.LOCK).exists()
    assert not (out / "metrics.json").exists()
    rerun = subprocess.run([sys.executable, "-m", "efis_nb", "morph", str(cfg), "--out", str(out)], cwd=tmp_path,
                           env=cli_env(), capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    assert f"resuming from step {saved['step']} of 160" in rerun.stdout
    if sig == signal.SIGKILL:
        assert f"took over the lock of pid {proc.pid}, which is no longer running" in rerun.stderr
    _same_state(load_checkpoint(ckpt), reference)
    assert json.loads((out / "metrics.json").read_text())["steps"] == 160


@pytest.mark.slow
def test_two_runs_on_one_folder_one_is_locked_out(tmp_path):
    """Started together on a folder that does not exist yet: one trains, the other is refused."""
    cfg = write(tmp_path / "killed.yaml", KILLED)
    out = tmp_path / "run"
    procs = [_start(["morph", str(cfg), "--out", str(out)], tmp_path) for _ in range(2)]
    while all(p.poll() is None for p in procs):
        time.sleep(0.01)
    loser = next(p for p in procs if p.poll() is not None)
    winner = next(p for p in procs if p is not loser)
    _, err = loser.communicate()
    assert loser.returncode == 2, err
    assert err.strip().splitlines() == [err.strip()]                             # one line
    assert f"efis-nb: error: {out} is locked by pid {winner.pid}" in err
    assert winner.poll() is None                                                 # the other one trains on
    _wait_for((out / "checkpoint.pt").exists, winner, "it trains")
    os.kill(winner.pid, signal.SIGTERM)
    winner.communicate(timeout=300)
    assert winner.returncode == 143 and load_checkpoint(out / "checkpoint.pt")["step"] >= 25
    with folder.RunFolder(out) as run:   # the lock is free again
        assert (out / folder.LOCK).read_text().strip() == str(os.getpid()) and run.owns("checkpoint.pt")
    assert not (out / folder.LOCK).exists()


# ---------------------------------------------------------------------------------------- divergence
def test_divergence_saves_best_weights_and_a_rerun_does_not_repeat_it(tmp_path, capsys):
    bad = {**TINY, "train": {**TINY["train"], "lr": 0.5, "explosion_factor": 1.0001, "guard_warmup": 1,
                             "max_rollbacks": 0,
                             "best_improvement": 0.0}}   # plain best rule: best weights from step 0 (the
    # authors' rule keeps none before step 4, and this run diverges at step 1)
    cfg = write(tmp_path / "tiny.yaml", bad)
    out = tmp_path / "run"
    assert main(["morph", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("efis-nb: error: ") and "\n" not in err and "Traceback" not in err
    assert "diverged" in err and "train.lr" in err and "--force" in err
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["stop_reason"].startswith("diverged") and ckpt["best_state"] is not None
    best = load_flow(out / "checkpoint.pt")
    for k, v in best.state_dict().items():
        assert torch.equal(v, ckpt["best_state"][k])
    # the same config again: refused, not silently diverging again
    stamp = (out / "checkpoint.pt").stat().st_mtime_ns
    assert main(["morph", str(cfg), "--out", str(out)]) == 2
    assert "this run diverged" in capsys.readouterr().err
    assert (out / "checkpoint.pt").stat().st_mtime_ns == stamp
    # a changed config starts cleanly in the same folder, without --force
    good = write(tmp_path / "tiny.yaml", TINY)
    assert main(["morph", str(good), "--out", str(out)]) == 0
    assert "replacing a run that diverged" in capsys.readouterr().err
    assert load_checkpoint(out / "checkpoint.pt")["stop_reason"] == "completed"


# ---------------------------------------------------------------------------------------- hostile files
class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _evil_files(tmp_path: Path, marker: Path) -> dict[str, Path]:
    files = {}
    files["pickle"] = tmp_path / "evil_pickle.pt"
    with open(files["pickle"], "wb") as f:
        pickle.dump({"format": "efis_nb.training.checkpoint", "x": _Payload(marker)}, f)
    files["torch"] = tmp_path / "evil_torch.pt"
    torch.save({"format": "efis_nb.SirenSDF/v1", "x": _Payload(marker)}, files["torch"])
    files["yaml"] = tmp_path / "evil.yaml"
    files["yaml"].write_text(f"source: !!python/object/apply:os.system ['touch {marker}']\ntarget: disc\n")
    return files


def test_hostile_pickles_and_yaml_never_run(tmp_path, capsys):
    from efis_nb.surfaces import fitting, shapes, siren
    from efis_nb.training.settings import train_config
    from efis_nb.training.trainer import Trainer

    marker = tmp_path / "PWNED"
    evil = _evil_files(tmp_path, marker)
    pickle.loads(pickle.dumps(_Payload(marker)))   # unpickled unsafely, the payload does run
    assert marker.exists()
    marker.unlink()
    for kind in ("pickle", "torch"):
        p = evil[kind]
        # torch's weights-only unpickler warns that a plain pickle (protocol 4) is not its own format,
        # then refuses it: the warning is expected, and says nothing ran
        expected = pytest.warns(UserWarning, match="pickle protocol 4") if kind == "pickle" else contextlib.nullcontext()
        with expected:
            for load in (load_checkpoint, load_flow, siren.load_siren):
                with pytest.raises(ValueError):
                    load(p)
            model = torch.nn.Linear(2, 1)
            with pytest.raises(ValueError):
                Trainer(model, lambda m, s, g: (m(torch.zeros(1, 2)).sum(), {}), train_config("ci")).resume(p)
            prepared = tmp_path / f"prepared_{kind}"
            prepared.mkdir()
            trimesh.creation.icosphere(subdivisions=1).export(prepared / "mesh.ply")
            (prepared / "sdf.pt").write_bytes(p.read_bytes())
            with pytest.raises(ValueError):
                shapes.load_prepared(prepared)
            with pytest.raises(ValueError):
                fitting.load_sdf(p)                      # the fit cache's (and a run's sdf_*.pt) loader
    for load in (load_run_config, read_yaml):
        with pytest.raises((ValueError, yaml.YAMLError)):
            load(evil["yaml"])
    # through the command line: a config, a run folder's config.yaml, its checkpoint, reconstruct
    assert main(["morph", str(evil["yaml"]), "--out", str(tmp_path / "o1")]) == 2
    run_dir = tmp_path / "run"
    rc = load_run_config(write(tmp_path / "tiny.yaml", TINY))
    with folder.RunFolder(run_dir) as run:
        save_run_config(rc.resolved(), run.claim("config.yaml"))
        (run.claim("checkpoint.pt")).write_bytes(evil["torch"].read_bytes())
    assert main(["morph", str(tmp_path / "tiny.yaml"), "--out", str(run_dir)]) == 2
    assert "not an efis_nb checkpoint" in capsys.readouterr().err
    assert main(["reconstruct", str(run_dir)]) == 2
    (run_dir / "config.yaml").write_text(evil["yaml"].read_text())
    assert main(["morph", str(tmp_path / "tiny.yaml"), "--out", str(run_dir)]) == 2
    assert "is not a valid run config" in capsys.readouterr().err
    assert main(["reconstruct", str(run_dir)]) == 2
    assert not marker.exists()


# ---------------------------------------------------------------------------------------- paths
@pytest.mark.parametrize("name", ["../../escaped", "ABSOLUTE", "a/b", "..", ".hidden", " ", "x\0y"])
def test_unsafe_run_names_are_refused(tmp_path, monkeypatch, capsys, name):
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    name = str(tmp_path / "absolute_run") if name == "ABSOLUTE" else name
    cfg = write(work / "c.yaml", {**TINY, "name": name})
    before = sorted(p for p in tmp_path.rglob("*"))
    assert main(["morph", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "efis-nb: error:" in err and "must be a single file name" in err
    assert sorted(p for p in tmp_path.rglob("*")) == before


def test_prepare_refuses_unsafe_names(tmp_path):
    sys.path.insert(0, str(ROOT / "data_scripts"))
    import prepare
    src = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=1).export(src)
    out = tmp_path / "deep" / "out"
    for name in ("../../x", "", "/abs", "a/b"):
        with pytest.raises(ValueError, match="must be a single file name"):
            prepare.main(["mesh", str(src), "--name", name, "--out", str(out)])
        with pytest.raises(ValueError, match="must be a single file name"):
            prepare.main(["mesh", str(src), "--name", "ok", "--pair", str(src), "--pair-name", name,
                          "--out", str(out)])
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["ball.ply"]


def test_force_deletes_only_our_files_never_through_links(tmp_path, capsys):
    cfg = write(tmp_path / "tiny.yaml", TINY)
    out = tmp_path / "run"
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    manifest = json.loads((out / folder.MANIFEST).read_text())["files"]
    assert {"config.yaml", "checkpoint.pt", "metrics.json", "meshes/", "meshes/forw_t0.00.ply"} <= set(manifest)
    # a crafted manifest cannot point outside the folder
    victims = [tmp_path / "victim.txt", tmp_path / "victim2.txt"]
    for v in victims:
        v.write_text("keep me")
    data = json.loads((out / folder.MANIFEST).read_text())
    data["files"] += ["../victim.txt", str(victims[1]), "meshes/../../victim.txt"]
    (out / folder.MANIFEST).write_text(json.dumps(data))
    # a user's files beside ours and inside our meshes/: kept by --force
    (out / "notes.txt").write_text("mine")
    (out / "meshes" / "mine.ply").write_text("mine too")
    assert main(["morph", str(cfg), "--out", str(out), "--force"]) == 0
    assert (out / "notes.txt").read_text() == "mine" and (out / "meshes" / "mine.ply").read_text() == "mine too"
    assert all(v.read_text() == "keep me" for v in victims)
    assert (out / "meshes" / "forw_t1.00.ply").is_file()
    # meshes/ replaced by a link to a folder elsewhere that holds files named like ours: never followed
    elsewhere = tmp_path / "elsewhere"
    (out / "meshes").rename(elsewhere)
    (out / "meshes").symlink_to(elsewhere, target_is_directory=True)
    listing = {p.name: p.read_bytes() for p in elsewhere.iterdir()}
    capsys.readouterr()
    assert main(["morph", str(cfg), "--out", str(out), "--force"]) == 2
    assert "is a symbolic link" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in elsewhere.iterdir()} == listing
    assert (out / "meshes").is_symlink() and (out / "notes.txt").read_text() == "mine"
    assert (out / "checkpoint.pt").is_file()          # refused before deleting anything
    # a folder that is not a run: --force writes beside a user's files, but never over one of them
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "metrics.json").write_text("{\"mine\": 1}")
    (busy / "notes.txt").write_text("mine")
    assert main(["morph", str(cfg), "--out", str(busy)]) == 2
    assert "not an efis_nb run folder" in capsys.readouterr().err
    assert main(["morph", str(cfg), "--out", str(busy), "--force"]) == 2
    assert "metrics.json exists and was not written by an efis_nb run" in capsys.readouterr().err
    assert sorted(p.name for p in busy.iterdir()) == ["metrics.json", "notes.txt"]
    (busy / "metrics.json").unlink()
    assert main(["morph", str(cfg), "--out", str(busy), "--force"]) == 0
    assert (busy / "notes.txt").read_text() == "mine" and (busy / "checkpoint.pt").is_file()


def test_orphan_tmp_files_are_cleaned_and_a_deleted_meshes_folder_is_remade(tmp_path, capsys):
    cfg = write(tmp_path / "tiny.yaml", TINY)
    out = tmp_path / "run"
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    orphans = [out / ".checkpoint.pt.k1ll3d.tmp", out / f".{folder.MANIFEST}.x.tmp"]
    for p in orphans:
        p.write_bytes(b"half")
    (out / ".my_editor.tmp").write_text("mine")
    import shutil
    shutil.rmtree(out / "meshes")
    capsys.readouterr()
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    assert "meshing it again" in capsys.readouterr().out
    assert sorted(p.name for p in (out / "meshes").iterdir()) == ["forw_t0.00.ply", "forw_t1.00.ply"]
    assert not any(p.exists() for p in orphans) and (out / ".my_editor.tmp").read_text() == "mine"
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    assert "this run is complete; nothing to do" in capsys.readouterr().out


@pytest.mark.parametrize("garble", [b"{\"steps\": 12, \"E_inv", b"", b"\xff\xfe\x00garbage", b"[1, 2]"])
def test_a_garbled_metrics_json_is_rewritten_not_kept(tmp_path, capsys, garble):
    cfg = write(tmp_path / "tiny.yaml", TINY)
    out = tmp_path / "run"
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    good = json.loads((out / "metrics.json").read_text())
    (out / "metrics.json").write_bytes(garble)
    capsys.readouterr()
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "meshing it again" in said and "nothing to do" not in said
    again = json.loads((out / "metrics.json").read_text())
    assert again.keys() == good.keys() and again["steps"] == good["steps"]
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    assert "this run is complete; nothing to do" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------- expected errors
def _open_box(path: Path) -> Path:
    m = trimesh.creation.box()
    trimesh.Trimesh(m.vertices, m.faces[:-2]).export(path)
    return path


def _nan_box(path: Path) -> Path:
    m = trimesh.creation.box()
    v = np.asarray(m.vertices).copy()
    v[0, 0] = np.nan
    path.write_text("OFF\n" + f"{len(v)} {len(m.faces)} 0\n" + "".join(f"{a} {b} {c}\n" for a, b, c in v)
                    + "".join(f"3 {a} {b} {c}\n" for a, b, c in m.faces))
    return path


@pytest.mark.parametrize("mesh, pattern", [
    (_open_box, "is not watertight"),
    (_nan_box, "NaN"),
    (lambda p: (p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nend_header\n\x00\x01"), p)[1],
     "could not read|holds no triangles"),
])
def test_refused_meshes_are_one_line_and_leave_no_folder(tmp_path, capsys, mesh, pattern):
    ext = ".off" if mesh is _nan_box else ".ply"
    path = mesh(tmp_path / f"m{ext}")
    cfg = write(tmp_path / "m.yaml", {**TINY, "source": "sphere", "target": path.name,
                                      "reconstruction": {"res": 16}})
    assert main(["morph", str(cfg), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("efis-nb: error: ") and "\n" not in err
    import re
    assert re.search(pattern, err), err
    assert not (tmp_path / "run").exists()
    with pytest.raises(ValueError):
        main(["morph", str(cfg), "--out", str(tmp_path / "run"), "--debug"])   # the traceback on demand


def test_opt_in_repair_reaches_the_cli_checks(tmp_path, monkeypatch, capsys):
    """A mesh with a hole and ``sdf: {repair: fill_holes}`` is repaired before it is checked, not refused
    as not watertight by an earlier check of the raw file."""
    import efis_nb.morphing.task

    def stop(*args, **kwargs):
        raise ValueError("stop here: the shapes passed their checks")
    monkeypatch.setattr(efis_nb.morphing.task, "build_morph_trainer", stop)
    path = _open_box(tmp_path / "holed.ply")
    base = {**TINY, "source": "sphere", "target": path.name, "reconstruction": {"res": 16}}
    cfg = write(tmp_path / "m.yaml", base)
    assert main(["morph", str(cfg), "--out", str(tmp_path / "run")]) == 2
    assert "is not watertight" in capsys.readouterr().err
    cfg = write(tmp_path / "m.yaml", {**base, "sdf": {"repair": "fill_holes"}})
    assert main(["morph", str(cfg), "--out", str(tmp_path / "run")]) == 2
    assert "stop here: the shapes passed their checks" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_run_failing_before_training_leaves_nothing(tmp_path, monkeypatch, capsys):
    import efis_nb.morphing.task

    def broken(*args, **kwargs):
        raise ValueError("the SIREN fit could not start (a stand-in for any failure before training)")
    monkeypatch.setattr(efis_nb.morphing.task, "build_morph_trainer", broken)
    cfg = write(tmp_path / "tiny.yaml", TINY)
    assert main(["morph", str(cfg), "--out", str(tmp_path / "new" / "run")]) == 2
    assert "could not start" in capsys.readouterr().err
    assert not (tmp_path / "new" / "run").exists()
    kept = tmp_path / "kept"              # a folder the user made stays, empty as it was
    kept.mkdir()
    assert main(["morph", str(cfg), "--out", str(kept)]) == 2
    assert kept.is_dir() and list(kept.iterdir()) == []
    monkeypatch.undo()
    assert main(["morph", str(cfg), "--out", str(kept)]) == 0   # the fixed rerun needs no --force


def test_damaged_run_files_and_bad_arguments_are_one_line_errors(tmp_path, capsys):
    cfg = write(tmp_path / "tiny.yaml", TINY)
    out = tmp_path / "run"
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    capsys.readouterr()
    listing = sorted(p.name for p in out.rglob("*"))
    for args, pattern in [(["--res", "0"], "res must be an int >= 8, got 0"),
                          (["--times", "2"], r"reconstruction.times must hold numbers in \[0, 1\], got 2"),
                          (["--bound", "inf"], "reconstruction.bound must be a positive finite number, got inf"),
                          (["--res", "100000"], "GiB .* --allow-large-grid")]:
        assert main(["reconstruct", str(out), *args]) == 2
        err = capsys.readouterr().err.strip()
        import re
        assert err.startswith("efis-nb: error: ") and "\n" not in err and re.search(pattern, err), err
    assert sorted(p.name for p in out.rglob("*")) == listing      # refused before writing anything
    data = (out / "checkpoint.pt").read_bytes()
    (out / "checkpoint.pt").write_bytes(data[: len(data) // 2])            # truncated
    (out / "metrics.json").unlink()
    assert main(["morph", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "not an efis_nb checkpoint" in err and "--force" in err and "\n" not in err.strip()
    (out / "config.yaml").write_text("train: {steps: [unclosed\n")                # invalid YAML
    assert main(["morph", str(cfg), "--out", str(out)]) == 2
    assert "is not a valid run config" in capsys.readouterr().err
    assert main(["morph", str(cfg), "--out", str(out), "--force"]) == 0


def test_a_large_grid_is_refused_before_training(tmp_path, capsys):
    cfg = write(tmp_path / "big.yaml", {**TINY, "source": "sphere", "target": "torus",
                                        "reconstruction": {"res": 20000}})
    assert main(["morph", str(cfg), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "needs about" in err and "GiB" in err and "--allow-large-grid" in err
    assert not (tmp_path / "run").exists()
    assert folder.grid_memory_bytes(1200, 3) == 16 * 1200 ** 3


def test_written_files_follow_the_umask(tmp_path):
    from efis_nb.util.atomic import atomic_write
    old = os.umask(0o022)
    try:
        p = atomic_write(tmp_path / "a.txt", lambda f: f.write("x"), binary=False)
        assert p.stat().st_mode & 0o777 == 0o644
        os.umask(0o027)
        p = atomic_write(tmp_path / "b.bin", lambda f: f.write(b"x"))
        assert p.stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(old)


def test_safe_name():
    for ok in ("sphere_to_box", "run 2", "a.b-c+d", "é"):
        assert folder.safe_name(ok) == ok
    for bad in ("", ".", "..", "../x", "/x", "a/b", "a\\b", ".x", "-x", " x", "x ", None, 3):
        with pytest.raises(ValueError, match="must be a single file name"):
            folder.safe_name(bad)


def test_prepare_fetch_without_sha256_prints_the_hash_to_pin(tmp_path, monkeypatch, capsys):
    import hashlib
    import shutil

    import pooch
    sys.path.insert(0, str(ROOT / "data_scripts"))
    import prepare
    src = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=1).export(src)
    got = {}

    def retrieve(url, known_hash, path, progressbar):   # pooch's download, from a local file (no internet)
        got["known_hash"] = known_hash
        Path(path).mkdir(parents=True, exist_ok=True)
        return shutil.copy(src, Path(path) / "ball.ply")
    monkeypatch.setattr(pooch, "retrieve", retrieve)
    monkeypatch.setattr(prepare, "cmd_mesh", lambda args: got.setdefault("input", args.input))
    prepare.main(["fetch", "https://example.invalid/ball.ply", "--name", "ball", "--cache", str(tmp_path / "dl")])
    digest = hashlib.sha256(src.read_bytes()).hexdigest()
    err = capsys.readouterr().err
    assert got["known_hash"] is None and f"sha256 {digest}" in err and f"--sha256 {digest}" in err
    prepare.main(["fetch", "https://example.invalid/ball.ply", "--name", "ball", "--cache", str(tmp_path / "dl"),
                  "--sha256", digest])
    assert got["known_hash"] == f"sha256:{digest}" and "--sha256" not in capsys.readouterr().err
    with pytest.raises(ValueError, match="must be a single file name"):
        prepare.main(["fetch", "https://example.invalid/ball.ply", "--name", "../x"])


def test_a_mesh_run_checks_its_pair_once_and_reconstruct_never_refits(tmp_path, monkeypatch, capsys):
    """`morph` checks the pair once, before the run folder exists; `reconstruct` meshes with the run's own
    sdf_*.pt even after the fit cache was cleared, and rewrites nothing of it."""
    import shutil

    import efis_nb.surfaces.fitting
    import efis_nb.surfaces.shapes
    monkeypatch.setenv("EFIS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("EFIS_PROGRESS", "0")
    trimesh.creation.box(extents=(1.2, 0.9, 0.7)).export(tmp_path / "box.ply")
    calls, check_pair = [], efis_nb.surfaces.shapes.check_pair

    def counted(*args, **kwargs):
        calls.append(Path.cwd())
        return check_pair(*args, **kwargs)
    monkeypatch.setattr(efis_nb.surfaces.shapes, "check_pair", counted)
    cfg = write(tmp_path / "m.yaml", {**TINY, "source": "sphere", "target": "box.ply",
                                      "train": {**TINY["train"], "steps": 4}, "sdf": {"res": 40, "check_res": 32},
                                      "reconstruction": {**TINY["reconstruction"], "topology_refine": 1}})
    run_dir = tmp_path / "run"
    assert main(["morph", str(cfg), "--out", str(run_dir)]) == 0
    assert len(calls) == 1                                           # once, before the folder was made
    topo = json.loads((run_dir / "metrics.json").read_text())["topology"]["forw"]
    assert [f["res"] for f in topo] == [31, 31] and all(f["components_checked"] == 1 for f in topo)
    sdf = run_dir / "sdf_target.pt"
    saved, stamp = sdf.read_bytes(), sdf.stat().st_mtime_ns
    before = trimesh.load(run_dir / "meshes" / "forw_t1.00.ply", process=False)
    shutil.rmtree(tmp_path / "cache")

    def no_fit(*args, **kwargs):
        raise AssertionError("reconstruct refitted the SDF")
    monkeypatch.setattr(efis_nb.surfaces.fitting, "fit_mesh_sdf", no_fit)
    assert main(["reconstruct", str(run_dir)]) == 0
    assert sdf.read_bytes() == saved and sdf.stat().st_mtime_ns == stamp and not (tmp_path / "cache").exists()
    after = trimesh.load(run_dir / "meshes" / "forw_t1.00.ply", process=False)
    assert np.array_equal(after.vertices, before.vertices)           # the same implicit as the run's own
    sdf.unlink()
    assert main(["reconstruct", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("efis-nb: error: ") and "sdf_target.pt is missing: the run's fitted SDF" in err


def test_a_mesh_morph_reads_and_checks_each_mesh_file_once(tmp_path, monkeypatch):
    """`python -m efis_nb morph` with two mesh files: each is read from disk (trimesh.load) and checked
    (mesh_io.check_mesh under its path) once, though the pair check, both fits and the meshing use it."""
    import collections

    from efis_nb.surfaces import mesh_io
    monkeypatch.setenv("EFIS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("EFIS_PROGRESS", "0")
    monkeypatch.chdir(tmp_path)
    trimesh.creation.icosphere(subdivisions=2, radius=0.6).export(tmp_path / "ball.ply")
    trimesh.creation.box(extents=(1.2, 0.9, 0.7)).export(tmp_path / "box.ply")
    reads, checks = collections.Counter(), collections.Counter()
    load, check = trimesh.load, mesh_io.check_mesh

    def counted_load(path, *args, **kwargs):
        reads[Path(path).name] += 1
        return load(path, *args, **kwargs)

    def counted_check(mesh, name="mesh"):
        checks[Path(name).name] += 1
        return check(mesh, name=name)
    monkeypatch.setattr(trimesh, "load", counted_load)
    monkeypatch.setattr(mesh_io, "check_mesh", counted_check)
    cfg = write(tmp_path / "m.yaml", {**TINY, "source": "ball.ply", "target": "box.ply",
                                      "train": {**TINY["train"], "steps": 4}, "sdf": {"res": 40, "check_res": 32},
                                      "reconstruction": {**TINY["reconstruction"], "modes": ["forw"]}})
    assert main(["morph", str(cfg), "--out", str(tmp_path / "run")]) == 0
    assert reads["ball.ply"] == 1 and reads["box.ply"] == 1, reads
    assert checks["ball.ply"] == 1 and checks["box.ply"] == 1, checks
    fit = json.loads((tmp_path / "run" / "metrics.json").read_text())["sdf_fit"]
    assert fit["source"]["topology_ok"] and fit["target"]["topology_ok"]   # fitted, with the mesh's topology
    assert fit["source"]["mesh_topology"] == {"components": 1, "genus": [0]}


# ---------------------------------------------------------------------------------------- environment switches
def _cli(args, cwd, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "efis_nb", *args], cwd=cwd, env={**cli_env(), **env},
                          capture_output=True, text=True)


@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch without CUDA")
def test_efis_device_cuda_without_cuda_is_one_line_and_exit_2(tmp_path):
    cfg = write(tmp_path / "tiny.yaml", TINY)
    out = tmp_path / "run"
    r = _cli(["morph", str(cfg), "--out", str(out)], tmp_path, EFIS_DEVICE="cuda")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("efis-nb: error: EFIS_DEVICE: asked for 'cuda'") and "available here: cpu" in lines[0]
    assert not out.exists()
    # in a config, and in the library: the same check, when the device is chosen
    cfg2 = write(tmp_path / "tiny2.yaml", {**TINY, "train": {**TINY["train"], "device": "cuda:0"}})
    r = _cli(["morph", str(cfg2), "--out", str(out)], tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "train.device" in r.stderr
    assert not out.exists()
    from efis_nb.util.device import check_device
    with pytest.raises(ValueError, match="expected a device such as"):
        check_device("gpu please")
    assert check_device("cpu") == torch.device("cpu")


@pytest.mark.slow
def test_an_unknown_efis_preset_is_an_error_even_when_the_config_names_one(tmp_path, monkeypatch):
    from efis_nb.util.device import env_preset
    cfg = write(tmp_path / "tiny.yaml", TINY)          # names preset: ci
    out = tmp_path / "run"
    for args in (["morph", str(cfg), "--out", str(out)], ["morph", str(cfg), "--out", str(out), "--preset", "ci"],
                 ["reconstruct", str(out)]):
        r = _cli(args, tmp_path, EFIS_PRESET="bogus")
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.strip().splitlines() == ["efis-nb: error: EFIS_PRESET: expected one of ci, laptop, paper, "
                                                 "given 'bogus'"]
        assert not out.exists()
    monkeypatch.setenv("EFIS_PRESET", "bogus")
    with pytest.raises(ValueError, match="EFIS_PRESET: expected one of ci, laptop, paper, given 'bogus'"):
        env_preset("laptop")
    monkeypatch.setenv("EFIS_PRESET", " Paper ")
    assert env_preset() == "paper"
    monkeypatch.delenv("EFIS_PRESET")
    assert env_preset("ci") == "ci"


def test_unbounded_work_is_refused_unless_allowed(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("EFIS_ALLOW_LARGE", raising=False)
    out = tmp_path / "run"
    cases = [({**TINY, "train": {**TINY["train"], "steps": 10**11}}, "TrainConfig.steps must be at most 1_000_000"),
             ({**TINY, "train": {**TINY["train"], "batch_size": 10**8}}, "TrainConfig.batch_size must be at most"),
             ({**TINY, "reconstruction": {**TINY["reconstruction"], "times": [0.5] * 1001}},
              "reconstruction.times: expected at most 1000 times")]
    for i, (data, match) in enumerate(cases):
        cfg = write(tmp_path / f"big{i}.yaml", data)
        capsys.readouterr()
        assert main(["morph", str(cfg), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and match in err and "EFIS_ALLOW_LARGE=1" in err, err
        assert not out.exists()
    monkeypatch.setenv("EFIS_ALLOW_LARGE", "1")       # the override: the configs are valid (not trained here)
    for i, _ in enumerate(cases):
        load_run_config(tmp_path / f"big{i}.yaml")


def test_messages_say_what_is_wrong(tmp_path, capsys):
    import errno

    from efis_nb.util.atomic import atomic_write
    cfg = write(tmp_path / "tiny.yaml", TINY)
    out = tmp_path / "run"
    assert main(["morph", str(cfg), "--out", str(out)]) == 0
    # a checkpoint whose weights are NaN: said so, not "Sphere: expected points without NaN"
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    for key in ("model_state", "best_state"):
        k = next(iter(ck[key]))
        ck[key][k] = torch.full_like(ck[key][k], float("nan"))
    torch.save(ck, out / "checkpoint.pt")
    capsys.readouterr()
    assert main(["reconstruct", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "weights hold NaN or infinite values" in err and "checkpoint.pt" in err, err
    # a folder or a fifo given as a mesh
    (tmp_path / "adir.ply").mkdir()
    os.mkfifo(tmp_path / "fifo.ply")
    for mesh, said in (("adir.ply", "is a folder; expected a mesh file"),
                       ("fifo.ply", "is not a regular file (a fifo, socket or device)")):
        c = write(tmp_path / f"m_{mesh}.yaml", {**TINY, "dim": 3, "source": "sphere", "target": mesh})
        assert main(["morph", str(c), "--out", str(tmp_path / "m")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and said in err and "not found" not in err, err
        assert not (tmp_path / "m").exists()
    # a binary config names its file
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    assert main(["morph", str(binary)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(binary) in err and "expected a YAML text file" in err, err
    # a full disk names the file being written, and leaves the file before it as it was
    target = tmp_path / "kept.json"
    target.write_text("old")

    def full(f):
        f.write(b"partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OSError, match="No space left on device; could not write") as info:
        atomic_write(target, full)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.glob(".kept*")) == []
