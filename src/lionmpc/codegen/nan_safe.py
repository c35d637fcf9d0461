"""NaN-safe checks inside CasADi expressions (SX and MX, code-generable).

Two CasADi behaviours hide a NaN from a convergence test, both checked on CasADi 3.8:

* ``fmax``, ``mmax`` and ``norm_inf`` drop a NaN operand (C's ``fmax``):
  ``norm_inf([1, nan, 2])`` is 2;
* the expression ``x == x`` (the usual NaN test) is simplified to the constant 1 when
  the graph is built, for SX and MX alike, so ``if_else(x == x, ...)`` never sees a NaN.

So a residual that is NaN in some rows (a Newton iteration that left the model's
domain) would pass as converged. :func:`all_finite` compares against a constant
instead (``sum |x| < inf`` is false for NaN and for an infinite entry), which CasADi
keeps.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np


def all_finite(*values: Any) -> Any:
    """1 if every entry of every ``values`` (SX/MX matrices) is finite, else 0 (also for
    a sum that overflows: entries near 1e308 count as not finite)."""
    parts = [ca.vec(v) for v in values if v.numel()]
    if not parts:
        return ca.DM(1)
    return ca.sum1(ca.fabs(ca.vertcat(*parts))) < np.inf


def finite_norm_inf(R: Any, *also: Any) -> Any:
    """``max |R|``, infinite if any entry of ``R`` (or of ``also``) is NaN or infinite."""
    return ca.if_else(all_finite(R, *also), ca.norm_inf(R), np.inf)
