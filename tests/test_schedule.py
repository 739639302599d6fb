"""The authors' training schedule (efis_nb.training.trainer.Schedule) on scripted loss sequences, and the volume
equalisation that precedes their morphs (efis_nb.morphing.task.equalise_volumes)."""
import math

import numpy as np
import pytest
import torch

from efis_nb.morphing.task import equalise_volumes, inside_volume
from efis_nb.surfaces import shapes
from efis_nb.surfaces.implicit import Circle, Sphere
from efis_nb.training.settings import AUTHORS_SCHEDULE, TRAIN_PRESETS, TrainConfig, train_config
from efis_nb.training.trainer import Trainer


def scripted(values, terms=None):
    """A loss closure whose total at step k is values[k] (and extra terms), on a model with gradients."""
    def loss_fn(model, step, generator):
        total = model.weight.sum() * 1e-3 + values[step]
        extra = {} if terms is None else {k: v[step] for k, v in terms.items()}
        return total, {"total_term": total.detach(), **extra}
    return loss_fn


def trainer_for(values, terms=None, **kw):
    torch.manual_seed(0)
    model = torch.nn.Linear(1, 1)
    cfg = train_config("ci", steps=len(values), lr=1e-2, dtype="float64", device="cpu", explosion_factor=None,
                       restart_at=None, **kw)
    return Trainer(model, scripted(values, terms), cfg)


def test_every_preset_has_the_authors_schedule():
    for name, preset in TRAIN_PRESETS.items():
        cfg = train_config(name)
        for k, v in AUTHORS_SCHEDULE.items():
            assert getattr(cfg, k) == v, (name, k)
    assert AUTHORS_SCHEDULE["best_improvement"] == 0.025 and AUTHORS_SCHEDULE["reload_factor"] == 20.0
    paper, laptop = train_config("paper"), train_config("laptop")
    assert (paper.regulariser_bound, paper.equalise_volumes) == (3.0, True)       # the authors' configs
    assert (laptop.regulariser_bound, laptop.equalise_volumes) == (1.0, False)    # the paper's text
    plain = TrainConfig()                                                         # a generic trainer
    assert (plain.best_improvement, plain.restart_below, plain.reload_factor, plain.stop_dirichlet) == \
        (0.0, None, None, None)


def test_best_kept_only_on_a_2_5_percent_improvement_after_step_3():
    values = [5.0, 4.0, 3.0, 2.9, 2.8, 2.75, 2.7, 2.65, 2.6, 2.55]
    tr = trainer_for(values, restart_below=None)
    tr.fit()
    # steps 0..3 never count; step 4 (2.8) is the first best; 2.75 and 2.7 are < 2.5 % better than 2.8 ...
    # 2.7 * 1.025 = 2.7675 < 2.8: step 6 is; then 2.65 * 1.025 > 2.7, 2.6 * 1.025 = 2.665 < 2.7: step 8
    assert tr.best_step == 8 and tr.best_loss == pytest.approx(2.6, abs=0.01)


def test_restart_as_soon_as_the_best_is_below_one():
    values = [3.0] * 5 + [0.9] + [0.8] * 6
    tr = trainer_for(values)
    tr.fit()
    restarts = [e for e in tr.events if e["event"] == "restart"]
    assert len(restarts) == 1 and restarts[0]["step"] == 5
    assert tr.lr == pytest.approx(1e-3)                       # lr / 10
    # after the restart any improvement counts (threshold 1)
    assert tr.best_loss < 0.81


def test_explosion_reloads_the_best_at_half_the_lr():
    values = [4.0] * 12 + [100.0] + [4.0] * 3
    tr = trainer_for(values, restart_below=None)
    seen = {}

    def spy(step, trainer):
        if step == 13:
            seen["state"] = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    tr.callbacks = [spy]
    tr.config = tr.config.replace(callback_every=1)
    tr.schedule.config = tr.config
    tr.fit()
    reloads = [e for e in tr.events if e["event"] == "reload"]
    assert len(reloads) == 1 and reloads[0]["step"] == 12
    assert tr.lr == pytest.approx(5e-3)
    assert all(torch.equal(seen["state"][k], v) for k, v in tr.best_state.items())


def test_early_stop_on_weighted_dirichlet_and_time():
    n = 30
    dirichlet = [1e-4] * 10 + [5e-7] * 20           # weighted by 1e4: 1.0, then 0.005 < 0.01
    time_ = [0.05] * 15 + [0.005] * 15              # weighted by 10: 0.5, then 0.05 < 0.1
    tr = trainer_for([2.0] * n, terms={"dirichlet": dirichlet, "time": time_}, restart_below=None)
    tr.schedule.weights = {"dirichlet": 1e4, "time": 10.0}
    res = tr.fit()
    assert res.steps == 16 and res.stop_reason.startswith("converged at step 15")
    # without the task's weights (a generic trainer) there is no such stop
    tr = trainer_for([2.0] * n, terms={"dirichlet": dirichlet, "time": time_}, restart_below=None)
    assert tr.fit().steps == n


def test_stop_when_the_learning_rate_vanishes():
    tr = trainer_for([2.0] * 10, restart_below=None, min_lr=1.0)
    res = tr.fit()
    assert res.steps == 1 and res.stop_reason.startswith("failed to converge")


def test_equalise_volumes_scales_the_larger_shape():
    big, small = shapes.get("sphere"), shapes.get("rounded_box")
    v_big, v_small = inside_volume(big.implicit, 3), inside_volume(small.implicit, 3)
    s0, s1, alpha, which = equalise_volumes(big, small) if v_big > v_small else equalise_volumes(small, big)
    scaled = (s0, s1)[which]
    v0, v1 = inside_volume(s0.implicit, 3), inside_volume(s1.implicit, 3)
    assert alpha < 1 and abs(v0 - v1) <= 3e-3 * v1 < 0.1 * abs(v_big - v_small)
    assert np.allclose(scaled.mesh.vertices, alpha * np.asarray((big if v_big > v_small else small).mesh.vertices))
    x = scaled.mesh.vertices[:100]
    assert float(scaled.implicit(torch.as_tensor(x)).abs().max()) < 1e-3        # the mesh is on the new zero set
    # two spheres: alpha is the ratio of the radii (to the grid's resolution)
    from efis_nb.surfaces.shapes import Shape
    a = Shape("a", 3, Sphere(0.8), mesh=None)
    b = Shape("b", 3, Sphere(0.5), mesh=None)
    _, _, alpha, which = equalise_volumes(a, b, res=160)
    assert which == 0 and alpha == pytest.approx(0.5 / 0.8, rel=5e-3)
    c = Shape("c", 2, Circle(0.3), polyline=[np.array([[0.3, 0.0], [0.0, 0.3], [-0.3, 0.0], [0.3, 0.0]])])
    dd = Shape("d", 2, Circle(0.6), polyline=None)
    _, dd2, alpha, which = equalise_volumes(c, dd)
    assert which == 1 and alpha == pytest.approx(0.5, rel=5e-3) and math.isclose(dd2.implicit.s, alpha)


def test_morph_pipeline_equalises_volumes_when_asked():
    from efis_nb.morphing.task import build_morph_trainer
    lm = (np.array([[0.0, 0.0, 0.6]]), np.array([[0.0, 0.0, 0.35]]))
    trainer, s0, s1, _ = build_morph_trainer("sphere", "rounded_box", "ci", equalise_volumes=True, landmarks=lm,
                                             device="cpu")
    scale = trainer.meta["volume_scale"]
    assert scale["scaled"] == 0 and 0.9 < scale["alpha"] < 0.95            # the sphere is the larger inside
    assert s1 is trainer.target and s0.name == "sphere" and s0.implicit.s == scale["alpha"]
    assert abs(inside_volume(s0.implicit, 3) - inside_volume(s1.implicit, 3)) < 3e-3
    assert trainer.schedule.weights["dirichlet"] == 1e4                      # the early stop sees the weights
    batch_total, terms = trainer.loss_fn(trainer.model, 0, torch.Generator().manual_seed(0))
    assert torch.isfinite(batch_total) and "landmarks" in terms
    plain, p0, _, _ = build_morph_trainer("sphere", "rounded_box", "ci", device="cpu")
    assert "volume_scale" not in plain.meta and p0.implicit is shapes.get("sphere").implicit
