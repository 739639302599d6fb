"""INSD (Sang, Canfes, Cao, Bernard and Cremers 2025, "Implicit neural surface deformation with explicit
velocity fields"): a space-time implicit f(x, t) carried by a learned velocity V(x) that moves
corresponding points of S0 onto S1, the version the EFIS paper compares with (Fig. 12, Tables 3 and 4).

The method (as the authors' released code runs it, ``models/methods.py``, ``TargetDeform``, with their
FAUST config ``conf/faust.conf``; read for this)
-------------------------------------------------------------------------------------------------
Two networks. A velocity V(x) (time-independent: 8 x 256, ReLU, output d) moves points by T explicit
Euler steps of unit length (T = 10),

    x_0 = x,    x_{k+1} = x_k + V(x_k),    x_k is the point at time t_k = k / T,            (Euler)

and an implicit f(x, t) (8 x 256, softplus with beta = 100, the input concatenated again at layer 4,
the geometric initialisation of a sphere of radius 1) whose level sets follow V by the level-set
equation with a reinitialisation term,

    r = df/dt + <grad_x f, V> + f R,   R = (w_e / w_lse) n^T (dV/dx) n,   n = grad_x f / |grad_x f|.  (LSE)

INSD needs correspondences: pairs (x_i, y_i) of a source point and the target point it goes to. Training
runs in three phases (``separate_train``), each with its own Adam at 1e-3 halved every 2000 epochs:

1. velocity (4000 of 15000 epochs), f unused:

       L_V = 200 mean_i |x_{i,T} - y_i|^2                                      (match)
           + 20 (1/T) sum_k mean |V(x_k) - a lap V(x_k)|^2, a = 0.01            (Laplacian smoothing)
           + w_div (1/T) sum_k mean (div V(x_k))^2                              (divergence; 0 for FAUST)

   over the corresponded points and surface samples of S0 carried by (Euler); with ReLU, lap V = 0
   almost everywhere, so the smoothing term is mean |V|^2 (the value the authors' Hessians give);
2. implicit (8000 epochs), V frozen: with the same points carried by V,

       L_f = 100/2 [ |f(x, 0)| + |f(x_T, 1)| + |f(y, 1)| ]                       (manifold, means)
           + 100/3 [ 1 - cos terms of grad f(x, 0) against S0's normals and grad f(y, 1) against S1's ]
           + 100 (1/T) sum_{k=0..T} mean r(x_k, t_k)^2                          (LSE)
           + 100 (1/(T-1)) sum_{0<k<T} mean |f(x_k, t_k)|                        (on the surface in between)
           + 10 mean (1 - |grad_x f(z, 0)|)^2                                   (Eikonal near S0)
           + 30 (1/T) sum_k mean exp(-100 |f(u, t_k)|)                           (surface area, u uniform)

   (the normal term is the authors' |n_f - n|^2 of unit vectors, = 2 (1 - cos); z are samples near S0);
3. fine-tuning (3000 epochs), V frozen: at each of the T + 1 times, 3e3 mean |f(x_k, t_k)| (f(y, 1) at
   the last), the normal terms at both ends, the Eikonal term at the points and near S0, the area term.

The field is f (marching cubes of f(., t) give the frames); the paper: "the trajectories of points are
not explicit, even though it is possible to integrate the velocity vector field for a given point, as is
done for the set of landmarks in INSD" (:meth:`INSDField.carry` does that integration).

How correspondences are used (EFIS paper, Table 4: "ADADIV and INSD used correspondences both implicitly
and explicitly"): ``keyframes`` (times t_j (F,) from 0 to 1, tracked points (F, K, d)) or a pair of
``landmarks`` (x (K, d) on S0, y (K, d) on S1; the keyframes at t = 0 and 1). Explicitly: the match term at
every keyframe time after 0, the Euler path read at t_j (linear between steps). Implicitly: f = 0 at the
tracked points at their times (the on-surface term).

Deliberate differences, each an option of :func:`build_insd` / ``fit_peer("insd", ..., options=...)``
------------------------------------------------------------------------------------------------------
* Sizes and length: ``hidden``, ``layers`` (both networks), ``steps`` (T, default the FAUST 10); smaller
  networks at ``ci`` and ``laptop``; ``paper`` has theirs. The package trains one Trainer run of the
  preset's steps, split into the three phases in the authors' proportions 4 : 8 : 3 (``phases``), with
  the learning rate of each phase halved every 2/15 of the steps (their 2000 of 15000 epochs) from the
  preset's rate (``lr_halving``; floor 5e-6, theirs); one Adam (a network without gradients is not moved).
* Keyframes between the ends (a sequence, Table 4): the authors' code matches at t = 1 only; here the match
  is averaged over every keyframe after t = 0 and their points join the on-surface term.
* The normals of the corresponded points are grad g / |grad g| of the shapes' implicits; the surface
  samples have their mesh or curve normals. The authors' normal term divides the target normals by the
  prediction's norm (``normal_loss``, a slip); here both are unit vectors.
* Fine-tuning: one update per step over all T + 1 times (the authors: T + 1 updates per epoch, one per
  time), with the Eikonal and area terms at t_k (theirs at t = 0 at every time).
* The geometric initialisation zeroes the time column of f's first layer in 2D as in 3D (the authors'
  initialiser does so for inputs of more than three coordinates only, i.e. in 3D).
* The level-set term as the authors write it (``consistent_lse=False``, the default) pairs df/dt, t in [0, 1],
  with V, while the points move by V per step of 1/T: the level sets it asks for move T times slower than
  the points (the on-surface terms pull the other way). ``consistent_lse=True`` uses the points' velocity
  T V (and T dV/dx in R), for which a field carried by the Euler path has zero residual; not the default,
  because INSD as compared in the paper is the authors' code.
* Near-surface samples z: Gaussian around S0's samples with a standard deviation of ``near_sigma``
  (default 0.02; the authors: each sample's distance to its 50th neighbour in their point cloud).
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from efis_nb.baselines.lipmlp import _check_points, _time_column
from efis_nb.morphing.fields import SpaceTimeField

__all__ = ["INSD_PRESETS", "INSD_WEIGHTS", "INSDField", "build_insd", "insd_keyframes"]

#: Network settings per preset (``paper``: the FAUST config).
INSD_PRESETS = {
    "paper": {"hidden": 256, "layers": 8, "steps": 10},
    "laptop": {"hidden": 64, "layers": 5, "steps": 10},
    "ci": {"hidden": 32, "layers": 5, "steps": 10},
}

#: The FAUST config's loss weights (``conf/faust.conf``; ``alpha`` of the smoothing, the fine-tuning's 3e3).
INSD_WEIGHTS = {"match": 200.0, "laplacian": 20.0, "divergence": 0.0, "level_set": 100.0, "manifold": 100.0,
                "normal": 100.0, "onsurf": 100.0, "eikonal": 10.0, "nonmanifold": 10.0, "surf_area": 30.0,
                "alpha": 0.01, "fine_tune": 3e3}

#: The three phases in the authors' proportions (4000, 8000 and 3000 of 15000 epochs).
PHASES = (("velocity", 4), ("implicit", 8), ("fine_tune", 3))


class _MLP(nn.Module):
    """The authors' ``MLP``: dense layers, an activation after each hidden one, the input concatenated
    again (scaled by 1/sqrt 2) before hidden layer ``skip`` (1-based; that layer's width shrinks by the
    input's), optional geometric initialisation."""

    def __init__(self, n_in, n_out, hidden, layers, activation, skip=4, geometric=False, radius=1.0,
                 n_space=None, generator=None):
        super().__init__()
        self.activation, self.skip = activation, skip if 1 < skip <= layers else None
        dims = [n_in] + [int(hidden)] * int(layers)
        self.linears = nn.ModuleList()
        width = n_in
        for i in range(int(layers)):
            fan_in = width + (n_in if self.skip == i + 1 else 0)
            out = dims[i + 1] - (n_in if self.skip == i + 1 else 0)      # the authors' narrower skip layer
            self.linears.append(nn.Linear(fan_in, out))
            width = out
        self.linears.append(nn.Linear(width, n_out))
        with torch.no_grad():
            for k, lin in enumerate(self.linears):
                fan_in, fan_out = lin.in_features, lin.out_features
                lin.bias.zero_()
                if not geometric:              # flax's default: lecun normal, truncated at 2 std
                    std = math.sqrt(1.0 / fan_in) / 0.87962566103423978
                    lin.weight.copy_(_trunc_normal(lin.weight.shape, std, generator))
                elif k == len(self.linears) - 1:   # last: mean sqrt(pi)/sqrt(fan_in), bias -radius
                    lin.weight.copy_(math.sqrt(math.pi) / math.sqrt(fan_in)
                                     + 1e-5 * torch.randn(lin.weight.shape, generator=generator))
                    lin.bias.fill_(-float(radius))
                else:                           # N(0, 2 / fan_out); the first layer sees x only
                    lin.weight.copy_(math.sqrt(2.0 / fan_out) * torch.randn(lin.weight.shape, generator=generator))
                    if k == 0 and n_space is not None:
                        lin.weight[:, n_space:] = 0.0

    def forward(self, h):
        h0 = h
        for i, lin in enumerate(self.linears[:-1]):
            if self.skip == i + 1:
                h = torch.cat([h, h0], dim=-1) / math.sqrt(2.0)
            h = self.activation(lin(h))
        return self.linears[-1](h)


def _trunc_normal(shape, std, generator):
    w = torch.randn(shape, generator=generator)
    while True:                                   # redraw outside 2 std
        bad = w.abs() > 2.0
        if not bad.any():
            return w * std
        w[bad] = torch.randn(int(bad.sum()), generator=generator)


def _softplus100(x):
    return F.softplus(x, beta=100.0, threshold=20.0)


class INSDField(SpaceTimeField):
    """INSD's implicit f(x, t) with its velocity V(x) and number of Euler steps T (module docstring).

    ``field(x, t)`` / ``field.at(t)``: f, x (N, d), t scalar or (N,) -> (N,). ``velocity(x)``: V, (N, d).
    ``carry(x, times)``: the Euler path of points x (N, d) of time 0, read at ``times`` -> (len(times), N, d).

    Parameters
    ----------
    dim : d.  hidden, layers : width and depth of both networks (authors: 256, 8).  steps : T (10).
    generator : torch.Generator for both initialisations.
    """

    def __init__(self, dim: int, hidden: int = 256, layers: int = 8, steps: int = 10, radius: float = 1.0,
                 generator: torch.Generator | None = None):
        super().__init__()
        for name, v in (("dim", dim), ("hidden", hidden), ("layers", layers), ("steps", steps)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"INSDField: {name} must be a positive int, got {v!r}")
        if steps < 2:
            raise ValueError(f"INSDField: steps (T, Euler steps from t = 0 to 1) must be >= 2, got {steps}")
        self.dim, self.T = int(dim), int(steps)
        self.implicit = _MLP(dim + 1, 1, hidden, layers, _softplus100, skip=4, geometric=True, radius=radius,
                             n_space=dim, generator=generator)
        self.velocity_net = _MLP(dim, dim, hidden, layers, F.relu, skip=0, generator=generator)

    def forward(self, x: torch.Tensor, t) -> torch.Tensor:
        _check_points(x, self.dim, "INSDField")
        return self.implicit(torch.cat([x, _time_column(t, x)], dim=1))[:, 0]

    def velocity(self, x: torch.Tensor) -> torch.Tensor:
        """V(x): (N, d), a displacement per Euler step (1/T of the time)."""
        _check_points(x, self.dim, "INSDField.velocity")
        return self.velocity_net(x)

    def euler_path(self, x: torch.Tensor) -> list[torch.Tensor]:
        """[x_0, ..., x_T]: x carried by (Euler), differentiable."""
        path = [x]
        for _ in range(self.T):
            path.append(path[-1] + self.velocity_net(path[-1]))
        return path

    def carry(self, points, times) -> np.ndarray:
        """Points (N, d) of time 0 carried by the Euler path to each of ``times`` (linear between steps):
        (len(times), N, d) float64. INSD's integration of landmarks, not a flow (no inverse, no group law)."""
        p = next(self.parameters())
        x = torch.as_tensor(np.asarray(points), dtype=p.dtype, device=p.device)
        with torch.no_grad():
            path = torch.stack(self.euler_path(x))
            return np.stack([_read_path(path, float(t), self.T).cpu().numpy() for t in times]).astype(np.float64)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, T={self.T}"


def _read_path(path: torch.Tensor, t: float, T: int) -> torch.Tensor:
    """The Euler path (T + 1, N, d) at time t in [0, 1], linear between steps."""
    s = min(max(t, 0.0), 1.0) * T
    j = min(int(math.floor(s)), T - 1)
    return path[j] + (s - j) * (path[j + 1] - path[j])


def insd_keyframes(landmarks=None, keyframes=None, dim: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """INSD's correspondences as keyframes: times (F,) from 0 to 1 and points (F, K, d), from a pair of
    ``landmarks`` (x on S0, y on S1, each (K, d)) or from ``keyframes`` (times, points) as given."""
    if (landmarks is None) == (keyframes is None):
        raise ValueError("INSD needs correspondences: give landmarks=(x (K, d) on S0, y (K, d) on S1) or "
                         "keyframes=(times (F,), points (F, K, d)), one of the two (the method matches "
                         "points carried by its velocity against their partners)")
    if landmarks is not None:
        a, b = (np.asarray(v, dtype=np.float64) for v in landmarks)
        if a.ndim != 2 or a.shape != b.shape:
            raise ValueError(f"landmarks must be two (K, d) arrays of the same shape, got {a.shape} and {b.shape}")
        times, points = np.array([0.0, 1.0]), np.stack([a, b])
    else:
        times, points = (np.asarray(v, dtype=np.float64) for v in keyframes)
        if times.ndim != 1 or points.ndim != 3 or len(times) != len(points):
            raise ValueError(f"keyframes must be times (F,) and points (F, K, d), got {times.shape} and {points.shape}")
    if len(times) < 2 or times[0] != 0.0 or times[-1] != 1.0 or np.any(np.diff(times) <= 0):
        raise ValueError(f"the keyframe times must increase from 0 to 1, got {times.tolist()}")
    if dim is not None and points.shape[-1] != dim:
        raise ValueError(f"the correspondences must have {dim} coordinates, got {points.shape[-1]}")
    if not np.all(np.isfinite(points)) or points.shape[1] < 1:
        raise ValueError("the correspondences must be finite, with at least one point")
    return times, points


def build_insd(shape0, shape1, g0, g1, cfg, *, preset: str = "laptop", landmarks=None, keyframes=None,
               hidden: int | None = None, layers: int | None = None, steps: int | None = None,
               phases=(4, 8, 3), lr_halving: bool = True, near_sigma: float = 0.02, box: float = 1.0,
               consistent_lse: bool = False):
    """The INSD field (both networks initialised from ``cfg.seed``) and its loss closure for the Trainer.

    Returns (field, loss_fn, options); ``loss_fn.bind(trainer)`` must be called once the Trainer exists
    (it switches the phases: :meth:`efis_nb.training.trainer.Trainer.begin_phase`). Arguments as the module
    docstring; ``landmarks`` / ``keyframes`` the correspondences (:func:`insd_keyframes`), ``box`` the
    half-width of the uniform points of the area term.
    """
    from efis_nb.surfaces import sampling
    from efis_nb.training.settings import _DTYPES

    base = INSD_PRESETS[preset]
    opts = {"hidden": base["hidden"] if hidden is None else hidden,
            "layers": base["layers"] if layers is None else layers,
            "steps": base["steps"] if steps is None else steps, "phases": tuple(phases), "lr_halving": bool(lr_halving),
            "near_sigma": near_sigma, "box": box, "consistent_lse": bool(consistent_lse)}
    if len(opts["phases"]) != 3 or any(isinstance(p, bool) or not isinstance(p, (int, float)) or p < 0
                                       for p in opts["phases"]) or sum(opts["phases"]) <= 0:
        raise ValueError(f"INSD: phases must be three shares >= 0 (velocity, implicit, fine-tuning), got {phases!r}")
    if opts["phases"][1] + opts["phases"][2] <= 0:
        raise ValueError(f"INSD: phases {phases!r} never train the implicit f (its share and the fine-tuning's are 0)")
    if not (isinstance(near_sigma, (int, float)) and near_sigma > 0):
        raise ValueError(f"INSD: near_sigma must be a positive number, got {near_sigma!r}")
    if cfg.batch_size < 16:
        raise ValueError(f"INSD needs batch_size >= 16 (four kinds of points), got {cfg.batch_size}")
    kt_np, kp_np = insd_keyframes(landmarks, keyframes, dim=shape0.dim)
    dtype = _DTYPES[cfg.dtype]
    gen = torch.Generator().manual_seed(cfg.seed)
    field = INSDField(shape0.dim, opts["hidden"], opts["layers"], opts["steps"], generator=gen)
    W, d = INSD_WEIGHTS, shape0.dim
    kt, kp = torch.as_tensor(kt_np, dtype=dtype), torch.as_tensor(kp_np, dtype=dtype)
    n = int(cfg.batch_size)
    n_c = min(kp.shape[1], n // 4)                   # corresponded points per step
    n_s = (n - n_c) // 3                             # samples of S0, of S1 and near S0
    n_u = max(4, n // 8)                             # uniform points of the area term
    # the phases' first steps and their learning-rate halving interval (2000 of 15000 epochs)
    share = np.asarray(opts["phases"], dtype=float) / sum(opts["phases"])
    starts = np.concatenate([[0], np.cumsum(share)[:-1]]) * cfg.steps
    starts = [int(round(s)) for s in starts]
    interval = max(1, int(round(cfg.steps * 2.0 / 15.0)))
    state = {"trainer": None, "phase": None}

    def phase_of(step):
        k = 0
        for j, s in enumerate(starts):
            if step >= s and share[j] > 0:
                k = j
        return k

    def schedule(step):
        """Begin a phase or halve its learning rate, as the authors' per-network Adam does."""
        trainer, k = state["trainer"], phase_of(step)
        if trainer is None:
            return k
        name = PHASES[k][0]
        local = step - starts[k]
        if state["phase"] != k:
            state["phase"] = k
            trainer.begin_phase(name, lr=cfg.lr * 0.5 ** (local // interval) if opts["lr_halving"] else None)
        elif opts["lr_halving"] and local > 0 and local % interval == 0:
            trainer._set_lr(max(5e-6, cfg.lr * 0.5 ** (local // interval)))
        return k

    def batch(generator):
        idx = torch.randperm(kp.shape[1], generator=generator)[:n_c]
        x0, n0 = sampling.sample_surface(shape0, n_s, generator, dtype=dtype)[:2]
        y1, n1 = sampling.sample_surface(shape1, n_s, generator, dtype=dtype)[:2]
        near = x0 + near_sigma * torch.randn(x0.shape, generator=generator, dtype=dtype)
        uni = sampling.sample_volume(n_u, d, box, generator, dtype=dtype)
        return kp[:, idx], x0, n0, y1, n1, near, uni

    def loss_fn(model, step, generator):
        k = schedule(step)
        dev = next(model.parameters()).device
        track, x0, n0, y1, n1, near, uni = (v.to(dev) for v in batch(generator))
        kt_d = kt.to(dev)
        if k == 0:
            return _velocity_loss(model, track, kt_d, x0, W)
        if k == 1:
            return _implicit_loss(model, g0, g1, track, kt_d, x0, n0, y1, n1, near, uni, W,
                                  lse_scale=float(model.T) if opts["consistent_lse"] else 1.0)
        return _fine_tune_loss(model, g0, g1, track, x0, n0, y1, n1, near, uni, W)

    def bind(trainer):
        state["trainer"], state["phase"] = trainer, None

    loss_fn.bind = bind
    opts.update(n_correspondences=int(kp.shape[1]), keyframe_times=[float(t) for t in kt_np],
                phase_starts=starts)
    return field, loss_fn, opts


def _soft_sq(v):
    return v.pow(2).sum(-1)


def _velocity_loss(model: INSDField, track, kt, x0, W):
    """Phase 1: match, smoothing (|V|^2: lap V = 0 for ReLU) and divergence, f unused."""
    T = model.T
    n_c = track.shape[1]
    pts = torch.cat([track[0], x0])
    lap = pts.new_zeros(())
    div = pts.new_zeros(())
    path = [pts[:n_c]]
    for _ in range(T):
        if W["divergence"] > 0:
            with torch.enable_grad():
                xg = pts if pts.requires_grad else pts.detach().requires_grad_(True)
                v = model.velocity_net(xg)
                dv = sum(torch.autograd.grad(v[:, j].sum(), xg, create_graph=True)[0][:, j] for j in range(v.shape[1]))
            div = div + dv.pow(2).mean()
        else:
            v = model.velocity_net(pts)
        lap = lap + _soft_sq(v).mean()
        pts = pts + v
        path.append(pts[:n_c])
    path = torch.stack(path)
    match = torch.stack([_soft_sq(_read_path(path, float(t), T) - track[j]).mean()
                         for j, t in enumerate(kt.tolist()) if j > 0]).mean()
    total = W["match"] * match + W["laplacian"] * lap / T + W["divergence"] * div / T
    return total, {"match": match, "laplacian": lap / T, "divergence": div / T}


def _carried(model: INSDField, pts):
    """The frozen velocity's Euler path of pts and V, dV/dx along it (no graph): lists of T + 1."""
    xs, vs, Js = [], [], []
    x = pts.detach()
    for _ in range(model.T + 1):
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = model.velocity_net(xg)
            J = torch.stack([torch.autograd.grad(v[:, j].sum(), xg, retain_graph=j < v.shape[1] - 1)[0]
                             for j in range(v.shape[1])], dim=1)          # J[:, j, :] = d V_j / dx
        xs.append(x)
        vs.append(v.detach())
        Js.append(J.detach())
        x = x + v.detach()
    return xs, vs, Js


def _f_and_grads(model: INSDField, x, t):
    """f(x, t) (N,), grad_x f (N, d) and df/dt (N,), with graphs (for the loss)."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        tg = torch.full((x.shape[0],), float(t), dtype=x.dtype, device=x.device, requires_grad=True)
        f = model(xg, tg)
        gx, gt = torch.autograd.grad(f.sum(), (xg, tg), create_graph=True)
    return f, gx, gt


def _normal_term(grad, normal):
    """The authors' |n_f - n|^2 of unit vectors (= 2 (1 - cos))."""
    return (F.normalize(grad, dim=-1, eps=1e-12) - F.normalize(normal, dim=-1, eps=1e-12)).pow(2).sum(-1).mean()


def _unit_grad(g, x):
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        (gr,) = torch.autograd.grad(g(xg).sum(), xg)
    return gr.detach()


def _eikonal(model, x, t):
    _, gx, _ = _f_and_grads(model, x, t)
    return (1.0 - gx.norm(dim=-1)).pow(2).mean()


def _area(model, u, t):
    return torch.exp(-100.0 * model(u, t).abs()).mean()


def _implicit_loss(model: INSDField, g0, g1, track, kt, x0, n0, y1, n1, near, uni, W, lse_scale: float = 1.0):
    """Phase 2: f along the frozen velocity's paths (module docstring); ``lse_scale``: the velocity of the
    level-set term is lse_scale V (1: the authors', T: the points' own, ``consistent_lse``)."""
    T = model.T
    n_c = track.shape[1]
    pts = torch.cat([track[0], x0])
    nx = torch.cat([_unit_grad(g0, track[0]), n0])
    ys = torch.cat([track[-1], y1])
    ny = torch.cat([_unit_grad(g1, track[-1]), n1])
    xs, vs, Js = _carried(model, pts)
    manifold = normal = lse = onsurf = area = pts.new_zeros(())
    for k in range(T + 1):
        t = k / T
        f, gx, gt = _f_and_grads(model, xs[k], t)
        nrm = F.normalize(gx, dim=-1, eps=1e-12)
        R = lse_scale * (W["eikonal"] / W["level_set"]) * torch.einsum("ni,nij,nj->n", nrm, Js[k], nrm)
        lse = lse + (gt + lse_scale * (gx * vs[k]).sum(-1) + f * R).pow(2).mean()
        area = area + _area(model, uni, t)
        if k == 0:
            manifold = manifold + f.abs().mean()
            normal = normal + _normal_term(gx, nx)
        elif k < T:
            onsurf = onsurf + f.abs().mean()
        else:
            manifold = manifold + f.abs().mean()
    inner = [j for j, t in enumerate(kt.tolist()) if 0.0 < t < 1.0]     # tracked points between the ends
    if inner:
        pk = torch.cat([track[j] for j in inner])
        tk = torch.cat([torch.full((n_c,), float(kt[j]), dtype=pk.dtype, device=pk.device) for j in inner])
        onsurf = onsurf + (T - 1) * model(pk, tk).abs().mean()
    f1, g1x, _ = _f_and_grads(model, ys, 1.0)
    manifold = manifold + f1.abs().mean()
    normal = normal + _normal_term(g1x, ny)
    nonmanifold = _eikonal(model, near, 0.0)
    total = (W["manifold"] * manifold / 2 + W["normal"] * normal / 3 + W["level_set"] * lse / T
             + W["onsurf"] * onsurf / (T - 1) + W["nonmanifold"] * nonmanifold + W["surf_area"] * area / T)
    return total, {"manifold": manifold, "normal": normal / 3, "level_set": lse / T, "onsurf": onsurf / (T - 1),
                   "nonmanifold": nonmanifold, "surf_area": area / T}


def _fine_tune_loss(model: INSDField, g0, g1, track, x0, n0, y1, n1, near, uni, W):
    """Phase 3: every time's points on the zero set (3e3), normals at the ends, Eikonal, area; one update."""
    T = model.T
    pts = torch.cat([track[0], x0])
    nx = torch.cat([_unit_grad(g0, track[0]), n0])
    ys = torch.cat([track[-1], y1])
    ny = torch.cat([_unit_grad(g1, track[-1]), n1])
    with torch.no_grad():                   # the frozen velocity's paths; no Jacobians needed here
        xs, zs = model.euler_path(pts.detach()), model.euler_path(near.detach())
    surf = normal = eik = area = pts.new_zeros(())
    for k in range(T + 1):
        t = k / T
        f, gx, _ = _f_and_grads(model, ys if k == T else xs[k], t)
        surf = surf + f.abs().mean()
        if k in (0, T):
            normal = normal + _normal_term(gx, nx if k == 0 else ny)
        eik = eik + (1.0 - gx.norm(dim=-1)).pow(2).mean() + _eikonal(model, zs[k], t)
        area = area + _area(model, uni, t)
    m = T + 1
    total = (W["fine_tune"] * surf / m + W["normal"] * normal / m + W["eikonal"] * eik / m
             + W["surf_area"] * area / m)
    return total, {"onsurf": surf / m, "normal": normal / m, "eikonal": eik / m, "surf_area": area / m}

