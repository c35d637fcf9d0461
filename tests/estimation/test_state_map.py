"""Plant-to-model state maps between P2D discretizations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d import P2DCell, P2DDiscretization, P2DParameters
from lionmpc.models.p2d.discretization import lagrange_interpolation_matrix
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


def test_radial_map_is_deterministic_and_the_plants_polynomial(charged_plant_state):
    # the map is the plant's radial polynomial at the model's nodes (SciPy's barycentric
    # interpolation as the independent reference), and the same bits on every call: the
    # NMPC's first solve from a hard state is chaotic in the last bit (39-100+ IPOPT
    # iterations over 40 repeats with SciPy's randomly permuted weights)
    from scipy.interpolate import BarycentricInterpolator

    plant, x, z = charged_plant_state
    model = P2DCell(P2DParameters(), P2DDiscretization.uniform(3, solid="full", n_r=4))
    smap = P2DStateMap(plant, model)
    calls = [smap(x, z)[0] for _ in range(5)]
    assert all(np.array_equal(c, calls[0]) for c in calls)
    prof = plant.profiles(x, z)
    xs_p, xs_m = plant.layout.x_slices(), model.layout.x_slices()
    n_p = plant.layout.np_
    for r, sl in (("p", slice(0, n_p)), ("n", slice(n_p, None))):
        th = np.asarray(x)[xs_p[f"sol_{r}"]].reshape(-1, plant.radial.m)
        ths = prof["cs_surf"][sl] / getattr(plant.params, f"cs_max_{r}")
        ref = np.concatenate([BarycentricInterpolator(plant.radial.u, np.append(a, s))(
            model.radial.u[:-1]) for a, s in zip(th, ths, strict=True)])
        # both are the same polynomial: rounding only (measured 2e-16 on O(1) values)
        np.testing.assert_allclose(calls[0][xs_m[f"sol_{r}"]], ref, rtol=0, atol=1e-13)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=8, unique=True).filter(
           lambda v: np.min(np.diff(np.sort(v))) > 0.05),
       st.lists(st.floats(-2.0, 2.0), min_size=8, max_size=8),
       st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=6))
def test_lagrange_interpolation_reproduces_polynomials(nodes, coef, points):
    # any polynomial of degree < len(nodes) exactly (to rounding: nodes >= 0.05 apart,
    # Lebesgue-type growth below 1e4 here), and the identity at the nodes
    nodes, points = np.array(nodes), np.array(points + nodes[:1])
    c = np.array(coef[:nodes.size])
    M = lagrange_interpolation_matrix(nodes, points)
    np.testing.assert_allclose(M @ np.polyval(c, nodes), np.polyval(c, points),
                               rtol=0, atol=1e-8)
    np.testing.assert_allclose(lagrange_interpolation_matrix(nodes, nodes),
                               np.eye(nodes.size), atol=1e-12)
