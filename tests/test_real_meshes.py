"""Real meshes end to end, on meshes generated here: a UV-seamed sphere (duplicated seam and pole
vertices), a sphere with a hole, a pinched double cube, genus-1 marching-cubes meshes; the grid SDF,
the fit report, the cache, prepared shapes and the checks before training."""
import inspect
import json
import warnings

import numpy as np
import pytest
import torch
import trimesh
from skimage import measure

from efis_nb.runs.config import ReconstructionConfig, RunConfig
from efis_nb.surfaces import boxes, distances, fitting, mesh_io, shapes, topology
from efis_nb.surfaces import implicit as imp


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("EFIS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("EFIS_PROGRESS", "0")


def uv_sphere_obj(path, nu=24, nv=12, radius=0.7):
    """A closed sphere written the way UV-mapped OBJ files are: a (nu + 1) x (nv + 1) grid of vertices,
    the seam column and every pole vertex duplicated (nv - 1 + 2 nu duplicates), quads split in two
    (the 2 nu triangles at the poles collapse once the pole vertices are merged)."""
    th = np.linspace(0, np.pi, nv + 1)
    ph = np.linspace(0, 2 * np.pi, nu + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")                        # (nv + 1, nu + 1)
    v = radius * np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    idx = np.arange(len(v)).reshape(nv + 1, nu + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    f = np.concatenate([np.stack([a, d, c], -1).reshape(-1, 3), np.stack([a, c, b], -1).reshape(-1, 3)])
    lines = [f"v {x:.12g} {y:.12g} {z:.12g}" for x, y, z in v] + [f"f {i + 1} {j + 1} {k + 1}" for i, j, k in f]
    path.write_text("\n".join(lines) + "\n")
    return path, len(v), len(f)


def genus1_mesh(R=0.5, r=0.2, res=64):
    """A torus by scikit-image's marching cubes of its SDF (a genus-1 mesh not made by trimesh)."""
    ax = np.linspace(-1, 1, res)
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    sdf = np.sqrt((np.sqrt(X ** 2 + Y ** 2) - R) ** 2 + Z ** 2) - r
    v, f, _, _ = measure.marching_cubes(sdf, 0.0, spacing=(ax[1] - ax[0],) * 3)
    return trimesh.Trimesh(v - 1.0, f, process=False)


# ----------------------------------------------------------------------------------------- loading
def test_uv_seams_are_merged_and_reported(tmp_path):
    nu, nv = 24, 12
    path, n_v, n_f = uv_sphere_obj(tmp_path / "uv.obj", nu, nv)
    raw = mesh_io.load_mesh(path, clean=False)
    assert len(raw.vertices) == n_v and not raw.is_watertight          # the seams look like holes
    with pytest.raises(mesh_io.MeshError, match="not watertight.*Merge duplicate vertices"):
        mesh_io.check_mesh(raw)
    m = mesh_io.load_mesh(path)
    info = m.metadata["cleaning"]
    assert info["merged_vertices"] == (nv - 1) + 2 * nu                # seam column (poles aside) + pole rows
    assert info["removed_faces"] == 2 * nu                              # collapsed pole triangles
    assert info["unreferenced_vertices"] == 0 and info["changed"]
    assert len(m.vertices) == n_v - info["merged_vertices"] and len(m.faces) == n_f - 2 * nu
    rep = mesh_io.check_mesh(m)
    assert rep.watertight and rep.component_genus == [0] and rep.cleaning == info and rep.volume > 0
    # the surviving vertices keep the file's order
    keep = [i for i in range(n_v) if not np.any(np.all(np.isclose(raw.vertices[:i], raw.vertices[i]), 1))]
    assert np.allclose(m.vertices, raw.vertices[keep])


def test_unreferenced_vertices_dropped_and_order_kept():
    s = trimesh.creation.icosphere(subdivisions=1)
    extra = np.vstack([s.vertices[:3], [[5.0, 5.0, 5.0]], s.vertices[3:]])       # a stray vertex at index 3
    faces = np.where(s.faces >= 3, s.faces + 1, s.faces)
    m, info = mesh_io.clean_mesh(trimesh.Trimesh(extra, faces, process=False))
    assert info == {"merged_vertices": 0, "removed_faces": 0, "unreferenced_vertices": 1, "changed": True}
    assert np.array_equal(m.vertices, s.vertices) and np.array_equal(m.faces, s.faces)


def test_hole_is_refused_and_repaired_on_request():
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    holed = trimesh.Trimesh(s.vertices, s.faces[1:], process=False)     # one face missing
    with pytest.raises(mesh_io.MeshError, match=r"not watertight \(3 boundary edges.*repair_mesh"):
        mesh_io.check_mesh(holed)
    fixed, info = mesh_io.repair_mesh(holed, "fill_holes")
    assert info["watertight"] and info["method"] == "fill_holes" and info["faces_after"] == len(s.faces)
    assert info["hausdorff"] < 0.05 and info["chamfer"] < 1e-3 and info["split_vertices"] == 0
    assert mesh_io.check_mesh(fixed).component_genus == [0]
    with pytest.raises(ValueError, match="repair: expected one of"):
        mesh_io.repair_mesh(holed, "magic")


def test_repair_watertight_reports_the_distance_moved():
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    holed = trimesh.Trimesh(s.vertices, s.faces[40:], process=False)      # a larger hole
    fixed, info = mesh_io.repair_mesh(holed, "watertight", resolution=5000)
    assert info["watertight"] and mesh_io.check_mesh(fixed).n_components == 1   # closed and manifold
    assert len(mesh_io._pinched_vertices(fixed.faces, len(fixed.vertices))) == 0
    assert 0 < info["hausdorff"] < 0.3 * info["bbox_diagonal"]
    assert info["hausdorff"] == pytest.approx(distances.hausdorff_distance(fixed, holed, n_samples=20000))


def test_pinched_vertex_is_refused():
    a = trimesh.creation.box(extents=(1, 1, 1)).apply_translation((0.5, 0.5, 0.5))
    b = trimesh.creation.box(extents=(1, 1, 1)).apply_translation((-0.5, -0.5, -0.5))
    pinched, _ = mesh_io.clean_mesh(trimesh.util.concatenate([a, b]))     # the two cubes share a corner
    assert pinched.is_watertight and len(pinched.vertices) == 15
    with pytest.raises(mesh_io.MeshError, match=r"1 pinched \(non-manifold\) vertex.*V - E \+ F = 3"):
        mesh_io.check_mesh(pinched)
    assert list(mesh_io._pinched_vertices(a.faces, len(a.vertices))) == []
    split, n = mesh_io._split_pinched(pinched)                            # one copy of the vertex per fan
    assert n == 1 and split.is_watertight
    with pytest.warns(UserWarning, match="2 connected components"):
        assert mesh_io.check_mesh(split).component_genus == [0, 0]


# ----------------------------------------------------------------------------------------- topology
def test_surface_topology_per_component():
    torus = genus1_mesh()
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation((0.8, 0.8, 0.8))
    topo = topology.surface_topology(trimesh.util.concatenate([torus, ball]))
    assert topo["components"] == 2 and topo["genus"] == [1, 0] and topo["closed"]
    assert topo["faces"] == [len(torus.faces), len(ball.faces)] and topo["boundary_edges"] == 0
    assert mesh_io.check_mesh(torus).component_genus == [1]
    cut = trimesh.Trimesh(ball.vertices, ball.faces[1:], process=False)
    topo = topology.surface_topology(cut)     # a sphere minus a face: a disc, genus 0 with one loop
    assert topo["genus"] == [0] and topo["boundary_loops"] == [1] and topo["boundary_edges"] == 3
    assert not topo["closed"] and topology.surface_topology(trimesh.Trimesh())["components"] == 0


# ----------------------------------------------------------------------------------------- grid SDF
def test_grid_sdf_interpolates_and_reproduces_cubics():
    res, bound = 40, 1.1
    ax = torch.linspace(-bound, bound, res, dtype=torch.float64)
    X, Y, Z = torch.meshgrid(ax, ax, ax, indexing="ij")

    def p(x, y, z):
        return 0.3 * x ** 3 - x * y * z + 0.5 * y ** 2 - 0.2 * z + 0.1

    g = imp.GridSDF(p(X, Y, Z).numpy(), bound, clip=None)
    nodes = torch.stack([X, Y, Z], -1).reshape(-1, 3)[::97]
    inner = nodes[(nodes.abs() < bound - 3 * (2 * bound / (res - 1))).all(1)]
    assert torch.allclose(g(inner), p(*inner.T), atol=1e-10)          # interpolating
    x = (torch.rand(500, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) - 0.5) * 0.8
    assert torch.allclose(g(x), p(*x.T), atol=1e-7)                   # cubics reproduced (away from the edges)
    xg = x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(g, (xg[:8],)) and torch.autograd.gradgradcheck(g, (xg[:8],))


def test_grid_sdf_of_a_mesh_and_its_clipping():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.6)
    g = imp.GridSDF.from_mesh(mesh, res=48)
    assert g.clip == boxes.TRAIN_BOUND
    gen = torch.Generator().manual_seed(1)
    x = (torch.rand(3000, 3, generator=gen, dtype=torch.float64) * 2 - 1) * 0.95
    exact = torch.as_tensor(imp.exact_sdf(mesh, x.numpy()))
    assert (g(x) - exact).abs().max() < 2e-3
    assert (exact - (x.norm(dim=1) - 0.6)).abs().max() < 4e-3        # pcu: the icosphere, to its chords
    far = torch.tensor([[1.05, 0, 0], [3.0, -2.0, 0.5], [0, 0, -50.0]], dtype=torch.float64)
    box = imp.Box((1.0, 1.0, 1.0))(far)
    assert (g(far) >= box).all() and (box > 0).all()                  # outside: at least the box's SDF
    assert torch.allclose(g(far[1:]), box[1:])                        # far out, the box's SDF itself
    with pytest.raises(ValueError, match="clip must lie in"):
        imp.GridSDF(np.zeros((16, 16, 16)), 1.0, clip=1.0)


# ----------------------------------------------------------------------------------------- fit report
@pytest.mark.slow
def test_fit_report_passes_a_good_fit_and_catches_a_spurious_piece():
    mesh = genus1_mesh()
    g, rep = fitting.fit_mesh_sdf(mesh, {"res": 64, "check_res": 64}, progress=False)
    assert rep["method"] == "grid" and rep["topology_ok"] and rep["converged"]
    assert rep["zero_set"]["genus"] == [1] and rep["mesh_topology"] == {"components": 1, "genus": [1]}
    assert rep["surface_error"] < 1e-3 and rep["sign_accuracy"] > 0.999 and rep["sign_errors_far"] == 0
    # an implicit with an extra piece outside the training box, where no sample would see it
    bad = imp.union(imp.Torus(0.5, 0.2), imp.Sphere(0.08, centre=(1.1, 0.0, 0.0)))
    with pytest.warns(fitting.FitWarning, match=r"2 component\(s\) of genus \[1, 0\].*1 of genus \[1\]"):
        rep = fitting.fit_report(bad, mesh, check_res=64)
    assert not rep["topology_ok"] and rep["zero_set"]["components"] == 2
    with pytest.raises(ValueError, match="normalised into"):
        fitting.fit_mesh_sdf(mesh.copy().apply_scale(2.0), progress=False)


def test_siren_fit_is_clipped_to_the_training_box():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    opts = {"method": "siren", "steps": 30, "hidden": 16, "layers": 2, "w0": 10.0, "batch": 256,
            "lr": 1e-3, "check_res": 32}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.FitWarning)       # 30 steps: not meant to converge
        g, rep = fitting.fit_mesh_sdf(mesh, opts, progress=False)
    assert rep["steps"] == 30 and rep["method"] == "siren"
    far = torch.tensor([[1.5, 0.0, 0.0], [0.0, -9.0, 0.0]])
    assert torch.allclose(g(far), imp.Box((1.0, 1.0, 1.0))(far))
    siren = g.parts[0]
    x = torch.rand(50, 3) * 1.6 - 0.8
    assert torch.allclose(g(x), torch.maximum(siren(x), imp.Box((1.0, 1.0, 1.0))(x)))


def test_cached_fit_reuses_and_keys_on_mesh_and_options(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    g1, r1 = fitting.cached_fit(mesh, {"res": 32, "check_res": 32}, progress=False)
    g2, r2 = fitting.cached_fit(mesh, {"res": 32, "check_res": 32}, progress=False)
    assert not r1["cached"] and r2["cached"] and r1["cache"] == r2["cache"]
    assert str(tmp_path / "cache" / "sdf") in r1["cache"]
    x = torch.rand(100, 3, dtype=torch.float64) * 2 - 1
    assert torch.equal(g1(x), g2(x)) and r2["surface_error"] == r1["surface_error"]
    _, r3 = fitting.cached_fit(mesh, {"res": 40, "check_res": 32}, progress=False)
    moved = mesh.copy().apply_translation((0.01, 0, 0))
    _, r4 = fitting.cached_fit(moved, {"res": 32, "check_res": 32}, progress=False)
    assert len({r1["cache"], r3["cache"], r4["cache"]}) == 3 and not r3["cached"] and not r4["cached"]
    with pytest.raises(TypeError, match=r"unknown SDF fitting option\(s\) \['epochs'\]"):
        fitting.cached_fit(mesh, {"epochs": 3})


# ----------------------------------------------------------------------------------------- runs
def test_load_shape_of_a_seamed_obj(tmp_path):
    from efis_nb.surfaces.spec import load_shape
    path, _, _ = uv_sphere_obj(tmp_path / "ball.obj", 48, 24)
    shape = load_shape(path, sdf={"res": 48, "check_res": 48}, preset="laptop")
    assert isinstance(shape.implicit, imp.GridSDF) and shape.genus == 0
    rep = shape.fit_report
    assert rep["topology_ok"] and rep["cleaning"]["merged_vertices"] == 23 + 96 and rep["repair"] is None
    assert np.abs(shape.mesh.vertices).max() == pytest.approx(boxes.EXTENT)
    assert load_shape(path, sdf={"res": 48, "check_res": 48}).fit_report["cached"]


def test_mismatched_pair_is_refused_before_any_fitting(tmp_path):
    from efis_nb.morphing.task import build_morph_trainer, morph
    from efis_nb.surfaces.spec import check_shapes
    path, _, _ = uv_sphere_obj(tmp_path / "ball.obj")
    with pytest.raises(shapes.TopologyMismatch, match="genus mismatch: source has genus 0, target has genus 1"):
        morph(path, "torus", preset="ci", steps=1)
    assert not (tmp_path / "cache").exists()                         # nothing was fitted
    torus = tmp_path / "torus.ply"
    genus1_mesh().export(torus)
    assert check_shapes(torus, "torus")[0].component_genus == [1]
    holed = tmp_path / "holed.ply"
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    trimesh.Trimesh(s.vertices, s.faces[1:], process=False).export(holed)
    with pytest.raises(mesh_io.MeshError, match="not watertight"):
        build_morph_trainer(holed, "sphere", preset="ci")
    assert check_shapes(holed, "sphere", sdf={"repair": "fill_holes"})[0].component_genus == [0]


def test_cli_refuses_a_mismatched_pair_without_a_run_folder(tmp_path, capsys):
    import yaml

    from efis_nb.runs.cli import main
    uv_sphere_obj(tmp_path / "ball.obj")
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(yaml.safe_dump({"source": "ball.obj", "target": "torus", "preset": "ci"}))
    assert main(["morph", str(cfg), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("efis-nb: error: genus mismatch")
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()


def test_prepared_shape_in_a_run_config(tmp_path, monkeypatch):
    import yaml

    from efis_nb.surfaces.spec import load_shape
    folder = tmp_path / "data" / "prepared" / "ball"
    folder.mkdir(parents=True)
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    mesh.export(folder / "mesh.ply")
    g, rep = fitting.fit_mesh_sdf(mesh, {"res": 32, "check_res": 32}, progress=False)
    fitting.save_sdf(g, rep, folder / "sdf.pt")
    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"source": "prepared:ball", "target": "sphere"}))
    from efis_nb.runs.config import load_run_config
    rc = load_run_config(cfg)
    assert rc.source["prepared"] == str(folder.resolve()) and len(rc.source["sha256"]) == 64
    again = RunConfig.from_dict(rc.resolved())                       # the resolved form is valid input
    assert again.source == rc.source
    shape = load_shape(rc.shape_args()[0])
    x = torch.rand(64, 3, dtype=torch.float64) - 0.5
    assert torch.equal(shape.implicit(x), g(x)) and shape.fit_report["surface_error"] == rep["surface_error"]
    cfg.write_text(yaml.safe_dump({"source": "prepared:nothing", "target": "sphere"}))
    with pytest.raises(FileNotFoundError, match="no prepared shape 'nothing'.*prepare.py mesh"):
        load_run_config(cfg)


def test_the_boxes_are_defined_once_and_agree():
    from efis_nb import losses
    boxes.check_boxes()
    with pytest.raises(ValueError, match="must nest"):
        boxes.check_boxes(0.9, 1.3, 1.2)
    assert ReconstructionConfig().bound == boxes.RECON_BOUND
    assert inspect.signature(losses.sample_morph_batch).parameters["bound"].default == boxes.TRAIN_BOUND
    assert inspect.signature(imp.GridSDF.from_mesh).parameters["clip"].default == boxes.TRAIN_BOUND
    n, _ = mesh_io.normalise(trimesh.creation.box(extents=(4.0, 2.0, 1.0)))
    assert np.abs(n.vertices).max() == pytest.approx(boxes.EXTENT)
    assert json.dumps(fitting.SDF_DEFAULTS)      # plain options (they go into cache keys and YAML)


@pytest.mark.slow
def test_shipped_mesh_file_example_runs(tmp_path, capsys):
    """configs/mesh_file_example.yaml as shipped (ci preset): fit report, topology, filmstrip, no refit."""
    from pathlib import Path

    from efis_nb.runs.cli import main
    cfg = Path(__file__).resolve().parents[1] / "configs" / "mesh_file_example.yaml"
    out = tmp_path / "run"
    assert main(["morph", str(cfg), "--preset", "ci", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    fit = m["sdf_fit"]["target"]
    assert m["sdf_fit"]["source"] is None and fit["method"] == "grid" and fit["topology_ok"]
    assert fit["surface_error"] < 1e-3 and fit["zero_set"]["genus"] == [0]
    (cached,) = (tmp_path / "cache" / "sdf").glob("*.pt")             # fitted once, outside the run folder
    assert fit["cache"] == str(cached) and not str(cached).startswith(str(out))
    stamp = cached.stat().st_mtime_ns
    assert json.loads((out / "sdf_fit.json").read_text())["target"]["surface_error"] == fit["surface_error"]
    first = m["topology"]["forw"][0]
    mesh_topo = topology.surface_topology(trimesh.load(out / "meshes" / "forw_t0.00.ply", process=False))
    assert first["t"] == 0.0 and {k: first[k] for k in mesh_topo} == mesh_topo      # topology_refine 0: at res
    assert first["res"] == m["reconstruction"]["res"] and first["components_checked"] == 1
    assert m["topology"]["forw"][0]["genus"] == [0] and (out / "filmstrip.png").stat().st_size > 1000
    assert main(["morph", str(cfg), "--preset", "ci", "--out", str(out), "--force"]) == 0
    again = json.loads((out / "metrics.json").read_text())["sdf_fit"]["target"]
    assert again["cached"] and again["time_s"] == fit["time_s"] and cached.stat().st_mtime_ns == stamp  # no refit


def test_builtin_mismatch_warns_in_the_library_and_is_refused_by_a_run(tmp_path, capsys):
    import yaml

    from efis_nb.morphing.task import morph
    from efis_nb.runs.cli import main
    from efis_nb.surfaces.spec import TopologyWarning, check_shapes
    with pytest.raises(shapes.TopologyMismatch, match="genus mismatch"):
        check_shapes("sphere", "torus")                                  # default: refuse
    with pytest.warns(TopologyWarning, match="genus mismatch.*training anyway"):
        assert check_shapes("sphere", "torus", topology="warn") is None
    with pytest.warns(TopologyWarning, match="source has genus 0, target has genus 1"):
        res = morph("disc", "annulus", preset="ci", steps=2)           # notebook 01 shows this failing
    assert res.stop_reason == "completed"
    with pytest.raises(shapes.TopologyMismatch):
        morph("disc", "annulus", preset="ci", steps=2, topology="refuse")
    with pytest.raises(ValueError, match="topology: expected"):
        check_shapes("sphere", "torus", topology="maybe")
    cfg = tmp_path / "st.yaml"
    cfg.write_text(yaml.safe_dump({"source": "sphere", "target": "torus", "preset": "ci"}))
    assert main(["morph", str(cfg), "--out", str(tmp_path / "run")]) == 2    # a run refuses any mismatch
    assert capsys.readouterr().err.startswith("efis-nb: error: genus mismatch") and not (tmp_path / "run").exists()
