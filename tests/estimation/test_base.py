"""The estimator protocol, the EKF's covariance/diagnostics and the NIS consistency check."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from lionmpc.estimation.base import Estimator, NISCheck, nis, nis_consistency
from lionmpc.estimation.ekf import ExtendedKalmanFilter
from lionmpc.models.simulator import Simulator
from lionmpc.models.thinfilm import thin_film_initial_state


def _tf_ekf(model, y_guess, Q_w=1e-10, P0=1e-4, R_v=(1e-3) ** 2):
    xg, zg = thin_film_initial_state(model, y_guess)
    return ExtendedKalmanFilter(model, 100.0, ["z"], Q_w=Q_w, R_v=R_v, x0=xg, z0=zg,
                                P0=P0, x_lb=1e-3, x_ub=1 - 1e-3)


def test_ekf_follows_the_protocol(tf_model):
    ekf = _tf_ekf(tf_model, 0.1)
    assert isinstance(ekf, Estimator)
    assert not isinstance(object(), Estimator)
    d = ekf.diagnostics()
    assert np.isnan(d["innovation z"]) and np.isnan(d["NIS"])  # no sample yet
    np.testing.assert_array_equal(ekf.covariance, ekf.P)
    ekf.covariance[0, 0] = 5.0  # a copy
    assert ekf.P[0, 0] == pytest.approx(1e-4)


def test_ekf_diagnostics_match_the_update(tf_model, tf_x0z0):
    ekf = _tf_ekf(tf_model, 0.10, P0=1e-4)
    x, z = tf_x0z0  # y = 0.05
    u = np.array([0.0])
    y = np.asarray(tf_model.output_function(x, tf_model.consistent_algebraic(x, u, z), u))
    xg, zg = thin_film_initial_state(tf_model, 0.10)
    z_hat = tf_model.evaluate_outputs(xg, tf_model.consistent_algebraic(xg, u, zg), u)["z"]
    P_prior = ekf.P.copy()
    ekf.observe(y.ravel(), u)
    d = ekf.diagnostics()
    # C independently: central differences of h, z re-solved at each point (the
    # algebraic state eliminated as the model defines it), at the prior estimate
    zc = tf_model.consistent_algebraic(xg, u, zg)
    h = 1e-6
    zp, zm = (tf_model.evaluate_outputs(xs, tf_model.consistent_algebraic(xs, u, zc), u)["z"]
              for xs in (xg + h, xg - h))
    C = np.array([[(zp - zm) / (2 * h)]])
    S = C @ P_prior @ C.T + (1e-3) ** 2  # R_v as given to _tf_ekf
    z_meas = y.ravel()[tf_model.output_index("z")]
    assert d["innovation z"] == pytest.approx(z_meas - z_hat, rel=1e-9)
    # the differences' truncation/round-off: S measured 3.2e-11 relative from the EKF's
    # (exact AD) S; bound 1e-8
    assert d["NIS"] == pytest.approx(d["innovation z"] ** 2 / S[0, 0], rel=1e-8)
    assert d["innovation std z"] == pytest.approx(np.sqrt(S[0, 0]), rel=1e-8)
    # 0.05 wrong in y with a prior std of 0.01: a 5-sigma error in y (NIS 25 if z were
    # linear in y; measured 40 through the nonlinear potential); a consistent shot is < 9
    assert d["NIS"] > 9


def test_nis_of_a_consistent_filter_within_chi_square_bounds(tf_model, tf_x0z0):
    # perfect model, no process noise, measurement noise exactly R_v and an initial
    # error drawn from N(0, P0): the filter is consistent, so the mean NIS of the run
    # lies within the 99 % chi-square bounds (a check that fails 1 % of the time for a
    # random seed; this seed is fixed, so the test is deterministic)
    rng = np.random.default_rng(3)
    P0, sigma = 1e-4, 1e-3
    x, z = tf_x0z0
    y0 = float(x[0]) + rng.normal(0.0, np.sqrt(P0))
    ekf = _tf_ekf(tf_model, y0, P0=P0, R_v=sigma**2)
    sim = Simulator(tf_model, 100.0)
    u, values = np.array([0.0]), []
    for _ in range(40):
        y = np.asarray(tf_model.output_function(x, tf_model.consistent_algebraic(x, u, z), u))
        y = y.ravel().copy()
        y[tf_model.output_index("z")] += rng.normal(0.0, sigma)
        ekf.observe(y, u)
        values.append(ekf.diagnostics()["NIS"])
        u = np.array([1.0])
        x, z = sim.step(x, z, u)
    check = nis_consistency(values, n_y=1, confidence=0.99)
    assert check.n_samples == 40 and check.consistent, check
    # an overconfident filter (R_v 100x too small) on the same data fails the check
    assert nis_consistency(np.array(values) * 100, n_y=1, confidence=0.99).overconfident


def test_nis_consistency_bounds():
    check = nis_consistency(np.full(10, 0.5), n_y=2, confidence=0.95)
    assert isinstance(check, NISCheck)
    assert check.lower == pytest.approx(chi2.ppf(0.025, 20) / 10)
    assert check.upper == pytest.approx(chi2.ppf(0.975, 20) / 10)
    assert check.mean == 0.5 and not check.consistent  # E[NIS] = n_y = 2, lower 0.96
    w = nis_consistency([100.0] * 5 + [1.0] * 10, n_y=1, window=10)
    assert w.n_samples == 10 and w.mean == 1.0 and w.consistent
    assert nis_consistency([np.nan, 1.0], n_y=1).n_samples == 1
    assert nis([2.0], [[4.0]]) == pytest.approx(1.0)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"n_y": 0}, "n_y must be >= 1"),
    ({"n_y": 1, "confidence": 1.0}, "confidence must be in"),
    ({"n_y": 1, "window": 0}, "window must be >= 1"),
])
def test_nis_consistency_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        nis_consistency([1.0, 2.0], **kwargs)


def test_nis_bad_arguments():
    with pytest.raises(ValueError, match="no finite NIS"):
        nis_consistency([np.nan], n_y=1)
    with pytest.raises(ValueError, match=">= 0"):
        nis_consistency([-1.0], n_y=1)
    with pytest.raises(ValueError, match="S must be 2x2"):
        nis([1.0, 2.0], [[1.0]])
