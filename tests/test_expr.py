"""Tests for popocp.expr: safe, vectorised evaluation of spec expressions."""

from __future__ import annotations

import dataclasses
import operator
import warnings

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from popocp.spec.expressions import Expression, ExpressionError, parse_expression

X = np.linspace(0.0, 5.0, 1001)


def assert_same(actual: np.ndarray, expected: np.ndarray) -> None:
    """Check dtype, shape and values (to a few ulp) of an evaluation result."""
    assert isinstance(actual, np.ndarray)
    assert actual.dtype == np.float64
    assert actual.shape == np.shape(expected)
    np.testing.assert_allclose(actual, expected, rtol=1e-14, atol=0)


def indicator(mask: np.ndarray) -> np.ndarray:
    return mask.astype(np.float64)


# --- the expressions of the paper -------------------------------------------


@pytest.mark.parametrize(("center", "lo", "hi"), [(2.5, 2, 3), (1.0, 0.5, 1.5)])
def test_truncated_gaussian(center: float, lo: float, hi: float) -> None:
    text = f"exp(-(x-{center})**2/0.02)/sqrt(0.02*pi) if {lo} < x < {hi} else 0"
    expr = parse_expression(text)
    expected = np.where(
        (lo < X) & (X < hi),
        np.exp(-((X - center) ** 2) / 0.02) / np.sqrt(0.02 * np.pi),
        0.0,
    )
    assert expr.names == {"x"}
    assert not expr.is_constant()
    assert_same(expr(x=X), expected)
    assert expr(x=X).max() > 1.0  # the peak is actually inside the grid


def test_where_velocity() -> None:
    expr = parse_expression("where(abs(x - 1) < 0.5, 0, 0.3)")
    assert_same(expr(x=X), np.where(np.abs(X - 1) < 0.5, 0.0, 0.3))


# --- names, parameters and constants ----------------------------------------


def test_parameter_substitution() -> None:
    expr = parse_expression("-k1", parameters={"k1": 0.5, "k2": 2})
    assert expr.names == frozenset()
    assert expr.is_constant()
    assert_same(expr(x=X), np.full_like(X, -0.5))

    expr = parse_expression("k1 * x + k2", parameters={"k1": 0.5, "k2": 2})
    assert expr.names == {"x"}
    assert_same(expr(x=X), 0.5 * X + 2.0)


def test_constants() -> None:
    assert_same(parse_expression("pi")(x=X), np.full_like(X, np.pi))
    assert_same(parse_expression("e ** x")(x=X), np.e**X)
    assert parse_expression("2 * pi * e").names == frozenset()


def test_several_variables() -> None:
    x, y = np.meshgrid(np.linspace(0, 1, 4), np.linspace(0, 2, 3))
    expr = parse_expression("x * y - y", variables=("x", "y"))
    assert expr.names == {"x", "y"}
    assert_same(expr(x=x, y=y), x * y - y)
    assert parse_expression("y", variables=["x", "y"]).names == {"y"}
    assert parse_expression("x", variables="x").names == {"x"}


def test_missing_name() -> None:
    expr = parse_expression("x + 1")
    with pytest.raises(ExpressionError, match="missing value for 'x'"):
        expr(y=X)


@pytest.mark.parametrize(
    ("variables", "parameters", "message"),
    [
        (("x",), {"x": 1.0}, "both a variable and a parameter"),
        (("x",), {"pi": 3.0}, "reserved"),
        (("e",), {}, "reserved"),
        (("_x",), {}, "invalid"),
        (("x y",), {}, "invalid"),
        (("x",), {"k": "big"}, "must be numbers"),
    ],
)
def test_bad_names_and_parameters(variables: tuple[str, ...], parameters: dict, message: str) -> None:
    with pytest.raises(ExpressionError, match=message):
        parse_expression("1", variables, parameters)


# --- operators and functions ------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("-x**2", -(X**2)),
        ("+x - -x", X + X),
        ("2**-1 * x", 0.5 * X),
        ("(x + 1) / (x + 2) * 3", (X + 1) / (X + 2) * 3),
        ("1 < x <= 3", indicator((X > 1) & (X <= 3))),
        ("4 > x >= 2 > 1", indicator((X < 4) & (X >= 2))),
        ("x == 2", indicator(X == 2)),
        ("x != 2", indicator(X != 2)),
        ("x < 1 or x > 4", indicator((X < 1) | (X > 4))),
        ("not x < 1 and x < 2", indicator((X >= 1) & (X < 2))),
        ("not x", indicator(X == 0)),
        ("(x > 1) - (x > 2)", indicator((X > 1) & (X <= 2))),
        ("1 if x < 1 else 2 if x < 2 else 3", np.select([X < 1, X < 2], [1, 2], 3)),
        ("where(x > 2, x, -x)", np.where(X > 2, X, -X)),
        ("clip(x, 1, 2.5)", np.clip(X, 1, 2.5)),
        ("min(x, 2)", np.minimum(X, 2)),
        ("max(x, 2 * x - 3)", np.maximum(X, 2 * X - 3)),
        ("heaviside(x - 2)", indicator(X >= 2)),
        ("log(x + 1)", np.log(X + 1)),
        ("sin(x) + cos(x) + tan(x / 4)", np.sin(X) + np.cos(X) + np.tan(X / 4)),
        ("tanh(x) * atan(x) - arctan(x)", np.tanh(X) * np.arctan(X) - np.arctan(X)),
        ("sign(x - 2) + abs(x - 2)", np.sign(X - 2) + np.abs(X - 2)),
        ("floor(x * 1.5) + ceil(x / 3)", np.floor(X * 1.5) + np.ceil(X / 3)),
    ],
)
def test_operators_and_functions(text: str, expected: np.ndarray) -> None:
    assert_same(parse_expression(text)(x=X), expected)


def test_heaviside_at_zero() -> None:
    values = np.array([-1.0, -0.0, 0.0, 2.0])
    assert_same(parse_expression("heaviside(x)")(x=values), [0.0, 1.0, 1.0, 1.0])


def test_nonfinite_results_without_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert parse_expression("1 / 0")() == np.inf
        assert parse_expression("10 ** 400")() == np.inf
        assert np.isnan(parse_expression("sqrt(-1)")())
        assert parse_expression("log(x)")(x=0.0) == -np.inf
        assert parse_expression("1e400")() == np.inf


# --- constant expressions and broadcasting ----------------------------------


@pytest.mark.parametrize(("text", "value"), [("0", 0.0), ("2.5", 2.5), (3, 3.0), (2.5, 2.5), (0, 0.0)])
def test_constant_broadcasting(text: str | float, value: float) -> None:
    expr = parse_expression(text)
    assert expr.is_constant()
    assert expr.text == str(text)
    assert_same(expr(x=X), np.full_like(X, value))
    assert_same(expr(x=X.reshape(7, 143)), np.full((7, 143), value))
    assert_same(expr(), np.array(value))


def test_broadcast_against_all_arguments() -> None:
    x, y = np.arange(3.0)[:, None], np.arange(4.0)[None, :]
    assert_same(parse_expression("x")(x=x, y=y), np.broadcast_to(x, (3, 4)))
    assert_same(parse_expression("2 * x")(x=1), np.array(2.0))
    assert_same(parse_expression("x")(x=[1, 2]), np.array([1.0, 2.0]))


def test_bool_is_not_a_number() -> None:
    with pytest.raises(ExpressionError, match="bool"):
        parse_expression(True)
    with pytest.raises(ExpressionError, match="NoneType"):
        parse_expression(None)  # type: ignore[arg-type]


def test_expression_is_frozen() -> None:
    expr = parse_expression("x")
    assert isinstance(expr, Expression)
    with pytest.raises(dataclasses.FrozenInstanceError):
        expr.text = "y"  # type: ignore[misc]


# --- rejected input ---------------------------------------------------------

MALICIOUS = [
    "__import__('os')",
    "x.__class__",
    "(lambda: 1)()",
    "[x for x in y]",
    "open('f')",
    "'a'",
    "x[0]",
    "f(x=1)",
    "y",
    "exp(1,2)",
    "1 +",
    "True",
    "None",
    "...",
    "1j",
    "b'a'",
    "f'{x}'",
    "_x",
    "exp.__globals__",
    "x.real()",
    "(1)(2)",
    "exp(x=1)",
    "exp(*[x])",
    "exp(**{})",
    "max(x)",
    "clip(x, 1)",
    "(x := 1)",
    "(x for x in y)",
    "{1: 2}",
    "{x}",
    "(x, 1)",
    "x % 2",
    "x // 2",
    "x @ x",
    "x & 1",
    "~x",
    "x is x",
    "x in x",
    "x if x",
    "",
    "   ",
    "\x00",
    "1" * 400,
    "x" * 2001,
    "-" * 60 + "x",
    "+".join(["x"] * 60),
    "(" * 300 + "x" + ")" * 300,
]


@pytest.mark.parametrize("text", MALICIOUS)
def test_rejected(text: str) -> None:
    with pytest.raises(ExpressionError) as info:
        parse_expression(text)
    message = str(info.value)
    assert message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("y", "unknown name 'y' (allowed names: x, pi, e, k1, k2)"),
        ("1 +", "syntax error at column 4: invalid syntax"),
        ("  x y", "syntax error at column 5: invalid syntax"),
        ("exp(1,2)", "exp() takes 1 argument (2 given)"),
        ("where(x, 1)", "where() takes 3 arguments (2 given)"),
        ("x.__class__", "attribute access is not allowed"),
        ("open('f')", "calling 'open' is not allowed (allowed functions: exp, "),
        ("__import__('os')", "calling '__import__' is not allowed"),
        ("_x + 1", "a name starting with '_' ('_x') is not allowed"),
        ("'a'", "a string literal is not allowed"),
        ("True", "the literal True is not allowed"),
        ("x % 2", "operator '%' is not allowed"),
        ("x[0]", "subscripting is not allowed"),
        ("(lambda: 1)()", "lambda is not allowed"),
        ("exp(x=1)", "a keyword argument is not allowed"),
        ("x" * 2001, "expression too long"),
        ("-" * 60 + "x", "expression nested too deeply"),
        # a flat chain nests one level per operator, which the message now says
        ("+".join(["x"] * 60), "expression nested too deeply (more than 50 levels of operations; a chain such as"),
    ],
)
def test_error_messages(text: str, message: str) -> None:
    with pytest.raises(ExpressionError) as info:
        parse_expression(text, parameters={"k1": 1.0, "k2": 2.0})
    assert str(info.value).startswith(message)


def test_a_long_chain_grouped_in_parentheses_is_accepted() -> None:
    """What the message advises: 60 terms in ten groups of six nest a dozen levels deep, not sixty."""
    grouped = "+".join(["(" + "+".join(["x"] * 6) + ")"] * 10)
    assert_same(parse_expression(grouped)(x=X), 60 * X)


def test_multiline_text_is_accepted() -> None:
    assert_same(parse_expression("x +\n  1\r\n")(x=X), X + 1)


# --- property-based tests ---------------------------------------------------

EXPRESSION_CHARS = "x()+-*/<>=!. ,0123456789eEjpiabcdfghlmnoqrstuvwy_[]'\"\n:"


def check_text(text: str) -> None:
    try:
        expr = parse_expression(text, parameters={"k1": 0.5})
    except ExpressionError as err:
        assert "\n" not in str(err)
        return
    assert expr.names <= {"x"}
    result = expr(x=X[:7])
    assert result.shape == (7,)
    assert result.dtype == np.float64


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=60))
def test_random_text_only_raises_expression_error(text: str) -> None:
    check_text(text)


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=EXPRESSION_CHARS, max_size=40))
def test_random_expression_like_text(text: str) -> None:
    check_text(text)


# A tiny expression language of our own, rendered to text and evaluated
# independently of popocp.expr.
LEAVES = st.one_of(
    st.just(("x",)),
    st.tuples(st.just("num"), st.floats(-1e6, 1e6, allow_nan=False)),
    st.tuples(st.just("num"), st.integers(-100, 100)),
)
BINARY = {
    "+": operator.add,
    "-": operator.sub,
    "*": operator.mul,
    "/": operator.truediv,
}
COMPARE = {"<": operator.lt, "<=": operator.le, ">": operator.gt, "==": operator.eq}


def extend(children: st.SearchStrategy) -> st.SearchStrategy:
    return st.one_of(
        st.tuples(st.sampled_from(sorted(BINARY)), children, children),
        st.tuples(st.sampled_from(sorted(COMPARE)), children, children),
        st.tuples(st.sampled_from(["neg", "pos"]), children),
        st.tuples(st.sampled_from(["min", "max"]), children, children),
        st.tuples(st.just("if"), children, children, children),
    )


TREES = st.recursive(LEAVES, extend, max_leaves=12)


def render(tree: tuple) -> str:
    kind, *args = tree
    if kind == "x":
        return "x"
    if kind == "num":
        return f"({args[0]!r})"
    parts = [render(arg) for arg in args]
    if kind in BINARY or kind in COMPARE:
        return f"({parts[0]} {kind} {parts[1]})"
    if kind == "neg":
        return f"(-{parts[0]})"
    if kind == "pos":
        return f"(+{parts[0]})"
    if kind == "if":
        return f"({parts[1]} if {parts[0]} else {parts[2]})"
    return f"{kind}({parts[0]}, {parts[1]})"


def reference(tree: tuple, x: np.ndarray) -> np.ndarray:
    kind, *args = tree
    if kind == "x":
        return x
    if kind == "num":
        return np.float64(args[0])
    values = [reference(arg, x) for arg in args]
    if kind in BINARY:
        return BINARY[kind](*values)
    if kind in COMPARE:
        return COMPARE[kind](*values).astype(np.float64)
    if kind == "neg":
        return -values[0]
    if kind == "pos":
        return values[0]
    if kind == "if":
        return np.where(values[0] != 0, values[1], values[2])
    return {"min": np.minimum, "max": np.maximum}[kind](*values)


def uses_x(tree: tuple) -> bool:
    return tree[0] == "x" or any(isinstance(a, tuple) and uses_x(a) for a in tree[1:])


def depth(tree: tuple) -> int:
    return 1 + max((depth(a) for a in tree[1:] if isinstance(a, tuple)), default=0)


@settings(max_examples=300, deadline=None)
@given(TREES)
def test_random_arithmetic_matches_reference(tree: tuple) -> None:
    assume(depth(tree) <= 15)
    x = np.linspace(-3.0, 3.0, 13)
    expr = parse_expression(render(tree))
    assert expr.names == ({"x"} if uses_x(tree) else frozenset())
    with np.errstate(all="ignore"):
        expected = np.broadcast_to(reference(tree, x), x.shape)
    result = expr(x=x)
    assert result.shape == x.shape
    np.testing.assert_array_equal(result, expected)
