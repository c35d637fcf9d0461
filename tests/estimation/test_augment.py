"""Bias removal: augmented models (parameter factors, output disturbance), the wrapper
that returns the physical state, the observability flag, and the P2D mismatch runs."""

from __future__ import annotations

import json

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
    # through the JSON encoding of the closed loop's checkpoints
    from lionmpc.control.recording import decode, encode

    est2.set_state(decode(json.loads(json.dumps(encode(snap)))))
    again = [est2.observe(ys[k], [1.0])[0] for k in range(4, 8)]
    np.testing.assert_array_equal(np.array(cont), np.array(again))
    assert est2.diagnostics() == est.diagnostics()


def test_wrapper_in_the_closed_loop(tf_model, tf_plant_model, tf_x0z0):
    # the thin-film output-feedback loop of test_ekf, its estimator wrapped: the
    # controller gets the physical state (1 entry), the loop records it
    from lionmpc.control import NMPC, NMPCConfig, run_closed_loop

    est, _ = _tf_wrapped(tf_model)
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 2))
    res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, 100.0), *tf_x0z0,
                          20, estimator=est, measurement_noise={"z": 1e-3}, seed=1)
    assert res.x_hat.shape == (20, 1)
    err = np.abs(res.x_hat[:, 0] - res.x[:-1, 0])
    # initial error 0.10; the plain EKF of test_ekf is within 0.03 after 3 samples.
    # The plant's W is 10 % off, a capacity error a voltage bias cannot represent: the
    # bias state trades against y. Measured with the default (iterated, 3 iterations)
    # update: 0.004 at the first sample, up to 0.066 while charging, 0.0064..0.0126 in
    # the last 4 samples (bias estimate still moving, 1.9 mV); the textbook update
    # (iterations=1) measured up to 0.097 and 1e-4..1e-3 in the last 4 samples: here the
    # iterated update settles slower. Bounds 2x the measured values
    assert err[-4:].max() < 0.025
    assert err.max() < 0.14
    assert not res.fallback.any()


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


# ----- the P2D mismatch: plant Table AIII (n_r = 10), model Table AIV (n_r = 4) -------------
N_STEPS = 30  # 15 min at dt = 30 s
SOC0 = 40.0


@pytest.fixture(scope="module")
def p2d_charge():
    """The plant's charge, measured every 30 s: 63 A/m^2 until 4.15 V, then tapered
    (``I <- I (1 - (V - 4.15) / 0.1)``, a CV-like end, V <= 4.18 V), from SOC 40 %.
    Returns (model cell, measured outputs incl. 2 mV voltage noise, inputs, true SOC)."""
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
    from lionmpc.studies.p2d.config import P2DStudy

    plant_cell, model_cell = P2DStudy().cells()
    pd = plant_cell.dae
    sim = Simulator(pd, DT, DEFAULT_OPTIONS)
    x, z = plant_cell.initial_state(SOC0)
    rng = np.random.default_rng(1)
    u_prev, current, Y, U, soc = np.array([0.0]), 63.0, [], [], []
    iv = pd.output_index("V")
    for _ in range(N_STEPS):
        z = pd.consistent_algebraic(x, u_prev, z)
        y = _y(pd, x, z, u_prev)
        soc.append(y[pd.output_index("SOC")])
        if y[iv] > 4.15:
            current = max(current * (1.0 - (y[iv] - 4.15) / 0.1), 2.0)
        y[iv] += rng.normal(0.0, 2e-3)
        Y.append(y)
        u_prev = np.array([current])
        U.append(u_prev)
        x, z = sim.step(x, z, u_prev)
    return model_cell, Y, U, np.array(soc)


def _soc_errors(est, model_cell, Y, U, soc):
    md = model_cell.dae
    err, u_prev = [], np.array([0.0])
    for y, u in zip(Y, U, strict=True):
        xh, zh = est.observe(y, u_prev)
        err.append(md.evaluate_outputs(xh, zh, u_prev)["SOC"])
        u_prev = u
    return np.array(err) - soc


@pytest.mark.slow
def test_parameter_estimation_removes_the_soc_bias(p2d_charge):
    # initial estimate 30 SOC points high (70 % for a cell at 40 %); plain EKF against
    # joint estimation of Ds_p and k_p (the default bias removal)
    from lionmpc.estimation.base import nis_consistency

    model_cell, Y, U, soc = p2d_charge
    plain = p2d_voltage_estimator(model_cell, DT, SOC0 + 30.0, (2e-3) ** 2, bias=None)
    joint = p2d_voltage_estimator(model_cell, DT, SOC0 + 30.0, (2e-3) ** 2)
    e_plain = _soc_errors(plain, model_cell, Y, U, soc)
    nis, nis_pseudo = [], []
    md, e_joint, u_prev = model_cell.dae, [], np.array([0.0])
    for y, u in zip(Y, U, strict=True):
        xh, zh = joint.observe(y, u_prev)
        e_joint.append(md.evaluate_outputs(xh, zh, u_prev)["SOC"])
        nis.append(joint.diagnostics()["NIS"])
        nis_pseudo.append(joint.diagnostics()["NIS pseudo"])
        u_prev = u
    e_joint = np.array(e_joint) - soc
    par = joint.parameters
    ds, k = (par["Positive particle diffusivity [m2.s-1]"],
             par["Positive electrode reaction rate constant [m2.5.mol-0.5.s-1]"])
    # measured (loaded machine, seed 1): plain 2.14 points at 10 min and 1.35 at 15 min;
    # joint 0.037 and -0.11, mean |error| over the last 5 min 7.2x smaller; Ds_p 1.976e-14
    # (true 2e-14, model 2.4e-14); k_p 7.49e-10 (true 6.31e-10, model 7.57e-10): the
    # voltage of this charge barely tells k_p; NIS mean 0.53, below the 95 % chi-square
    # bounds [1.22, 2.97] of 2 degrees of freedom (see the NIS check below)
    assert e_plain[20] > 1.5  # the bias exists (the 2.4-point EKF bias of issue 11)
    assert abs(e_joint[20]) < 1.0  # requirement: within 2 points after 10 min
    assert abs(e_joint[-1]) < 0.5  # requirement: within 1 point at the end
    ratio = np.abs(e_plain[20:]).mean() / np.abs(e_joint[20:]).mean()
    assert ratio > 4
    assert abs(ds - 2e-14) / 2e-14 < 0.05  # started 20 % off
    assert abs(k - 6.3066e-10) <= 1.1 * abs(7.567e-10 - 6.3066e-10)  # no worse than nominal
    # the NIS on the real measurement (V, 1 degree of freedom): the inventory
    # pseudo-measurement's innovation is ~0 by construction and is reported apart
    # (measured mean "NIS pseudo" 2.2e-5); counted as a 2nd degree of freedom it put the
    # mean 0.53 below the bounds [1.22, 2.97]. Measured on V alone: mean 0.520 within the
    # 95 % bounds [0.480, 1.708] (near the lower one: the tuned Q_w is generous)
    check = nis_consistency(nis[10:], n_y=1)
    assert check.lower <= check.mean <= check.upper, check
    assert np.nanmean(nis_pseudo[10:]) < 1e-3
    assert joint.diagnostics()["weakly observable"] == 0.0  # 2 mV sensor: never flagged


def test_nis_with_a_pseudo_measurement_is_on_the_real_measurement(tf_model, tf_x0z0):
    # perfect thin-film model, z measured with noise exactly R_v, an initial error drawn
    # from N(0, P0) (seeded), and a pseudo-measurement with zero innovation by
    # construction (the applied current, an output equal to the constant input): the
    # "NIS" reported is on z alone, chi-square with 1 degree of freedom, and the
    # pseudo-measurement's apart ("NIS pseudo")
    from lionmpc.estimation.base import nis_consistency

    rng = np.random.default_rng(3)
    P0, sigma, n = 1e-4, 1e-3, 40
    x, z = tf_x0z0
    u = np.array([1.0])
    aug = output_disturbance(tf_model, ("z",))
    xg, zg = thin_film_initial_state(tf_model, float(x[0]) + rng.normal(0.0, np.sqrt(P0)))
    i_app = tf_model.evaluate_outputs(x, tf_model.consistent_algebraic(x, u, z), u)["I_app"]
    inner = ExtendedKalmanFilter(aug.dae, 100.0, ["z", "I_app"], Q_w=[1e-10, 1e-14],
                                 R_v=[sigma**2, 1e-12], x0=aug.augment(xg), z0=zg,
                                 P0=[P0, 1e-12], x_lb=[1e-3, -0.1], x_ub=[1 - 1e-3, 0.1])
    est = AugmentedEstimator(inner, aug, pseudo_measurements={"I_app": i_app})
    sim = Simulator(tf_model, 100.0)
    real, both, pseudo = [], [], []
    for _ in range(n):
        y = _y(tf_model, x, tf_model.consistent_algebraic(x, u, z), u)
        y[tf_model.output_index("z")] += rng.normal(0.0, sigma)
        est.observe(y, u)
        d = est.diagnostics()
        real.append(d["NIS"])
        pseudo.append(d["NIS pseudo"])
        both.append(inner.diagnostics()["NIS"])  # the inner filter's, over 2 outputs
        x, z = sim.step(x, z, u)
    # measured: mean NIS on z 1.42 within the 99 % bounds of 1 dof [0.518, 1.669]; the
    # pseudo-measurement's NIS 0 at every sample, so the inner 2-output quadratic form is
    # the same number, which as 2 dof would be judged against [1.28, 2.91] (expected
    # mean 2): the degrees of freedom, not the value, are what the fix changes
    check = nis_consistency(real, n_y=1, confidence=0.99)
    assert check.n_samples == n and check.lower <= check.mean <= check.upper, check
    assert np.max(pseudo) < 1e-20  # zero innovation
    np.testing.assert_allclose(real, both, rtol=1e-12)
