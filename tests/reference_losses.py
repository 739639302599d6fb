"""A plain transcription of the authors' morphing loss (src/losses/loss_morphing.py, LossMorphing), one term
per line, for tests/test_reference_losses.py to hold efis_nb.losses.terms.morph_losses against.

Written from the authors' formulas, not from efis_nb.losses.terms: plain flow calls phi = flow(x, t0, t), autograd
for every derivative (spatial gradients, Jacobian rows as in their ``jacobien``, d psi/dt), the Dirichlet
term through the random middle time as they evaluate it, torch's ``BCELoss`` on probabilities and
``CosineSimilarity`` as they call them. Their loss dict holds weighted terms; here each term is returned
unweighted with the total, so the two can be compared term by term.

Mapping of their tensors to a MorphBatch ``b``: pc_for = b.x0 (time 0), pc_bac = b.x1 (time 1),
n_for / n_bac = b.n0 / b.n1, sign_for = b.xu0 (time 0), sign_bac = b.xu1 (time 1),
gt_sign = [g0(sign_for); g1(sign_bac)], timepts = (b.xr, b.tr), mid_surf_time = b.ts0 (and b.ts1 = 1 - b.ts0
for the S1 points, which they send to time 1 - m), lms = b.landmarks.

:func:`authors_batch_layout` is their batch construction (counts, boxes, times of each closure tensor),
for the test to hold efis_nb.losses.terms.sample_morph_batch against.
"""
import torch


def _grad(y, x):
    return torch.autograd.grad(y, x, torch.ones_like(y), create_graph=True)[0]


def _jacobian_rows(y, x):
    """d y_i / d x as rows, like their ``jacobien``: (N, d_out, d_in)."""
    return torch.stack([_grad(y[:, i], x) for i in range(y.shape[1])], dim=1)


def authors_loss(flow, g0, g1, b, w):
    """(total, terms): their seven terms on batch ``b`` with weights ``w`` (a LossWeights)."""
    cosim = torch.nn.CosineSimilarity(dim=1, eps=1e-8)
    bce = torch.nn.BCELoss(reduction="mean")
    d = b.x0.shape[1]
    terms = {}

    # Dirichlet (Eq. 11): through the middle time m, x -> phi((x, 0), m) -> phi(., 1 - m)
    m = b.ts0
    y_mid_for = flow(b.x0, 0.0, m)
    t_mid_bac = b.ts1                                    # their 1 - m
    y_mid_bac = flow(b.x1, 1.0, t_mid_bac - 1.0)
    y_for = flow(y_mid_for, m, 1.0 - m)
    y_bac = flow(y_mid_bac, t_mid_bac, -t_mid_bac)
    terms["dirichlet"] = (g0(y_bac) ** 2).mean() + (g1(y_for) ** 2).mean()

    # Neumann (Eq. 12): gradient of g(phi(x)) w.r.t. x, flipped to agree with the normal
    pc_for = b.x0.detach().requires_grad_(True)
    pc_bac = b.x1.detach().requires_grad_(True)
    pred_n_for = _grad(g1(flow(pc_for, 0.0, 1.0)), pc_for)
    pred_n_bac = _grad(g0(flow(pc_bac, 1.0, -1.0)), pc_bac)
    pred_n_for = pred_n_for * torch.sign((pred_n_for * b.n0).sum(-1, keepdim=True))
    pred_n_bac = pred_n_bac * torch.sign((pred_n_bac * b.n1).sum(-1, keepdim=True))
    terms["neumann"] = (1 - cosim(pred_n_bac, b.n1)).mean() + (1 - cosim(pred_n_for, b.n0)).mean()

    # interior / exterior (Eq. 13): one BCE over both halves
    with torch.no_grad():
        gt_sign = torch.cat([g0(b.xu0), g1(b.xu1)])
    pred_sign = torch.cat([torch.sigmoid(5 * g1(flow(b.xu0, 0.0, 1.0))),
                           torch.sigmoid(5 * g0(flow(b.xu1, 1.0, -1.0)))])
    terms["sign"] = bce(pred_sign, torch.sigmoid(5 * gt_sign))

    # landmarks (Eq. 14), as their (crashing) morphing line and their editing handle term are written:
    # lms are (K, d + 1) space-time tensors, lms[0] = (a, 0) and lms[1] = (c, 1); their flow maps (x, t0)
    # by t to (phi((x, t0), t), t0 + t); the loss is ((flow(lms[0], 1) - lms[1])**2).mean() plus
    # ((flow(lms[1], -1) - lms[0])**2).mean(), a mean over all K x (d + 1) entries
    if b.landmarks is not None:
        a, c = b.landmarks
        lm0 = torch.cat([a, torch.zeros_like(a[:, :1])], -1)
        lm1 = torch.cat([c, torch.ones_like(c[:, :1])], -1)

        def flot(x, t):                                        # their RealNVP.forward's "model_out"
            x_, t0 = x[:, :-1], x[:, -1:]
            return torch.cat([flow(x_, t0[:, 0], t), t0 + t], -1)

        terms["landmarks"] = ((flot(lm0, 1.0) - lm1) ** 2).mean() + ((flot(lm1, -1.0) - lm0) ** 2).mean()

    # time (Eq. 17) and volume (Eq. 16) at the random-time points: d psi_t(x)/dt and log det of psi_t
    t = b.tr[:, None].clone().requires_grad_(True)
    y_t, logdet = flow.psi(b.xr, t)
    time_grad = torch.stack([_grad(y_t[:, i], t)[:, 0] for i in range(d)], dim=1)
    terms["time"] = (time_grad ** 2).sum(-1).mean()
    terms["vol"] = (logdet ** 2).mean()

    # isometry (Eq. 15): mean over entries of (J J^T - I)^2 at the random-time points, plus the same at
    # the surface points carried to the middle times, detached
    mid_surf = torch.cat([y_mid_for, y_mid_bac]).detach()
    mid_time = torch.cat([m, t_mid_bac])
    eye = torch.eye(d, dtype=b.x0.dtype)
    terms["iso"] = 0.0
    for pts, times in ((b.xr, b.tr), (mid_surf, mid_time)):
        p = pts.detach().requires_grad_(True)
        jac = _jacobian_rows(flow.psi(p, times)[0], p)
        terms["iso"] = terms["iso"] + ((jac @ jac.mT - eye) ** 2).mean()

    weights = w.as_dict()
    total = sum(weights[k] * v for k, v in terms.items())
    return total, terms


def authors_batch_layout(batchsize, size=1.0, fraction_on_surface=0.45, fraction_off_surface=0.45):
    """The morph batch the authors' train.py builds, per tensor of its closure: {name: (count, box, time)}.

    Transcribed from their src/dataset.py ``_create_training_data`` (two meshes) and train.py's closure,
    not from efis_nb's sampler:

    * n_on = ceil(B f_on), n_off = floor(B f_off), n_int = B - (n_on + n_off), then n_on and n_off are
      divided (//) by the number of meshes, 2, and each mesh gives n_on surface and n_off box points;
    * ``pc_for`` / ``pc_bac`` are the first and second halves (int(N / 2)) of the 2 n_on surface points:
      mesh 0's at its time 0 and mesh 1's at time 1; ``sign_for`` / ``sign_bac`` the same of the box
      points, ``torch.rand(n, 3) * 2 - 1`` (the box [-1, 1]^3 whatever ``size``) at each mesh's time;
    * ``timepts`` (``int_times``): n_int points of Uniform(-size, size)^3 with times Uniform(0, 1);
    * ``mid_surf_time``: one U(0, 1) time per ``pc_for`` point; ``pc_bac`` goes by -mid_surf_time, so
      point i of S1 is carried to 1 - m_i.

    box: the half-width of the uniform box (None: on the surface); time: the fixed time, or "U(0,1)".
    """
    import math
    n_on = math.ceil(batchsize * fraction_on_surface)
    n_off = math.floor(batchsize * fraction_off_surface)
    n_int = batchsize - (n_on + n_off)
    n_on, n_off = n_on // 2, n_off // 2
    on_surf, off_surf = 2 * n_on, 2 * n_off
    return {
        "pc_for": (int(on_surf / 2), None, 0.0),
        "pc_bac": (on_surf - int(on_surf / 2), None, 1.0),
        "sign_for": (int(off_surf / 2), 1.0, 0.0),
        "sign_bac": (off_surf - int(off_surf / 2), 1.0, 1.0),
        "timepts": (n_int, float(size), "U(0,1)"),
        "mid_surf_time": (int(on_surf / 2), None, "U(0,1)"),
    }
