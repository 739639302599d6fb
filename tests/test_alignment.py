"""The source's pose before a morph (efis_nb.morphing.alignment, TrainConfig.align)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from efis_nb.morphing.alignment import alignment_for, apply_alignment, principal_alignment
from efis_nb.surfaces import shapes
from efis_nb.surfaces.implicit import Rotate
from efis_nb.training.settings import train_config


def _turned(shape, R):
    import dataclasses
    mesh = shape.mesh.copy()
    mesh.vertices = np.asarray(mesh.vertices) @ R.T
    return dataclasses.replace(shape, implicit=Rotate(shape.implicit, R), mesh=mesh)


def _rot(axis, angle):
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


def test_a_turned_torus_is_turned_back_onto_the_torus():
    torus = shapes.get("torus")
    R = _rot([1, 0.3, 0], np.pi / 2 - 0.2) @ _rot([0, 0, 1], 0.7)        # hole axis far from z
    src = _turned(torus, R)
    a = principal_alignment(src.mesh, torus.mesh)
    assert a["chamfer_as_given"] > 1e-2                                    # as given: far apart
    assert a["chamfer_aligned"] < 2e-3, a        # aligned: the same torus again (to the samples, 5000 each)
    Q = np.asarray(a["rotation"])
    assert np.allclose(Q.T @ Q, np.eye(3), atol=1e-9) and np.linalg.det(Q) > 0
    # the hole axis (z of the torus) is back along z
    assert abs((Q @ R @ np.array([0.0, 0.0, 1.0]))[2]) > 0.99
    assert alignment_for("principal_axes", src, torus)["how"] == "principal_axes"
    assert alignment_for("none", src, torus) is None
    box = shapes.get("rounded_box")
    assert alignment_for("principal_axes", _turned(box, R), box)["chamfer_aligned"] < 1e-3


def test_the_aligned_shape_is_one_shape_implicit_and_mesh_and_fits_the_box():
    bar = shapes.get("bar")                                                # long: turned, it sticks out
    R = _rot([1, 1, 1], 0.9)
    a = {"rotation": R.tolist(), "scale": 0.8, "offset": [0.05, -0.02, 0.1]}
    moved = apply_alignment(bar, a)
    v = torch.as_tensor(np.asarray(moved.mesh.vertices), dtype=torch.float32)
    assert moved.implicit(v).abs().max().item() < 2e-3                    # the mesh lies on the new zero set
    assert moved.implicit(torch.tensor([[0.05, -0.02, 0.1]])).item() < 0   # the centre moved with it
    assert apply_alignment(bar, None) is bar
    out = principal_alignment(_turned(bar, R).mesh, shapes.get("torus").mesh)
    turned = out["scale"] * (np.asarray(bar.mesh.vertices) @ R.T @ np.asarray(out["rotation"]).T) + out["offset"]
    assert np.abs(turned).max() <= 0.9 + 1e-9


def test_align_is_a_named_option_off_by_default():
    for preset in ("ci", "laptop", "paper"):
        assert train_config(preset).align == "none" and train_config(preset, real_shapes=True).align == "none"
    assert train_config("laptop", real_shapes=True, align="principal_axes").align == "principal_axes"
    with pytest.raises(ValueError, match=r"TrainConfig.align must be one of \['none', 'principal_axes'\]"):
        train_config("laptop", align="auto")
    with pytest.raises(ValueError, match="needs two 3D shapes"):
        alignment_for("principal_axes", shapes.get("circle"), shapes.get("star"))


@pytest.mark.slow
def test_a_morph_of_a_turned_ring_file_is_turned_recorded_and_rebuilt(tmp_path, capsys):
    """A genus-1 mesh file whose hole lies across the torus's, with train.align: principal_axes: the run turns
    it, says so, records the turn, and meshes and judges the turned source (its t = 0 frame lies flat, as
    the torus). Without the option (the default) it keeps its pose."""
    import json

    import yaml

    from efis_nb.runs.cli import main
    from efis_nb.training.checkpoint import load_checkpoint
    torus = shapes.get("torus")
    ring = torus.mesh.copy()
    ring.vertices = np.asarray(ring.vertices) @ _rot([1, 0, 0], np.pi / 2).T        # hole axis along y
    ring.export(tmp_path / "ring.ply")
    cfg = {"source": "ring.ply", "target": "torus", "preset": "ci", "sdf": {"res": 64, "check_res": 64},
           "train": {"steps": 20, "batch_size": 200, "align": "principal_axes"},
           "reconstruction": {"times": [0, 1], "res": 48, "modes": ["forw"]}}
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["morph", str(tmp_path / "r.yaml"), "--out", str(tmp_path / "run")]) == 0
    assert ("the source is turned onto the target's principal axes first (train.align: principal_axes"
            in capsys.readouterr().out)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    a = metrics["alignment"]
    assert a["how"] == "principal_axes" and a["chamfer_aligned"] < 0.1 * a["chamfer_as_given"]
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["meta"]["alignment"] == a
    frame = trimesh.load(tmp_path / "run" / "meshes" / "forw_t0.00.ply", process=False)
    extent = np.ptp(np.asarray(frame.vertices), axis=0)
    assert extent[2] < 0.6 and extent[1] > 1.2, extent             # flat in z like the torus, not standing in y
    # by default the same file keeps its pose
    (tmp_path / "n.yaml").write_text(yaml.safe_dump({**cfg, "train": {"steps": 20, "batch_size": 200}}))
    assert main(["morph", str(tmp_path / "n.yaml"), "--out", str(tmp_path / "run_n")]) == 0
    assert json.loads((tmp_path / "run_n" / "metrics.json").read_text())["alignment"] is None
    assert "principal axes first" not in capsys.readouterr().out
    frame = trimesh.load(tmp_path / "run_n" / "meshes" / "forw_t0.00.ply", process=False)
    assert np.ptp(np.asarray(frame.vertices), axis=0)[1] < 0.6
