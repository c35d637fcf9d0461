"""``jit=True`` with ``transcription="collocation"``: the compiled solver step
(:mod:`lionmpc.control.compiled`) on the thin film (paper Formulation III)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lionmpc.codegen import FunctionCache
from lionmpc.control import NMPC, ConfigurationError, run_closed_loop
from lionmpc.control.compiled import _OUT, CompiledCollocation
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.models.thinfilm import thin_film_initial_state
from lionmpc.studies.thinfilm import ThinFilmStudy

#: the study's single-shooting solve (``jit=False``: the paper's method, the study's
#: default before the compiled step was; an independent reference here)
STUDY = ThinFilmStudy(jit=False)
DEFAULT = dataclasses.replace(STUDY.config(2.0), prediction_check="off")
FAST = dataclasses.replace(dataclasses.replace(STUDY, jit=True).config(2.0),
                           prediction_check="off")
#: states of the study's loop: bound active (0.05), approach (0.85, 0.89), setpoint (0.9)
STATES = (0.05, 0.85, 0.89, 0.9)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One cache folder for the module: the step compiles once (3-6 s, loaded machine)."""
    folder = tmp_path_factory.mktemp("jit-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LIONMPC_CACHE_DIR", str(folder))
        yield folder


@pytest.fixture(scope="module")
def fast(tf_model, cache):
    return NMPC(tf_model, FAST)


def _solve(ctrl, model, y, u_prev=0.0, warm=None):
    x0, z0 = thin_film_initial_state(model, y)
    return ctrl.transcription.solve(x0, z0, np.array([u_prev]),
                                    ctrl.problem.setpoint_horizon(0.0), warm=warm)


def test_compiled_plan_is_the_shooting_solves_optimum(tf_model, fast):
    """The compiled step's plan against (a) the shooting solve (single shooting, IDAS,
    BFGS sqpmethod at tol 1e-8) and (b) a tight one (IDAS at 1e-12, sqpmethod tol 1e-12),
    both independent of the collocation and of the compiled code."""
    if not fast.transcription.compiled:
        pytest.skip("no working C compiler (the uncompiled path is tested below)")
    default = NMPC(tf_model, DEFAULT)
    tight = NMPC(tf_model, dataclasses.replace(
        DEFAULT, integrator=IntegratorOptions(abstol=1e-12, reltol=1e-12), tol=1e-12,
        max_iter=300))
    for y in STATES:
        sol = _solve(fast, tf_model, y)
        assert sol.success and sol.iterations == -1, sol.status
        assert sol.status.startswith("Solve_Succeeded (jit, compiled;"), sol.status
        ref = _solve(default, tf_model, y)
        # measured up to 3.5e-6 x I_max (shooting's BFGS stops at its stationarity
        # tolerance 1e-8 on an objective of curvature ~1e-3): 1e-5 x I_max
        np.testing.assert_allclose(sol.U, ref.U, atol=1e-5 * 2.0, rtol=0)
        # measured 6e-10 x I_max against the tight solve: 1e-8 x I_max
        np.testing.assert_allclose(sol.U, _solve(tight, tf_model, y).U, atol=1e-8 * 2.0,
                                   rtol=0)
        # its predictions are the model's under its plan (IDAS at 1e-10): measured
        # 1e-9 (Radau degree 4 over 100 s): 1e-7
        x0, z0 = thin_film_initial_state(tf_model, y)
        np.testing.assert_allclose(sol.y_pred, fast.transcription.predict(x0, z0, sol.U),
                                   atol=1e-7, rtol=0)
    # warm-started from a shooting-shaped solution (after a fallback): a simulated guess
    warm = _solve(default, tf_model, 0.89)
    sol = _solve(fast, tf_model, 0.89, u_prev=float(warm.U[0, 0]), warm=warm)
    assert sol.success and sol.status.startswith("Solve_Succeeded (jit, compiled;"), sol.status


def _uncompiled(cfg):
    """The same configuration with ``jit=False``: what the compiled step must agree with."""
    return dataclasses.replace(cfg, jit=False)


def _corrupt(tr, output: str, calls: set[int]):
    """Let the compiled call of ``tr`` leave NaN in its result ``output`` at the given call
    numbers (0-based), the rest untouched (forces a failed compiled solve)."""
    trigger, count, k = tr._trigger, iter(range(10**6)), _OUT.index(output)

    def corrupted():
        trigger()
        if next(count) in calls:
            tr._res[k][0] = np.nan

    tr._trigger = corrupted


def test_soft_bound_kkt_failure_is_redone_uncompiled_like_jit_false(
        tf_model, tf_plant_model, cache):
    """The case of benchmarks/bench_thinfilm.py's ``soft z bound``: I_max 2, a soft
    ``z <= 0.46`` V, 40 steps. At one step qrqp's QP fails (KKT stationarity 0.0226:
    the degenerate QPs of one slack per row); the compiled solve's check catches it, the
    uncompiled solve of the same step fails too (Search_Direction_Becomes_Too_Small) and
    the NMPC's fallback input is applied: the jit=False loop, step for step."""
    cfg = dataclasses.replace(FAST, output_bounds={"z": (-np.inf, 0.46)})
    x0, z0 = thin_film_initial_state(tf_plant_model, STUDY.y0)
    plant = Simulator(tf_plant_model, STUDY.dt)
    jit = NMPC(tf_model, cfg)
    a = run_closed_loop(jit, plant, x0, z0, 40, u0=0.0)
    b = run_closed_loop(NMPC(tf_model, _uncompiled(cfg)), plant, x0, z0, 40, u0=0.0)
    redone = [k for k, s in enumerate(a.status) if s.startswith("jit collocation: KKT ")]
    assert len(redone) == 1 and jit.transcription.redone == 1, a.status  # measured: step 36
    k = redone[0]
    assert a.status[k].endswith(f"; solved uncompiled: {b.status[k]}"), a.status[k]
    assert not b.success[k] and not a.success[k]
    np.testing.assert_array_equal(a.fallback, b.fallback)
    assert list(np.flatnonzero(a.fallback)) == [k]
    # compiled against uncompiled arithmetic: measured 0.0; 1e-12 x I_max
    np.testing.assert_allclose(a.u, b.u, atol=1e-12 * 2.0, rtol=0)
    np.testing.assert_allclose(a.plan, b.plan, atol=1e-12 * 2.0, rtol=0)


@pytest.mark.parametrize("output", ["lam_x", "lam_g", "w"])
def test_a_nan_in_the_compiled_solution_fails_the_acceptance(tf_model, fast, output):
    """CasADi's fmax/mmax drop NaN, so a NaN multiplier does not show in the KKT
    residuals: every output is checked for finiteness (before: lam_x/lam_g were not)."""
    tr = NMPC(tf_model, FAST).transcription  # a new controller: its own trigger
    _corrupt(tr, output, {0})
    sol = _solve_tr(tr, tf_model, 0.85)
    assert sol.status.startswith(f"jit collocation: non-finite {output}; solved "
                                 "uncompiled: Solve_Succeeded"), sol.status
    ref = _solve(NMPC(tf_model, _uncompiled(FAST)), tf_model, 0.85)
    np.testing.assert_array_equal(sol.U, ref.U)
    assert np.all(np.isfinite(sol.lam_x)) and np.all(np.isfinite(sol.lam_g))


def _solve_tr(tr, model, y, u_prev=0.0, warm=None):
    x0, z0 = thin_film_initial_state(model, y)
    return tr.solve(x0, z0, np.array([u_prev]), tr.problem.setpoint_horizon(0.0), warm=warm)


def test_jit_and_uncompiled_loops_give_the_same_plans(tf_model, tf_plant_model, cache):
    """jit=True against jit=False on a 12-step loop of the study in which the compiled
    solves of steps 3 and 7 fail (NaN multipliers, forced): same plans at every step."""
    x0, z0 = thin_film_initial_state(tf_plant_model, STUDY.y0)
    plant = Simulator(tf_plant_model, STUDY.dt)
    jit = NMPC(tf_model, FAST)
    _corrupt(jit.transcription, "lam_g", {3, 7})
    a = run_closed_loop(jit, plant, x0, z0, 12, u0=0.0)
    b = run_closed_loop(NMPC(tf_model, _uncompiled(FAST)), plant, x0, z0, 12, u0=0.0)
    redone = [k for k, s in enumerate(a.status) if "solved uncompiled" in s]
    assert redone == [3, 7], a.status
    assert not a.fallback.any() and not b.fallback.any()
    # compiled against uncompiled arithmetic (gcc -O2, no fast-math): measured 0.0 on
    # this loop; 1e-12 x I_max for a compiler that reorders
    np.testing.assert_allclose(a.plan, b.plan, atol=1e-12 * 2.0, rtol=0)
    np.testing.assert_allclose(a.u, b.u, atol=1e-12 * 2.0, rtol=0)
    # iterations: none reported by the compiled solves, an empty cell in the table
    frame = a.to_frame()
    it = frame["NMPC iterations [-]"].to_numpy()
    assert np.isnan(it[0]) and not np.isnan(it[3]) and it[3] >= 1


def test_no_compiler_runs_the_same_step_uncompiled(tf_model, fast, tmp_path):
    problem = FAST.resolve(tf_model)
    vm = CompiledCollocation(tf_model, problem,
                             cache=FunctionCache(tmp_path, compiler="lionmpc-no-such-cc"))
    assert not vm.compiled
    assert any("no C compiler" in m for m in vm.jit_messages)
    assert vm._step.class_name() != "External"
    x0, z0 = thin_film_initial_state(tf_model, 0.89)
    v_set = fast.problem.setpoint_horizon(0.0)
    a = vm.solve(x0, z0, np.zeros(1), v_set)
    b = fast.transcription.solve(x0, z0, np.zeros(1), v_set)
    assert a.success and b.success
    assert a.status.startswith("Solve_Succeeded (jit, uncompiled;"), a.status
    # same algorithm, compiled or not: measured 0.0 in U and in the whole decision vector
    # at the four STATES (gcc -O2 without -ffast-math keeps the operations and their order;
    # x86-64 without -march has no FMA to contract); 1e-12 x I_max leaves room for a
    # compiler or target that contracts multiply-adds
    np.testing.assert_allclose(a.U, b.U, atol=1e-12 * 2.0, rtol=0)


def test_study_closed_loop_same_as_shooting(tf_model, tf_plant_model, fast):
    """A 20-step loop of the study (plant W + 10 %): same applied currents and plant
    trajectory as the shooting solve's loop, no fallback."""
    x0, z0 = thin_film_initial_state(tf_plant_model, STUDY.y0)
    plant = Simulator(tf_plant_model, STUDY.dt)
    fast.reset()
    a = run_closed_loop(fast, plant, x0, z0, 20, u0=0.0)
    b = run_closed_loop(NMPC(tf_model, DEFAULT), plant, x0, z0, 20, u0=0.0)
    assert not a.fallback.any() and not b.fallback.any()
    # measured 5.3e-6 x I_max (shooting's convergence, above): 2e-5 x I_max
    np.testing.assert_allclose(a.u, b.u, atol=2e-5 * 2.0, rtol=0)
    # measured 2.3e-7 in the plant's mole fraction: 2e-6
    np.testing.assert_allclose(a.output("y"), b.output("y"), atol=2e-6, rtol=0)


def test_jit_combinations_that_cannot_compile_raise():
    with pytest.raises(ConfigurationError, match=r"jit .* transcription='collocation' with "
                       r"solver='sqpmethod'.*IDAS.*integrator=IntegratorOptions\(jit=True\)"):
        dataclasses.replace(DEFAULT, jit=True)  # shooting
    with pytest.raises(ConfigurationError, match=r"jit .*solver='ipopt'.*IPOPT cannot be "
                       r"generated as C: use solver='sqpmethod'"):
        dataclasses.replace(DEFAULT, transcription="collocation", solver="ipopt", jit=True)


def test_a_failed_build_runs_uncompiled_and_says_so(tf_model, tmp_path):
    from lionmpc.codegen import CompileError

    class FailingCache(FunctionCache):
        def compile(self, f, derivatives=()):
            raise CompileError("gcc: simulated failure")

    tr = CompiledCollocation(tf_model, FAST.resolve(tf_model), cache=FailingCache(tmp_path))
    assert not tr.compiled
    assert any("compilation failed (gcc: simulated failure)" in m for m in tr.jit_messages)
    x0, z0 = thin_film_initial_state(tf_model, 0.85)
    sol = tr.solve(x0, z0, np.zeros(1), tr.problem.setpoint_horizon(0.0))
    assert sol.success and sol.status.startswith("Solve_Succeeded (jit, uncompiled;"), sol.status
