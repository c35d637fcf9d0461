"""The issue's acceptance test: the generated C RTI step of the P2D study's Formulation IV
(feedback QP and preparation: Newton solves, sensitivities, condensing), compiled with
gcc and called through ctypes, drives the P2D plant (Python Simulator) through a charge
from 60 % SOC into the 4.2 V bound and applies the Python RTI controller's input at
every sample to 1e-6 relative."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from lionmpc.codegen.nmpc import KKT_TOL
from lionmpc.codegen.rti import CRTIController, build_library, c_closed_loop, export_rti
from lionmpc.control import NMPC
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.studies.p2d_nmpc import P2DStudy

N_STEPS = 30


@pytest.mark.slow  # gcc -O1 on the 1 MB of generated code: 18-33 s on a loaded machine
@pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc on PATH")
def test_c_rti_step_drives_the_p2d_plant_with_the_python_inputs(tmp_path):
    study = P2DStudy(soc0=60.0)
    plant_cell, model_cell = study.cells()
    # prediction_check off: it re-simulates each plan with IDAS and changes no input
    cfg = dataclasses.replace(study.config("IV"), transcription="sqp", rti=True,
                              prediction_check="off")
    ctrl = NMPC(model_cell.dae, cfg)
    exp = export_rti(ctrl.transcription, tmp_path, name="p2d")
    c = CRTIController(build_library(exp, flags=("-O1",)), exp)
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    x0, z0 = plant_cell.initial_state(study.soc0)
    res = c_closed_loop(ctrl, c, plant, x0, z0, N_STEPS, u0=0.0,
                        estimator=P2DStateMap(plant_cell, model_cell))
    assert all(s.startswith("rti") for s in res.py_status[1:]), res.py_status
    assert np.all(res.status_feedback[1:] == 0) and np.all(res.status_prepare[1:] == 0)
    assert np.all(res.phase[1:] == 1) and np.all(res.kkt[1:] <= KKT_TOL)
    assert np.all(res.n_qp[1:] == 1)  # the bound-exact QP only
    # the 4.2 V bound is active in the plan (predicted V at its bound; RTI: within the
    # linearization error, measured 0.005-1.6 mV above) from sample 6 on: 24 samples,
    # with the current falling from 63 to 7 A/m^2
    i_v = model_cell.dae.output_index("V")
    active = np.abs(res.y_con_max[:, i_v] - 4.2) <= 2e-3
    assert np.sum(active[1:]) >= 20
    u_c, u_py = res.u_c[1:, 0], res.u_py[1:, 0]
    assert np.all(u_c[active[1:]] < 62.0)
    # the 1e-6 relative, every applied input (relative to max(|u|, 1e-3 A/m^2));
    # measured 2.9e-14 over the 29 C samples
    rel = np.abs(u_c - u_py) / np.maximum(np.abs(u_py), 1e-3)
    assert np.max(rel) <= 1e-6, rel
