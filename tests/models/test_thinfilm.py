"""Thin-film DAE: algebraic consistency, equilibrium, charge balance, validation."""

from __future__ import annotations

import numpy as np
import pytest

from lionmpc.models.dae import ModelError
from lionmpc.models.simulator import Simulator
from lionmpc.models.thinfilm import ThinFilmParameters, thin_film_initial_state


def test_film_capacity_matches_spec(tf_params):
    # SPEC section 2: rho V / W = 3.668e-7 mol/cm^2 (4 significant digits given)
    assert tf_params.film_capacity == pytest.approx(3.668e-7, rel=1e-3)


def test_equilibrium_potential_at_zero_current(tf_model, tf_params):
    # Consistent initialization (Newton on g) against an independent bisection of
    # j1 + j2 = 0; both converge to machine precision, so 1e-9 V is generous.
    for y0 in (0.05, 0.5, 0.9):
        _, z0 = thin_film_initial_state(tf_model, y0, I_app0=0.0)
        assert z0[0] == pytest.approx(tf_params.equilibrium_potential(y0), abs=1e-9)


def test_algebraic_equation_holds_along_simulation(tf_model, tf_x0z0):
    sim = Simulator(tf_model, 100.0, substeps=5)
    x, z = tf_x0z0
    worst = 0.0
    for u in (2.0, 2.0, 0.5, 3.0, 0.0, 1.0):
        X, Z, _ = sim.step_dense(x, z, [u])
        for xs, zs in zip(X, Z, strict=True):
            worst = max(worst, np.max(np.abs(tf_model.residual(xs, zs, [u]))))
        x, z = X[-1], Z[-1]
    # residual in units of I_app (scaled current); IDAS solves g to ~reltol 1e-8
    assert worst < 1e-6


def test_charge_balance_of_y_against_integrated_current(tf_model, tf_params, tf_x0z0):
    # d y / dt = j1 / (F rho V / W): integrate j1 from the dense outputs (trapezoid on
    # 200 points per interval) and compare with the change in y. Trapezoid error on this
    # smooth curve is below 1e-5 in y.
    sim = Simulator(tf_model, 100.0, substeps=200)
    x, z = tf_x0z0
    j1_idx = tf_model.output_index("j1")
    charge, y_start = 0.0, x[0]
    for u in (2.0, 2.0, 1.0):
        X, Z, z_start = sim.step_dense(x, z, [u])
        j1 = [tf_model.evaluate_outputs(x, z_start, [u])["j1"]]
        j1 += [float(np.asarray(tf_model.output_function(xs, zs, [u]))[j1_idx, 0])
               for xs, zs in zip(X, Z, strict=True)]
        t = np.concatenate([[0.0], sim.t_sub])
        charge += np.trapezoid(j1, t)
        x, z = X[-1], Z[-1]
    dy = x[0] - y_start
    assert dy == pytest.approx(charge / (tf_params.F * tf_params.film_capacity), abs=1e-5)
    # and the side reaction is small at these potentials: y follows the applied charge
    applied = tf_params.I1 * (2 + 2 + 1) * 100.0 / (tf_params.F * tf_params.film_capacity)
    assert dy == pytest.approx(applied, rel=1e-3)


def test_plant_and_model_really_differ(tf_model, tf_plant_model, tf_x0z0):
    U = [2.0] * 10
    _, Xm, _ = Simulator(tf_model, 100.0).simulate(*tf_x0z0, U)
    _, Xp, _ = Simulator(tf_plant_model, 100.0).simulate(*tf_x0z0, U)
    # W + 10 % makes y move ~10 % faster: after 1000 s y differs by ~0.05
    assert Xp[-1, 0] - Xm[-1, 0] > 0.03


@pytest.mark.parametrize(("name", "value"), [("W", -1.0), ("rho", 0.0), ("T", float("nan")),
                                             ("phi1", 12.0)])
def test_bad_parameters_raise_naming_them(name, value):
    with pytest.raises(ValueError, match=name):
        ThinFilmParameters(**{name: value})


def test_unknown_parameter_in_replace(tf_params):
    with pytest.raises(KeyError, match="unknown thin-film parameter"):
        tf_params.replace(Wmass=1.0)


def test_initial_mole_fraction_range(tf_model):
    with pytest.raises(ValueError, match="y0 must be in"):
        thin_film_initial_state(tf_model, 1.2)


def test_model_rejects_size_mismatch():
    import casadi as ca

    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    with pytest.raises(ModelError, match="ode has 1 entries but x has 2"):
        from lionmpc.models.dae import DAEModel

        DAEModel(x=x, z=ca.SX(0, 1), u=u, ode=u, alg=ca.SX(0, 1), outputs={})
