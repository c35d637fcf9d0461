"""PyBaMM expression trees <-> the expression grammar of lionmpc parameter sets."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from lionmpc.params.expressions import Tree, python_op
from lionmpc.params.functions import CellFunction
from lionmpc.params.pybamm._common import _pybamm
from lionmpc.params.tables import Table1D

_FUNCTION_NODES = {
    "Exp": "exp", "Log": "log", "Sqrt": "sqrt", "Sin": "sin", "Cos": "cos",
    "Sinh": "sinh", "Cosh": "cosh", "Tanh": "tanh", "Arcsinh": "asinh", "Arctan": "atan",
}
_BINARY_NODES = {"Addition": "+", "Subtraction": "-", "Multiplication": "*",
                 "Division": "/", "Power": "**"}


class UnsupportedNode(ValueError):
    """A PyBaMM expression node our grammar has no counterpart for."""


# ----- PyBaMM expression trees -> our grammar ----------------------------------------------
def _number_text(v: float) -> str:
    if not math.isfinite(v):
        raise UnsupportedNode(f"non-finite number {v!r}")
    return repr(float(v)) if v >= 0 else f"(-{float(-v)!r})"


def symbol_to_text(sym: Any, names: dict[str, str]) -> str:
    """Text in our grammar of a PyBaMM expression tree.

    ``names`` maps the ``pybamm.InputParameter`` names of the tree to our variable
    names. :class:`UnsupportedNode` for a node without a counterpart.
    """
    pybamm = _pybamm()
    if isinstance(sym, int | float | np.floating | np.integer):
        return _number_text(float(sym))
    if isinstance(sym, pybamm.Scalar):  # Constant (F, R) is a Scalar
        return _number_text(float(sym.value))
    if isinstance(sym, pybamm.InputParameter):
        if sym.name not in names:
            raise UnsupportedNode(f"input {sym.name!r}")
        return names[sym.name]
    kind = type(sym).__name__
    if kind in _BINARY_NODES and type(sym).__module__.startswith("pybamm"):
        a, b = (symbol_to_text(c, names) for c in sym.children)
        return f"({a} {_BINARY_NODES[kind]} {b})"
    if kind == "Negate":
        return f"(-{symbol_to_text(sym.children[0], names)})"
    if kind == "AbsoluteValue":
        return f"abs({symbol_to_text(sym.children[0], names)})"
    if kind in _FUNCTION_NODES and isinstance(sym, pybamm.SpecificFunction):
        return f"{_FUNCTION_NODES[kind]}({symbol_to_text(sym.children[0], names)})"
    raise UnsupportedNode(f"{kind} ({sym.name!r})")


def _pybamm_functions() -> dict[str, Callable[[Any], Any]]:
    pybamm = _pybamm()
    return {"exp": pybamm.exp, "log": pybamm.log, "log10": pybamm.log10,
            "sqrt": pybamm.sqrt, "sin": pybamm.sin, "cos": pybamm.cos,
            "tan": lambda v: pybamm.sin(v) / pybamm.cos(v), "sinh": pybamm.sinh,
            "cosh": pybamm.cosh, "tanh": pybamm.tanh, "asinh": pybamm.arcsinh,
            "atan": pybamm.arctan, "abs": pybamm.AbsoluteValue}


def _tree_to_pybamm(tree: Tree, env: dict[str, Any], funs: dict[str, Callable]) -> Any:
    kind = tree[0]
    if kind == "num":
        return tree[1]
    if kind == "var":
        return env[tree[1]]
    if kind == "neg":
        return -_tree_to_pybamm(tree[1], env, funs)
    if kind == "pos":
        return _tree_to_pybamm(tree[1], env, funs)
    if kind == "bin":
        return python_op(tree[1], _tree_to_pybamm(tree[2], env, funs),
                         _tree_to_pybamm(tree[3], env, funs))
    return funs[tree[1]](_tree_to_pybamm(tree[2], env, funs))


def function_to_pybamm(fun: CellFunction, name: str) -> Callable[..., Any]:
    """A Python function of PyBaMM symbols evaluating one of our cell functions
    (an :class:`Expression` exactly; a :class:`Table1D` as a ``pybamm.Interpolant``
    with cubic interpolation, linear extrapolation being PyBaMM's own)."""
    pybamm = _pybamm()
    if isinstance(fun, Table1D):
        x = np.asarray(fun.x)
        y = np.asarray(fun.y)

        def table(v: Any, *ignored: Any) -> Any:
            return pybamm.Interpolant(x, y, v, name=name, interpolator="cubic")
        return table
    funs = _pybamm_functions()

    def f(*args: Any) -> Any:
        env = dict(zip(fun.variables, args, strict=True))
        env["x"] = args[0]
        return _tree_to_pybamm(fun.tree, env, funs)
    return f
