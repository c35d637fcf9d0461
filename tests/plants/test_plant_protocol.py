"""The plant interface of the closed loop (:mod:`lionmpc.plants.base`)."""

from __future__ import annotations

import pytest

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.models.simulator import Simulator
from lionmpc.plants import Plant, PlantModel


def _config():
    return NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0.0, 2.0),
                      solver="sqpmethod")


def test_simulator_is_a_plant(tf_plant_model):
    sim = Simulator(tf_plant_model, 100.0)
    assert isinstance(sim, Plant) and isinstance(sim.model, PlantModel)


class _NoDense:
    """Has a model and dt but no step_dense/t_sub/options."""

    def __init__(self, model):
        self.model, self.dt, self.substeps = model, 100.0, 1


def test_loop_names_what_a_non_plant_lacks(tf_model, tf_plant_model, tf_x0z0):
    x0, z0 = tf_x0z0
    with pytest.raises(ValueError, match="lacks t_sub, options, step_dense"):
        run_closed_loop(NMPC(tf_model, _config()), _NoDense(tf_plant_model), x0, z0, 2)


class _Unrecordable(Simulator):
    not_resumable = "its state lives in a foreign process"


def test_a_plant_can_refuse_resume_with_its_reason(tf_model, tf_plant_model, tf_x0z0,
                                                   tmp_path):
    x0, z0 = tf_x0z0
    plant = _Unrecordable(tf_plant_model, 100.0)
    res = run_closed_loop(NMPC(tf_model, _config()), plant, x0, z0, 2, record=tmp_path)
    assert res.outcome == "completed"  # recording works; only resuming is refused
    side = (tmp_path / "run.json").read_text()
    assert "foreign process" in side
    with pytest.raises(ValueError, match="cannot be checkpointed: its state lives"):
        run_closed_loop(NMPC(tf_model, _config()), plant, x0, z0, 3, record=tmp_path / "b",
                        resume=True)
