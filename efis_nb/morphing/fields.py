"""Space-time implicit fields of a morph, advection of points and meshes, pairwise-to-any composition.

Notation (Def. 2, Sec. 5.2, 6.2, 7)
-----------------------------------
phi((x, t0), t) = psi_{t0+t}(psi_{t0}^{-1}(x))        the flow, ``flow(x, t0, t)`` (Eq. 4)
f0(x, t) = g0(phi((x, t), -t))                        S0 carried forward to time t       (Eq. 18)
f1(x, t) = g1(phi((x, t), 1 - t))                     S1 carried backward to time t      (Eq. 19)
f(x, t)  = (1 - t) f0(x, t) + t f1(x, t)              the blend used for rendering (Sec. 5.2)
chi_{1->2}(x, t) = phi_1(phi_2((x, 1), -t), t)         pairwise-to-any through a canonical S0 (Sec. 7),
                                                      fields g1 o chi (forw), backw, meanw: PairwiseField

The intermediate shape at time t is the zero level set of f(., t). f0 and f1 agree when the Dirichlet
constraints hold exactly (App. B); the blend hides the training error at t = 0 and t = 1, but no flow
produces it, so advect points with :func:`advect`, not through the blend.

Exactness. phi(., 0) = id holds exactly by Def. 1, whereas the network composition
psi_t(psi_t^{-1}(x)) only returns x to round-off. Wherever a time step is zero (f0 at t = 0, f1 at
t = 1, :func:`advect` with t = t0, ...) the points are returned unchanged, so that f0(., 0) = g0 and
f1(., 1) = g1 bit for bit.

All fields here are ``torch.nn.Module`` s holding the flow(s) and implicits, so
:mod:`efis_nb.surfaces.meshing` evaluates ``field.at(t)`` in the flow's dtype and on its device.
"""
from __future__ import annotations

import contextlib
import math
import numbers
import warnings
from collections.abc import Callable, Sequence

import numpy as np
import torch
import trimesh
from torch import nn
from tqdm.auto import tqdm

from efis_nb.flow.efis_flow import EFISFlow
from efis_nb.util.device import progress_disabled

__all__ = [
    "FieldAtTime",
    "MorphField",
    "PairwiseField",
    "PairwiseMorph",
    "ReversedFlow",
    "SpaceTimeField",
    "advect",
    "blend",
    "canonical_alpha",
    "canonical_correspondences",
    "compose_pairwise",
    "f0",
    "f1",
    "frame_seeds",
    "isometry_energy",
    "mesh_sequence",
    "trajectories",
    "transitivity_error",
]

MODES = ("forw", "backw", "meanw")


# ---------------------------------------------------------------------------------------- the fields
def f0(flow, g0, x: torch.Tensor, t) -> torch.Tensor:
    """f0(x, t) = g0(phi((x, t), -t)), Eq. (18): S0 deformed forward to time t.

    Parameters
    ----------
    flow : EFISFlow
    g0 : implicit of S0
    x : (N, d)
    t : float, 0-d tensor, or (N,) / (N, 1) per-point times

    Returns
    -------
    (N,) values, exactly g0(x) where t = 0.
    """
    t = _times(t, x)
    return g0(_phi(flow, x, t, -t))


def f1(flow, g1, x: torch.Tensor, t) -> torch.Tensor:
    """f1(x, t) = g1(phi((x, t), 1 - t)), Eq. (19): S1 deformed backward to time t.

    Parameters and returns as :func:`f0`; exactly g1(x) where t = 1.
    """
    t = _times(t, x)
    return g1(_phi(flow, x, t, 1.0 - t))


def blend(v0: torch.Tensor, v1: torch.Tensor, t) -> torch.Tensor:
    """(1 - t) v0 + t v1 (Sec. 5.2), for v0 = f0(x, t), v1 = f1(x, t) of shape (N,), t scalar or (N,)."""
    if isinstance(t, torch.Tensor) and t.dim() == 2:
        t = t[:, 0]
    return (1.0 - t) * v0 + t * v1


class SpaceTimeField(nn.Module):
    """A spatio-temporal implicit function f(x, t), x (N, d), t scalar or (N,) -> (N,) (Eq. 3).

    Subclasses implement ``forward(x, t)`` and set ``dim``. ``field.at(t)`` is the spatial slice
    x -> f(x, t), an implicit (``x (N, d) -> (N,)``) for :func:`efis_nb.surfaces.meshing.extract_mesh`.
    """

    dim: int

    def at(self, t: float) -> FieldAtTime:
        """The slice x -> f(x, t) at a fixed time ``t`` (a float)."""
        return FieldAtTime(self, t)


class FieldAtTime(nn.Module):
    """x -> field(x, t) for a fixed t: an implicit with ``dim`` (see :meth:`SpaceTimeField.at`)."""

    def __init__(self, field: SpaceTimeField, t: float):
        super().__init__()
        if not isinstance(t, numbers.Real) and not (isinstance(t, torch.Tensor) and t.dim() == 0):
            raise TypeError(f"t must be a real number, got {type(t).__name__}")
        self.field, self.t, self.dim = field, float(t), field.dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.field(x, self.t)

    def extra_repr(self) -> str:
        return f"t={self.t}"


class MorphField(SpaceTimeField):
    """The space-time field of a trained morph S0 -> S1 (Def. 2, Sec. 5.2).

    Parameters
    ----------
    flow : EFISFlow
    g0, g1 : implicits of S0 and S1 (same ``dim`` as the flow)
    mode : ``"forw"``, ``"backw"`` or ``"meanw"``
        ``forw``: f0 (Eq. 18), the flow's direct output; ``backw``: f1 (Eq. 19);
        ``meanw`` (default): the blend (1 - t) f0 + t f1, which equals g0 at t = 0 and g1 at t = 1
        (mode names of the authors' code).

    Examples
    --------
    >>> field = MorphField(flow, g0, g1)            # field(x, t): (N, d), t -> (N,)
    >>> mesh = extract_mesh(field.at(0.5), res=64)  # the shape half-way
    """

    def __init__(self, flow, g0, g1, mode: str = "meanw"):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        for name, g in (("g0", g0), ("g1", g1)):
            if not callable(g):
                raise TypeError(f"{name} must be a callable implicit x (N, d) -> (N,), got {type(g).__name__}")
            if getattr(g, "dim", flow.dim) != flow.dim:
                raise ValueError(f"{name} is {g.dim}D but the flow is {flow.dim}D")
        # a plain function is wrapped so that its values' shape is checked (the Implicit classes check theirs)
        g0, g1 = (g if isinstance(g, nn.Module) else _CheckedImplicit(g, name, flow.dim)
                  for name, g in (("g0", g0), ("g1", g1)))
        self.flow, self.g0, self.g1, self.mode, self.dim = flow, g0, g1, mode, flow.dim

    def f0(self, x: torch.Tensor, t) -> torch.Tensor:
        """f0(x, t) = g0(phi((x, t), -t)), Eq. (18)."""
        return f0(self.flow, self.g0, x, t)

    def f1(self, x: torch.Tensor, t) -> torch.Tensor:
        """f1(x, t) = g1(phi((x, t), 1 - t)), Eq. (19)."""
        return f1(self.flow, self.g1, x, t)

    def forward(self, x: torch.Tensor, t) -> torch.Tensor:
        """f(x, t) of the chosen mode: x (N, d), t scalar or (N,) -> (N,).

        The morph is defined for t in [0, 1]; other times extrapolate the flow (a warning says so)."""
        _warn_outside(t)
        if self.mode == "forw":
            return self.f0(x, t)
        if self.mode == "backw":
            return self.f1(x, t)
        t = _times(t, x)
        if isinstance(t, float) and t in (0.0, 1.0):        # one side only: exactly g0 / g1
            return self.f0(x, t) if t == 0.0 else self.f1(x, t)
        if isinstance(self.flow, EFISFlow):
            # f0 and f1 share z = psi_t^{-1}(x): phi((x, t), -t) = psi_0(z), phi((x, t), 1 - t) = psi_1(z),
            # so the blend costs three psi passes instead of four (meshing and scrubbing use this mode)
            z = self.flow.psi_inv(x, t)[0]
            y0, y1 = self.flow.psi(z, 0.0)[0], self.flow.psi(z, 1.0)[0]
            if isinstance(t, torch.Tensor):                  # exact ends per point, as _phi does
                y0 = torch.where((t == 0).unsqueeze(-1), x, y0)
                y1 = torch.where((t == 1).unsqueeze(-1), x, y1)
            return blend(self.g0(y0), self.g1(y1), t)
        return blend(self.f0(x, t), self.f1(x, t), t)

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}"


class _CheckedImplicit(nn.Module):
    """A plain function g: (N, d) -> (N,) whose output shape is checked at every call."""

    def __init__(self, fn, name: str, dim: int):
        super().__init__()
        self.fn, self.name, self.dim = fn, name, dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        v = self.fn(x)
        if not isinstance(v, torch.Tensor) or tuple(v.shape) != (x.shape[0],):
            got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise ValueError(f"{self.name} must map points (N, {self.dim}) to values (N,), but for "
                             f"{tuple(x.shape)} points it returned {got}")
        return v


def _warn_outside(t) -> None:
    if isinstance(t, torch.Tensor):
        if t.numel() == 0:
            return
        lo, hi = float(t.min()), float(t.max())
    else:
        lo = hi = float(t)
    if lo < 0.0 or hi > 1.0:
        warnings.warn(f"MorphField evaluated at t in [{lo:g}, {hi:g}], outside [0, 1] where the morph is "
                      "trained: the flow is extrapolated", stacklevel=3)


# ---------------------------------------------------------------------------------------- advection
def advect(points_or_mesh, flow, t, t0: float = 0.0, *, chunk: int = 65536):
    """Carry points (or a mesh's vertices) from time t0 to time t: x -> phi((x, t0), t - t0) (Sec. 6.2).

    ``t`` and ``t0`` are absolute times (the morph runs from t = 0 to t = 1).

    Parameters
    ----------
    points_or_mesh : (N, d) tensor, (N, d) ndarray or trimesh.Trimesh
    flow : EFISFlow
    t : float (or, for tensor points, a (N,) tensor of per-point times)
    t0 : float, time at which the points are given
    chunk : int, points per flow call for arrays and meshes (evaluated without autograd)

    Returns
    -------
    Same kind as the input: a tensor (differentiable, in the graph), an ndarray of the input's float
    dtype, or a new Trimesh with the same faces (and visuals) and moved vertices. Points are returned
    unchanged where t == t0.
    """
    if isinstance(chunk, bool) or not isinstance(chunk, numbers.Integral) or chunk < 1:
        raise ValueError(f"advect: chunk must be a positive int (points per flow call), got {chunk!r}")
    if isinstance(points_or_mesh, trimesh.Trimesh):
        out = points_or_mesh.copy()
        out.vertices = advect(np.asarray(points_or_mesh.vertices), flow, t, t0, chunk=chunk)
        return out
    if isinstance(points_or_mesh, torch.Tensor):
        x = points_or_mesh
        return _phi(flow, x, float(t0), _times(t, x) - float(t0))
    x = np.asarray(points_or_mesh)
    _check_array(x, flow.dim, "points")
    dtype, device = _flow_dtype_device(flow)
    out = np.empty(x.shape, dtype=x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64)
    with torch.no_grad():
        for s in range(0, len(x), chunk):
            xt = torch.as_tensor(x[s:s + chunk], dtype=dtype, device=device)
            out[s:s + chunk] = _phi(flow, xt, float(t0), float(t) - float(t0)).cpu().numpy()
    return out


def frame_seeds(field: MorphField, t: float, source_points, target_points) -> np.ndarray:
    """Points on the zero set of a morph's field at time t, from points on the two surfaces, by the flow.

    The frame of the forward field is the source carried by the flow: {f0(., t) = 0} = phi((S0, 0), t),
    since f0(x, t) = g0(phi((x, t), -t)) (Eq. 18) vanishes exactly where phi((x, t), -t) lies on S0; and
    {f1(., t) = 0} = phi((S1, 1), t - 1) (Eq. 19). So samples of S0 (or S1) advected to t lie on the frame,
    however thin the flow has squeezed it, which a grid alone cannot promise. The blend (meanw) has no such
    image: its zero set lies between the two frames, and both sets of points are returned (the grid
    evaluator widens its band from them, :func:`efis_nb.surfaces.meshing.seeded_grid`).

    Parameters
    ----------
    field : MorphField
    t : float
    source_points, target_points : (N, 3) and (M, 3) points on S0 and S1 (e.g. samples of their meshes)

    Returns
    -------
    (K, 3) ndarray
    """
    t = float(t)
    out = []
    if field.mode in ("forw", "meanw"):
        out.append(advect(np.asarray(source_points, dtype=np.float64), field.flow, t, 0.0))
    if field.mode in ("backw", "meanw"):
        out.append(advect(np.asarray(target_points, dtype=np.float64), field.flow, t, 1.0))
    return np.concatenate(out)


def trajectories(points, flow, times: Sequence[float], t0: float = 0.0):
    """Positions of points given at time t0 at each of ``times``: (T, N, d), [k] = phi((x, t0), t_k - t0).

    psi_{t0}^{-1}(x) is computed once and reused for every time (the explicit flow needs no
    integration: each frame costs one pass of psi_t).

    Parameters
    ----------
    points : (N, d) tensor or ndarray
    flow : EFISFlow
    times : sequence of T floats (absolute times)
    t0 : float

    Returns
    -------
    (T, N, d) tensor (for tensor input, differentiable) or ndarray; frames with t_k == t0 are the
    input points exactly.
    """
    times = [float(t) for t in np.asarray(times, dtype=np.float64).reshape(-1)]
    if not times:
        raise ValueError("times must contain at least one time")
    as_numpy = not isinstance(points, torch.Tensor)
    if as_numpy:
        arr = np.asarray(points)
        _check_array(arr, flow.dim, "points")
        dtype, device = _flow_dtype_device(flow)
        x = torch.as_tensor(arr, dtype=dtype, device=device)
    else:
        x = points
    with torch.no_grad() if as_numpy else contextlib.nullcontext():
        z = flow.psi_inv(x, float(t0))[0] if any(t != float(t0) for t in times) else None
        frames = [x if t == float(t0) else flow.psi(z, t)[0] for t in times]
        out = torch.stack(frames)
    if as_numpy:
        return out.cpu().numpy().astype(arr.dtype if np.issubdtype(arr.dtype, np.floating) else np.float64)
    return out


# ---------------------------------------------------------------------------------------- pairwise-to-any
class PairwiseMorph(nn.Module):
    """Pairwise-to-any composition (Sec. 7): chi_{1->2}(x, t) = phi_1(alpha phi_2((x, 1), -t), t).

    ``flow_1`` maps a canonical shape S0 (t = 0) onto S1 (t = 1), ``flow_2`` maps S0 onto S2. In
    space-time, phi_2((x, 1), -t) is a point at time 1 - t, and phi_1 carries it on by t, to time 1:

        chi(x, t) = psi1_1(psi1_{1-t}^{-1}(alpha psi2_{1-t}(psi2_1^{-1}(x))))

    chi(., 0) = id, chi(., 1) = phi_1((., 0), 1) o alpha o phi_2((., 1), -1) maps S2 onto S1 (it *pulls
    back*: the morph field is g1 o chi, :meth:`field`). The point-carrying map is its inverse,
    :meth:`inverse` / :meth:`carry`: ``chi.carry(y, 1)`` takes points y of S1 to their correspondents
    on S2, and composing through one canonical shape makes these maps transitive,
    carry_{B->C}(carry_{A->B}(x, 1), 1) = carry_{A->C}(x, 1) up to round-off (phi_B and its inverse
    cancel), a property no set of directly trained pairwise morphs has (:func:`transitivity_error`). In
    the space-time reading it holds at every t, not only at t = 1; with ``restart=True`` only at t = 1.

    chi is not a flow (the group law fails: the two flows do not commute) but chi(., t) is invertible
    for every t, so the intermediate shapes are well defined and trajectories chi^{-1}(x1, t) of points
    x1 of S1 never cross.

    Time bookkeeping. Read in space-time as above, the inverse of chi_{1->2}(., t) is chi_{2->1}(., t).
    The paper remarks that they differ; that holds for ``restart=True``, where phi_1 restarts at time 0:
    chi(x, t) = phi_1((alpha phi_2((x, 1), -t), 0), t). Both variants agree at t = 0 and t = 1 and, for
    time-independent psi, everywhere. The authors' ``reconstruct.py`` feeds phi_2's space-time output
    (x', 1 - t) to phi_1, i.e. the default ``restart=False``.

    Volume scale alpha. The authors' training rescales the larger of S0 and S_i to equal volume
    (:func:`efis_nb.morphing.task.equalise_volumes`, their ``util.scale_volume``), so the canonical shape of
    flow_1 may be a scaled copy of flow_2's. ``alpha`` maps flow_2's canonical frame into flow_1's
    (:func:`canonical_alpha` computes it from the two runs' recorded scales): their ``reconstruct.py``
    multiplies phi_2's output by alpha before phi_1 (forw) and divides by alpha before phi_2 again
    (backw), exactly as here. Two deliberate differences, both named: (i) there alpha multiplies the
    whole space-time output of phi_2, time included (harmless only at alpha = 1); here alpha scales
    space only; (ii) for a pair of runs their script evaluates alpha as ``scale_volume`` of the
    canonical with itself, which is always 1, and rescales one SDF *in place* as a side effect; here
    alpha is an explicit argument (default 1.0, their effective value) and nothing is modified.

    Parameters
    ----------
    flow_1, flow_2 : EFISFlow (same dim)
    restart : bool, see above (default False: the space-time reading, the authors').
    alpha : float > 0, the scale from flow_2's canonical frame to flow_1's (default 1.0).
    """

    def __init__(self, flow_1, flow_2, restart: bool = False, alpha: float = 1.0):
        super().__init__()
        if flow_1.dim != flow_2.dim:
            raise ValueError(f"flow_1 is {flow_1.dim}D but flow_2 is {flow_2.dim}D")
        if isinstance(alpha, bool) or not isinstance(alpha, numbers.Real) or not (math.isfinite(alpha) and alpha > 0):
            raise ValueError(f"alpha must be a positive finite number (a volume scale), got {alpha!r}")
        self.flow_1, self.flow_2, self.restart, self.dim = flow_1, flow_2, bool(restart), flow_1.dim
        self.alpha = float(alpha)

    def _scale(self, x, a):
        return x if a == 1.0 else x * a

    def forward(self, x: torch.Tensor, t) -> torch.Tensor:
        """chi_{1->2}(x, t): x (N, d), t scalar or (N,) -> (N, d) (pulls x at time t back onto S1's frame)."""
        t = _times(t, x)
        y = self._scale(_phi(self.flow_2, x, 1.0, -t), self.alpha)   # alpha phi_2((x, 1), -t): time 1 - t
        return _phi(self.flow_1, y, 0.0 if self.restart else 1.0 - t, t)

    def inverse(self, y: torch.Tensor, t) -> torch.Tensor:
        """chi_{1->2}(., t)^{-1}(y): carries points y of S1 to the shape at time t; (N, d) -> (N, d)."""
        t = _times(t, y)
        w = self._scale(_phi(self.flow_1, y, t if self.restart else 1.0, -t), 1.0 / self.alpha)  # undo phi_1
        return _phi(self.flow_2, w, 1.0 - t, t)                                                  # undo phi_2

    def carry(self, y: torch.Tensor, t) -> torch.Tensor:
        """Points y of S1 carried to time t of the morph (S2 at t = 1): the same as :meth:`inverse`."""
        return self.inverse(y, t)

    def backward_map(self, x: torch.Tensor, t) -> torch.Tensor:
        """B(x, t) with backw = g2 o B: x at time t pulled onto S2's frame; (N, d) -> (N, d).

        B(x, t) = chi^{-1}(chi(x, t), 1), exactly B(., 1) = id up to round-off. In the space-time reading
        the group law of phi_1 shortens it to the authors' formula (one phi_1 pass)
        B(x, t) = phi_2((phi_1((alpha y, 1 - t), t - 1) / alpha, 0), 1), y = phi_2((x, 1), -t).
        """
        t = _times(t, x)
        if self.restart:
            return self.inverse(self(x, t), 1.0)
        y = self._scale(_phi(self.flow_2, x, 1.0, -t), self.alpha)
        w = self._scale(_phi(self.flow_1, y, 1.0 - t, t - 1.0), 1.0 / self.alpha)   # canonical, time 0
        return _phi(self.flow_2, w, 0.0, 1.0)

    def field(self, g1, g2=None, mode: str = "forw") -> PairwiseField:
        """The morph S1 (t = 0) -> S2 (t = 1) as a :class:`SpaceTimeField` (see :class:`PairwiseField`)."""
        return PairwiseField(self, g1, g2, mode=mode)

    def extra_repr(self) -> str:
        return f"restart={self.restart}, alpha={self.alpha:g}"


class PairwiseField(SpaceTimeField):
    """The space-time field of a composed morph S1 -> S2 (Sec. 7), modes as :class:`MorphField`'s.

    ``forw``:  F(x, t) = g1(chi(x, t)), exactly g1 at t = 0 (the authors' ``forw`` of a pairwise pair);
    ``backw``: B(x, t) = g2(phi_2(phi_1(phi_2((x, 1), -t), t - 1), 1)) (:meth:`PairwiseMorph.backward_map`),
    g2 at t = 1 up to round-off;
    ``meanw``: (1 - t) F + t B, g1 at t = 0 and g2 at t = 1.

    ``forw`` needs only g1; ``backw`` and ``meanw`` need g2. Default mode ``forw`` (the field
    ``compose_pairwise(...).field(g1)`` always gave); the collection notebook uses ``meanw`` for rendering.
    """

    def __init__(self, chi: PairwiseMorph, g1, g2=None, mode: str = "forw"):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if mode != "forw" and g2 is None:
            raise ValueError(f"mode {mode!r} needs g2, the implicit of S2 (the end of the morph)")
        gs = []
        for name, g in (("g1", g1), ("g2", g2)):
            if g is None:
                gs.append(None)
                continue
            if not callable(g):
                raise TypeError(f"{name} must be a callable implicit x (N, d) -> (N,), got {type(g).__name__}")
            if getattr(g, "dim", chi.dim) != chi.dim:
                raise ValueError(f"{name} is {g.dim}D but the flows are {chi.dim}D")
            gs.append(g if isinstance(g, nn.Module) else _CheckedImplicit(g, name, chi.dim))
        self.chi, self.g1, self.g2, self.mode, self.dim = chi, gs[0], gs[1], mode, chi.dim

    def forward(self, x: torch.Tensor, t) -> torch.Tensor:
        """F(x, t) of the chosen mode: x (N, d), t scalar or (N,) -> (N,)."""
        _warn_outside(t)
        if self.mode == "forw":
            return self.g1(self.chi(x, t))
        if self.mode == "backw":
            return self.g2(self.chi.backward_map(x, t))
        t = _times(t, x)
        if isinstance(t, float) and t in (0.0, 1.0):
            return self.g1(self.chi(x, t)) if t == 0.0 else self.g2(self.chi.backward_map(x, t))
        return blend(self.g1(self.chi(x, t)), self.g2(self.chi.backward_map(x, t)), t)

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}"


def compose_pairwise(flow_1, flow_2, *, restart: bool = False, alpha: float = 1.0) -> PairwiseMorph:
    """chi_{1->2}(x, t) = phi_1(alpha phi_2((x, 1), -t), t) (Sec. 7) from flows S0 -> S1 and S0 -> S2.

    N flows from one canonical shape give the morphs of all N (N - 1) / 2 pairs (the paper counts
    N (N + 1) / 2 with the N flows to the canonical). See :class:`PairwiseMorph` (``chi(x, t)``,
    ``chi.carry(y, t)``, ``chi.field(g1, g2, mode)``).
    """
    return PairwiseMorph(flow_1, flow_2, restart=restart, alpha=alpha)


def canonical_alpha(scale_1: dict | None, scale_2: dict | None) -> float:
    """alpha of :class:`PairwiseMorph` from the volume scales two runs recorded before training.

    ``scale_k`` is a run's ``{"alpha": a_k, "scaled": 0 or 1}`` (``trainer.meta["volume_scale"]``,
    :func:`efis_nb.morphing.task.equalise_volumes`; None when the volumes were not equalised). When run k
    rescaled its source, the canonical S0, its canonical frame is a_k S0, otherwise S0 itself (its target
    was rescaled instead: use that run's scaled target implicit). alpha = c_1 / c_2 maps flow_2's frame
    c_2 S0 onto flow_1's c_1 S0.
    """
    def frame(s, k):
        if s is None:
            return 1.0
        if not isinstance(s, dict) or "alpha" not in s or s.get("scaled") not in (0, 1):
            raise ValueError(f"scale_{k} must be a run's volume_scale {{'alpha': a, 'scaled': 0 or 1}} or None, "
                             f"got {s!r}")
        return float(s["alpha"]) if s["scaled"] == 0 else 1.0
    return frame(scale_1, 1) / frame(scale_2, 2)


def canonical_correspondences(mesh0, flows: Sequence, t: float = 1.0) -> list:
    """The canonical mesh advected by each flow (Fig. 17): vertex i of every result is the same point.

    ``flows[k]`` maps the canonical shape S0 (t = 0) onto S_k; advecting S0's mesh to t = 1 gives a mesh of
    every S_k with S0's faces and vertex order, so vertex i on S_a and vertex i on S_b correspond (for any
    pair, with no further training). Equivalently the carried points of
    ``compose_pairwise(flows[a], flows[b]).carry(mesh_a.vertices, 1)`` are mesh_b's vertices, to round-off.

    Parameters
    ----------
    mesh0 : trimesh.Trimesh (3D) or (V, d) array of canonical points
    flows : sequence of EFISFlow
    t : float, the time to advect to (1: the shapes S_k)

    Returns
    -------
    list, one per flow: a Trimesh with mesh0's faces (or an ndarray of points).
    """
    if not len(flows):
        raise ValueError("canonical_correspondences: give at least one flow")
    return [advect(mesh0, flow, float(t), 0.0) for flow in flows]


class ReversedFlow(nn.Module):
    """The flow S1 -> S0 read as a flow S0' = S1 -> S1' = S0: phi'((x, t0), t) = phi((x, 1 - t0), -t).

    psi'_t = psi_{1-t}, so the group law and exact inverse hold as for ``flow``. With it, a flow trained
    from S_a to S_c serves as a flow *from* S_c, so S_c can be the canonical shape of a composition
    (:func:`compose_pairwise`) without training anything new.
    """

    def __init__(self, flow):
        super().__init__()
        self.flow, self.dim = flow, flow.dim

    def forward(self, x: torch.Tensor, t0, t) -> torch.Tensor:
        """phi'((x, t0), t) = phi((x, 1 - t0), -t): x (N, d) -> (N, d)."""
        t0 = 1.0 - t0 if isinstance(t0, numbers.Real) else 1.0 - torch.as_tensor(t0, dtype=x.dtype, device=x.device)
        t = -t if isinstance(t, numbers.Real) else -torch.as_tensor(t, dtype=x.dtype, device=x.device)
        return self.flow(x, t0, t)


def isometry_energy(carry: Callable, x, times: Sequence[float]) -> np.ndarray:
    """Mean ||J^T J - I||_F^2 over points x of the map x -> carry(x, t), J = d carry / dx (d x d), per time.

    The isometry energy of Eq. (15) measured on any point map (a flow from t = 0, ``lambda p, t: flow(p, 0,
    t)``, or a composed morph, ``chi.carry``): 0 for a rigid motion. J by autograd, one backward pass per
    output coordinate (points are independent). Returns (T,) floats.
    """
    x = torch.as_tensor(x) if not isinstance(x, torch.Tensor) else x
    out = []
    for t in times:
        xi = x.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            y = carry(xi, float(t))
            J = torch.stack([torch.autograd.grad(y[:, k].sum(), xi, retain_graph=k < y.shape[1] - 1)[0]
                             for k in range(y.shape[1])], dim=1)                      # (N, d_out, d_in)
        eye = torch.eye(J.shape[-1], dtype=J.dtype, device=J.device)
        out.append(float(((J.transpose(1, 2) @ J - eye) ** 2).sum(dim=(1, 2)).mean()))
    return np.asarray(out)


def transitivity_error(carry_ab: Callable, carry_bc: Callable, carry_ac: Callable, x) -> torch.Tensor:
    """Per-point | carry_bc(carry_ab(x)) - carry_ac(x) |, (N,): zero for maps composed through one canonical.

    ``carry_xy`` are point maps S_x -> S_y: ``lambda p: chi_xy.carry(p, 1)`` for composed morphs, or
    ``lambda p: flow_xy(p, 0, 1)`` for directly trained ones (whose error is their training error).
    """
    x = torch.as_tensor(x) if not isinstance(x, torch.Tensor) else x
    with torch.no_grad():
        return (carry_bc(carry_ab(x)) - carry_ac(x)).norm(dim=-1)


# ---------------------------------------------------------------------------------------- meshing over time
def mesh_sequence(field, times: Sequence[float], res: int = 64, bound: float = 1.2, *, level: float = 0.0,
                  progress: bool = True, cache: dict | None = None, allow_empty: bool = False, **grid_kwargs) -> list:
    """Zero level sets of a space-time field at several times (marching cubes / squares).

    Parameters
    ----------
    field : SpaceTimeField (or any callable (x, t) -> values with ``dim``)
    times : sequence of floats
    res : int, grid nodes per axis (paper: 128)
    bound : float, the grid covers [-bound, bound]^d (paper: 1.2)
    level : float
    progress : bool, a tqdm bar over the times (also off when ``$EFIS_PROGRESS=0``)
    cache : dict, optional
        Meshes already extracted, keyed by ``(t, res, bound, level)``; filled as it goes, so moving a
        time slider back and forth re-meshes nothing. Use one dict per (trained) field.
    allow_empty, **grid_kwargs
        Passed to :func:`efis_nb.surfaces.meshing.extract_mesh` / ``extract_contours`` (``chunk``, ``device``,
        ``dtype``).

    Returns
    -------
    list, one per time: a trimesh.Trimesh (3D) or a list of (M, 2) curves (2D).
    """
    from efis_nb.surfaces import meshing

    dim = getattr(field, "dim", None)
    if dim not in (2, 3):
        raise ValueError(f"field must have dim 2 or 3 (a SpaceTimeField), got dim={dim!r}")
    if cache is not None and not isinstance(cache, dict):
        raise TypeError(f"cache must be a dict or None, got {type(cache).__name__}")
    extract = meshing.extract_mesh if dim == 3 else meshing.extract_contours
    out = []
    for t in tqdm(list(times), desc="meshing", unit="frame", disable=(not progress) or progress_disabled(),
                  leave=False):
        key = (float(t), int(res), float(bound), float(level))
        if cache is not None and key in cache:
            out.append(cache[key])
            continue
        at = field.at(float(t)) if hasattr(field, "at") else _slice(field, float(t))
        frame = extract(at, res=res, bound=bound, level=level, allow_empty=allow_empty, **grid_kwargs)
        if cache is not None:
            cache[key] = frame
        out.append(frame)
    return out


# ---------------------------------------------------------------------------------------- helpers
def _times(t, x: torch.Tensor):
    """A python float for scalar times, else a (N,) tensor in x's dtype/device."""
    if isinstance(t, numbers.Real):
        return float(t)
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
    if t.dim() == 0:
        return float(t)
    if t.dim() == 2 and t.shape[1] == 1:
        t = t[:, 0]
    if t.shape != (x.shape[0],):
        raise ValueError(f"t must be a scalar or have shape ({x.shape[0]},) or ({x.shape[0]}, 1), "
                         f"got {tuple(t.shape)}")
    return t


def _phi(flow, x: torch.Tensor, t0, t) -> torch.Tensor:
    """flow(x, t0, t), with points left exactly in place where the time step t is 0 (Def. 1)."""
    if isinstance(t, float):
        return x if t == 0.0 else flow(x, t0, t)
    y = flow(x, t0, t)
    return torch.where((t == 0).unsqueeze(-1), x, y)


def _flow_dtype_device(flow):
    for p in flow.parameters():
        if p.is_floating_point():
            return p.dtype, p.device
    raise ValueError("the flow has no floating-point parameters to take a dtype and device from")


def _check_array(x: np.ndarray, d: int, name: str) -> None:
    if x.ndim != 2 or x.shape[1] != d:
        raise ValueError(f"{name} must have shape (N, {d}) for this {d}D flow, got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or infinite values")


def _slice(field: Callable, t: float) -> Callable:
    return lambda x: field(x, t)
