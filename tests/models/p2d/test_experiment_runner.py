"""Running experiments on the P2D cell: against independent integrations, the CC-CV
protocol, the physics of a rest, and the skip / stop semantics."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lionmpc.models.p2d import P2DCell, P2DParameters, simulate_cc, simulate_cccv
from lionmpc.models.p2d.simulate import (
    ExperimentSolution,
    ExperimentStep,
    parse_step,
    simulate_experiment,
)
from lionmpc.models.p2d.simulate.experiment_runner import (
    NO_STEP,
    REASON_DEFAULT_DURATION,
    REASON_EXPERIMENT_END,
)
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.runtime import InterruptGuard, RunInterrupted


@pytest.fixture(scope="module")
def cell() -> P2DCell:
    return P2DCell()


def test_charge_at_1c_for_10_minutes_equals_an_independent_integration(cell):
    one_c = cell.params.one_c_current
    s = simulate_experiment(cell, ["Charge at 1C for 10 minutes"], 20.0, dt_out=10.0)
    assert isinstance(s, ExperimentSolution)
    assert s.reason == REASON_EXPERIMENT_END and s.finished
    np.testing.assert_allclose(s.t, np.arange(61) * 10.0, atol=1e-9)
    assert np.all(s.step_index == 0)
    np.testing.assert_allclose(s.I_app, one_c, rtol=1e-14)
    # independent path 1: the plain CasADi/IDAS simulator, 10 s steps, tight tolerances.
    # Measured max |dV| 2.9 uV, |d eta| 1.4 uV (the protocols' IDAS tolerance, 1e-5);
    # tolerance 1e-5 V = 3x that (a wrong current or C-rate moves V by > 1 mV)
    sim = Simulator(cell.dae, 10.0, IntegratorOptions(abstol=1e-10, reltol=1e-10))
    x, z = cell.initial_state(20.0)
    _, X, Z = sim.simulate(x, z, [one_c] * 60)
    Y = np.array([np.asarray(cell.dae.output_function(X[k], Z[k], one_c)).ravel()
                  for k in range(61)])
    for key in ("V", "eta_plating"):
        np.testing.assert_allclose(s.outputs[key], Y[:, cell.dae.output_index(key)],
                                   atol=1e-5, err_msg=key)
    # independent path 2: the CC protocol (same engine, its own argument handling)
    c = simulate_cc(cell, one_c, 20.0, t_max=600.0, dt_out=10.0)
    np.testing.assert_allclose(s.t, c.t, atol=1e-9)
    np.testing.assert_allclose(s.V, c.V, atol=1e-9)
    np.testing.assert_allclose(s.eta_plating, c.eta_plating, atol=1e-9)


def test_cc_then_hold_never_exceeds_the_voltage_and_tapers_to_c50(cell):
    one_c = cell.params.one_c_current
    s = simulate_experiment(cell, ["Charge at 3C until 4.2 V", "Hold at 4.2 V until C/50"],
                            0.0, dt_out=0.5)
    assert s.reason == REASON_EXPERIMENT_END
    assert [r["outcome"] for r in s.steps] == ["until V >= 4.2 V",
                                               f"until |I| <= {one_c / 50:.6g} A/m2"]
    cc, cv = s.step_rows(0), s.step_rows(1)
    assert cc.sum() > 1000 and cv.sum() > 1000  # dense: every 0.5 s
    # the plant's voltage on the dense trajectory: never above 4.2 V + the voltage
    # event's location tolerance (1e-5 V); measured max overshoot 1e-13 V
    assert np.max(s.V) <= 4.2 + 1e-5
    np.testing.assert_allclose(s.I_app[cc], 3 * one_c, rtol=1e-14)
    assert s.V[cc][-1] == pytest.approx(4.2, abs=1e-5)
    np.testing.assert_allclose(s.V[cv], 4.2, atol=1e-9)
    i_cv = s.I_app[cv]
    assert np.all(np.diff(i_cv) < 0)  # the hold's current decreases all the way
    assert i_cv[0] > 2.5 * one_c  # continuous with the CC current at the switch
    assert i_cv[-1] == pytest.approx(one_c / 50, abs=1e-4)  # the event's tolerance
    # the CC-CV protocol (its own switch logic): the same switch and end times;
    # measured 4e-13 s and 1.1e-4 s apart (end: located to |dI| <= 1e-4 A/m2 on a
    # current falling ~1e-3 A/m2/s); tolerance 0.05 s
    c = simulate_cccv(cell, 3 * one_c, 4.2, 0.0, i_cut=one_c / 50, t_max=20000.0,
                      dt_out=0.5)
    (t_sw, _), (t_end, _) = c.events
    assert s.steps[0]["t_end_s"] == pytest.approx(t_sw, abs=0.05)
    assert s.steps[1]["t_end_s"] == pytest.approx(t_end, abs=0.05)
    # two rows at the switch: the end of the CC step and the start of the hold
    k = int(np.flatnonzero(cv)[0])
    assert s.t[k] == s.t[k - 1] and s.step_index[k - 1] == 0


def test_rest_has_zero_current_and_the_voltage_relaxes_to_the_ocv(cell):
    s = simulate_experiment(cell, ["Charge at 1C for 10 minutes", "Rest for 20 minutes"],
                            20.0, dt_out=10.0)
    r = s.step_rows(1)
    assert np.all(s.I_app[r] == 0.0)
    v = s.V[r]
    assert np.all(np.diff(v) < 0)  # after a charge the voltage relaxes down
    ocv = cell.params.ocv_at_soc(float(s.SOC[-1]))
    # the gap to the OCV closes: from the ~25 mV polarization to under 2 mV (measured
    # 0.6 mV after 10 minutes, less after 20)
    assert v[0] - ocv > 0.01 and abs(v[-1] - ocv) < 2e-3
    assert s.SOC[r][-1] == pytest.approx(s.SOC[r][0], abs=1e-9)  # no charge passes


def test_a_step_whose_termination_is_met_at_its_start_is_skipped(cell):
    # at SOC 90 % the OCV is 4.04 V: a charge "until 4.0 V" is over before it starts
    s = simulate_experiment(cell, ["Charge at 1C until 4.0 V", "Rest for 60 s"], 90.0)
    assert s.steps[0]["outcome"] == "skipped: until V >= 4 V met at the start"
    assert s.steps[1]["outcome"] == "duration"
    assert 0 not in set(s.step_index) and s.t[0] == 0.0 and s.t[-1] == pytest.approx(60.0)
    assert s.finished
    # every step skipped: the data are the initial state, marked as no step
    k = simulate_experiment(cell, ["Charge at 1C until 4.0 V"], 90.0)
    assert list(k.step_index) == [NO_STEP] and k.I_app[0] == 0.0
    assert k.reason == REASON_EXPERIMENT_END


def test_leaving_the_domain_stops_the_experiment_and_keeps_the_data(cell):
    s = simulate_experiment(cell, ["Charge at 1C for 3 hours", "Rest for 1 minute"], 50.0)
    assert s.reason == "domain: particle surface stoichiometry hit 1"
    assert s.stopped_at_step == 0 and s.complete and not s.finished
    assert s.steps[1]["outcome"] == "not run"
    assert 1500 < s.t[-1] < 3 * 3600 and np.all(np.isfinite(s.V))
    assert s.SOC[-1] > 99.0


def test_an_until_step_that_reaches_its_default_duration_stops(cell):
    s = simulate_experiment(cell, ["Rest until < 2.5 V", "Rest for 1 s"], 50.0,
                            dt_out=3600.0)
    assert s.reason.startswith(REASON_DEFAULT_DURATION)
    assert "'Rest until < 2.5 V'" in s.reason and "for ..." in s.reason
    assert s.t[-1] == pytest.approx(24 * 3600.0)
    assert s.stopped_at_step == 0 and not s.finished


def test_a_current_in_amperes_is_divided_by_the_electrode_area():
    # 0.02 m2 per pair, 3 pairs: 1.2 A is 20 A/m2
    big = P2DCell(P2DParameters().replace(electrode_area=0.02, n_electrode_pairs=3))
    a = simulate_experiment(big, ["Charge at 1.2 A for 60 s", "Discharge at 600 mA until "
                                  "3.5 V"], 50.0)
    d = simulate_experiment(big, ["Charge at 20 A/m2 for 60 s", "Discharge at 10 A/m2 "
                                  "until 3.5 V"], 50.0)
    assert a.steps[0]["value"] == pytest.approx(20.0) and a.steps[1]["value"] == \
        pytest.approx(-10.0)
    np.testing.assert_allclose(a.t, d.t, atol=1e-9)
    np.testing.assert_allclose(a.V, d.V, atol=1e-9)


def test_bad_steps_fail_before_the_run_naming_the_step(cell):
    with pytest.raises(ValueError, match=r"experiment step 0 'Charge at 200C for 1 s': "
                                         r"current must be in"):
        simulate_experiment(cell, ["Charge at 200C for 1 s"], 50.0)
    with pytest.raises(ValueError, match=r"step 1 'Hold at 5 V for 1 s': voltage must be in"):
        simulate_experiment(cell, ["Rest for 1 s", "Hold at 5 V for 1 s"], 50.0)
    with pytest.raises(ValueError, match=r"termination voltage must be in"):
        simulate_experiment(cell, ["Charge at 1C until 9 V"], 50.0)
    with pytest.raises(ValueError, match=r"at word 4 'untill'"):
        simulate_experiment(cell, ["Charge at 1C untill 4 V"], 50.0)
    with pytest.raises(ValueError, match=r"a current in A needs the cell's electrode area"):
        simulate_experiment(cell, ["Charge at 1 A for 1 s"], 50.0)
    with pytest.raises(ValueError, match="more than max_points"):
        simulate_experiment(cell, ["Rest for 1 hour"], 50.0, dt_out=1.0, max_points=100)


def test_interrupt_raises_with_the_partial_experiment(cell):
    with InterruptGuard() as guard:
        guard.requested = "SIGINT"
        with pytest.raises(RunInterrupted) as info:
            simulate_experiment(cell, ["Rest for 1 minute"], 50.0, guard=guard)
    sol = info.value.partial
    assert isinstance(sol, ExperimentSolution) and sol.interrupted == "SIGINT"
    assert not sol.complete and not sol.finished and len(sol.t) >= 1


def test_csv_has_the_step_index_and_the_sidecar_the_steps(cell, tmp_path):
    s = simulate_experiment(cell, [parse_step("Charge at 1C for 30 s"), "Rest for 20 s"],
                            50.0, dt_out=10.0)
    path = s.to_csv(tmp_path / "e.csv")
    import pandas as pd

    df = pd.read_csv(path)
    assert list(df.columns[:2]) == ["Time [s]", "Step index"]
    assert list(df["Step index"]) == [0] * 4 + [1] * 3
    assert list(df["Time [s]"]) == pytest.approx([0, 10, 20, 30, 30, 40, 50])
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["protocol"] == "experiment" and meta["experiment"]["finished"]
    assert [st["text"] for st in meta["experiment"]["steps"]] == ["Charge at 1C for 30 s",
                                                                  "Rest for 20 s"]


_segments = st.lists(
    st.tuples(st.sampled_from(["current", "rest"]),
              st.floats(-2.0, 2.0, allow_nan=False),  # C-rate of a current step
              st.floats(1.0, 120.0, allow_nan=False)),  # duration [s]
    min_size=1, max_size=4)


@settings(max_examples=12, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_segments, st.floats(30.0, 70.0), st.sampled_from([3.0, 7.0, 50.0]))
def test_charge_balance_and_rows_of_random_step_sequences(cell, segs, soc0, dt_out):
    """Physical invariant and bookkeeping: the SOC moves by exactly the charge the rows
    carry (piecewise-constant current with a start and an end row per step: the
    trapezoid is exact), each row carries its own step's current, every step ends at its
    duration."""
    one_c = cell.params.one_c_current
    steps = [ExperimentStep("current", c * one_c, "A/m2", d) if kind == "current" else
             ExperimentStep("rest", 0.0, None, d) for kind, c, d in segs]
    s = simulate_experiment(cell, steps, soc0, dt_out=dt_out)
    assert s.finished and s.reason == REASON_EXPERIMENT_END
    assert s.t[-1] == pytest.approx(sum(d for _, _, d in segs), rel=1e-12)
    assert np.all(np.diff(s.step_index) >= 0) and np.all(np.diff(s.t) >= 0)
    for i, (st_, (_, _, d)) in enumerate(zip(steps, segs, strict=True)):
        rows = s.step_rows(i)
        assert rows.sum() == math.ceil(d / dt_out - 1e-9) + 1
        assert np.all(s.I_app[rows] == st_.value)
        assert s.steps[i]["outcome"] == "duration"
    # lithium conservation: dSOC = 100 * int I dt / capacity. BDF keeps this linear
    # invariant to its Newton tolerance; measured 1.5e-14 %, tolerance 1e-8 %
    q = np.trapezoid(s.I_app, s.t)
    assert s.SOC[-1] - s.SOC[0] == pytest.approx(100.0 * q / cell.params.capacity_C_per_m2,
                                                 abs=1e-8)


@pytest.mark.parametrize(("name", "text"), [
    ("charge_63", "Charge at 63 A/m2 until 4.2 V"),
    ("discharge_21", "Discharge at 21 A/m2 until 2.8 V"),
])
def test_experiment_matches_the_stored_pybamm_dfn_curves(cell, name, text):
    """External reference: PyBaMM's DFN with the same parameters (tests/data, written by
    tests/data/generate_pybamm_reference.py; PyBaMM is not needed to read it), compared
    from t = 30 s as tests/models/test_p2d_pybamm.py does, with its tolerance for this
    discretization (N = 3, full solid): max |dV| 0.74 mV (measured here 0.49 mV charge,
    0.45 mV discharge); the cut-off time to 0.1 % (measured 3e-5, 1.4e-5)."""
    from pathlib import Path

    import pandas as pd

    data = Path(__file__).resolve().parents[2] / "data"
    header = json.loads((data / "pybamm_reference.json").read_text())["experiments"][name]
    ref = pd.read_csv(data / header["csv"])
    s = simulate_experiment(cell, [text], header["initial_soc_percent"], dt_out=1.0)
    assert s.reason == REASON_EXPERIMENT_END and s.steps[0]["outcome"].startswith("until V")
    assert s.t[-1] == pytest.approx(header["time_to_cutoff_s"], rel=1e-3)
    t_ref = ref["Time [s]"].to_numpy()
    t = t_ref[(t_ref >= 30.0) & (t_ref <= min(t_ref[-1], s.t[-1]))]
    dv = np.interp(t, s.t, s.V) - np.interp(t, t_ref, ref["Cell voltage [V]"])
    assert 1e3 * np.max(np.abs(dv)) < 0.74
