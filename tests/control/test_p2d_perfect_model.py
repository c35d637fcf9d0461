"""Perfect-model closed loops (plant = the controller's own model): the bounds hold in
the plant on its dense trajectory, including the right limit after each input change.

With no model-plant mismatch, whatever the plant does past a bound is the
transcription's error (prediction or constraint points); the issue's target is 0.1 mV.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lionmpc.control import NMPC, run_closed_loop
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.studies.p2d_nmpc import P2DStudy

#: largest plant violation allowed with a perfect model [V]
TARGET = 0.1e-3


def _dense_with_right_limits(res, plant):
    """Dense plant outputs plus the right limit at every sample (recomputed here from the
    stored plant states, independent of what the loop exports)."""
    dae = plant.model
    y = [res.y_dense]
    for k in range(res.n_steps):
        z = dae.consistent_algebraic(res.x[k], res.u[k], res.z[k])
        y.append(np.asarray(dae.output_function(res.x[k], z, res.u[k])).reshape(1, -1))
    return np.vstack(y)


@pytest.mark.slow
@pytest.mark.parametrize("I_max", [63.0, 168.0])
@pytest.mark.parametrize(("form", "m"), [("IV", 1), ("V", 1), ("IV", 4), ("V", 4)])
def test_perfect_model_closed_loop_keeps_the_bounds(I_max, form, m):
    study = dataclasses.replace(P2DStudy(), I_max=I_max, m_charge=m)
    _, model_cell = study.cells()
    dae = model_cell.dae
    ctrl = NMPC(dae, study.config(form))
    plant = Simulator(dae, study.dt, DEFAULT_OPTIONS, substeps=15)  # every 2 s
    x0, z0 = model_cell.initial_state(0.0)
    res = run_closed_loop(ctrl, plant, x0, z0, round(3000 / study.dt), u0=0.0,
                          stop=lambda y: y["SOC"] >= 99.0)
    assert not res.fallback.any(), [s for s, f in zip(res.status, res.fallback,
                                                      strict=True) if f]
    assert res.output("SOC")[-1] > 95.0 or res.stop_reason == "stop condition met"
    y = _dense_with_right_limits(res, plant)
    v_over = float(np.max(y[:, dae.output_index("V")]) - study.V_max)
    assert v_over <= TARGET, f"V exceeds 4.2 V by {v_over * 1e3:.3f} mV"
    if form == "V":
        eta_under = float(-np.min(y[:, dae.output_index("eta_plating")]))
        assert eta_under <= TARGET, f"eta_plating below 0 by {eta_under * 1e3:.3f} mV"
