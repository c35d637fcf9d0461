"""``lionmpc charge --feedback mhe``: a moving horizon estimator in the loop (the
estimation study's set-up), its diagnostics and back-off in the per-sample table."""

from __future__ import annotations

import pandas as pd
import pytest

from lionmpc.charge import ChargeConfig
from lionmpc.charge.run import run_charge


def test_charge_with_mhe_feedback_runs_from_a_wrong_guess(tmp_path):
    cfg = ChargeConfig(params="paper-controller", plant="paper", soc0=30.0, feedback="mhe",
                       noise_v=0.002, soc_guess=50.0, t_max=90.0)
    result = run_charge(cfg, tmp_path / "mhe")
    assert result.result.n_steps == 3 and result.health.outcome == "completed"
    steps = pd.read_csv(tmp_path / "mhe" / "charge.csv")
    # the MHE's own diagnostics (not the EKF's): its NLP iterations per sample
    assert "Estimator iterations" in steps and (steps["Estimator iterations"] >= 1).all()
    err = (steps["Estimated State of charge [%]"] - steps["Plant State of charge [%]"]).abs()
    # from 20 points off: the MHE's MAP update of a rested cell reads the SOC off the
    # voltage (measured 0.08, 0.47, 0.55 points; the study's 30-point start:
    # 0.07); bound 2 points, the target
    assert err.max() <= 2.0
    assert steps["Back-off Cell voltage [V]"].gt(0).all()  # output feedback backs off
    dense = pd.read_csv(tmp_path / "mhe" / "charge-dense.csv")
    assert dense["Plant Cell voltage [V]"].max() <= 4.2 + 1e-3
    with pytest.raises(ValueError, match="apply to --feedback ekf or mhe"):
        ChargeConfig(feedback="state", soc_guess=40.0)


def test_bias_choices_are_the_bias_removals_and_need_an_estimator():
    from lionmpc.charge.config import BIASES
    from lionmpc.estimation.augment import BIAS_KINDS

    assert tuple(BIASES) == ("none", *BIAS_KINDS)
    assert ChargeConfig(feedback="ekf", bias="parameters").bias == "parameters"
    with pytest.raises(ValueError, match=r"--bias apply to --feedback ekf or mhe"):
        ChargeConfig(bias="disturbance")
    with pytest.raises(ValueError, match=r"--bias \(feedback.bias\) must be one of none, "
                                         "parameters, disturbance"):
        ChargeConfig(feedback="ekf", bias="offset")
