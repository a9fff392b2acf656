"""The paper's dynamic backstepping controller with its four estimators (Sections VI-VII, law (82)).

- :mod:`projection`: the smooth projection of Remark 6.1 and log_Vbar;
- :mod:`double_integrator`: u_di, V_di, W_di of Remark 7.2;
- :mod:`law`: the six backstepping steps, V_k and W_k, and u_cl, xi_dot as one CasADi Function;
- :mod:`compiled`: C generation, gcc, cache, buffered calls;
- :mod:`controller`: :class:`~offboard.control.controller.Controller` and
  :class:`~offboard.control.controller.Gains`, what the app and the offline loop call.

See docs/estimators.md for the derivation of E_delta, E_Delta of (79) and the choices made.
"""
