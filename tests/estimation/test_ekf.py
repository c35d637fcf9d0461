"""Extended Kalman filter: output feedback on the thin film (potential measured, y estimated)."""

from __future__ import annotations

import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.estimation.ekf import ExtendedKalmanFilter
from lionmpc.models.simulator import Simulator
from lionmpc.models.thinfilm import thin_film_initial_state


def _ekf(model, y_guess):
    xg, zg = thin_film_initial_state(model, y_guess)
    return ExtendedKalmanFilter(model, 100.0, ["z"], Q_w=1e-4, R_v=(1e-3) ** 2, x0=xg, z0=zg,
                                P0=0.01, x_lb=1e-3, x_ub=1 - 1e-3)


def test_estimate_converges_on_the_model(tf_model, tf_x0z0):
    # no mismatch, noise-free: the filter recovers y from the potential alone
    sim = Simulator(tf_model, 100.0)
    ekf = _ekf(tf_model, 0.15)
    x, z, u = *tf_x0z0, np.array([0.0])
    errors = []
    for _ in range(8):
        y = np.asarray(tf_model.output_function(x, tf_model.consistent_algebraic(x, u, z), u))
        xh, _ = ekf.observe(y.ravel(), u)
        errors.append(abs(xh[0] - x[0]))
        u = np.array([2.0])
        x, z = sim.step(x, z, u)
    # initial error 0.10; with an exact model and exact measurements the error falls to
    # the linearization residue (< 1e-3) within a few samples. The first update does not
    # reach it at once: measured 0.033 after it (iterated default; textbook > 0.04)
    assert errors[0] > 0.02
    assert max(errors[4:]) < 1e-3


def test_output_feedback_closed_loop(tf_model, tf_plant_model, tf_x0z0):
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 2))
    res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, 100.0), *tf_x0z0, 40,
                          estimator=_ekf(tf_model, 0.15), measurement_noise={"z": 1e-3},
                          seed=1)
    assert res.x_hat.shape == (40, 1)
    err = np.abs(res.x_hat[:, 0] - res.x[:-1, 0])
    # the initial error of 0.10 shrinks below 0.03 within 3 samples (after the first
    # update: measured 0.033 with the iterated default, > 0.04 with the textbook one);
    # mismatched W (+10 %) leaves a small bias, so the plant settles within 0.01 of the
    # setpoint, not exactly
    assert err[0] > 0.02 and err[3:].max() < 0.03
    assert abs(res.output("y")[-1] - 0.9) < 0.01
    assert not res.fallback.any()


def test_bad_covariance():
    import casadi as ca

    from lionmpc.models.dae import DAEModel

    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    m = DAEModel(x=x, z=ca.SX(0, 1), u=u, ode=-x + u, alg=ca.SX(0, 1), outputs={"x": x})
    with pytest.raises(ValueError, match="R_v must be"):
        ExtendedKalmanFilter(m, 1.0, ["x"], Q_w=1.0, R_v=-1.0, x0=[0], z0=[], P0=1.0)
    with pytest.raises(KeyError, match="unknown output 'y'"):
        ExtendedKalmanFilter(m, 1.0, ["y"], Q_w=1.0, R_v=1.0, x0=[0], z0=[], P0=1.0)


def _cubic_model():
    import casadi as ca

    from lionmpc.models.dae import DAEModel

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    # a strongly nonlinear measurement (a cubic of the first state plus the second)
    return DAEModel(x=x, z=ca.SX(0, 1), u=u, ode=ca.vertcat(-x[0] + u, -x[1]),
                    alg=ca.SX(0, 1), outputs={"y": x[0] ** 3 + x[1]})


def test_iterated_update_is_the_map_estimate():
    from scipy.optimize import minimize

    m = _cubic_model()
    x0, P0, R = np.array([0.2, 0.1]), np.diag([0.5, 0.01]), 1e-4
    y = 1.0  # the prior predicts 0.108: a large, nonlinear correction
    one = ExtendedKalmanFilter(m, 1.0, ["y"], Q_w=1e-6, R_v=R, x0=x0, z0=[], P0=P0,
                               iterations=1)
    default = ExtendedKalmanFilter(m, 1.0, ["y"], Q_w=1e-6, R_v=R, x0=x0, z0=[], P0=P0)
    three = ExtendedKalmanFilter(m, 1.0, ["y"], Q_w=1e-6, R_v=R, x0=x0, z0=[], P0=P0,
                                 iterations=3)
    ite = ExtendedKalmanFilter(m, 1.0, ["y"], Q_w=1e-6, R_v=R, x0=x0, z0=[], P0=P0,
                               iterations=30)
    for f in (one, default, three, ite):
        f.update([y], [0.0])
    # independent reference: the MAP estimate of the prior and the one measurement (the
    # fixed point of the Gauss-Newton iteration), by scipy's BFGS at tight tolerance
    Pi = np.linalg.inv(P0)

    def cost(x):
        return (x - x0) @ Pi @ (x - x0) + (y - x[0] ** 3 - x[1]) ** 2 / R

    ref = minimize(cost, x0 + np.array([0.6, 0.0]), method="BFGS", options={"gtol": 1e-10}).x
    # the single linearization at the prior overshoots (measured x1 = 3.29 against the
    # MAP's 0.96; 2 and 3 iterations: 2.22, 1.54); 30 iterations reach the MAP within
    # the optimizer's tolerance (measured 9e-7, bound 1e-5)
    assert abs(one.x[0] - ref[0]) > 0.1
    # the default is the iterated update (3 iterations), not the textbook single step:
    # closer to the MAP than one iteration (measured 1.54 against 3.29)
    assert default.iterations == 3
    np.testing.assert_array_equal(default.x, three.x)
    assert abs(default.x[0] - ref[0]) < abs(one.x[0] - ref[0]) - 1.0
    np.testing.assert_allclose(ite.x, ref, atol=1e-5)
    # the reported innovation is the prior's, in both
    assert ite.diagnostics()["innovation y"] == pytest.approx(y - 0.2**3 - 0.1, abs=1e-12)
    assert one.diagnostics()["innovation y"] == ite.diagnostics()["innovation y"]


def test_one_iteration_is_the_plain_ekf_and_bad_iterations_are_named():
    m = _cubic_model()
    kw = {"Q_w": 1e-6, "R_v": 1e-4, "x0": [0.2, 0.1], "z0": [], "P0": np.diag([0.5, 0.01])}
    a = ExtendedKalmanFilter(m, 1.0, ["y"], iterations=1, **kw)
    a.update([1.0], [0.0])
    # the EKF's update written out: K = P C' / (C P C' + R) at the prior
    P, C = np.diag([0.5, 0.01]), np.array([[3 * 0.2**2, 1.0]])
    K = (P @ C.T) / (C @ P @ C.T + 1e-4)
    np.testing.assert_allclose(a.x, np.array([0.2, 0.1]) + K.ravel() * (1.0 - 0.108),
                               rtol=1e-12)
    with pytest.raises(ValueError, match="iterations must be an integer >= 1"):
        ExtendedKalmanFilter(m, 1.0, ["y"], iterations=0, **kw)
