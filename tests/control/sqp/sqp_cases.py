"""Shared set-up of the SQP tests: P2D closed loops of the study's formulations with any
transcription (the study's plant, controller model and state map)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from lionmpc.control import NMPC, ClosedLoopResult, run_closed_loop
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.studies.p2d_nmpc import P2DStudy

# the prediction-accuracy cases of the default transcription (tests/control), reused
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_p2d_prediction_accuracy import CASES, TARGET, TIGHT, _state

__all__ = ["CASES", "TARGET", "TIGHT", "_state", "p2d_loop"]


def p2d_loop(study: P2DStudy, cells: tuple, formulation: str, n_steps: int,
             **changes: object) -> tuple[ClosedLoopResult, NMPC]:
    """Closed loop of ``study``'s formulation with the NMPCConfig ``changes``."""
    plant_cell, model_cell = cells
    cfg = dataclasses.replace(study.config(formulation), **changes)
    ctrl = NMPC(model_cell.dae, cfg)
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    x0, z0 = plant_cell.initial_state(study.soc0)
    res = run_closed_loop(ctrl, plant, x0, z0, n_steps, u0=0.0,
                          estimator=P2DStateMap(plant_cell, model_cell))
    return res, ctrl
