"""The SQP's condensed QP (:mod:`lionmpc.control.sqp.qp`): the fused buffered call gives
the ordinary ``conic`` call's solution, is certified by its KKT error, and an
uncertified or failed QP is decided by the solver's own status."""

from __future__ import annotations

import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig
from lionmpc.control.sqp import qp as qp_mod
from lionmpc.control.sqp.iterate import Iterate

CFG = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 3),
                 output_bounds={"z": (-np.inf, 0.40)}, transcription="sqp")


@pytest.fixture(scope="module")
def qp_case(tf_model, tf_x0z0):
    """The transcription after a converged step and the QP arguments at its solution
    (the bound row active: a QP with an active set)."""
    ctrl = NMPC(tf_model, CFG)
    tr = ctrl.transcription
    x0, z0 = tf_x0z0
    sol = tr.solve(x0, z0, np.zeros(1), np.full((CFG.p, 1), 0.9))
    assert sol.success
    it = Iterate.unpack(np.asarray(sol.w), tr.lay)
    prep = tr._linearize_b.named(it.K, np.ravel(x0), it.Us)
    args = [prep[k] for k in ("rho0", "Jx", "Ju", "yb0", "Yx", "Yu")]
    args += [it.S[:, 0], it.Us, np.ravel(x0), np.zeros(1), np.full((1, CFG.p), 0.9),
             np.zeros(1), np.zeros(1)]
    return tr, args


def _ordinary(tr, args):
    fb = tr.fns.feedback
    q = dict(zip(fb.name_out(), fb(*args), strict=True))
    sol = tr._qp.solver(h=q["h"], g=q["g"], a=q["a"], lba=q["lba"], uba=q["uba"],
                        lbx=q["lbx"], ubx=q["ubx"])
    assert tr._qp.solver.stats()["success"]
    return {k: np.asarray(v).ravel() for k, v in sol.items()}


def test_fused_call_equals_the_ordinary_call(qp_case):
    """Both from cold solvers (a fresh CondensedQP each: no hot start from the other)."""
    tr, args = qp_case
    ref = _ordinary(tr, args)
    fresh = qp_mod.CondensedQP(tr.fns.feedback)
    res, status, _ = fresh.solve(args)
    assert status == "ok" and fresh.uncertified == 0  # certified: no second call
    # the same solver on the same data (measured: identical)
    np.testing.assert_allclose(res["x"], ref["x"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res["lam_a"], ref["lam_a"], rtol=0, atol=1e-9)


def test_uncertified_solution_is_solved_again_with_its_status(qp_case, monkeypatch):
    tr, args = qp_case
    ref = _ordinary(tr, args)
    monkeypatch.setattr(qp_mod, "KKT_TOL", -1.0)  # no solution passes
    before = tr._qp.uncertified
    res, status, _ = tr._qp.solve(args)
    assert status == "ok" and tr._qp.uncertified == before + 1
    np.testing.assert_allclose(res["x"], ref["x"], rtol=0, atol=1e-12)


def test_an_error_inside_the_fused_call_gets_the_ordinary_call(qp_case, monkeypatch):
    """A solver error raised inside the fused call is not a failure of the step: the
    ordinary call decides (as an uncertified solution)."""
    tr, args = qp_case
    ref = _ordinary(tr, args)
    fresh = qp_mod.CondensedQP(tr.fns.feedback)

    def broken(*a):
        raise RuntimeError("Error in Function::call for 'sqp_qp'")
    monkeypatch.setattr(fresh, "_fused", broken)
    monkeypatch.setattr(fresh, "_build", lambda: None)  # keep the broken fused call
    res, status, _ = fresh.solve(args)
    assert status == "ok" and fresh.uncertified == 1
    np.testing.assert_allclose(res["x"], ref["x"], rtol=0, atol=1e-12)


def test_nan_data_fails_with_a_reason_and_later_qps_are_unharmed(qp_case):
    """NaN data fail before the solver (qpOASES reported success on them, and its
    hot-started later solutions carried NaN multipliers, measured); the next QP is
    solved as before."""
    tr, args = qp_case
    ref = _ordinary(tr, args)
    bad = [a.copy() for a in args]
    bad[2] = np.full_like(bad[2], np.nan)  # Ju: the Hessian and gradient NaN
    res, status, _ = tr._qp.solve(bad)
    assert res is None and status == "QP failed: non-finite QP data", status
    for fused in (True, False):
        res, status, _ = tr._qp.solve(args, fused=fused)
        assert status == "ok" and np.all(np.isfinite(res["lam_a"]))
        np.testing.assert_allclose(res["x"], ref["x"], rtol=0, atol=1e-12)


def test_a_solution_with_nan_multipliers_is_a_failure(qp_case, monkeypatch):
    """The ordinary call's success flag is not enough: non-finite multipliers fail."""
    tr, args = qp_case
    monkeypatch.setattr(qp_mod, "KKT_TOL", -1.0)  # to the ordinary call
    real = tr._qp._build

    def poisoned() -> None:
        real()
        solver = tr._qp.solver

        def call(**kw):
            out = dict(solver(**kw))
            out["lam_x"] = out["lam_x"] * np.nan
            return out
        call.stats = solver.stats  # type: ignore[attr-defined]
        tr._qp.solver = call
    monkeypatch.setattr(tr._qp, "_build", poisoned)
    try:
        res, status, _ = tr._qp.solve(args)
    finally:
        real()  # the module's transcription gets real solvers back
    assert res is None and status == "QP failed: non-finite solution", status


def test_unknown_solver_named():
    with pytest.raises(ValueError, match="qp_solver must be one of"):
        qp_mod.CondensedQP(None, "nosuch")  # type: ignore[arg-type]


def test_kkt_error_is_zero_at_the_solution_and_grows_off_it(qp_case):
    """The certificate itself: the KKT error of the QP's solution is at round-off, and a
    point moved off it (the multipliers kept) has an error of the move's size."""
    import casadi as ca

    tr, args = qp_case
    fb = tr.fns.feedback
    q = dict(zip(fb.name_out(), (ca.DM(v) for v in fb(*args)), strict=True))
    ref = _ordinary(tr, args)
    def err(x):
        return float(qp_mod.kkt_error(q["h"], q["g"], q["a"], q["lba"], q["uba"], q["lbx"],
                                      q["ubx"], ca.DM(x), ca.DM(ref["lam_x"]),
                                      ca.DM(ref["lam_a"])))
    assert err(ref["x"]) <= 1e-12
    moved = ref["x"].copy()
    moved[0] += 1e-3
    assert err(moved) >= 1e-5
