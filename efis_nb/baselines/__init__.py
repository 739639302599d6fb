"""Baselines (Sec. 9): the Table 2 backbones, one module each, and the comparison tables.

Every model here is an ``nn.Module`` with

    model(x, t0, t)          -> (N, d)  the model's map from time t0 to time t0 + t, applied to x (N, d)
    model.inverse(y, t0, t)  -> (N, d)  the model's inverse of that map (what E_inv, Eq. 20, measures)
    model.dim, model.num_parameters(), model.perturb_(scale, generator)

so :func:`efis_nb.morphing.metrics.inversion_error` / :func:`efis_nb.morphing.metrics.group_error`, :func:`efis_nb.baselines.table2.compare_backbones`
and the notebooks treat them like EFIS. Times t0, t are python floats, 0-d tensors, (N,) or (N, 1).

The five backbones of Table 2 (the authors' models, ``src/models/*.py``), and why each one does or does
not satisfy the flow laws of Definition 1:

``NeuralFlow`` (Bilos et al. 2021, paper App. E, Eq. A10)
    F(x, t) = coupling layers whose log-scale and translation are multiplied by u(t) = t (the paper's
    linear factor; ``time_embedding="tanh"`` gives Bilos et al.'s tanh(alpha t)), so F(x, 0) = x exactly.
    The paper (and the authors' code) evaluates it like EFIS, phi((x, t0), t) = F(F^{-1}(x, t0), t0 + t),
    which is a flow by construction: E_inv and E_group at round-off (Table 2: 4.3e-8, 2.7e-6).
    ``evaluation="trajectory"`` gives the map a Neural Flow is defined as, phi := F(x, t), inverse
    F^{-1}(y, t): E_inv at round-off but F(F(x, t), s) != F(x, t + s), no group law (Bizzi et al. 2024).
``NODEFlow`` (Chen et al. 2018/2019)
    A velocity network v(x, t) (the authors': a SIREN, 6 x 256, w0 = 30) integrated by torchdiffeq
    (dopri5, rtol 1e-7, atol 1e-9): phi((x, t0), t) = x(t0 + t) with dx/dt = v(x, t), x(t0) = x; the
    inverse integrates back. A true flow, but group law and inverse hold only up to the solver tolerance,
    at the cost of many velocity evaluations (``model.nfe`` counts them). ``adjoint=True`` is Table 2's
    Adjoint-NODE: the same ODE, gradients by a backward solve (no stored activations).
    :meth:`NODEFlow.authors`: their class, the adjoint solver, every point integrated to the first
    point's time (``times="first_point"``).
``IResNetFlow`` (Behrmann et al. 2019)
    The EFIS construction of Eq. (4), phi((x, t0), t) = psi_{t0+t}(psi_{t0}^{-1}(x)), with psi_t a stack
    of residual blocks x + g(x, t), Lip(g) < 1 by spectral normalisation. psi_t is exact, psi_t^{-1}
    is a fixed-point iteration, so both E_inv and E_group equal the fixed-point error, which
    decreases geometrically with the number of iterations (:meth:`IResNetFlow.authors`: 15, no gain
    factor, one power iteration per layer evaluation, as the authors' blocks).
``NeuralConjugateFlow`` (Bizzi et al. 2024)
    H^{-1}(exp(t A) H(x)) with H a static RealNVP and A an affine generator: a flow exactly (up to
    round-off), every motion conjugate to one affine flow. :meth:`NeuralConjugateFlow.authors`: their H
    (fan-in-3 SIRENs on the masked position) and their draws of A, b.

:func:`similar_size_models` builds the six columns of Table 2 (EFIS, iResNet, Neural Flow, NCF, NODE,
Adjoint-NODE; ``settings="authors"`` by default, ``"perturbed"`` the identity-start readings before issue
26); :data:`PAPER_TABLE2` holds the paper's numbers, which ``format_table(rows, paper=True)``
prints under ours.

Measuring (:func:`efis_nb.baselines.table2.compare_backbones`, :func:`format_table`): Monte Carlo E_inv, E_group as Eq. (20, 21),
forward and auto-diff times, and the memory that reverse-mode differentiation needs.

Morphing peers (issue 28, Fig. 6, Fig. 22): :func:`efis_nb.baselines.peers.fit_peer` trains NeuralFlow*,
NODE or NCF with EFIS's losses (:mod:`~efis_nb.baselines.flow_peers`), LipMLP
(:mod:`~efis_nb.baselines.lipmlp`), NISE (:mod:`~efis_nb.baselines.nise`) or ADADIV
(:mod:`~efis_nb.baselines.adadiv`) on a pair of shapes and returns a
result whose ``field()`` the package's meshing, metrics and 2D views take as they take EFIS's.

Modules: :mod:`~efis_nb.baselines.backbone` (the shared interface), :mod:`~efis_nb.baselines.neural_flow`,
:mod:`~efis_nb.baselines.node`, :mod:`~efis_nb.baselines.iresnet`, :mod:`~efis_nb.baselines.ncf`,
:mod:`~efis_nb.baselines.table2` (Table 2: models of similar size and their measurements),
:mod:`~efis_nb.baselines.table4` (Table 4: keyframes against end poses and ARAP), :mod:`~efis_nb.baselines.peers`
(the morphing peers), :mod:`~efis_nb.baselines.flow_peers`, :mod:`~efis_nb.baselines.lipmlp`,
:mod:`~efis_nb.baselines.nise`, :mod:`~efis_nb.baselines.adadiv`.

"""
