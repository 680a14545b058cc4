"""The condensed (reduced-space) transcription: Ipopt on the controls only, with exact derivatives."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, cast

import casadi as ca
import numpy as np

from popocp.optimize.direct.base import NLPSolver, make_solver, run_solver, summarise
from popocp.optimize.reduced import LastPoint, Point, ReducedProblem
from popocp.optimize.solution import Solution


class _NumpyFunction(ca.Callback):
    """A CasADi function evaluated by numpy code (optionally with a Jacobian function)."""

    def __init__(
        self,
        name: str,
        inputs: list[ca.Sparsity],
        outputs: list[ca.Sparsity],
        evaluate: Callable[..., list[Any]],
        jacobian: Callable[[str], ca.Function] | None = None,
    ):
        ca.Callback.__init__(self)
        self._inputs, self._outputs, self._evaluate, self._jacobian = inputs, outputs, evaluate, jacobian
        self.construct(name, {})

    def get_n_in(self) -> int:
        return len(self._inputs)

    def get_n_out(self) -> int:
        return len(self._outputs)

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return self._inputs[i]

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return self._outputs[i]

    def eval(self, arguments: Sequence[ca.DM]) -> list[Any]:
        return self._evaluate(*[np.asarray(a) for a in arguments])

    def has_jacobian(self) -> bool:
        return self._jacobian is not None

    def get_jacobian(
        self, name: str, inames: Sequence[str], onames: Sequence[str], opts: Mapping[str, Any]
    ) -> ca.Function:
        return cast("Callable[[str], ca.Function]", self._jacobian)(name)  # called only if has_jacobian()


class ReducedSpace:
    """Ipopt on ``min −J^ε(u)`` over the control box; derivatives from the discrete adjoint."""

    name = "reduced"
    provides_stages = False

    def solve(
        self, problem: ReducedProblem, guess: np.ndarray, solver: NLPSolver, options: Mapping[str, Any], verbose: bool
    ) -> Solution:
        shape = guess.shape
        n = guess.size
        dense = ca.Sparsity.dense
        x_sp, scalar, empty = dense(n, 1), dense(1, 1), dense(0, 1)
        last = LastPoint(problem)  # objective, gradient and Hessian of one iterate share the sweeps

        def at(x: np.ndarray) -> Point:
            return last(x.reshape(shape))

        def gradient(x: np.ndarray) -> np.ndarray:
            column: np.ndarray = -at(x).gradient.reshape(-1, 1)
            return column

        # nlpsol builds its gradient function from f's derivative even though grad_f is given, so f needs a
        # Jacobian to exist at construction; Ipopt's iterations call grad_f and hess_lag only.
        keep: list[ca.Function] = []  # the callbacks must outlive the solver

        def jacobian(name: str) -> ca.Function:
            function = _NumpyFunction(name, [x_sp, scalar], [dense(1, n)], lambda x, f: [gradient(x).T])
            keep.append(function)
            return function

        objective = _NumpyFunction("f", [x_sp], [scalar], lambda x: [-at(x).J_eps], jacobian)

        def value_and_gradient(x: np.ndarray, p: np.ndarray) -> list[Any]:
            point = at(x)
            return [-point.J_eps, -point.gradient.reshape(-1, 1)]

        grad_f = _NumpyFunction("grad_f", [x_sp, empty], [scalar, x_sp], value_and_gradient)
        triangle = ca.Sparsity.upper(n)
        stored = np.tril_indices(n)  # of Hᵀ, row by row: H's upper triangle column by column, as CasADi stores it

        def hessian(x: np.ndarray, p: np.ndarray, lam_f: np.ndarray, lam_g: np.ndarray) -> list[Any]:
            return [ca.DM(triangle, -lam_f.item() * at(x).hessian().T[stored])]

        hess_lag = _NumpyFunction("hess_lag", [x_sp, empty, scalar, empty], [triangle], hessian)
        x = ca.MX.sym("u", n)
        nlp_options = {**solver.options(options, verbose), "grad_f": grad_f, "hess_lag": hess_lag}
        nlpsol = make_solver("popocp_reduced", solver, {"x": x, "f": objective(x)}, nlp_options)
        lower = np.broadcast_to(problem.discretization.model.control_lower, shape).ravel()
        upper = np.broadcast_to(problem.discretization.model.control_upper, shape).ravel()
        solution = run_solver(
            nlpsol, solver, x0=np.clip(guess, lower.reshape(shape), upper.reshape(shape)).ravel(), lbx=lower, ubx=upper
        )
        controls = np.clip(np.asarray(solution["x"]).reshape(shape), lower.reshape(shape), upper.reshape(shape))
        status, success, iterations, stats = summarise(nlpsol, solver)
        multipliers = -problem.adjoint(controls)[1:]
        return Solution(controls, status, success, iterations, multipliers, "discrete adjoint", stats)
