"""RunHealth: counts taken from the closed-loop result, outcome, and the study-failure rule."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.models.simulator import SimulationError, Simulator
from lionmpc.studies._health import (
    MAX_FAILED_SHARE,
    RunHealth,
    closed_loop_health,
    protocol_health,
)

CFG = {"p": 3, "m": 3, "dt": 100.0, "controlled": "y", "setpoint": 0.9, "u_bounds": (0, 2)}


def _health(n_failed: int, n: int = 100) -> RunHealth:
    return RunHealth("r", n, n_failed, n_failed, 30.0 * n_failed, "completed", "all steps")


def test_failure_share_rule():
    # 5 % is allowed, more is not (the rule stated in lionmpc.studies._health)
    assert MAX_FAILED_SHARE == 0.05
    assert _health(5).problem() is None
    msg = _health(6).problem()
    assert msg is not None and "6 of 100 steps" in msg and "180 s" in msg
    assert RunHealth("r", 0, 0, 0, 0.0, "completed", "").problem() is None


def test_counts_from_a_failing_controller(tf_model, tf_plant_model, tf_x0z0):
    # one NLP iteration per step: every solve stops before convergence
    cfg = NMPCConfig(**CFG, max_iter=1)
    res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, 100.0), *tf_x0z0, 6)
    h = closed_loop_health("tf", res, 100.0)
    assert h.n_steps == 6
    assert h.failed_steps == int(np.sum(~res.success)) > 0
    assert h.fallback_steps == int(np.sum(res.fallback))
    assert h.fallback_time_s == 100.0 * h.fallback_steps
    assert h.outcome == "completed"
    assert h.problem() is not None  # far above 5 %


class _FailingPlant(Simulator):
    def __init__(self, *args, fail_at: int, **kw):
        super().__init__(*args, **kw)
        self.calls, self.fail_at = 0, fail_at

    def step_dense(self, x, z, u):
        self.calls += 1
        if self.calls > self.fail_at:
            raise SimulationError("left the domain (test)")
        return super().step_dense(x, z, u)


def test_a_plant_failure_is_a_failed_run(tf_model, tf_plant_model, tf_x0z0):
    plant = _FailingPlant(tf_plant_model, 100.0, fail_at=3)
    res = run_closed_loop(NMPC(tf_model, NMPCConfig(**CFG)), plant, *tf_x0z0, 10)
    h = closed_loop_health("tf", res, 100.0)
    assert h.n_steps == 3 and h.failed_steps == 0
    assert h.outcome == "failed" and "left the domain" in h.detail
    assert "ended by a failure" in h.problem()


def test_stop_condition_and_interrupt_outcomes(tf_model, tf_plant_model, tf_x0z0):
    res = run_closed_loop(NMPC(tf_model, NMPCConfig(**CFG)), Simulator(tf_plant_model, 100.0),
                          *tf_x0z0, 10, stop=lambda y: y["y"] > 0.5)
    assert res.n_steps < 10
    assert closed_loop_health("tf", res, 100.0, stop_met="y > 0.5").outcome == "stop condition"
    h = closed_loop_health("tf", res, 100.0, interrupted="SIGINT")
    assert (h.outcome, h.signal_name) == ("interrupted", "SIGINT")
    assert h.problem() is None  # an interrupt is reported as such, not as a failure


@pytest.mark.parametrize(("reason", "outcome"), [("i_cut reached", "completed"),
                                                 ("t_max", "completed"),
                                                 ("domain: electrolyte concentration hit zero",
                                                  "failed")])
def test_protocol_health(reason, outcome):
    h = protocol_health("cccv", reason)
    assert (h.outcome, h.controller, h.detail) == (outcome, False, reason)
    assert (h.problem() is None) == (outcome == "completed")


def test_thinfilm_study_writes_dense_data_and_health(tmp_path):
    from lionmpc.studies.thinfilm import reproduce_thinfilm

    summary = reproduce_thinfilm(tmp_path, progress=False)
    for h in summary["health"]:
        steps = pd.read_csv(tmp_path / f"{h.name}.csv")
        dense = pd.read_csv(tmp_path / f"{h.name}-dense.csv")
        assert h.n_steps == len(steps) and h.failed_steps == int((~steps["NMPC success"]).sum())
        # 5 plant points per 100 s interval plus t_0 (more if the loop adds the right
        # limit at each t_k)
        assert len(dense) >= 5 * len(steps) + 1
        assert dense["Time [s]"].iloc[-1] == pytest.approx(100.0 * len(steps))
    json.dumps([h.as_dict() for h in summary["health"]])  # plain data
