"""SIREN neural SDFs (Sec. 6: 6 x 128 sine layers, w0 = 60): the network, its fitting to a mesh, files.

:class:`SirenSDF` is an :class:`~efis_nb.surfaces.implicit.Implicit` like the analytic ones; :func:`fit_siren_sdf`
fits it to a mesh with the SIREN/IGR losses (the paper's g0, g1), :func:`save_siren` / :func:`load_siren`
write and read it (atomically; CPU-loadable). All four are also importable from :mod:`efis_nb.surfaces.implicit`.
"""
from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from efis_nb.surfaces.implicit import Implicit, MeshSDF, _check_points, _positive, _vector
from efis_nb.util.atomic import atomic_write
from efis_nb.util.device import default_device, progress_disabled

__all__ = ["SirenSDF", "fit_siren_sdf", "load_siren", "save_siren", "siren_init_"]


def siren_init_(linears, w0: float, generator=None) -> None:
    """SIREN initialisation (Sitzmann et al. 2020), in place: the first layer's weights uniform in
    +-1 / fan_in, the others in +-sqrt(6 / fan_in) / w0, biases in +-1 / sqrt(fan_in). Shared by
    :class:`SirenSDF` and the space-time SIRENs of the morphing peers (NISE, ADADIV)."""
    with torch.no_grad():
        for i, lin in enumerate(linears):
            n = lin.in_features
            bound = 1.0 / n if i == 0 else math.sqrt(6.0 / n) / w0
            lin.weight.uniform_(-bound, bound, generator=generator)
            lin.bias.uniform_(-1 / math.sqrt(n), 1 / math.sqrt(n), generator=generator)


class SirenSDF(Implicit):
    """SIREN network g(u) = W_L h_L + b_L, h_{l+1} = sin(w0 (W_l h_l + b_l)) (Sitzmann et al. 2020).

    The network lives in normalised coordinates u = (x - centre) / scale, the box where the flow is
    trained; :meth:`forward` takes u. :meth:`normalise` maps mesh coordinates x to u and
    :meth:`mesh_sdf` gives the distance in mesh units, scale * g((x - centre) / scale).

    Parameters
    ----------
    dim : d.  hidden : width (paper 128).  layers : number of sine layers (paper 6).
    w0 : frequency factor (paper 60).  centre : (d,), scale : > 0, the stored normalisation
        (buffers ``norm_centre``, ``norm_scale``).
    generator : torch.Generator for the SIREN initialisation: first layer W ~ U(-1/d, 1/d), later
        layers W ~ U(-sqrt(6/n)/w0, sqrt(6/n)/w0), biases ~ U(-1/sqrt(n), 1/sqrt(n)) (n = fan-in).

    Points are cast to the parameters' dtype and the values back to the dtype of the input; the
    device must match the parameters'.
    """

    def __init__(self, dim: int = 3, hidden: int = 128, layers: int = 6, w0: float = 60.0, centre=None,
                 scale: float = 1.0, generator: torch.Generator | None = None):
        super().__init__()
        if int(dim) < 1 or int(hidden) < 1 or int(layers) < 1:
            raise ValueError(f"SirenSDF: expected positive dim, hidden, layers, given {dim}, {hidden}, "
                             f"{layers}")
        self.dim, self.hidden, self.layers, self.w0 = int(dim), int(hidden), int(layers), _positive(w0, "w0")
        sizes = [self.dim] + [self.hidden] * self.layers + [1]
        self.linears = nn.ModuleList(nn.Linear(m, n) for m, n in itertools.pairwise(sizes))
        siren_init_(self.linears, self.w0, generator)
        self.register_buffer("norm_centre", _vector(np.zeros(self.dim) if centre is None else centre,
                                                    self.dim, "centre"))
        self.register_buffer("norm_scale", torch.tensor(_positive(scale, "scale"), dtype=torch.float64))

    def _eval(self, u):
        w = self.linears[0].weight
        if u.device != w.device:
            raise ValueError(f"SirenSDF: parameters are on {w.device}, points on {u.device}; "
                             f"move one with .to()")
        h = u.to(w.dtype)
        for lin in self.linears[:-1]:
            h = torch.sin(self.w0 * lin(h))
        return self.linears[-1](h)[:, 0].to(u.dtype)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """Mesh coordinates (N, d) -> normalised coordinates (N, d)."""
        return (x - self._buf("norm_centre", x)) / self._buf("norm_scale", x)

    def mesh_sdf(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance in mesh units at mesh coordinates x (N, d) -> (N,)."""
        _check_points(x, self.dim, "SirenSDF.mesh_sdf")
        return self._buf("norm_scale", x) * self._eval(self.normalise(x))

    def extra_repr(self):
        return f"dim={self.dim}, hidden={self.hidden}, layers={self.layers}, w0={self.w0}"


def _value_and_grad(g: Implicit, x: torch.Tensor):
    """g(x) (N,) and grad_x g (N, d), keeping the graph for the optimiser."""
    x = x.detach().requires_grad_(True)
    v = g(x)
    (grad,) = torch.autograd.grad(v.sum(), x, create_graph=True)
    return v, grad


def fit_siren_sdf(mesh, *, hidden: int = 128, layers: int = 6, w0: float = 60.0, steps: int = 3000,
                  batch: int = 4096, lr: float = 1e-4, tol: float = 1e-3, seed: int = 0, device=None,
                  progress: bool = True, normalise: bool = True, extent: float = 0.9,
                  weights: dict | None = None, alpha: float = 100.0, sign_supervision: bool = False,
                  dtype: torch.dtype = torch.float32, pool: int = 100_000):
    """Fit a :class:`SirenSDF` to a mesh with the SIREN/IGR losses (the paper's g0, g1, Sec. 6).

    Each step draws ``batch`` surface points (uniform by area, with face normals) and ``batch``
    uniform points in [-1, 1]^d (normalised coordinates) and minimises the weighted sum of

    * ``surface``   mean |g(p)| on surface points (Dirichlet),
    * ``normal``    mean 1 - cos(grad g(p), n_p) (Neumann),
    * ``eikonal``   mean | |grad g| - 1 | on surface and uniform points,
    * ``off``       mean exp(-alpha |g(q)|) on uniform points (no spurious zero level sets),
    * ``sign``      (with ``sign_supervision``) mean |g(q) - d(q)| against :class:`MeshSDF` d,
                    precomputed on ``pool // 10`` uniform points (the mesh must be watertight).

    Default weights (SIREN's): surface 3e3, normal 1e2, eikonal 5e1, off 1e2, sign 1e2. Stops early
    once mean |g| on 4096 held-out surface points is below ``tol`` (default 1e-3 in normalised units,
    checked every 25 steps). Adam with learning rate ``lr``; ``seed`` fixes initialisation and samples.

    Parameters
    ----------
    mesh : trimesh.Trimesh (3D).  normalise : map the bounding box centre to 0 and its largest half
        side to ``extent``; otherwise the identity normalisation.  dtype : parameter dtype.
    pool : number of surface samples drawn once, batches are drawn from them.

    Returns
    -------
    (SirenSDF, report) with report keys ``surface_error`` (mean |g| on held-out surface points),
    ``eikonal_error`` (mean ||grad g| - 1| on held-out surface and uniform points),
    ``normal_error`` (mean 1 - cos(grad g, n) on held-out surface points), ``steps``,
    ``converged`` (tol reached), ``tol``, ``losses`` (last step's terms).
    """
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise TypeError(f"fit_siren_sdf: expected a non-empty trimesh.Trimesh, given {type(mesh).__name__}")
    device = torch.device(device) if device is not None else default_device()
    w = {"surface": 3e3, "normal": 1e2, "eikonal": 5e1, "off": 1e2, "sign": 1e2}
    if weights:
        unknown = set(weights) - set(w)
        if unknown:
            raise ValueError(f"weights: expected keys among {sorted(w)}, given unknown {sorted(unknown)}")
        w.update(weights)
    d = int(mesh.vertices.shape[1])
    lo, hi = mesh.bounds
    centre, scale = ((lo + hi) / 2, float((hi - lo).max()) / 2 / extent) if normalise else (np.zeros(d), 1.0)
    gen = torch.Generator().manual_seed(seed)
    sdf = SirenSDF(d, hidden, layers, w0, centre=centre, scale=scale, generator=gen)
    sdf = sdf.to(dtype=dtype, device=device)

    pts, fid = trimesh.sample.sample_surface(mesh, pool + 4096, seed=seed)
    pts = sdf.normalise(torch.as_tensor(pts, dtype=torch.float64)).to(dtype=dtype, device=device)
    nrm = torch.as_tensor(mesh.face_normals[fid], dtype=dtype, device=device)
    held_p, held_n, pts, nrm = pts[:4096], nrm[:4096], pts[4096:], nrm[4096:]
    held_q = (torch.rand(4096, d, generator=gen, dtype=torch.float64) * 2 - 1).to(dtype=dtype, device=device)
    if sign_supervision:
        sq = torch.rand(max(pool // 10, batch), d, generator=gen, dtype=torch.float64) * 2 - 1
        sd = MeshSDF(mesh)(sq * scale + torch.as_tensor(centre)) / scale      # normalised units
        sq, sd = sq.to(dtype=dtype, device=device), sd.to(dtype=dtype, device=device)

    opt = torch.optim.Adam(sdf.parameters(), lr=lr)
    converged, step, terms = False, 0, {}
    bar = tqdm(range(steps), desc="fit SIREN SDF", disable=(not progress) or progress_disabled())
    for step in bar:
        idx = torch.randint(0, pts.shape[0], (batch,), generator=gen).to(device)
        q = (torch.rand(batch, d, generator=gen, dtype=torch.float64) * 2 - 1).to(dtype=dtype, device=device)
        vp, gp = _value_and_grad(sdf, pts[idx])
        vq, gq = _value_and_grad(sdf, q)
        terms = {
            "surface": vp.abs().mean(),
            "normal": (1 - torch.cosine_similarity(gp, nrm[idx], dim=1)).mean(),
            "eikonal": (torch.cat([gp, gq]).norm(dim=1) - 1).abs().mean(),
            "off": torch.exp(-alpha * vq.abs()).mean(),
        }
        if sign_supervision:
            j = torch.randint(0, sq.shape[0], (batch,), generator=gen).to(device)
            terms["sign"] = (sdf(sq[j]) - sd[j]).abs().mean()
        loss = sum(w[k] * v for k, v in terms.items())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        bar.set_postfix(loss=f"{float(loss.detach()):.2g}", refresh=False)      # one short field: one line
        if step % 25 == 24 or step == steps - 1:
            with torch.no_grad():
                err = float(sdf(held_p).abs().mean())
            if err < tol:
                converged = True
                break
    bar.close()
    vp, gp = _value_and_grad(sdf, held_p)
    _, gq = _value_and_grad(sdf, held_q)
    report = {
        "surface_error": float(vp.detach().abs().mean()),
        "normal_error": float((1 - torch.cosine_similarity(gp.detach(), held_n, dim=1)).mean()),
        "eikonal_error": float((torch.cat([gp, gq]).detach().norm(dim=1) - 1).abs().mean()),
        "steps": step + 1 if steps > 0 else 0,
        "converged": converged,
        "tol": tol,
        "losses": {k: float(v.detach()) for k, v in terms.items()},
    }
    return sdf, report


_FORMAT = "efis_nb.SirenSDF/v1"


def save_siren(sdf: SirenSDF, path) -> Path:
    """Save a :class:`SirenSDF` (sizes, w0, normalisation, weights, format tag), atomically."""
    if not isinstance(sdf, SirenSDF):
        raise TypeError(f"save_siren: expected a SirenSDF, given {type(sdf).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": _FORMAT, "dim": sdf.dim, "hidden": sdf.hidden, "layers": sdf.layers, "w0": sdf.w0,
               "centre": sdf.norm_centre.tolist(), "scale": float(sdf.norm_scale),
               "state_dict": {k: v.detach().cpu() for k, v in sdf.state_dict().items()}}
    return atomic_write(path, lambda f: torch.save(payload, f))


def load_siren(path, map_location="cpu") -> SirenSDF:
    """Load a checkpoint written by :func:`save_siren` onto ``map_location``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_siren: no SirenSDF checkpoint at {path} (file does not exist)")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:
        raise ValueError(f"load_siren: {path} is not a SirenSDF checkpoint "
                         f"({type(err).__name__}: {err})") from err
    if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
        tag = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"load_siren: {path} is not a SirenSDF checkpoint: expected format {_FORMAT!r}, "
                         f"given {tag!r}")
    state = _checked_state(payload, path)
    sdf = SirenSDF(payload["dim"], payload["hidden"], payload["layers"], payload["w0"],
                   centre=payload["centre"], scale=payload["scale"])
    sdf = sdf.to(dtype=state["linears.0.weight"].dtype)
    sdf.load_state_dict(state)
    return sdf.to(map_location)


def _checked_state(payload: dict, path) -> dict:
    """The payload's weights, after checking its sizes against them (before allocating anything)."""
    missing = [k for k in ("dim", "hidden", "layers", "w0", "centre", "scale", "state_dict") if k not in payload]
    if missing:
        raise ValueError(f"load_siren: {path} is an incomplete SirenSDF checkpoint: missing {missing}")
    sizes = {k: payload[k] for k in ("dim", "hidden", "layers")}
    if any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in sizes.values()):
        raise ValueError(f"load_siren: {path}: dim, hidden and layers must be positive ints, given {sizes}")
    state = payload["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"load_siren: {path}: state_dict must be a dict of tensors")
    if len(state) != 2 * (sizes["layers"] + 1) + 2:   # a crafted layer count: refused before listing them
        raise ValueError(f"load_siren: {path}: the weights do not match its sizes {sizes} ({len(state)} "
                         f"tensors for {sizes['layers']} layers)")
    widths = [sizes["dim"]] + [sizes["hidden"]] * sizes["layers"] + [1]
    expected = {"norm_centre": (sizes["dim"],), "norm_scale": ()}
    for i, (m, n) in enumerate(itertools.pairwise(widths)):
        expected[f"linears.{i}.weight"], expected[f"linears.{i}.bias"] = (n, m), (n,)
    given = {k: tuple(v.shape) for k, v in state.items()}
    if given != expected:
        bad = sorted(k for k in set(expected) | set(given) if expected.get(k) != given.get(k))
        raise ValueError(f"load_siren: {path}: the weights do not match its sizes {sizes} ("
                         + ", ".join(f"{k}: {given.get(k)} vs {expected.get(k)}" for k in bad[:3]) + ")")
    return state
