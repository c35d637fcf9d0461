"""The functions of a P2D parameter set: OCPs, electrolyte and particle properties.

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

and four optional dimensionless factors (``None``: a constant property, the paper's):

=================  ===========  ==================================================
field              arguments    quantity
=================  ===========  ==================================================
``Ds_p_factor``    ``theta, T`` solid diffusivity ``Ds(theta, T) = Ds_p f(theta, T)``
``Ds_n_factor``    ``theta, T`` the same in the negative particles (``Ds_n``)
``k_p_factor``     ``theta, T`` rate constant ``k_p g(theta_surf, T)`` of ``i0``
``k_n_factor``     ``theta, T`` the same in the negative electrode (``k_n``)
=================  ===========  ==================================================

Decision [issue 9]: a stoichiometry-dependent property is the set's *number* (``Ds_p``,
``k_p``, ...: the reference value, the one the fast solid model and every other user of
the number read) times a dimensionless factor, not a dimensional function replacing the
number. So the number keeps its one meaning, a factor ``"1"`` is the constant cell, and a
set without factors is the constant cell exactly. The exchange-current density is then
``i0 = F k g(theta_surf, T) sqrt(c (cs_max - cs_surf) cs_surf)``. A factor must be finite
and positive for theta in [0, 1] at the set's temperature (checked on loading, and by
:class:`~lionmpc.models.p2d.P2DCell`); the model evaluates it at theta clipped to [0, 1].

``theta`` is the particle stoichiometry [-], ``c`` the electrolyte concentration
[mol.m-3], ``T`` the (isothermal) cell temperature [K]. The cell model reads every
function from here (never from module-level code); the paper's cell (Table AII) ships as
expressions in ``lionmpc/params/data/paper.json``, loaded by :func:`paper_functions`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any

import numpy as np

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
    "Ds_p_factor": ("theta", "T"),
    "Ds_n_factor": ("theta", "T"),
    "k_p_factor": ("theta", "T"),
    "k_n_factor": ("theta", "T"),
}

#: The optional fields of :class:`P2DFunctions` (``None``: factor 1, the constant cell).
FACTOR_FIELDS: tuple[str, ...] = ("Ds_p_factor", "Ds_n_factor", "k_p_factor", "k_n_factor")
#: Stoichiometry points of :meth:`P2DFunctions.check_factors` on [0, 1].
FACTOR_CHECK_POINTS = 1001


@dataclass(frozen=True)
class P2DFunctions:
    """The functions of a P2D cell (see the module docstring for their arguments).

    Attributes:
        U_p: positive electrode open-circuit potential ``U_p(theta, T)`` [V].
        U_n: negative electrode open-circuit potential ``U_n(theta, T)`` [V].
        D_e: electrolyte diffusivity ``D(c, T)`` [m2.s-1].
        kappa_e: electrolyte conductivity ``kappa(c, T)`` [S.m-1].
        tdf: thermodynamic factor times ``(1 - t+)``, ``tdf(c, T)`` [-].
        Ds_p_factor, Ds_n_factor: optional factor ``f(theta, T)`` [-] on the particle
            diffusivity ``Ds_p`` / ``Ds_n`` (``None``: constant diffusivity).
        k_p_factor, k_n_factor: optional factor ``g(theta_surf, T)`` [-] on the rate
            constant ``k_p`` / ``k_n`` (``None``: the paper's kinetics).
    """

    U_p: CellFunction
    U_n: CellFunction
    D_e: CellFunction
    kappa_e: CellFunction
    tdf: CellFunction
    Ds_p_factor: CellFunction | None = None
    Ds_n_factor: CellFunction | None = None
    k_p_factor: CellFunction | None = None
    k_n_factor: CellFunction | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            fun = getattr(self, f.name)
            if fun is None and f.name in FACTOR_FIELDS:
                continue
            if not isinstance(fun, Expression | Table1D):
                opt = " (or None)" if f.name in FACTOR_FIELDS else ""
                raise TypeError(f"P2DFunctions.{f.name} must be an Expression or a Table1D"
                                f"{opt}, got {type(fun).__name__}")
            want = FUNCTION_VARIABLES[f.name]
            if tuple(fun.variables) != want:
                raise ValueError(f"P2DFunctions.{f.name} must be a function of "
                                 f"({', '.join(want)}), got ({', '.join(fun.variables)})")

    def ocv(self, theta_p: Any, theta_n: Any, T: Any) -> Any:
        """Open-circuit voltage ``U_p(theta_p, T) - U_n(theta_n, T)`` [V]."""
        return self.U_p(theta_p, T) - self.U_n(theta_n, T)

    @property
    def factors(self) -> dict[str, CellFunction]:
        """The factors that are set (field -> function); empty for a constant cell."""
        return {f: getattr(self, f) for f in FACTOR_FIELDS if getattr(self, f) is not None}

    def check_factors(self, T: float, names: dict[str, str] | None = None) -> None:
        """Each factor that is set must be finite and > 0 for theta in [0, 1] at ``T`` [K]
        (on :data:`FACTOR_CHECK_POINTS` points; a table is checked with its linear
        extrapolation where it does not cover [0, 1]).

        ``ValueError`` naming the factor (``names[field]`` if given, else
        ``P2DFunctions.<field>``), the value and the stoichiometry where it fails.
        """
        theta = np.linspace(0.0, 1.0, FACTOR_CHECK_POINTS)
        for f, fun in self.factors.items():
            name = (names or {}).get(f, f"P2DFunctions.{f}")
            v = np.broadcast_to(np.asarray(fun(theta, T), dtype=float), theta.shape)
            bad = ~(np.isfinite(v) & (v > 0))
            if bad.any():
                i = int(np.argmax(bad))
                raise ValueError(f"{name!r} must be finite and > 0 for theta in [0, 1] at "
                                 f"T = {T:g} K, got {float(v[i]):g} at theta = {theta[i]:g}")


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
