"""NaN-safe norms inside CasADi expressions (:mod:`lionmpc.codegen.nan_safe`) against
NumPy, for SX and MX graphs."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lionmpc.codegen.nan_safe import all_finite, finite_norm_inf

ENTRY = st.one_of(st.floats(-1e6, 1e6), st.sampled_from([np.nan, np.inf, -np.inf]))


def _functions(n: int) -> list[ca.Function]:
    out = []
    for T in (ca.SX, ca.MX):
        x = T.sym("x", n)
        out.append(ca.Function("f", [x], [finite_norm_inf(x), all_finite(x)]))
    return out


@settings(max_examples=200, deadline=None)
@given(st.lists(ENTRY, min_size=1, max_size=8))
def test_norm_is_numpy_max_abs_or_inf(values):
    v = np.array(values, dtype=float)
    finite = bool(np.all(np.isfinite(v)))
    expected = float(np.max(np.abs(v))) if finite else np.inf
    for f in _functions(v.size):
        norm, ok = (float(r) for r in f(v))
        assert norm == expected
        assert ok == float(finite)


@pytest.mark.parametrize("T", [ca.SX, ca.MX])
def test_nan_in_a_second_argument_counts(T):
    x, y = T.sym("x", 2), T.sym("y", 3)
    f = ca.Function("f", [x, y], [finite_norm_inf(x, y)])
    assert float(f([1.0, -2.0], [0.0, 0.0, 0.0])) == 2.0
    assert float(f([1.0, -2.0], [0.0, np.nan, 0.0])) == np.inf


def test_no_entries_are_finite():
    assert float(all_finite(ca.SX(0, 1))) == 1.0
