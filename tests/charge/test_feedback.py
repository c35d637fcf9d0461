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
    # the default bias removal (parameters) estimates Ds_p: its column is there
    assert any("Positive particle diffusivity" in c for c in steps.columns)
    assert "Estimator weakly observable" in steps  # the study's observability monitor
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


def test_output_feedback_defaults_to_parameter_estimation():
    from lionmpc.charge.config import OPTION_BY_KEY

    # the accurate setting by default: bias removal with an estimator ('none' failed the
    # study's SOC target, 2.3 points from 10 min on); state feedback has none
    assert ChargeConfig(feedback="ekf").estimator_bias == "parameters"
    assert ChargeConfig(feedback="mhe").estimator_bias == "parameters"
    assert ChargeConfig().estimator_bias == "none"
    assert ChargeConfig(feedback="ekf", bias="none").estimator_bias == "none"
    assert ChargeConfig(feedback="state", bias="none").estimator_bias == "none"
    # the help states that noise_v is the filter's R_v too, with its 1 mV floor
    help_v = OPTION_BY_KEY["noise_v"].help
    assert "R_v" in help_v and "1 mV floor" in help_v
