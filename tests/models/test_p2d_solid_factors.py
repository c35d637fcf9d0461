"""Stoichiometry-dependent particle diffusivity and rate constant (optional factors of
:class:`~lionmpc.params.P2DFunctions`): the variable-diffusivity radial model against an
independent finite-volume solution, its conservation and convergence, the kinetics
against the Butler-Volmer closed form, and the users of the state layout."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.sparse import diags

from lionmpc.control import NMPC, run_closed_loop
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d import (
    P2DCell,
    P2DDiscretization,
    P2DParameters,
    simulate_cc,
    simulate_cccv,
)
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.params import Expression
from lionmpc.studies.p2d_nmpc import P2DStudy

I_3C = 63.0
#: a strongly varying diffusivity factor: 1.2 at theta = 0, 0.25 at theta = 1
VARYING = "exp(-3*theta) + 0.2"


def _f(theta: np.ndarray) -> np.ndarray:
    return np.exp(-3.0 * theta) + 0.2


def _with(base: P2DParameters | None = None, **factors: str) -> P2DParameters:
    base = base if base is not None else P2DParameters()
    fn = dataclasses.replace(base.functions, **{k: Expression(v, ("theta", "T"))
                                                for k, v in factors.items()})
    return base.replace(functions=fn)


@pytest.fixture(scope="module")
def varying() -> P2DParameters:
    return _with(Ds_p_factor=VARYING, Ds_n_factor=VARYING)


# ----- the constant cell is unchanged ------------------------------------------------------
def test_no_factor_keeps_the_layout_and_factor_one_gives_the_same_curve() -> None:
    base = P2DCell()
    assert base.layout.nz == 33 and base.layout.ns_p == base.layout.ns_n == 0
    one = P2DCell(_with(Ds_p_factor="1", Ds_n_factor="1", k_p_factor="1", k_n_factor="1"))
    assert one.layout.nz == base.layout.nz + 6  # one surface unknown per particle
    tight = IntegratorOptions(abstol=1e-11, reltol=1e-11)
    a = simulate_cc(base, I_3C, 0.0, v_max=4.2, dt_out=10.0, options=tight)
    b = simulate_cc(one, I_3C, 0.0, v_max=4.2, dt_out=10.0, options=tight)
    assert a.reason == b.reason == "v_max reached"
    # factor 1 is the same discretization written differently (conservative form D1 D1
    # instead of the Laplacian's D2, the surface value solved instead of eliminated):
    # measured 7.2e-12 V and 3.7e-10 s at tolerances 1e-11 (2.6e-6 V at the default
    # 1e-8, the integrators' error): 1e-9 V is the integration error, with margin
    assert len(a.t) == len(b.t)
    assert np.max(np.abs(a.outputs["V"] - b.outputs["V"])) < 1e-9
    assert abs(a.t[-1] - b.t[-1]) < 1e-7


# ----- the variable-diffusivity radial model -------------------------------------------------
def test_lithium_conservation_and_the_factor_matters(varying) -> None:
    cell = P2DCell(varying)
    s = simulate_cccv(cell, I_3C, 4.2, 0.0, i_cut=5.0, dt_out=10.0)
    assert s.reason.startswith("i_cut"), s.reason
    li, salt = s.outputs["n_Li_solid"], s.outputs["n_salt"]
    # the Gauss-Jacobi average of 6 N + 4 u N' is exactly 6 N(1) (degree m), so the
    # discrete solid lithium is a linear invariant as in the constant case: measured
    # 7.2e-16 relative on a CC charge (round-off); 1e-12 allows other BLAS and the CV phase
    assert np.max(np.abs(li - li[0])) / li[0] < 1e-12
    assert np.max(np.abs(salt - salt[0])) / salt[0] < 1e-9  # as for the constant cell
    # the factor is felt: the constant cell reaches 4.2 V at 965 s, this one at 635 s
    const = simulate_cc(P2DCell(), I_3C, 0.0, v_max=4.2, dt_out=10.0)
    cc_end = s.events[0][0] if s.events else None
    assert cc_end is not None and cc_end < 0.8 * const.t[-1], (cc_end, const.t[-1])


def test_convergence_in_radial_points_with_a_varying_factor(varying) -> None:
    runs = {nr: simulate_cc(P2DCell(varying, P2DDiscretization(n_r=nr)), I_3C, 0.0,
                            v_max=4.2, dt_out=10.0) for nr in (10, 20)}
    a, b = runs[10], runs[20]
    assert len(a.t) == len(b.t)
    dv = a.outputs["V"] - b.outputs["V"]
    # from t = 30 s (the instantaneous surface response to the step from rest depends on
    # the radial resolution at t = 0, as in the constant case): measured 3.1e-6 V max,
    # 0.97e-6 V RMS, end of charge 1.9e-4 s apart; n_r = 5 is 0.8 mV off. 3e-5 V: margin
    # 10x over the measurement, far below what a discretization error would give
    assert np.max(np.abs(dv[a.t >= 30.0])) < 3e-5
    assert abs(a.t[-1] - b.t[-1]) < 0.01


def _fv_surface(N: int, theta0: float, g: float, tau: np.ndarray) -> np.ndarray:
    """Finite-volume reference, independent of the collocation: N equal shells in
    rho = r/Rp, d theta/d tau = (1/rho^2) d/drho(rho^2 f(theta) d theta/drho), face
    factor at the mean of the neighbours, f(theta_s) d theta/drho(1) = -g; surface value
    from the last cell by the one-sided flux (second order)."""
    h = 1.0 / N
    rf = np.linspace(0.0, 1.0, N + 1)
    vol, area = (rf[1:] ** 3 - rf[:-1] ** 3) / 3.0, rf**2

    def rhs(_t, th):
        flux = np.zeros(N + 1)
        flux[1:-1] = _f(0.5 * (th[1:] + th[:-1])) * (th[1:] - th[:-1]) / h
        flux[-1] = -g
        return (area[1:] * flux[1:] - area[:-1] * flux[:-1]) / vol

    sol = solve_ivp(rhs, (0.0, tau[-1]), np.full(N, theta0), method="BDF", rtol=1e-10,
                    atol=1e-12, t_eval=tau,
                    jac_sparsity=diags([1.0, 1.0, 1.0], [-1, 0, 1], shape=(N, N)))
    assert sol.success
    out = []
    for th in sol.y.T:
        s = th[-1]
        for _ in range(30):  # f(s) (s - th_N) / (h/2) = -g by Newton
            res = _f(s) * (s - th[-1]) / (h / 2) + g
            s -= res / (-3.0 * np.exp(-3.0 * s) * (s - th[-1]) / (h / 2) + _f(s) / (h / 2))
        out.append(s)
    return np.array(out)


def test_single_particle_against_finite_volume() -> None:
    """One negative particle of the cell's own DAE (its ODE rows and its flux condition,
    at a constant pore-wall flux) against a fine finite-volume solution."""
    p = _with(Ds_n_factor=VARYING)
    cell = P2DCell(p, P2DDiscretization(n_r=10))
    lay, m = cell.layout, cell.radial.m
    xs, zs = lay.x_slices(), lay.z_slices()
    theta0, g = 0.2, -0.5  # insertion: d theta/d(r/Rp) = 0.5 / f(theta_s) at the surface
    x0, z0 = cell.rest_state(0.5, theta0)
    jref = cell.I_ref / (p.specific_area("n") * p.F * p.l_n)
    z0[zs["j_n"].start] = g * p.Ds_n * p.cs_max_n / p.Rp_n / jref
    th, ths = ca.SX.sym("th", m), ca.SX.sym("ths")
    i0, iz = xs["sol_n"].start, zs["ths_n"].start
    ode, alg = cell.dae.dae_function(
        ca.vertcat(ca.DM(x0[:i0]), th, ca.DM(x0[i0 + m:])),
        ca.vertcat(ca.DM(z0[:iz]), ths, ca.DM(z0[iz + 1:])), ca.DM(0.0))
    row = lay.nz - lay.ns_n  # the flux conditions are the last rows (p, then n)
    assert ca.depends_on(alg[row], ths) and not ca.depends_on(alg[row - 1], ths)
    surf = ca.rootfinder("surf", "newton", ca.Function("g", [ths, th], [alg[row]]))(
        theta0, th)
    rhs = ca.substitute(ode[i0:i0 + m], ths, surf)
    f_rhs = ca.Function("rhs", [th], [rhs])
    f_jac = ca.Function("rhs_jac", [th], [ca.jacobian(rhs, th)])
    f_surf = ca.Function("surf", [th], [surf])
    t_scale = p.Rp_n**2 / p.Ds_n
    tau = np.linspace(0.0, 0.2, 21)  # the average rises from 0.2 to 0.5
    sol = solve_ivp(lambda _t, y: np.asarray(f_rhs(y)).ravel(), (0.0, tau[-1] * t_scale),
                    np.full(m, theta0), method="Radau", rtol=1e-10, atol=1e-12,
                    t_eval=tau * t_scale, jac=lambda _t, y: np.asarray(f_jac(y)))
    assert sol.success
    ours = np.array([float(f_surf(y)) for y in sol.y.T])
    fv200, fv400 = _fv_surface(200, theta0, g, tau), _fv_surface(400, theta0, g, tau)
    ref = fv400 + (fv400 - fv200) / 3.0  # Richardson: the FV scheme is second order
    assert ours[-1] - ours[1] > 0.4  # the surface moves from 0.27 to 0.72
    # measured: 5.1e-8 at tau = 0.01 (steepest profile), < 1e-9 from tau = 0.02;
    # the FV scheme's own error at N = 400 is 1.8e-6 (Richardson removes it). A
    # non-conservative form or the factor at the wrong nodes is > 1e-3 off.
    assert np.max(np.abs(ours[1:] - ref[1:])) < 5e-7


def test_fast_model_refuses_a_diffusivity_factor_but_takes_a_rate_factor() -> None:
    with pytest.raises(ValueError, match=r"Ds_n_factor.*use solid='full'"):
        P2DCell(_with(Ds_n_factor=VARYING), P2DDiscretization(solid="fast"))
    cell = P2DCell(_with(k_p_factor="0.5 + theta"), P2DDiscretization(solid="fast"))
    x0, z0 = cell.initial_state(50.0)
    assert np.max(np.abs(cell.dae.residual(x0, z0, [0.0]))) < 1e-10


def test_cell_refuses_a_factor_that_is_not_positive() -> None:
    with pytest.raises(ValueError, match=r"'P2DFunctions.k_p_factor' must be finite and > 0 "
                                         r"for theta in \[0, 1\].*at theta = 0"):
        P2DCell(_with(k_p_factor="theta"))


# ----- kinetics ---------------------------------------------------------------------------
@pytest.mark.parametrize("solid", ["full", "fast"])
def test_rate_constant_factor_follows_butler_volmer(solid: str) -> None:
    """A rested cell, then a 3C discharge pulse (the consistent algebraic state at the
    step): at every reaction node eta = Phi1 - Phi2 - U(theta_s) must be
    2RT/F asinh(j / (2 i0)) with i0 = F k g(theta_s) sqrt(c cs (cs_max - cs)), computed
    here from the profiles."""
    g = {"p": lambda th: 0.3 + 2.0 * th**2, "n": lambda th: np.full_like(th, 0.25)}
    p0 = P2DParameters()
    extra = {"Ds_n_factor": VARYING} if solid == "full" else {}
    p = _with(p0, k_p_factor="0.3 + 2*theta**2", k_n_factor="0.25", **extra)
    etas = {}
    for name, params in (("with", p), ("without", p0)):
        cell = P2DCell(params, P2DDiscretization(solid=solid))
        x0, z0 = cell.initial_state(40.0)
        z = cell.dae.consistent_algebraic(x0, [-I_3C], z0)
        pr = cell.profiles(x0, z, -I_3C)
        pos = cell.node_positions
        at_c = np.isin(pos["x"], pos["x_reaction"])
        at_s = np.isin(pos["x_solid"], pos["x_reaction"])
        c, phi2, phi1 = pr["c"][at_c], pr["Phi2"][at_c], pr["Phi1"][at_s]
        n_p = cell.layout.np_
        for r, sl in (("p", slice(0, n_p)), ("n", slice(n_p, None))):
            cs, csmax = pr["cs_surf"][sl], getattr(p, f"cs_max_{r}")
            th = cs / csmax
            gk = g[r](th) if name == "with" else 1.0
            i0 = p.F * getattr(p, f"k_{r}") * gk * np.sqrt(c[sl] * cs * (csmax - cs))
            eta = phi1[sl] - phi2[sl] - (p.U_p(th) if r == "p" else p.U_n(th))
            pred = 2.0 * p.R * p.T / p.F * np.arcsinh(p.F * pr["j"][sl] / (2.0 * i0))
            # Newton tolerance 1e-8 on F eta / RT: 2.6e-10 V; measured 3e-15 V
            np.testing.assert_allclose(eta, pred, rtol=0, atol=1e-9)
            etas[name, r] = eta
    # the factor matters: k_n / 4 triples the negative overpotential (8 -> 25 mV)
    assert np.min(etas["with", "n"] / etas["without", "n"]) > 2.0


# ----- users of the state layout ---------------------------------------------------------------
@pytest.fixture(scope="module")
def pulsed_plant(varying):
    plant = P2DCell(varying, P2DDiscretization(n_r=10))
    x, z = plant.initial_state(0.0)
    sim = Simulator(plant.dae, 30.0)
    for _ in range(3):  # 90 s at 8C: steep radial profiles
        x, z = sim.step(x, z, [168.0])
    return plant, x, z


@pytest.mark.parametrize(("model_params", "solid", "n_r", "tol_V"), [
    # the 8-point polynomial through the 10-point profile: measured 0.16 mV in V, 0.08 mV
    # in eta_plating (the surface is at theta 0.97 with D at 0.25 of Ds: steeper than the
    # constant cell's, where 4 points give 0.05 mV; here 4 points give 2.3 / 3.6 mV)
    ("same", "full", 8, 5e-4),
    ("none", "fast", 10, 1e-9),  # surface stoichiometry and inventory carried exactly
])
def test_state_map_carries_the_surface_unknowns(pulsed_plant, varying, model_params, solid,
                                               n_r, tol_V) -> None:
    plant, x, z = pulsed_plant
    params = varying if model_params == "same" else P2DParameters()
    model = P2DCell(params, P2DDiscretization(solid=solid, n_r=n_r))
    xm, zm = P2DStateMap(plant, model)(x, z)
    assert zm.size == model.layout.nz
    zm = model.dae.consistent_algebraic(xm, [168.0], zm)
    a = plant.dae.evaluate_outputs(x, z, [168.0])
    b = model.dae.evaluate_outputs(xm, zm, [168.0])
    assert b["V"] == pytest.approx(a["V"], abs=tol_V)
    assert b["eta_plating"] == pytest.approx(a["eta_plating"], abs=tol_V)


def test_state_map_from_a_constant_plant_fills_the_surface_unknowns() -> None:
    plant = P2DCell(P2DParameters(), P2DDiscretization(n_r=10))
    x, z = plant.initial_state(0.0)
    x, z = Simulator(plant.dae, 30.0).step(x, z, [168.0])
    model = P2DCell(_with(Ds_p_factor="1", Ds_n_factor="1"), P2DDiscretization(n_r=10))
    xm, zm = P2DStateMap(plant, model)(x, z)
    prof = plant.profiles(x, z, 168.0)
    zs, n_p = model.layout.z_slices(), model.layout.np_
    np.testing.assert_array_equal(zm[zs["ths_p"]], prof["cs_surf"][:n_p] / plant.params.cs_max_p)
    np.testing.assert_array_equal(zm[zs["ths_n"]], prof["cs_surf"][n_p:] / plant.params.cs_max_n)
    # factor 1, same grid: the mapped state is as consistent as the plant's own (its
    # residual is the integrator's, measured 2.4e-10 in both; the two forms of the same
    # equations differ by round-off)
    res_plant = np.max(np.abs(plant.dae.residual(x, z, [168.0])))
    assert np.max(np.abs(model.dae.residual(xm, zm, [168.0]))) < res_plant + 1e-12
    a = plant.dae.evaluate_outputs(x, z, [168.0])
    b = model.dae.evaluate_outputs(xm, zm, [168.0])
    assert b["V"] == pytest.approx(a["V"], abs=1e-12)


def test_closed_loop_with_factor_cells() -> None:
    """The collocation transcription, the loop and the state map on cells with surface
    unknowns (plant n_r = 10, controller n_r = 4): a few Formulation V steps."""
    study = P2DStudy()

    def fac(base: P2DParameters) -> P2DParameters:
        return _with(base, Ds_n_factor=VARYING, k_n_factor="0.5 + theta")

    plant_cell = P2DCell(fac(P2DParameters.table_aiv_plant()),
                         P2DDiscretization.uniform(3, n_r=10), name="plant")
    model_cell = P2DCell(fac(P2DParameters.table_aiv_model()),
                         P2DDiscretization.uniform(3, n_r=4), name="model")
    ctrl = NMPC(model_cell.dae, study.config("V"))
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    x0, z0 = plant_cell.initial_state(0.0)
    res = run_closed_loop(ctrl, plant, x0, z0, 3, u0=0.0,
                          estimator=P2DStateMap(plant_cell, model_cell))
    assert res.outcome == "completed", res.stop_reason
    assert not res.fallback.any()
    assert np.all(res.u[:, 0] > 0.0)  # charging from SOC 0 %
