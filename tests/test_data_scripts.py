"""data_scripts/prepare.py on small local stand-ins (no download: the machine has no internet)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import trimesh

from efis_nb.surfaces import shapes

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "data_scripts"))
import prepare  # noqa: E402

SMALL = ["--res", "64", "--check-res", "40"]


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("EFIS_CACHE", str(tmp_path / "cache"))


def test_prepare_mesh_writes_a_loadable_shape(tmp_path, monkeypatch):
    src = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=2, radius=3.0).apply_translation([5, 0, 0]).export(src)
    out = tmp_path / "prepared"
    prepare.main(["mesh", str(src), "--name", "ball", "--out", str(out), *SMALL])
    folder = out / "ball"
    report = json.loads((folder / "report.json").read_text())
    assert report["check"]["watertight"] and report["check"]["genus"] == 0
    assert report["fit"]["method"] == "grid" and report["fit"]["topology_ok"] and report["repair"] is None
    shape = shapes.load_prepared("ball", root=out)
    v = torch.as_tensor(shape.mesh.vertices, dtype=torch.float32)
    assert v.abs().max() <= 1.0                       # normalised into the paper's box
    assert v.abs().max() > 0.8
    with torch.no_grad():
        assert shape.implicit(v).abs().mean() < 0.05   # the fitted SDF vanishes on the mesh
        assert shape.implicit(torch.zeros(1, 3)) < 0    # inside is negative
    assert shape.fit_report["surface_error"] == report["fit"]["surface_error"]


def test_prepare_repairs_on_request_only(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
    src = tmp_path / "holed.ply"
    trimesh.Trimesh(s.vertices, s.faces[1:], process=False).export(src)
    out = tmp_path / "prepared"
    with pytest.raises(ValueError, match="not watertight"):
        prepare.main(["mesh", str(src), "--name", "holed", "--out", str(out), *SMALL])
    prepare.main(["mesh", str(src), "--name", "holed", "--out", str(out), "--repair", "fill_holes", *SMALL])
    report = json.loads((out / "holed" / "report.json").read_text())
    assert report["repair"]["method"] == "fill_holes" and report["repair"]["watertight"]
    assert report["repair"]["hausdorff"] < 0.2

@pytest.mark.slow
def test_prepare_faust_pairs_on_figure_stand_ins(tmp_path, monkeypatch):
    reg = tmp_path / "FAUST" / "training" / "registrations"
    reg.mkdir(parents=True)
    for i, pose in ((80, "figure_rest"), (81, "figure_walk")):
        shapes.get(pose, res=56).mesh.export(reg / f"tr_reg_{i:03d}.ply")   # res 48 folds 2 faces of the walk
    out = tmp_path / "prepared"
    prepare.main(["faust", str(tmp_path / "FAUST"), "--ids", "80", "81", "--out", str(out), *SMALL])
    a = shapes.load_prepared("faust_080_081_src", root=out)
    b = shapes.load_prepared("faust_080_081_dst", root=out)
    assert len(a.mesh.vertices) == len(b.mesh.vertices)          # registered: same vertex order
    assert abs(a.mesh.vertices[:, 1].min() - b.mesh.vertices[:, 1].min()) < 1e-9   # feet aligned


def test_faust_defaults_follow_the_papers_naming():
    """App. D: Faust1..9 are tr_reg_080, 081, 084, 087, 085, 083, 088, 089, 086 (not the files in id order)."""
    assert prepare.FAUST_PAPER_IDS == (80, 81, 84, 87, 85, 83, 88, 89, 86)
    assert [prepare.faust_paper_name(i) for i in (80, 84, 86, 82)] == ["Faust1", "Faust3", "Faust9", None]
    assert prepare.build_parser().parse_args(["faust", "FAUST"]).ids == list(prepare.FAUST_PAPER_IDS)


def test_missing_inputs_say_what_is_expected(tmp_path):
    with pytest.raises(FileNotFoundError, match="training/registrations"):
        prepare.main(["faust", str(tmp_path)])
    with pytest.raises(FileNotFoundError, match="no mesh file"):
        prepare.main(["mesh", str(tmp_path / "nope.ply"), "--name", "x"])
    with pytest.raises(FileNotFoundError, match="data_scripts/prepare.py mesh"):
        shapes.load_prepared("nothing", root=tmp_path)


def test_cli_help_runs():
    r = subprocess.run([sys.executable, str(ROOT / "data_scripts" / "prepare.py"), "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "faust" in r.stdout
