"""Fault injection: whatever fails inside a run, run_closed_loop returns, keeps every
completed step (in memory and in the record folder) and says why it stopped."""

from __future__ import annotations

import json

import numpy as np
import pytest
from loop_cases import TF_DT, FaultyPlant, thinfilm_config, thinfilm_models

from lionmpc.control import NMPC, ClosedLoopResult, run_closed_loop
from lionmpc.control.recording import read_table
from lionmpc.control.result import OUTCOMES
from lionmpc.models.simulator import SimulationError, Simulator
from lionmpc.models.thinfilm import thin_film_initial_state

K = 3  # the step at which the fault is injected: steps 0..K-1 complete
SUB = 2  # plant substeps: SUB + 1 dense points per step


@pytest.fixture(scope="module")
def tf():
    model, plant_model = thinfilm_models()
    return model, plant_model, thin_film_initial_state(plant_model, 0.05)


def _check_kept(res, folder, n, outcome, text):
    """``n`` completed steps in memory and on disk, the outcome and reason stored."""
    assert res.outcome == outcome and outcome in OUTCOMES
    assert res.n_steps == n and res.x.shape[0] == n + 1 and len(res.t_dense) == n * (SUB + 1)
    assert text in res.stop_reason
    side = json.loads((folder / "run.json").read_text())
    assert side["outcome"] == outcome and text in side["stop_reason"]
    assert side["n_steps_done"] == n and side["n_steps_requested"] == 10
    assert len(read_table(folder / "steps.csv")) == n
    assert len(read_table(folder / "dense.csv")) == n * (SUB + 1)
    back = ClosedLoopResult.load(folder)
    assert back.outcome == outcome and back.stop_reason == res.stop_reason
    np.testing.assert_array_equal(back.u, res.u)
    np.testing.assert_array_equal(back.x, res.x)
    np.testing.assert_array_equal(back.y_dense, res.y_dense)


@pytest.mark.parametrize("exc, outcome, text", [
    (SimulationError("left the domain"), "plant failed", "left the domain"),
    (RuntimeError("IDAS exploded"), "plant failed", "RuntimeError: IDAS exploded"),
    (OSError("disk gone"), "plant failed", "OSError: disk gone"),
    (MemoryError(), "plant failed", "MemoryError"),
    (KeyboardInterrupt(), "interrupted", "interrupted by SIGINT"),
])
def test_plant_error_at_step_k_keeps_k_steps(tf, tmp_path, exc, outcome, text):
    model, plant_model, (x0, z0) = tf
    plant = FaultyPlant(plant_model, TF_DT, substeps=SUB, fail_at=K, exc=exc)
    res = run_closed_loop(NMPC(model, thinfilm_config()), plant, x0, z0, 10, record=tmp_path)
    _check_kept(res, tmp_path, K, outcome, text)
    assert f"t = {K * TF_DT:g} s" in res.stop_reason
    assert res.interrupted == ("SIGINT" if outcome == "interrupted" else None)


def _nan_estimator(at: int, exc: BaseException | None = None):
    calls = []

    def est(x, z):
        calls.append(1)
        if len(calls) - 1 == at:
            if exc is not None:
                raise exc
            return np.full_like(x, np.nan), z
        return x, z
    return est


@pytest.mark.parametrize("at", [0, K])
def test_nan_estimate(tf, tmp_path, at):
    model, plant_model, (x0, z0) = tf
    res = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT,
                          substeps=SUB), x0, z0, 10, estimator=_nan_estimator(at),
                          record=tmp_path)
    _check_kept(res, tmp_path, at, "estimator failed", "x_hat is not finite")


def test_estimator_linalg_error(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    est = _nan_estimator(K, np.linalg.LinAlgError("Singular matrix"))
    res = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT,
                          substeps=SUB), x0, z0, 10, estimator=est, record=tmp_path)
    _check_kept(res, tmp_path, K, "estimator failed", "LinAlgError: Singular matrix")


def test_stop_callback_raises(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    calls = []

    def stop(y):
        calls.append(y)
        if len(calls) == K:  # called before steps 1, 2, ...: the K-th call is before step K
            raise KeyError("SOC")
        return False

    res = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT,
                          substeps=SUB), x0, z0, 10, stop=stop, record=tmp_path)
    _check_kept(res, tmp_path, K, "callback failed", "stop callback failed")
    # the callback saw the plant outputs at the end of each interval (the left limit)
    assert calls[0]["y"] == pytest.approx(res.y_dense[SUB, 0], abs=0)


def test_stop_condition_is_a_reason(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    res = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT,
                          substeps=SUB), x0, z0, 10, stop=lambda y: y["y"] > 0.3,
                          record=tmp_path)
    k = int(np.argmax(res.y_dense[SUB::SUB + 1, 0] > 0.3)) + 1  # first step after y > 0.3
    _check_kept(res, tmp_path, k, "stop condition", "stop condition met")


def test_setpoint_callable_returns_nan_mid_run(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    t_bad = 600.0  # the horizon (p = 3) reaches it at step 3

    def sp(t):
        return 0.9 if t < t_bad else float("nan")

    res = run_closed_loop(NMPC(model, thinfilm_config(setpoint=sp)),
                          Simulator(plant_model, TF_DT, substeps=SUB), x0, z0, 10,
                          record=tmp_path)
    _check_kept(res, tmp_path, K, "callback failed", "setpoint is not finite at t = 600 s")


@pytest.mark.parametrize("exc", [ValueError("bad shape"), RuntimeError("Function::stats")])
def test_controller_whose_solve_raises(tf, tmp_path, exc):
    model, plant_model, (x0, z0) = tf
    ctrl = NMPC(model, thinfilm_config())
    solve, calls = ctrl.transcription.solve, []

    def failing_solve(*args, **kw):
        calls.append(1)
        if len(calls) - 1 == K:
            raise exc
        return solve(*args, **kw)

    ctrl.transcription.solve = failing_solve
    res = run_closed_loop(ctrl, Simulator(plant_model, TF_DT, substeps=SUB), x0, z0, 10,
                          record=tmp_path)
    _check_kept(res, tmp_path, K, "controller failed", f"{type(exc).__name__}: {exc}")


def test_failed_first_solve_keeps_nothing_but_says_why(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    ctrl = NMPC(model, thinfilm_config())

    def failing_solve(*args, **kw):
        raise RuntimeError("Error in Function::stats for 'thinfilm_shooting'")

    ctrl.transcription.solve = failing_solve
    res = run_closed_loop(ctrl, Simulator(plant_model, TF_DT, substeps=SUB), x0, z0, 10,
                          record=tmp_path)
    _check_kept(res, tmp_path, 0, "controller failed", "Function::stats")


class _NaNController(NMPC):
    def step(self, *args, **kw):
        move = super().step(*args, **kw)
        move.u = np.full_like(move.u, np.nan)
        return move


def test_controller_returning_nan_input_never_reaches_the_plant(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    plant = FaultyPlant(plant_model, TF_DT, substeps=SUB)
    res = run_closed_loop(_NaNController(model, thinfilm_config()), plant, x0, z0, 10,
                          record=tmp_path)
    _check_kept(res, tmp_path, 0, "controller failed", "input is not finite")
    assert plant.inputs == []


def test_plant_returning_nan_outputs_is_a_plant_failure(tf, tmp_path):
    model, plant_model, (x0, z0) = tf

    class NaNPlant(Simulator):
        n = 0

        def step_dense(self, x, z, u):
            X, Z, z0_ = super().step_dense(x, z, u)
            self.n += 1
            if self.n > K:
                Z = Z * np.nan  # the integrator "succeeded" with garbage algebraic states
            return X, Z, z0_

    res = run_closed_loop(NMPC(model, thinfilm_config()), NaNPlant(plant_model, TF_DT,
                          substeps=SUB), x0, z0, 10, record=tmp_path)
    _check_kept(res, tmp_path, K, "plant failed", "not finite")


def test_bad_arguments_raise_before_running(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    ctrl, plant = NMPC(model, thinfilm_config()), FaultyPlant(plant_model, TF_DT)
    cases = [
        ({"n_steps": 0}, "n_steps must be an integer >= 1, got 0"),
        ({"n_steps": 2.5}, "n_steps must be an integer"),
        ({"x0": [np.nan]}, "x0 must hold 1 finite"),
        ({"x0": [0.1, 0.2]}, "x0 must hold 1 finite"),
        ({"u0": np.inf}, "u0 must be a finite"),
        ({"measurement_noise": {"z": -1.0}}, r"measurement_noise\['z'\] must be"),
        ({"seed": -3}, "seed must be None or an integer"),
        ({"stop": 3}, "stop must be callable"),
        ({"resume": True}, "resume=True needs record"),
    ]
    for change, msg in cases:
        kw = {"x0": x0, "z0": z0, "n_steps": 5, **change}
        with pytest.raises(ValueError, match=msg):
            run_closed_loop(ctrl, plant, **kw)
    with pytest.raises(KeyError, match="unknown output 'V'"):
        run_closed_loop(ctrl, plant, x0, z0, 5, measurement_noise={"V": 1e-3})
    (tmp_path / "a-file").write_text("x")
    with pytest.raises(ValueError, match="record must be a folder"):
        run_closed_loop(ctrl, plant, x0, z0, 5, record=tmp_path / "a-file")
    assert plant.inputs == []  # nothing ran
