"""Bias removal: augmented models (parameter factors, output disturbance), the wrapper
that returns the physical state, the observability flag, and the P2D mismatch runs."""

from __future__ import annotations

import numpy as np
import pytest

from lionmpc.estimation.augment import (
    AugmentedEstimator,
    AugmentedModel,
    output_disturbance,
    p2d_voltage_estimator,
    parameter_augmentation,
)
from lionmpc.estimation.base import Estimator
from lionmpc.estimation.ekf import ExtendedKalmanFilter
from lionmpc.estimation.observability import ObservabilityMonitor, p2d_soc_direction
from lionmpc.models.p2d import P2DCell, P2DDiscretization, P2DParameters
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.models.thinfilm import thin_film_initial_state

DT = 30.0


@pytest.fixture(scope="module")
def small_cells():
    """(model, plant) cells on the same coarse grid: Table AIV's model, Table AIII's plant."""
    d = P2DDiscretization.uniform(2, n_r=3)
    return (P2DCell(P2DParameters.table_aiv_model(), d, name="model"),
            P2DCell(P2DParameters.table_aiii(), d, name="plant"))


def _y(dae, x, z, u):
    return np.asarray(dae.output_function(x, z, u)).ravel()


# ----- augmented models ------------------------------------------------------------------
def test_factors_at_one_reproduce_the_model(small_cells):
    cell = small_cells[0]
    aug = parameter_augmentation(cell, ("Ds_p", "k_p"))
    assert aug.dae.nx == cell.dae.nx + 2 and aug.dae.nz == cell.dae.nz
    assert aug.labels == ("Positive particle diffusivity [m2.s-1]",
                          "Positive electrode reaction rate constant [m2.5.mol-0.5.s-1]")
    # fixed-step collocation: both models take the same steps (IDAS' error control
    # would weigh the extra states and choose other steps: 8e-6 V apart at 1e-8 tol)
    opts = IntegratorOptions(method="collocation", finite_elements=4, degree=3)
    sim, sim_aug = Simulator(cell.dae, DT, opts), Simulator(aug.dae, DT, opts)
    x, z = cell.initial_state(30.0)
    xa, za = aug.augment(x), z.copy()
    u = np.array([40.0])
    worst = 0.0
    for _ in range(3):
        z, za = cell.dae.consistent_algebraic(x, u, z), aug.dae.consistent_algebraic(xa, u, za)
        worst = max(worst, np.max(np.abs(_y(cell.dae, x, z, u) - _y(aug.dae, xa, za, u))))
        # the same point in both: the equations agree to round-off
        ya = _y(aug.dae, aug.augment(x), z, u)
        assert np.max(np.abs(ya - _y(cell.dae, x, z, u))) < 1e-12
        x, z = sim.step(x, z, u)
        xa, za = sim_aug.step(xa, za, u)
        assert np.max(np.abs(xa[-2:])) < 1e-15  # zero dynamics of the log factors
    # outputs (V [V], SOC [%], ...) along a 90 s charge agree to the bound asked of the
    # augmentation, 1e-10 (measured 9e-13: round-off of the Newton solves; x 3e-15)
    assert worst < 1e-10
    assert np.max(np.abs(x - xa[:-2])) < 1e-10


def test_factors_reproduce_a_cell_with_those_parameters(small_cells):
    # independent reference: the plant's cell built from Table AIII on the same grid
    model, plant = small_cells
    aug = parameter_augmentation(model, ("Ds_p", "k_p"))
    phi = np.log([plant.params.Ds_p / model.params.Ds_p, plant.params.k_p / model.params.k_p])
    np.testing.assert_allclose(aug.to_physical(phi), [2e-14, 6.3066e-10], rtol=1e-14)
    x, z = plant.initial_state(50.0)
    u = np.array([63.0])
    zp = plant.dae.consistent_algebraic(x, u, z)
    za = aug.dae.consistent_algebraic(aug.augment(x, phi), u, z)
    np.testing.assert_allclose(za, zp, atol=1e-10)
    ya, yp = _y(aug.dae, aug.augment(x, phi), za, u), _y(plant.dae, x, zp, u)
    assert np.max(np.abs(ya - yp)) < 1e-10
    ode_a = np.asarray(aug.dae.dae_function(aug.augment(x, phi), za, u)[0]).ravel()
    ode_p = np.asarray(plant.dae.dae_function(x, zp, u)[0]).ravel()
    np.testing.assert_allclose(ode_a[:-2], ode_p, rtol=1e-9, atol=1e-12)
    # and the model's own factors (phi = 0) give a different voltage under current
    y0 = _y(aug.dae, aug.augment(x), aug.dae.consistent_algebraic(aug.augment(x), u, z), u)
    assert abs(y0[0] - yp[0]) > 1e-3


def test_output_disturbance_on_the_thin_film(tf_model, tf_x0z0):
    aug = output_disturbance(tf_model, ("z",))
    assert tf_model.label("z") == "Interface potential [V]"
    assert aug.labels == ("Interface potential bias [V]",)
    x, z = tf_x0z0
    u = np.array([1.0])
    zc = tf_model.consistent_algebraic(x, u, z)
    y = _y(tf_model, x, zc, u)
    ya = _y(aug.dae, aug.augment(x, [0.01]), zc, u)
    iz = tf_model.output_index("z")
    assert ya[iz] - y[iz] == pytest.approx(0.01, abs=1e-14)
    np.testing.assert_array_equal(np.delete(ya, iz), np.delete(y, iz))


def test_output_disturbance_removes_a_sensor_offset_on_the_thin_film(tf_model, tf_x0z0):
    # the plant is the model, but its potential sensor reads 5 mV high: the plain EKF
    # explains the offset with a wrong y, the disturbance model absorbs it
    sim = Simulator(tf_model, 100.0)
    offset, iz = 5e-3, tf_model.output_index("z")
    xg, zg = thin_film_initial_state(tf_model, 0.15)
    aug = output_disturbance(tf_model, ("z",))
    est = {
        "plain": ExtendedKalmanFilter(tf_model, 100.0, ["z"], Q_w=1e-6, R_v=1e-6, x0=xg,
                                      z0=zg, P0=0.01, x_lb=1e-3, x_ub=1 - 1e-3),
        "bias": AugmentedEstimator(ExtendedKalmanFilter(
            aug.dae, 100.0, ["z"], Q_w=[1e-6, 1e-8], R_v=1e-6, x0=aug.augment(xg), z0=zg,
            P0=[0.01, 0.01 ** 2], x_lb=[1e-3, -0.1], x_ub=[1 - 1e-3, 0.1]), aug),
    }
    x, z = tf_x0z0
    u, err = np.array([0.0]), {k: [] for k in est}
    for k in range(30):
        y = _y(tf_model, x, tf_model.consistent_algebraic(x, u, z), u)
        y[iz] += offset
        for name, e in est.items():
            err[name].append(e.observe(y.copy(), u)[0][0] - x[0])
        u = np.array([1.0 if k < 15 else 0.0])  # charge to y = 0.47, then rest
        x, z = sim.step(x, z, u)
    plain, bias = np.abs(err["plain"][-10:]).max(), np.abs(err["bias"][-10:]).max()
    # measured over the last 10 samples: plain 0.044 in y, with the disturbance 6e-4,
    # bias estimate 4.995 mV; the bounds leave a factor of ~4 (plain) and ~7 (ratio)
    assert plain > 0.01
    assert bias < plain / 10
    assert est["bias"].parameters[aug.labels[0]] == pytest.approx(offset, abs=1.5e-3)


# ----- the wrapper -------------------------------------------------------------------------
def _tf_wrapped(tf_model, y_guess=0.15):
    aug = output_disturbance(tf_model, ("z",))
    xg, zg = thin_film_initial_state(tf_model, y_guess)
    inner = ExtendedKalmanFilter(aug.dae, 100.0, ["z"], Q_w=[1e-6, 1e-8], R_v=1e-6,
                                 x0=aug.augment(xg), z0=zg, P0=[0.01, 1e-4],
                                 x_lb=[1e-3, -0.1], x_ub=[1 - 1e-3, 0.1])
    mon = ObservabilityMonitor(aug.dae, ["z"], 1e-6, [1.0], quantity="y [-]", window=3,
                               threshold=0.01)
    return AugmentedEstimator(inner, aug, mon), aug


def test_wrapper_follows_the_protocol_and_resumes(tf_model, tf_x0z0):
    est, aug = _tf_wrapped(tf_model)
    assert isinstance(est, Estimator)
    sim = Simulator(tf_model, 100.0)
    x, z = tf_x0z0
    u = np.array([0.0])
    ys = []
    for _ in range(8):
        ys.append(_y(tf_model, x, tf_model.consistent_algebraic(x, u, z), u))
        u = np.array([1.0])
        x, z = sim.step(x, z, u)
    out = []
    for k in range(4):
        out.append(est.observe(ys[k], [0.0] if k == 0 else [1.0]))
    assert out[-1][0].shape == (1,)  # the physical state only
    assert est.covariance.shape == (1, 1)
    assert est.covariance[0, 0] == est.inner.P[0, 0]
    d = est.diagnostics()
    for key in ("innovation z", "NIS", "weakly observable", "resolution y [-]",
                aug.labels[0], "std " + aug.labels[0]):
        assert key in d
    snap = est.get_state()
    cont = [est.observe(ys[k], [1.0])[0] for k in range(4, 8)]
    est2, _ = _tf_wrapped(tf_model, 0.4)
    est2.set_state(snap)
    again = [est2.observe(ys[k], [1.0])[0] for k in range(4, 8)]
    np.testing.assert_array_equal(np.array(cont), np.array(again))
    assert est2.diagnostics() == est.diagnostics()


def test_wrapper_bad_arguments(tf_model, small_cells):
    aug = output_disturbance(tf_model, ("z",))
    xg, zg = thin_film_initial_state(tf_model, 0.1)
    other = ExtendedKalmanFilter(tf_model, 100.0, ["z"], Q_w=1e-6, R_v=1e-6, x0=xg, z0=zg,
                                 P0=0.01)
    with pytest.raises(ValueError, match=r"inner must run on augmented\.dae"):
        AugmentedEstimator(other, aug)
    with pytest.raises(TypeError, match="Estimator protocol"):
        AugmentedEstimator(object(), aug)
    with pytest.raises(TypeError, match="AugmentedModel"):
        AugmentedEstimator(other, tf_model)
    est, _ = _tf_wrapped(tf_model)
    with pytest.raises(ValueError, match="x_aug must have 0 or 2"):
        est.set_state({"inner": est.inner.get_state(), "x_aug": [1.0, 2.0, 3.0]})
    with pytest.raises(ValueError, match="extra must have 1"):
        aug.augment(xg, [0.0, 1.0])
    with pytest.raises(KeyError, match="unknown output 'W'"):
        output_disturbance(tf_model, ("W",))
    with pytest.raises(ValueError, match="distinct outputs"):
        output_disturbance(tf_model, ("z", "z"))
    cell = small_cells[0]
    for names in ((), ("Ds_p", "Ds_p"), ("eps_p",)):
        with pytest.raises(ValueError, match="names must be distinct parameters among"):
            parameter_augmentation(cell, names)
    with pytest.raises(TypeError, match="P2DCell"):
        parameter_augmentation(tf_model, ("Ds_p",))
    with pytest.raises(ValueError, match="bias must be None or one of"):
        p2d_voltage_estimator(cell, DT, 50.0, 4e-6, bias="offset")
    with pytest.raises(ValueError, match="parameter_std must be > 0"):
        p2d_voltage_estimator(cell, DT, 50.0, 4e-6, parameter_std=0.0)
    with pytest.raises(ValueError, match="inventory_std must be None or > 0"):
        p2d_voltage_estimator(cell, DT, 50.0, 4e-6, inventory_std=-1.0)
    assert isinstance(aug, AugmentedModel)


# ----- observability ---------------------------------------------------------------------
@pytest.mark.parametrize(("soc", "flagged"), [(35.0, True), (90.0, False)])
def test_observability_flag_flat_and_steep_ocv(small_cells, soc, flagged):
    # a 10 mV voltage sensor on a rested cell: the OCV slope is 2.8 mV per SOC point at
    # 35 % (the graphite plateau) and 13 mV per point at 90 % (module docstring); over
    # 10 samples the resolvable SOC offset is 10 / (slope sqrt(10)): 1.1 vs 0.24 points
    cell = small_cells[0]
    v = p2d_soc_direction(cell)
    mon = ObservabilityMonitor(cell.dae, ["V"], (10e-3) ** 2, v, window=10, threshold=1.0)
    x, z = cell.initial_state(soc)
    u = np.array([0.0])
    z = cell.dae.consistent_algebraic(x, u, z)
    for _ in range(10):
        mon.push(x, z, u)
    slope = (cell.params.ocv_at_soc(soc + 0.5) - cell.params.ocv_at_soc(soc - 0.5))
    assert mon.resolution == pytest.approx(10e-3 / (slope * np.sqrt(10)), rel=0.05)
    d = mon.diagnostics()
    assert d["weakly observable"] == (1.0 if flagged else 0.0)
    assert bool(mon.messages) == flagged
    if flagged:
        assert "weakly observable" in d["observability message"]
        assert len(mon.messages) == 1  # recorded at the onset only


def test_observability_monitor_bad_arguments(tf_model):
    with pytest.raises(ValueError, match="R_v must be a positive definite"):
        ObservabilityMonitor(tf_model, ["z"], 0.0, [1.0])
    with pytest.raises(ValueError, match="direction must be a nonzero"):
        ObservabilityMonitor(tf_model, ["z"], 1.0, [0.0])
    with pytest.raises(ValueError, match="window must be >= 1"):
        ObservabilityMonitor(tf_model, ["z"], 1.0, [1.0], window=0)
    with pytest.raises(ValueError, match="threshold must be > 0"):
        ObservabilityMonitor(tf_model, ["z"], 1.0, [1.0], threshold=0.0)
