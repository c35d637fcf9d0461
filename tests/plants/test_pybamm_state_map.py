"""Full state feedback from PyBaMM's DFN to lionmpc's P2D model (:class:`PyBaMMStateMap`).

References: lionmpc's own rested state (built by ``P2DCell.initial_state``, not by the
map) and PyBaMM's own outputs of the plant state the map reads.
"""

from __future__ import annotations

import numpy as np
import pytest

pybamm = pytest.importorskip("pybamm")

from lionmpc.models.p2d import P2DCell, P2DDiscretization  # noqa: E402
from lionmpc.params.io import load_p2d  # noqa: E402
from lionmpc.plants.pybamm import PyBaMMPlant  # noqa: E402
from lionmpc.plants.state_map import PyBaMMStateMap  # noqa: E402

pytestmark = pytest.mark.pybamm


@pytest.fixture(scope="module")
def chen():
    return load_p2d("chen2020")


@pytest.fixture(scope="module")
def plant(chen):
    return PyBaMMPlant(pybamm.ParameterValues("Chen2020"), 30.0,
                       soc_window=(chen.theta_min, chen.theta_max), substeps=1)


@pytest.fixture(scope="module")
def cell(chen):
    return P2DCell(chen)  # the default discretization: 3 points per region, full solid


@pytest.mark.parametrize("soc", [0.0, 35.0, 100.0])
def test_rested_cell_maps_to_the_lionmpc_rest_state(plant, cell, chen, soc):
    """Uniform PyBaMM profiles map to lionmpc's rest state of the same SOC (measured
    1e-16 in x, 2e-11 in z: splines reproduce constants, Newton's tolerance)."""
    x, z = plant.rest_state(*chen.stoichiometries(soc))
    xh, zh = PyBaMMStateMap(plant, cell)(x, z)
    x0, z0 = cell.initial_state(soc)
    z0 = cell.dae.consistent_algebraic(x0, [0.0], z0)
    np.testing.assert_allclose(xh, x0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(zh, z0, rtol=0, atol=1e-8)
    assert cell.dae.evaluate_outputs(xh, zh, [0.0])["SOC"] == pytest.approx(soc, abs=1e-9)


#: after 2C for 120 s from SOC 20 % and during the rest that follows. Measured on the
#: default lionmpc cell (3 points per region): |V| 1.36 mV, |eta_plating| 0.75 mV, SOC
#: 0.018 % (with 6 points per region: 1.05 mV in V, so most of it is not the
#: through-plane discretization; the rest of the model difference, PyBaMM's radial
#: finite volumes and lionmpc's radial collocation under a 2C flux, is not separated
#: here). Bounds 1.3x + 0.1 mV (SOC 1.3x + 0.005 %). A map with x reversed in any
#: region, or the radial profile misplaced, misses by tens of mV.
V_TOL_MV, ETA_TOL_MV, SOC_TOL = 1.9, 1.1, 0.03


@pytest.fixture(scope="module")
def pulse_states(plant, chen):
    x, z = plant.rest_state(*chen.stoichiometries(20.0))
    out = []
    for current in [2.0 * chen.one_c_current] * 4 + [0.0] * 2:
        x, z = plant.step(x, z, [current])
        out.append((x, z, current))
    return out


def test_mapped_state_reproduces_pybamm_outputs_after_a_pulse(plant, cell, pulse_states):
    smap = PyBaMMStateMap(plant, cell)
    worst = {"V": 0.0, "eta_plating": 0.0, "SOC": 0.0}
    for x, z, current in pulse_states:
        xh, zh = smap(x, z)
        y_model = cell.dae.evaluate_outputs(xh, zh, [current])
        y_plant = plant.model.evaluate_outputs(x, z, [current])
        for k in worst:
            worst[k] = max(worst[k], abs(y_model[k] - y_plant[k]))
        # the map reads the current from the state (charge conservation)
        assert smap.profiles_on_model(x, z)["I_app"] == pytest.approx(current, abs=1e-6)
    assert 1e3 * worst["V"] <= V_TOL_MV
    assert 1e3 * worst["eta_plating"] <= ETA_TOL_MV
    assert worst["SOC"] <= SOC_TOL


def test_map_refuses_the_fast_solid_model(plant, chen):
    with pytest.raises(ValueError, match="solid='full'"):
        PyBaMMStateMap(plant, P2DCell(chen, P2DDiscretization.uniform(3, solid="fast")))
