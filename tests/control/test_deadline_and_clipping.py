"""Deadlines, fallbacks and plans outside the input bounds are never silent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lionmpc.control import NMPC, ConfigurationError, NMPCConfig
from lionmpc.control.transcription import StepSolution

CFG = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0.5, 3))


@pytest.mark.parametrize("solver", ["sqpmethod", "ipopt"])
def test_missed_deadline_applies_the_fallback_and_is_marked(tf_model, tf_x0z0, solver):
    # no solve finishes in 1 ns: every step misses; the first has no plan yet, so the
    # safe input (the bound nearest zero current: 0.5) is applied. IPOPT is told the
    # budget and stops itself; sqpmethod has no time limit and is checked after.
    ctrl = NMPC(tf_model, dataclasses.replace(CFG, deadline=1e-9, solver=solver))
    mv = ctrl.step(0.0, *tf_x0z0, np.array([0.0]))
    assert mv.solution.deadline_missed and mv.fallback
    assert mv.reason.startswith("deadline missed") and "safe input" in mv.reason
    assert mv.u[0] == 0.5
    if solver == "sqpmethod":
        # the late plan itself was fine (it would have charged at I_max): not applied
        assert mv.solution.success and mv.solution.U[0, 0] > 2.9
    else:
        assert "WallTime" in mv.solution.status


def test_deadline_fallback_uses_the_shifted_last_good_plan(tf_model, tf_x0z0):
    # an interior setpoint, so that the plan's moves differ from each other and an
    # off-by-one in the shift would apply the wrong one
    cfg = dataclasses.replace(CFG, setpoint=0.2, solver="sqpmethod")
    ctrl = NMPC(tf_model, cfg)
    good = ctrl.step(0.0, *tf_x0z0, np.array([0.0]))
    assert not good.fallback and not good.solution.deadline_missed
    U = good.solution.U[:, 0]
    assert abs(U[1] - U[0]) > 0.05 and abs(U[2] - U[1]) > 1e-3
    ctrl.config = dataclasses.replace(cfg, deadline=1e-9)  # from now on every solve is late
    late = ctrl.step(100.0, *tf_x0z0, good.u)
    assert late.fallback and late.solution.deadline_missed
    np.testing.assert_array_equal(late.u, good.solution.U[1])
    assert "plan of 1 step(s) ago" in late.reason
    later = ctrl.step(200.0, *tf_x0z0, late.u)
    np.testing.assert_array_equal(later.u, good.solution.U[2])
    assert "plan of 2 step(s) ago" in later.reason
    last = ctrl.step(300.0, *tf_x0z0, later.u)  # plan used up: the safe input
    assert last.u[0] == 0.5 and "safe input" in last.reason


def test_default_deadline_is_the_sampling_time():
    assert CFG.deadline == CFG.dt
    with pytest.raises(ConfigurationError, match="deadline must be > 0 s"):
        dataclasses.replace(CFG, deadline=float("nan"))
    with pytest.raises(ConfigurationError, match=r"safe_input \[5.0\] must lie within"):
        dataclasses.replace(CFG, safe_input=5.0).resolve(_DummyModel())


class _DummyModel:
    nu = 1

    def output_index(self, name):
        return 0


def test_plan_outside_the_bounds_is_clipped_and_reported(tf_model, tf_x0z0):
    # a solver that claims success with a plan above the bound (as sqpmethod did on the
    # P2D: 64.5 A/m^2 for a 63 A/m^2 bound) must not reach the plant unclipped or silently
    ctrl = NMPC(tf_model, CFG)

    def bad_solve(*args, **kw):
        U = np.full((3, 1), 3.4)
        return StepSolution(U=U, y_pred=np.zeros((3, len(tf_model.output_names))),
                            success=True, status="ok",
                            iterations=1, solve_time=1e-3, objective=0.0, max_slack=0.0)

    ctrl.transcription.solve = bad_solve
    mv = ctrl.step(0.0, *tf_x0z0, np.array([0.0]))
    assert mv.u[0] == 3.0
    assert mv.clipped and mv.solution.plan_violation == pytest.approx(0.4)
    assert "outside the input bounds" in mv.reason


def test_failed_solve_reason_names_the_status(tf_model, tf_x0z0):
    ctrl = NMPC(tf_model, dataclasses.replace(CFG, max_iter=1))
    mv = ctrl.step(0.0, *tf_x0z0, np.array([0.0]))
    assert mv.fallback and not mv.solution.success
    assert mv.reason.startswith("solver failed: ") and mv.solution.status in mv.reason
