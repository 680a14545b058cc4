"""Direct transcriptions of the discretised problem, solved by Ipopt (or another NLP solver) through ``casadi.nlpsol``.

Two transcriptions, looked up by name from ``transcription.method``:

``reduced``
    Condensed (single-shooting) NLP in the controls only. The objective, its
    gradient (discrete adjoint) and its exact Hessian (forward sensitivities)
    come from :class:`popocp.optimize.reduced.ReducedProblem` and are handed to Ipopt
    as ``grad_f`` and ``hess_lag``. The dynamics constraints are eliminated;
    their multipliers are the discrete adjoint, which is what Ipopt would
    return for them in a full-space transcription at the same point. Fast:
    300 variables with a dense 300 × 300 Hessian.
``multiple_shooting``
    Full-space NLP with the state at every interval boundary as a variable
    and the RK4 interval map as equality constraints (a CasADi SX function
    mapped over the intervals); Ipopt's multipliers of those constraints are
    kept. Exact Hessian by CasADi AD. Costly: the KKT factorisation grows like
    K (N M)³.

Both minimise ``−J^ε`` of eq. (15) over the box of control bounds, with the
same RK4 stepper, so at the same control they give the same J^ε to round-off.

The transcriptions and the NLP solvers are looked up by name in
:mod:`popocp.optimize.registry`.
"""
