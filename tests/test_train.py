"""Tests of efis_nb.morphing.task: convergence, best weights, guard, time budget, checkpoints, exact resume."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from efis_nb.flow.efis_flow import EFISFlow
from efis_nb.morphing.task import morph
from efis_nb.surfaces import distances
from efis_nb.surfaces.implicit import Circle
from efis_nb.training.checkpoint import CHECKPOINT_FORMAT, load_checkpoint, load_flow, save_checkpoint
from efis_nb.training.settings import TRAIN_PRESETS, train_config
from efis_nb.training.trainer import Trainer, TrainingDiverged, TrainingWarning, history_arrays

G0, G1 = Circle(0.4), Circle(0.6, centre=[0.1, 0.0])
C1 = torch.tensor([0.1, 0.0], dtype=torch.float64)


def dirichlet_loss(model, step, generator, n=96):
    """Dirichlet loss Eq. (11) between two circles, S0 -> S1 at t = 1 and back."""
    dtype = next(model.parameters()).dtype
    theta = torch.rand(n, generator=generator, dtype=torch.float64) * (2 * math.pi)
    u = torch.stack([theta.cos(), theta.sin()], 1)
    x0, x1 = (0.4 * u).to(dtype), (0.6 * u + C1).to(dtype)
    d0 = G1(model(x0, 0.0, 1.0)).pow(2).mean()
    d1 = G0(model(x1, 1.0, -1.0)).pow(2).mean()
    return d0 + d1, {"D0": d0, "D1": d1}


def tiny_flow(seed=0, **kw):
    torch.manual_seed(seed)
    return EFISFlow(dim=2, preset="ci", n_layers=4, width=16, **kw)


def cfg(**kw):
    base = dict(steps=30, lr=2e-3, dtype="float64", restart_at=None, device="cpu", callback_every=5,
                # the generic trainer's mechanics: best on any improvement, no early restart, reload or stop
                best_improvement=0.0, restart_below=None, reload_factor=None, stop_dirichlet=None, min_lr=None)
    return train_config("ci", **{**base, **kw})


def eval_dirichlet(model, n=400):
    gen = torch.Generator().manual_seed(123)
    with torch.no_grad():
        return float(dirichlet_loss(model, 0, gen, n=n)[0])


# ------------------------------------------------------------------------------------------ config
def test_presets_and_overrides():
    paper = train_config("paper")
    assert (paper.steps, paper.batch_size, paper.lr, paper.weight_decay, paper.grad_clip) == \
        (45001, 20000, 5e-5, 1e-5, 1.0)
    assert (paper.restart_at, paper.restart_lr_factor, paper.flow_preset) == (0.8, 0.1, "paper")
    assert set(TRAIN_PRESETS) == {"paper", "laptop", "ci"}
    assert train_config("laptop", steps=7).steps == 7
    assert isinstance(train_config("ci", lr=1).lr, float)


def test_unknown_and_wrong_fields_are_errors():
    with pytest.raises(TypeError, match=r"unknown TrainConfig field\(s\) \['stepz'\].*valid fields.*'steps'"):
        train_config("ci", stepz=3)
    with pytest.raises(TypeError, match=r"TrainConfig.steps must be int, got '10'"):
        train_config("ci", steps="10")
    with pytest.raises(ValueError, match="unknown training preset 'fast'"):
        train_config("fast")
    with pytest.raises(ValueError, match="restart_at must be in"):
        train_config("ci", restart_at=1.5)
    with pytest.raises(ValueError, match="dtype must be one of"):
        train_config("ci", dtype="float16")


# ------------------------------------------------------------------------------------------ training
def test_training_reduces_dirichlet_and_restores_best():
    model = tiny_flow()
    before = eval_dirichlet(model)
    seen = []
    result = Trainer(model, dirichlet_loss, cfg(steps=40), callbacks=[lambda s, tr: seen.append(s)]).fit()
    after = eval_dirichlet(model)
    assert after < 0.1 * before, (before, after)
    assert result.stop_reason == "completed" and result.steps == 40 and not result.interrupted
    assert seen == [5, 10, 15, 20, 25, 30, 35, 40]
    # the model holds the best weights, which are those of the best recorded step
    h = history_arrays(result.history)
    assert set(h) >= {"step", "total", "D0", "D1", "lr", "grad_norm", "time_s"} and len(h["total"]) == 40
    assert result.best_loss == pytest.approx(h["total"].min(), rel=0, abs=0)
    assert result.best_step == int(h["step"][h["total"].argmin()])
    gen = torch.Generator().manual_seed(0)
    for _ in range(result.best_step):   # replay the generator up to the best step's batch
        dirichlet_loss(model, 0, gen)
    with torch.no_grad():
        assert float(dirichlet_loss(model, 0, gen)[0]) == pytest.approx(result.best_loss, rel=1e-12)


def test_progress_bar_text_is_one_short_line(capsys, monkeypatch):
    """The bar's text stays short enough for one line in a notebook (JupyterLab at 1280 px with the file
    browser open has room for about 100 characters beside the bar): the postfix is the total loss only,
    two digits; a timed bar adds the step and leaves out its rate in s/s."""
    from efis_nb.training import trainer as tr

    monkeypatch.setenv("EFIS_PROGRESS", "1")
    terms = {"D0": 0.0123456, "D1": 1.23456e-05, "D2": 0.5, "D3": 3.4e-4, "D4": 0.0234, "D5": 1.1e-3}

    def loss(model, step, generator):           # six named terms, as a morph's loss has
        zero = model(torch.zeros(1, 2, dtype=torch.float64), 0.0, 1.0).pow(2).sum() * 0.0
        return zero + sum(terms.values()), terms

    capsys.readouterr()
    Trainer(tiny_flow(), loss, cfg(steps=3)).fit()
    lines = [seg.strip() for seg in capsys.readouterr().err.replace("\r", "\n").splitlines() if seg.strip()]
    last = lines[-1]
    assert last.startswith("train: 100%") and last.endswith(", loss=0.54]"), last
    assert "D0" not in last and len(last) <= 80, (len(last), last)
    assert tr._postfix({"step": 4, "total": 1.23456e-05, "D0": 3.0}) == {"loss": "1.2e-05"}
    # a time-budgeted bar: seconds, the step in the postfix, no rate
    from tqdm import tqdm
    timed = tqdm.format_meter(90, 200, 90.3, prefix="train", unit="s", postfix="step=45000, loss=1.2e-05",
                              bar_format=tr.TIMED_BAR_FORMAT, ncols=None)
    assert "s/s" not in timed and "90/200 s" in timed and len(timed) <= 80, timed


def test_restart_reloads_best_and_lowers_lr():
    model = tiny_flow()
    trainer = Trainer(model, dirichlet_loss, cfg(steps=20, restart_at=0.5, lr=2e-3))
    trainer.fit()
    restarts = [e for e in trainer.events if e["event"] == "restart"]
    assert len(restarts) == 1 and restarts[0]["step"] == 10
    lrs = [r["lr"] for r in trainer.history]
    assert lrs[:10] == [2e-3] * 10 and lrs[10:] == pytest.approx([2e-4] * 10)


def test_nan_guard_rolls_back_and_lowers_lr():
    def loss_fn(model, step, generator):
        total, terms = dirichlet_loss(model, step, generator)
        return (total * math.nan if step == 7 else total), terms

    model = tiny_flow()
    trainer = Trainer(model, loss_fn, cfg(steps=20, snapshot_every=5))
    with pytest.warns(TrainingWarning, match=r"step 7: non-finite loss \(nan\); rolled back to the last good "
                                             r"state \(parameters of step 5\) and lowered the learning rate "
                                             r"0.002 -> 0.001"):
        result = trainer.fit()
    assert result.steps == 20 and result.stop_reason == "completed"
    assert [r["step"] for r in result.history] == [s for s in range(20) if s != 7]
    assert all(r["lr"] == 2e-3 for r in result.history[:7]) and all(r["lr"] == 1e-3 for r in result.history[7:])
    assert all(math.isfinite(r["total"]) for r in result.history)
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_gradient_nan_and_explosion_are_caught():
    def loss_fn(model, step, generator):
        total, terms = dirichlet_loss(model, step, generator)
        if step == 12:   # finite loss, infinite*0 gradient: sqrt'(0) = inf
            total = total + torch.sqrt(0.0 * sum(p.sum() for p in model.parameters()))
        if step == 15:
            total = total * 1e6
        return total, terms

    trainer = Trainer(tiny_flow(), loss_fn, cfg(steps=18, guard_warmup=5, explosion_factor=100.0))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer.fit()
    msgs = [str(w.message) for w in caught if issubclass(w.category, TrainingWarning)]
    assert len(msgs) == 2
    assert msgs[0].startswith("step 12: non-finite gradient norm")
    assert msgs[1].startswith("step 15: loss exploded") and "x the running median" in msgs[1]
    assert trainer.lr == pytest.approx(2e-3 / 4) and trainer.rollbacks == 2


def test_too_many_rollbacks_stop_with_clear_error():
    def loss_fn(model, step, generator):
        total, terms = dirichlet_loss(model, step, generator)
        return (total if step < 4 else total * math.inf), terms

    model = tiny_flow()
    trainer = Trainer(model, loss_fn, cfg(steps=20, max_rollbacks=2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrainingWarning)
        with pytest.raises(TrainingDiverged, match=r"non-finite loss \(inf\) at step 6, after 2 rollbacks.*"
                                                   r"best weights \(step \d, total loss"):
            trainer.fit()
    assert all(torch.equal(p, trainer.best_state[k]) for k, p in model.state_dict().items())


def test_time_budget_stops_cleanly():
    import time

    def slow_loss(model, step, generator):
        time.sleep(0.03)
        return dirichlet_loss(model, step, generator)

    result = Trainer(tiny_flow(), slow_loss, cfg(steps=10_000, time_budget_s=0.1)).fit()
    assert 1 <= result.steps < 10_000 and not result.interrupted
    assert result.stop_reason.startswith("time budget of 0.1 s reached after")
    assert "of 10000 steps" in result.stop_reason


def test_keyboard_interrupt_keeps_state_and_checkpoints(tmp_path):
    def stop(step, trainer):
        if step == 10:
            raise KeyboardInterrupt

    path = tmp_path / "run.pt"
    trainer = Trainer(tiny_flow(), dirichlet_loss, cfg(steps=30), callbacks=[stop], checkpoint_path=path)
    result = trainer.fit()
    assert result.interrupted and result.steps == 10 and "interrupted" in result.stop_reason
    ckpt = load_checkpoint(path)
    assert ckpt["step"] == 10 and len(ckpt["history"]) == 10 and ckpt["stop_reason"] == result.stop_reason


# ------------------------------------------------------------------------------------------ checkpoints
def test_every_preset_checkpoints_by_wall_time(tmp_path):
    """A killed run loses at most checkpoint_every_s seconds: every preset sets it, and it writes
    between steps (here: a tiny interval, so after every step)."""
    for preset in TRAIN_PRESETS:
        c = train_config(preset)
        assert c.checkpoint_every_s is not None and 0 < c.checkpoint_every_s <= 120, preset
    assert train_config("paper").checkpoint_every == 1000
    path = tmp_path / "auto.pt"
    seen = []

    def look(step, trainer):
        seen.append(load_checkpoint(path)["step"])

    trainer = Trainer(tiny_flow(), dirichlet_loss, cfg(steps=6, callback_every=1, checkpoint_every_s=1e-9),
                      callbacks=[look], checkpoint_path=path)
    trainer.fit()
    assert seen == [1, 2, 3, 4, 5, 5]      # written after steps 1-5 by time; the last one at the end of fit
    assert load_checkpoint(path)["step"] == 6
    with pytest.raises(ValueError, match="checkpoint_every_s must be > 0 or None"):
        train_config("ci", checkpoint_every_s=0.0)


def _assert_resumes_like_an_uninterrupted_run(path, steps: int):
    """The checkpoint at ``path`` resumed (into a flow of other weights) ends bit for bit as ``steps``
    steps trained without a stop."""
    resumed = Trainer(tiny_flow(seed=3), dirichlet_loss, cfg(steps=steps)).resume(path)
    resumed.fit()
    full = Trainer(tiny_flow(), dirichlet_loss, cfg(steps=steps))
    full.fit()
    for k, v in full.state_dict()["model_state"].items():
        assert torch.equal(v, resumed.state_dict()["model_state"][k]), k


def test_sigterm_stops_between_steps_and_resumes_exactly(tmp_path):
    import os
    import signal

    def term(step, trainer):
        if step == 7:
            os.kill(os.getpid(), signal.SIGTERM)   # delivered to the handler fit installed

    before = signal.getsignal(signal.SIGTERM)
    path = tmp_path / "t.pt"
    trainer = Trainer(tiny_flow(), dirichlet_loss, cfg(steps=15, callback_every=1), callbacks=[term],
                      checkpoint_path=path)
    result = trainer.fit()
    assert signal.getsignal(signal.SIGTERM) is before                       # handler restored
    assert result.interrupted and result.steps == 7 and trainer.terminated_by == signal.SIGTERM
    ckpt = load_checkpoint(path)
    assert ckpt["step"] == 7 and ckpt["stop_reason"] == "stopped by SIGTERM after 7 of 15 steps"
    _assert_resumes_like_an_uninterrupted_run(path, steps=15)


def test_a_stop_request_stops_a_fit_in_another_thread_and_resumes_exactly(tmp_path, monkeypatch):
    """stop_requests (what a collection's Dask tasks use, where SIGTERM cannot reach): the fit of a worker
    thread stops between two steps once the check returns a signal, saves its checkpoint, resumes exactly."""
    import signal
    import threading

    from efis_nb.training import trainer as trainer_module
    monkeypatch.setattr(trainer_module, "STOP_POLL_S", 0.0)        # poll before every step
    asked = {}

    def ask(step, trainer):
        if step == 5:
            asked["now"] = True

    path, out = tmp_path / "w.pt", {}

    def work():
        with trainer_module.stop_requests(lambda: signal.SIGTERM if asked else None):
            t = Trainer(tiny_flow(), dirichlet_loss, cfg(steps=15, callback_every=1), callbacks=[ask],
                        checkpoint_path=path)
            out["result"], out["trainer"] = t.fit(), t
        with trainer_module.stop_requests(lambda: signal.SIGINT):     # already asked: not one step
            t2 = Trainer(tiny_flow(), dirichlet_loss, cfg(steps=15))
            out["second"] = (t2.fit(), t2)
        out["left"] = list(trainer_module._STOP_CHECKS.stack)         # the block's checks are gone

    worker = threading.Thread(target=work)
    worker.start()
    worker.join(timeout=120)
    result, trainer = out["result"], out["trainer"]
    assert result.interrupted and result.steps == 5 and trainer.terminated_by == signal.SIGTERM
    assert load_checkpoint(path)["stop_reason"] == "stopped by SIGTERM after 5 of 15 steps"
    second, t2 = out["second"]
    assert second.steps == 0 and t2.terminated_by == signal.SIGINT
    assert out["left"] == []
    _assert_resumes_like_an_uninterrupted_run(path, steps=15)
    with pytest.raises(TypeError, match="expected a callable"):
        with trainer_module.stop_requests(3):
            pass


def test_divergence_writes_the_checkpoint_with_the_best_weights(tmp_path):
    def loss_fn(model, step, generator):
        total, terms = dirichlet_loss(model, step, generator)
        return (total if step < 5 else total * math.inf), terms

    path = tmp_path / "d.pt"
    trainer = Trainer(tiny_flow(), loss_fn, cfg(steps=20, max_rollbacks=1), checkpoint_path=path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrainingWarning)
        with pytest.raises(TrainingDiverged):
            trainer.fit()
    ckpt = load_checkpoint(path)
    assert ckpt["stop_reason"].startswith("diverged at step 6 of 20 steps: training diverged")
    assert ckpt["step"] == 6 and ckpt["best_step"] is not None and ckpt["best_step"] < 5
    best = load_flow(path)
    for k, v in trainer.best_state.items():
        assert torch.equal(best.state_dict()[k], v)


def test_checkpoint_round_trip(tmp_path):
    model = tiny_flow()
    trainer = Trainer(model, dirichlet_loss, cfg(steps=12), meta={"task": "test"})
    trainer.fit()
    path = save_checkpoint(tmp_path / "sub" / "c.pt", trainer)
    assert not [p for p in path.parent.iterdir() if p.name != "c.pt"], "temporary file left behind"
    ckpt = load_checkpoint(path)
    assert ckpt["format"] == CHECKPOINT_FORMAT and ckpt["step"] == 12 and ckpt["seed"] == 0
    assert ckpt["meta"] == {"task": "test"} and ckpt["train_config"] == trainer.config.to_dict()
    assert ckpt["flow_config"]["width"] == 16 and ckpt["flow_config"]["dim"] == 2
    for k, v in model.state_dict().items():   # the model shows the best weights
        assert torch.equal(ckpt["best_state"][k], v)
    assert all(v.device.type == "cpu" for v in ckpt["model_state"].values())
    assert torch.equal(ckpt["generator_state"], trainer.generator.get_state())
    assert ckpt["history"] == trainer.history
    # rebuild the flow from the file alone
    flow = load_flow(path)
    x = torch.rand(50, 2, dtype=torch.float64) * 2 - 1
    assert torch.equal(flow(x, 0.0, 1.0), model(x, 0.0, 1.0))
    last = load_flow(path, which="last")
    assert all(torch.equal(last.state_dict()[k], v) for k, v in ckpt["model_state"].items())


def test_resume_equals_uninterrupted_run(tmp_path):
    """Stop at step 11, resume in a fresh trainer: bit-identical parameters, history and best."""
    def loss_fn(model, step, generator):   # a rollback and the 80 % restart happen after the stop
        total, terms = dirichlet_loss(model, step, generator)
        return (total * math.nan if step == 17 else total), terms

    kw = dict(steps=24, restart_at=0.6, snapshot_every=3, checkpoint_every=11)
    path = tmp_path / "ckpt.pt"
    copies = []

    def keep(step, trainer):   # keep the checkpoint written at step 11
        if step == 11:
            copies.append(load_checkpoint(path))

    full = Trainer(tiny_flow(seed=0), loss_fn, cfg(**kw, callback_every=11), callbacks=[keep],
                   checkpoint_path=path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrainingWarning)
        full.fit()
    assert copies and copies[0]["step"] == 11
    torch.save(copies[0], tmp_path / "at11.pt")

    resumed = Trainer(tiny_flow(seed=1), loss_fn, cfg(**kw)).resume(tmp_path / "at11.pt")
    assert resumed.step == 11
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrainingWarning)
        resumed.fit()
    a, b = full.state_dict(), resumed.state_dict()
    for key in ("model_state", "best_state"):
        assert a[key].keys() == b[key].keys()
        for k in a[key]:
            assert torch.equal(a[key][k], b[key][k]), (key, k)
    for pa, pb in zip(full.model.parameters(), resumed.model.parameters()):
        assert torch.equal(pa, pb)
    def drop_time(h):
        return [{k: v for k, v in r.items() if k != "time_s"} for r in h]

    assert drop_time(full.history) == drop_time(resumed.history)
    assert (a["best_loss"], a["best_step"], a["guard"]["lr"]) == (b["best_loss"], b["best_step"], b["guard"]["lr"])
    assert [e["event"] for e in full.events] == ["rollback", "restart"] or \
        [e["event"] for e in full.events] == ["restart", "rollback"]
    assert [e["message"] for e in full.events] == [e["message"] for e in resumed.events]


def test_load_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint not found: .*nope.pt"):
        load_checkpoint(tmp_path / "nope.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is not a torch file")
    with pytest.raises(ValueError, match="is not an efis_nb checkpoint: torch.load could not read it"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, other)
    with pytest.raises(ValueError, match=r"not an efis_nb checkpoint: expected a dict with format tag "
                                         r"'efis_nb.training.checkpoint', got a dict with keys \['state_dict'\]"):
        load_checkpoint(other)
    wrong = tmp_path / "wrong.pt"
    torch.save({"format": "someone.else"}, wrong)
    with pytest.raises(ValueError, match="format tag 'someone.else'"):
        load_checkpoint(wrong)


def test_flow_config_mismatch_names_the_keys(tmp_path):
    trainer = Trainer(tiny_flow(), dirichlet_loss, cfg(steps=2))
    trainer.fit()
    path = save_checkpoint(tmp_path / "c.pt", trainer)
    other = Trainer(EFISFlow(dim=2, preset="ci", n_layers=6, width=16), dirichlet_loss, cfg(steps=2))
    with pytest.raises(ValueError, match=r"different configuration \(n_layers: checkpoint 4 vs model 6\)"):
        other.resume(path)
    changed = Trainer(tiny_flow(), dirichlet_loss, cfg(steps=5, lr=1e-3))
    with pytest.raises(ValueError, match=r"differs in lr: checkpoint 0.002 vs trainer 0.001"):
        changed.resume(path)
    extended = Trainer(tiny_flow(), dirichlet_loss, cfg(steps=4)).resume(path)   # more steps is fine
    assert extended.fit().steps == 4


def test_bad_loss_fn_output_is_an_error():
    with pytest.raises(TypeError, match=r"must return \(total, terms\)"):
        Trainer(tiny_flow(), lambda m, s, g: 1.0, cfg(steps=2)).fit()


# ------------------------------------------------------------------------------------------ morph
def _contour_points(field, res=96):
    from efis_nb.surfaces.meshing import extract_contours
    return np.concatenate(extract_contours(field, res=res))


def test_morph_circle_to_disc_reduces_dirichlet_and_chamfer():
    from efis_nb.surfaces import shapes
    source, target = shapes.get("circle"), shapes.get("disc")
    ref = np.concatenate(target.polyline)
    identity = distances.chamfer_distance(np.concatenate(source.polyline), ref)
    result = morph("circle", target, preset="ci", steps=30, batch_size=160, lr=2e-3, restart_at=None,
                   device="cpu", flow={"n_layers": 4, "width": 16})
    h = history_arrays(result.history)
    assert h["dirichlet"][-5:].mean() < 0.05 * h["dirichlet"][:3].mean(), h["dirichlet"]
    with torch.no_grad():
        moved = _contour_points(result.field("forw").at(1.0))       # g0(phi((x, 1), -1)) = 0
    chamfer = distances.chamfer_distance(moved, ref)
    assert chamfer < 0.01 * identity, (chamfer, identity)
    assert result.config.steps == 30 and result.config.flow_preset == "ci" and result.flow.config.width == 16
    assert result.source.name == "circle" and result.target is target
    ckpt_meta = result.trainer.state_dict()["meta"]
    assert ckpt_meta["source"] == {"name": "circle"} and ckpt_meta["target"] == {"object": "disc"}


def test_morph_rejects_unknown_options():
    with pytest.raises(TypeError, match=r"unknown TrainConfig field\(s\) \['step'\]"):
        morph("circle", "disc", preset="ci", step=3)
    with pytest.raises(ValueError, match="same dimension"):
        morph("circle", "sphere", preset="ci", steps=1)
    with pytest.raises(ValueError, match="unknown shape 'circel'"):
        morph("circel", "disc", preset="ci", steps=1)


def test_load_shape_from_mesh_file_normalises_and_caches_the_sdf(tmp_path, monkeypatch):
    import trimesh

    from efis_nb.surfaces.implicit import GridSDF
    from efis_nb.surfaces.siren import SirenSDF
    from efis_nb.surfaces.spec import load_shape, shape_identity
    monkeypatch.setenv("EFIS_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "box.ply"
    trimesh.creation.box(extents=(2.0, 1.0, 1.0)).apply_translation((3.0, 0.0, 0.0)).export(path)
    record = tmp_path / "sdf.pt"
    opts = {"method": "siren", "steps": 5, "hidden": 16, "layers": 2, "batch": 256, "check_res": 24}
    # 5 SIREN steps: far from tol and from the box's topology, and the fit report says both
    with pytest.warns(UserWarning, match="surface error"), pytest.warns(UserWarning, match="zero set of the fitted"):
        shape = load_shape(path, sdf=opts, sdf_cache=record)
    assert shape.dim == 3 and shape.name == "box" and isinstance(shape.implicit.parts[0], SirenSDF)
    v = np.asarray(shape.mesh.vertices)
    assert np.allclose(v.max(0), [0.9, 0.45, 0.45], atol=1e-6)
    assert np.allclose(v.min(0), [-0.9, -0.45, -0.45], atol=1e-6)
    assert not any(p.requires_grad for p in shape.implicit.parameters()) and record.is_file()
    assert shape.fit_report["steps"] == 5 and not shape.fit_report["cached"]
    again = load_shape(path, sdf=opts)                                # reused from the cache, not refitted
    assert again.fit_report["cached"]
    x = torch.rand(20, 3) - 0.5
    assert torch.equal(again.implicit(x), shape.implicit(x))
    ball = tmp_path / "ball.ply"                                      # the grid fits a smooth shape at res 32
    trimesh.creation.icosphere(subdivisions=3).export(ball)            # within tol (a box's edges: not)
    assert isinstance(load_shape(ball, sdf={"res": 32, "check_res": 24}, preset="ci").implicit, GridSDF)
    ident = shape_identity(path)
    assert ident["path"] == str(path.resolve()) and len(ident["sha256"]) == 64
    with pytest.raises(FileNotFoundError, match="mesh file not found: .*nope.ply"):
        load_shape(tmp_path / "nope.ply")
    with pytest.raises(TypeError, match=r"unknown SDF fitting option\(s\) \['epochs'\]"):
        load_shape(path, sdf={"epochs": 3})


def test_morph_with_keyframes_fits_them():
    """Keyframes (Eq. 14 over a sequence) in training: a circle turned over time, 3 keyframes of 6 points."""
    import math as _math
    ang = torch.linspace(0, 2 * _math.pi, 7, dtype=torch.float64)[:-1]
    base = 0.5 * torch.stack([torch.cos(ang), torch.sin(ang)], 1)
    times = [0.0, 0.5, 1.0]
    pts = torch.stack([base @ torch.tensor([[_math.cos(a), _math.sin(a)], [-_math.sin(a), _math.cos(a)]],
                                           dtype=torch.float64) for a in (0.0, 0.3, 0.6)])
    # the identity already meets the authors' early stop and restart tests on a circle -> circle pair
    kw = dict(preset="ci", steps=60, batch_size=160, lr=3e-3, restart_at=None, restart_below=None,
              stop_dirichlet=None, seed=0)
    result = morph("circle", "circle", keyframes=(times, pts), **kw)
    h = history_arrays(result.history)
    assert "keyframes" in h and "landmarks" not in h
    assert h["keyframes"][-5:].mean() < 0.3 * h["keyframes"][:5].mean()
    from efis_nb.losses.terms import keyframe_loss
    with torch.no_grad():
        fitted = float(keyframe_loss(result.flow.double(), times, pts))
        untrained = float(keyframe_loss(EFISFlow(dim=2, preset="ci").double(), times, pts))   # the identity
    assert fitted < 0.3 * untrained, (fitted, untrained)


def test_morph_with_bend_stretch_regularisers_trains():
    from efis_nb.losses.terms import LossWeights
    w = LossWeights(iso=0.0, bending=0.1, stretching=10.0)
    result = morph("circle", "disc", preset="ci", steps=4, batch_size=120, bend_stretch_points=8,
                   weights=w, restart_at=None)
    h = history_arrays(result.history)
    assert "bending" in h and "stretching" in h and "iso" not in h
    assert np.isfinite(h["bending"]).all() and np.isfinite(h["stretching"]).all()
    with pytest.raises(ValueError, match="bend_stretch_weighting"):
        morph("circle", "disc", preset="ci", steps=1, bend_stretch_weighting="nope")
    with pytest.raises(ValueError, match="bend_stretch_reduction"):
        morph("circle", "disc", preset="ci", steps=1, bend_stretch_reduction="sum")


# ------------------------------------------------------------------------------ the start (issue 26 item 1)
def test_authors_identity_warmup():
    """The authors' init_id (loss_morphing.py): from a SIREN draw of every layer (psi_t far from the identity),
    Adam at lr 1e-4, weight decay 0.1, on fresh x ~ U[-3, 3]^3, t0 ~ U[0, 1], t ~ U[-1, 2], minimising their
    mean over the (N, 4) space-time entries of (phi, t0 + t) - (x, t0) plus mean log-det^2: phi is pulled to
    the identity, psi_t is not. The paper preset starts this way, laptop and ci exactly at the identity."""
    from efis_nb.training.settings import train_config
    from efis_nb.training.warmup import identity_warmup_

    torch.manual_seed(0)
    flow = EFISFlow(3, "ci").double()
    g = torch.Generator().manual_seed(3)
    x = torch.rand(300, 3, generator=g, dtype=torch.float64) * 2 - 1
    t0, t = torch.rand(300, generator=g, dtype=torch.float64), torch.rand(300, generator=g, dtype=torch.float64)
    drawn = identity_warmup_(flow, "morph", steps=0, generator=torch.Generator().manual_seed(1))
    assert drawn["steps"] == 0
    with torch.no_grad():
        before = float((flow(x, t0, t) - x).norm(dim=1).mean())
    assert before > 1e-2                                                 # the SIREN draw is no identity
    # one step's loss, written from their formula on the same draws
    gen = torch.Generator().manual_seed(7)
    probe = torch.Generator().manual_seed(7)
    px = torch.rand(50, 3, generator=probe, dtype=torch.float64) * 6 - 3
    pt0 = torch.rand(50, generator=probe, dtype=torch.float64)
    pt = torch.rand(50, generator=probe, dtype=torch.float64) * 3 - 1
    with torch.no_grad():
        y, logdet = flow.phi(px, pt0, pt, with_logdet=True)
        pc = torch.cat([px, pt0[:, None]], 1)
        pred = torch.cat([y, (pt0 + pt)[:, None]], 1)
        theirs = float(((pred - pc) ** 2).mean() + (logdet ** 2).mean())
    copy = EFISFlow(3, "ci").double()
    copy.load_state_dict(flow.state_dict())
    one = identity_warmup_(copy, "morph", steps=1, n=50, lr=0.0, weight_decay=0.0, generator=gen,
                           draw_output=False)
    assert abs(one["loss"] - theirs) < 1e-12 * max(1.0, theirs)
    out = identity_warmup_(flow, "morph", steps=150, n=200, lr=1e-3, generator=torch.Generator().manual_seed(2),
                           draw_output=False)
    with torch.no_grad():
        after = float((flow(x, t0, t) - x).norm(dim=1).mean())
        psi_off = float((flow.psi(x, t)[0] - x).norm(dim=1).mean())
    assert after < 0.2 * before and psi_off > 10 * after, (before, after, psi_off)
    assert out["loss"] > 0.2                       # the time column's constant, mean t^2 / 4 = 0.25 for U[-1, 2]
    assert train_config("paper").flow_init == "authors" and train_config("ci").flow_init == "exact"
    with pytest.raises(ValueError, match="flow_init"):
        train_config("ci", flow_init="zero")
    with pytest.raises(ValueError, match="task"):
        identity_warmup_(flow, "keyframes")


def test_morph_with_the_authors_start_trains():
    result = morph("circle", "star", preset="ci", steps=3, batch_size=100, flow_init="authors", restart_at=None)
    assert result.config.flow_init == "authors" and len(result.history) == 3
