"""Optimisation: the objective, the reduced problem with exact derivatives, the indirect method (projected NCG),
the direct transcriptions (Ipopt through casadi), the registry of methods, and ``solve``."""
