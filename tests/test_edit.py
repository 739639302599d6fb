"""The editing entry point (Sec. 8): handle loss both ways, rigid-motion invariance, a tiny edit that
converges (ci preset), seeds and resume, the batch and the configuration's errors."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_editing import _torus_points

from efis_nb.edit import task as E
from efis_nb.flow.efis_flow import EFISFlow
from efis_nb.surfaces import implicit, shapes

DT = torch.float64


def _flow(seed=0, scale=0.05):
    flow = EFISFlow(dim=3, preset="ci", n_layers=4, width=16).to(DT)
    return flow.perturb_(scale, torch.Generator().manual_seed(seed))


def _batch(y, x0, x1, t=1.0, n_time=16):
    gen = torch.Generator().manual_seed(3)
    xr = torch.rand(n_time, 3, generator=gen, dtype=DT) * 2 - 1
    tr = torch.rand(n_time, generator=gen, dtype=DT)
    return E.EditBatch(y=y, t=t, xr=xr, tr=tr, x0=x0, x1=x1)


def test_handle_loss_is_eq14_both_ways():
    flow = _flow()
    gen = torch.Generator().manual_seed(1)
    x0 = torch.rand(5, 3, generator=gen, dtype=DT) - 0.5
    x1 = x0 + 0.2 * torch.randn(5, 3, generator=gen, dtype=DT)
    cfg = E.EditConfig(bending=0, stretching=0, time_weight=0)
    total, terms = E.edit_losses(flow, implicit.Torus(0.5, 0.2), _batch(_torus_points(4), x0, x1), cfg)
    assert set(terms) == {"handles"}
    with torch.no_grad():        # the authors' (K, 4) space-time handles: (x0, 0) -> (x1, 1) and back, mean over K x 4
        ones = torch.ones(len(x0), 1, dtype=DT)
        fw = ((torch.cat([flow(x0, 0.0, 1.0), ones], 1) - torch.cat([x1, ones], 1)) ** 2).mean()
        bw = ((torch.cat([flow(x1, 1.0, -1.0), 0 * ones], 1) - torch.cat([x0, 0 * ones], 1)) ** 2).mean()
    assert fw > 1e-4 and bw > 1e-4 and abs(float(fw - bw)) > 1e-6          # two different directions
    assert torch.allclose(terms["handles"], fw + bw, rtol=1e-12, atol=0)
    assert torch.allclose(total, 1e4 * (fw + bw), rtol=1e-12, atol=0)
    # targets the flow reaches exactly: zero both ways (the backward way by the inverse phi((., 1), -1))
    _, exact = E.edit_losses(flow, implicit.Torus(0.5, 0.2),
                             _batch(_torus_points(4), x0, flow(x0, 0.0, 1.0).detach()), cfg)
    assert exact["handles"] < 1e-24
    # the gradient reaches the parameters through both directions
    grads = torch.autograd.grad(terms["handles"], list(flow.parameters()), allow_unused=True)
    assert sum(float(g.abs().sum()) for g in grads if g is not None) > 1e-6


def _rigid():
    return E.AffineFlow.rigid(axis=(0.3, -0.5, 1.0), degrees=80.0, translation=(0.3, -0.2, 0.1))


def test_affine_flow_is_a_flow_with_exact_derivatives():
    flow = E.AffineFlow.rigid(axis=(1.0, 2.0, -0.5), degrees=70.0, translation=(0.2, 0.0, -0.1))
    x = _torus_points(8)
    assert torch.allclose(flow(flow(x, 0.0, 0.4), 0.4, 0.5), flow(x, 0.0, 0.9), atol=1e-13)
    assert torch.allclose(flow(flow(x, 0.0, 1.0), 1.0, -1.0), x, atol=1e-13)
    y1 = flow(x, 0.0, 1.0)
    assert torch.allclose((y1[:1] - y1[1:]).norm(dim=1), (x[:1] - x[1:]).norm(dim=1), atol=1e-13)   # rigid
    t = torch.linspace(0.1, 0.9, 8, dtype=DT)
    J = torch.func.vmap(torch.func.jacrev(lambda p, s: flow._psi(p[None], s)[0]))(x, t)
    dt = torch.func.vmap(torch.func.jacrev(lambda p, s: flow._psi(p[None], s)[0], argnums=1))(x, t)
    _, _, J2, dt2 = flow.psi_derivatives(x, t)
    assert torch.allclose(J, J2, atol=1e-12) and torch.allclose(dt, dt2, atol=1e-12)
    s = E.AffineFlow.scaling((1.4, 1.2, 1.3))
    assert torch.allclose(s(x, 0.0, 1.0), x * torch.tensor([1.4, 1.2, 1.3], dtype=DT), atol=1e-13)


@pytest.mark.parametrize("energy_times", E.ENERGY_TIMES)
@pytest.mark.parametrize("weighting,points", [("paper", "advected"), ("authors", "rest"), ("area", "advected")])
def test_a_rigid_edit_costs_nothing_but_time(energy_times, weighting, points):
    """Handles moved by a rigid motion, reached by that motion: handles, bending, stretching all zero."""
    flow = _rigid()
    y = _torus_points(64)
    x0 = _torus_points(6, seed=5)
    x1 = flow(x0, 0.0, 1.0)
    t = torch.rand(64, generator=torch.Generator().manual_seed(2), dtype=DT) if energy_times == "all" else 1.0
    cfg = E.EditConfig(energy_times=energy_times, weighting=weighting, points=points)
    total, terms = E.edit_losses(flow, implicit.Torus(0.5, 0.2), _batch(y, x0, x1, t), cfg)
    assert (x1 - x0).norm(dim=1).min() > 0.1                            # the handles really move
    assert terms["handles"] < 1e-24 and terms["bending"] < 1e-20 and terms["stretching"] < 1e-20
    assert terms["time"] > 0.1                                          # moving costs time energy (Eq. 17)
    assert torch.allclose(total, 10.0 * terms["time"], rtol=1e-9)      # lambda_T = 10 (paper)
    # a non-isometric edit of the same handles pays for stretching
    stretchy = E.AffineFlow.scaling((1.4, 1.2, 0.8))
    _, t2 = E.edit_losses(stretchy, implicit.Torus(0.5, 0.2), _batch(y, x0, stretchy(x0, 0.0, 1.0), t), cfg)
    assert t2["stretching"] > 1e-3 and t2["handles"] < 1e-24


def test_entries_reduction_is_frobenius_over_d_squared():
    flow = _flow()
    y = _torus_points(16)
    b = _batch(y, y[:3], y[:3] + 0.1)
    _, te = E.edit_losses(flow, implicit.Torus(0.5, 0.2), b, E.EditConfig(reduction="entries"))
    _, tf = E.edit_losses(flow, implicit.Torus(0.5, 0.2), b, E.EditConfig(reduction="frobenius"))
    for key in ("bending", "stretching"):
        assert tf[key] > 1e-8 and torch.allclose(9 * te[key], tf[key], rtol=1e-12)


def test_edit_field_is_g_at_t0_and_carries_s_at_t1():
    flow = _flow(scale=0.08)
    g = implicit.Torus(0.5, 0.2)
    field = E.EditField(flow, g)
    x = torch.rand(32, 3, generator=torch.Generator().manual_seed(0), dtype=DT) * 2 - 1
    assert torch.equal(field(x, 0.0), g(x))
    y = _torus_points(32)
    x1 = flow(y, 0.0, 1.0)
    assert (x1 - y).norm(dim=1).max() > 1e-2
    assert field.at(1.0)(x1).abs().max() < 1e-10                        # S advected lies on S~_1


def test_sample_edit_batch_counts_and_ranges():
    shape = shapes.get("bar")
    h = shapes.editing_handles("bar", "twist", 90)
    b = E.sample_edit_batch(shape, h["handles"], h["targets"], 1000, generator=torch.Generator().manual_seed(0),
                            device="cpu")
    assert b.y.shape == (250, 3) and b.xr.shape == (500, 3) and b.tr.shape == (500,)
    assert b.t.shape == (250,) and 0 <= float(b.t.min()) and float(b.t.max()) <= 1
    assert float(b.xr.abs().max()) <= 1.0 and b.x0.shape == (18, 3)
    assert shape.implicit(b.y.double()).abs().max() < 1e-3                # on S
    final = E.sample_edit_batch(shape, h["handles"], h["targets"], 40, E.EditConfig(energy_times="final"))
    assert final.t == 1.0 and final.y.shape == (10, 3)


def test_edit_batch_splits_follow_the_authors_code():
    """The two named splits, counted here from the authors' code: train.py's ``dataset[e]`` is
    ``_create_training_data(n, fraction_on_surface=0.45, fraction_off_surface=0.45)`` with one mesh,
    n_on = ceil(0.45 n), n_off = floor(0.45 n), n_int = n - n_on - n_off, and the closure's energies take
    ``trainingpts[:int(n_on / 2)]``; ``sample_edition`` is the same with 0.5 and 0."""
    import math
    for n in (3000, 400, 1001, 77):
        n_on, n_off = math.ceil(n * 0.45), math.floor(n * 0.45)
        assert E.edit_batch_counts(n, E.EditConfig(batch_split="authors")) == (int(n_on / 2), n - n_on - n_off)
        n_on = math.ceil(n * 0.5)
        assert E.edit_batch_counts(n, E.EditConfig()) == (int(n_on / 2), n - n_on)
    assert E.edit_batch_counts(3000, {"batch_split": "authors"}) == (675, 300)          # 0.225 B and 0.1 B
    assert E.edit_batch_counts(3000) == (750, 1500)                                      # B / 4 and B / 2
    assert E.edit_batch_counts(1000, {"energy_share": 0.3, "time_share": 0.2}) == (300, 200)
    shape = shapes.get("bar")
    h = shapes.editing_handles("bar", "twist", 90)
    b = E.sample_edit_batch(shape, h["handles"], h["targets"], 400, E.EditConfig(batch_split="authors"),
                            device="cpu")
    assert b.y.shape == (90, 3) and b.t.shape == (90,) and b.xr.shape == (40, 3) and b.tr.shape == (40,)
    with pytest.raises(ValueError, match="batch_split"):
        E.EditConfig(batch_split="dataset")
    with pytest.raises(ValueError, match="together"):
        E.EditConfig(energy_share=0.2)


@pytest.mark.slow
def test_tiny_edit_converges_ci():
    """The ci preset's bar twist (90 degrees): handles, which move by up to 0.087, reached both ways to
    below 5e-3 (the identity flow, where training starts, misses them by up to 0.087)."""
    h = shapes.editing_handles("bar", "twist", 90)
    r = E.edit("bar", h, preset="ci", device="cpu")
    err = r.handle_errors()
    moved = np.linalg.norm(h["targets"] - h["handles"], axis=1)
    assert moved.max() > 0.08
    assert err["forward"].max() < 5e-3 and err["backward"].max() < 5e-3, err
    last = r.history[-1]
    assert {"handles", "bending", "stretching", "time"} <= set(last)
    assert all(math.isfinite(last[k]) for k in ("bending", "stretching", "time"))
    assert r.trainer.meta["task"] == "edit"


def test_seeds_reproduce_and_resume_is_exact(tmp_path):
    h = shapes.editing_handles("bar", "bend", 60)
    kw = dict(preset="ci", steps=6, batch_size=80, restart_at=None, device="cpu")
    a = E.edit("bar", h, **kw)
    b = E.edit("bar", h, **kw)
    c = E.edit("bar", h, **{**kw, "seed": 1})
    sa, sb, sc = (r.trainer.model.state_dict() for r in (a, b, c))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)
    ckpt = tmp_path / "edit.pt"
    E.edit("bar", h, checkpoint=ckpt, **{**kw, "steps": 3})
    d = E.edit("bar", h, checkpoint=ckpt, resume=True, **kw)
    assert d.trainer.step == 6
    sd = d.trainer.model.state_dict()
    assert all(torch.equal(sa[k], sd[k]) for k in sa)
    with pytest.raises(ValueError, match="different task"):
        E.edit("bar", shapes.editing_handles("bar", "twist", 90), checkpoint=ckpt, resume=True, **kw)


def test_errors_say_what_was_expected():
    assert E.EditConfig(time_weight="authors").lambda_T == 1.0 and E.EditConfig().lambda_T == 10.0
    with pytest.raises(ValueError, match="time_weight"):
        E.EditConfig(time_weight="fast")
    with pytest.raises(ValueError, match="energy_times"):
        E.EditConfig(energy_times="middle")
    with pytest.raises(ValueError, match="handles must be > 0"):
        E.EditConfig(handles=0)
    with pytest.raises(TypeError, match="unknown EditConfig"):
        E.edit("bar", np.zeros((2, 3)), np.zeros((2, 3)), config={"bend": 1.0})
    with pytest.raises(ValueError, match="targets must have"):
        E.edit("bar", np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="targets are missing"):
        E.edit("bar", np.zeros((2, 3)))
    with pytest.warns(E.EditWarning, match="not on S"):
        E.build_edit_trainer("bar", np.zeros((2, 3)), np.ones((2, 3)), "ci")
    with pytest.raises(ValueError, match="unknown edit preset"):
        E.edit_config("huge")
