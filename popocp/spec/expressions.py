"""Safe, vectorised evaluation of the small math expressions used in problem specs.

Densities, weights and velocities are given in the YAML specs as strings such as
``"exp(-(x-2.5)**2/0.02)/sqrt(0.02*pi) if 2 < x < 3 else 0"``.  They are parsed
with :func:`ast.parse` (parsing only, never ``eval``/``exec``/``compile``), checked
against a strict whitelist of node types once, and turned into a tree of numpy
closures so that calling an :class:`Expression` is cheap and elementwise.
"""

from __future__ import annotations

import ast
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["Expression", "ExpressionError", "parse_expression"]

MAX_LENGTH = 2000
"""Maximum number of characters in an expression."""
MAX_DEPTH = 50
"""Maximum nesting depth of the expression tree."""

_Env = Mapping[str, np.ndarray]
#: An evaluator's value: an array, or a float64 scalar for a constant (``Expression.__call__`` broadcasts).
_Fn = Callable[[_Env], np.ndarray | np.float64]

_CONSTANTS = {"pi": np.pi, "e": np.e}

#: The constants an expression knows by name (no parameter or variable may take them).
CONSTANT_NAMES = tuple(_CONSTANTS)

_FUNCTIONS: dict[str, tuple[Callable[..., np.ndarray], int]] = {
    "exp": (np.exp, 1),
    "log": (np.log, 1),
    "sqrt": (np.sqrt, 1),
    "sin": (np.sin, 1),
    "cos": (np.cos, 1),
    "tan": (np.tan, 1),
    "tanh": (np.tanh, 1),
    "arctan": (np.arctan, 1),
    "atan": (np.arctan, 1),
    "abs": (np.abs, 1),
    "sign": (np.sign, 1),
    "floor": (np.floor, 1),
    "ceil": (np.ceil, 1),
    "min": (np.minimum, 2),
    "max": (np.maximum, 2),
    "where": (np.where, 3),
    "clip": (np.clip, 3),
    "heaviside": (lambda v: np.heaviside(v, 1.0), 1),
}

_UNARY = {ast.UAdd: np.positive, ast.USub: np.negative, ast.Not: np.logical_not}

_BINARY = {
    ast.Add: np.add,
    ast.Sub: np.subtract,
    ast.Mult: np.multiply,
    ast.Div: np.divide,
    ast.Pow: np.power,
}

_COMPARE = {
    ast.Lt: np.less,
    ast.LtE: np.less_equal,
    ast.Gt: np.greater,
    ast.GtE: np.greater_equal,
    ast.Eq: np.equal,
    ast.NotEq: np.not_equal,
}

_BOOLEAN = {ast.And: np.logical_and, ast.Or: np.logical_or}

_OPERATOR_SYMBOLS = {
    ast.Mod: "%",
    ast.FloorDiv: "//",
    ast.MatMult: "@",
    ast.LShift: "<<",
    ast.RShift: ">>",
    ast.BitOr: "|",
    ast.BitAnd: "&",
    ast.BitXor: "^",
    ast.Invert: "~",
    ast.Is: "is",
    ast.IsNot: "is not",
    ast.In: "in",
    ast.NotIn: "not in",
}

_NODE_DESCRIPTIONS = {
    ast.Attribute: "attribute access",
    ast.Subscript: "subscripting",
    ast.Lambda: "lambda",
    ast.ListComp: "a comprehension",
    ast.SetComp: "a comprehension",
    ast.DictComp: "a comprehension",
    ast.GeneratorExp: "a generator expression",
    ast.NamedExpr: "assignment (:=)",
    ast.Starred: "a starred argument",
    ast.List: "a list",
    ast.Tuple: "a tuple",
    ast.Set: "a set",
    ast.Dict: "a dict",
    ast.JoinedStr: "an f-string",
}


class ExpressionError(ValueError):
    """Raised for a malformed or disallowed expression.

    ``str(err)`` is a single line, e.g.
    ``"unknown name 'y' (allowed names: x, pi, e, k1, k2)"`` or
    ``"syntax error at column 7: invalid syntax"``.
    """


@dataclass(frozen=True)
class Expression:
    """A checked expression, callable on numpy arrays.

    Instances are created by :func:`parse_expression`.

    Attributes
    ----------
    text : str
        The source text of the expression.
    names : frozenset of str
        The variables the expression actually uses (parameters are substituted
        at parse time; the constants ``pi`` and ``e`` are not included).

    Notes
    -----
    Equality also compares the private evaluator, so only the very same parse
    compares equal (two parses of one text may use different parameters).
    """

    text: str
    names: frozenset[str]
    _evaluate: _Fn = field(repr=False)

    def __call__(self, **values: float | np.ndarray) -> np.ndarray:
        """Evaluate the expression elementwise.

        Parameters
        ----------
        **values : float or numpy.ndarray
            Values of the variables. Every name in :attr:`names` must be given;
            extra names are allowed and only take part in broadcasting.

        Returns
        -------
        numpy.ndarray
            Float64 array with the broadcast shape of all arguments (a constant
            expression called with ``x=array`` gives ``np.full_like(x, value)``).
            NaN and inf are returned as they arise, without warnings.

        Raises
        ------
        ExpressionError
            If a value for a used name is missing.
        """
        missing = sorted(self.names - values.keys())
        if missing:
            raise ExpressionError(f"missing value for {', '.join(map(repr, missing))} in {self.text!r}")
        arrays = {name: np.asarray(v, dtype=np.float64) for name, v in values.items()}
        with np.errstate(all="ignore"):
            result = self._evaluate(arrays)
        shape = np.broadcast_shapes(np.shape(result), *(a.shape for a in arrays.values()))
        out = np.empty(shape, dtype=np.float64)
        out[...] = result
        return out

    def is_constant(self) -> bool:
        """Return True when the expression uses no variables.

        Returns
        -------
        bool
            ``True`` if :attr:`names` is empty.
        """
        return not self.names


def parse_expression(
    text: str | float,
    variables: Iterable[str] = ("x",),
    parameters: Mapping[str, float] | None = None,
) -> Expression:
    """Parse and check an expression.

    Parameters
    ----------
    text : str, int or float
        The expression. Numbers (but not bools) become constant expressions.
    variables : iterable of str, default ("x",)
        Names whose values are supplied when the expression is called.
    parameters : mapping of str to float, optional
        Named constants substituted at parse time.

    Returns
    -------
    Expression
        The checked, callable expression.

    Raises
    ------
    ExpressionError
        If the text is malformed, too long or too deep, or uses anything outside
        the whitelisted grammar (numbers, allowed names, ``+ - * / **``,
        comparisons, ``and``/``or``/``not``, ``a if c else b`` and calls of
        whitelisted functions with positional arguments).
    """
    variables = (variables,) if isinstance(variables, str) else tuple(variables)
    parameters = _check_names(variables, parameters or {})
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = np.float64(_to_float(text))
        return Expression(repr(text), frozenset(), lambda env: value)
    if not isinstance(text, str):
        raise ExpressionError(f"expected a string or a number, got {type(text).__name__}")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"expression too long ({len(text)} > {MAX_LENGTH} characters)")
    tree = _parse(text)
    compiler = _Compiler(variables, parameters)
    evaluate = compiler.compile(tree.body, 1)
    return Expression(text, frozenset(compiler.used), evaluate)


def _check_names(variables: tuple[str, ...], parameters: Mapping[str, float]) -> dict[str, float]:
    """Validate variable and parameter names; return the parameters as floats."""
    for name in (*variables, *parameters):
        if not isinstance(name, str) or not name.isidentifier() or name.startswith("_"):
            raise ExpressionError(f"invalid variable or parameter name {name!r}")
        if name in _CONSTANTS:
            raise ExpressionError(f"name {name!r} is reserved for a constant")
    clashes = sorted(set(variables) & set(parameters))
    if clashes:
        raise ExpressionError(f"name {clashes[0]!r} is both a variable and a parameter")
    try:
        return {name: float(value) for name, value in parameters.items()}
    except (TypeError, ValueError):
        raise ExpressionError("parameter values must be numbers") from None


def _to_float(value: float) -> float:
    try:
        return float(value)
    except OverflowError:
        raise ExpressionError(f"number too large: {value!r:.40}") from None


def _parse(text: str) -> ast.Expression:
    """Parse text in eval mode, turning every parser failure into ExpressionError.

    Line breaks count as spaces (so multi-line YAML strings work) and leading
    blanks are skipped; reported columns are 1-based positions in ``text``.
    """
    source = text.translate({ord("\n"): " ", ord("\r"): " "})
    indent = len(source) - len(source.lstrip())
    source = source.strip()
    if not source:
        raise ExpressionError("empty expression")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return ast.parse(source, mode="eval")
    except SyntaxError as err:
        message = " ".join(str(err.msg).split())
        # err.offset: None if unknown, 0 for "unexpected end of input"
        column = err.offset or (len(source) + 1 if err.offset == 0 else None)
        where = "" if column is None else f" at column {column + indent}"
        raise ExpressionError(f"syntax error{where}: {message}") from None
    except (ValueError, MemoryError, RecursionError) as err:
        raise ExpressionError(f"syntax error: {' '.join(str(err).split())}") from None


def _as_float(value: ArrayLike) -> np.ndarray:
    return np.asarray(value, dtype=np.float64)


def _not_allowed(what: str) -> ExpressionError:
    return ExpressionError(f"{what} is not allowed")


class _Compiler:
    """Check an AST against the whitelist and build the evaluation closures."""

    def __init__(self, variables: tuple[str, ...], parameters: dict[str, float]) -> None:
        self.variables = variables
        self.constants = {**parameters, **_CONSTANTS}
        self.allowed = ", ".join([*variables, *_CONSTANTS, *parameters])
        self.used: set[str] = set()

    def compile(self, node: ast.expr, depth: int) -> _Fn:
        if depth > MAX_DEPTH:
            raise ExpressionError(
                f"expression nested too deeply (more than {MAX_DEPTH} levels of operations; a chain such as "
                "a + b + c + … counts one level per operator: group its terms in parentheses)"
            )
        method: Callable[[ast.expr, int], _Fn] | None = getattr(self, f"_{type(node).__name__}", None)
        if method is None:
            what = _NODE_DESCRIPTIONS.get(type(node), f"a {type(node).__name__} expression")
            raise _not_allowed(what)
        return method(node, depth + 1)

    def _operator(self, table: Mapping[Any, Callable[..., Any]], op: ast.AST) -> Callable[..., Any]:
        if type(op) not in table:
            symbol = _OPERATOR_SYMBOLS.get(type(op), type(op).__name__)
            raise _not_allowed(f"operator {symbol!r}")
        return table[type(op)]

    def _Constant(self, node: ast.Constant, depth: int) -> _Fn:
        value = node.value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            kinds: dict[type[object], str] = {str: "a string literal", bytes: "a bytes literal"}
            raise _not_allowed(kinds.get(type(value), f"the literal {value!r}"))
        number = np.float64(_to_float(value))
        return lambda env: number

    def _Name(self, node: ast.Name, depth: int) -> _Fn:
        name = node.id
        if name.startswith("_"):
            raise _not_allowed(f"a name starting with '_' ({name!r})")
        if name in self.variables:
            self.used.add(name)
            return lambda env: env[name]
        if name in self.constants:
            value = np.float64(self.constants[name])
            return lambda env: value
        raise ExpressionError(f"unknown name {name!r} (allowed names: {self.allowed})")

    def _UnaryOp(self, node: ast.UnaryOp, depth: int) -> _Fn:
        op = self._operator(_UNARY, node.op)
        operand = self.compile(node.operand, depth)
        return lambda env: _as_float(op(operand(env)))

    def _BinOp(self, node: ast.BinOp, depth: int) -> _Fn:
        op = self._operator(_BINARY, node.op)
        left, right = self.compile(node.left, depth), self.compile(node.right, depth)
        return lambda env: op(left(env), right(env))

    def _BoolOp(self, node: ast.BoolOp, depth: int) -> _Fn:
        op = self._operator(_BOOLEAN, node.op)
        operands = [self.compile(value, depth) for value in node.values]

        def evaluate(env: _Env) -> np.ndarray:
            result = operands[0](env)
            for operand in operands[1:]:
                result = op(result, operand(env))
            return _as_float(result)

        return evaluate

    def _Compare(self, node: ast.Compare, depth: int) -> _Fn:
        ops = [self._operator(_COMPARE, op) for op in node.ops]
        operands = [self.compile(value, depth) for value in (node.left, *node.comparators)]

        def evaluate(env: _Env) -> np.ndarray:
            values = [operand(env) for operand in operands]
            result = np.bool_(True)
            for op, left, right in zip(ops, values, values[1:]):
                result = np.logical_and(result, op(left, right))
            return _as_float(result)

        return evaluate

    def _IfExp(self, node: ast.IfExp, depth: int) -> _Fn:
        test = self.compile(node.test, depth)
        body, orelse = self.compile(node.body, depth), self.compile(node.orelse, depth)
        return lambda env: np.where(test(env), body(env), orelse(env))

    def _Call(self, node: ast.Call, depth: int) -> _Fn:
        if not isinstance(node.func, ast.Name):
            self.compile(node.func, depth)  # reports e.g. attribute access or lambdas
            raise _not_allowed("calling anything but a whitelisted function")
        name = node.func.id
        if name not in _FUNCTIONS:
            allowed = ", ".join(_FUNCTIONS)
            raise ExpressionError(f"calling {name!r} is not allowed (allowed functions: {allowed})")
        if node.keywords:
            raise _not_allowed("a keyword argument")
        function, arity = _FUNCTIONS[name]
        args = [self.compile(arg, depth) for arg in node.args]
        if len(args) != arity:
            plural = "s" * (arity > 1)
            raise ExpressionError(f"{name}() takes {arity} argument{plural} ({len(args)} given)")
        return lambda env: function(*(arg(env) for arg in args))
