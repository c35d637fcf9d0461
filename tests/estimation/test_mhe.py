"""Moving horizon estimation: thin film (potential measured, y estimated) and the P2D
(voltage measured, controller cell "paper-controller" against the "paper" plant)."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.control.recording import decode, encode
from lionmpc.estimation import ExtendedKalmanFilter, MovingHorizonEstimator
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.models.thinfilm import thin_film_initial_state

DT_TF = 100.0


def _tf_kw(model, y_guess, P0=0.01):
    xg, zg = thin_film_initial_state(model, y_guess)
    return dict(Q_w=1e-4, R_v=(1e-3) ** 2, x0=xg, z0=zg, P0=P0, x_lb=1e-3, x_ub=1 - 1e-3)


def _tf_data(model, y0, I, n, noise=0.0, seed=1):
    """Plant (IDAS) measurements of all outputs and the inputs they were taken under:
    rest before t = 0, then ``I``; the true y at each sample."""
    sim = Simulator(model, DT_TF)
    x, z = thin_film_initial_state(model, y0)
    u, rng = np.array([0.0]), np.random.default_rng(seed)
    ys, us, truth = [], [], []
    for _ in range(n):
        y = np.asarray(model.output_function(x, model.consistent_algebraic(x, u, z), u)).ravel()
        y[model.output_index("z")] += noise * rng.standard_normal()
        ys.append(y)
        us.append(u)
        truth.append(x[0])
        u = np.array([I])
        x, z = sim.step(x, z, u)
    return ys, us, np.array(truth)


def test_perfect_model_noise_free_recovers_the_state(tf_model):
    # exact model, exact measurements, initial estimate 0.10 off: the first solve is a
    # nonlinear MAP update (the EKF's linear update leaves 0.049); measured errors
    # 3.3e-5, 5e-6, 1e-6, then < 1e-6 (the prior's pull and the collocation error, one
    # degree-4 element per 100 s)
    ys, us, truth = _tf_data(tf_model, 0.05, 2.0, 8)
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=3, **_tf_kw(tf_model, 0.15))
    err = np.array([abs(mhe.observe(y, u)[0][0] - t) for y, u, t in zip(ys, us, truth,
                                                                       strict=True)])
    assert err[0] < 1e-4
    assert err[2:].max() < 5e-6
    assert mhe.failed_solves == 0
    assert all(s == "Solve_Succeeded" for s in mhe.statuses)


def test_bounds_active_mhe_beats_the_ekf(tf_model):
    # true y = 0.02 near the domain bound 1e-3, initial estimate 0.5, 1 mV noise: the
    # EKF's linear update overshoots and is projected on the bound (error -0.019 for
    # 2 samples, measured -0.019, -0.016, -0.009, -0.003), the MHE's nonlinear update
    # lands within 1e-3 at once (measured 3e-4, 6e-4, 3e-4, 9e-4); later both follow the
    # noise alike (same model, same data)
    ys, us, truth = _tf_data(tf_model, 0.02, 0.0, 10, noise=1e-3)
    kw = _tf_kw(tf_model, 0.5, P0=0.1)
    # the default (iterated, 3 Gauss-Newton steps) EKF lands closer but still on the
    # wrong side at the first sample (measured -0.0094, then 6e-4 like the MHE)
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=5, **kw)
    ekf = ExtendedKalmanFilter(tf_model, DT_TF, ["z"], iterations=1, **kw)
    ekf3 = ExtendedKalmanFilter(tf_model, DT_TF, ["z"], **kw)
    e_m, e_e, e_3, xm = [], [], [], []
    for y, u, t in zip(ys, us, truth, strict=True):
        xh = mhe.observe(y, u)[0][0]
        xm.append(xh)
        e_m.append(abs(xh - t))
        e_e.append(abs(ekf.observe(y, u)[0][0] - t))
        e_3.append(abs(ekf3.observe(y, u)[0][0] - t))
    e_m, e_e, e_3 = np.array(e_m), np.array(e_e), np.array(e_3)
    assert e_3[0] == pytest.approx(0.0094, abs=1e-3) and e_m[0] < 0.2 * e_3[0]
    assert np.all(np.array(xm) >= 1e-3)  # inside the NLP's bounds
    assert e_e[0] == pytest.approx(0.019, abs=1e-3)  # the EKF sat on the bound
    assert e_m[:4].max() < 2e-3  # measured 9e-4 + margin for the noise draw
    assert np.all(e_m[:3] < 0.2 * e_e[:3])
    assert e_m[5:].max() < 1e-3 and e_e[5:].max() < 1e-3


def test_fallback_is_the_ekf_when_every_solve_fails(tf_model):
    # one IPOPT iteration never converges from these guesses: every sample falls back
    # to the EKF step from the previous estimate and covariance, so the MHE reproduces
    # an EKF on the same data (round-off)
    ys, us, _ = _tf_data(tf_model, 0.05, 2.0, 5, noise=1e-3)
    kw = _tf_kw(tf_model, 0.15)
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=3, max_iter=1, **kw)
    ekf = ExtendedKalmanFilter(tf_model, DT_TF, ["z"], **kw)
    for y, u in zip(ys, us, strict=True):
        xm, _ = mhe.observe(y, u)
        xe, _ = ekf.observe(y, u)
        assert xm == pytest.approx(xe, abs=1e-12)
        assert mhe.covariance == pytest.approx(ekf.P, rel=1e-10)
    assert mhe.failed_solves == 5
    assert all(s.startswith("fallback (EKF): Maximum_Iterations_Exceeded")
               for s in mhe.statuses)
    assert mhe.diagnostics()["failed solves"] == 5.0


def test_an_unforeseen_error_is_recorded_and_the_next_sample_solves(tf_model, monkeypatch):
    ys, us, truth = _tf_data(tf_model, 0.05, 2.0, 6)
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=3, **_tf_kw(tf_model, 0.15))
    for y, u in zip(ys[:3], us[:3], strict=True):
        mhe.observe(y, u)

    def broken(*args, **kwargs):
        raise RuntimeError("broken parameters")

    monkeypatch.setattr(mhe._nlp, "parameters", broken)
    x_hat, _ = mhe.observe(ys[3], us[3])  # does not raise: the EKF step
    assert mhe.failed_solves == 1 and "RuntimeError: broken parameters" in mhe.statuses[-1]
    assert mhe.statuses[-1].startswith("fallback (EKF)")
    assert abs(x_hat[0] - truth[3]) < 1e-3  # the EKF from a converged estimate
    monkeypatch.undo()
    for y, u, t in zip(ys[4:], us[4:], truth[4:], strict=True):
        assert abs(mhe.observe(y, u)[0][0] - t) < 1e-5
    assert mhe.statuses[-1] == "Solve_Succeeded" and mhe.failed_solves == 1
    assert len(mhe.innovations) == len(mhe.statuses) == 6


def test_covariance_and_diagnostics(tf_model):
    ys, us, _ = _tf_data(tf_model, 0.05, 2.0, 10, noise=1e-3)
    kw = _tf_kw(tf_model, 0.15)
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=4, **kw)
    ekf = ExtendedKalmanFilter(tf_model, DT_TF, ["z"], **kw)
    d0 = mhe.diagnostics()
    assert np.isnan(d0["NIS"]) and np.isnan(d0["innovation z"])
    for y, u in zip(ys, us, strict=True):
        mhe.observe(y, u)
        ekf.observe(y, u)
    # once both track the state, the window's Riccati recursion (linearized along the
    # MHE solution) is the EKF's: measured 0.03 % apart; 2 % margin
    assert mhe.covariance.shape == (1, 1)
    assert mhe.covariance[0, 0] == pytest.approx(ekf.P[0, 0], rel=0.02)
    d = mhe.diagnostics()
    assert {"innovation z", "NIS", "innovation std z", "iterations", "solve time [s]",
            "status", "objective", "window", "failed solves"} <= set(d)
    assert d["window"] == 4.0 and d["status"] == "Solve_Succeeded"
    # the innovation is the EKF's on the same data (a priori, measured minus predicted):
    # both estimates converged, measured 6e-7 V apart (innovation 5.3e-5 V)
    assert d["innovation z"] == pytest.approx(ekf.innovations[-1][0], abs=1e-5)
    assert len(mhe.innovations) == 10


def test_state_round_trip_gives_the_same_next_estimate(tf_model):
    ys, us, _ = _tf_data(tf_model, 0.05, 2.0, 7, noise=1e-3)
    kw = _tf_kw(tf_model, 0.15)
    a = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=3, **kw)
    for y, u in zip(ys[:5], us[:5], strict=True):
        a.observe(y, u)
    snap = json.loads(json.dumps(encode(a.get_state())))  # as a record stores it
    b = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=3, **kw)
    b.set_state(decode(snap))
    for y, u in zip(ys[5:], us[5:], strict=True):
        xa, za = a.observe(y, u)
        xb, zb = b.observe(y, u)
        assert np.array_equal(xa, xb) and np.array_equal(za, zb)
        assert np.array_equal(a.covariance, b.covariance)
    assert a.iterations[-2:] == b.iterations[-2:]
    bad = a.get_state()
    bad["P"] = np.eye(2)
    with pytest.raises(ValueError, match="P and P_bar"):
        b.set_state(bad)


@pytest.mark.parametrize(("change", "match"), [
    ({"N": 0}, "N must be an integer in"), ({"N": 2.5}, "N must be"), ({"N": True}, "N must"),
    ({"x0": [0.1, 0.2]}, "x0 must hold 1"), ({"z0": []}, "z0 must hold 1"),
    ({"P0": np.eye(2)}, "P0 must be"), ({"Q_w": 0.0}, "Q_w must be positive definite"),
    ({"R_v": [1.0, 1.0]}, "R_v must be"), ({"x0": [0.9999]}, "x0 must lie within"),
    ({"x_lb": [0.0, 0.0]}, "x_lb and x_ub must be"), ({"dt": 0.0}, "dt must be"),
    ({"measured": ["nope"]}, "measured: unknown output"), ({"measured": []}, "measured must"),
    ({"collocation_degree": 0}, "collocation_degree"), ({"max_iter": 0}, "max_iter"),
    ({"tol": -1.0}, "tol must be"), ({"options": {"abstol": 1}}, "options must be"),
])
def test_bad_arguments_raise_before_any_computation(tf_model, monkeypatch, change, match):
    def boom(*args, **kwargs):
        raise AssertionError("computation started before the arguments were checked")

    monkeypatch.setattr(ca, "nlpsol", boom)
    monkeypatch.setattr("lionmpc.estimation.mhe.ExtendedKalmanFilter", boom)
    args = {"model": tf_model, "dt": DT_TF, "measured": ["z"], **_tf_kw(tf_model, 0.15)}
    args.update(change)
    with pytest.raises(ValueError, match=match):
        MovingHorizonEstimator(**args)


def test_observe_checks_its_arguments(tf_model):
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=1, **_tf_kw(tf_model, 0.15))
    with pytest.raises(ValueError, match="y_outputs must hold all 5"):
        mhe.observe([0.1], [0.0])
    with pytest.raises(ValueError, match="u_prev must hold 1"):
        mhe.observe(np.zeros(5), [0.0, 1.0])


def test_window_of_one_sample_is_an_iterated_update(tf_model):
    # N = 1: no intervals, the prior is the EKF prediction; noise-free it recovers y
    # like the longer windows (measured errors 3.3e-5, 5e-6, then <= 1e-6)
    ys, us, truth = _tf_data(tf_model, 0.05, 2.0, 6)
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=1, **_tf_kw(tf_model, 0.15))
    err = [abs(mhe.observe(y, u)[0][0] - t) for y, u, t in zip(ys, us, truth, strict=True)]
    assert max(err[2:]) < 5e-6 and mhe.failed_solves == 0


def test_mhe_in_the_closed_loop(tf_model, tf_plant_model, tf_x0z0):
    cfg = NMPCConfig(p=3, m=3, dt=DT_TF, controlled="y", setpoint=0.9, u_bounds=(0, 2))
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=5, **_tf_kw(tf_model, 0.15))
    res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, DT_TF), *tf_x0z0, 30,
                          estimator=mhe, measurement_noise={"z": 1e-3}, seed=1)
    assert res.outcome == "completed"
    err = np.abs(res.x_hat[:, 0] - res.x[:-1, 0])
    # the EKF's test gets below 0.03 after 3 samples; the MHE's first update already
    # removes the 0.10 initial error (measured max error 0.010 over the run, from the
    # +10 % W mismatch; 0.01 margin); the plant settles within 0.01 of the setpoint as
    # with the EKF (measured 0.904)
    assert err[0] < 0.01 and err.max() < 0.02
    assert abs(res.output("y")[-1] - 0.9) < 0.01
    assert mhe.failed_solves == 0 and not res.fallback.any()
    assert len(mhe.statuses) == 30


# ----- P2D: "paper-controller" model, "paper" plant (Table AIV mismatch) -------------------
SOC0, SOC_GUESS, I_CHARGE, N_P2D = 20.0, 50.0, 42.0, 30  # 2C for 15 min, 30 samples


def _p2d():
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
    from lionmpc.studies.p2d import P2DStudy

    study = P2DStudy()
    plant, model = study.cells()
    dae = model.dae
    xs = model.layout.x_slices()
    lb, ub = np.full(dae.nx, 1e-4), np.full(dae.nx, 1 - 1e-4)  # as voltage_ekf
    for key in ("c_p", "c_s", "c_n"):
        lb[xs[key]], ub[xs[key]] = 1e-3, 10.0
    return study, plant, model, DEFAULT_OPTIONS, lb, ub


def _p2d_data(plant_cell, dt, n, soc0, current, noise, seed=0, options=None):
    sim = Simulator(plant_cell.dae, dt, options)
    dae = plant_cell.dae
    x, z = plant_cell.initial_state(soc0)
    u, rng = np.array([0.0]), np.random.default_rng(seed)
    ys, us = [], []
    for _ in range(n):
        y = np.asarray(dae.output_function(x, dae.consistent_algebraic(x, u, z), u)).ravel()
        y[dae.output_index("V")] += noise * rng.standard_normal()
        ys.append(y)
        us.append(u)
        u = np.array([current])
        x, z = sim.step(x, z, u)
    return ys, us


def _soc(dae, x, z, u):
    return dae.evaluate_outputs(x, dae.consistent_algebraic(x, u, z), u)["SOC"]


@pytest.mark.slow
def test_p2d_converges_from_30_soc_points_off_under_noise():
    study, plant, model, opts, lb, ub = _p2d()
    dae = model.dae
    ys, us = _p2d_data(plant, study.dt, N_P2D, SOC0, I_CHARGE, 2e-3, options=opts)
    xg, zg = model.initial_state(SOC_GUESS)
    kw = dict(Q_w=1e-6, R_v=(2e-3) ** 2, x0=xg, z0=zg, P0=1e-2, options=opts, x_lb=lb,
              x_ub=ub)
    mhe = MovingHorizonEstimator(dae, study.dt, ["V"], N=10, **kw)
    ekf = ExtendedKalmanFilter(dae, study.dt, ["V"], **kw)
    i_soc = plant.dae.output_index("SOC")
    e_m, e_e = [], []
    for y, u in zip(ys, us, strict=True):
        e_m.append(_soc(dae, *mhe.observe(y, u), u) - y[i_soc])
        e_e.append(_soc(dae, *ekf.observe(y, u), u) - y[i_soc])
    e_m, e_e = np.array(e_m), np.array(e_e)
    assert e_m[0] == pytest.approx(30.0, abs=0.5)
    # measured: MHE +0.13 % after 10 min (sample 20), max |error| 0.51 % over the last
    # 5 min, -0.28 % at 15 min; the EKF on the same data +9.25 % and +9.12 % (it stalls:
    # the voltage is flat in SOC there and the EKF linearizes at its biased estimate).
    # Bounds: the measured value + 1 % SOC (model mismatch and solver round-off)
    assert np.abs(e_m[20:]).max() < 1.5
    assert abs(e_m[-1]) < 1.3
    assert abs(e_e[-1]) > 5.0 and np.all(np.abs(e_m[20:]) < np.abs(e_e[20:]))
    assert mhe.failed_solves == 0
    # warm-started solves: 3-6 iterations per sample once the window is full (measured)
    assert max(mhe.iterations[12:]) <= 10


@pytest.mark.slow
def test_p2d_perfect_model_noise_free():
    # the controller's own cell as plant (IDAS 1e-8), no noise, 2C, 10 SOC points off.
    # Measured: the voltage is matched (innovation 0.05 mV at the end, from -58 mV), the
    # SOC error falls 10 -> 0.81 % in 10 min (EKF on the same data: 1.47 %) and then
    # creeps down (0.90 -> 0.81 % over the last 5 samples): with the voltage alone the
    # split of lithium between the electrodes is weakly observable over a 5-min
    # window, so the prior still holds part of the initial error (Q_w = 1e-9: the same
    # 0.81 %; a window over all 20 samples, i.e. full-information estimation with the
    # same prior: 1.29 %). Bounds: measured + 0.3 % SOC, 0.15 mV.
    study, _, model, opts, lb, ub = _p2d()
    dae = model.dae
    ys, us = _p2d_data(model, study.dt, 20, SOC0, I_CHARGE, 0.0)
    xg, zg = model.initial_state(SOC0 + 10.0)
    kw = dict(Q_w=1e-6, R_v=(2e-3) ** 2, x0=xg, z0=zg, P0=1e-2, options=opts, x_lb=lb,
              x_ub=ub)
    mhe = MovingHorizonEstimator(dae, study.dt, ["V"], N=10, **kw)
    i_soc = dae.output_index("SOC")
    err, innov = [], []
    for y, u in zip(ys, us, strict=True):
        err.append(_soc(dae, *mhe.observe(y, u), u) - y[i_soc])
        innov.append(mhe.diagnostics()["innovation V"])
    err = np.array(err)
    assert abs(err[0]) == pytest.approx(8.1, abs=0.5)  # the first update: 10 -> 8.1 %
    assert np.abs(err[-5:]).max() < 1.2
    assert np.all(np.diff(err[-5:]) < 0)  # still converging
    assert np.abs(innov[-5:]).max() < 2e-4
    assert mhe.failed_solves == 0


@pytest.mark.slow
def test_p2d_collocation_interval_against_idas_1e10():
    # the MHE's discretization (one degree-4 Radau element per 30 s) against IDAS at
    # 1e-10 over one interval after a rest -> 3C (63 A/m^2) step from 20 % SOC
    study, _, model, opts, lb, ub = _p2d()
    dae = model.dae
    x0, z0 = model.initial_state(SOC0)
    mhe = MovingHorizonEstimator(dae, study.dt, ["V"], Q_w=1e-6, R_v=(2e-3) ** 2, x0=x0,
                                 z0=z0, P0=1e-2, options=opts, x_lb=lb, x_ub=ub, N=1)
    u = np.array([63.0])
    Xc, Zc = mhe._nlp.simulate(x0, z0, u)
    ref = Simulator(dae, study.dt, IntegratorOptions(abstol=1e-10, reltol=1e-10))
    xr, zr = ref.step(x0, z0, u)
    V = dae.evaluate_outputs(Xc[:, -1], Zc[:, -1], u)["V"]
    Vr = dae.evaluate_outputs(xr, zr, u)["V"]
    # measured |dV| = 0.053 mV, max |dx| = 5.0e-4 (scaled states); at 1C 0.016 mV, at
    # 8C 0.18 mV (the controller's figure); IDAS at the plant's 1e-5: 0.0004 mV.
    # Bounds: about 2x the measured values
    assert abs(V - Vr) < 1e-4
    assert np.abs(Xc[:, -1] - xr).max() < 1e-3


class _InterruptedPlant(Simulator):
    """A plant whose ``fail_at``-th step is interrupted (SIGINT)."""

    def __init__(self, *a, fail_at, **kw):
        super().__init__(*a, **kw)
        self.fail_at, self.calls = fail_at, 0

    def step_dense(self, x, z, u):
        self.calls += 1
        if self.calls > self.fail_at:
            raise KeyboardInterrupt
        return super().step_dense(x, z, u)


def test_recorded_closed_loop_resumes_to_the_same_estimates(tf_model, tf_plant_model,
                                                            tf_x0z0, tmp_path):
    cfg = NMPCConfig(p=3, m=3, dt=DT_TF, controlled="y", setpoint=0.9, u_bounds=(0, 2))

    def run(plant, **kw):
        mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=4, **_tf_kw(tf_model, 0.15))
        return run_closed_loop(NMPC(tf_model, cfg), plant, *tf_x0z0, 12, u0=0.0,
                               estimator=mhe, measurement_noise={"z": 1e-3}, seed=3, **kw)

    full = run(Simulator(tf_plant_model, DT_TF))
    part = run(_InterruptedPlant(tf_plant_model, DT_TF, fail_at=6), record=tmp_path)
    assert part.outcome == "interrupted" and part.n_steps == 6
    res = run(Simulator(tf_plant_model, DT_TF), record=tmp_path, resume=True)
    assert res.outcome == "completed" and res.n_steps == 12
    # the MHE's checkpoint (window, prior, warm start, multipliers) is restored exactly;
    # the fresh NMPC solver may differ at solver tolerance (test_recording: 2e-7 in u
    # with the EKF). Measured here: x_hat identical, max |du| = 1.5e-14; tolerances
    # 1e-9 in x_hat and u (round-off of the solver through a different call history)
    np.testing.assert_allclose(res.x_hat, full.x_hat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.u, full.u, rtol=0, atol=1e-9)


def _fd_C(model, x, z, u, name, h=1e-6):
    """dy/dx of output ``name`` by central differences, z re-solved at each point."""
    C = np.zeros((1, x.size))
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        yp, ym = (model.evaluate_outputs(xs, model.consistent_algebraic(xs, u, z), u)[name]
                  for xs in (x + e, x - e))
        C[0, i] = (yp - ym) / (2 * h)
    return C


def test_linearization_is_the_window_end(tf_model):
    # A of the window's end interval against central differences of the IDAS step from
    # the window's previous sample, C at the estimate against differences of h
    ys, us, _ = _tf_data(tf_model, 0.05, 2.0, 5, noise=1e-3)
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=3, **_tf_kw(tf_model, 0.15))
    assert mhe.linearization() == {}
    for y, u in zip(ys, us, strict=True):
        x, z = mhe.observe(y, u)
    lin = mhe.linearization()
    assert set(lin) == {"A", "C"} and lin["A"].shape == (1, 1) and lin["C"].shape == (1, 1)
    u = us[-1]
    # measured 7e-11 relative (the differences' truncation error); bound 1e-6
    np.testing.assert_allclose(lin["C"], _fd_C(tf_model, x, z, u, "z"), rtol=1e-6)
    Xs, Zs = (np.asarray(m) for m in mhe._nlp.traj_fn(mhe._w))
    sim, h = Simulator(tf_model, DT_TF), 1e-6
    xa = Xs[:, 1]  # the start of the end interval (window of 3 samples)
    za = tf_model.consistent_algebraic(xa, u, Zs[:, 1])
    A_fd = (sim.step(xa + h, za, u)[0] - sim.step(xa - h, za, u)[0]) / (2 * h)
    # collocation (one degree-4 element) against IDAS: measured relative difference
    # 4.8e-7; bound 1e-5
    np.testing.assert_allclose(lin["A"], A_fd.reshape(1, 1), rtol=1e-5)


def test_a_failed_fallback_update_is_recorded_and_counted(tf_model, monkeypatch):
    ys, us, _ = _tf_data(tf_model, 0.05, 2.0, 4)
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=3, max_iter=1,
                                 **_tf_kw(tf_model, 0.15))
    mhe.observe(ys[0], us[0])  # a fallback EKF step that works: nothing skipped
    assert mhe.skipped_updates == 0 and mhe.diagnostics()["skipped updates"] == 0.0

    def broken(*args, **kwargs):
        raise RuntimeError("broken update")

    monkeypatch.setattr(mhe._ekf, "update", broken)
    x_before, P_before = mhe.x.copy(), mhe.P.copy()
    x_hat, _ = mhe.observe(ys[1], us[1])
    assert "EKF step failed (RuntimeError: broken update)" in mhe.statuses[-1]
    assert mhe.skipped_updates == 1 and mhe.diagnostics()["skipped updates"] == 1.0
    np.testing.assert_array_equal(x_hat, x_before)  # previous estimate kept
    np.testing.assert_allclose(mhe.P, P_before + mhe.Q_w, rtol=1e-15)
    assert mhe.get_state()["skipped_updates"] == 1


def test_nis_against_an_independent_innovation_covariance(tf_model):
    # S = C P^- C' + R_v with C from central differences of h and P^- the EKF's own
    # prediction (IDAS sensitivities) on the same data: once both track the state the
    # MHE's window recursion is the EKF's (P 0.03 % apart, test above)
    ys, us, _ = _tf_data(tf_model, 0.05, 2.0, 10, noise=1e-3)
    kw = _tf_kw(tf_model, 0.15)
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=4, **kw)
    ekf = ExtendedKalmanFilter(tf_model, DT_TF, ["z"], **kw)
    for y, u in zip(ys[:-1], us[:-1], strict=True):
        mhe.observe(y, u)
        ekf.observe(y, u)
    mhe.observe(ys[-1], us[-1])
    ekf.predict(us[-1])
    z_prior = tf_model.consistent_algebraic(ekf.x, us[-1], ekf.z)
    C = _fd_C(tf_model, ekf.x, z_prior, us[-1], "z")
    S = float((C @ ekf.P @ C.T + ekf.R_v)[0, 0])
    d = mhe.diagnostics()
    # measured: the MHE's S 0.033 % below this one; bound 0.5 %
    assert d["innovation std z"] ** 2 == pytest.approx(S, rel=5e-3)
    assert d["NIS"] == pytest.approx(d["innovation z"] ** 2 / S, rel=5e-3)


def test_nis_of_the_mhe_on_a_perfect_model_is_chi_square(tf_model):
    # perfect model, no process noise in the data, measurement noise exactly R_v and an
    # initial error drawn from N(0, P0) (seeded): the 99 % chi-square bounds of the mean
    # NIS (1 degree of freedom) hold (measured mean 0.848 in [0.518, 1.669]), and a 100x
    # over-confident filter fails them
    rng = np.random.default_rng(3)
    P0, sigma, n = 1e-4, 1e-3, 40
    ys, us, _ = _tf_data(tf_model, 0.05, 1.0, n, noise=sigma, seed=5)
    kw = _tf_kw(tf_model, 0.05 + rng.normal(0.0, np.sqrt(P0)), P0=P0)
    kw.update(Q_w=1e-10, R_v=sigma**2)
    mhe = MovingHorizonEstimator(tf_model, DT_TF, ["z"], N=3, **kw)
    values = []
    for y, u in zip(ys, us, strict=True):
        mhe.observe(y, u)
        values.append(mhe.diagnostics()["NIS"])
    from lionmpc.estimation.base import nis_consistency

    check = nis_consistency(values, n_y=1, confidence=0.99)
    assert mhe.failed_solves == 0
    assert check.n_samples == n and check.consistent, check
    assert nis_consistency(np.array(values) * 100, n_y=1, confidence=0.99).overconfident
