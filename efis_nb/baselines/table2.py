"""Table 2: the backbones at a similar size, their flow errors, times and memory, and the paper's numbers.

:func:`similar_size_models` builds the six columns (EFIS, iResNet, Neural Flow, NCF, NODE, Adjoint-NODE);
:func:`compare_backbones` measures Monte Carlo E_inv, E_group (Eq. 20, 21), forward and auto-diff times,
and the memory reverse-mode differentiation needs; :func:`format_table` prints them, with
:data:`PAPER_TABLE2` under ours when asked.
"""
from __future__ import annotations

import functools
import statistics
import time

import torch
from torch import nn

from efis_nb.baselines.backbone import _efis_parameters
from efis_nb.baselines.iresnet import IResNetFlow
from efis_nb.baselines.ncf import NeuralConjugateFlow
from efis_nb.baselines.neural_flow import NeuralFlow
from efis_nb.baselines.node import NODEFlow
from efis_nb.flow.efis_flow import EFISFlow
from efis_nb.morphing import metrics

__all__ = ['PAPER_TABLE2', 'TABLE2_MODELS', 'TABLE2_SETTINGS', 'compare_backbones', 'format_table',
           'similar_size_models']


# ---------------------------------------------------------------------------------------------- sizing
#: The models of Table 2, in the paper's column order, and how each is built here.
TABLE2_MODELS = ("EFIS", "iResNet", "NeuralFlow", "NCF", "NODE", "Adjoint-NODE")
#: How the baselines of Table 2 are built (:func:`similar_size_models`, ``settings``).
TABLE2_SETTINGS = ("authors", "perturbed")


def _table2_builders(settings: str = "authors"):
    if settings == "authors":
        return {
            "EFIS": EFISFlow,
            "iResNet": IResNetFlow.authors,
            "NeuralFlow": NeuralFlow,
            "NCF": NeuralConjugateFlow.authors,
            "NODE": functools.partial(NODEFlow.authors, adjoint=False),
            "Adjoint-NODE": NODEFlow.authors,
        }
    return {
        "EFIS": EFISFlow,
        "iResNet": functools.partial(IResNetFlow.authors, gain=True, power_iteration="cached"),
        "NeuralFlow": NeuralFlow,
        "NCF": NeuralConjugateFlow,
        "NODE": NODEFlow,
        "Adjoint-NODE": functools.partial(NODEFlow, adjoint=True),
    }


def similar_size_models(dim: int, preset: str = "laptop", *, perturb: float | dict | None = None, seed: int = 0,
                        dtype: torch.dtype | None = None, device=None, rel_tol: float = 0.25,
                        options: dict | None = None, models=TABLE2_MODELS,
                        settings: str = "authors") -> dict[str, nn.Module]:
    """EFIS and the baselines of Table 2 (the paper's "models of similar size"), in its column order.

    ``settings="authors"`` (default): ``EFIS`` (:class:`~efis_nb.flow.efis_flow.EFISFlow`), ``iResNet``
    (:meth:`IResNetFlow.authors`: no gain, one power iteration per layer evaluation, exactly 15 fixed-point
    iterations), ``NeuralFlow`` (linear time factor, evaluated as a flow), ``NCF``
    (:meth:`NeuralConjugateFlow.authors`: their static RealNVP H with fan-in-d SIRENs, A and b drawn as
    theirs), ``NODE`` and ``Adjoint-NODE`` (:meth:`NODEFlow.authors`: their velocity network and
    tolerances, every point integrated to the first point's time, the second with the adjoint solver as
    their class has it, the first without: the same ODE, so the same errors, other times and memory). The
    authors' iResNet and NCF are untrained random draws, as the paper's networks: they are not perturbed
    (``perturb`` skips models whose ``authors_draw`` is True). ``settings="perturbed"``: the readings
    before issue 26, every model starting at the identity and perturbed (the iResNet with our gains and
    exact, cached spectral norms, the NCF with EFIS's couplings at t = 0, the NODE per point). At the
    ``paper`` preset the baselines have the authors' sizes (NODE 331,011, iResNet 468,498, NCF 417,876
    parameters in 3D, against EFIS's 411,684); at the other presets their widths are matched to EFIS's count.

    Parameters
    ----------
    dim : int
    preset : str
        EFIS preset (``ci``, ``laptop``, ``paper``); the baselines are sized to its parameter count.
    perturb : float or dict name -> float, optional
        If given, every model (or every model named in the dict) is perturbed with
        ``perturb_(scale, generator)``, the generator seeded with ``seed`` (which also seeds the initial
        weights, without touching torch's global generator), so that none is the identity map
        (all errors would then be 0 trivially). The same scale moves points by different amounts in
        different models (``displacement`` in :func:`compare_backbones` shows by how much); a dict lets
        the deformations be made comparable.
    dtype, device : optional
        Move the models there (default: torch's default dtype, CPU).
    rel_tol : float
        Every model's parameter count must be within ``rel_tol`` of EFIS's (else RuntimeError).
    options : dict name -> dict, optional
        Extra keyword arguments per model, e.g. ``{"NODE": {"rtol": 1e-5}, "iResNet": {"n_iter": 5}}``
        (size options that break the ``rel_tol`` match are errors).
    models : sequence of names
        Which of :data:`TABLE2_MODELS` to build (default all six).
    settings : {"authors", "perturbed"}
        See above (:data:`TABLE2_SETTINGS`).

    Returns
    -------
    dict name -> model, in the order of ``models``.
    """
    if settings not in TABLE2_SETTINGS:
        raise ValueError(f"settings must be one of {TABLE2_SETTINGS}, got {settings!r}")
    classes = _table2_builders(settings)
    unknown = [m for m in models if m not in classes]
    if unknown:
        raise KeyError(f"unknown models {unknown}; models are {list(classes)}")
    options = dict(options or {})
    unknown = set(options) - set(models)
    if unknown:
        raise KeyError(f"options name unknown models {sorted(unknown)}; models are {list(models)}")
    if "NODE" in options and "Adjoint-NODE" not in options:     # the same ODE unless told otherwise
        options["Adjoint-NODE"] = dict(options["NODE"])
    with torch.random.fork_rng(devices=[]):        # reproducible initial weights, global RNG untouched
        torch.manual_seed(seed)
        built = {name: classes[name](dim, preset, **options.get(name, {})) for name in models}
    n_ref = _efis_parameters(dim, preset)
    for name, m in built.items():
        if abs(m.num_parameters() - n_ref) > rel_tol * n_ref:
            raise RuntimeError(f"{name} has {m.num_parameters()} parameters, more than {rel_tol:.0%} away "
                               f"from EFIS's {n_ref} at preset {preset!r}")
    same_ode = ("NODE" in built and "Adjoint-NODE" in built
                and options.get("NODE", {}) == {k: v for k, v in options.get("Adjoint-NODE", {}).items()})
    if same_ode:                                   # one ODE, two ways to differentiate it
        built["Adjoint-NODE"].load_state_dict(built["NODE"].state_dict())
    if isinstance(perturb, dict):
        unknown = set(perturb) - set(built)
        if unknown:
            raise KeyError(f"perturb names unknown models {sorted(unknown)}; models are {list(built)}")
        scales = dict(perturb)
    else:
        scales = {name: perturb for name in built} if perturb is not None else {}
    scales = {k: v for k, v in scales.items() if not getattr(built[k], "authors_draw", False)}
    gen = torch.Generator().manual_seed(seed)
    for name, m in built.items():
        m.to(dtype=dtype, device=device)
        if scales.get(name) is not None:
            if name == "Adjoint-NODE" and same_ode and scales.get("NODE") == scales[name]:
                m.load_state_dict(built["NODE"].state_dict())       # the same perturbed ODE
            else:
                m.perturb_(scales[name], gen)
    return built


#: The paper's Table 2 ("Explicit flows for implicit surfaces", SIGGRAPH 2026): 5000 untrained inputs on a
#: V100, float32. E_inv and E_group as (mean, std) in units of 1e-8 (as printed there), times in ms,
#: memory in MB.
PAPER_TABLE2 = {
    "EFIS":         dict(parameters=421302, E_inv=(11.46, 74.32), E_group=(10.22, 28.51),
                         forward_ms=19.65, autodiff_ms=82.24, memory_mb=492.7),
    "iResNet":      dict(parameters=407862, E_inv=(3348.0, 3152.0), E_group=(418.6, 477.5),
                         forward_ms=130.1, autodiff_ms=167.7, memory_mb=3088.0),
    "NeuralFlow":   dict(parameters=421302, E_inv=(4.295, 6.671), E_group=(267.0, 351.2),
                         forward_ms=36.15, autodiff_ms=104.8, memory_mb=487.4),
    "NCF":          dict(parameters=417948, E_inv=(25.68, 131.2), E_group=(28.31, 96.08),
                         forward_ms=18.71, autodiff_ms=80.03, memory_mb=484.3),
    "NODE":         dict(parameters=413699, E_inv=(22.08, 30.00), E_group=(17.33, 23.07),
                         forward_ms=26.58, autodiff_ms=123.4, memory_mb=2585.0),
    "Adjoint-NODE": dict(parameters=413699, E_inv=(22.08, 30.00), E_group=(17.33, 23.07),
                         forward_ms=27.82, autodiff_ms=2022.0, memory_mb=0.1538),
}


# ---------------------------------------------------------------------------------------------- measuring
def _sync(device: torch.device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device, repeats):
    """Run ``fn`` once to warm up, then ``repeats`` times; return the wall times in ms."""
    fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(1e3 * (time.perf_counter() - start))
    return times


def _saved_tensor_bytes(fn, exclude):
    """Run ``fn`` and return (its result, bytes of distinct storages saved for backward during it).

    Storages of ``exclude`` (parameters, inputs: they exist anyway) are not counted; a storage saved
    several times counts once. This is the activation memory reverse-mode differentiation must keep,
    the part of the peak that grows with the batch (and what the adjoint method avoids).
    """
    skip = {t.untyped_storage().data_ptr() for t in exclude}
    seen = {}

    def pack(t):
        storage = t.untyped_storage()
        if storage.data_ptr() not in skip:
            seen[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, sum(seen.values())


def compare_backbones(models: dict, *, dim: int, n: int = 5000, seed: int = 0, repeats: int = 3,
                      num_threads: int | None = 1) -> list[dict]:
    """Measure the models like Table 2: parameters, E_inv, E_group, forward/auto-diff time, memory.

    Parameters
    ----------
    models : dict name -> model
        Models with the interface of this module (EFISFlow included), all of dimension ``dim``.
    dim : int
    n : int
        Number of Monte Carlo points (Table 2: 5000).
    seed : int
        Seed of the points and times (the same for every model).
    repeats : int
        Timed repetitions (after one warm-up run).
    num_threads : int or None
        torch CPU threads while measuring (restored afterwards); None leaves torch's setting. Default 1:
        for these small models on a shared CPU one thread is steadier and much faster under load
        (notebook 01's ci table, the six models at 300 points, measured side by side on this 2-core
        machine at a load average of about 6: 328 s with 2 threads, 10.2 s with one).

    Returns
    -------
    list of dict, one per model, with keys
        ``model``, ``parameters``,
        ``E_inv``, ``E_group``: Eq. (20), (21) by Monte Carlo (:mod:`efis_nb.morphing.metrics`), x uniform in
        [-1, 1]^d, t uniform in [0, 1], (t, s) uniform with t + s in [0, 1]; ``E_inv_std``,
        ``E_group_std``: the standard deviations of the per-point squared errors (Table 2's "+-"),
        ``forward_ms`` (median), ``forward_ms_std``: ``model(x, 0, t)`` under ``torch.no_grad``,
        ``autodiff_ms`` (median), ``autodiff_ms_std``: forward and ``backward()`` of the sum of the outputs,
        w.r.t. the inputs x *and* all parameters (what a training step with a gradient loss needs),
        ``saved_mb``: MB of tensors autograd saves for that backward (see :func:`_saved_tensor_bytes`),
        ``peak_mb``: on CUDA, peak allocated memory above the baseline during forward + backward
        (``torch.cuda.max_memory_allocated``); ``None`` on CPU, where no allocator statistic is reliable,
        ``nfe``: velocity evaluations of one forward call for ODE models, else ``None``,
        ``displacement``: mean ||model(x, 0, t) - x||, to see that the models really deform space,
        ``device``, ``dtype``.

    Notes
    -----
    EFIS's forward is two network passes (psi_{t0}^{-1}, then psi_{t0+t}), a Neural Flow's one (F(x, t)),
    a NODE's ``nfe`` passes. Timings are wall-clock medians: on a shared, loaded CPU they can vary several
    fold between runs, so compare rows of one call only (one intra-op thread, ``torch.set_num_threads(1)``,
    is much steadier for these small models); NFE and ``saved_mb`` do not depend on the load.
    """
    if not models:
        raise ValueError("models must be a non-empty dict name -> model")
    if n < 1 or repeats < 1:
        raise ValueError(f"n and repeats must be >= 1, got n={n}, repeats={repeats}")
    for name, model in models.items():
        if getattr(model, "dim", None) != dim:
            raise ValueError(f"model {name!r} has dim={getattr(model, 'dim', None)}, expected dim={dim}")
    threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    try:
        return [{"model": name, **_measure(model, dim, n, seed, repeats)} for name, model in models.items()]
    finally:
        torch.set_num_threads(threads)


def _measure(model, dim: int, n: int, seed: int, repeats: int) -> dict:
    """One row of :func:`compare_backbones` (without the name)."""
    ref = next(model.parameters())
    device, dtype = ref.device, ref.dtype
    gen = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, dim, generator=gen, dtype=dtype) * 2 - 1).to(device)
    t = torch.rand(n, generator=gen, dtype=dtype).to(device)
    e_inv = metrics.inversion_error(model, n=n, dim=dim, seed=seed, inverse=getattr(model, "inverse", None),
                                    reduce=False).double()
    e_group = metrics.group_error(model, n=n, dim=dim, seed=seed, reduce=False).double()

    def forward():
        return model(x, 0.0, t)

    def autodiff():
        xg = x.detach().requires_grad_(True)
        model(xg, 0.0, t).sum().backward()
        model.zero_grad(set_to_none=True)

    with torch.no_grad():
        displacement = float((forward() - x).norm(dim=1).mean())
        nfe = getattr(model, "nfe", None)
        fwd = _timed(forward, device, repeats)
    ad = _timed(autodiff, device, repeats)

    xg = x.detach().requires_grad_(True)
    params = [p for p in model.parameters() if p.requires_grad]
    _, saved = _saved_tensor_bytes(lambda: model(xg, 0.0, t), exclude=[*params, xg, t])
    peak_mb = None
    if device.type == "cuda":
        _sync(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        autodiff()
        _sync(device)
        peak_mb = (torch.cuda.max_memory_allocated(device) - base) / 2**20
    model.zero_grad(set_to_none=True)
    return {"parameters": int(model.num_parameters()), "E_inv": float(e_inv.mean()),
            "E_inv_std": float(e_inv.std()), "E_group": float(e_group.mean()), "E_group_std": float(e_group.std()),
            "forward_ms": statistics.median(fwd), "forward_ms_std": statistics.pstdev(fwd),
            "autodiff_ms": statistics.median(ad), "autodiff_ms_std": statistics.pstdev(ad),
            "saved_mb": saved / 2**20, "peak_mb": peak_mb, "nfe": nfe, "displacement": displacement,
            "device": str(device), "dtype": str(dtype).replace("torch.", "")}


def format_table(rows: list[dict], *, paper: bool = False, markdown: bool = False) -> str:
    """A plain-text table of :func:`compare_backbones` rows (one line per model), aligned with spaces.

    With ``paper=True`` every model of :data:`PAPER_TABLE2` gets a second line, ``  paper (V100)``, with the
    paper's numbers in the same units (errors converted from its 1e-8 units; its memory in the memory
    column, against our saved-for-backward MB on a CPU or peak MB on CUDA). With ``markdown=True`` the
    same cells as a Markdown table (``IPython.display.Markdown`` draws it as a table that fits the page),
    the paper's lines in italics.
    """
    if not rows:
        raise ValueError("format_table needs at least one row")
    cols = [("model", "model", str),
            ("parameters", "params", lambda v: f"{v:,}"),
            ("E_inv", "E_inv (mean ± std)", "pm"),
            ("E_group", "E_group (mean ± std)", "pm"),
            ("forward_ms", "forward ms", "ms"),
            ("autodiff_ms", "auto-diff ms", "ms"),
            ("saved_mb", "memory MB", "mem"),
            ("nfe", "NFE", lambda v: "-" if v is None else str(v)),
            ("displacement", "mean |phi-x|", lambda v: f"{v:.3f}")]
    missing = [k for k, _, _ in cols if any(k not in r for r in rows)]
    if missing:
        raise KeyError(f"rows lack the keys {missing}; expected rows from compare_backbones")
    header = [h for _, h, _ in cols]

    def cell(r, key, fmt):
        if fmt == "pm":
            return f"{r[key]:.2e} ± {r[key + '_std']:.1e}"
        if fmt == "ms":
            return f"{r[key]:.1f} ± {r[key + '_std']:.1f}"
        if fmt == "mem":
            return f"{r['peak_mb']:.1f} peak" if r.get("peak_mb") is not None else f"{r[key]:.2f} saved"
        return fmt(r[key])

    def paper_line(name):
        p = PAPER_TABLE2[name]
        return ["  paper (V100)", f"{p['parameters']:,}", f"{p['E_inv'][0] * 1e-8:.2e} ± {p['E_inv'][1] * 1e-8:.1e}",
                f"{p['E_group'][0] * 1e-8:.2e} ± {p['E_group'][1] * 1e-8:.1e}", f"{p['forward_ms']:g}",
                f"{p['autodiff_ms']:g}", f"{p['memory_mb']:g}", "", ""]

    body = []
    for r in rows:
        body.append([cell(r, key, fmt) for key, _, fmt in cols])
        if paper and r["model"] in PAPER_TABLE2:
            body.append(paper_line(r["model"]))
    if markdown:
        def md_line(cells):
            paper_row = cells[0].strip() == "paper (V100)"
            cells = [c.strip() for c in cells]
            if paper_row:
                cells = [f"*{c}*" if c else "" for c in cells]
            return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"
        align = "|" + "|".join(":---" if i == 0 else "---:" for i in range(len(cols))) + "|"
        return "\n".join([md_line(header), align] + [md_line(b) for b in body])
    widths = [max(len(row[i]) for row in [header] + body) for i in range(len(cols))]

    def fmt_line(cells):
        return " | ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    lines = [fmt_line(header), "-+-".join("-" * w for w in widths)] + [fmt_line(b) for b in body]
    return "\n".join(lines)
