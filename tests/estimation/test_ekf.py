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
    # the linearization residue (< 1e-3) within a few samples
    assert errors[0] > 0.04
    assert max(errors[4:]) < 1e-3


def test_output_feedback_closed_loop(tf_model, tf_plant_model, tf_x0z0):
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 2))
    res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, 100.0), *tf_x0z0, 40,
                          estimator=_ekf(tf_model, 0.15), measurement_noise={"z": 1e-3},
                          seed=1)
    assert res.x_hat.shape == (40, 1)
    err = np.abs(res.x_hat[:, 0] - res.x[:-1, 0])
    # the initial error of 0.10 shrinks below 0.03 within 3 samples; mismatched W (+10 %)
    # leaves a small bias, so the plant settles within 0.01 of the setpoint, not exactly
    assert err[0] > 0.04 and err[3:].max() < 0.03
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
