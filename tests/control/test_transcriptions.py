"""Sequential (shooting) and simultaneous (collocation) transcriptions agree."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.models.simulator import Simulator

BASE = NMPCConfig(p=3, m=2, dt=100.0, controlled="y", setpoint=0.2, u_bounds=(0, 3))


@pytest.mark.parametrize("solver", ["ipopt", "sqpmethod"])
def test_same_optimum_on_a_fixed_step_problem(tf_model, tf_x0z0, solver):
    # interior optimum (setpoint 0.2 is reached with I < I_max), m = 2 < p = 3
    shoot = NMPC(tf_model, BASE).step(0.0, *tf_x0z0, np.array([0.0])).solution
    coll = NMPC(tf_model, dataclasses.replace(BASE, transcription="collocation",
                                              solver=solver)).step(
        0.0, *tf_x0z0, np.array([0.0])).solution
    assert shoot.success and coll.success
    assert 0.1 < shoot.U[1, 0] < 2.9  # the second move is interior, the first at I_max
    # Radau collocation (one degree-4 element per 100 s) against IDAS at reltol 1e-8:
    # the discretization error of the prediction is ~1e-7 in y, which moves the
    # optimum by ~1e-4 in I_app; the objectives agree to ~1e-8.
    np.testing.assert_allclose(coll.U, shoot.U, atol=1e-3)
    assert coll.objective == pytest.approx(shoot.objective, abs=1e-7)
    np.testing.assert_allclose(coll.y_pred, shoot.y_pred, atol=1e-5)


def test_same_closed_loop(tf_model, tf_plant_model, tf_x0z0):
    cfg = dataclasses.replace(BASE, setpoint=0.9, m=3, u_bounds=(0, 2))
    plant = Simulator(tf_plant_model, 100.0)
    a = run_closed_loop(NMPC(tf_model, cfg), plant, *tf_x0z0, 25)
    b = run_closed_loop(NMPC(tf_model, dataclasses.replace(cfg, transcription="collocation")),
                        plant, *tf_x0z0, 25)
    assert not a.fallback.any() and not b.fallback.any()
    # same plant response to within the prediction discretization error
    np.testing.assert_allclose(a.output("y"), b.output("y"), atol=2e-3)


def test_collocation_enforces_bounds_between_samples(tf_model, tf_plant_model, tf_x0z0):
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 3),
                     output_bounds={"z": (-np.inf, 0.44)}, constraint_substeps=2,
                     transcription="collocation", collocation_elements=2,
                     soft_constraints=False)
    res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, 100.0, substeps=6),
                          *tf_x0z0, 25)
    assert not res.fallback.any()
    # hard bounds at the right limit and 2 points per interval; the plant differs
    # (W + 10 %): 3 mV margin. (That the points inside the interval are enforced at all
    # is tested on a model with a known interior peak in test_constraint_points.py.)
    assert res.violation("z", upper=0.44)["max_above"] < 3e-3
