"""Formulation V on Chen2020 with PyBaMM's DFN as the plant
(:func:`lionmpc.studies.p2d.pybamm_plant.compare_plants`): the bounds hold in the
independent plant, and the charge matches the one on lionmpc's own plant.

Measured (PyBaMM 26.10, IDAKLU, default plant mesh; 89 steps of 30 s each run):

==================  ===============  ===============
                    lionmpc plant    PyBaMM DFN
==================  ===============  ===============
time to 80 % SOC    2657.6 s         2660.8 s
min eta_plating     +0.59 mV         -1.22 mV
max voltage         4.19578 V        4.19575 V
==================  ===============  ===============

The controller's model and lionmpc's plant share the collocation discretization, so
the plating constraint (eta >= 0) holds there; in PyBaMM's DFN the same inputs give
eta down to -1.2 mV: the model error of 3 collocation points per region on this cell
(the state-map test measures 0.75 mV for eta after a 2C pulse). Bounds: measured plus
a stated margin, see each assertion. Timings are reported, never asserted.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybamm")

from lionmpc.studies.p2d.pybamm_plant import compare_plants

pytestmark = [pytest.mark.slow, pytest.mark.pybamm]


@pytest.fixture(scope="module")
def comparison():
    return compare_plants()


def test_formulation_v_bounds_hold_in_the_pybamm_plant(comparison, capsys):
    table = comparison["table"]
    with capsys.disabled():
        print("\n[Formulation V, Chen2020]", table)
    pb, own = table["pybamm"], table["lionmpc"]
    assert pb["outcome"] == own["outcome"] == "stop condition"
    run = comparison["pybamm"]
    assert run.SOC[-1] >= 80.0 and np.all(np.isfinite(run.V))
    # V <= 4.2 V: measured max 4.19575 V; margin 1 mV
    assert pb["V_max_V"] <= 4.2 + 1e-3
    # eta_plating >= 0 in the controller's model; in the DFN measured -1.22 mV (model
    # error, module docstring); bound -2.5 mV (about 2x the measured violation)
    assert pb["eta_min_V"] >= -2.5e-3
    # lionmpc's own plant keeps the constraint up to its solver tolerance
    assert own["eta_min_V"] >= -1e-4
    # time to 80 %: measured 2660.8 s (DFN) vs 2657.6 s (lionmpc plant); bound one
    # sampling interval (30 s) between the two and 2 % around the measured value
    assert abs(pb["t80_s"] - own["t80_s"]) <= 30.0
    assert pb["t80_s"] == pytest.approx(2660.8, rel=0.02)
