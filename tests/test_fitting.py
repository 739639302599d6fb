"""efis_nb.surfaces.fitting's zero-set check (fit_report) on generated shapes with a part thinner than a grid cell,
and mesh_io.load_checked (a mesh file read and checked once per process and file version)."""
import os
import warnings

import numpy as np
import pytest
import trimesh

from efis_nb.surfaces import fitting, mesh_io, meshing
from efis_nb.surfaces import implicit as imp


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("EFIS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("EFIS_PROGRESS", "0")


def finned_sphere():
    """A sphere of radius 0.45 with a tilted fin 0.04 thick (CSG of efis_nb.surfaces.implicit), and its mesh by the
    package's marching cubes at res 121 over [-1, 1]^3 (cell 0.017: the fin is 2.4 cells thick there)."""
    fin = imp.Rotate(imp.Box((0.75, 0.02, 0.3)), (0.3, 0.2, 0.5))
    g = imp.union(imp.Sphere(0.45), fin)
    return g, meshing.extract_mesh(g, res=121, bound=1.0, progress=False)


@pytest.fixture(scope="module")
def finned():
    g, mesh = finned_sphere()
    rep = mesh_io.check_mesh(mesh)
    assert rep.n_components == 1 and rep.component_genus == [0] and rep.watertight
    with warnings.catch_warnings():
        warnings.simplefilter("error", fitting.FitWarning)           # the default check must pass
        fitted, report = fitting.fit_mesh_sdf(mesh, {"res": 64, "check_res": 48}, progress=False)
    return g, mesh, fitted, report


@pytest.mark.slow
def test_refined_check_sees_the_fin_as_the_plain_check_does_not(finned):
    """check_res 48 over [-1.2, 1.2]^3 is a cell of 0.051, more than the fin's 0.04: plain marching cubes
    (the v1 check) breaks the fin into spurious pieces, the morph's check (narrow band + pieces 8x finer)
    finds the mesh's one genus-0 component, for the fitted grid SDF and for the exact CSG implicit."""
    _, mesh, fitted, rep = finned
    assert rep["report_format"] == fitting.REPORT_FORMAT and rep["converged"]
    assert (rep["check_res"], rep["check_refine"], rep["check_verify"]) == (48, 1, 8)
    zs = rep["zero_set"]
    assert rep["topology_ok"] and zs["res"] == 95 and zs["closed"]
    assert zs["components_checked"] == 1 and zs["genus_checked"] == [0]
    assert rep["mesh_topology"] == {"components": 1, "genus": [0]}
    assert zs["band"]["evaluated"][0] < 95 ** 3 / 4                  # a narrow band, not the full finer grid
    with pytest.warns(fitting.FitWarning, match=r"component\(s\) of genus .*\(res 48\); the mesh has 1 of genus \[0\]"):
        plain = fitting.fit_report(fitted, mesh, check_res=48, check_refine=0, check_verify=0, n_volume=20_000)
    pz = plain["zero_set"]
    assert not plain["topology_ok"] and pz["res"] == 48 and pz["pieces_checked"] == 0
    assert pz["components"] > 1 and pz["components_checked"] == pz["components"]   # spurious pieces, kept
    # the piece check alone (no refinement) is not enough here either: pieces joined, but not all of it
    with pytest.warns(fitting.FitWarning, match=r"thin piece\(s\) joined"):
        pieces = fitting.fit_report(fitted, mesh, check_res=48, check_refine=0, n_volume=20_000)
    assert not pieces["topology_ok"] and len(pieces["zero_set"]["pieces_joined"]) >= 1
    # the same surface error and signs whatever the check: only the zero-set check differs
    assert plain["surface_error"] == pytest.approx(rep["surface_error"], rel=1e-12)


@pytest.mark.slow
def test_exact_implicit_passes_and_an_extra_piece_or_handle_fails(finned):
    """Negative controls: implicits that really differ from the mesh are caught by the refined check,
    with their pieces counted (a real piece is never joined)."""
    g, mesh, _, _ = finned
    topo = {"components": 1, "genus": [0]}
    with warnings.catch_warnings():
        warnings.simplefilter("error", fitting.FitWarning)
        exact = fitting.fit_report(g, mesh, check_res=48, n_volume=20_000, mesh_topology=topo)
    assert exact["topology_ok"] and exact["surface_error"] < 1e-3 and exact["sign_accuracy"] > 0.999
    speck = imp.union(g, imp.Sphere(0.06, centre=(0.0, 0.0, -0.75)))       # an extra component in the box
    with pytest.warns(fitting.FitWarning, match=r"has 2 component\(s\) of genus \[0, 0\]"):
        rep = fitting.fit_report(speck, mesh, check_res=48, n_volume=20_000, mesh_topology=topo)
    assert not rep["topology_ok"] and rep["zero_set"]["components_checked"] == 2
    assert all(np.linalg.norm(np.subtract(j["at"], (0.0, 0.0, -0.75))) > 0.1
               for j in rep["zero_set"]["pieces_joined"])           # the speck is not among the joined
    handle = imp.difference(g, imp.Cylinder(0.12, 1.0))                  # a hole through the sphere: genus 1
    with pytest.warns(fitting.FitWarning, match=r"1 component\(s\) of genus \[1\]"):
        rep = fitting.fit_report(handle, mesh, check_res=48, n_volume=20_000, mesh_topology=topo)
    assert not rep["topology_ok"] and rep["zero_set"]["genus_checked"] == [1]
    # the mesh's own topology, when not given, is checked here and is the same
    assert fitting.fit_report(g, mesh, check_res=32, n_volume=2_000)["mesh_topology"] == topo


def test_check_options_are_validated_and_keyed():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    for bad, match in (({"check_refine": 4}, "check_refine: expected an int in 0..3"),
                       ({"check_refine": True}, "check_refine"), ({"check_verify": -1}, "check_verify")):
        with pytest.raises(ValueError, match=match):
            fitting.fit_mesh_sdf(mesh, bad, progress=False)
    with pytest.raises(TypeError, match="unknown SDF fitting option"):
        fitting.fit_mesh_sdf(mesh, {"check_refin": 1}, progress=False)
    a = fitting.cache_key(mesh, fitting._options({"check_refine": 1}))
    assert a != fitting.cache_key(mesh, fitting._options({"check_refine": 2}))   # the report differs


# --------------------------------------------------------------------------------------- load_checked
def test_load_checked_reads_a_file_once_per_version(tmp_path, monkeypatch):
    path = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=2, radius=0.5).export(path)
    reads, load = [], trimesh.load
    monkeypatch.setattr(trimesh, "load", lambda *a, **k: reads.append(a[0]) or load(*a, **k))
    m1, r1, info = mesh_io.load_checked(path)
    m1.vertices[0] = 99.0                                                # a caller's change stays its own
    m2, r2, _ = mesh_io.load_checked(path)
    assert len(reads) == 1 and info is None and r1 == r2 and r2.component_genus == [0]
    assert np.abs(m2.vertices).max() < 0.51
    trimesh.creation.icosphere(subdivisions=3, radius=0.5).export(path)  # a new version of the file
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))
    m3, r3, _ = mesh_io.load_checked(path)
    assert len(reads) == 2 and r3.n_faces == 1280 and len(m3.faces) == 1280
    mesh_io.load_checked(path, cache=False)
    assert len(reads) == 3
    path.write_text("ply\nnot a mesh\n")
    for _ in range(2):                                                   # failures are never kept
        with pytest.raises(ValueError):
            mesh_io.load_checked(path)
    assert len(reads) == 5


# --------------------------------------------------------------------------------------- the fit cache
def _entries():
    return sorted(fitting.cache_dir().glob("*.pt"))


def test_bad_cache_entries_are_refitted_with_one_warning_never_used():
    import torch
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    opts = [{"res": 32, "check_res": 32}, {"res": 36, "check_res": 32}]
    fresh = [fitting.fit_mesh_sdf(mesh, o, progress=False)[0] for o in opts]
    for o in opts:
        assert not fitting.cached_fit(mesh, o, progress=False)[1]["cached"]
    paths = [fitting.cache_dir() / f"{fitting.cache_key(mesh, fitting._options(o))}.pt" for o in opts]
    assert _entries() == sorted(paths)
    # 1: the values negated, the file still a valid torch file (its checksum now disagrees)
    p = torch.load(paths[0], weights_only=True)
    p["values"] = -p["values"]
    torch.save(p, paths[0])
    fitting.load_sdf(paths[1])                                   # intact: loads
    with pytest.raises(ValueError, match="does not match its checksum"):
        fitting.load_sdf(paths[0])
    # 2: truncated
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[: len(data) // 2])
    x = torch.rand(500, 3, dtype=torch.float64) * 2.4 - 1.2
    for o, path, want in zip(opts, paths, fresh):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            g, rep = fitting.cached_fit(mesh, o, progress=False, name="ball")
        fit_warnings = [w for w in caught if issubclass(w.category, fitting.FitWarning)]
        assert len(fit_warnings) == 1, [str(w.message) for w in caught]
        message = str(fit_warnings[0].message)
        assert str(path) in message and "refitting" in message and "\n" not in message
        assert not rep["cached"] and torch.equal(g(x), want(x))
        # the entry was replaced: the next load uses it, without a word
        with warnings.catch_warnings():
            warnings.simplefilter("error", fitting.FitWarning)
            g2, rep2 = fitting.cached_fit(mesh, o, progress=False)
        assert rep2["cached"] and torch.equal(g2(x), want(x))
    assert _entries() == sorted(paths)                           # no temporary files left


def test_cache_entry_of_another_mesh_or_options_is_not_used():
    import torch
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    other = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    o = {"res": 32, "check_res": 32}
    fitting.cached_fit(other, o, progress=False)
    wrong = _entries()[0]
    path = fitting.cache_dir() / f"{fitting.cache_key(mesh, fitting._options(o))}.pt"
    path.write_bytes(wrong.read_bytes())        # a valid, intact entry under the wrong key
    with pytest.warns(fitting.FitWarning, match="another mesh"):
        g, rep = fitting.cached_fit(mesh, o, progress=False)
    want, _ = fitting.fit_mesh_sdf(mesh, o, progress=False)
    x = torch.rand(200, 3, dtype=torch.float64) * 2 - 1
    assert not rep["cached"] and torch.equal(g(x), want(x))
    p = torch.load(path, weights_only=True)
    p["options"] = p["options"].replace('"res": 32', '"res": 33')
    p["checksum"] = fitting._checksum(p)                          # intact, but made with other options
    torch.save(p, path)
    with pytest.warns(fitting.FitWarning, match="other fitting options"):
        assert not fitting.cached_fit(mesh, o, progress=False)[1]["cached"]


# ------------------------------------------------------------------------- two processes, one cache entry
def _morph_cmd(tmp_path, name):
    import sys

    import yaml
    cfg = tmp_path / f"{name}.yaml"
    cfg.write_text(yaml.safe_dump({"source": "ball.ply", "target": "sphere", "preset": "ci", "train": {"steps": 3},
                                   "sdf": {"res": 64}, "reconstruction": {"times": [1.0], "res": 16}}))
    return [sys.executable, "-m", "efis_nb", "morph", str(cfg), "--out", str(tmp_path / name)]


def _fit_of(run_dir):
    import json
    return json.loads((run_dir / "sdf_fit.json").read_text())["source"]


@pytest.mark.slow
def test_two_morphs_of_one_mesh_fit_it_once_and_share_a_sound_entry(tmp_path):
    """Two morph processes started together on one mesh and one cache: both succeed, exactly one fits (the
    other waits for the entry), and the entry is whole (it loads, checksum and all). Then a process that
    finds the entry being fitted (its lock held) waits, and uses the entry written meanwhile."""
    import fcntl
    import os
    import subprocess

    from tests._cli import cli_env
    trimesh.creation.icosphere(subdivisions=5, radius=0.6).export(tmp_path / "ball.ply")
    env = {**cli_env(), "EFIS_CACHE": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen(_morph_cmd(tmp_path, n), cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for n in ("a", "b")]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    fits = [_fit_of(tmp_path / n) for n in ("a", "b")]
    assert sorted(f["cached"] for f in fits) == [False, True], fits          # fitted once, reused once
    entries = sorted((tmp_path / "cache" / "sdf").glob("*.pt"))
    assert len(entries) == 1 and fits[0]["cache"] == fits[1]["cache"] == str(entries[0])
    fitting.load_sdf(entries[0])                                             # whole: it loads and checks
    assert not list((tmp_path / "cache" / "sdf").glob(".*.tmp"))            # no temporary file left

    # the entry is being fitted elsewhere (lock held here): the new process waits, then uses that entry
    entry = entries[0]
    saved = entry.read_bytes()
    entry.unlink()
    fd = os.open(entry.parent / f".{entry.name}.lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        waiting = subprocess.Popen(_morph_cmd(tmp_path, "c"), cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
        line = waiting.stderr.readline()
        assert "another process is fitting this mesh's SDF" in line and "waiting for it" in line, line
        entry.write_bytes(saved)                                             # what the other process wrote
    finally:
        os.close(fd)
    out, err = waiting.communicate(timeout=600)
    assert waiting.returncode == 0, (out, err)
    assert _fit_of(tmp_path / "c")["cached"] is True
