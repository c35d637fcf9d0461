"""Constraint points, exact L1 soft constraints and multiplier warm starts, on small
DAEs whose answers are known in closed form (independent of the transcriptions)."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig
from lionmpc.control.transcription import Transcription
from lionmpc.models.dae import DAEModel
from lionmpc.models.simulator import IntegratorOptions, Simulator

# deadline: these toy problems use dt = 1-2 s, shorter than a loaded CI machine may
# take for a solve; the deadline is not what they test
TRANSCRIPTIONS = [
    {"transcription": "shooting", "deadline": 60.0},
    {"transcription": "collocation", "collocation_degree": 3, "collocation_elements": 4,
     "deadline": 60.0},
]


def _jump_model() -> DAEModel:
    """x' = -x, 0 = z - x - u, y = z: the output jumps with u and then decays, so its
    largest value in an interval is the right limit just after the input change."""
    x, z, u = ca.SX.sym("x"), ca.SX.sym("z"), ca.SX.sym("u")
    return DAEModel(x=x, z=z, u=u, ode=-x, alg=z - x - u, outputs={"y": z, "x": x},
                    name="jump")


def _oscillator() -> DAEModel:
    """x1' = x2, x2' = -x1 + u, 0 = z - x1: a peak of z = x1 inside the interval."""
    x, z, u = ca.SX.sym("x", 2), ca.SX.sym("z"), ca.SX.sym("u")
    return DAEModel(x=x, z=z, u=u, ode=ca.vertcat(x[1], -x[0] + u), alg=z - x[0],
                    outputs={"y": z}, name="osc")


def _integrator_model() -> DAEModel:
    """x' = u, 0 = z - x, y = z."""
    x, z, u = ca.SX.sym("x"), ca.SX.sym("z"), ca.SX.sym("u")
    return DAEModel(x=x, z=z, u=u, ode=u, alg=z - x, outputs={"y": z}, name="int")


@pytest.mark.parametrize("kw", TRANSCRIPTIONS)
def test_bound_holds_just_after_the_input_change(kw):
    # From x = 1 the bound y <= 1.2 allows u <= 0.2 at the right limit of the first
    # interval; at its end (dt = 1) it would allow u <= 1.2 - e^-1 = 0.83. Tracking
    # y -> 3 pushes u up, so only the right-limit point holds the plan at 0.2.
    cfg = NMPCConfig(p=2, m=1, dt=1.0, controlled="y", setpoint=3.0, u_bounds=(0, 5),
                     output_bounds={"y": (-np.inf, 1.2)}, **kw)
    move = NMPC(_jump_model(), cfg).step(0.0, np.array([1.0]), np.array([1.0]),
                                         np.array([0.0]))
    sol = move.solution
    assert sol.success
    # the optimizer's plan (not the clipped input): 0.2 within the solver tolerance
    assert sol.U[0, 0] == pytest.approx(0.2, abs=1e-5)
    assert sol.t_con[0] == 0.0  # the first constraint point is the right limit
    # the exact right limit z = x0 + u, computed by hand
    assert 1.0 + sol.U[0, 0] <= 1.2 + 1e-5


@pytest.mark.parametrize("kw", TRANSCRIPTIONS)
def test_substeps_enforce_the_bound_inside_the_interval(kw):
    # u held for dt = 2 s from rest: x1(t) = u (1 - cos t) peaks inside the interval
    # (t = pi is past the end, but with p = 2 the second interval has the peak between
    # samples at t = pi - 2 = 1.14 s). n = 4 points per interval catch it; n = 1 doesn't.
    model, dt, ymax = _oscillator(), 2.0, 1.0
    plans = {}
    for n in (1, 4):
        cfg = NMPCConfig(p=2, m=1, dt=dt, controlled="y", setpoint=5.0, u_bounds=(0, 5),
                         output_bounds={"y": (-np.inf, ymax)}, constraint_substeps=n, **kw)
        sol = NMPC(model, cfg).step(0.0, np.zeros(2), np.zeros(1), np.zeros(1)).solution
        assert sol.success
        np.testing.assert_allclose(sol.t_con, dt * np.concatenate(
            [[0.0], np.arange(1, n + 1) / n, 1 + np.arange(1, n + 1) / n]))
        plans[n] = sol.U[0, 0]
    # independent check: IDAS on a fine grid under each plan
    sim = Simulator(model, 2 * dt, IntegratorOptions(abstol=1e-10, reltol=1e-10),
                    substeps=200)
    peak = {}
    for n, u in plans.items():
        X, _, _ = sim.step_dense(np.zeros(2), np.zeros(1), [u])
        peak[n] = X[:, 0].max()
        grid_pts = [round(200 * k / (2 * n)) - 1 for k in range(1, 2 * n + 1)]
        assert X[grid_pts, 0].max() <= ymax + 1e-5  # at its own points the bound holds
    # between samples, n = 1 overshoots by > 5 %; n = 4 keeps the peak within 2 %
    # (the peak lies between its points: 4 points per 2 s bound the error at ~2 %)
    assert peak[1] > 1.05 * ymax
    assert peak[4] < 1.02 * ymax


@pytest.mark.parametrize("kw", TRANSCRIPTIONS)
def test_one_violated_point_does_not_relax_the_others(kw):
    # x' = u with u in [-0.1, 1] from x = 1.5 above the bound y <= 1: the first points
    # cannot satisfy it; with one slack per point (exact L1) every later point is as low
    # as reachable, max(1.5 - 0.1 t, 1), although tracking y -> 3 pulls up. With one
    # slack shared by all points (L-infinity) the plan would stay at 1.4 for free.
    cfg = NMPCConfig(p=8, m=8, dt=1.0, controlled="y", setpoint=3.0, Q=1.0,
                     u_bounds=(-0.1, 1.0), output_bounds={"y": (-np.inf, 1.0)},
                     soft_penalty=1e3, **kw)
    sol = NMPC(_integrator_model(), cfg).step(0.0, np.array([1.5]), np.array([1.5]),
                                              np.array([0.0])).solution
    assert sol.success
    t = np.arange(1, 9)
    expected = np.maximum(1.5 - 0.1 * t, 1.0)
    np.testing.assert_allclose(sol.y_pred[:, 0], expected, atol=1e-4)
    assert sol.max_slack == pytest.approx(0.5, abs=1e-4)  # at the right limit, t = 0


@pytest.mark.parametrize("kw", [*TRANSCRIPTIONS,
                                {"transcription": "collocation", "warm_start": "shift"}])
def test_hard_constraints_run_a_closed_loop(kw, tf_model, tf_x0z0):
    # hard bounds have no slacks: the warm-start maps must not expect any
    cfg = NMPCConfig(p=3, m=2, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 3),
                     output_bounds={"z": (-np.inf, 0.44)}, soft_constraints=False, **kw)
    ctrl = NMPC(tf_model, cfg)
    sim = Simulator(tf_model, 100.0)
    x, z, u = *tf_x0z0, np.zeros(1)
    seen = []
    solve = ctrl.transcription._run_solver

    def spy(solver, args):
        seen.append(args)
        return solve(solver, args)

    ctrl.transcription._run_solver = spy
    for k in range(4):
        mv = ctrl.step(100.0 * k, x, z, u)
        assert mv.solution.success and not mv.fallback, mv.reason
        x, z = sim.step(x, z, mv.u)
        u = mv.u
    assert "lam_g0" not in seen[0] and all("lam_g0" in a for a in seen[1:])


def test_dual_warm_start_passes_the_multipliers_shifted_by_one_interval(tf_model, tf_x0z0):
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 3),
                     output_bounds={"z": (-np.inf, 0.44)}, solver="ipopt",
                     transcription="collocation")
    ctrl = NMPC(tf_model, cfg)
    tr = ctrl.transcription
    seen = []
    solve = tr._run_solver
    tr._run_solver = lambda solver, args: (seen.append(args), solve(solver, args))[1]
    sim = Simulator(tf_model, 100.0)
    x, z, u = *tf_x0z0, np.zeros(1)
    sols = []
    for k in range(6):  # until the bound is active somewhere in the horizon
        mv = ctrl.step(100.0 * k, x, z, u)
        sols.append(mv.solution)
        x, z = sim.step(x, z, mv.u)
        u = mv.u
    prev, args = sols[-2], seen[-1]
    # row by row: each constraint row of interval i gets the multiplier that the row of
    # interval i + 1 had (the last interval keeps its own); computed here from the keys'
    # meaning, independently of _shift_map, on the bound rows (key (i, j, output, side))
    g_keys = [k for k in tr._g_keys]
    where = {k: r for r, k in enumerate(g_keys)}
    for r, key in enumerate(g_keys):
        nxt = where.get((key[0] + 1, *key[1:]), r)
        assert args["lam_g0"][r] == prev.lam_g[nxt]
    assert np.any(prev.lam_g != args["lam_g0"])  # the shift is not the identity here
    assert np.max(np.abs(prev.lam_g)) > 0  # and there was something to shift


def test_shift_map_moves_each_interval_one_back():
    keys = [(0, "a"), (1, "a"), (2, "a"), (0, "b"), None]
    idx = Transcription._shift_map(keys)
    np.testing.assert_array_equal(idx, [1, 2, 2, 3, -1])
    out = Transcription._apply_shift(np.array([10.0, 11.0, 12.0, 20.0, 30.0]), idx)
    np.testing.assert_array_equal(out, [11.0, 12.0, 12.0, 20.0, 0.0])


@pytest.mark.parametrize("kw", TRANSCRIPTIONS)
def test_dual_warm_start_reaches_the_same_optimum_in_fewer_iterations(kw, tf_model,
                                                                      tf_x0z0):
    # a bound that is active over the horizon: the multipliers carry information
    base = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 3),
                      output_bounds={"z": (-np.inf, 0.44)}, solver="ipopt", **kw)
    x0, z0 = tf_x0z0
    iters, plans = {}, {}
    for duals in (True, False):
        ctrl = NMPC(tf_model, dataclasses.replace(base, warm_start_duals=duals))
        sim = Simulator(tf_model, 100.0)
        x, z, u = x0, z0, np.zeros(1)
        its = []
        for k in range(12):
            mv = ctrl.step(100.0 * k, x, z, u)
            assert mv.solution.success and not mv.fallback
            its.append(mv.solution.iterations)
            x, z = sim.step(x, z, mv.u)
            u = mv.u
        iters[duals], plans[duals] = sum(its[1:]), mv.solution.U
    np.testing.assert_allclose(plans[True], plans[False], atol=1e-4)
    assert iters[True] < iters[False]


@pytest.mark.parametrize("kw", TRANSCRIPTIONS)
def test_right_limit_of_a_later_move(kw):
    # m = 2: the second move's right limit (at t = dt) is a constraint point too. The
    # first move is held at 0 by the input bounds of a tracking target near the bound;
    # after 1 s of decay x = e^-1, and z = x + U_1 <= 1.2 caps U_1 at 1.2 - e^-1.
    cfg = NMPCConfig(p=3, m=2, dt=1.0, controlled="y", setpoint=3.0, u_bounds=(0, 5),
                     output_bounds={"y": (-np.inf, 1.2)}, **kw)
    sol = NMPC(_jump_model(), cfg).step(0.0, np.array([1.2]), np.array([1.2]),
                                        np.array([0.0])).solution
    assert sol.success
    assert sol.U[0, 0] == pytest.approx(0.0, abs=1e-5)  # y(0+) = 1.2 + U_0 <= 1.2
    assert sol.U[1, 0] == pytest.approx(1.2 - 1.2 * np.exp(-1.0), abs=1e-4)


def test_prediction_check_matches_an_independent_simulation(tf_model, tf_x0z0):
    # the reported prediction error equals |transcription - IDAS| recomputed here
    for mode, n_int in (("first", 1), ("horizon", 3)):
        cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 3),
                         output_bounds={"z": (-np.inf, 0.44)}, transcription="collocation",
                         collocation_degree=1, prediction_check=mode)
        sol = NMPC(tf_model, cfg).step(0.0, *tf_x0z0, np.zeros(1)).solution
        sim = Simulator(tf_model, 100.0, IntegratorOptions(abstol=1e-11, reltol=1e-11))
        x, z = tf_x0z0
        iy, iz = tf_model.output_index("y"), tf_model.output_index("z")
        ez, ey = [], []
        for i in range(n_int):
            u = sol.U[i]
            z = tf_model.consistent_algebraic(x, u, z)
            ez.append(abs(sol.y_con[2 * i, iz] - tf_model.evaluate_outputs(x, z, u)["z"]))
            x, z = sim.step(x, z, u)
            y_ref = tf_model.evaluate_outputs(x, z, u)
            ez.append(abs(sol.y_con[2 * i + 1, iz] - y_ref["z"]))
            ey.append(abs(sol.y_pred[i, iy] - y_ref["y"]))
        # degree 1 (implicit Euler) over 100 s: a visible error, so the check has
        # something to measure; the check's own IDAS error is < 1e-8
        assert max(ey) > 1e-6  # measured 1.75e-6 at the first interval
        assert sol.prediction_error["z"] == pytest.approx(max(ez), rel=1e-4, abs=1e-9)
        assert sol.prediction_error["y"] == pytest.approx(max(ey), rel=1e-4, abs=1e-9)


def test_prediction_check_with_jit_compiles_its_integrator_same_errors(
        tf_model, tf_x0z0, tmp_path, monkeypatch):
    """``jit=True`` compiles the check's IDAS (residual and Jacobian): the reported
    errors on the same plan are the uncompiled check's to round-off."""
    from lionmpc.codegen import FunctionCache
    from lionmpc.control.controller import PredictionCheck

    if not FunctionCache(tmp_path / "probe").available:
        pytest.skip("no working C compiler")
    monkeypatch.setenv("LIONMPC_CACHE_DIR", str(tmp_path / "cache"))
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 3),
                     output_bounds={"z": (-np.inf, 0.44)}, transcription="collocation",
                     collocation_degree=1, prediction_check="horizon")
    sol = NMPC(tf_model, cfg).step(0.0, *tf_x0z0, np.zeros(1)).solution
    plain = PredictionCheck(tf_model, cfg.resolve(tf_model))
    fast = PredictionCheck(tf_model, dataclasses.replace(
        cfg, jit=True, solver="sqpmethod").resolve(tf_model))
    assert not plain.options.jit and fast.options.jit
    # the compiled integrator is stored in the cache (serialized with its binary)
    assert [p.name for p in (tmp_path / "cache").glob("*.casadi")
            if p.name.startswith(f"{tf_model.name}_check")]
    a, b = plain.errors(*tf_x0z0, sol), fast.errors(*tf_x0z0, sol)
    assert a.keys() == b.keys() and a["y"] > 1e-6  # an error to measure (1.75e-6)
    for k in a:
        assert b[k] == pytest.approx(a[k], rel=1e-9, abs=1e-15), k
