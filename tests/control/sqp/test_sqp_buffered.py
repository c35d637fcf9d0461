"""``Buffered``: a Function evaluated into NumPy arrays gives the ordinary call's values
(dense and sparse outputs, repeated calls with new arguments, returned arrays not
overwritten by the next call) and names a wrong argument."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from lionmpc.control.sqp.buffered import Buffered


def _fn() -> ca.Function:
    x, A = ca.MX.sym("x", 3), ca.MX.sym("A", 2, 3)
    return ca.Function("f", [x, A], [ca.sin(x), A @ x, ca.diag(x), ca.MX(2, 4), (A.T @ A)[:, 1]],
                       ["x", "A"], ["s", "Ax", "D", "Z", "c"])


def test_same_values_as_the_call():
    f = _fn()
    b = Buffered(f)
    rng = np.random.default_rng(0)
    kept = None
    for _ in range(3):
        x, A = rng.normal(size=3), rng.normal(size=(2, 3))
        got = b.named(x, A)
        ref = {k: np.asarray(v) for k, v in zip(f.name_out(), f(x, A), strict=True)}
        assert set(got) == set(ref)
        for k in ref:
            assert got[k].shape == ref[k].shape
            np.testing.assert_array_equal(got[k], ref[k])
        if kept is None:
            kept, x_kept = got["s"], x
    np.testing.assert_array_equal(kept.ravel(), np.sin(x_kept))  # a copy, not the buffer
    D = b.dm("D")  # the last call's sparse output with its own sparsity
    assert D.sparsity() == f.sparsity_out("D")
    np.testing.assert_array_equal(np.asarray(D), np.diag(x))


def test_wrong_argument_named():
    b = Buffered(_fn())
    with pytest.raises(ValueError, match="input A"):
        b(np.zeros(3), np.zeros(5))
    with pytest.raises(TypeError, match="takes 2 arguments"):
        b(np.zeros(3))
    x = ca.MX.sym("x", ca.Sparsity.diag(3))
    with pytest.raises(ValueError, match="sparse"):
        Buffered(ca.Function("g", [x], [x * 2]))
