"""The P2D study as a whole, on short settings: an error inside it keeps the completed runs
and marks the summary failed; the CC-CV comparison runs alone."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from lionmpc.cli import main
from lionmpc.studies.p2d import P2DStudy, reproduce_p2d
from lionmpc.studies.p2d import reproduce as rp
from lionmpc.studies.p2d.reproduce import FAILED_MARK

SHORT = P2DStudy.quick(t_max=60.0, vi_duration=60.0, ekf_steps=2)


def test_an_error_keeps_completed_runs_and_marks_the_summary(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("integrator exploded (test)")

    monkeypatch.setattr(rp, "run_cccv", broken)  # the 4th run of the study
    with pytest.raises(RuntimeError, match="exploded"):
        reproduce_p2d(tmp_path, progress=False, study=SHORT)
    md = (tmp_path / "p2d-summary.md").read_text()
    assert FAILED_MARK in md.splitlines()[0] and "integrator exploded" in md
    summary = json.loads((tmp_path / "p2d-summary.json").read_text())
    assert summary["status"] == "failed"
    assert list(summary["runs"]) == ["formulation-IV", "formulation-V", "formulation-VI"]
    for r in summary["runs"].values():
        assert len(pd.read_csv(tmp_path / r["per_step_csv"])) == 2
        assert (tmp_path / r["dense_csv"]).exists()


def test_cccv_comparison_alone(tmp_path):
    assert main(["reproduce", "cccv", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    out = tmp_path / "cccv"
    md = (out / "cccv-comparison.md").read_text()
    assert "### (a) Same current limit: 63 A/m2" in md and "### (b) At the stress limit" in md
    assert (out / "cccv-comparison.png").stat().st_size > 10_000
    summary = json.loads((out / "cccv-comparison.json").read_text())
    assert summary["status"] == "complete"
    assert {"formulation-IV", "formulation-V", "cccv", "stress-cccv", "stress-formulation-V",
            "stress-formulation-V-m4", "cccv-plating-free"} <= set(summary["runs"])
