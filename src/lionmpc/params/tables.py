"""1-D tables of a parameter file as smooth CasADi interpolants.

Interpolation [decision]: CasADi ``interpolant(..., "bspline", ...)``, a cubic B-spline
through the table's points (it interpolates the data, so ``f(x_i) = y_i`` to round-off),
twice continuously differentiable inside the table, so IPOPT's exact Hessians and IDAS'
Newton iterations see no kinks (``"linear"`` would be C0 only). Outside the table
CasADi's B-spline is zero; we extrapolate *linearly* with the end slopes instead
(``f(x) = f(x_end) + f'(x_end) (x - x_end)``: continuous with a continuous first
derivative, the second derivative drops to zero), because a solver's trial point just
outside a stoichiometry table must not see an open-circuit potential of 0 V.

A table is a function of its first variable only (the stoichiometry or the
concentration); the further arguments (the temperature) are accepted and ignored, so a
table and an expression are called alike. The file form is BPX's:
``{"x": [...], "y": [...]}`` (plus ``"interpolation": "bspline"``, the only value).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

INTERPOLATIONS = ("bspline",)
#: Fewest points of a table (a cubic B-spline needs four).
MIN_POINTS = 4
MAX_POINTS = 100_000

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


class TableError(ValueError):
    """A table that cannot be used (the message names the problem)."""


@dataclass(frozen=True)
class Table1D:
    """A function tabulated at strictly increasing points, interpolated by a B-spline.

    Attributes:
        x: abscissae, strictly increasing, finite.
        y: values at ``x``, finite.
        variables: the argument names (the table depends on the first one only).
        interpolation: ``"bspline"`` (see the module docstring).
    """

    x: tuple[float, ...]
    y: tuple[float, ...]
    variables: tuple[str, ...]
    interpolation: str = "bspline"
    _fun: ca.Function = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        x = _as_floats("x", self.x)
        y = _as_floats("y", self.y)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "y", y)
        if self.interpolation not in INTERPOLATIONS:
            raise TableError(f"interpolation must be one of {INTERPOLATIONS}, got "
                             f"{self.interpolation!r}")
        if len(x) != len(y):
            raise TableError(f"x and y must have the same length, got {len(x)} and {len(y)}")
        if not MIN_POINTS <= len(x) <= MAX_POINTS:
            raise TableError(f"a table needs {MIN_POINTS} to {MAX_POINTS} points, got "
                             f"{len(x)}")
        dx = np.diff(np.asarray(x))
        if not np.all(dx > 0):
            k = int(np.argmin(dx > 0))
            raise TableError(f"x must be strictly increasing, but x[{k}] = {x[k]!r} >= "
                             f"x[{k + 1}] = {x[k + 1]!r}")
        object.__setattr__(self, "_fun", self._build())

    def _build(self) -> ca.Function:
        spline = ca.interpolant("table", self.interpolation, [list(self.x)], list(self.y))
        s = ca.MX.sym("s")
        slope = ca.Function("slope", [s], [ca.jacobian(spline(s), s)])
        x0, x1 = self.x[0], self.x[-1]
        s0, s1 = float(slope(x0)), float(slope(x1))
        v = ca.SX.sym("v")
        vc = ca.fmin(ca.fmax(v, x0), x1)
        out = spline(vc) + s0 * ca.fmin(v - x0, 0.0) + s1 * ca.fmax(v - x1, 0.0)
        return ca.Function("table_extrapolated", [v], [out])

    def __call__(self, v: Any, *ignored: Any) -> Any:
        if isinstance(v, _CASADI_TYPES):
            if v.is_scalar():
                return self._fun(v)
            n = v.numel()
            out = self._fun.map(n)(ca.reshape(v, 1, n))
            return ca.reshape(out, v.size1(), v.size2())
        arr = np.asarray(v, dtype=float)
        flat = arr.ravel()
        vals = np.asarray(self._fun.map(flat.size)(flat.reshape(1, -1))).ravel()
        if arr.ndim == 0:
            return float(vals[0])
        return vals.reshape(arr.shape)

    def to_json(self) -> dict[str, Any]:
        """The file form ``{"x": [...], "y": [...], "interpolation": ...}``."""
        return {"x": list(self.x), "y": list(self.y), "interpolation": self.interpolation}


def _as_floats(name: str, values: Any) -> tuple[float, ...]:
    if isinstance(values, str | bytes) or not hasattr(values, "__iter__"):
        raise TableError(f"{name} must be a list of numbers, got {type(values).__name__}")
    out = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
            raise TableError(f"{name}[{i}] must be a number, got {v!r}")
        f = float(v)
        if not math.isfinite(f):
            raise TableError(f"{name}[{i}] must be finite, got {v!r}")
        out.append(f)
    return tuple(out)
