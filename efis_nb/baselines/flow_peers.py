"""Flow backbones as morphs trained with EFIS's losses: NeuralFlow* (Fig. 6), NODE and NCF (Fig. 22).

What is trained (the paper, Sec. 6.1: "we adapt their architecture ... and optimize it using our supervision
and regularization losses"; Sec. 9 / Fig. 22 for NODE and NCF)
----------------------------------------------------------------------------------------------------
A backbone phi is trained exactly as EFIS is (:func:`efis_nb.morphing.task.build_morph_trainer`, whose
loss closure takes any model): on each fresh batch, with the paper's weights,

    L = 1e4 L_D + 1e2 L_N + 1e2 L_S + 1e1 L_iso + 1 L_vol + 1e1 L_T                        (Eq. 11-17)

    L_D   = mean g1(phi((x0, 0), 1))^2 + mean g0(phi((x1, 1), -1))^2                     Dirichlet (11)
    L_N   = mean 1 - |cos(n0, grad_x g1(phi((x, 0), 1)))| + the same from S1               Neumann (12)
    L_S   = BCE(sigma(g1(phi((x, 0), 1))), sigma(g0(x))) + the same from S1, sigma = sigmoid(5 .)   (13)
    L_iso = mean ((J_psi_t J_psi_t^T - I)_ij)^2,  L_vol = mean (log det J_psi_t)^2,
    L_T   = mean |d psi_t / dt|^2                                                          (15, 16, 17)

(reductions and samples as :mod:`efis_nb.losses.terms` documents), and evaluated like EFIS:
phi((x, t0), t) = psi_{t0+t}(psi_{t0}^{-1}(x)) (Eq. 4), the field f = (1 - t) f0 + t f1 (Eq. 18, 19).

* **NeuralFlow*** (Bilos et al. 2021; paper App. E, Eq. A10): psi_t = F(., t), coupling layers
  F(x, t) = (x_I, exp(s(x_I, t) u(t)) x_J + u(t) v(x_I, t)) with u(t) = t (the paper's; ``time_embedding=
  "tanh"`` gives Bilos et al.'s tanh(alpha t)), so psi_0 = id. u(0) = 0 is what the paper blames for the
  motion's inertia near t = 0. This is notebook 01's recipe (the Neural Flow under the EFIS morph's own
  loss closure, initialised from the seed), made a method; 2D and 3D.
* **NODE**: psi_t(x) = x(t), dx/dt = v(x, t), v the authors' SIREN velocity (6 sine layers, w0 = 30; width
  matched to the EFIS preset's parameter count, :class:`efis_nb.baselines.node.NODEFlow`). 2D and 3D.
* **NCF** (Bizzi et al. 2024): psi_t = H^{-1} exp(t A) H, H a static RealNVP, A an affine generator
  (:class:`efis_nb.baselines.ncf.NeuralConjugateFlow`). Even dimensions only (2D), as the paper runs it.

The losses of :func:`efis_nb.losses.terms.morph_losses` (Eq. 11-17) evaluate a flow through its
time-parameterised diffeomorphism psi_t, phi((x, t0), t) = psi_{t0+t}(psi_{t0}^{-1}(x)) (Eq. 4):

    flow.psi(x, t)              -> (psi_t(x), log-det or None)              x (N, d), t float / (N,)
    flow.psi_inv(y, t)          -> (psi_t^{-1}(y), log-det or None)
    flow.psi_derivatives(x, t)  -> (psi_t(x), log|det J|, J (N, d, d), d psi_t / dt (N, d) or None)

The Neural Flow has it (psi_t := F(., t), Eq. A10, :class:`efis_nb.baselines.neural_flow.NeuralFlow`). NODE
and NCF are defined by their map phi((x, t0), t) = ``model(x, t0, t)``; :class:`PsiView` reads a
psi_t off it, psi_t(x) := phi((x, 0), t), the position at time t of the point that was at x at time 0:

* NODE (Chen et al. 2018): psi_t(x) = x(t), dx/dt = v(x, t), x(0) = x; psi_t^{-1}(y) integrates back
  from t to 0. Then psi_{t0+t}(psi_{t0}^{-1}(x)) is phi((x, t0), t) up to the solver's error.
* NCF (Bizzi et al. 2024): psi_t(x) = H^{-1}(exp(t A) H(x)), psi_t^{-1}(y) = H^{-1}(exp(-t A) H(y)),
  a flow exactly: psi_{t0+t} psi_{t0}^{-1} = H^{-1} exp(t A) H.

Derivatives: by reverse-mode autograd (graph kept, d passes, one per output coordinate) with
log|det J| from ``torch.linalg.slogdet``, the plain way (these backbones are for comparison).
``psi`` and ``psi_inv`` return None for the log-det (the losses of this package take only the points).

Deliberate differences from the Table 2 backbones as they are (each an option of
:func:`morph_backbone`):

* NODE's solver. Table 2's NODE integrates with dopri5 at rtol 1e-7, atol 1e-9 (the authors'). Training
  through it, with a Jacobian by autograd at every loss evaluation, costs hundreds of velocity passes
  per call; the morph uses a fixed-step RK4 (``node_steps`` steps over the integration interval, 8 by
  default: 32 velocity passes per call) unless ``node_solver="dopri5"``. The paper does not say which
  solver its Fig. 22 NODE was trained with.
* Start at the identity. The Neural Flow, NODE and NCF all start at phi = id here (zero last layers, NCF's
  generator A = 0), as EFIS does; the authors' NCF draws its generator at random.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["FLOW_BACKBONES", "PsiView", "morph_backbone"]

#: The backbones a flow peer can train (names of :func:`morph_backbone`).
FLOW_BACKBONES = ("neural_flow", "node", "ncf")


class PsiView(nn.Module):
    """A backbone with ``model(x, t0, t)`` seen through psi_t(x) := model(x, 0, t) (module docstring).

    Parameters
    ----------
    backbone : nn.Module with ``dim`` and ``backbone(x, t0, t)`` (NODEFlow, NeuralConjugateFlow, ...)

    The view is itself a flow for :class:`efis_nb.morphing.fields.MorphField`: ``view(x, t0, t)`` is the
    backbone's phi((x, t0), t), ``view.inverse`` its inverse.
    """

    def __init__(self, backbone: nn.Module):
        super().__init__()
        if not callable(backbone) or not hasattr(backbone, "dim"):
            raise TypeError(f"backbone must be a flow module with dim and backbone(x, t0, t), got "
                            f"{type(backbone).__name__}")
        self.backbone = backbone

    @property
    def dim(self) -> int:
        return self.backbone.dim

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, x: torch.Tensor, t0, t) -> torch.Tensor:
        """phi((x, t0), t): (N, d) -> (N, d)."""
        return self.backbone(x, t0, t)

    def inverse(self, y: torch.Tensor, t0, t) -> torch.Tensor:
        """Inverse of ``view(., t0, t)``."""
        return self.backbone.inverse(y, t0, t)

    def psi(self, x: torch.Tensor, t):
        """psi_t(x) = phi((x, 0), t) and None (no log-det): x (N, d), t float or (N,) / (N, 1)."""
        return self.backbone(x, 0.0, t), None

    def psi_inv(self, y: torch.Tensor, t):
        """psi_t^{-1}(y) = phi((y, t), -t) and None (no log-det)."""
        t = _neg_able(t)
        return self.backbone(y, t, -t), None

    def psi_derivatives(self, x: torch.Tensor, t, with_dt: bool = True):
        """psi_t(x), log|det J|, J = d psi_t / dx (N, d, d) and d psi_t / dt (N, d) (None without
        ``with_dt``), by autograd with the graph kept (so the losses can be differentiated again)."""
        n, d = x.shape
        tt = torch.as_tensor(t, dtype=x.dtype, device=x.device)
        tt = (tt.expand(n) if tt.dim() == 0 else tt.reshape(n)).clone()
        with torch.enable_grad():
            xg = x if x.requires_grad else x.detach().requires_grad_(True)
            tt.requires_grad_(with_dt)
            y = self.backbone(xg, 0.0, tt)
            rows, dts = [], []
            inputs = (xg, tt) if with_dt else (xg,)
            for i in range(d):
                grads = torch.autograd.grad(y[:, i].sum(), inputs, create_graph=True)
                rows.append(grads[0])
                if with_dt:
                    dts.append(grads[1])
        J = torch.stack(rows, dim=1)                                            # (N, d, d)
        logdet = torch.linalg.slogdet(J)[1]
        return y, logdet, J, (torch.stack(dts, dim=1) if with_dt else None)

    def extra_repr(self) -> str:
        return "psi_t(x) := backbone(x, 0, t)"


def _neg_able(t):
    return t if isinstance(t, (int, float)) else torch.as_tensor(t)


def morph_backbone(name: str, dim: int, flow_preset: str, *, time_embedding: str = "linear",
                   node_solver: str = "rk4", node_steps: int = 8, **overrides) -> nn.Module:
    """A backbone ready for :func:`efis_nb.losses.terms.morph_losses`, at the identity.

    Parameters
    ----------
    name : ``"neural_flow"``, ``"node"`` or ``"ncf"`` (:data:`FLOW_BACKBONES`)
    dim : 2 or 3 (NCF: even dimensions only, as its authors' implementation; the paper runs it in 2D)
    flow_preset : the EFIS flow preset whose size the backbone matches (``"ci"``, ``"laptop"``, ``"paper"``)
    time_embedding : Neural Flow's u(t): ``"linear"`` (the paper's, App. E) or ``"tanh"`` (Bilos et al.)
    node_solver : ``"rk4"`` (fixed steps, default) or ``"dopri5"`` (Table 2's adaptive solver)
    node_steps : RK4 steps over the integration interval (>= 1)
    **overrides : passed to the backbone's constructor

    Returns
    -------
    nn.Module with ``dim``, ``model(x, t0, t)``, ``psi``, ``psi_inv`` and ``psi_derivatives``.
    """
    from efis_nb.baselines.ncf import NeuralConjugateFlow
    from efis_nb.baselines.neural_flow import NeuralFlow
    from efis_nb.baselines.node import NODEFlow

    if name not in FLOW_BACKBONES:
        raise ValueError(f"unknown flow backbone {name!r}; expected one of {FLOW_BACKBONES}")
    if name == "neural_flow":
        return NeuralFlow(dim, flow_preset, time_embedding=time_embedding, **overrides)
    if name == "ncf":
        if dim % 2:
            raise ValueError(f"the NCF morph needs an even dimension (its coupling split and the authors' "
                             f"implementation), got dim={dim}; the paper runs it in 2D only (Fig. 22)")
        return PsiView(NeuralConjugateFlow(dim, flow_preset, **overrides))
    if node_solver not in ("rk4", "dopri5"):
        raise ValueError(f"node_solver must be 'rk4' or 'dopri5', got {node_solver!r}")
    if isinstance(node_steps, bool) or not isinstance(node_steps, int) or node_steps < 1:
        raise ValueError(f"node_steps must be a positive int (RK4 steps per integration), got {node_steps!r}")
    kw = {"method": "rk4", "options": {"step_size": 1.0 / node_steps}} if node_solver == "rk4" else {}
    return PsiView(NODEFlow(dim, flow_preset, **kw, **overrides))
