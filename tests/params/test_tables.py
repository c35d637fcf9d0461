"""1-D tables: B-spline interpolation, its derivatives, extrapolation, errors."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from lionmpc.params.tables import Table1D, TableError

X = np.linspace(0.0, 1.0, 41)
SIN = Table1D(tuple(X), tuple(np.sin(3.0 * X)), ("theta", "T"))


def _derivatives(tab: Table1D):
    s = ca.SX.sym("s")
    e = tab(s, 298.15)
    d1 = ca.jacobian(e, s)
    d2 = ca.jacobian(d1, s)
    return ca.Function("d", [s], [e, d1, d2])


def test_interpolates_the_points() -> None:
    np.testing.assert_allclose(SIN(X), np.sin(3.0 * X), rtol=0, atol=1e-14)


def test_numpy_and_casadi_calls_agree_and_keep_shapes() -> None:
    pts = np.array([[0.05, 0.5], [0.73, 0.99]])
    v = SIN(pts, 300.0)
    assert v.shape == (2, 2)
    s = ca.SX.sym("s", 2, 2)
    f = ca.Function("f", [s], [SIN(s)])
    np.testing.assert_allclose(np.asarray(f(pts)), v, rtol=0, atol=1e-15)
    assert isinstance(SIN(0.3), float)


def test_first_and_second_derivatives_match_finite_differences() -> None:
    """CasADi's derivatives of the B-spline against central differences of its values.

    h = 1e-4: the central-difference error of the first derivative is h^2 f'''/6 =
    4.5e-8 for sin(3x) (measured 4.5e-8; tolerance 1e-7); the second difference is
    exact for a cubic inside a knot span and picks up the jump of f''' across a knot
    (measured 3.4e-5; tolerance 2e-4). A wrong derivative (e.g. that of a linear
    interpolant, f'' = 0) is off by O(1-10).
    """
    f = _derivatives(SIN)
    h = 1e-4
    pts = np.linspace(0.013, 0.987, 57)
    vals = np.array([[float(v) for v in f(p)] for p in pts])
    fm = np.array([float(f(p - h)[0]) for p in pts])
    fp = np.array([float(f(p + h)[0]) for p in pts])
    d1_fd = (fp - fm) / (2 * h)
    d2_fd = (fp - 2 * vals[:, 0] + fm) / h**2
    assert np.max(np.abs(vals[:, 1] - d1_fd)) < 1e-7
    assert np.max(np.abs(vals[:, 2] - d2_fd)) < 2e-4
    # and the spline's derivatives approximate the tabulated function's (41 points of
    # sin(3x)): measured max errors 1.0e-5 (f') and 4.2e-3 (f''); tolerances 3x
    assert np.max(np.abs(vals[:, 1] - 3 * np.cos(3 * pts))) < 3e-5
    assert np.max(np.abs(vals[:, 2] + 9 * np.sin(3 * pts))) < 1.3e-2


def test_linear_extrapolation_continuous_with_continuous_slope() -> None:
    f = _derivatives(SIN)
    for end, step in ((0.0, -1.0), (1.0, 1.0)):
        v0, s0, _ = (float(v) for v in f(end))
        for d in (1e-9, 0.05, 0.3):
            v, s, dd = (float(u) for u in f(end + step * d))
            assert v == pytest.approx(v0 + s0 * step * d, rel=1e-12, abs=1e-12)
            assert s == pytest.approx(s0, rel=1e-12, abs=1e-12)
            assert dd == 0.0
        inside = float(f(end - step * 1e-7)[1])
        assert inside == pytest.approx(s0, abs=1e-5)  # C1 at the end of the table
    assert SIN(-0.5) != 0.0  # CasADi's bare B-spline would give 0 outside


@pytest.mark.parametrize(("x", "y", "match"), [
    ((0.0, 1.0, 1.0, 2.0), (1, 2, 3, 4), r"strictly increasing, but x\[1\]"),
    ((0.0, 1.0, 2.0), (1, 2, 3), "needs 4 to"),
    ((0.0, 1.0, 2.0, 3.0), (1, 2, 3), "same length"),
    ((0.0, 1.0, 2.0, float("nan")), (1, 2, 3, 4), r"x\[3\] must be finite"),
    ((0.0, 1.0, 2.0, 3.0), (1, 2, "3", 4), r"y\[2\] must be a number"),
    ((0.0, 1.0, 2.0, 3.0), (1, 2, True, 4), r"y\[2\] must be a number"),
    ("0123", (1, 2, 3, 4), "must be a list of numbers"),
])
def test_bad_tables(x, y, match) -> None:
    with pytest.raises(TableError, match=match):
        Table1D(x, y, ("c", "T"))


def test_bad_interpolation() -> None:
    with pytest.raises(TableError, match="interpolation must be one of"):
        Table1D((0, 1, 2, 3), (0, 1, 2, 3), ("c", "T"), interpolation="linear")


def test_equality_and_hash_by_value() -> None:
    a = Table1D((0, 1, 2, 3), (0, 1, 4, 9), ("c", "T"))
    b = Table1D([0.0, 1.0, 2.0, 3.0], np.array([0.0, 1.0, 4.0, 9.0]), ("c", "T"))
    assert a == b and hash(a) == hash(b)
    assert a != Table1D((0, 1, 2, 3), (0, 1, 4, 9.5), ("c", "T"))


def test_ipopt_with_exact_hessian_solves_through_a_table() -> None:
    """A table inside an NLP: IPOPT (exact Hessian through the B-spline call nodes) finds
    the stoichiometry where a tabulated OCP equals 4.0 V; the reference is the root of
    the tabulated expression itself (scipy brentq), independent of CasADi."""
    from scipy.optimize import brentq

    from lionmpc.models.p2d import P2DParameters

    p = P2DParameters()
    th = np.linspace(0.3, 1.0, 141)
    tab = Table1D(tuple(th), tuple(p.U_p(th)), ("theta", "T"))
    s = ca.SX.sym("s")
    nlp = {"x": s, "f": (tab(s, p.T) - 4.0) ** 2 * 1e2}
    solver = ca.nlpsol("ocp_root", "ipopt", nlp, {
        "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
        "ipopt.hessian_approximation": "exact", "ipopt.tol": 1e-12})
    res = solver(x0=0.6, lbx=0.4, ubx=0.98)
    assert solver.stats()["return_status"] == "Solve_Succeeded", solver.stats()["return_status"]
    root = brentq(lambda t: float(p.U_p(t)) - 4.0, 0.4, 0.98, xtol=1e-15)
    # measured |dtheta| 1.0e-11 (the spline interpolation error of U_p on a 0.005 grid);
    # tolerance 1e-9
    assert float(res["x"]) == pytest.approx(root, abs=1e-9)
