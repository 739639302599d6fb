"""The morphing peers of efis_nb.baselines.peers: each reaches its target on circle -> star, its field has the
interface of EFIS's MorphField (slices, meshing, filmstrips, scrubbers), seeds reproduce, bad inputs are refused.

Targets: the Chamfer distance of a method's own ends (efis_nb.baselines.peers.end_chamfer: the flow's
transported shapes for flows, the field's zero sets for LipMLP and NISE) against circle (t = 0) and star
(t = 1). The identity flow gives 0.0194 at t = 0 and 0.0176 at t = 1 on this pair (measured), and each
test checks that its method before training is above its threshold, so every threshold can fail. Sizes are
the ci preset's with fewer steps and smaller batches; no test has a time limit.
"""
import functools
import math

import numpy as np
import pytest
import torch

from efis_nb.baselines.flow_peers import PsiView, morph_backbone
from efis_nb.baselines.lipmlp import LipMLPField, LipschitzLinear
from efis_nb.baselines.ncf import NeuralConjugateFlow
from efis_nb.baselines.node import NODEFlow
from efis_nb.baselines.peers import NOT_BUILT, PEERS, end_chamfer, fit_peer
from efis_nb.morphing import fields, metrics
from efis_nb.morphing.correspondence import radial_correspondences
from efis_nb.morphing.fields import MorphField, SpaceTimeField
from efis_nb.surfaces import meshing

PAIR = ("circle", "star")

# An untrained field has no zero set in the box (inf Chamfer, which the targets test wants), and a
# briefly trained NISE field is still negative on the box's edge at in-between times: meshing says so.
pytestmark = [pytest.mark.filterwarnings("ignore:level 0.0 is not crossed:UserWarning"),
              pytest.mark.filterwarnings("ignore:the surface is cut by the grid box:UserWarning")]

#: method -> (training overrides, options, Chamfer threshold at each end)
TARGETS = {
    "lipmlp": ({"steps": 300}, {}, 0.012),
    "nise": ({"steps": 200}, {}, 2e-3),
    "neural_flow": ({"steps": 60, "batch_size": 200}, {}, 1e-3),
    "ncf": ({"steps": 60, "batch_size": 200}, {}, 0.014),
    "node": ({"steps": 30, "batch_size": 100}, {"node_steps": 4}, 0.01),
    # ADADIV needs the authors' training length (about 20,000 steps, 133 s at ci: BENCHMARKS.md) to reach the
    # star; not at test sizes: only its interface and its maths here
    "adadiv": ({"steps": 30, "lr": 5e-5}, {"warm_start": 100}, None),
    # INSD needs correspondences: the star's vertices and the circle's points on the same rays
    "insd": ({"steps": 300, "landmarks": radial_correspondences(*PAIR)}, {}, 0.01),
}
SLOW = {"ncf", "node"}


@functools.cache
def trained(method):
    overrides, options, _ = TARGETS[method]
    return fit_peer(method, *PAIR, preset="ci", options=options, **overrides)


@functools.cache
def untrained(method):
    overrides, options, _ = TARGETS[method]
    return fit_peer(method, *PAIR, preset="ci", options=options, **{**overrides, "steps": 1, "lr": 1e-12})


def _params(methods):
    return [pytest.param(m, marks=pytest.mark.slow) if m in SLOW else m for m in methods]


# ------------------------------------------------------------------------------------------ targets
@pytest.mark.parametrize("method", _params([m for m in PEERS if TARGETS[m][2] is not None]))
def test_each_method_reaches_its_target_which_an_untrained_model_misses(method):
    thr = TARGETS[method][2]
    before = end_chamfer(untrained(method), res=96)
    after = end_chamfer(trained(method), res=96)
    assert max(before["chamfer0"], before["chamfer1"]) > thr, (method, before)
    assert after["chamfer0"] < thr and after["chamfer1"] < thr, (method, after)
    res = trained(method)
    assert res.elapsed_s > 0 and len(res.history) == TARGETS[method][0]["steps"]
    assert res.history[-1]["total"] < res.history[0]["total"]


@functools.cache
def efis():
    from efis_nb.morphing.task import morph
    return morph(*PAIR, preset="ci", **TARGETS["neural_flow"][0])


def test_efis_measured_the_same_way_reaches_the_flow_threshold():
    q = end_chamfer(efis(), res=96)
    assert q["chamfer0"] < TARGETS["neural_flow"][2] and q["chamfer1"] < TARGETS["neural_flow"][2], q


def test_neural_flow_star_is_notebook_01s_recipe_and_lags_behind_efis():
    """fit_peer("neural_flow") is the recipe of notebook 01 (the Neural Flow under the EFIS morph's own loss
    closure, initialised from the seed); and its motion is held back near t = 0 (Sec. 6.1, Fig. 6)."""
    from efis_nb.baselines.neural_flow import NeuralFlow
    from efis_nb.morphing.task import morph
    from efis_nb.training.trainer import Trainer
    from efis_nb.viz import view2d

    ref = morph(*PAIR, preset="ci", steps=3, batch_size=100)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(ref.config.seed)
        nf = NeuralFlow(dim=2, preset=ref.config.flow_preset)
    recipe = Trainer(nf, ref.trainer.loss_fn, ref.config).fit()
    peer = fit_peer("neural_flow", *PAIR, preset="ci", steps=3, batch_size=100)
    assert [h["total"] for h in peer.history] == [h["total"] for h in recipe.history]
    times = np.linspace(0.0, 1.0, 21)
    curve = trained("neural_flow").source.polyline[0][:-1]
    half = {}
    for name, flow in (("nf", trained("neural_flow").flow), ("efis", efis().flow)):
        m = view2d.motion_profile(fields.trajectories(curve, flow, times))
        half[name] = float(np.interp(0.5, times, m))
    assert half["nf"] < 0.4 and half["nf"] < half["efis"] - 0.1, half


# ------------------------------------------------------------------------------------------ interface
@pytest.mark.parametrize("method", _params(PEERS))
def test_field_has_the_morph_field_interface(method):
    from efis_nb.viz import view2d

    res = trained(method)
    f = res.field()
    assert isinstance(f, SpaceTimeField) and f.dim == 2
    x = torch.rand(50, 2) * 2 - 1
    with torch.no_grad():
        v = f(x, 0.5)
        vt = f(x, torch.full((50,), 0.5))
        vc = f(x, torch.full((50, 1), 0.5))
        va = f.at(0.5)(x)
    assert v.shape == (50,) and torch.isfinite(v).all()
    torch.testing.assert_close(vt, v, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(vc, v, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(va, v, rtol=0, atol=0)
    frames = fields.mesh_sequence(f, [0.0, 0.5, 1.0], res=48, progress=False)
    assert len(frames) == 3 and all(isinstance(c, list) and len(c) >= 1 for c in frames)
    contours = meshing.extract_contours(f.at(0.25), res=48)
    assert contours and all(c.shape[1] == 2 for c in contours)
    for subject in (res, f):                   # the result itself (as a MorphResult) and its field
        fig = view2d.filmstrip(subject, (0.0, 0.5, 1.0), res=24)
        assert fig.frames.shape == (3, 24, 24) and np.isfinite(fig.frames).all()
    import matplotlib.pyplot as plt
    plt.close("all")
    w = view2d.scrub(f, times=[0.0, 0.5, 1.0], res=16, size=64, progress=False, show_shapes=False)
    assert w.frames.shape == (3, 16, 16)


@pytest.mark.parametrize("method", _params(["neural_flow", "ncf", "node"]))
def test_flow_methods_have_trajectories_flow_laws_and_modes(method):
    res = trained(method)
    assert res.is_flow and hasattr(res, "flow")
    pts = res.source.polyline[0][:40]
    traj = res.trajectories(pts, [0.0, 0.5, 1.0])
    assert traj.shape == (3, 40, 2)
    np.testing.assert_array_equal(traj[0], pts.astype(np.float32).astype(traj.dtype))   # exactly, in float32
    with torch.no_grad():           # S0 carried to t = 1 lies near S1
        d1 = res.g1(torch.as_tensor(traj[2], dtype=torch.float32)).abs().mean()
    assert float(d1) < 0.05, float(d1)
    assert isinstance(res.field("forw"), MorphField) and res.field("backw").mode == "backw"
    e_inv = metrics.inversion_error(res.flow, n=200, dim=2)
    e_group = metrics.group_error(res.flow, n=200, dim=2)
    tol = 1e-8 if method != "node" else 1e-3       # NODE: up to its fixed-step solver
    assert e_inv < tol and e_group < tol, (e_inv, e_group)


@pytest.mark.parametrize("method", ["lipmlp", "nise", "adadiv", "insd"])
def test_field_methods_have_one_field_and_no_trajectories(method):
    res = trained(method)
    assert not res.is_flow and not hasattr(res, "flow")
    assert res.field() is res.field(None) is res.model
    with pytest.raises(ValueError, match="forw"):
        res.field("forw")
    with pytest.raises(TypeError, match="no trajectories"):
        res.trajectories(np.zeros((3, 2)), [0.0, 1.0])


@pytest.mark.slow
def test_neural_flow_star_morphs_in_3d():
    res = fit_peer("neural_flow", "sphere", "rounded_box", preset="ci", steps=3, batch_size=100)
    f = res.field()
    assert f.dim == 3
    meshes = fields.mesh_sequence(f, [0.0, 0.5], res=16, progress=False)
    assert len(meshes) == 2 and len(meshes[1].faces) > 0
    assert res.trajectories(np.zeros((4, 3)), [0.0, 1.0]).shape == (2, 4, 3)


@pytest.mark.slow
def test_neural_flow_star_reaches_its_target_in_3d():
    """sphere -> rounded box, ci preset, 100 steps: Chamfer 2.9e-4 at both ends measured (EFIS the same),
    the identity flow 2.2e-2."""
    res = fit_peer("neural_flow", "sphere", "rounded_box", preset="ci", steps=100)
    q = end_chamfer(res, res=64)
    assert q["chamfer0"] < 2e-3 and q["chamfer1"] < 2e-3, q


# ------------------------------------------------------------------------------------------ pieces
@pytest.mark.parametrize("make, inv_tol", [(lambda: NeuralConjugateFlow(2, "ci"), 1e-10),   # a flow exactly
                                           # fixed steps (the morph's solver): each point's solve is
                                           # independent of the batch, so per-point Jacobians compare
                                           (lambda: NODEFlow(2, "ci", method="rk4", options={"step_size": 0.125}),
                                            2e-3)],          # RK4 error at 8 steps: 4.7e-4 measured
                         ids=["ncf", "node"])
def test_psi_view_is_the_backbones_flow_with_exact_derivatives(make, inv_tol):
    torch.manual_seed(0)
    backbone = make().double().perturb_(0.3, torch.Generator().manual_seed(1))
    view = PsiView(backbone)
    x = torch.rand(6, 2, dtype=torch.float64) * 2 - 1
    t = torch.rand(6, dtype=torch.float64)
    y = view.psi(x, t)[0]
    torch.testing.assert_close(y, backbone(x, 0.0, t))
    torch.testing.assert_close(view.psi_inv(y, t)[0], x, rtol=0, atol=inv_tol)
    assert (y - x).abs().max() > 1e-3                      # it moves points
    _y2, logdet, J, dt = view.psi_derivatives(x, t)
    for i in range(6):
        ti = t[i:i + 1]
        Ji = torch.autograd.functional.jacobian(lambda p, ti=ti: backbone(p[None], 0.0, ti)[0], x[i])
        torch.testing.assert_close(J[i], Ji, rtol=1e-6, atol=1e-8)
        torch.testing.assert_close(logdet[i], torch.linalg.slogdet(Ji)[1], rtol=1e-6, atol=1e-8)
        h = 1e-5
        fd = (backbone(x[i:i + 1], 0.0, t[i:i + 1] + h) - backbone(x[i:i + 1], 0.0, t[i:i + 1] - h))[0] / (2 * h)
        torch.testing.assert_close(dt[i], fd, rtol=1e-4, atol=1e-6)


def test_lipschitz_layers_bound_the_field():
    gen = torch.Generator().manual_seed(0)
    lin = LipschitzLinear(5, 7, gen)
    with torch.no_grad():
        lin.c.fill_(0.3)
        W, bound = lin.normalised_weight(), float(lin.lipschitz_bound())
    assert float(W.abs().sum(1).max()) <= bound * (1 + 1e-6)
    assert float(W.abs().sum(1).max()) > 0.99 * bound                  # the bound is attained
    f = LipMLPField(2, hidden=16, layers=3, generator=gen)
    with torch.no_grad():
        for layer in f.linears:
            layer.c.fill_(0.5)
        a, b = torch.rand(500, 3, generator=gen) * 2 - 1, torch.rand(500, 3, generator=gen) * 2 - 1
        ratio = (f(a[:, :2], a[:, 2]) - f(b[:, :2], b[:, 2])).abs() / (a - b).abs().max(1).values
        bound = float(f.lipschitz_bound())
    assert math.isclose(bound, float(torch.nn.functional.softplus(torch.tensor(0.5))) ** 4, rel_tol=1e-6)
    assert float(ratio.max()) <= bound * (1 + 1e-5)


def test_nise_loss_is_the_level_set_equation_with_the_interpolation_velocity():
    """f(x, s) = g1(x) + a s: df/ds = a, grad_x f = grad g1, so the LSE residual is
    a - 0.5 (g1 - f) exp(-f^2) |grad g1| = a + 0.5 a s exp(-f^2) |grad g1|; with a = 0 it vanishes."""
    from efis_nb.baselines.nise import NISEField, nise_loss
    from efis_nb.surfaces import shapes

    g0, g1 = shapes.get("circle").implicit, shapes.get("star").implicit

    class Exact(NISEField):
        a = 0.0

        def net(self, x, s):
            return g1(x) + self.a * s + 0.0 * self.linears[0].bias.sum()

    gen = torch.Generator().manual_seed(0)
    x = torch.rand(64, 2, generator=gen) * 2 - 1
    s = torch.cat([torch.full((16,), -1.0), torch.full((16,), 1.0), torch.rand(32, generator=gen) * 2 - 1])
    which = torch.cat([torch.zeros(16, dtype=torch.long), torch.ones(16, dtype=torch.long),
                       torch.full((32,), -1, dtype=torch.long)])
    f = Exact(2, 4, 1)
    _, terms = nise_loss(f, g0, g1, x, s, which, speed=0.5)
    assert float(terms["lse"].detach()) == 0.0
    on0 = which == 0
    with torch.no_grad():
        expected_data = ((g1(x) - g0(x)).pow(2) * on0).mean()        # only S0's points miss their target
    torch.testing.assert_close(terms["data"], expected_data, rtol=1e-6, atol=1e-9)
    f.a = 0.1
    _, terms = nise_loss(f, g0, g1, x, s, which, speed=0.5)
    xg = x.clone().requires_grad_(True)
    grad = torch.autograd.grad(g1(xg).sum(), xg)[0].norm(dim=-1)
    with torch.no_grad():
        fv = g1(x) + 0.1 * s
        expected = (0.1 + 0.5 * 0.1 * s * torch.exp(-fv ** 2) * grad).pow(2).mean()
    torch.testing.assert_close(terms["lse"], expected, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("dim", [2, 3])
def test_adadiv_velocity_is_divergence_free_on_the_zero_set(dim):
    """V = curl D + (1 - exp(-a f^2)) grad G: where f = 0 only the curl is left, and div curl = 0."""
    from efis_nb.baselines.adadiv import ADADIVField

    field = ADADIVField(dim, hidden=16, layers=2, w0=3.0, generator=torch.Generator().manual_seed(0)).double()
    x = (torch.rand(20, dim, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 2 - 1)
    t = torch.rand(20, dtype=torch.float64, generator=torch.Generator().manual_seed(2))

    def divergence(f_values):
        xg = x.clone().requires_grad_(True)
        V = field.velocity(xg, t, f_values)
        return sum(torch.autograd.grad(V[:, k].sum(), xg, retain_graph=True)[0][:, k] for k in range(dim))

    on_surface = divergence(torch.zeros(20, dtype=torch.float64))
    far = divergence(torch.full((20,), 10.0, dtype=torch.float64))        # band factor 1: grad G counts fully
    assert float(on_surface.abs().max()) < 1e-10
    assert float(far.abs().max()) > 1e-3


def test_adadiv_starts_as_the_source_and_equalises_volumes():
    res = fit_peer("adadiv", *PAIR, preset="ci", steps=1, lr=1e-12)
    assert res.config.equalise_volumes and res.options["warm_start"] == 500
    q = end_chamfer(res, res=96)
    assert q["chamfer0"] < 5e-3, q                    # f(., 0) is the source after the warm start ...
    assert q["chamfer1"] > 5 * q["chamfer0"], q        # ... and so is f(., 1), before any training


# ------------------------------------------------------------------------------------------ seeds
@pytest.mark.parametrize("method, kw", [("lipmlp", {"steps": 15}), ("nise", {"steps": 10}),
                                        ("neural_flow", {"steps": 3, "batch_size": 100}),
                                        ("adadiv", {"steps": 3, "options": {"warm_start": 5}})])
def test_seeds_reproduce(method, kw):
    a = fit_peer(method, *PAIR, preset="ci", seed=3, **kw)
    b = fit_peer(method, *PAIR, preset="ci", seed=3, **kw)
    c = fit_peer(method, *PAIR, preset="ci", seed=4, **kw)
    assert [h["total"] for h in a.history] == [h["total"] for h in b.history]
    x = torch.rand(64, 2, generator=torch.Generator().manual_seed(9)) * 2 - 1
    with torch.no_grad():
        va, vb, vc = (r.field()(x, 0.4) for r in (a, b, c))
    torch.testing.assert_close(va, vb, rtol=0, atol=0)
    assert (va - vc).abs().max() > 1e-6


@pytest.mark.slow
def test_bench_peers_runs_end_to_end(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    env = {**os.environ, "EFIS_BENCH_RESULTS": str(tmp_path), "EFIS_PROGRESS": "0", "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "bench_peers.py", "--steps", "2", "--batch", "100", "--methods", "lipmlp",
                    "nise@1e-4"], cwd=bench, env=env, check=True, capture_output=True)
    rows = json.loads((tmp_path / "peers.json").read_text())["rows"]
    assert {"identity flow", "EFIS (before lipmlp)", "lipmlp", "nise@1e-4"} <= set(rows)
    assert rows["nise@1e-4"]["lr"] == 1e-4 and rows["lipmlp"]["steps"] == 2
    assert rows["lipmlp"]["time_ratio"] > 0


def test_bench_peers_compares_a_pair_with_notebook_06s_table(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    env = {**os.environ, "EFIS_BENCH_RESULTS": str(tmp_path), "EFIS_PROGRESS": "0", "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "bench_peers.py", "--compare", "sphere", "rounded_box", "--steps", "2",
                          "--batch", "100", "--res", "20", "--methods", "lipmlp"], cwd=bench, env=env, check=True,
                         capture_output=True, text=True).stdout
    rows = json.loads((tmp_path / "peers_compare.json").read_text())["rows"]
    assert [r["name"] for r in rows] == ["EFIS", "lipmlp"] and rows[0]["steps"] == 2
    assert rows[0]["distortion"]["times"] == [0.5, 1.0] and rows[1]["distortion"] is None
    assert "| method |" in out and "| no map |" in out


# ------------------------------------------------------------------------------------------ comparison table
def test_paper_table1_is_the_papers_and_gives_ratios_to_efis():
    from efis_nb.baselines.peers import PAPER_TABLE1, PAPER_TABLE1_SOURCE, paper_time_ratios

    assert "Table 1" in PAPER_TABLE1_SOURCE and len(PAPER_TABLE1) == 6
    assert PAPER_TABLE1["falcon-witch"] == {"efis": 8139, "nise": 3329, "lipmlp": 2576, "adadiv": 9279}
    assert PAPER_TABLE1["Faust1-5"]["adadiv"] == 3329
    nise = paper_time_ratios("NISE")
    assert set(nise) == set(PAPER_TABLE1) and abs(nise["falcon-witch"] - 3329 / 8139) < 1e-12
    assert all(r < 1 for r in nise.values())                     # NISE is faster than EFIS on every pair
    assert paper_time_ratios("neural_flow") == {} and paper_time_ratios("node") == {}


@functools.cache
def _small_comparison():
    from efis_nb.morphing.task import morph
    return {"EFIS": morph(*PAIR, preset="ci", steps=3, batch_size=100),
            "NeuralFlow*": fit_peer("neural_flow", *PAIR, preset="ci", steps=3, batch_size=100),
            "LipMLP": fit_peer("lipmlp", *PAIR, preset="ci", steps=5)}


def test_compare_methods_rows_and_their_table():
    from efis_nb.baselines.peers import compare_methods, format_comparison, has_trajectories, motion_share

    runs = _small_comparison()
    assert has_trajectories(runs["EFIS"]) and has_trajectories(runs["NeuralFlow*"])
    assert not has_trajectories(runs["LipMLP"])
    with pytest.raises(TypeError, match="no trajectories"):
        motion_share(runs["LipMLP"])
    rows = {r["name"]: r for r in compare_methods(runs, res=48, n_samples=500, group_n=300)}
    assert list(rows) == ["EFIS", "NeuralFlow*", "LipMLP"]
    efis, nf, lip = rows["EFIS"], rows["NeuralFlow*"], rows["LipMLP"]
    assert efis["method"] == "efis" and nf["method"] == "neural_flow" and lip["method"] == "lipmlp"
    assert efis["time_ratio"] == 1.0 and efis["steps"] == 3 and lip["steps"] == 5
    assert abs(lip["time_ratio"] - runs["LipMLP"].elapsed_s / runs["EFIS"].elapsed_s) < 1e-12
    assert efis["group_law"] and efis["E_group"] < 1e-9          # a flow by construction: round-off
    assert lip["group_law"] is False and lip["E_group"] is None and lip["motion_share"] is None
    assert 0.0 < efis["motion_share"] < 1.5 and efis["motion_share"] == motion_share(runs["EFIS"])
    assert nf["paper_ratio"] is None and nf["paper_ratio_range"] is None
    assert abs(lip["paper_ratio"] - 2576 / 8139) < 1e-12 and lip["paper_ratio_range"][1] > 2
    assert efis["curves"] == [1, 1, 1, 1, 1]                   # a flow carries the circle: one curve at every t
    assert all(isinstance(n, int) for n in lip["curves"]) and len(lip["curves"]) == 5
    md = format_comparison(list(rows.values()))
    lines = md.splitlines()
    assert len(lines) == 5 and lines[0].startswith("| method |") and "| 1 1 1 1 1 |" in lines[2]
    assert "not in Table 1" in lines[3] and "0.32 (falcon-witch)" in lines[4] and "no (no map)" in lines[4]
    assert len(format_comparison(list(rows.values()), markdown=False).splitlines()) == 5
    with pytest.raises(KeyError, match="reference"):
        compare_methods(runs, reference="NISE")
    halved = compare_methods(runs, reference_s=runs["EFIS"].elapsed_s / 2, res=32, n_samples=200, group_n=50)
    assert abs(halved[0]["time_ratio"] - 2.0) < 1e-12


def test_zero_level_curves_count_what_a_field_shows():
    from efis_nb.baselines.peers import zero_level_curves

    runs = _small_comparison()
    assert zero_level_curves(runs["EFIS"], (0.0, 1.0), res=48) == [1, 1]

    class Flat:                                         # a "field method" whose field has no zero set
        source, method, is_flow = runs["LipMLP"].source, "lipmlp", False

        @staticmethod
        def field():
            return type("F", (), {"dim": 2, "at": staticmethod(lambda t: (lambda x: x[:, 0] * 0 + 1.0))})()

    assert zero_level_curves(Flat(), (0.0, 0.5), res=16) == [0, 0]


def test_filmstrips_draw_one_row_per_method():
    import matplotlib.pyplot as plt

    from efis_nb.viz import view2d

    runs = _small_comparison()
    fig = view2d.filmstrips(runs, (0.0, 0.5, 1.0), res=20, trajectories=runs["EFIS"].source.polyline[0][:4])
    assert set(fig.frames) == set(runs) and all(v.shape == (3, 20, 20) for v in fig.frames.values())
    assert len(fig.axes) == 3 * 3 + 3                              # panels and one colour bar per row
    forw = view2d.filmstrip(runs["EFIS"], (0.0, 0.5, 1.0), res=20, mode="forw")
    np.testing.assert_array_equal(fig.frames["EFIS"], forw.frames)
    lip = view2d.filmstrip(runs["LipMLP"].field(), (0.0, 0.5, 1.0), res=20)
    np.testing.assert_array_equal(fig.frames["LipMLP"], lip.frames)
    plt.close("all")
    with pytest.raises(ValueError, match="at least one entry"):
        view2d.filmstrips({}, (0.0,))


# ------------------------------------------------------------------------------------------ errors
def test_bad_inputs_give_clear_errors():
    with pytest.raises(ValueError, match="unknown morphing method 'efis2'"):
        fit_peer("efis2", *PAIR, preset="ci", steps=1)
    for name in NOT_BUILT:
        with pytest.raises(NotImplementedError, match=name.upper()):
            fit_peer(name, *PAIR, preset="ci", steps=1)
    with pytest.raises(TypeError, match="method must be a str"):
        fit_peer(3, *PAIR)
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['w0'\] for 'lipmlp'"):
        fit_peer("lipmlp", *PAIR, preset="ci", steps=1, options={"w0": 3})
    with pytest.raises(ValueError, match="weights are EFIS's loss weights"):
        fit_peer("nise", *PAIR, preset="ci", steps=1, weights={"iso": 0.0})
    with pytest.raises(ValueError, match="alpha must be a finite number >= 0"):
        fit_peer("lipmlp", *PAIR, preset="ci", steps=1, options={"alpha": -1.0})
    with pytest.raises(ValueError, match="time_range"):
        fit_peer("nise", *PAIR, preset="ci", steps=1, options={"time_range": (0.5, 0.2)})
    with pytest.raises(ValueError, match="even dimension"):
        morph_backbone("ncf", 3, "ci")
    with pytest.raises(ValueError, match="node_solver"):
        morph_backbone("node", 2, "ci", node_solver="euler")
    with pytest.raises(ValueError, match="node_steps"):
        morph_backbone("node", 2, "ci", node_steps=0)
    with pytest.raises(ValueError, match="unknown training preset"):
        fit_peer("lipmlp", *PAIR, preset="fast", steps=1)
    f = LipMLPField(2, 8, 2)
    with pytest.raises(ValueError, match=r"\(N, 2\) tensor"):
        f(torch.zeros(4, 3), 0.5)
    with pytest.raises(ValueError, match=r"t must be a scalar or have shape \(4,\)"):
        f(torch.zeros(4, 2), torch.zeros(5))
    with pytest.raises(ValueError, match="activation"):
        LipMLPField(2, 8, 2, activation="gelu")


def test_zero_set_over_t_topology_and_enclosed_area():
    from efis_nb.baselines.peers import zero_level_curves, zero_set_over_t

    runs = _small_comparison()
    zs = zero_set_over_t(runs["EFIS"], (0.0, 1.0), res=96)
    assert zs["topology"] == [1, 1] and zs["measure"].shape == (2,)
    # at t = 0, f0 = g0 exactly (phi((x, 0), 0) = x): the circle of radius 0.6, area pi 0.36
    assert abs(zs["measure"][0] / (math.pi * 0.36) - 1) < 0.01
    lip = zero_set_over_t(runs["LipMLP"], (0.0, 0.5, 1.0), res=48)
    assert lip["topology"] == zero_level_curves(runs["LipMLP"], (0.0, 0.5, 1.0), res=48)

    class Flat:                                         # a field method whose field has no zero set
        source, method, is_flow = runs["LipMLP"].source, "lipmlp", False

        @staticmethod
        def field():
            return type("F", (), {"dim": 2, "__call__": lambda self, x, t: x[:, 0] * 0 + 1.0,
                                  "at": lambda self, t: (lambda x: x[:, 0] * 0 + 1.0)})()

    flat = zero_set_over_t(Flat(), (0.0, 0.5), res=16)
    assert flat["topology"] == [0, 0] and np.array_equal(flat["measure"], [0.0, 0.0])


@functools.cache
def _small_comparison_3d():
    from efis_nb.morphing.task import morph
    return {"EFIS": morph("sphere", "rounded_box", preset="ci", steps=3, batch_size=100),
            "LipMLP": fit_peer("lipmlp", "sphere", "rounded_box", preset="ci", steps=3, batch_size=100)}


def test_zero_set_over_t_and_the_table_in_3d():
    from efis_nb.baselines.peers import compare_methods, format_comparison, zero_set_over_t
    from efis_nb.surfaces import implicit

    runs = _small_comparison_3d()
    zs = zero_set_over_t(runs["EFIS"], (0.0, 1.0), res=40)
    assert zs["topology"] == [(1, 0), (1, 0)]                       # a sphere carried by a flow
    assert len(zs["frames"]) == 2 and abs(zs["frames"][0].volume - zs["measure"][0]) < 1e-12
    assert abs(zs["measure"][0] / (4 / 3 * math.pi * 0.6 ** 3) - 1) < 0.03     # f0(., 0) = g0: the sphere's volume

    class Big:                                          # a field whose zero set (radius 1.5) is cut by the box
        source, method, is_flow = runs["LipMLP"].source, "lipmlp", False

        @staticmethod
        def field():
            s = implicit.Sphere(1.5)
            return type("F", (), {"dim": 3, "__call__": lambda self, x, t: s(x), "at": lambda self, t: s})()

    big = zero_set_over_t(Big(), (0.5,), res=16)                   # (the meshing's warning is the answer: silenced)
    assert big["topology"] == [None] and np.isnan(big["measure"][0])
    rows = compare_methods(runs, res=32, n_samples=300, group_n=100, topology_times=(0.0, 0.5, 1.0))
    assert rows[0]["curves"] == [(1, 0)] * 3 and len(rows[0]["volume"]) == 3 and rows[0]["volume"][0] > 0.8
    lines = format_comparison(rows).splitlines()
    assert "| components/genus over t | volume over t |" in lines[0] and "| 1/0 1/0 1/0 |" in lines[2]


# ------------------------------------------------------------------------------------------ advected distortion
class _ExactFlow(torch.nn.Module):
    """A hand-made flow x(t) = (1 + (s - 1) t) R(t) x with R(t) the rotation by t * degrees about the last axis:
    its strain and area change are known exactly (|s(t) - 1| and 2 |log s(t)| in 3D, whatever the rotation)."""

    def __init__(self, dim, s=1.0, degrees=0.0):
        super().__init__()
        self.dim, self.s, self.degrees = dim, float(s), float(degrees)
        self.dummy = torch.nn.Parameter(torch.zeros((), dtype=torch.float64))     # the dtype trajectories reads

    def _matrix(self, t):
        a = math.radians(self.degrees) * float(t)
        r = torch.eye(self.dim, dtype=torch.float64)
        r[:2, :2] = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
        return (1.0 + (self.s - 1.0) * float(t)) * r

    def psi(self, z, t):
        return z @ self._matrix(t).T, None

    def psi_inv(self, x, t):
        return x @ torch.linalg.inv(self._matrix(t)).T, None


def _exact_result(shape_name, **kw):
    from efis_nb.surfaces import shapes
    shape = shapes.get(shape_name)
    return type("Exact", (), {"source": shape, "is_flow": True, "method": "exact",
                              "flow": _ExactFlow(shape.dim, **kw)})()


@pytest.mark.parametrize("shape_name", ["sphere", "circle"])
def test_advected_distortion_of_exact_maps(shape_name):
    from efis_nb.baselines.peers import advected_distortion

    three_d = shape_name == "sphere"
    scaled = advected_distortion(_exact_result(shape_name, s=1.3), (0.0, 0.5, 1.0))
    assert scaled["times"] == [0.0, 0.5, 1.0] and scaled["n_edges"] > 100
    # a uniform scaling by s(t) = 1 + 0.3 t stretches every edge by |s(t) - 1|: 0, 0.15, 0.3
    np.testing.assert_allclose(scaled["strain_median"], [0.0, 0.15, 0.3], atol=1e-9)
    np.testing.assert_allclose(scaled["strain_p90"], [0.0, 0.15, 0.3], atol=1e-9)
    if three_d:                                    # and every triangle's area by s(t)^2
        assert scaled["n_faces"] > 100
        np.testing.assert_allclose(scaled["log_area_median"], [0.0, 2 * math.log(1.15), 2 * math.log(1.3)],
                                   atol=1e-9)
    else:
        assert scaled["log_area_median"] is None and scaled["n_faces"] == 0
    rigid = advected_distortion(_exact_result(shape_name, degrees=120.0))
    assert max(rigid["strain_median"] + rigid["strain_p90"]) < 1e-9                   # a rotation keeps lengths
    assert rigid["log_area_median"] is None or max(rigid["log_area_median"]) < 1e-9   # and areas
    both = advected_distortion(_exact_result(shape_name, s=0.8, degrees=90.0), (1.0,))
    np.testing.assert_allclose(both["strain_median"] + both["strain_p90"], [0.2, 0.2], atol=1e-9)


def test_advected_distortion_of_a_stretch_spreads_between_its_edges():
    from efis_nb.baselines.peers import advected_distortion

    res = _exact_result("sphere")
    res.flow.psi = lambda z, t: (z * torch.tensor([1.0 + t, 1.0, 1.0], dtype=torch.float64), None)
    res.flow.psi_inv = lambda x, t: (x / torch.tensor([1.0 + t, 1.0, 1.0], dtype=torch.float64), None)
    d = advected_distortion(res, (1.0,))       # x doubled: an edge along x strains by 1, across x by 0
    assert 0.05 < d["strain_median"][0] < d["strain_p90"][0] < 1.0
    assert 0.05 < d["log_area_median"][0] < math.log(2) + 1e-9          # no triangle more than doubles


def test_advected_distortion_is_none_for_field_methods_and_a_column_of_the_table():
    from efis_nb.baselines.peers import advected_distortion, compare_methods, format_comparison

    runs = _small_comparison()
    assert advected_distortion(runs["LipMLP"]) is None
    with pytest.raises(ValueError, match=r"times must be a non-empty sequence of times in \[0, 1\], got \[1.5\]"):
        advected_distortion(runs["EFIS"], (1.5,))
    rows = compare_methods(runs, res=32, n_samples=200, group_n=50, distortion_times=(1.0,))
    efis, lip = rows[0]["distortion"], rows[2]["distortion"]
    assert lip is None and efis == advected_distortion(runs["EFIS"], (1.0,))
    assert efis["times"] == [1.0] and 0.0 < efis["strain_median"][0] <= efis["strain_p90"][0] < 1.0
    lines = format_comparison(rows).splitlines()
    assert "| advected curve: segment strain median/p90 |" in lines[0]
    assert f"| t=1: {efis['strain_median'][0]:.3f}/{efis['strain_p90'][0]:.3f} |" in lines[2]
    assert "| no map | no (f(x, t) only) |" in lines[4]
    rows3 = compare_methods(_small_comparison_3d(), res=32, n_samples=200, group_n=50, topology_times=(0.0, 1.0))
    d3 = rows3[0]["distortion"]
    assert d3["times"] == [0.5, 1.0] and all(np.isfinite(d3["log_area_median"])) and rows3[1]["distortion"] is None
    assert 0.0 < d3["strain_median"][0] <= d3["strain_p90"][0] < 0.5         # 3 steps from the initial flow
    header3 = format_comparison(rows3).splitlines()[0]
    assert "| advected mesh: edge strain median/p90, \\|log(A'/A)\\| median |" in header3       # "|" escaped
