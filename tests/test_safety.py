"""Argument checks and resource limits: crafted files, impossible options, empty batches (issue 12)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from efis_nb.flow.efis_flow import EFISFlow
from efis_nb.morphing import fields
from efis_nb.surfaces import siren
from efis_nb.surfaces.implicit import Circle
from efis_nb.training.checkpoint import load_checkpoint, load_flow, save_checkpoint
from efis_nb.training.settings import train_config
from efis_nb.training.trainer import Trainer


def _flow_checkpoint(tmp_path, **flow_kw):
    flow = EFISFlow(dim=2, preset="ci", **flow_kw).double()

    def loss_fn(model, step, generator):
        x = torch.rand(8, 2, generator=generator, dtype=torch.float64)
        v = model(x, 0.0, 0.5).pow(2).mean()
        return v, {}
    trainer = Trainer(flow, loss_fn, train_config("ci", steps=6, dtype="float64"))   # best weights from step 4 (Schedule)
    trainer.fit()
    return save_checkpoint(tmp_path / "c.pt", trainer)


@pytest.mark.parametrize("kw, exc, pattern", [
    (dict(dim=2.7), TypeError, "dim must be an int, got 2.7"),
    (dict(dim=True), TypeError, "dim must be an int, got True"),
    (dict(dim=2, n_layers=0), ValueError, "n_layers must be >= 1, got 0"),
    (dict(dim=2, width=0), ValueError, "width must be >= 1"),
    (dict(dim=2, w0=0.0), ValueError, "w0 must be a finite number > 0"),
    (dict(dim=2, w0=-3.0), ValueError, "w0 must be a finite number > 0"),
    (dict(dim=2, w0=float("nan")), ValueError, "w0 must be a finite number > 0"),
    (dict(dim=2, s_max=float("inf")), ValueError, "s_max must be a finite number > 0"),
])
def test_impossible_flow_options_are_refused(kw, exc, pattern):
    with pytest.raises(exc, match=pattern):
        EFISFlow(preset="ci", **kw)
    assert EFISFlow(dim=np.int64(2), preset="ci").dim == 2


def test_derivatives_of_an_empty_batch_are_empty():
    flow = EFISFlow(dim=3, preset="ci").double().perturb_(0.3, torch.Generator().manual_seed(0))
    x = torch.zeros(0, 3, dtype=torch.float64)
    y, ld, J, dy = flow.psi_derivatives(x, 0.3)
    assert y.shape == (0, 3) and ld.shape == (0,) and J.shape == (0, 3, 3) and dy.shape == (0, 3)
    assert flow.psi_derivatives(x, 0.3, with_dt=False)[3] is None
    assert flow.jacobian(x, 0.3).shape == (0, 3, 3) and flow.dpsi_dt(x, 0.3).shape == (0, 3)
    xi, ldi, Ji = flow.psi_inv_derivatives(x, 0.3)
    assert xi.shape == (0, 3) and ldi.shape == (0,) and Ji.shape == (0, 3, 3)
    # and a non-empty batch still gives the Jacobian of psi_t (against autograd, float64)
    p = torch.rand(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    ref = torch.autograd.functional.jacobian(lambda q: flow.psi(q[None], 0.3)[0][0], p[2])
    assert torch.allclose(flow.jacobian(p, 0.3)[2], ref, atol=1e-10)


def test_advect_chunk_and_morph_field_checks():
    flow = EFISFlow(dim=2, preset="ci").double().perturb_(0.3, torch.Generator().manual_seed(0))
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (7, 2))
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="chunk must be a positive int"):
            fields.advect(pts, flow, 0.5, chunk=bad)
    assert np.allclose(fields.advect(pts, flow, 0.5, chunk=3), fields.advect(pts, flow, 0.5))
    g = Circle(0.5).double()
    field = fields.MorphField(flow, lambda x: torch.stack([g(x), g(x)], 1), g, "forw")
    x = torch.zeros(4, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"g0 must map points \(N, 2\) to values \(N,\), but for \(4, 2\) "
                                         r"points it returned \(4, 2\)"):
        field(x, 0.5)
    plain = fields.MorphField(flow, lambda x: g(x), g, "meanw")
    assert torch.allclose(plain(x, 0.3), fields.MorphField(flow, g, g, "meanw")(x, 0.3), atol=0)
    with pytest.warns(UserWarning, match=r"outside \[0, 1\]"):
        plain(x, 1.5)
    with pytest.warns(UserWarning, match=r"outside \[0, 1\]"):
        plain(x, torch.tensor([0.0, 0.5, -0.2, 1.0], dtype=torch.float64))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plain(x, 1.0)
        plain(x, 0.0)


def test_crafted_flow_checkpoint_sizes_are_refused_before_allocating(tmp_path):
    path = _flow_checkpoint(tmp_path)
    ckpt = load_checkpoint(path)
    for key, value in (("width", 10**6), ("n_layers", 300), ("dim", 3)):
        crafted = dict(ckpt, flow_config={**ckpt["flow_config"], key: value})
        torch.save(crafted, tmp_path / "crafted.pt")
        with pytest.raises(ValueError, match="weights do not match its flow_config"):
            load_flow(tmp_path / "crafted.pt")
    torch.save(dict(ckpt, best_state={}), tmp_path / "empty.pt")
    with pytest.raises(ValueError, match="best weights do not match"):
        load_flow(tmp_path / "empty.pt")
    torch.save(dict(ckpt, flow_config={**ckpt["flow_config"], "w0": float("nan")}), tmp_path / "nan.pt")
    with pytest.raises(ValueError, match="invalid flow_config"):
        load_flow(tmp_path / "nan.pt")
    torch.save(dict(ckpt, model_state={k: v[..., :1] for k, v in ckpt["model_state"].items()}), tmp_path / "cut.pt")
    trainer = Trainer(EFISFlow(dim=2, preset="ci").double(), lambda m, s, g: (m.layers[0].w_in.sum(), {}),
                      train_config("ci", steps=2, dtype="float64"))
    with pytest.raises(ValueError, match="cannot resume .* its weights do not fit the model"):
        trainer.resume(tmp_path / "cut.pt")
    flow = load_flow(path)   # the genuine file still loads, with its weights
    for k, v in flow.state_dict().items():
        assert torch.equal(v, ckpt["best_state"][k])


def test_crafted_siren_files_are_refused_before_allocating(tmp_path):
    g = siren.SirenSDF(3, hidden=8, layers=2, w0=30.0)
    path = siren.save_siren(g, tmp_path / "g.pt")
    payload = torch.load(path, weights_only=True)
    for change, pattern in [({"hidden": 10**6}, "do not match its sizes"),
                            ({"layers": 10**6}, "do not match its sizes"),
                            ({"hidden": 2.5}, "must be positive ints"),
                            ({"state_dict": []}, "must be a dict of tensors")]:
        torch.save({**payload, **change}, tmp_path / "crafted.pt")
        with pytest.raises(ValueError, match=pattern):
            siren.load_siren(tmp_path / "crafted.pt")
    torch.save({k: v for k, v in payload.items() if k != "dim"}, tmp_path / "nodim.pt")
    with pytest.raises(ValueError, match=r"incomplete SirenSDF checkpoint: missing \['dim'\]"):
        siren.load_siren(tmp_path / "nodim.pt")
    back = siren.load_siren(path)
    x = torch.rand(6, 3)
    assert torch.equal(back(x), g(x))


def test_no_grad_evaluation_runs_in_chunks_with_the_same_results():
    flow = EFISFlow(dim=3, preset="ci").double().perturb_(0.3, torch.Generator().manual_seed(2))
    x = torch.rand(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * 2 - 1
    t = torch.linspace(0, 1, 50, dtype=torch.float64)
    with torch.no_grad():
        whole = (flow(x, 0.2, t), flow.phi(x, t, 0.4, with_logdet=True)[1], *flow.psi(x, t), *flow.psi_inv(x, 0.7))
    calls = []
    flow.layers[0].register_forward_pre_hook(lambda mod, args: calls.append(args[0].shape[0]))
    flow.eval_chunk = 7
    with torch.no_grad():
        parts = (flow(x, 0.2, t), flow.phi(x, t, 0.4, with_logdet=True)[1], *flow.psi(x, t), *flow.psi_inv(x, 0.7))
    assert max(calls) == 7 and len(calls) == 3 * 8     # 8 chunks: phi twice, psi once (psi_inv: .inverse)
    for a, b in zip(whole, parts):
        assert a.shape == b.shape and torch.allclose(a, b, rtol=0, atol=1e-11)   # BLAS blocking only
    calls.clear()
    y = flow(x.requires_grad_(True), 0.2, t)                 # with autograd: one pass, differentiable
    assert calls == [50] and y.requires_grad


def test_out_of_memory_with_autograd_says_how_to_avoid_it():
    flow = EFISFlow(dim=2, preset="ci")

    def exhausted(*args, **kwargs):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:121] DefaultCPUAllocator: not enough memory: "
                           "you tried to allocate 8589934592 bytes.")
    flow.layers[2].forward = exhausted
    with pytest.raises(MemoryError, match=r"autograd on ran out of memory .* torch.no_grad\(\)"):
        flow(torch.zeros(10, 2), 0.0, 1.0)
    flow.layers[2].forward = lambda *a, **k: (_ for _ in ()).throw(RuntimeError("shape mismatch"))
    with pytest.raises(RuntimeError, match="shape mismatch"):   # other errors pass through unchanged
        flow(torch.zeros(10, 2), 0.0, 1.0)


# ----------------------------------------------------------------------------- meshes no solid can come from
def test_meshes_that_bound_no_solid_are_refused_with_what_is_wrong(tmp_path, monkeypatch):
    """Open sheets, faces without area, an outward-facing sphere inside another, and too many faces are
    refused with what is wrong; quads load as triangles and a hollow ball (inward cavity) is a valid solid."""
    import numpy as np
    import trimesh

    from efis_nb.surfaces import mesh_io
    box = trimesh.creation.box()
    trimesh.Trimesh(box.vertices, box.faces[2:]).export(tmp_path / "open.ply")
    with pytest.raises(mesh_io.MeshError, match=r"is not watertight \(4 boundary edges"):
        mesh_io.check_mesh(mesh_io.load_mesh(tmp_path / "open.ply"), "open")
    (tmp_path / "degen.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 0 0 0\nf 1 2 3\nf 1 2 4\nf 2 3 1\n")
    with pytest.raises(ValueError, match=r"has no face with a non-zero area \(3 faces, all degenerate"):
        mesh_io.load_mesh(tmp_path / "degen.obj")
    outer, inner = trimesh.creation.icosphere(2, radius=0.8), trimesh.creation.icosphere(2, radius=0.4)
    w = mesh_io.winding_numbers(outer, np.array([[0.0, 0, 0], [0.5, 0.1, 0], [0.0, 0, 0.9], [2.0, 0, 0]]))
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=1e-9)
    nested = trimesh.util.concatenate([outer, inner])
    with pytest.raises(mesh_io.MeshError, match=r"component 2 of 2 \(162 vertices\) has winding number 2 just "
                                                r"inside and 1 just outside"):
        mesh_io.check_mesh(nested, "nested")
    cavity = inner.copy()
    cavity.invert()
    with pytest.warns(UserWarning, match="2 connected components"):
        report = mesh_io.check_mesh(trimesh.util.concatenate([outer, cavity]), "hollow")
    assert report.n_components == 2 and report.component_genus == [0, 0]
    (tmp_path / "quads.obj").write_text("v -1 -1 -1\nv 1 -1 -1\nv 1 1 -1\nv -1 1 -1\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\n"
                                        "v -1 1 1\nf 1 4 3 2\nf 5 6 7 8\nf 1 2 6 5\nf 2 3 7 6\nf 3 4 8 7\nf 4 1 5 8\n")
    quads = mesh_io.load_mesh(tmp_path / "quads.obj")
    assert len(quads.faces) == 12 and mesh_io.check_mesh(quads, "quads").genus == 0
    monkeypatch.setattr(mesh_io, "MAX_FACES", 100)
    outer.export(tmp_path / "many.ply")
    with pytest.raises(ValueError, match=r"many.ply' has 320 faces; expected at most 100 \(checking and fitting"):
        mesh_io.load_mesh(tmp_path / "many.ply")
    monkeypatch.setenv("EFIS_ALLOW_LARGE", "1")
    assert len(mesh_io.load_mesh(tmp_path / "many.ply").faces) == 320
