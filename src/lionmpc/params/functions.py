"""The functions of a P2D parameter set: OCPs and electrolyte properties.

Each is an :class:`~lionmpc.params.expressions.Expression` or a
:class:`~lionmpc.params.tables.Table1D`, called with CasADi, float or NumPy arguments:

==========  ===================  =====================================================
field       arguments            quantity
==========  ===================  =====================================================
``U_p``     ``theta, T``         positive electrode OCP vs Li/Li+ [V]
``U_n``     ``theta, T``         negative electrode OCP vs Li/Li+ [V]
``D_e``     ``c, T``             electrolyte (salt) diffusivity [m2.s-1]
``kappa_e`` ``c, T``             electrolyte ionic conductivity [S.m-1]
``tdf``     ``c, T``             ``(1 - t+)(1 + dln f/dln c)`` [-]
==========  ===================  =====================================================

``theta`` is the particle stoichiometry [-], ``c`` the electrolyte concentration
[mol.m-3], ``T`` the (isothermal) cell temperature [K]. The cell model reads every
function from here (never from module-level code); the paper's cell (Table AII) ships as
expressions in ``lionmpc/params/data/paper.json``, loaded by :func:`paper_functions`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any

from lionmpc.params.expressions import Expression
from lionmpc.params.tables import Table1D

CellFunction = Expression | Table1D

#: Arguments of each function of :class:`P2DFunctions`, in call order.
FUNCTION_VARIABLES: dict[str, tuple[str, ...]] = {
    "U_p": ("theta", "T"),
    "U_n": ("theta", "T"),
    "D_e": ("c", "T"),
    "kappa_e": ("c", "T"),
    "tdf": ("c", "T"),
}


@dataclass(frozen=True)
class P2DFunctions:
    """The five functions of a P2D cell (see the module docstring for their arguments).

    Attributes:
        U_p: positive electrode open-circuit potential ``U_p(theta, T)`` [V].
        U_n: negative electrode open-circuit potential ``U_n(theta, T)`` [V].
        D_e: electrolyte diffusivity ``D(c, T)`` [m2.s-1].
        kappa_e: electrolyte conductivity ``kappa(c, T)`` [S.m-1].
        tdf: thermodynamic factor times ``(1 - t+)``, ``tdf(c, T)`` [-].
    """

    U_p: CellFunction
    U_n: CellFunction
    D_e: CellFunction
    kappa_e: CellFunction
    tdf: CellFunction

    def __post_init__(self) -> None:
        for f in fields(self):
            fun = getattr(self, f.name)
            if not isinstance(fun, Expression | Table1D):
                raise TypeError(f"P2DFunctions.{f.name} must be an Expression or a Table1D, "
                                f"got {type(fun).__name__}")
            want = FUNCTION_VARIABLES[f.name]
            if tuple(fun.variables) != want:
                raise ValueError(f"P2DFunctions.{f.name} must be a function of "
                                 f"({', '.join(want)}), got ({', '.join(fun.variables)})")

    def ocv(self, theta_p: Any, theta_n: Any, T: Any) -> Any:
        """Open-circuit voltage ``U_p(theta_p, T) - U_n(theta_n, T)`` [V]."""
        return self.U_p(theta_p, T) - self.U_n(theta_n, T)


def make_function(name: str, spec: Any) -> CellFunction:
    """A function of :class:`P2DFunctions` field ``name`` from its file form: an
    expression string, or a table ``{"x": [...], "y": [...], "interpolation": ...}``."""
    variables = FUNCTION_VARIABLES[name]
    if isinstance(spec, str):
        return Expression(spec, variables)
    if isinstance(spec, dict):
        extra = sorted(set(spec) - {"x", "y", "interpolation"})
        if extra or "x" not in spec or "y" not in spec:
            raise ValueError(f"a table must have keys x, y (and optionally interpolation), "
                             f"got {sorted(spec)}")
        return Table1D(spec["x"], spec["y"], variables,
                       spec.get("interpolation", "bspline"))
    raise ValueError(f"a function must be an expression string or a table "
                     f"{{\"x\": [...], \"y\": [...]}}, got {type(spec).__name__}")


@lru_cache(maxsize=1)
def paper_functions() -> P2DFunctions:
    """The paper cell's functions (Table AII), read from the shipped ``paper.json``.

    Cached: the set is immutable, and every default :class:`P2DParameters` uses it.
    """
    from lionmpc.params.io import load_parameter_set

    return load_parameter_set("paper", check=False).params.functions
