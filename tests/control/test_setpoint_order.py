"""Two controlled outputs with different setpoints: every transcription's objective is
the tracking cost of its own predictions against the setpoints of the right output (the
flat setpoint vector is the NLP's ``ca.vec`` of its (n_v, p) symbol, point by point)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig

#: y and z tracked at once (setpoints 0.5 and 0.42 V: not both reachable)
CFG = NMPCConfig(p=3, m=2, dt=100.0, controlled=("y", "z"), setpoint=(0.5, 0.42),
                 u_bounds=(0.0, 3.0), solver="sqpmethod", prediction_check="off")


@pytest.mark.parametrize("transcription", ["shooting", "collocation", "sqp"])
def test_objective_is_the_tracking_cost_of_the_prediction(tf_model, tf_x0z0, transcription):
    ctrl = NMPC(tf_model, dataclasses.replace(CFG, transcription=transcription))
    v_set = ctrl.problem.setpoint_horizon(0.0)
    assert v_set.shape == (3, 2) and np.all(v_set == [0.5, 0.42])
    sol = ctrl.transcription.solve(*tf_x0z0, np.zeros(1), v_set)
    assert sol.success, sol.status
    idx = ctrl.problem.controlled_index
    J = float(np.sum((sol.y_pred[:, idx] - v_set) ** 2))  # Q = I, R = 0, no slacks
    # the objective is evaluated by the NLP at the same point: round-off (1e-12 relative);
    # with the setpoints of y and z mixed up it differs by O(0.1)
    assert sol.objective == pytest.approx(J, rel=1e-9, abs=1e-12)
