"""The result of a closed loop: plant truth between samples, tables, summary, raw plan."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from loop_cases import TF_DT, FaultyPlant, thinfilm_config, thinfilm_models

from lionmpc.control import NMPC, run_closed_loop
from lionmpc.control.result import dense_path_for, sidecar_path_for
from lionmpc.models.thinfilm import thin_film_initial_state

SUB = 4


@pytest.fixture(scope="module")
def tf():
    model, plant_model = thinfilm_models()
    return model, plant_model, thin_film_initial_state(plant_model, 0.05)


@pytest.fixture(scope="module")
def bounded_run(tf):
    # the z bound throttles the current: input steps down, z jumps at every t_k
    model, plant_model, (x0, z0) = tf
    cfg = thinfilm_config(output_bounds={"z": (-np.inf, 0.44)}, R=1e-3)
    plant = FaultyPlant(plant_model, TF_DT, substeps=SUB)
    res = run_closed_loop(NMPC(model, cfg), plant, x0, z0, 25, u0=0.0)
    assert res.outcome == "completed" and res.stop_reason is None
    return res, plant, plant_model


def test_dense_trajectory_holds_the_right_limit_at_each_sample(bounded_run):
    res, _, plant_model = bounded_run
    assert len(res.t_dense) == res.n_steps * (SUB + 1)
    first = np.nonzero(np.diff(np.concatenate([[-1], res.k_dense])))[0]
    np.testing.assert_array_equal(res.t_dense[first], res.t)
    # independent: the plant model's outputs at x_k with z made consistent with u_k
    iz = plant_model.output_index("z")
    for k in range(res.n_steps):
        zc = plant_model.consistent_algebraic(res.x[k], res.u[k], res.z[k])
        y = np.asarray(plant_model.output_function(res.x[k], zc, res.u[k])).ravel()
        assert res.y_dense[first[k], iz] == pytest.approx(y[iz], abs=1e-9)
        # and it differs from the left limit (old input) wherever the input changed: the
        # interface potential jumps by dz/dI * dI (measured 2.7-2.8 mV per unit of I_app
        # here; 1 mV per unit leaves a factor ~2.7 of margin)
        du = abs(res.u[k, 0] - res.u[k - 1, 0]) if k else 0.0
        if du > 1e-3:
            jump = abs(res.y_dense[first[k], iz] - res.y_dense[first[k] - 1, iz])
            assert jump > 1e-3 * du, (k, du, jump)
    # the per-sample table is exactly those right limits
    np.testing.assert_array_equal(res.y, res.y_dense[first])


def test_violation_sees_the_right_limit(bounded_run):
    res, _, _ = bounded_run
    z = res.output("z", dense=True)
    right = np.zeros(len(z), dtype=bool)
    right[np.nonzero(np.diff(np.concatenate([[-1], res.k_dense])))[0]] = True
    # put the bound just below the largest right-limit value: violation() must report it
    # even when the substep points alone stay below it
    level = float(z[right].max()) - 1e-9
    v = res.violation("z", upper=level)
    assert v["max_above"] == pytest.approx(float(z.max()) - level, abs=1e-12)
    assert v["n_points"] == int((z > level).sum()) >= 1
    # time outside: trapezoid over each interval's points (0 <= it <= simulated time)
    assert 0.0 <= v["time_outside"] <= res.n_steps * TF_DT


def test_applied_input_and_plan_within_bounds(bounded_run):
    res, plant, _ = bounded_run
    seen = np.array(plant.inputs)[:, 0]  # what the plant was given, not res.u
    assert seen.min() >= 0.0 and seen.max() <= 2.0
    np.testing.assert_array_equal(seen, res.u[:, 0])
    # the raw plan of a converged IPOPT/SQP solve respects its box bounds to 1e-8 relative
    assert res.plan.shape == (res.n_steps, 3, 1)
    assert res.plan.min() >= -1e-8 and res.plan.max() <= 2.0 + 1e-8


def test_dense_frame_csv_and_summary_agree(bounded_run, tmp_path):
    res, _, plant_model = bounded_run
    path = res.to_csv(tmp_path / "run.csv")
    steps = pd.read_csv(path)
    dense = pd.read_csv(dense_path_for(path))
    side = json.loads(sidecar_path_for(path).read_text())
    assert len(steps) == res.n_steps and len(dense) == len(res.t_dense)
    assert list(dense.columns[:3]) == ["Step [-]", "Time [s]",
                                       "Applied current density [1e-5 A.cm-2]"]
    assert side["outcome"] == "completed" and side["stop_reason"] is None
    summary = res.summary()
    for name in ("y", "z", "j1"):
        col = dense[f"Plant {plant_model.output_labels[name]}"]
        label = plant_model.output_labels[name]
        # computed from the dense data: equal to the exported dense table's extremes
        assert summary[f"Min {label}"] == col.min() and summary[f"Max {label}"] == col.max()
        assert side["summary"][f"Max {label}"] == col.max()
    # the dense max of z is above every per-sample value of z (right limits included)
    assert summary["Max Interface potential [V]"] >= steps["Plant Interface potential [V]"].max()
    assert summary["Steps completed"] == res.n_steps == summary["Steps requested"]
    for key in ("NMPC solve time median [s]", "NMPC solve time p95 [s]",
                "NMPC solve time max [s]", "Step time max [s]"):
        assert np.isfinite(summary[key]) and summary[key] > 0
    assert (steps["Step [-]"] == np.arange(res.n_steps)).all()
    for col in ("Fallback reason", "Input clipped", "Deadline missed", "NMPC plan 1 Applied "
                "current density [1e-5 A.cm-2]", "NMPC prediction error Interface potential [V]"):
        assert col in steps.columns


def test_fallbacks_and_failed_steps_counted(tf):
    model, plant_model, (x0, z0) = tf
    # one SQP iteration cannot converge: every step fails and falls back
    res = run_closed_loop(NMPC(model, thinfilm_config(max_iter=1)),
                          FaultyPlant(plant_model, TF_DT), x0, z0, 6)
    s = res.summary()
    n_bad = sum(st != "Solve_Succeeded" for st in res.status)  # from the solver's statuses
    assert n_bad >= 1
    assert s["Failed steps"] == n_bad and s["Fallback steps"] == int(res.fallback.sum())
    assert s["Fallback time [s]"] == pytest.approx(s["Fallback steps"] * TF_DT)
    assert all(r for r, fb in zip(res.reason, res.fallback, strict=True) if fb)
    assert res.outcome == "completed"  # a run with fallbacks still ran every step


def test_plan_outside_bounds_is_reported_and_never_applied(tf):
    model, plant_model, (x0, z0) = tf
    ctrl = NMPC(model, thinfilm_config())
    solve = ctrl.transcription.solve

    def overshooting_solve(*args, **kw):  # a solver that returns a plan above u_ub
        sol = solve(*args, **kw)
        sol.U = sol.U + 0.5
        return sol

    ctrl.transcription.solve = overshooting_solve
    plant = FaultyPlant(plant_model, TF_DT)
    res = run_closed_loop(ctrl, plant, x0, z0, 5)
    excess = np.max(res.plan - 2.0, axis=(1, 2))  # independent of plan_violation's code
    assert np.all(excess > 0.4)
    np.testing.assert_allclose(res.plan_violation, np.maximum(excess, 0), rtol=0, atol=1e-12)
    assert np.array(plant.inputs).max() <= 2.0
    assert res.clipped[excess > 1e-6].all()
