"""Physics invariants and accuracy of the discretized P2D cell."""

from __future__ import annotations

import numpy as np
import pytest

from lionmpc.models.p2d import (
    P2DCell,
    P2DDiscretization,
    P2DParameters,
    simulate_cc,
    simulate_cccv,
)
from lionmpc.models.p2d.properties import U_n, U_p
from lionmpc.studies.p2d_model import convergence_study

I_3C = 63.0


@pytest.fixture(scope="module")
def cell() -> P2DCell:
    return P2DCell()


@pytest.fixture(scope="module")
def charge(cell: P2DCell):
    return simulate_cc(cell, I_3C, 0.0, v_max=4.2, dt_out=10.0)


@pytest.mark.parametrize("soc", [0.0, 30.0, 100.0])
def test_rest_state_is_consistent_and_at_ocv(cell: P2DCell, soc: float) -> None:
    x0, z0 = cell.initial_state(soc)
    # residual is O(1) scaled; round-off of the collocation matrices only
    assert np.max(np.abs(cell.dae.residual(x0, z0, [0.0]))) < 1e-10
    y = cell.dae.evaluate_outputs(x0, z0, [0.0])
    th_p, th_n = cell.params.stoichiometries(soc)
    assert y["V"] == pytest.approx(float(U_p(th_p) - U_n(th_n)), abs=1e-12)
    assert y["SOC"] == pytest.approx(soc, abs=1e-9)
    if soc == 100.0:
        assert y["V"] == pytest.approx(4.170, abs=1e-3)


def test_lithium_salt_and_charge_conservation(cell: P2DCell, charge) -> None:
    s = charge
    assert s.reason == "v_max reached"
    # solid lithium and electrolyte salt are linear invariants of the discrete model
    # (Gauss quadrature is exact for the collocated divergence terms), so BDF keeps
    # them to the Newton tolerance: relative 1e-9 is far looser than that.
    li = s.outputs["n_Li_solid"]
    salt = s.outputs["n_salt"]
    assert np.max(np.abs(li - li[0])) / li[0] < 1e-9
    assert np.max(np.abs(salt - salt[0])) / salt[0] < 1e-9
    # charge passed (constant current: exact I * t) equals Delta SOC * capacity
    q = I_3C * s.t[-1]
    dq = (s.SOC[-1] - s.SOC[0]) / 100.0 * cell.params.capacity_C_per_m2
    assert dq == pytest.approx(q, rel=1e-7)


def test_algebraic_residual_along_charge(cell: P2DCell, charge) -> None:
    res = max(np.max(np.abs(cell.dae.residual(x, z, [I_3C])))
              for x, z in zip(charge.x[1:], charge.z[1:], strict=True))
    # IDAS tolerance (1e-5) on O(1) scaled unknowns; output points are interpolated by
    # the BDF polynomial, so the residual there is a small multiple (< 100x) of it
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS

    assert res < 100 * DEFAULT_OPTIONS.reltol


def test_charge_sign_and_shape(charge) -> None:
    assert np.all(np.diff(charge.SOC) > 0)  # positive current charges
    assert np.all(np.diff(charge.V[3:]) > 0)
    # 3C from SOC 0 reaches 4.2 V near SOC 81 % after about 960 s
    assert 900 < charge.t[-1] < 1000
    assert charge.V[-1] == pytest.approx(4.2, abs=1e-4)
    # plating overpotential decreases during the charge and is positive at the start
    assert charge.eta_plating[1] > 0.05
    assert charge.eta_plating[-1] < charge.eta_plating[1]


def test_discharge_lowers_soc(cell: P2DCell) -> None:
    s = simulate_cc(cell, -20.0, 50.0, t_max=100.0)
    assert s.reason == "t_max"
    assert s.SOC[-1] < 50.0 and s.V[-1] < cell.params.ocv_at_soc(50.0)


def test_convergence_in_collocation_points() -> None:
    res = convergence_study((1, 2, 3, 4, 5))
    dv = res["dV_max"]
    # voltage error vs N = 5 (t >= 30 s, full solid model, the default) falls as N
    # grows; measured 7.38 / 1.52 / 0.55 / 0.31 mV for N = 1..4: bounds at 1.3x
    assert dv[1] > dv[2] > dv[3] > dv[4]
    assert dv[3] < 0.55e-3 * 1.3 and dv[4] < 0.31e-3 * 1.3


def test_fast_vs_full_solid_model() -> None:
    a = simulate_cc(P2DCell(discretization=P2DDiscretization(solid="fast")), I_3C, 0.0,
                    v_max=4.2, dt_out=5.0)
    b = simulate_cc(P2DCell(discretization=P2DDiscretization(solid="full", n_r=10)),
                    I_3C, 0.0, v_max=4.2, dt_out=5.0)
    t = np.arange(30.0, min(a.t[-1], b.t[-1]), 5.0)
    dv = np.abs(np.interp(t, a.t, a.V) - np.interp(t, b.t, b.V))
    # measured: 27 mV at t ~ 60 s (the polynomial profile misses the early steep
    # surface layer), 7.6 mV for t >= 100 s, 1.5 mV for t >= 200 s
    assert np.max(dv) < 0.035
    assert np.max(dv[t >= 200]) < 0.003
    assert abs(a.t[-1] - b.t[-1]) < 5.0


def test_profiles(cell: P2DCell, charge) -> None:
    pr = cell.profiles(charge.x[-1], charge.z[-1], I_3C)
    lay = cell.layout
    assert pr["x"].shape == pr["c"].shape == pr["Phi2"].shape == (sum(lay.nc) + 4,)
    assert pr["x_solid"].shape == pr["Phi1"].shape
    assert pr["j"].shape == pr["cs_surf"].shape == (lay.np_ + lay.nn,)
    assert pr["x"][0] == 0.0 and pr["x"][-1] == pytest.approx(cell.params.L)
    # charging: lithium leaves the cathode (j_p > 0) and enters the anode (j_n < 0)
    assert np.all(pr["j"][: lay.np_] > 0) and np.all(pr["j"][lay.np_:] < 0)
    # charging: the cathode releases Li+ into the electrolyte, the anode consumes it
    assert pr["c"][0] > cell.params.c0 > pr["c"][-1]


def test_voltage_controlled_variant(cell: P2DCell) -> None:
    x0, z0 = cell.initial_state(50.0)
    dae = cell.dae_cv
    v = cell.params.ocv_at_soc(50.0) + 0.05
    z = dae.consistent_algebraic(x0, [v], cell.z_for_cv(z0, 0.0))
    y = dae.evaluate_outputs(x0, z, [v])
    assert y["V"] == pytest.approx(v, abs=1e-9)
    assert y["I_app"] > 0  # above OCV: charging current


def test_bad_construction() -> None:
    with pytest.raises(TypeError):
        P2DCell(params={"l_p": 1.0})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="soc"):
        P2DCell().initial_state(120.0)
    assert P2DParameters().ocv_limits[0] < 2.8 < 4.2 < P2DParameters().ocv_limits[1]


def test_fast_model_error_on_the_default_cccv_is_the_documented_one() -> None:
    """The numbers in P2DDiscretization's docstring (the reason "full" is the default):
    ``lionmpc simulate``'s default CC-CV (63 A/m^2 from SOC 0 %, 4.2 V, CV to 1 A/m^2),
    fast against full (n_r = 10, itself 0.5 mV from PyBaMM's DFN). Measured: 27.4 mV
    max at t = 56 s and 3.90 mV RMS from t = 30 s; the charge ends 11.6 s earlier.
    Margins +-15 % (deterministic discretization error; IDAS tolerances move it by
    ~0.1 mV)."""
    runs = {s: simulate_cccv(P2DCell(discretization=P2DDiscretization(solid=s)), 63.0, 4.2,
                             0.0, i_cut=1.0, dt_out=1.0) for s in ("fast", "full")}
    fast, full = runs["fast"], runs["full"]
    assert fast.reason == full.reason == "i_cut reached"
    t = np.arange(30.0, min(fast.t[-1], full.t[-1]), 1.0)
    dv = np.interp(t, fast.t, fast.V) - np.interp(t, full.t, full.V)
    k = int(np.argmax(np.abs(dv)))
    assert 0.0233 < abs(dv[k]) < 0.0315
    assert 46.0 <= t[k] <= 66.0
    assert 3.3e-3 < float(np.sqrt(np.mean(dv**2))) < 4.5e-3
    assert -13.5 < fast.t[-1] - full.t[-1] < -9.5
