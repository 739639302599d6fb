"""INSD (efis_nb.baselines.insd): the authors' networks, the Euler path, the three phases and their losses,
the use of correspondences, and the errors. Its target on circle -> star is in tests/test_peers.py."""
import math

import numpy as np
import pytest
import torch

from efis_nb.baselines import insd, table4
from efis_nb.baselines.insd import INSD_WEIGHTS, INSDField, insd_keyframes
from efis_nb.baselines.peers import fit_peer
from efis_nb.morphing.correspondence import radial_correspondences

pytestmark = [pytest.mark.filterwarnings("ignore:level 0.0 is not crossed:UserWarning"),
              pytest.mark.filterwarnings("ignore:the surface is cut by the grid box:UserWarning")]


def _constant_velocity(field: INSDField, c) -> None:
    """Make V(x) = c everywhere (the last layer's weights zero, its bias c)."""
    last = field.velocity_net.linears[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.as_tensor(c, dtype=last.bias.dtype))


def test_networks_are_the_authors():
    f = INSDField(3, 256, 8, 10, generator=torch.Generator().manual_seed(0))
    widths = [(lin.in_features, lin.out_features) for lin in f.implicit.linears]
    # (x, t) in; the input joins again before the 4th hidden layer, which is narrower by the input's width
    assert widths == [(4, 256), (256, 256), (256, 256), (260, 252), (252, 256), (256, 256), (256, 256),
                      (256, 256), (256, 1)]
    vel = [(lin.in_features, lin.out_features) for lin in f.velocity_net.linears]
    assert vel == [(3, 256)] + [(256, 256)] * 7 + [(256, 3)]
    # geometric initialisation: a rough distance to the unit sphere (negative inside, positive outside, growing
    # with |x|); the first layer does not see t (its time column is zero; the skip layer does)
    x = torch.rand(2000, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    r = x.norm(dim=1)
    with torch.no_grad():
        v = f(x, 0.0)
        assert float(torch.corrcoef(torch.stack([v, r]))[0, 1]) > 0.8
        assert float(f(torch.zeros(1, 3), 0.5)) < -0.3 and bool((f(1.6 * x / r[:, None], 0.5) > 0).all())
    plain = INSDField(3, 256, 8, 10, generator=torch.Generator().manual_seed(0)).velocity_net
    with torch.no_grad():                      # the velocity has the default (not geometric) initialisation
        assert float(plain(x).norm(dim=1).mean()) < 0.2
    assert torch.equal(f.implicit.linears[0].weight[:, 3], torch.zeros(256))


def test_euler_path_and_carry_follow_the_velocity():
    f = INSDField(2, 16, 3, 10, generator=torch.Generator().manual_seed(0)).double()
    c = torch.tensor([0.03, -0.01], dtype=torch.float64)
    _constant_velocity(f, c)
    x = torch.rand(20, 2, dtype=torch.float64)
    path = f.euler_path(x)
    assert len(path) == 11
    torch.testing.assert_close(path[-1], x + 10 * c, rtol=0, atol=1e-12)
    moved = f.carry(x.numpy(), [0.0, 0.35, 1.0])
    np.testing.assert_allclose(moved[0], x.numpy(), atol=0)
    np.testing.assert_allclose(moved[1], (x + 3.5 * c).numpy(), atol=1e-12)    # linear between steps
    np.testing.assert_allclose(moved[2], (x + 10 * c).numpy(), atol=1e-12)
    # a non-constant velocity: the path is the Euler recursion, x_{k+1} = x_k + V(x_k)
    g = INSDField(2, 16, 3, 4, generator=torch.Generator().manual_seed(2)).double()
    with torch.no_grad():
        p = g.euler_path(x)
        for k in range(4):
            torch.testing.assert_close(p[k + 1], p[k] + g.velocity(p[k]), rtol=0, atol=1e-14)


def test_velocity_phase_matches_carried_points_to_their_partners():
    f = INSDField(2, 16, 3, 10, generator=torch.Generator().manual_seed(0)).double()
    c = torch.tensor([0.02, 0.01], dtype=torch.float64)
    _constant_velocity(f, c)
    src = torch.rand(8, 2, dtype=torch.float64)
    dst = src + torch.tensor([0.3, 0.0], dtype=torch.float64)
    mid = src + torch.tensor([0.1, 0.1], dtype=torch.float64)
    samples = torch.rand(5, 2, dtype=torch.float64)
    kt = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    total, terms = insd._velocity_loss(f, torch.stack([src, mid, dst]), kt, samples, INSD_WEIGHTS)
    at_half, at_end = src + 5 * c, src + 10 * c
    want = 0.5 * ((at_half - mid).pow(2).sum(1).mean() + (at_end - dst).pow(2).sum(1).mean())
    torch.testing.assert_close(terms["match"], want, rtol=1e-12, atol=0)
    torch.testing.assert_close(terms["laplacian"], c.pow(2).sum(), rtol=1e-12, atol=0)   # |V|^2 (lap V = 0)
    torch.testing.assert_close(total, 200 * want + 20 * c.pow(2).sum(), rtol=1e-12, atol=0)
    # matching velocity: the carried points land on their partners, the match term vanishes
    _constant_velocity(f, torch.tensor([0.03, 0.0], dtype=torch.float64))
    _, terms = insd._velocity_loss(f, torch.stack([src, dst]), kt[[0, 2]], samples, INSD_WEIGHTS)
    assert float(terms["match"].detach()) < 1e-24


def test_level_set_residual_vanishes_for_a_field_advected_by_the_velocity():
    """A field carried by the Euler path, f(x, t) = g(x - t T c) for V = c (a step of 1/T moves by c), has zero
    residual with the points' velocity T V (``consistent_lse``); the authors' term, with V, leaves (1 - T) <grad g, c>.
    R = 0 for a constant V."""
    f = INSDField(2, 16, 3, 10, generator=torch.Generator().manual_seed(0)).double()
    c = torch.tensor([0.02, -0.01], dtype=torch.float64)
    _constant_velocity(f, c)
    x = torch.rand(30, 2, dtype=torch.float64) - 0.5
    xs, vs, Js = insd._carried(f, x)
    assert len(xs) == 11 and float(Js[3].abs().max()) == 0.0
    # the package's field, pushed through the same residual with a hand-made advected implicit
    T = f.T

    class Advected(torch.nn.Module):
        dim = 2

        def forward(self, y, t):
            t = t if torch.is_tensor(t) else torch.full((y.shape[0],), float(t), dtype=y.dtype)
            return (y - t[:, None] * T * c).norm(dim=1) - 0.3

    fake = Advected()
    for k in (0, 4, 10):
        val, gx, gt = insd._f_and_grads(fake, xs[k], k / T)
        assert float((gt + T * (gx * vs[k]).sum(-1)).detach().abs().max()) < 1e-12
        authors = gt + (gx * vs[k]).sum(-1)
        torch.testing.assert_close(authors, (1 - T) * (gx * c).sum(-1), rtol=1e-12, atol=1e-14)
        assert float(authors.detach().abs().max()) > 0.01


def test_fit_runs_three_phases_and_carries_the_landmarks():
    a, b = radial_correspondences("circle", "star")
    res = fit_peer("insd", "circle", "star", preset="ci", landmarks=(a, b), steps=60, batch_size=200)
    phases = [e for e in res.events if e["event"] == "phase"]
    assert [e["message"].split("'")[1] for e in phases] == ["velocity", "implicit", "fine_tune"]
    assert [e["step"] for e in phases] == res.options["phase_starts"] == [0, 16, 48]
    h = res.history
    assert "match" in h[0] and "level_set" in h[20] and "eikonal" in h[-1]
    assert h[15]["match"] < 0.5 * h[0]["match"]            # the velocity learns to carry the landmarks
    assert res.best_step >= 48                             # the best weights are the last phase's
    assert res.options["n_correspondences"] == len(a) and res.options["keyframe_times"] == [0.0, 1.0]
    assert not res.is_flow
    moved = res.model.carry(a, [1.0])[0]
    assert moved.shape == a.shape


def test_correspondences_are_checked_and_required():
    with pytest.raises(ValueError, match="INSD needs correspondences"):
        fit_peer("insd", "circle", "star", preset="ci", steps=1)
    a = np.zeros((4, 2))
    with pytest.raises(ValueError, match=r"two \(K, d\) arrays of the same shape"):
        insd_keyframes(landmarks=(a, np.zeros((3, 2))))
    with pytest.raises(ValueError, match="increase from 0 to 1"):
        insd_keyframes(keyframes=([0.0, 0.7], np.zeros((2, 4, 2))))
    with pytest.raises(ValueError, match="must have 3 coordinates"):
        insd_keyframes(landmarks=(a, a), dim=3)
    with pytest.raises(ValueError, match="one of the two"):
        insd_keyframes(landmarks=(a, a), keyframes=([0.0, 1.0], np.zeros((2, 4, 2))))
    with pytest.raises(ValueError, match="finite"):
        insd_keyframes(landmarks=(np.full((4, 2), np.nan), a))
    with pytest.raises(ValueError, match="phases must be three shares"):
        fit_peer("insd", "circle", "star", preset="ci", steps=1, landmarks=(a, a), options={"phases": (1, 2)})
    with pytest.raises(ValueError, match="never train the implicit"):
        fit_peer("insd", "circle", "star", preset="ci", steps=1, landmarks=(a, a), options={"phases": (1, 0, 0)})
    with pytest.raises(ValueError, match="equalise_volumes=False"):
        fit_peer("nise", "circle", "star", preset="ci", steps=1, landmarks=(a, a), equalise_volumes=True)
    with pytest.raises(ValueError, match="steps .* must be >= 2"):
        INSDField(2, 8, 2, 1)


def test_field_methods_use_correspondences_implicitly():
    """LipMLP, NISE with keyframes: f(p, t)^2 at the tracked points joins the loss, and training lowers it."""
    times = np.array([0.0, 0.5, 1.0])
    ang = np.linspace(0, 2 * math.pi, 12, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], 1)
    pts = np.stack([0.5 * ring, 0.6 * ring, 0.7 * ring])
    for method, steps in (("lipmlp", 150), ("nise", 100)):
        res = fit_peer(method, "circle", "star", preset="ci", keyframes=(times, pts), steps=steps)
        assert "correspondences" in res.history[0], method
        assert res.history[-1]["correspondences"] < 0.5 * res.history[0]["correspondences"], method
        assert res.options["correspondences"].startswith("implicit")
        with torch.no_grad():
            direct = res.model(torch.as_tensor(pts[1], dtype=torch.float32), 0.5).pow(2).mean()
        assert float(direct) < res.history[0]["correspondences"]


def test_radial_correspondences_lie_on_both_shapes_on_one_ray():
    from efis_nb.surfaces import shapes

    for pair in (("circle", "star"), ("sphere", "rounded_box")):
        a, b = radial_correspondences(*pair, k=50)
        s0 = shapes.get(pair[0])
        with torch.no_grad():
            assert float(s0.implicit(torch.as_tensor(a)).abs().max()) < 1e-12      # on S0's zero set
        cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        np.testing.assert_allclose(cos, 1.0, atol=1e-12)                              # on the same ray
        assert 45 <= len(a) <= 60
    with pytest.raises(ValueError, match="star-shaped about the origin"):
        radial_correspondences("annulus", "star")


def test_insd_pair_measures_held_out_and_landmark_errors():
    from efis_nb.morphing import correspondence
    from efis_nb.surfaces import figure

    rest, walk = figure.figure_pose("rest", res=40), figure.figure_pose("walk", res=40)
    run = table4.insd_pair(rest, walk, fraction=0.02, preset="ci", steps=30, batch_size=200)
    assert run.column == "INSD" and run.result.method == "insd" and len(run.result.history) == 30
    assert len(run.train_idx) + len(run.held_idx) == len(rest.mesh.vertices)
    a, b = correspondence.vertex_pairs(rest, walk, run.held_idx)
    want = float(np.mean(np.sum((run.result.model.carry(a, [1.0])[0] - b) ** 2, axis=1)))
    assert run.error["mean"] == pytest.approx(want, rel=1e-9)
    assert run.extra["landmark_error"]["n"] == len(run.train_idx)
    text = correspondence.format_table3({walk.name: {"INSD": run}})
    assert "INSD" in text
    with pytest.raises(ValueError, match="INSD needs landmarks"):
        table4.insd_pair(rest, walk, fraction=0.0, preset="ci", steps=1)
