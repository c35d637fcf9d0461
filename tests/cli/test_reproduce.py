"""``lionmpc reproduce p2d --quick`` end to end: exit code, files, and summary numbers that
equal those recomputed here from the exported CSV files (independent implementations)."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from lionmpc.cli import main
from lionmpc.studies.p2d import P2DStudy

QUICK = P2DStudy.quick()


@pytest.fixture(scope="module")
def p2d_quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    code = main(["reproduce", "p2d", "--quick", "--out", str(out), "--no-progress"])
    return code, out / "p2d", out


def _first_crossing(t, y, level):
    # written independently of the study: scan for the first point at or above level
    for i, v in enumerate(y):
        if v >= level:
            if i == 0:
                return float(t[0])
            return float(t[i - 1] + (level - y[i - 1]) * (t[i] - t[i - 1]) / (v - y[i - 1]))
    return math.nan


def _recompute(df: pd.DataFrame, rule: str) -> dict:
    t = df["Time [s]"].to_numpy()
    i = df["Applied current density [A.m-2]"].to_numpy()
    soc = df["Plant State of charge [%]"].to_numpy()
    eta = df["Plant Lithium plating overpotential [V]"].to_numpy()
    if rule == "held":  # the input of interval k is held: right-end value per sub-interval
        q = sum(i[j + 1] * (t[j + 1] - t[j]) for j in range(len(t) - 1)) / 3600.0
    else:
        q = sum(0.5 * (i[j + 1] + i[j]) * (t[j + 1] - t[j]) for j in range(len(t) - 1)) / 3600
    return {"t80_s": _first_crossing(t, soc, 80.0), "t95_s": _first_crossing(t, soc, 95.0),
            "t99_s": _first_crossing(t, soc, 99.0), "final_SOC": soc[-1],
            "eta_min_V": eta.min(), "V_max_V": df["Plant Cell voltage [V]"].max(),
            "charge_Ah_m2": q, "duration_s": t[-1]}


def _table(md: str, heading: str) -> dict[str, list[str]]:
    lines = md.split(heading, 1)[1].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    block = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        block.append(line)
    rows = [r.strip().strip("|").split("|") for r in block[2:]]
    return {r[0].strip(): [c.strip() for c in r[1:]] for r in rows}


def test_exit_code_and_files(p2d_quick):
    code, out, root = p2d_quick
    assert code == 0
    summary = json.loads((out / "p2d-summary.json").read_text())
    assert summary["status"] == "complete"
    assert (root / "log.txt").exists()
    for png in ("fig4-formulation-IV-vs-cccv.png", "fig5-formulation-V-plating.png",
                "fig6-formulation-VI-servo.png", "stress-168A.png", "output-feedback-ekf.png",
                "cccv-comparison.png"):
        assert (out / png).stat().st_size > 10_000, png
    names = set(summary["runs"])
    assert {"formulation-IV", "formulation-V", "formulation-VI", "cccv", "stress-cccv",
            "stress-formulation-V", "stress-formulation-V-m4", "formulation-IV-ekf",
            "cccv-plating-free", "cccv-plating-free-plates"} <= names
    for name, r in summary["runs"].items():
        dense = pd.read_csv(out / r["dense_csv"])
        assert len(dense) > 10 and dense.notna().all().all(), name
        if r["per_step_csv"] is not None:
            steps = pd.read_csv(out / r["per_step_csv"])
            # the dense file holds every interval's between-sample points
            assert len(dense) >= QUICK.substeps * len(steps) + 1, name
            assert steps["Time [s]"].iloc[-1] < dense["Time [s]"].iloc[-1]


def test_summary_numbers_equal_the_exported_data(p2d_quick):
    _, out, _ = p2d_quick
    summary = json.loads((out / "p2d-summary.json").read_text())
    md = (out / "p2d-summary.md").read_text()
    table = _table(md, "## Charging summary (plant, dense data)")
    for name, r in summary["runs"].items():
        ref = _recompute(pd.read_csv(out / r["dense_csv"]), r["current_rule"])
        for key, v in ref.items():
            got = r[key]
            if math.isnan(v):
                assert got is None, (name, key)
            else:
                # the CSV round-trips floats exactly; the charge sums in another order
                assert got == pytest.approx(v, rel=1e-12, abs=1e-12), (name, key)
        row = table[name]
        assert row[0] == ("never" if math.isnan(ref["t80_s"]) else f"{ref['t80_s']:.0f}")
        assert row[3] == f"{ref['final_SOC']:.2f}"
        assert row[4] == f"{ref['eta_min_V'] * 1e3:.2f}"
        assert row[6] == f"{ref['V_max_V']:.5f}"
        assert row[7] == f"{ref['charge_Ah_m2']:.2f}"
        assert row[8] == r["dense_csv"]


def test_run_health_equals_the_per_step_csv(p2d_quick):
    _, out, _ = p2d_quick
    summary = json.loads((out / "p2d-summary.json").read_text())
    md = (out / "p2d-summary.md").read_text()
    table = _table(md, "## How each run ended")
    n_closed = 0
    for name, r in summary["runs"].items():
        if r["per_step_csv"] is None:  # CC-CV: no controller, its protocol stop reason
            h = r["health"]
            assert not h["controller"] and table[name][0] == "-"
            # quick settings: a 300 s charge stops at t_max, never in a domain stop
            assert (h["outcome"], h["detail"]) == ("completed", "t_max"), h
            continue
        n_closed += 1
        steps = pd.read_csv(out / r["per_step_csv"])
        h = r["health"]
        failed = int((~steps["NMPC success"].astype(bool)).sum())
        fallback = int(steps["Fallback input used"].astype(bool).sum())
        assert (h["n_steps"], h["failed_steps"], h["fallback_steps"]) == (
            len(steps), failed, fallback)
        assert h["fallback_time_s"] == fallback * QUICK.dt
        assert table[name][:2] == [str(len(steps)), str(failed)]
        # quick settings: all requested steps, or the EKF's 6, ran to the end
        assert h["outcome"] == "completed", h
    assert n_closed == 8


def test_summary_marks_the_comparison_and_states_the_search(p2d_quick):
    _, out, _ = p2d_quick
    md = (out / "p2d-summary.md").read_text()
    summary = json.loads((out / "p2d-summary.json").read_text())
    s = summary["cccv_search"]
    assert s["bracket_A_m2"] == [QUICK.I_max, QUICK.stress_I_max]
    assert s["tol_A_m2"] == QUICK.cccv_search_tol
    assert f"[{QUICK.I_max:g}, {QUICK.stress_I_max:g}] A/m2" in md
    # the search's two final runs are in the files with their currents' plating margins
    safe = pd.read_csv(out / summary["runs"][s["safe_run"]]["dense_csv"])
    plates = pd.read_csv(out / summary["runs"][s["plating_run"]]["dense_csv"])
    assert safe["Plant Lithium plating overpotential [V]"].min() >= 0.0
    assert plates["Plant Lithium plating overpotential [V]"].min() < 0.0
    assert safe["Applied current density [A.m-2]"].iloc[0] == pytest.approx(s["current_A_m2"])


def test_controller_failures_give_exit_code_3(tmp_path, monkeypatch, capsys):
    # an NLP limited to one iteration fails on every step: the study must not say "done"
    quick = P2DStudy.quick

    def failing(**kw):
        return quick(t_max=60.0, vi_duration=60.0, ekf_steps=2, max_iter=1)

    monkeypatch.setattr(P2DStudy, "quick", staticmethod(failing))
    code = main(["reproduce", "p2d", "--quick", "--out", str(tmp_path), "--no-progress"])
    cap = capsys.readouterr()
    assert code == 3
    assert "done" not in cap.out and "FAILED" in cap.out
    assert "run 'formulation-IV': the controller failed on 2 of 2 steps" in cap.err
    summary = json.loads((tmp_path / "p2d" / "p2d-summary.json").read_text())
    h = summary["runs"]["formulation-IV"]["health"]
    assert h["failed_steps"] == h["fallback_steps"] == 2


@pytest.mark.parametrize("out", ["", "file"])
def test_bad_out_is_rejected_before_any_study(tmp_path, capsys, monkeypatch, out):
    monkeypatch.chdir(tmp_path)  # if '' were accepted it would write here, not in the repo
    if out == "file":
        out = str(tmp_path / "a-file")
        (tmp_path / "a-file").write_text("x")
    assert main(["reproduce", "p2d", "--quick", "--no-progress", "--out", out]) == 2
    err = capsys.readouterr().err
    assert "--out" in err
    assert not (tmp_path / "p2d").exists() and not (tmp_path / "log.txt").exists()


def test_quick_is_documented(capsys):
    try:  # argparse exits; a main() that maps SystemExit to a return code is fine too
        code = main(["reproduce", "--help"])
    except SystemExit as err:
        code = err.code
    assert code in (0, None)
    text = capsys.readouterr().out
    assert "--quick" in text and "130" in text and "exit code 3" in text


def test_dense_max_covers_the_per_step_samples(p2d_quick):
    # the summary's max V comes from the dense file; it can be no lower than any sample
    # of the per-step table (the right limit at t_k may add a point, never remove one)
    _, out, _ = p2d_quick
    summary = json.loads((out / "p2d-summary.json").read_text())
    for r in summary["runs"].values():
        if r["per_step_csv"] is None:
            continue
        steps = pd.read_csv(out / r["per_step_csv"])
        v = steps["Plant Cell voltage [V]"].to_numpy()
        assert r["V_max_V"] >= np.max(v)
