"""popocp: optimal control of large robot populations through their density PDE.

Implements the approach of Milutinović & Lima, "Modeling and Optimal
Centralized Control of a Large-Size Robotic Population", IEEE T-RO 2006:
the densities of a population of stochastic hybrid automata obey a linear
PDE (eq. (1)) whose switching rates are the controls; the terminal
functional of eq. (3), regularised as eq. (15), is maximised.

>>> import popocp
>>> problem = popocp.load("problems/milutinovic_lima_2006.yaml")   # doctest: +SKIP
>>> result = popocp.solve(problem)                                  # doctest: +SKIP
>>> result.J_fine, result.switching_times                           # doctest: +SKIP
>>> popocp.check(result).ok                                          # doctest: +SKIP
"""

__version__ = "0.1.0"

from popocp.agents import AgentSimulation, simulate
from popocp.compare import Comparison, compare
from popocp.errors import SpecError
from popocp.pmp import CheckOptions, CheckReport, check
from popocp.result import Result
from popocp.solve import solve
from popocp.spec import Problem, SpecWarning, build_problem, load

__all__ = ["AgentSimulation", "CheckOptions", "CheckReport", "Comparison", "Problem", "Result", "SpecError", "SpecWarning",
           "__version__", "build_problem", "check", "compare", "load", "simulate", "solve"]
