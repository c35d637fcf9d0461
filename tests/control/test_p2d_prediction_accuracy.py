"""The default transcription predicts what the same model does (P2D, under steps).

The reference is an independent IDAS simulation of the controller's own model at
tolerance 1e-10 (its error is far below 1 uV), evaluated at the same constraint points:
the right limit just after the input change, and the n points of each interval.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lionmpc.control import NMPC
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.studies.p2d_nmpc import P2DStudy

TIGHT = IntegratorOptions(abstol=1e-10, reltol=1e-10, max_num_steps=200000)

#: prediction accuracy asked of the default transcription [V]. Measured with the default
#: (one degree-4 Radau element per 30 s): at most 0.18 mV (V) and 0.10 mV (eta_plating)
#: over these cases, the worst right after an 8C step; degree 2 was 11 mV off. The
#: target leaves a 2.8x margin for platform differences in the NLP solution.
TARGET = 0.5e-3

# (name, initial SOC of the rested cell, pre-charge current [A/m^2] and time [s],
#  current of the plan [A/m^2]); every case starts with a step of the input
CASES = [
    ("rest to 3C", 0.0, 0.0, 0.0, 63.0),
    ("rest to 8C", 0.0, 0.0, 0.0, 168.0),
    ("rest to 8C at SOC 20", 20.0, 0.0, 0.0, 168.0),
    ("rest to 3C at SOC 80", 80.0, 0.0, 0.0, 63.0),
    ("3C then down to 0.2x", 0.0, 63.0, 600.0, 12.6),
    ("8C then down to 0.5x", 0.0, 168.0, 150.0, 84.0),
    ("8C then down to 0.2x", 0.0, 168.0, 150.0, 33.6),
    ("3C then up to 8C", 0.0, 63.0, 300.0, 168.0),
    ("near 4.2 V: 3C then down to 0.2x", 50.0, 63.0, 380.0, 12.6),
    ("near 4.2 V: 8C then down to 0.2x", 20.0, 168.0, 155.0, 33.6),
]


@pytest.fixture(scope="module")
def model_cell():
    return P2DStudy().cells()[1]


def _state(cell, soc0, I_pre, t_pre):
    x, z = cell.initial_state(soc0)
    if t_pre > 0:
        sim = Simulator(cell.dae, t_pre, TIGHT)
        x, z = sim.step(x, z, [I_pre])
    return x, z


@pytest.mark.parametrize(("name", "soc0", "I_pre", "t_pre", "I_plan"), CASES,
                         ids=[c[0] for c in CASES])
@pytest.mark.parametrize("m", [1, pytest.param(4, marks=pytest.mark.slow)])
def test_default_transcription_predicts_within_half_a_millivolt(model_cell, name, soc0,
                                                                 I_pre, t_pre, I_plan, m):
    study = dataclasses.replace(P2DStudy(), m_charge=m)  # the study's defaults
    # pin the plan to I_plan (both bounds) so the prediction of a known plan is compared;
    # wide voltage bounds so that no slack bends anything
    cfg = dataclasses.replace(study.config("V"), u_bounds=(I_plan, I_plan),
                              output_bounds={"V": (0.0, 10.0), "eta_plating": (-1.0, 1.0)},
                              prediction_check="off")
    x0, z0 = _state(model_cell, soc0, I_pre, t_pre)
    ctrl = NMPC(model_cell.dae, cfg)
    sol = ctrl.step(0.0, x0, z0, np.array([I_pre])).solution
    assert sol.success, sol.status
    np.testing.assert_allclose(sol.U, I_plan)
    # independent reference at the same points
    n = cfg.constraint_substeps
    dae = model_cell.dae
    sim = Simulator(dae, cfg.dt, TIGHT, substeps=n)
    ref = []
    x, z = x0, z0
    for i in range(cfg.p):
        u = np.array([I_plan])
        if i < m:
            z = dae.consistent_algebraic(x, u, z)
            ref.append(np.asarray(dae.output_function(x, z, u)).ravel())
        X, Z, _ = sim.step_dense(x, z, u)
        ref += [np.asarray(dae.output_function(xs, zs, u)).ravel() for xs, zs in zip(X, Z,
                                                                                   strict=True)]
        x, z = X[-1], Z[-1]
    ref = np.array(ref)
    assert ref.shape == sol.y_con.shape
    for out in ("V", "eta_plating"):
        j = dae.output_index(out)
        err = np.max(np.abs(sol.y_con[:, j] - ref[:, j]))
        assert err <= TARGET, f"{name}: {out} predicted {err * 1e3:.3f} mV off"
