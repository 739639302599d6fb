"""The flow (Sec. 4): time-parameterised coupling layers and EFISFlow.

* :mod:`~efis_nb.flow.coupling`: the RealNVP coupling layer with time (Eq. 7-9) and its masks;
* :mod:`~efis_nb.flow.efis_flow`: :class:`EFISFlow`, psi_t, psi_t^{-1}, phi (Eq. 4), log-dets,
  Jacobians and d/dt; the flow contract in its docstring.
"""
