"""The simplified-Newton Radau IIA stepper (codegen.stepper, codegen.sparse_lu), its plant
(codegen.plant.CompiledSimulator) and protocol (codegen.protocol.compiled_cc), against
IDAS at tolerance 1e-10 on the same model and the converged PyBaMM DFN reference.

The P2D tests run the stepper uncompiled (a compiler that does not exist: CasADi's
virtual machine evaluates the same SX expressions the C code is generated from), so
that they do not spend minutes in gcc; a small model checks compiled == uncompiled.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from lionmpc.codegen.plant import (
    CompiledSimulator,
    RadauSettings,
    RadauStepper,
    dense_basis,
    p2d_pivot_point,
)
from lionmpc.codegen.protocol import compiled_cc, radau_stepper
from lionmpc.codegen.sparse_lu import factorize, pivot_order
from lionmpc.codegen.stepper import radau_iia_tableau, simplified_radau_step
from lionmpc.models.p2d import P2DCell, P2DDiscretization, simulate_cc
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.models.thinfilm import thin_film_initial_state, thin_film_model

REF = IntegratorOptions(abstol=1e-10, reltol=1e-10, max_num_steps=200000)
DATA = Path(__file__).resolve().parents[1] / "data"
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc on PATH")


def _vm(**kw) -> RadauSettings:
    """Settings whose compiler does not exist: the stepper runs uncompiled."""
    return RadauSettings(compiler="lionmpc-no-such-cc", **kw)


@pytest.fixture(scope="module")
def cell() -> P2DCell:
    return P2DCell(discretization=P2DDiscretization(n_p=3, n_s=3, n_n=3, solid="full",
                                                    n_r=10))


@pytest.fixture(scope="module")
def stepper(cell) -> RadauStepper:
    return radau_stepper(cell, _vm())


@pytest.fixture(scope="module")
def mid_charge(cell):
    x, z = simulate_cc(cell, 63.0, 0.0, t_max=300.0).final_state
    return x, cell.dae.consistent_algebraic(x, [63.0], z)


# ----- the pieces --------------------------------------------------------------------------
def _random_matrix(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A = sp.random(n, n, density=0.3, random_state=rng).toarray() * rng.normal(size=(n, n))
    A += np.diag(rng.uniform(0.1, 1.0, n) * rng.choice([-1, 1], n))
    return A[rng.permutation(n)]  # rows permuted: pivoting is needed


@settings(max_examples=15, deadline=None)
@given(n=st.integers(2, 14), seed=st.integers(0, 2**31 - 1))
def test_static_lu_solves_like_dense_lapack(n, seed):
    """Real and complex: the SX factors solve the system they were built for, to
    round-off relative to the conditioning (numpy.linalg.solve as the reference)."""
    A = _random_matrix(n, seed)
    B = np.diag(np.random.default_rng(seed + 1).uniform(0.5, 2.0, n))
    rows, cols = pivot_order(A)
    As = ca.SX.sym("A", ca.Sparsity.dense(n, n))
    b = ca.SX.sym("b", n)
    lu = factorize(As, None, rows, cols)
    x = np.asarray(ca.Function("f", [As, b], [lu.solve(b)])(A, np.arange(1.0, n + 1)))
    ref = np.linalg.solve(A, np.arange(1.0, n + 1))
    cond = np.linalg.cond(A)
    assert np.max(np.abs(x.ravel() - ref)) <= 1e-12 * cond * max(1.0, np.max(np.abs(ref)))
    Bi = ca.SX(ca.DM(B))  # complex: A + i B (imaginary part on the diagonal)
    lu_c = factorize(As, ca.project(Bi, As.sparsity()), rows, cols)
    xr, xi = ca.Function("g", [As, b], list(lu_c.solve((b, None))))(A, np.ones(n))
    ref_c = np.linalg.solve(A + 1j * B, np.ones(n))
    got = np.asarray(xr).ravel() + 1j * np.asarray(xi).ravel()
    cond_c = np.linalg.cond(A + 1j * B)
    assert np.max(np.abs(got - ref_c)) <= 1e-12 * cond_c * max(1.0, np.max(np.abs(ref_c)))


def test_pivot_order_must_fit_the_sparsity():
    A = ca.SX.sym("A", ca.Sparsity.diag(3))
    with pytest.raises(ValueError, match="structurally zero pivot"):
        factorize(A, None, np.array([1, 0, 2]), np.arange(3))
    with pytest.raises(ValueError, match="square"):
        factorize(ca.SX.sym("B", 2, 3), None, np.arange(2), np.arange(2))


def test_tableau_block_diagonalizes_the_inverse_of_A():
    tab = radau_iia_tableau()
    Lam = np.array([[tab["gamma"], 0, 0], [0, tab["alpha"], tab["beta"]],
                    [0, -tab["beta"], tab["alpha"]]])
    assert np.allclose(tab["T"] @ Lam @ tab["Tinv"], tab["Ainv"], atol=1e-12)
    # Hairer-Wanner's values of the real eigenvalue and the complex pair of A^-1
    assert tab["gamma"] == pytest.approx(3.637834252744496, abs=1e-12)
    assert complex(tab["alpha"], tab["beta"]) == pytest.approx(
        complex(2.681082873627752, 3.050430199247411), abs=1e-12)
    # the collocation polynomial interpolates the stages: B(c_j) = e_j, and reproduces
    # any cubic through 0 (here s^3 - 2 s^2 + s/2) exactly
    assert np.allclose(dense_basis(tab["c"]), np.eye(3), atol=1e-13)
    s = np.linspace(0.0, 1.5, 7)
    cubic = lambda v: v ** 3 - 2 * v ** 2 + v / 2  # noqa: E731
    assert np.allclose(dense_basis(s) @ cubic(tab["c"]), cubic(s), atol=1e-13)


def test_bad_settings_are_refused_before_anything_is_built(cell):
    for kw, word in ((dict(iterations=0), "iterations"), (dict(abstol=0.0), "abstol"),
                     (dict(newton_tol=1.0), "newton_tol"), (dict(compiler=""), "compiler"),
                     (dict(cache_dir=3), "cache_dir")):
        with pytest.raises(ValueError, match=word):
            RadauSettings(**kw)
    with pytest.raises(ValueError, match="iterations"):
        simplified_radau_step(cell.dae, p2d_pivot_point(cell), iterations=31)
    with pytest.raises(ValueError, match="dt"):
        CompiledSimulator(cell.dae, -1.0, p2d_pivot_point(cell))


# ----- the P2D plant step and protocol ------------------------------------------------------
def test_no_compiler_runs_uncompiled_and_says_so(stepper):
    assert not stepper.compiled
    assert any("no C compiler" in m for m in stepper.messages)


def test_plant_step_matches_tight_idas(cell, stepper, mid_charge):
    """One 30 s step at 3C mid-charge, and steps from rest into +-3C (input jumps)."""
    dae = cell.dae
    x0, z0 = cell.initial_state(20.0)
    for x, z, u in ((*mid_charge, 63.0), (x0, z0, 63.0), (x0, z0, -63.0)):
        sim = CompiledSimulator(dae, 30.0, None, stepper=stepper)
        xr, zr = Simulator(dae, 30.0, REF).step(x, z, [u])
        xs, zs = sim.step(x, z, [u])
        dv = abs(dae.evaluate_outputs(xs, zs, [u])["V"] - dae.evaluate_outputs(xr, zr, [u])["V"])
        # measured 0.44 uV (mid-charge, one compiled call), 0.061 / 0.26 uV (jumps from
        # rest, ~20 compiled calls); bound 1 uV: 2.3x margin, and the same order as the
        # IDAS default's 0.64 uV on this step
        assert dv < 1e-6, (u, dv)
        assert np.max(np.abs(xs - xr)) < 1e-5  # measured <= 5e-7 (scaled states)
        assert not sim.fallbacks


def test_plant_in_a_closed_loop_like_sequence_matches_tight_idas(cell, stepper, mid_charge):
    """Four 30 s intervals with a new current each (63, 50, 40, 55 A/m^2), as a plant in
    a closed loop sees them, and the dense output between samples."""
    dae = cell.dae
    x, z = mid_charge
    U = [[63.0], [50.0], [40.0], [55.0]]
    sim = CompiledSimulator(dae, 30.0, None, stepper=stepper, substeps=3)
    _, X, Z = sim.simulate(x, z, U)
    _, Xr, Zr = Simulator(dae, 30.0, REF).simulate(x, z, U)
    V = [dae.evaluate_outputs(X[k], Z[k], U[max(k - 1, 0)])["V"] for k in range(len(X))]
    Vr = [dae.evaluate_outputs(Xr[k], Zr[k], U[max(k - 1, 0)])["V"] for k in range(len(X))]
    # measured max 0.44 uV and 4.5e-6 in the scaled states (23 compiled calls for the
    # four intervals); bounds 1 uV and 2e-5
    assert np.max(np.abs(np.subtract(V, Vr))) < 1e-6
    assert np.max(np.abs(X - Xr)) < 2e-5 and not sim.fallbacks
    Xd, Zd, _ = sim.step_dense(X[1], Z[1], [50.0])
    Xe, Ze, _ = Simulator(dae, 30.0, REF, substeps=3).step_dense(Xr[1], Zr[1], [50.0])
    assert Xd.shape == Xe.shape == (3, dae.nx) and Zd.shape == Ze.shape == (3, dae.nz)
    dv = [abs(dae.evaluate_outputs(Xd[k], Zd[k], [50.0])["V"]
              - dae.evaluate_outputs(Xe[k], Ze[k], [50.0])["V"]) for k in range(3)]
    # at 10 and 20 s the states come from the collocation polynomial (z interpolated):
    # measured 0.90 / 0.17 / 0.13 uV; bound 2 uV
    assert max(dv) < 2e-6


def _voltage_errors(pd, sol, ref, reference_csv: str) -> tuple[float, float]:
    """(max |V - V_IDAS| over the reference run up to the compiled run's end [V], RMS
    of V against the PyBaMM DFN file's cell voltage from 30 s on [V])."""
    t = ref.t[ref.t <= sol.t[-1]]
    dv = float(np.max(np.abs(np.interp(t, sol.t, sol.V) - np.interp(t, ref.t, ref.V))))
    data = pd.read_csv(DATA / reference_csv)
    tr = data["Time [s]"].to_numpy()
    tt = tr[(tr >= 30.0) & (tr <= min(tr[-1], sol.t[-1]))]
    err = np.interp(tt, sol.t, sol.V) - np.interp(tt, tr, data["Cell voltage [V]"])
    return dv, float(np.sqrt(np.mean(err ** 2)))


def test_compiled_cc_charge_matches_tight_idas_and_pybamm(cell, stepper):
    pd = pytest.importorskip("pandas")
    sol = compiled_cc(cell, 63.0, 0.0, v_max=4.2, dt_out=1.0, settings=_vm())
    ref = simulate_cc(cell, 63.0, 0.0, v_max=4.2, dt_out=1.0, options=REF)
    assert sol.reason == ref.reason == "v_max reached"
    # measured 57 compiled calls (8 rejected attempts); 200 bounds a runaway controller
    assert sol.stats["fallbacks"] == 0 and sol.stats["integrator_calls"] < 200
    # cut-off time: measured 0.23 ms early; bound 5 ms (the IDAS default's is 3.7 ms late)
    assert abs(sol.t[-1] - ref.t[-1]) < 5e-3
    assert sol.V[-1] == pytest.approx(4.2, abs=1e-5)  # on the event, to its tolerance
    dv, rms = _voltage_errors(pd, sol, ref, "pybamm_charge_63.csv")
    # measured 51 uV (tolerance 1e-5; the dense output between steps included), bound
    # 100 uV: still 5x below the 0.5 mV target and 2x below the spatial error's RMS
    assert dv < 1e-4
    # against the converged DFN: measured RMS 0.2007 mV, the IDAS default's 0.201 mV;
    # bound: the target 0.5 mV, and no more than 10 uV above the default
    assert rms < min(5e-4, 0.201e-3 + 1e-5)


@pytest.mark.slow
def test_compiled_cc_1c_discharge_to_v_min(cell, stepper):
    """A 1C discharge from 100 % SOC to 2.8 V (another part of the operating range than
    the static pivot point, and the knee of the discharge) against IDAS 1e-10 and the
    PyBaMM DFN reference."""
    pd = pytest.importorskip("pandas")
    sol = compiled_cc(cell, -21.0, 100.0, v_min=2.8, t_max=7200.0, dt_out=1.0,
                      settings=_vm())
    ref = simulate_cc(cell, -21.0, 100.0, v_min=2.8, t_max=7200.0, dt_out=1.0, options=REF)
    assert sol.reason == ref.reason == "v_min reached" and sol.stats["fallbacks"] == 0
    assert abs(sol.t[-1] - ref.t[-1]) < 5e-3  # measured 0.01 ms
    dv, rms = _voltage_errors(pd, sol, ref, "pybamm_discharge_21.csv")
    # measured 126 uV (the IDAS default: 26 uV), near the knee; bound 200 uV
    assert dv < 2e-4
    # measured RMS 0.0983 mV against the DFN, the IDAS default 0.0984 mV; bound +10 uV
    assert rms < 0.0984e-3 + 1e-5


def test_plant_falls_back_to_idas_loudly(cell, stepper, mid_charge, caplog):
    """A Newton tolerance that cannot be met: every step is rejected down to the
    shortest step, the interval is done by IDAS, the reason is kept and logged."""
    x, z = mid_charge
    strict = stepper.retuned(_vm(newton_tol=1e-14))
    sim = CompiledSimulator(cell.dae, 30.0, None, stepper=strict)
    with caplog.at_level(logging.WARNING, logger="lionmpc.codegen"):
        xs, zs = sim.step(x, z, [63.0])
    xr, zr = Simulator(cell.dae, 30.0).step(x, z, [63.0])
    assert np.array_equal(xs, xr) and np.array_equal(zs, zr)  # IDAS, default options
    assert len(sim.fallbacks) == 1 and sim.stats.fallbacks == 1
    assert "Newton residual" in sim.fallbacks[0] and "IDAS instead" in sim.fallbacks[0]
    assert "IDAS instead" in caplog.text


def test_protocol_falls_back_to_idas_and_keeps_the_data(cell, stepper):
    strict = _vm(newton_tol=1e-14)
    sol = compiled_cc(cell, 63.0, 0.0, t_max=60.0, settings=strict)
    ref = simulate_cc(cell, 63.0, 0.0, t_max=60.0)
    assert sol.stats["fallbacks"] == 1
    assert any("compiled Radau failed" in r and "IDAS for the rest" in r
               for _, r in sol.events)
    assert sol.reason == ref.reason == "t_max"
    assert np.allclose(sol.t, ref.t) and np.max(np.abs(sol.V - ref.V)) < 1e-9


@needs_gcc
def test_compiled_step_equals_uncompiled(tmp_path):
    """The thin-film DAE (small: compiles in seconds): the C function and the virtual
    machine give the same step to round-off."""
    model = thin_film_model()
    x0, z0 = thin_film_initial_state(model, 0.05, 1.0)
    point = (x0, z0, [1.0])
    compiled = RadauStepper(model, point, RadauSettings(cache_dir=str(tmp_path)))
    plain = RadauStepper(model, point, _vm())
    assert compiled.compiled and not plain.compiled
    a = compiled(x0, z0, np.array([1.0]), 5.0)
    b = plain(x0, z0, np.array([1.0]), 5.0)
    for u, v in zip(a, b, strict=True):
        assert np.allclose(u, v, rtol=1e-12, atol=1e-14)
    sim = CompiledSimulator(model, 5.0, point, RadauSettings(cache_dir=str(tmp_path)))
    ref = Simulator(model, 5.0, REF)
    xs, zs = sim.step(x0, z0, [1.0])
    xr, zr = ref.step(x0, z0, [1.0])
    # measured 3e-14 (y) and 1.3e-12 V (z) in one compiled call (IDAS's default: 3.5e-12 /
    # 3.0e-12); bound 1e-9
    assert abs(xs[0] - xr[0]) < 1e-9 and abs(zs[0] - zr[0]) < 1e-9


@needs_gcc
def test_compiled_simulator_is_a_closed_loop_plant(tmp_path):
    """``CompiledSimulator`` satisfies :class:`lionmpc.plants.Plant` (its ``options``
    are the stepper's settings): a thin-film closed loop on it applies the currents of
    the same loop on IDAS to the plants' agreement (the controller is the same)."""
    from lionmpc.control import NMPC, NMPCConfig, run_closed_loop

    model = thin_film_model()
    x0, z0 = thin_film_initial_state(model, 0.05, 0.0)
    cfg = NMPCConfig(p=3, m=2, dt=100.0, controlled="y", setpoint=0.2, u_bounds=(0, 3),
                     transcription="sqp", prediction_check="off")
    settings = RadauSettings(abstol=1e-8, reltol=1e-8, newton_tol=1e-8,
                             cache_dir=str(tmp_path))
    radau = CompiledSimulator(model, 100.0, (x0, z0, [1.0]), settings, substeps=2)
    assert radau.options is settings
    runs = [run_closed_loop(NMPC(model, cfg), plant, x0, z0, 8)
            for plant in (radau, Simulator(model, 100.0, REF, substeps=2))]
    assert runs[0].completed and runs[0].n_steps == 8
    # the plants agree to their tolerances (1e-8) and the SQP's moves to 1e-6: measured
    # 1.4e-9 in u and in the outputs at the samples, bound 1e-6
    assert np.max(np.abs(runs[0].u - runs[1].u)) < 1e-6
    assert np.max(np.abs(runs[0].y - runs[1].y)) < 1e-6
    # between the samples the Radau plant's states are its collocation polynomial
    # (order 3, the documented dense output), not a converged solve: measured 4e-5
    assert np.max(np.abs(runs[0].y_dense - runs[1].y_dense)) < 2e-4


def test_generated_code_holds_one_newton_iteration(tmp_path):
    """The Newton iteration is one SX Function that the step calls ``iterations`` times,
    so the generated C grows by one call line per iteration, not by the iteration's
    arithmetic (the unrolled step's did: the P2D library was 2.7 MB, now 1.5 MB, and
    compiled in 61 s, now 40 s). Measured on the thin film: 10 more iterations add 2.2 k
    characters to 20.9 k (unrolled: 32.1 k to 18.9 k); bound a quarter of the source."""
    model = thin_film_model()
    x0, z0 = thin_film_initial_state(model, 0.05, 1.0)
    sizes = {}
    for k in (2, 12):
        f = simplified_radau_step(model, (x0, z0, [1.0]), k)
        gen = ca.CodeGenerator(f"step{k}.c")
        gen.add(f)
        sizes[k] = len(gen.dump())
    assert sizes[12] - sizes[2] < 0.25 * sizes[2]
    # and the iteration count still acts: measured residual 0.139 after 1 iteration,
    # 2.1e-3 after 3 (a 50 s step from the constant guess); bound a tenth
    res = [float(simplified_radau_step(model, (x0, z0, [1.0]), k)(
        x0, z0, 1.0, 50.0, np.zeros(3 * (model.nx + model.nz)), np.r_[x0, z0], 1e-6,
        1e-6)[2]) for k in (1, 3)]
    assert res[1] < 0.1 * res[0]


def test_non_finite_stages_are_rejected():
    """A Newton guess with NaN: the NaN-safe residual is inf, so the step is rejected
    with the reason (the caller relies on a finite residual meaning finite stages)."""
    model = thin_film_model()
    x0, z0 = thin_film_initial_state(model, 0.05, 1.0)
    stepper = RadauStepper(model, (x0, z0, [1.0]), _vm())
    guess = np.zeros((3, model.nx + model.nz))
    guess[1, -1] = np.nan
    Z, res, _, why = stepper.attempt(x0, z0, np.array([1.0]), 5.0, guess)
    assert res == np.inf and "Newton residual inf" in why
    assert stepper.stats.rejected == 1
    # the same step from a finite guess is accepted
    Z, res, _, why = stepper.attempt(x0, z0, np.array([1.0]), 5.0, np.zeros_like(guess))
    assert why == "" and np.isfinite(res) and np.all(np.isfinite(Z))


def test_a_stage_hidden_by_fmax_is_still_rejected():
    """An algebraic unknown that enters its equation only through ``fmax`` (which drops
    a NaN): a NaN stage leaves the equations finite (here 1e-5, below ``newton_tol``),
    so the step's residual must test the stages themselves. Without that the step
    with NaN stages was accepted (measured)."""
    from lionmpc.models.dae import DAEModel

    x, z, u = ca.SX.sym("x"), ca.SX.sym("z"), ca.SX.sym("u")
    model = DAEModel(x=x, z=z, u=u, ode=-x + u, alg=ca.fmax(z, x - 1e-5) - x,
                     outputs={"y": x}, name="masked")
    stepper = RadauStepper(model, ([1.0], [1.0], [1.0]), _vm())
    guess = np.zeros((3, 2))
    guess[:, 1] = np.nan
    Z, res, _, why = stepper.attempt(np.array([1.0]), np.array([1.0]), np.array([1.0]),
                                     1.0, guess)
    assert res == np.inf and "Newton residual inf" in why
    Z, res, _, why = stepper.attempt(np.array([1.0]), np.array([1.0]), np.array([1.0]),
                                     1.0, np.zeros((3, 2)))
    assert why == "" and np.all(np.isfinite(Z))


def test_one_point_interval_equals_the_dense_path():
    """``substeps=1`` takes the last step's end state directly; it equals the end
    point of the same steps' dense output (``substeps=2``), to the bit."""
    model = thin_film_model()
    x0, z0 = thin_film_initial_state(model, 0.05, 0.0)
    point = (x0, z0, [1.0])
    one = CompiledSimulator(model, 50.0, point, _vm())
    two = CompiledSimulator(model, 50.0, point, stepper=one.stepper.retuned(_vm()),
                            substeps=2)
    x, z = x0, z0
    for u in (1.0, 1.0, 2.0):
        X1, Z1, _ = one.step_dense(x, z, [u])
        X, Z, _ = two.step_dense(x, z, [u])
        assert X1.shape == (1, model.nx) and Z1.shape == (1, model.nz)
        assert np.array_equal(X1[0], X[-1]) and np.array_equal(Z1[0], Z[-1])
        x, z = X1[0], Z1[0]
