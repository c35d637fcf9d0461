"""Plant-to-model state maps between P2D discretizations."""

from __future__ import annotations

import pytest

from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d import P2DCell, P2DDiscretization, P2DParameters
from lionmpc.models.simulator import Simulator


@pytest.fixture(scope="module")
def charged_plant_state():
    plant = P2DCell(P2DParameters(), P2DDiscretization.uniform(3, solid="full", n_r=10))
    x, z = plant.initial_state(0.0)
    sim = Simulator(plant.dae, 30.0)
    for _ in range(3):  # 90 s at 8C: steep radial profiles
        x, z = sim.step(x, z, [168.0])
    return plant, x, z


@pytest.mark.parametrize(("solid", "n_r", "tol_V", "tol_soc"), [
    # the fast model reproduces the surface stoichiometry and inventory exactly
    ("fast", 10, 1e-9, 1e-9),
    # 4 radial points represent the 10-point profile to ~0.1 mV and ~1e-3 % SOC
    ("full", 4, 2e-4, 2e-3),
])
def test_outputs_preserved(charged_plant_state, solid, n_r, tol_V, tol_soc):
    plant, x, z = charged_plant_state
    model = P2DCell(P2DParameters(), P2DDiscretization.uniform(3, solid=solid, n_r=n_r))
    xm, zm = P2DStateMap(plant, model)(x, z)
    zm = model.dae.consistent_algebraic(xm, [168.0], zm)
    a = plant.dae.evaluate_outputs(x, z, [168.0])
    b = model.dae.evaluate_outputs(xm, zm, [168.0])
    assert b["V"] == pytest.approx(a["V"], abs=tol_V)
    assert b["eta_plating"] == pytest.approx(a["eta_plating"], abs=tol_V)
    assert b["SOC"] == pytest.approx(a["SOC"], abs=tol_soc)


def test_mismatched_grids_rejected():
    a = P2DCell(discretization=P2DDiscretization.uniform(3))
    b = P2DCell(discretization=P2DDiscretization.uniform(2))
    with pytest.raises(ValueError, match="same through-plane points"):
        P2DStateMap(a, b)
