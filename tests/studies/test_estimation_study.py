"""``lionmpc reproduce estimation --quick`` end to end: the files, the SOC columns, the
summary's numbers recomputed here from the CSV files (independent code), and the plant's
dense data; slow: the EKF from the high guess in open loop and the iterated EKF with
parameter estimation in a closed-loop charge against the issue's targets."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from lionmpc.cli import main
from lionmpc.studies.estimation import EstimationStudy, run_charge, run_open_loop
from lionmpc.studies.estimation.summary import state_reference, summary_rows

QUICK = EstimationStudy.quick()
SOC, SOC_HAT = "Plant State of charge [%]", "Estimated State of charge [%]"
V, ETA, T = "Plant Cell voltage [V]", "Plant Lithium plating overpotential [V]", "Time [s]"


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("estimation")
    code = main(["reproduce", "estimation", "--quick", "--out", str(out), "--no-progress"])
    folder = out / "estimation"
    return code, folder, json.loads((folder / "estimation-summary.json").read_text())


def _md_rows(md: str) -> dict[str, dict[str, str]]:
    lines = md.split("## Summary", 1)[1].splitlines()
    block = [ln for ln in lines if ln.startswith("|")]
    end = next((i for i in range(1, len(block)) if block[i].startswith("| run | samples")),
               len(block))
    block = block[:end]
    head = [c.strip() for c in block[0].strip("|").split("|")]
    return {r[0]: dict(zip(head, r, strict=True)) for r in
            ([c.strip() for c in row.strip("|").split("|")] for row in block[2:])}


def test_the_quick_study_writes_every_file(quick):
    code, folder, summary = quick
    assert code == 0
    names = [r["run"] for r in summary["runs"]]
    assert names == ["open-ekf-none-guess05", "charge63-state", "charge63-ekf-none-guess05"]
    for name in names:
        assert (folder / f"{name}.csv").stat().st_size > 0
        assert (folder / f"{name}-dense.csv").stat().st_size > 0
    for f in ("estimation-summary.md", "estimation-open.png", "charge-63A.png",
              "charge-63A-estimates.png", "report.html"):
        assert (folder / f).stat().st_size > 0, f
    assert summary["status"] == "complete"
    assert summary["study"]["soc0"] == 35.0 and summary["study"]["soc_guesses"] == [5.0]


def test_every_per_sample_table_has_plant_and_estimated_soc(quick):
    _, folder, summary = quick
    for row in summary["runs"]:
        df = pd.read_csv(folder / f"{row['run']}.csv")
        assert {SOC, SOC_HAT, "Estimated Lithium plating overpotential [V]", ETA} <= set(df)
        assert np.all(np.isfinite(df[SOC_HAT]))
        if row["estimator"] != "state":
            assert {"Estimator update time [s]", "Estimator innovation V",
                    "Estimator NIS"} <= set(df)


def _first_crossing(t, y, level):
    for i, v in enumerate(y):
        if v >= level:
            return float(t[0]) if i == 0 else float(
                t[i - 1] + (level - y[i - 1]) * (t[i] - t[i - 1]) / (v - y[i - 1]))
    return math.nan


def _num(cell: str) -> float:
    cell = cell.replace("(n/a)", "").strip()
    return math.nan if cell in ("n/a", "-") else float(cell)


def test_the_summary_is_what_the_csv_files_give(quick):
    _, folder, summary = quick
    md = _md_rows((folder / "estimation-summary.md").read_text())
    t_settle = summary["study"]["t_settle"]
    ref = None
    for row in summary["runs"]:
        steps = pd.read_csv(folder / f"{row['run']}.csv")
        dense = pd.read_csv(folder / f"{row['run']}-dense.csv")
        err = [abs(a - b) for a, b in zip(steps[SOC_HAT], steps[SOC], strict=True)]
        late = [e for e, t in zip(err, steps[T], strict=True) if t >= t_settle]
        t95 = _first_crossing(dense[T].tolist(), dense[SOC].tolist(), 95.0)
        want = {"soc_err_0": err[0], "soc_err_10min": max(late) if late else math.nan,
                "soc_err_end": err[-1], "t95_s": t95, "eta_min_V": min(dense[ETA]),
                "V_max_V": max(dense[V])}
        if row["run"] == "charge63-state":
            ref = t95
        for key, v in want.items():
            got = row[key] if row[key] is not None else math.nan
            assert (math.isnan(v) and math.isnan(got)) or got == pytest.approx(v, rel=1e-12,
                                                                                abs=1e-12), \
                (row["run"], key)
        m = md[row["run"]]
        assert _num(m["min eta_plating [mV]"]) == pytest.approx(want["eta_min_V"] * 1e3,
                                                               abs=0.006)
        side = json.loads((folder / f"{row['run']}.json").read_text())  # the run's bound
        if row["mode"] == "charge":
            assert _num(m["min eta_plating - eta_min [mV]"]) == pytest.approx(
                (want["eta_min_V"] - side["eta_min_V"]) * 1e3, abs=0.006)
        if row["estimator"] != "state":  # the 30-point start, before the first update
            assert _num(m["initial SOC err [pt]"]) == pytest.approx(
                abs(row["soc_guess"] - steps[SOC].iloc[0]), abs=0.06)
            assert _num(m["SOC err after 1st update [pt]"]) == pytest.approx(err[0], abs=0.006)
        assert _num(m["max V [V]"]) == pytest.approx(want["V_max_V"], abs=6e-5)
        if row["estimator"] != "state":
            assert _num(m["SOC err end [pt]"]) == pytest.approx(err[-1], abs=0.006)
            late_md = _num(m["SOC err >= 10 min [pt]"])
            assert (math.isnan(late_md) and not late) or late_md == pytest.approx(
                want["soc_err_10min"], abs=0.006)
            # the quick charges end near 40 % SOC: no t95, and a failed target says so
            assert (row["verdict"] == "FAIL") == (
                not (want["soc_err_10min"] <= 2.0 and err[-1] <= 1.0)
                or row["mode"] == "charge"), row["run"]
    assert ref is not None and math.isnan(ref)  # 3 steps from 35 %: 95 % never reached


def test_the_plant_dense_data_are_the_samples_and_the_points_between(quick):
    _, folder, summary = quick
    for row in summary["runs"]:
        steps = pd.read_csv(folder / f"{row['run']}.csv")
        dense = pd.read_csv(folder / f"{row['run']}-dense.csv")
        n, sub = len(steps), summary["study"]["p2d"]["substeps"]
        assert len(dense) == n * (sub + 1)  # right limit at t_k + substeps points
        first = dense.groupby("Step [-]").head(1).reset_index(drop=True)
        # the dense right limit at t_k is the per-sample plant value (same integrator)
        np.testing.assert_allclose(first[V], steps[V], rtol=0, atol=1e-12)
        np.testing.assert_allclose(first[T], steps[T], rtol=0, atol=0)
        assert dense[T].iloc[-1] == pytest.approx(n * 30.0)


def test_state_feedback_estimates_are_the_plant_and_the_ekf_finds_the_soc(quick):
    _, folder, _ = quick
    state = pd.read_csv(folder / "charge63-state.csv")
    # the plant's state mapped onto the model: exact at rest (measured 7e-15 points); under
    # current the 10 -> 4 point radial interpolation is not volume-preserving: measured
    # 0.004 points after 2 steps at 63 A/m2, bound 0.05
    err_map = np.abs(state[SOC_HAT] - state[SOC]).to_numpy()
    assert err_map[0] < 1e-9 and np.max(err_map) < 0.05
    ekf = pd.read_csv(folder / "open-ekf-none-guess05.csv")
    err = np.abs(ekf[SOC_HAT] - ekf[SOC]).to_numpy()
    # from 30 points off, the iterated update (3 Gauss-Newton iterations) reads the rested
    # cell's SOC off the voltage: measured 2.24 points after the first update, at most
    # 1.33 over the next 4 min (the plain EKF: 22.7 and 11.3); bounds 5 and 2 points
    assert err[0] < 5.0 and np.max(err[1:]) < 2.0


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match=r"soc_guesses must be one or more SOCs"):
        EstimationStudy(soc_guesses=(120.0,))
    with pytest.raises(ValueError, match=r"estimators must name one or more of 'ekf', 'mhe'"):
        EstimationStudy(estimators=("ukf",))
    with pytest.raises(ValueError, match=r"soc_stop \(30 %\) must be above soc0"):
        EstimationStudy(soc_stop=30.0)


@pytest.mark.slow
def test_ekf_from_the_high_guess_meets_the_soc_targets_open_loop():
    # one guess (65 %, the one the plain EKF was slowest from) and 12.5 min: the samples
    # from 10 min on are the first pulse's end and the rest after it
    study = EstimationStudy(t_open=750.0)
    run = run_open_loop(study, "ekf", "none", 65.0, study.p2d.cells())
    [row] = summary_rows([run])
    # measured (from 10 min on / at 12.5 min) 0.69 / 0.44 points on Table AIV's model of
    # the Table AIII plant (the study's 20 min run: 0.76 / 0.73); targets 2 and 1 points
    assert row["soc_err_0"] > 1.0  # it did start wrong (measured 2.31 after the update)
    assert row["soc_err_10min"] <= 2.0 and row["soc_err_end"] <= 1.0, row


@pytest.mark.slow
def test_formulation_v_with_the_iterated_ekf_and_parameters_meets_every_target():
    # the charge that failed with the plain EKF update (2.53 points from 10 min on): the
    # iterated update (the study's default, 3 Gauss-Newton iterations) against the
    # state-feedback charge of the same current
    study = EstimationStudy()
    assert study.ekf_iterations == 3
    cells = study.p2d.cells()
    state = run_charge(study, "base", "state", "none", float("nan"), cells)
    ekf = run_charge(study, "base", "ekf", "parameters", 5.0, cells)
    ref = state_reference([state, ekf])["base"]
    [_, row] = summary_rows([state, ekf])
    # measured: SOC error 0.63 points from 10 min on, 0.07 at the end (targets 2 and 1),
    # t95 within 10 % of state feedback, eta_min and V_max within their bounds
    assert np.isfinite(ref) and row["t95_rel"] <= 0.10
    assert row["soc_err_10min"] <= 2.0 and row["soc_err_end"] <= 1.0, row
    assert row["eta_min_V"] >= -2e-3 and row["V_max_V"] <= 4.205
    assert row["verdict"] == "pass"


def test_a_folder_of_runs_gives_the_same_summary_again(quick, tmp_path):
    import shutil

    from lionmpc.studies.estimation.reproduce import summarize_folder

    _, folder, summary = quick
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in folder.glob("*"):
        if f.suffix in (".csv", ".json") and not f.name.startswith("estimation-summary"):
            shutil.copy(f, copy / f.name)
    rows = summarize_folder(copy, QUICK)
    assert [r["run"] for r in rows] == [r["run"] for r in summary["runs"]]
    for new, old in zip(rows, summary["runs"], strict=True):
        for key in ("soc_err_0", "soc_err_10min", "soc_err_end", "eta_min_V", "V_max_V",
                    "verdict"):
            a, b = new[key], old[key]
            assert (b is None and math.isnan(a)) or a == b, (new["run"], key)
    assert (copy / "estimation-summary.md").read_text().split("## Summary")[1].split(
        "## How")[0] == (folder / "estimation-summary.md").read_text().split(
        "## Summary")[1].split("## How")[0]


def test_every_run_has_a_sidecar_and_a_truncated_run_fails(quick, tmp_path):
    import shutil

    from lionmpc.studies.estimation.reproduce import load_runs, summarize_folder

    _, folder, _ = quick
    side = json.loads((folder / "open-ekf-none-guess05.json").read_text())
    assert side["outcome"] == "completed" and side["n_steps_done"] == 8  # 240 s / 30 s
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in folder.glob("*"):
        if f.suffix in (".csv", ".json") and not f.name.startswith("estimation-summary"):
            shutil.copy(f, copy / f.name)
    # an open-loop run cut after 4 of its 8 samples (the SOC targets would still pass
    # on the samples left: its verdict must come from the truncation)
    steps = pd.read_csv(copy / "open-ekf-none-guess05.csv")
    steps.iloc[:4].to_csv(copy / "open-ekf-none-guess05.csv", index=False)
    (copy / "charge63-state.json").unlink()  # a charge with no sidecar: outcome unknown
    runs = {r.name: r for r in load_runs(copy, QUICK)}
    assert runs["open-ekf-none-guess05"].health.outcome == "failed"
    assert "truncated" in runs["open-ekf-none-guess05"].health.detail
    assert runs["charge63-state"].health.outcome == "failed"
    assert runs["charge63-ekf-none-guess05"].health.outcome == "completed"
    rows = {r["run"]: r for r in summarize_folder(copy, QUICK)}
    for name in ("open-ekf-none-guess05", "charge63-state"):
        assert rows[name]["verdict"] == "FAIL" and "run failed" in rows[name][
            "failed_targets"], rows[name]


def test_the_plating_target_is_relative_to_the_runs_bound(quick):
    from lionmpc.studies.estimation.reproduce import load_runs

    _, folder, _ = quick
    run = next(r for r in load_runs(folder, QUICK) if r.name == "charge63-state")
    eta = float(pd.read_csv(folder / "charge63-state-dense.csv")[ETA].min())
    for bound, ok in ((eta + 1e-3, True), (eta + 3e-3, False)):  # target: >= -2 mV
        run.eta_min = bound
        [row] = summary_rows([run])
        assert row["eta_margin_V"] == pytest.approx(eta - bound, abs=1e-15)
        assert ("eta_plating" in row["failed_targets"]) is not ok, row


def test_the_estimators_report_the_observability_monitor(quick):
    _, folder, summary = quick
    for row in summary["runs"]:
        if row["estimator"] != "state":
            df = pd.read_csv(folder / f"{row['run']}.csv")
            assert {"Estimator weakly observable", "Estimator resolution SOC [%]"} <= set(df)
            # from 30 points off, then under 1C: the window resolves the SOC to < 1 point
            # (threshold) once it is full; not flagged at the last sample
            assert df["Estimator resolution SOC [%]"].iloc[-1] < 1.0, row["run"]


def test_the_study_plans_the_plating_charges_and_the_high_guess():
    from lionmpc.studies.estimation.reproduce import charge_plan

    study = EstimationStudy()
    plating = study.charge_study("plating")
    assert plating.eta_min == 0.05 and plating.I_max == study.p2d.stress_I_max
    assert study.backoff("plating") and not study.backoff("plating-nobackoff")
    assert study.case_head("plating-nobackoff") == "plating168nobackoff"
    runs = charge_plan(study, [("ekf", "none"), ("ekf", "parameters"), ("mhe", "parameters")])
    assert ("base", "ekf", "parameters", 65.0) in runs
    assert ("base", "mhe", "parameters", 65.0) in runs
    assert ("base", "ekf", "none", 65.0) not in runs
    plat = [(c, k, b) for c, k, b, _ in runs if c.startswith("plating")]
    assert plat == [("plating", "state", "none"), ("plating", "ekf", "parameters"),
                    ("plating", "mhe", "parameters"), ("plating-nobackoff", "ekf",
                                                       "parameters"),
                    ("plating-nobackoff", "mhe", "parameters")]


@pytest.mark.slow
def test_the_plating_charge_without_back_off_does_not_back_off():
    # two samples of the stress charge with the 50 mV plating margin from the 5 % guess:
    # with the back-off the bound on eta_plating is moved by q * std(eta_plating) > 0,
    # without it (backoff_quantile=None) by nothing
    study = EstimationStudy(t_charge=60.0)
    cells = study.p2d.cells()
    col = "Back-off Lithium plating overpotential [V]"
    on = run_charge(study, "plating", "ekf", "parameters", 5.0, cells)
    off = run_charge(study, "plating-nobackoff", "ekf", "parameters", 5.0, cells)
    assert on.name == "plating168-ekf-parameters-guess05" and on.eta_min == 0.05
    assert off.name == "plating168nobackoff-ekf-parameters-guess05"
    assert (on.steps[col] > 0).all() and (off.steps[col].fillna(0.0) == 0).all()


def test_make_estimator_is_the_bias_removals_set_up_with_the_monitor():
    from lionmpc.estimation.augment import p2d_voltage_estimator
    from lionmpc.estimation.ekf import ExtendedKalmanFilter
    from lionmpc.studies.estimation.estimators import make_estimator

    study = EstimationStudy()
    model = study.p2d.cells()[1]
    est = make_estimator("ekf", "parameters", model, 30.0, 5.0, 2e-3)
    # one construction: p2d_voltage_estimator's, with the study's iterated update and the
    # SOC observability monitor attached
    assert isinstance(est.inner, ExtendedKalmanFilter) and est.inner.iterations == 3
    assert est.observability is not None and est.augmented.kind == "parameters"
    ref = p2d_voltage_estimator(model, 30.0, 5.0, (2e-3) ** 2, bias="parameters",
                                iterations=3)
    np.testing.assert_array_equal(np.asarray(est.inner.covariance),
                                  np.asarray(ref.inner.covariance))
    with pytest.raises(ValueError, match="estimator must be 'ekf' or 'mhe'"):
        p2d_voltage_estimator(model, 30.0, 5.0, 4e-6, estimator="ukf")
