"""The verdict of a morph (efis_nb.morphing.verdict), the grids seeded by the flow (meshing.seeded_grid,
fields.frame_seeds) that make its frame checks cheap, and the verdict line and --strict of the CLI."""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch
import yaml

from efis_nb.flow.efis_flow import EFISFlow
from efis_nb.morphing import fields, verdict
from efis_nb.runs.cli import main
from efis_nb.surfaces import implicit, meshing, shapes
from efis_nb.surfaces.topology import field_topology

L = 2.5                                         # a normalised shape's diagonal: limits 1e-3 and 0.05
ENDS_OK = {"forw_t1_vs_target": {"chamfer": 2e-4, "hausdorff": 0.03},
           "backw_t0_vs_source": {"chamfer": 3e-4, "hausdorff": 0.04}}
FLOORS = {k: {"chamfer": 1e-5, "hausdorff": 0.01} for k in ENDS_OK}
SIZES = {k: L for k in ENDS_OK}
SPHERE = {"components": 1, "genus": [0]}


def frames(n=11, bad=()):
    out = []
    for k in range(n):
        t = round(k / (n - 1), 10)
        if t in bad:
            out.append({"t": t, "components": 3, "genus": [0, 0, 2], "components_checked": 2, "genus_checked": [0, 2]})
        else:
            out.append({"t": t, "components": 2, "genus": [0, 0], "components_checked": 1, "genus_checked": [0]})
    return out


# ------------------------------------------------------------------------------------------ judge
def test_a_good_morph_passes():
    v = verdict.judge(ENDS_OK, FLOORS, SIZES, frames(), SPHERE)
    assert v.passed and bool(v) and v.advice == []
    assert v.message == "verdict: passed (end distances within their limits, one topology at all 11 checked times)"
    limits = {c["name"]: c["limit"] for c in v.checks if "limit" in c}
    assert limits["forw_t1_vs_target.chamfer"] == pytest.approx((verdict.CHAMFER_REL * L) ** 2)
    assert limits["forw_t1_vs_target.chamfer"] == pytest.approx(1e-3, rel=0.01)
    assert limits["backw_t0_vs_source.hausdorff"] == pytest.approx(0.05)
    assert len(v.checks) == 4 + 11
    json.dumps(v.to_dict())                         # what metrics.json stores


def test_each_failure_is_named_in_one_line_with_what_to_try():
    ends = {**ENDS_OK, "forw_t1_vs_target": {"chamfer": 2.1e-3, "hausdorff": 0.2}}
    run = {"stop_reason": "completed", "steps": 200, "steps_planned": 200, "preset": "laptop"}
    v = verdict.judge(ends, FLOORS, SIZES, frames(bad=(0.2, 0.3, 0.4, 0.7)), SPHERE, run=run)
    assert not v.passed and "\n" not in v.message and "\n" not in str(v)
    assert v.message.startswith("verdict: FAILED: ")
    assert "forward Chamfer 0.0021 > 0.001" in v.message and "forward Hausdorff 0.2 > 0.05" in v.message
    assert "backward" not in v.message
    assert ("checked topology at t = 0.2-0.4, 0.7 is 2 components of genus 0, 2 (source: 1 component of genus 0)"
            in v.message)
    tips = "; ".join(v.advice)
    assert "train.steps: 1000" in tips and "bigger flow" in tips and "preset: paper" in tips
    assert str(v).startswith(v.message + "; try: ")


def test_advice_follows_how_the_run_stopped():
    ends = {**ENDS_OK, "backw_t0_vs_source": {"chamfer": 5e-3, "hausdorff": 0.3}}
    budget = verdict.judge(ends, FLOORS, SIZES, frames(), SPHERE,
                           run={"stop_reason": "time budget of 300 s reached after 2000 of 100000 steps",
                                "steps": 2000, "time_budget_s": 300.0, "preset": "laptop"})
    assert "train.time_budget_s: 600" in budget.advice[0]
    topo_only = verdict.judge(ENDS_OK, FLOORS, SIZES, frames(bad=(0.5,)), SPHERE, run={"preset": "paper"})
    assert not topo_only.passed and "t = 0.5 " in topo_only.message
    assert any("finer topology check" in a for a in topo_only.advice)
    assert not any("preset: paper" in a for a in topo_only.advice)


def test_a_pair_with_handles_that_was_not_turned_is_told_to_turn_it():
    ring = {"components": 1, "genus": [1]}
    bad = [{**f, "genus_checked": [1] if f["t"] < 0.5 else [3]} for f in frames()]
    for f in bad:
        f["genus"] = [1, 0]
    as_given = verdict.judge(ENDS_OK, FLOORS, SIZES, bad, ring, run={"preset": "laptop", "aligned": False})
    assert not as_given.passed and any("align: principal_axes" in a for a in as_given.advice)
    turned = verdict.judge(ENDS_OK, FLOORS, SIZES, bad, ring, run={"preset": "laptop", "aligned": True})
    assert not any("align" in a for a in turned.advice)
    genus0 = verdict.judge(ENDS_OK, FLOORS, SIZES, frames(bad=(0.5,)), SPHERE, run={"aligned": False})
    assert not any("align" in a for a in genus0.advice)


def test_the_floor_raises_a_limit_and_nan_fails():
    floors = {**FLOORS, "forw_t1_vs_target": {"chamfer": 1.5e-3, "hausdorff": 0.08}}
    ends = {**ENDS_OK, "forw_t1_vs_target": {"chamfer": 1.9e-3, "hausdorff": 0.09}}
    v = verdict.judge(ends, floors, SIZES, frames(), SPHERE)
    assert v.passed                                  # within floor + half the size tolerance
    limits = {c["name"]: c["limit"] for c in v.checks if "limit" in c}
    assert limits["forw_t1_vs_target.hausdorff"] == pytest.approx(0.08 + 0.5 * 0.05)
    worse = verdict.judge({**ends, "forw_t1_vs_target": {"chamfer": 2.1e-3, "hausdorff": 0.09}}, floors, SIZES,
                          frames(), SPHERE)
    assert not worse.passed and any("finer fit" in a for a in worse.advice)
    empty = {**ENDS_OK, "forw_t1_vs_target": {"chamfer": math.nan, "hausdorff": math.nan}}
    assert not verdict.judge(empty, FLOORS, SIZES, frames(), SPHERE).passed


def test_expected_topology_of_shapes():
    assert verdict.expected_topology(shapes.get("torus", res=48)) == {"components": 1, "genus": [1]}
    assert verdict.expected_topology(shapes.get("sphere", res=32)) == SPHERE
    assert verdict.expected_topology(shapes.get("circle")) == {"solids": 1, "holes": 0}
    rec = {"t": 0.5, "solids": 1, "holes": 1}
    assert verdict.frame_topology(rec) == {"solids": 1, "holes": 1}


# ------------------------------------------------------------------------------------------ seeded grids
def random_flow(seed=0, scale=0.4):
    torch.manual_seed(seed)
    flow = EFISFlow(dim=3, preset="ci").double()
    return flow.perturb_(scale, torch.Generator().manual_seed(seed)).eval()


@pytest.mark.parametrize(("mode", "scale"), [("forw", 0.15), ("backw", 0.15), ("meanw", 0.15), ("forw", 0.4)])
def test_seeded_grid_gives_the_full_grids_mesh(mode, scale):
    # scale 0.4: a wild flow that carries parts of the frame out of the box (a surface cut by the box edge)
    s0, s1 = shapes.get("torus", res=48), shapes.get("rounded_box", res=48)
    flow = random_flow(scale=scale)
    field = fields.MorphField(flow, s0.implicit.double(), s1.implicit.double(), mode)
    p0, p1 = verdict.seed_points(s0.mesh, 4000), verdict.seed_points(s1.mesh, 4000)
    at = field.at(0.4)
    seeds = fields.frame_seeds(field, 0.4, p0, p1)
    grid, stats = meshing.seeded_grid(at, seeds, 48, 1.2)
    full = meshing.evaluate_grid(at, 48, 1.2, progress=False)
    assert np.array_equal(grid >= 0, full >= 0)
    crossed = np.zeros(full.shape, dtype=bool)    # both ends of every grid edge the surface crosses are exact
    for a in range(3):
        lo, hi = [slice(None)] * 3, [slice(None)] * 3
        lo[a], hi[a] = slice(0, -1), slice(1, None)
        change = (full[tuple(lo)] >= 0) != (full[tuple(hi)] >= 0)
        crossed[tuple(lo)] |= change
        crossed[tuple(hi)] |= change
    assert crossed.sum() > 1000 and np.array_equal(grid[crossed], full[crossed])
    if scale < 0.2:
        assert stats["fraction"] < 0.45, stats     # res 48; 5-7 % at res 96
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")            # a frame cut by the box: the same open mesh from both
        a, b = (meshing.extract_mesh(g, bound=1.2) for g in (grid, full))
    assert np.array_equal(a.faces, b.faces) and np.allclose(a.vertices, b.vertices)


def test_frame_seeds_lie_on_the_frames_zero_set():
    s0, s1 = shapes.get("sphere", res=32), shapes.get("torus", res=48)
    flow = random_flow(seed=3)
    g0, g1 = s0.implicit.double(), s1.implicit.double()
    x0 = torch.randn(500, 3, dtype=torch.float64)
    x0 = (0.6 * x0 / x0.norm(dim=1, keepdim=True)).numpy()          # exactly on the sphere of radius 0.6
    for mode, pts in (("forw", x0), ("backw", None)):
        field = fields.MorphField(flow, g0, g1, mode)
        if pts is None:
            continue
        seeds = fields.frame_seeds(field, 0.7, x0, x0)
        assert seeds.shape == (500, 3) and not np.allclose(seeds, x0, atol=1e-2)      # really moved
        with torch.no_grad():
            v = field.at(0.7)(torch.as_tensor(seeds))
        assert float(v.abs().max()) < 1e-9 + float(g0(torch.as_tensor(x0)).abs().max())


def test_seeded_grid_grows_where_seeds_miss_and_evaluates_all_without_seeds():
    g = implicit.Torus(0.55, 0.22).double()
    mesh = shapes.get("torus", res=48).mesh
    half = np.asarray(mesh.vertices)[np.asarray(mesh.vertices)[:, 0] > 0]         # seeds on one side only
    grid, stats = meshing.seeded_grid(g, half, 40, 1.2)
    full = meshing.evaluate_grid(g, 40, 1.2, progress=False)
    assert np.array_equal(grid >= 0, full >= 0) and stats["rounds"] > 1
    none, st = meshing.seeded_grid(g, np.zeros((0, 3)), 24, 1.2)
    assert st["fraction"] == 1.0 and np.allclose(none, meshing.evaluate_grid(g, 24, 1.2, progress=False))
    with pytest.raises(ValueError, match=r"seeds of shape \(M, 3\)"):
        meshing.seeded_grid(g, np.zeros((5, 2)), 24)
    with pytest.raises(ValueError, match="NaN"):
        meshing.seeded_grid(g, np.full((2, 3), np.nan), 24)


def test_frame_topology_check_on_a_seeded_grid_matches_the_full_one():
    s0, s1 = shapes.get("torus", res=48), shapes.get("torus", res=48)
    flow = random_flow(seed=1, scale=0.15)
    field = fields.MorphField(flow, s0.implicit.double(), s1.implicit.double(), "forw")
    p = verdict.seed_points(s0.mesh, 3000)
    _, topo_seeded = verdict.mesh_frames(field, [0.5], res=40, bound=1.2, check=True,
                                         seeds=lambda t: fields.frame_seeds(field, t, p, p))
    at = field.at(0.5)
    full = field_topology(at, meshing.evaluate_grid(at, 40, 1.2, progress=False), bound=1.2,
                          verify=verdict.FRAME_VERIFY, max_separate=verdict.FRAME_MAX_SEPARATE)
    assert full["pieces_checked"] >= 5            # a crumpled frame: pieces thinner than a cell, resampled
    assert topo_seeded[0.5]["components_checked"] == full["components_checked"]
    assert topo_seeded[0.5]["genus_checked"] == full["genus_checked"]


# ------------------------------------------------------------------------------------------ runs
RUN = {"name": "verdict", "source": "sphere", "target": "rounded_box", "preset": "ci",
       "reconstruction": {"times": [0, 0.5, 1], "res": 40, "modes": ["forw"]}}


@pytest.mark.slow
def test_a_run_made_to_fail_says_so_and_strict_exits_3(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(yaml.safe_dump({**RUN, "train": {"steps": 2, "restart_at": None}}))
    out = tmp_path / "bad"
    assert main(["morph", str(cfg), "--out", str(out)]) == 0              # not strict: the run itself is fine
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith(f"{out}: verdict: FAILED: forward Chamfer") and "; try: more steps" in last
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["verdict"]["passed"] is False and metrics["verdict"]["message"] in last
    assert [f["t"] for f in metrics["topology"]["forw"]] == [0.0, 0.5, 1.0]
    assert main(["morph", str(cfg), "--out", str(out), "--strict"]) == verdict.STRICT_EXIT   # done: judged again
    assert "verdict: FAILED" in capsys.readouterr().out.strip().splitlines()[-1]
    assert main(["reconstruct", str(out), "--strict"]) == verdict.STRICT_EXIT
    assert "verdict: FAILED" in capsys.readouterr().out.strip().splitlines()[-1]


@pytest.mark.slow
def test_a_trained_run_passes_and_the_notebook_verdict_agrees(tmp_path, capsys):
    cfg = tmp_path / "good.yaml"
    cfg.write_text(yaml.safe_dump(RUN))
    out = tmp_path / "good"
    assert main(["morph", str(cfg), "--out", str(out), "--strict"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "verdict: passed" in last
    from efis_nb.morphing.task import morph
    result = morph("sphere", "rounded_box", preset="ci")
    v = result.verdict(times=[0, 0.5, 1], res=40)
    assert v.passed, str(v)
    assert "<table>" in v._repr_html_() and "verdict: passed" in str(v)
    assert sorted(v.details["frames"]) == [0.0, 0.5, 1.0]


def test_a_grid_too_coarse_for_the_shapes_is_named():
    floors = {**FLOORS, "forw_t1_vs_target": {**FLOORS["forw_t1_vs_target"],
                                              "topology": {"components": 1, "genus": [2]}}}
    v = verdict.judge(ENDS_OK, floors, SIZES, frames(bad=(1.0,)), SPHERE)
    assert not v.passed and "this grid cannot resolve the shapes' topology (g1 itself meshes as 1 component " \
                            "of genus 2)" in v.message
    assert "reconstruction: {res: 128}" in v.advice[0]


def test_many_wrong_frames_still_make_one_short_line():
    bad = [{"t": round(0.1 * k, 1), "components": 1 + 10 * k, "genus": [k] + [0] * (10 * k),
            "components_checked": 1 + 10 * k, "genus_checked": [k] + [0] * (10 * k)} for k in range(1, 11)]
    v = verdict.judge(ENDS_OK, FLOORS, SIZES, [{"t": 0.0, "components": 1, "genus": [1]}, *bad],
                      {"components": 1, "genus": [1]})
    assert not v.passed and len(v.message) < 300, v.message
    assert "t = 0.1-1 is 11 components (10 of genus 0, the others of genus 1) or 21 components" in v.message
    assert "or 8 other kinds (source: 1 component of genus 1)" in v.message
