"""Collections on Dask distributed: independent run folders, a refused shape, a killed worker resumed."""
import json
import os
import signal
import threading
import time

import pytest
import torch
import yaml

from efis_nb.runs import collection
from efis_nb.runs.cli import main

distributed = pytest.importorskip("distributed")


@pytest.fixture(autouse=True)
def _keep_global_rng():
    """Loading flows initialises networks from torch's global RNG: leave it as it was for later modules
    (some tests build unseeded flows, so their weights depend on what ran before)."""
    with torch.random.fork_rng(devices=[]):
        yield

CFG = {
    "name": "tiny",
    "canonical": "sphere",
    "shapes": ["rounded_box", "torus", "blob"],      # torus: genus 1, refused against the sphere
    "preset": "ci",
    # checkpoints every 4 steps, so the killed task has one to resume from
    "train": {"steps": 24, "checkpoint_every": 4},
    "reconstruction": {"times": [0.0, 1.0], "res": 16, "modes": ["forw", "backw"]},
}


def _kill_when_checkpointed(client, run_dir, name, done: dict):
    """Kill (SIGKILL) the worker processing task ``name`` once its run folder has a checkpoint."""
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and "pid" not in done:
        if (run_dir / "checkpoint.pt").is_file():
            for addr, keys in client.processing().items():
                if any(name in str(k) for k in keys):
                    pid = client.run(os.getpid, workers=[addr])[addr]
                    os.kill(pid, signal.SIGKILL)
                    done["pid"] = pid
                    return
        time.sleep(0.05)


@pytest.mark.slow
def test_collection_on_a_local_cluster_with_a_bad_shape_and_a_killed_worker(tmp_path, capsys):
    cfg_file = tmp_path / "tiny.yaml"
    cfg_file.write_text(yaml.safe_dump(CFG))
    out = tmp_path / "out"
    cluster = collection.local_cluster(2)
    client = distributed.Client(cluster)
    killed = {}
    try:
        killer = threading.Thread(target=_kill_when_checkpointed,
                                  args=(client, out / "sphere_to_blob", "sphere_to_blob", killed), daemon=True)
        killer.start()
        index = collection.run_collection(cfg_file, out, client=client, progress=False)
        killer.join(timeout=5)
    finally:
        client.close()
        cluster.close()
    tasks = {t["target"]: t for t in index["tasks"]}
    assert [t["target"] for t in index["tasks"]] == CFG["shapes"]
    # the bad shape is refused cleanly: no run folder, a message that says why, the others went on
    assert tasks["torus"]["state"] == "refused" and "genus" in tasks["torus"]["error"]
    assert tasks["torus"]["run"] is None and not (out / "sphere_to_torus").exists()
    assert index["failed"] == ["sphere_to_torus"] and index["pending"] == []
    # the killed worker's task was rescheduled and resumed from its checkpoint in another process
    assert "pid" in killed, "the test did not manage to kill the worker mid-task"
    blob = tasks["blob"]
    assert blob["state"] == "done" and blob["resumed_from_step"] is not None and blob["resumed_from_step"] > 0
    assert blob["worker_pid"] != killed["pid"]
    for name in ("rounded_box", "blob"):
        t = tasks[name]
        assert t["state"] == "done" and t["metrics"]["steps"] == CFG["train"]["steps"]
        assert (out / t["run"] / "checkpoint.pt").is_file() and (out / t["run"] / "metrics.json").is_file()
    # the index on disk is the one returned, and it loads
    on_disk = json.loads((out / collection.INDEX).read_text())
    assert on_disk["tasks"] == json.loads(json.dumps(index["tasks"], default=str))
    col = collection.load_collection(out)
    assert col.names == ["rounded_box", "blob"]
    field = col.field("rounded_box", "blob", mode="meanw")
    x = torch.rand(20, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    assert torch.equal(field(x, 0.0), col.shape("rounded_box").implicit(x))   # S_a exactly at t = 0
    with pytest.raises(ValueError, match="not trained"):
        col.flow("torus")
    assert "2 of 3 flows done" in capsys.readouterr().out
    # reconstruct reads the index: every done flow re-meshed
    assert main(["reconstruct", str(out / collection.INDEX), "--times", "0.5", "--modes", "forw", "--res", "12"]) == 0
    assert (out / "sphere_to_blob" / "meshes" / "forw_t0.50.ply").is_file()


def test_collection_config_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"canonical": "sphere", "shapes": "blob"}))
    assert main(["collection", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("efis-nb: error: ") and "shapes must be a non-empty list" in err and err.count("\n") == 1
    bad.write_text(yaml.safe_dump({"canonical": "sphere", "shapes": ["blob"], "colour": 1}))
    assert main(["collection", str(bad)]) == 2
    assert "unknown key(s) ['colour']" in capsys.readouterr().err
    assert main(["collection", str(tmp_path / "missing.yaml")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["collection", str(bad), "--workers", "0"]) == 2
    # a shape whose run config is invalid (unknown name) is refused when the tasks are built, not fatal
    cc = collection.load_collection_config({"canonical": "sphere", "shapes": ["blob", "no_such_shape"]})
    assert list(cc.tasks) == ["sphere_to_blob"] and "no_such_shape" in cc.refused["sphere_to_no_such_shape"]
    with pytest.raises(ValueError, match="same run folder name"):
        collection.load_collection_config({"canonical": "sphere", "shapes": ["blob", "blob"]})
    # every flow starts from the canonical shape in one pose: never turned per target (train.align)
    with pytest.raises(ValueError, match="train.align must be 'none' in a collection"):
        collection.load_collection_config({"canonical": "sphere", "shapes": ["blob"],
                                           "train": {"align": "principal_axes"}})
    cc = collection.load_collection_config({"canonical": "sphere", "shapes": ["blob"],
                                            "train": {"steps": 5, "align": "none"}})
    assert list(cc.tasks) == ["sphere_to_blob"]


def test_shipped_collection_configs_validate():
    from pathlib import Path
    files = sorted((Path(__file__).resolve().parents[1] / "configs" / "collections").glob("*.yaml"))
    assert files
    for f in files:
        cc = collection.load_collection_config(f)
        assert cc.tasks and not cc.refused, (f, cc.refused)


@pytest.mark.slow
def test_collection_with_vertex_landmarks_refuses_a_shape_without_correspondence(tmp_path):
    """Figs. 16-17: the landmarks block is shared by every flow; 1% of the canonical's vertices pair with the
    same vertices of each pose, and a shape whose mesh does not correspond is refused, the others go on."""
    cfg = {"canonical": "figure_t_pose", "shapes": ["figure_walk", "blob"], "preset": "ci",
           "train": {"steps": 3}, "landmarks": {"vertices": "fps", "fraction": 0.01},
           "reconstruction": {"times": [1.0], "res": 16, "modes": ["forw"]}}
    index = collection.run_collection(cfg, tmp_path / "poses", workers=1)
    states = {t["target"]: t for t in index["tasks"]}
    assert states["figure_walk"]["state"] == "done", states["figure_walk"]["error"]
    assert states["blob"]["state"] == "refused" and "correspond vertex by vertex" in states["blob"]["error"]
    assert not (tmp_path / "poses" / "figure_t_pose_to_blob").exists()       # no half-made folder
    run = yaml.safe_load((tmp_path / "poses" / "figure_t_pose_to_figure_walk" / "config.yaml").read_text())
    assert run["landmarks"]["vertices"] == "fps" and run["landmarks"]["fraction"] == 0.01
    metrics = json.loads((tmp_path / "poses" / "figure_t_pose_to_figure_walk" / "metrics.json").read_text())
    n = len(collection.load_collection(tmp_path / "poses").shape("figure_walk").mesh.vertices)
    lm = metrics["landmarks"]
    assert lm["train"]["pairs"] == round(0.01 * n) and lm["train"]["pairs"] + lm["held_out"]["pairs"] == n, (n, lm)


@pytest.mark.parametrize("run", ["../outside", "/etc", "a/../../b", "..", ".hidden", "", 7])
def test_index_run_paths_outside_the_collection_are_refused(tmp_path, capsys, run):
    col = tmp_path / "col"
    col.mkdir()
    (tmp_path / "outside").mkdir()                  # a real folder next to the collection
    ok = {"name": "a", "target": "blob", "source": "sphere", "run": "sphere_to_blob", "state": "done",
          "error": None}
    index = {"format": "efis_nb.runs.collection", "version": 1, "name": "col", "canonical": "sphere",
             "tasks": [ok, {**ok, "target": "torus", "run": run}], "failed": []}
    (col / "index.json").write_text(json.dumps(index))
    with pytest.raises(ValueError, match=r"task 1 \('torus'\): run .*must be a single file name"):
        collection.load_collection(col)
    assert main(["reconstruct", str(col / "index.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "must be a single file name" in err
    # a safe name, and a run of None (a refused shape), load
    index["tasks"][1]["run"] = None
    (col / "index.json").write_text(json.dumps(index))
    with pytest.raises(ValueError, match="expected the run folder of a done flow"):
        collection.load_collection(col)
    index["tasks"][1].update(state="refused", error="RunError: genus differs")
    (col / "index.json").write_text(json.dumps(index))
    assert collection.load_collection(col).names == ["blob"]


def _wait_for(paths, proc, seconds=300):
    """The first of ``paths`` to appear while ``proc`` runs."""
    deadline = time.monotonic() + seconds
    while not any(p.is_file() for p in paths):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"none of {paths} appeared"
        time.sleep(0.05)
    return next(p for p in paths if p.is_file())


@pytest.mark.slow
def test_collection_stops_cleanly_on_sigterm_is_locked_and_resumes(tmp_path, capsys):
    """SIGTERM of the driver (a real process): the running flow saves its checkpoint, the queued ones do not
    start, index.json lists them all as pending (none failed), one line says how to resume, exit 143 and no
    traceback or engine noise; a second driver on the same folder meanwhile gets the lock error; the same
    command then resumes the stopped flow from its step and completes the collection."""
    import subprocess
    import sys

    from tests._cli import cli_env
    cfg = {"name": "stop", "canonical": "sphere", "shapes": ["rounded_box", "blob"], "preset": "ci",
           "train": {"steps": 100, "checkpoint_every": 10, "stop_dirichlet": None},
           "reconstruction": {"times": [0.0, 1.0], "res": 16, "modes": ["forw"]}}
    cfg_file = tmp_path / "stop.yaml"
    cfg_file.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "efis_nb", "collection", str(cfg_file), "--out", str(out), "--workers", "1"]
    env = {**cli_env(), "OMP_NUM_THREADS": "1"}
    driver = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = _wait_for([out / f"sphere_to_{s}" / "checkpoint.pt" for s in cfg["shapes"]], driver).parent.name
        queued = next(f"sphere_to_{s}" for s in cfg["shapes"] if f"sphere_to_{s}" != first)   # one worker
        # the second driver in this process (the CLI's own main): a subprocess needs seconds to import torch,
        # in which the first flow could finish its steps on a loaded machine and leave nothing to stop
        capsys.readouterr()
        assert main(cmd[3:]) == 2
        assert capsys.readouterr().err.splitlines() == [
            f"efis-nb: error: {out} is locked by pid {driver.pid}, another efis_nb process working in this "
            "collection folder; wait for it to finish (or stop it), or choose another --out"]
        driver.send_signal(signal.SIGTERM)
        stdout, stderr = driver.communicate(timeout=200)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert driver.returncode == 143, (stdout, stderr)
    for noise in ("Traceback", "leaked semaphore", "distributed.", "Nanny", "WARNING"):
        assert noise not in stderr, stderr
    assert stderr.strip().splitlines()[-1] == ("stop: stopping on SIGTERM: the running flows save their checkpoints "
                                               "(at most 120 s; a second signal stops at once)")
    lines = stdout.strip().splitlines()
    assert lines[-1] == (f"stop: stopped by SIGTERM: 0 of 2 flows done, 2 pending; run the same command to resume "
                         f"(index {out / collection.INDEX})")
    index = json.loads((out / collection.INDEX).read_text())
    assert index["failed"] == [] and index["pending"] == [f"sphere_to_{s}" for s in cfg["shapes"]]
    tasks = {t["name"]: t for t in index["tasks"]}
    stopped = tasks[first]["stopped_at_step"]
    assert 10 <= stopped < 100, tasks[first]
    assert f"stop: {first}: pending (stopped at step {stopped}, checkpoint saved)" in lines
    assert f"stop: {queued}: pending (not started)" in lines
    assert not (out / queued).exists() and not (out / collection.STOP_FILE).exists()
    assert not (out / ".efis_nb.lock").exists()
    # the same command resumes: the stopped flow from its step, the others from the start
    again = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again
    index = json.loads((out / collection.INDEX).read_text())
    tasks = {t["name"]: t for t in index["tasks"]}
    assert index["failed"] == [] and index["pending"] == []
    assert tasks[first]["resumed_from_step"] == stopped and tasks[queued]["resumed_from_step"] is None
    assert all(t["state"] == "done" and t["metrics"]["steps"] == 100 for t in tasks.values()), tasks
