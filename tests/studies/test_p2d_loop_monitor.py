"""The study's ``stop`` callback (:class:`LoopMonitor`) and run records: a signal the
monitor catches between steps ends the loop as a plain "stop condition"; the run and its
record must say "interrupted", or ``resume`` would load a partial run as finished."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.models.simulator import Simulator
from lionmpc.models.thinfilm import ThinFilmParameters, thin_film_initial_state, thin_film_model
from lionmpc.runtime import InterruptGuard, RunInterrupted
from lionmpc.studies.p2d.runs import LoopMonitor, _closed_loop

DT, N, K_SIG = 100.0, 8, 3


def _setup():
    par = ThinFilmParameters()
    model = thin_film_model(par, name="model")
    plant_model = thin_film_model(par.replace(W=par.W * 1.1), name="plant")
    cfg = NMPCConfig(p=3, m=3, dt=DT, controlled="y", setpoint=0.9, u_bounds=(0.0, 2.0),
                     solver="sqpmethod")
    x0, z0 = thin_film_initial_state(plant_model, 0.05)
    return NMPC(model, cfg), Simulator(plant_model, DT), x0, z0


class _SignalAfter(Simulator):
    """Sets the (outer, not entered) guard's flag during the plant call of step K_SIG,
    as a signal caught by the study's guard but not by the loop's own would."""

    def __init__(self, sim, guard):
        super().__init__(sim.model, sim.dt, sim.options, substeps=sim.substeps)
        self.guard, self.calls = guard, 0

    def step_dense(self, x, z, u):
        self.calls += 1
        if self.calls == K_SIG:
            self.guard.requested = "SIGTERM"
        return super().step_dense(x, z, u)


def test_a_signal_seen_by_the_monitor_marks_the_record_interrupted(tmp_path):
    ctrl, plant, x0, z0 = _setup()
    guard = InterruptGuard()  # not entered: only the monitor sees its flag
    monitor = LoopMonitor(N, None, guard, False, "test")
    res = _closed_loop(ctrl, _SignalAfter(plant, guard), x0, z0, N, monitor, tmp_path)
    assert res.n_steps == K_SIG
    assert res.outcome == "interrupted" and res.interrupted == "SIGTERM"
    side = json.loads((tmp_path / "run.json").read_text())
    assert side["outcome"] == "interrupted" and side["interrupted"] == "SIGTERM"
    assert monitor.health("test", res, DT).signal_name == "SIGTERM"

    # so resume continues it (a "stop condition" record would be loaded as final)
    ctrl2, plant2, _, _ = _setup()
    resumed = run_closed_loop(ctrl2, plant2, x0, z0, N, u0=0.0,
                              stop=LoopMonitor(N, None, None, False, "test"),
                              record=tmp_path, resume=True)
    full = run_closed_loop(*_setup(), N, u0=0.0, stop=LoopMonitor(N, None, None, False, "t"))
    assert resumed.outcome == "completed" and resumed.n_steps == N
    # same loop, same objects: the resumed inputs equal the uninterrupted ones at the
    # solver's level (test_recording.py measures the thin-film SQP's resume noise)
    np.testing.assert_allclose(resumed.u, full.u, rtol=0, atol=1e-6)


def test_a_signal_before_the_loop_stops_it_before_any_step(tmp_path):
    ctrl, plant, x0, z0 = _setup()
    guard = InterruptGuard()
    guard.requested = "SIGINT"
    monitor = LoopMonitor(N, None, guard, False, "test")
    with pytest.raises(RunInterrupted) as err:  # before the record is even created
        _closed_loop(ctrl, plant, x0, z0, N, monitor, tmp_path)
    assert err.value.signal_name == "SIGINT"
    assert not (tmp_path / "run.json").exists()
