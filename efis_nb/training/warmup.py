"""The authors' identity warm-up (``init_id``, src/losses/loss_morphing.py and loss_edition.py), an option.

Their flows start from a SIREN draw of every layer, the output layers included, so psi_t is a random map;
before training, ``init_id`` runs 500 Adam steps (lr 1e-4, weight decay 0.1) on fresh uniform points to
pull the flow towards the identity:

* morphing: x ~ U[-3, 3]^3, t0 ~ U[0, 1], t ~ U[-1, 2], loss ``((flot(pc, t) - pc)**2).mean() +
  (log_det**2).mean()`` on their space-time tensors pc = (x, t0), whose time column differs by t (a
  constant for the parameters): mean over N x (d + 1) entries, the log-det that of phi((x, t0), t);
* editing: x ~ U[-3, 3]^3, t ~ U[-2, 2], the same on psi_t itself (``forward_b``): mean over N x d entries
  plus the mean squared log-det of psi_t.

:func:`identity_warmup_` is that, selected by :attr:`efis_nb.training.settings.TrainConfig.flow_init`
(``"authors"``; ``"exact"``: zero last layers, psi_t = id exactly, no warm-up).
"""
from __future__ import annotations

import torch

__all__ = ["WARMUP_TASKS", "identity_warmup_"]

#: The two variants of the authors' ``init_id``.
WARMUP_TASKS = ("morph", "edit")


def identity_warmup_(flow, task: str = "morph", *, steps: int = 500, lr: float = 1e-4, weight_decay: float = 0.1,
                     n: int = 1000, box: float = 3.0, generator: torch.Generator | None = None,
                     draw_output: bool = True) -> dict:
    """The authors' ``init_id`` on ``flow`` (an EFISFlow), in place (module docstring).

    ``draw_output`` (default True): first draw the zero last layers as SIREN layers
    (:meth:`efis_nb.flow.coupling.TimeCoupling.siren_output_`), the start the authors' warm-up begins from.
    The points come from ``generator`` (a CPU generator; default seed 0) and are moved to the flow's
    device and dtype. Returns ``{"loss": last loss, "steps": steps}``.
    """
    if task not in WARMUP_TASKS:
        raise ValueError(f"task must be one of {WARMUP_TASKS}, got {task!r}")
    if isinstance(steps, bool) or int(steps) != steps or steps < 0:
        raise ValueError(f"steps must be an int >= 0, got {steps!r}")
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    ref = next(flow.parameters())
    if draw_output:
        for layer in flow.layers:
            layer.siren_output_(gen)
    d = flow.dim
    params = [p for p in flow.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    loss = torch.zeros((), dtype=ref.dtype)

    def draw(*shape, lo, hi):
        return (torch.rand(*shape, generator=gen, dtype=torch.float64) * (hi - lo) + lo).to(ref)

    with torch.enable_grad():
        for _ in range(int(steps)):
            opt.zero_grad(set_to_none=True)
            x = draw(n, d, lo=-box, hi=box)
            if task == "morph":
                t0 = draw(n, lo=0.0, hi=1.0)
                t = draw(n, lo=-1.0, hi=2.0)
                y, logdet = flow.phi(x, t0, t, with_logdet=True)
                # their (N, d + 1) tensors: (phi, t0 + t) against (x, t0); the time column's t^2 is a constant
                loss = ((y - x).pow(2).sum() + t.pow(2).sum()) / (n * (d + 1)) + logdet.pow(2).mean()
            else:
                t = draw(n, lo=-2.0, hi=2.0)
                y, logdet = flow.psi(x, t)
                loss = (y - x).pow(2).mean() + logdet.pow(2).mean()
            loss.backward()
            opt.step()
    return {"loss": float(loss.detach()), "steps": int(steps)}
