"""The expression grammar of parameter files: parsing, evaluation, rejection."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lionmpc.params.expressions import (
    FUNCTIONS,
    Expression,
    ExpressionError,
    evaluate,
    format_tree,
    parse,
)

VARS = ("c", "T")


# ----- known values: precedence and associativity as in Python -----------------------------
@pytest.mark.parametrize(("text", "value"), [
    ("2**3**2", 512.0),  # ** is right-associative
    ("-2**2", -4.0),  # unary minus binds looser than **
    ("1 - 2 - 3", -4.0),
    ("8 / 4 / 2", 1.0),
    ("2 * (3 + 4)", 14.0),
    ("+3 - -2", 5.0),
    ("exp(log(5))", 5.0),
    ("sqrt(16) + abs(-3)", 7.0),
    ("2.5e-3 * 4e3", 10.0),
    ("c * T - x", 1000.0 * 300.0 - 1000.0),  # x is the first variable
])
def test_known_values(text: str, value: float) -> None:
    e = Expression(text, VARS)
    assert e(1000.0, 300.0) == pytest.approx(value, rel=1e-15)


def test_casadi_and_numpy_evaluation_agree() -> None:
    e = Expression("0.601 - 7.5894e-3 * sqrt(c) + 3.1e-5 * (2.5 - 0.0052 * T) * c**1.5", VARS)
    c = ca.SX.sym("c")
    f = ca.Function("f", [c], [e(c, 298.15)])
    grid = np.linspace(100.0, 3000.0, 7)
    np.testing.assert_allclose([float(f(v)) for v in grid], e(grid, 298.15), rtol=1e-14)
    # the derivative is CasADi's: compare with the analytical one
    g = ca.Function("g", [c], [ca.jacobian(e(c, 298.15), c)])
    v = 1200.0
    exact = -7.5894e-3 * 0.5 / math.sqrt(v) + 3.1e-5 * (2.5 - 0.0052 * 298.15) * 1.5 * v**0.5
    assert float(g(v)) == pytest.approx(exact, rel=1e-12)


def test_floating_point_errors_give_inf_or_nan_not_exceptions() -> None:
    assert Expression("1 / (c - c)", VARS)(1.0, 1.0) == math.inf
    assert math.isnan(Expression("(-c)**0.5", VARS)(1.0, 1.0))
    assert Expression("10.0**10**10", VARS)(1.0, 1.0) == math.inf
    assert math.isnan(Expression("log(-c)", VARS)(1.0, 1.0))


# ----- rejection ---------------------------------------------------------------------------
@pytest.mark.parametrize(("text", "match"), [
    ("__import__('os')", "__import__ at column 1 is not an allowed function"),
    ("c.real", "Attribute at column 1 is not allowed"),
    ("c[0]", "Subscript"),
    ("lambda: 1", "Lambda"),
    ("c if T else 1", "IfExp"),
    ("c < T", "Compare"),
    ("c // 2", "FloorDiv at column 1 is not allowed"),
    ("c % 2", "Mod"),
    ("~c", "Invert"),
    ("exp(c, T)", r"exp\(\) at column 1 takes exactly one argument"),
    ("exp(x=c)", "takes exactly one argument"),
    ("exp(*c)", "takes exactly one argument"),
    ("True + c", "True at column 1 is not a real number"),
    ("'a'", "is not a real number"),
    ("1j * c", "is not a real number"),
    ("theta + c", "unknown name 'theta' at column 1"),
    ("exp + c", r"functions are called: exp\(\.\.\.\)"),
    ("c +", "syntax error"),
    ("", "empty expression"),
    ("c\n+1", "on one line"),
    ("12345678901234567890 * c", "too large"),
    ("(" * 80 + "c" + ")" * 80 + "+" + "-" * 80 + "c", "nested deeper|cannot parse"),
    ("c" + " + c" * 2000, "longer than"),
])
def test_rejected(text: str, match: str) -> None:
    with pytest.raises(ExpressionError, match=match):
        Expression(text, VARS)


def test_variables_must_be_identifiers() -> None:
    with pytest.raises(ExpressionError, match="identifiers"):
        Expression("c", ("c d",))
    with pytest.raises(ExpressionError, match="must be a string"):
        parse(1.0, VARS)  # type: ignore[arg-type]


# ----- hypothesis: random trees -------------------------------------------------------------
_numbers = st.floats(min_value=0.0, max_value=1e6, allow_nan=False) | st.integers(0, 1000).map(
    float)
_leaves = _numbers.map(lambda v: ("num", v)) | st.sampled_from(("c", "T", "x")).map(
    lambda v: ("var", v))


def _extend(children: st.SearchStrategy) -> st.SearchStrategy:
    return (
        st.tuples(st.sampled_from(("neg", "pos")), children)
        | st.tuples(st.just("bin"), st.sampled_from(("+", "-", "*", "/", "**")), children,
                    children)
        | st.tuples(st.just("call"), st.sampled_from(sorted(FUNCTIONS)), children)
    )


trees = st.recursive(_leaves, _extend, max_leaves=12)


@settings(max_examples=300, deadline=None)
@given(trees)
def test_format_then_parse_is_identity(tree) -> None:
    assert parse(format_tree(tree), VARS) == tree


_NUMPY_NAMES = {"exp": np.exp, "log": np.log, "log10": np.log10, "sqrt": np.sqrt,
                "sin": np.sin, "cos": np.cos, "tan": np.tan, "sinh": np.sinh,
                "cosh": np.cosh, "tanh": np.tanh, "asinh": np.arcsinh, "atan": np.arctan,
                "abs": np.abs}


@settings(max_examples=150, deadline=None)
@given(trees, st.floats(1.0, 4000.0), st.floats(230.0, 350.0))
def test_evaluation_matches_python_evaluation_of_the_same_text(tree, c, T) -> None:
    """Independent reference: Python itself evaluating the (whitelisted, generated) text
    with NumPy float64 values and NumPy functions, so both follow IEEE rules; the results
    must agree bit for bit (nan matching nan)."""
    text = format_tree(tree)
    env = {"c": np.float64(c), "T": np.float64(T), "x": np.float64(c), **_NUMPY_NAMES}
    with np.errstate(all="ignore"):
        try:
            raw = eval(text, {"__builtins__": {}}, env)  # test-only reference
        except (OverflowError, ZeroDivisionError):
            assume(False)
    # Python's float ** gives a complex number where IEEE (and the grammar) gives nan
    ref = math.nan if isinstance(raw, complex) else float(raw)
    got = Expression(text, VARS)(c, T)
    assert isinstance(got, float)
    assert (math.isnan(ref) and math.isnan(got)) or got == ref


def _subtrees(tree):
    yield tree
    for part in tree[1:]:
        if isinstance(part, tuple):
            yield from _subtrees(part)


@settings(max_examples=200, deadline=None)
@given(trees)
def test_casadi_graph_evaluates_like_floats(tree) -> None:
    """Where every intermediate value is finite (CasADi simplifies its graph, so it may
    resolve inf/nan differently), the SX graph's value equals the float evaluation."""
    env = {"c": 1.5, "T": 298.0, "x": 1.5}
    vals = [evaluate(t, env) for t in _subtrees(tree)]
    assume(all(math.isfinite(v) and abs(v) < 1e200 for v in vals))
    e = Expression(format_tree(tree), VARS)
    c = ca.SX.sym("c")
    f = ca.Function("f", [c], [e(c, 298.0)])
    # CasADi and libm may differ in the last bits of pow/exp chains
    assert float(f(1.5)) == pytest.approx(vals[0], rel=1e-9, abs=1e-300)


@settings(max_examples=500, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("cTx0123456789.e+-*/() ,_abqlogexpsrt[]'\"=<")),
               max_size=40))
def test_arbitrary_text_is_parsed_or_rejected_cleanly(text: str) -> None:
    try:
        tree = parse(text, VARS)
    except ExpressionError as err:
        assert "\n" not in str(err)
        return
    with np.errstate(all="ignore"):
        evaluate(tree, {"c": 1.0, "T": 300.0, "x": 1.0})
