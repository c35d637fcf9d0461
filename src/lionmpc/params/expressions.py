"""Safe expressions of a parameter file that become CasADi (or NumPy) expressions.

Grammar [decision]: a Python-syntax arithmetic expression, parsed with :func:`ast.parse`
and accepted only if every node is on a whitelist; it is then evaluated by our own
tree walker (never ``eval``):

* numbers (decimal or exponent notation; ``True``/``False``, complex numbers and strings
  are rejected), all evaluated as Python ``float``;
* the function's named variables (e.g. ``theta`` and ``T`` for an open-circuit
  potential, ``c`` and ``T`` for an electrolyte property) and ``x``, an alias of the
  first variable (BPX writes its functions in ``x``);
* binary ``+ - * / **``, unary ``-`` and ``+``, parentheses;
* calls of one argument to :data:`FUNCTIONS`: ``exp log log10 sqrt sin cos tan sinh
  cosh tanh asinh atan abs``.

Anything else (attributes, subscripts, comparisons, lambdas, keyword arguments, other
names) is an :class:`ExpressionError` naming the construct and its column. Text is
limited to :data:`MAX_LENGTH` characters and :data:`MAX_DEPTH` levels of nesting.

Evaluation mirrors Python's own operators, so an expression evaluates bit-identically to
the same formula written in Python: on CasADi arguments the operators build the same
``SX``/``MX`` graph; on floats or NumPy arrays the NumPy functions are used, with
floating-point errors giving ``inf``/``nan`` instead of exceptions (the parameter-set
validation then reports them).

An :class:`Expression` keeps its source text: saving writes the text as it was read, so
files round-trip exactly. :func:`format_tree` writes a parsed tree back as fully
parenthesised text (used to test the parser: ``parse(format(tree)) == tree``).
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

MAX_LENGTH = 5000
MAX_DEPTH = 60

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


def _dispatch(cas: Callable[[Any], Any], num: Callable[[Any], Any]) -> Callable[[Any], Any]:
    def f(v: Any) -> Any:
        if isinstance(v, _CASADI_TYPES):
            return cas(v)
        with np.errstate(all="ignore"):
            out = num(v)
        return float(out) if isinstance(v, float) else out
    return f


#: Functions of the grammar (one argument each): name -> evaluator.
FUNCTIONS: dict[str, Callable[[Any], Any]] = {
    "exp": _dispatch(ca.exp, np.exp),
    "log": _dispatch(ca.log, np.log),
    "log10": _dispatch(ca.log10, np.log10),
    "sqrt": _dispatch(ca.sqrt, np.sqrt),
    "sin": _dispatch(ca.sin, np.sin),
    "cos": _dispatch(ca.cos, np.cos),
    "tan": _dispatch(ca.tan, np.tan),
    "sinh": _dispatch(ca.sinh, np.sinh),
    "cosh": _dispatch(ca.cosh, np.cosh),
    "tanh": _dispatch(ca.tanh, np.tanh),
    "asinh": _dispatch(ca.asinh, np.arcsinh),
    "atan": _dispatch(ca.atan, np.arctan),
    "abs": _dispatch(ca.fabs, np.abs),
}

_BINOPS: dict[type, str] = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/",
                            ast.Pow: "**"}

#: Parsed tree: ``("num", float)``, ``("var", name)``, ``("neg", t)``, ``("pos", t)``,
#: ``("bin", op, left, right)``, ``("call", name, arg)``.
Tree = tuple[Any, ...]


class ExpressionError(ValueError):
    """An expression that is not in the grammar (the message names the problem)."""


def python_op(op: str, a: Any, b: Any) -> Any:
    """``a op b`` for a binary operator of the grammar (``+ - * / **``), with the
    operands' own arithmetic (NumPy, CasADi, PyBaMM symbols)."""
    if op == "+":
        return a + b
    if op == "-":
        return a - b
    if op == "*":
        return a * b
    if op == "/":
        return a / b
    return a**b


def _binop(op: str, a: Any, b: Any) -> Any:
    if isinstance(a, _CASADI_TYPES) or isinstance(b, _CASADI_TYPES):
        return python_op(op, a, b)
    both_float = isinstance(a, float) and isinstance(b, float)
    # NumPy float64 arithmetic is IEEE like Python's, but gives inf/nan where Python
    # raises (1/0, overflow) or returns a complex number ((-1)**0.5)
    with np.errstate(all="ignore"):
        out = python_op(op, np.float64(a) if both_float else a, b)
    return float(out) if both_float else out


def _convert(node: ast.AST, variables: tuple[str, ...], depth: int) -> Tree:
    if depth > MAX_DEPTH:
        raise ExpressionError(f"nested deeper than {MAX_DEPTH} levels")
    col = getattr(node, "col_offset", 0) + 1
    if isinstance(node, ast.Constant):
        v = node.value
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ExpressionError(f"{v!r} at column {col} is not a real number")
        if isinstance(v, int) and abs(v) > 2**53:
            raise ExpressionError(f"integer {v} at column {col} is too large to be exact "
                                  "as a float")
        return ("num", float(v))
    if isinstance(node, ast.Name):
        if node.id in variables or (node.id == "x" and variables):
            return ("var", node.id)
        hint = f"; functions are called: {node.id}(...)" if node.id in FUNCTIONS else ""
        raise ExpressionError(f"unknown name {node.id!r} at column {col} (variables: "
                              f"{', '.join(variables)}, or x for {variables[0]}){hint}")
    if isinstance(node, ast.UnaryOp):
        if isinstance(node.op, ast.USub):
            return ("neg", _convert(node.operand, variables, depth + 1))
        if isinstance(node.op, ast.UAdd):
            return ("pos", _convert(node.operand, variables, depth + 1))
        raise ExpressionError(f"operator {type(node.op).__name__} at column {col} is not "
                              "allowed (only unary - and +)")
    if isinstance(node, ast.BinOp):
        op = _BINOPS.get(type(node.op))
        if op is None:
            raise ExpressionError(f"operator {type(node.op).__name__} at column {col} is not "
                                  "allowed (only + - * / **)")
        return ("bin", op, _convert(node.left, variables, depth + 1),
                _convert(node.right, variables, depth + 1))
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            what = node.func.id if isinstance(node.func, ast.Name) else "this call"
            raise ExpressionError(f"{what!s} at column {col} is not an allowed function "
                                  f"({', '.join(FUNCTIONS)})")
        if node.keywords or len(node.args) != 1 or isinstance(node.args[0], ast.Starred):
            raise ExpressionError(f"{node.func.id}() at column {col} takes exactly one "
                                  "argument")
        return ("call", node.func.id, _convert(node.args[0], variables, depth + 1))
    raise ExpressionError(f"{type(node).__name__} at column {col} is not allowed in an "
                          "expression (numbers, variables, + - * / **, and functions)")


def parse(text: str, variables: tuple[str, ...]) -> Tree:
    """Parse ``text`` into a :data:`Tree` over ``variables``; :class:`ExpressionError`
    if it is not in the grammar."""
    if not isinstance(text, str):
        raise ExpressionError(f"an expression must be a string, got {type(text).__name__}")
    if not text.strip():
        raise ExpressionError("empty expression")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"longer than {MAX_LENGTH} characters ({len(text)})")
    if "\n" in text or "\r" in text:
        raise ExpressionError("an expression must be on one line")
    try:
        node = ast.parse(text.strip(), mode="eval")
    except SyntaxError as err:
        raise ExpressionError(f"syntax error at column {err.offset}: {err.msg}") from None
    except (RecursionError, MemoryError, ValueError) as err:
        raise ExpressionError(f"cannot parse ({type(err).__name__})") from None
    return _convert(node.body, variables, 0)


def evaluate(tree: Tree, env: dict[str, Any]) -> Any:
    """Evaluate a parsed tree with the variable values in ``env``."""
    kind = tree[0]
    if kind == "num":
        return tree[1]
    if kind == "var":
        return env[tree[1]]
    if kind == "neg":
        v = evaluate(tree[1], env)
        return -v
    if kind == "pos":
        return evaluate(tree[1], env)
    if kind == "bin":
        return _binop(tree[1], evaluate(tree[2], env), evaluate(tree[3], env))
    return FUNCTIONS[tree[1]](evaluate(tree[2], env))


def format_tree(tree: Tree) -> str:
    """Fully parenthesised text of a tree; ``parse(format_tree(t), vars) == t``."""
    kind = tree[0]
    if kind == "num":
        v = tree[1]
        if not (math.isfinite(v) and v >= 0):
            raise ExpressionError(f"number {v!r} has no literal (finite and >= 0 only; "
                                  "negatives are written with unary minus)")
        return repr(float(v))
    if kind == "var":
        return tree[1]
    if kind in ("neg", "pos"):
        return f"({'-' if kind == 'neg' else '+'}{format_tree(tree[1])})"
    if kind == "bin":
        return f"({format_tree(tree[2])} {tree[1]} {format_tree(tree[3])})"
    return f"{tree[1]}({format_tree(tree[2])})"


@dataclass(frozen=True)
class Expression:
    """A function given as text in the grammar of this module.

    Attributes:
        text: the source text (kept as read; it is what is saved).
        variables: names of the arguments, in call order (e.g. ``("theta", "T")``);
            ``x`` is accepted in the text as the first of them.

    Calling it with positional values (CasADi, float or NumPy) in ``variables`` order
    returns the expression's value of the same kind.
    """

    text: str
    variables: tuple[str, ...]
    tree: Tree = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.variables or not all(isinstance(v, str) and v.isidentifier()
                                         for v in self.variables):
            raise ExpressionError(f"variables must be identifiers, got {self.variables!r}")
        object.__setattr__(self, "tree", parse(self.text, tuple(self.variables)))

    def __call__(self, *args: Any) -> Any:
        if len(args) != len(self.variables):
            raise TypeError(f"expression of ({', '.join(self.variables)}) called with "
                            f"{len(args)} argument(s)")
        env = dict(zip(self.variables, args, strict=True))
        env["x"] = args[0]
        return evaluate(self.tree, env)

    def to_json(self) -> str:
        """The file form: the source text."""
        return self.text
