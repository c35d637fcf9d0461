"""The paper's single-shooting method on the P2D with its default solver (IPOPT with a
limited-memory Hessian and exact bounds): it converges, and its plans stay inside the
bounds.

With the previous default (sqpmethod with qrqp) every step from SOC 0 failed with
Search_Direction_Becomes_Too_Small and returned a plan of 64.5 A/m^2 above the
63 A/m^2 bound; the fallback then applied 0 and the cell was never charged.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.studies.p2d_nmpc import P2DStudy

SHOOT = dataclasses.replace(P2DStudy(), transcription="shooting")


@pytest.fixture(scope="module")
def cells():
    return SHOOT.cells()


@pytest.mark.slow
@pytest.mark.parametrize("I_max", [63.0, 168.0])
@pytest.mark.parametrize("soc0", [0.0, 50.0, 99.0])
def test_single_shooting_converges_from_any_soc(cells, I_max, soc0):
    study = dataclasses.replace(SHOOT, I_max=I_max)
    cfg = study.config("V")
    assert cfg.solver == NMPCConfig.solver == "ipopt"  # the default solver
    _, model = cells
    x0, z0 = model.initial_state(soc0)
    mv = NMPC(model.dae, dataclasses.replace(cfg, deadline=600.0)).step(
        0.0, x0, z0, np.array([0.0]))
    sol = mv.solution
    assert sol.success, sol.status
    assert not mv.fallback and not mv.clipped
    # the optimizer's own plan, before any clipping: inside [0, I_max] exactly
    assert sol.U.min() >= 0.0 and sol.U.max() <= I_max
    if soc0 == 0.0:  # far from every bound: charge flat out
        assert sol.U[0, 0] == pytest.approx(I_max, rel=1e-6)
    if soc0 == 99.0:  # a rested cell at 99 %: the 4.2 V bound limits the current
        assert sol.U[0, 0] < 0.5 * I_max


@pytest.mark.slow
def test_single_shooting_charges_to_99_percent_without_a_failed_step(cells):
    plant_cell, model_cell = cells
    ctrl = NMPC(model_cell.dae, dataclasses.replace(SHOOT.config("IV"), deadline=600.0))
    plant = Simulator(plant_cell.dae, SHOOT.dt, DEFAULT_OPTIONS, substeps=3)
    x0, z0 = plant_cell.initial_state(0.0)
    res = run_closed_loop(ctrl, plant, x0, z0, 80, u0=0.0,
                          estimator=P2DStateMap(plant_cell, model_cell),
                          stop=lambda y: y["SOC"] >= 99.0)
    assert res.outcome == "stop condition", res.stop_reason
    assert res.success.all() and not res.fallback.any(), set(res.status)
    assert res.output("SOC", dense=True).max() >= 99.0
    # the plans themselves (not the applied, clipped inputs) respect the current bound
    assert np.all(res.plan_violation == 0.0)  # IPOPT with bound_relax_factor = 0
