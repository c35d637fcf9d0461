"""``lionmpc charge`` end to end on short settings: exit codes, the run folder, the
summary against numbers recomputed from its CSVs, a config file repeating its run,
bounds from the command line holding in the plant's dense trajectory."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lionmpc.cli import main
from lionmpc.models.p2d import P2DParameters

#: short charges: 3 samples of 30 s on the paper cell (a few seconds each)
SHORT = ["--t-max", "90", "--no-progress", "--n-points", "3", "--model-n-r", "4"]


def _run(args: list[str], capsys) -> tuple[int, str, str]:
    code = main(["charge", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_charge_writes_a_folder_whose_summary_matches_its_csvs(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    code, text, _ = _run(["--out", str(out), "--soc0", "20", *SHORT], capsys)
    assert code == 0
    for name in ("charge.csv", "charge-dense.csv", "charge.json", "config.toml",
                 "summary.json", "log.txt", "report.html"):
        assert (out / name).is_file(), name
    assert (out / "record").is_dir()
    summary = json.loads((out / "summary.json").read_text())
    dense = pd.read_csv(out / "charge-dense.csv")
    steps = pd.read_csv(out / "charge.csv")
    assert summary["Steps"] == len(steps) == 3
    # recomputed here from the dense CSV, independently of the code's own summary
    assert summary["Max cell voltage [V]"] == pytest.approx(
        dense["Plant Cell voltage [V]"].max(), rel=1e-12)
    assert summary["Min lithium plating overpotential [V]"] == pytest.approx(
        dense["Plant Lithium plating overpotential [V]"].min(), rel=1e-12)
    t = dense["Time [s]"].to_numpy()
    i = dense["Applied current density [A.m-2]"].to_numpy()
    charge = float(np.sum(i[1:] * np.diff(t)) / 3600.0)  # held input: right-end values
    assert summary["Charge passed [A.h.m-2]"] == pytest.approx(charge, rel=1e-9)
    assert summary["Final SOC [%]"] == pytest.approx(
        dense["Plant State of charge [%]"].iloc[-1], rel=1e-12)
    # 3C of the paper cell (20.8 A/m^2 for 1C) from 20 %: the NMPC charges at the limit
    assert summary["Current limit [A.m-2]"] == pytest.approx(
        3 * P2DParameters().one_c_current, rel=1e-12)
    assert steps["Applied current density [A.m-2]"].max() == pytest.approx(
        summary["Current limit [A.m-2]"], rel=1e-6)
    assert "Time to 80 % SOC [s]" in text and str(out) in text  # one-screen summary


def test_config_file_of_a_run_repeats_it(tmp_path, capsys) -> None:
    first, second = tmp_path / "a", tmp_path / "b"
    code, _, _ = _run(["--out", str(first), "--soc0", "40", "--eta-min", "0.0",
                       "--i-max", "50", *SHORT], capsys)
    assert code == 0
    code, _, _ = _run(["--config", str(first / "config.toml"), "--out", str(second),
                       "--no-progress"], capsys)
    assert code == 0
    a = pd.read_csv(first / "charge-dense.csv")
    b = pd.read_csv(second / "charge-dense.csv")
    assert list(a.columns) == list(b.columns)
    # the same optimizer and plant on the same inputs; IPOPT is deterministic here, the
    # tolerance only allows for round-off in the CSV text (17 significant digits)
    for col in ("Applied current density [A.m-2]", "Plant Cell voltage [V]"):
        np.testing.assert_allclose(a[col], b[col], rtol=1e-9, atol=1e-12)


def test_voltage_bound_from_the_command_line_holds_in_the_plant(tmp_path, capsys) -> None:
    """min-time at a high current with v_max 60 mV above the rested OCV: the voltage
    bound becomes active within the run and must hold on the plant's dense trajectory."""
    p = P2DParameters()
    v_max = round(p.ocv_at_soc(50.0) + 0.06, 3)
    out = tmp_path / "vmax"
    code, _, _ = _run(["--out", str(out), "--soc0", "50", "--objective", "min-time",
                       "--i-max", "80", "--v-max", str(v_max), "--t-max", "150",
                       "--no-progress"], capsys)
    assert code == 0
    dense = pd.read_csv(out / "charge-dense.csv")
    v = dense["Plant Cell voltage [V]"].to_numpy()
    # perfect model (plant = controller's cell): measured excess 0 mV within IPOPT's
    # tolerance; margin 1 mV for the collocation prediction error (0.18 mV, see
    # tests/control/test_p2d_prediction_accuracy.py) and the 1e-6 soft-constraint slack
    assert v.max() <= v_max + 1e-3
    assert v.max() >= v_max - 0.02  # the bound was reached: the test exercises it
    steps = pd.read_csv(out / "charge.csv")
    assert steps["Applied current density [A.m-2]"].iloc[-1] < 79.0  # current cut back


@pytest.mark.parametrize(("args", "match"), [
    (["--p", "0"], "--p (tuning.p) must be in [1, 100], got 0"),
    (["--params", "nope.json"], "--params: nope.json: cannot read"),
    (["--plant-mismatch", "Ds_p=20"], "--plant-mismatch: P2DParameters.Ds_p must be in"),
    (["--objective", "voltage"], "needs exactly one of --voltage-target"),
    (["--config", "missing.toml"], "--config missing.toml: cannot read"),
])
def test_bad_usage_is_one_line_and_exit_2(tmp_path, capsys, args, match) -> None:
    code, _, err = _run(["--out", str(tmp_path / "x"), *SHORT, *args], capsys)
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("lionmpc charge: error:")
    assert match in lines[0]


def test_an_existing_run_folder_is_not_overwritten(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert _run(["--out", str(out), *SHORT], capsys)[0] == 0
    before = (out / "charge.csv").read_bytes()
    code, _, err = _run(["--out", str(out), *SHORT], capsys)
    assert code == 2 and "already holds a charge run" in err
    assert (out / "charge.csv").read_bytes() == before


def test_start_from_an_earlier_run_continues_its_plant_state(tmp_path, capsys) -> None:
    first, second = tmp_path / "a", tmp_path / "b"
    assert _run(["--out", str(first), "--soc0", "10", *SHORT], capsys)[0] == 0
    assert _run(["--out", str(second), "--from-run", str(first), *SHORT], capsys)[0] == 0
    a = pd.read_csv(first / "charge-dense.csv")
    b = pd.read_csv(second / "charge-dense.csv")
    soc_a = a["Plant State of charge [%]"].iloc[-1]
    # the second run starts where the first ended (same plant state: SOC to round-off)
    assert b["Plant State of charge [%]"].iloc[0] == pytest.approx(soc_a, abs=1e-9)
    assert not math.isclose(soc_a, 10.0)


def test_output_feedback_with_an_ekf_runs_and_keeps_the_bounds(tmp_path, capsys) -> None:
    """EKF from a 20-point SOC error with 2 mV voltage noise: the run completes, and the
    estimated state differs from the plant's at the start (the controller really works
    from the estimate, not from the plant state)."""
    from lionmpc.control import ClosedLoopResult

    out = tmp_path / "ekf"
    code, _, _ = _run(["--out", str(out), "--soc0", "30", "--feedback", "ekf",
                       "--noise-v", "0.002", "--soc-guess", "50", *SHORT], capsys)
    assert code == 0
    res = ClosedLoopResult.load(out / "record")
    assert res.n_steps == 3
    from lionmpc.models.p2d import P2DCell, P2DDiscretization

    cell = P2DCell(P2DParameters(), P2DDiscretization.uniform(3, solid="full", n_r=4))
    model, (_, zg), u0 = cell.dae, cell.initial_state(50.0), np.zeros(1)
    soc_hat = [float(model.evaluate_outputs(x, model.consistent_algebraic(x, u0, zg), u0)
                     ["SOC"]) for x in res.x_hat]
    # the first estimate is one voltage update from the 50 % guess: the iterated update
    # (the EKF's default, 3 Gauss-Newton iterations) lands at 31.16 % (measured; the
    # textbook single update stayed > 5 points off), not at the plant's 30 % (which a
    # plant-state controller would see to round-off): the controller works from the
    # estimate. Bound 0.5 point (measured 1.16)
    assert abs(soc_hat[0] - 30.0) > 0.5
    dense = pd.read_csv(out / "charge-dense.csv")
    assert dense["Plant Cell voltage [V]"].max() <= 4.2 + 1e-3


@pytest.mark.slow
def test_shipped_example_reproduces_the_papers_formulation_v(tmp_path, capsys) -> None:
    """examples/charge-paper-cell.toml: Formulation V, Table AIV controller on the Table
    AIII plant at 63 A/m^2. Measured: t99 = 1623 s (the P2D study's Formulation V with
    m = 1 gives the same 1623 s), eta_min +58.6 mV, V_max 4.1968 V. Tolerances: 2 % on
    t99 (IPOPT's tolerance moves a step's current by < 0.1 A/m^2); the bounds with the
    collocation prediction error margin (1 mV)."""
    example = Path(__file__).parents[2] / "examples" / "charge-paper-cell.toml"
    out = tmp_path / "paper"
    code, _, _ = _run(["--config", str(example), "--out", str(out), "--no-progress"], capsys)
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["Time to 99 % SOC [s]"] == pytest.approx(1623.0, rel=0.02)
    dense = pd.read_csv(out / "charge-dense.csv")
    assert dense["Plant Cell voltage [V]"].max() <= 4.2 + 1e-3
    assert dense["Plant Lithium plating overpotential [V]"].min() >= -1e-3


def test_a_plant_that_leaves_the_models_domain_fails_the_run(tmp_path, capsys) -> None:
    """Chen2020 at its default 3C limit depletes the electrolyte within a minute (the
    CC-CV protocol stops on it at 43 s): the charge stops at the first sample outside
    the domain, exits 1 and says where; the steps up to there are kept."""
    out = tmp_path / "chen"
    code, _, err = _run(["--out", str(out), "--params", "chen2020", "--t-max", "300",
                         "--no-progress"], capsys)
    assert code == 1
    assert "left the model's domain" in err and "electrolyte concentration" in err
    dense = pd.read_csv(out / "charge-dense.csv")
    assert dense["Time [s]"].iloc[-1] < 300.0  # stopped, not run to t_max
    assert dense["Plant Minimum electrolyte concentration [mol.m-3]"].min() < 1.0
    s = json.loads((out / "summary.json").read_text())
    assert s["Health"] == "failed" and "domain" in s["Problem"]


@pytest.mark.pybamm
def test_pybamm_dfn_as_the_plant(tmp_path, capsys) -> None:
    """--plant pybamm:Chen2020: PyBaMM's own DFN is charged by the controller designed on
    lionmpc's chen2020 set. Its trajectory is an independent model's: it differs from the
    same charge on lionmpc's plant (by more than round-off) but agrees within the
    measured model difference (1.4 mV in V after a pulse, tests/plants; 3 mV margin)."""
    pytest.importorskip("pybamm")
    args = ["--params", "chen2020", "--i-max", "50", "--soc0", "20", "--t-max", "90",
            "--no-progress"]
    code, _, err = _run(["--out", str(tmp_path / "pb"), "--plant", "pybamm:Chen2020",
                         *args], capsys)
    assert code == 0, err
    assert _run(["--out", str(tmp_path / "own"), *args], capsys)[0] == 0
    pb = pd.read_csv(tmp_path / "pb" / "charge-dense.csv")
    own = pd.read_csv(tmp_path / "own" / "charge-dense.csv")
    assert len(pb) == len(own)
    dv = np.abs(pb["Plant Cell voltage [V]"].to_numpy()
                - own["Plant Cell voltage [V]"].to_numpy())
    assert 1e-6 < dv[1:].max() < 3e-3
    assert pb["Plant Cell voltage [V]"].max() <= 4.2 + 1e-3
    cfg = (tmp_path / "pb" / "config.toml").read_text()
    assert 'plant = "pybamm:Chen2020"' in cfg


@pytest.mark.pybamm
def test_pybamm_dfn_of_the_same_cell(tmp_path, capsys) -> None:
    """--plant pybamm: PyBaMM's DFN of the --params cell (paper, via to_pybamm): within
    the validated lionmpc-vs-DFN difference (0.5 mV max at N = 3, tests/models/
    test_p2d_pybamm.py; 2 mV margin for the short transient after each step)."""
    pytest.importorskip("pybamm")
    args = ["--soc0", "30", "--t-max", "90", "--no-progress"]
    assert _run(["--out", str(tmp_path / "pb"), "--plant", "pybamm", *args], capsys)[0] == 0
    assert _run(["--out", str(tmp_path / "own"), *args], capsys)[0] == 0
    pb = pd.read_csv(tmp_path / "pb" / "charge-dense.csv")
    own = pd.read_csv(tmp_path / "own" / "charge-dense.csv")
    dv = np.abs(pb["Plant Cell voltage [V]"].to_numpy()
                - own["Plant Cell voltage [V]"].to_numpy())
    assert dv[1:].max() < 2.5e-3


def test_quiet_prints_nothing_and_verbose_is_exclusive(tmp_path, capsys) -> None:
    code, out, err = _run(["--out", str(tmp_path / "q"), "--quiet", *SHORT], capsys)
    assert code == 0 and out == "" and err == ""
    assert (tmp_path / "q" / "summary.json").is_file()  # the results are all there
    code, _, err = _run(["--out", str(tmp_path / "v"), "--quiet", "--verbose", *SHORT],
                        capsys)
    assert code == 2 and "not allowed with argument" in err
