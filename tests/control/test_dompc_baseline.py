"""The do-mpc baseline of ``benchmarks/bench_dompc.py`` solves lionmpc's problem.

``DoMPCController`` builds a ``do_mpc.controller.MPC`` from an :class:`NMPCConfig`; the
benchmark's timings mean something only if its optimum is lionmpc's. These tests
compare the applied inputs with lionmpc's IPOPT collocation on the same loop, and
check that the comparison can fail: with do-mpc's own constraint points (no bound at
the interval ends) the inputs differ by far more than the tolerance.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.models.simulator import Simulator

with warnings.catch_warnings():  # do-mpc warns at import about its uninstalled features
    warnings.simplefilter("ignore", UserWarning)
    pytest.importorskip("do_mpc")

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "_dompc_controller.py"


@pytest.fixture(scope="module")
def bench():
    """benchmarks/_dompc_controller.py (``DoMPCController``), by file path."""
    spec = importlib.util.spec_from_file_location("_dompc_controller", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _tf_config(m: int) -> NMPCConfig:
    # the bound on z becomes active at step 6 of the loop below (the current drops)
    return NMPCConfig(p=3, m=m, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 3),
                      output_bounds={"z": (-np.inf, 0.44)}, transcription="collocation",
                      prediction_check="off")


@pytest.mark.parametrize("m", [3, 2])
def test_thin_film_loop_same_inputs_as_lionmpc(bench, tf_model, tf_plant_model, tf_x0z0, m):
    cfg = _tf_config(m)
    runs = {}
    for name, ctrl in (("lionmpc", NMPC(tf_model, cfg)),
                       ("do-mpc", bench.DoMPCController(tf_model, cfg)),
                       ("do-mpc points", bench.DoMPCController(tf_model, cfg,
                                                               constraint_points="do-mpc")),
                       ("do-mpc fixed", bench.DoMPCController(tf_model, cfg,
                                                              fix_unused=True))):
        runs[name] = run_closed_loop(ctrl, Simulator(tf_plant_model, 100.0), *tf_x0z0, 10)
        assert runs[name].outcome == "completed" and not runs[name].fallback.any()
    ref = runs["lionmpc"].u[:, 0]
    assert np.any(ref < 2.0)  # the bound is active in the loop (measured: 1.42 at step 6)
    # measured max |dU| 5.0e-6 (m = 3), 5.4e-6 (m = 2): both IPOPTs stop at tol 1e-8 on
    # the same NLP in other variables; 5e-5 = 10x margin, 1.7e-5 of the input range
    np.testing.assert_allclose(runs["do-mpc"].u[:, 0], ref, rtol=0, atol=5e-5)
    # fixing do-mpc's unused variables does not change the problem (measured 5e-6)
    np.testing.assert_allclose(runs["do-mpc fixed"].u[:, 0], ref, rtol=0, atol=5e-5)
    # without the interval-end points the problem is another one (measured 1.17)
    assert np.max(np.abs(runs["do-mpc points"].u[:, 0] - ref)) > 0.5


def test_p2d_first_plan_same_as_lionmpc(bench):
    from lionmpc.studies.p2d_nmpc import P2DStudy

    study = P2DStudy(m_charge=4)
    model_cell = study.cells()[1]
    model = model_cell.dae
    cfg = dataclasses.replace(study.config("IV"), prediction_check="off")
    # from rest at SOC 90 %: the 4.2 V bound is active at every interval end of the plan
    x0, z0 = model_cell.initial_state(90.0)
    u0 = np.zeros(1)
    ref = NMPC(model, cfg).step(0.0, x0, z0, u0).solution
    sol = bench.DoMPCController(model, cfg).step(0.0, x0, z0, u0).solution
    own = bench.DoMPCController(model, cfg, constraint_points="do-mpc").step(
        0.0, x0, z0, u0).solution
    assert ref.success and sol.success
    assert np.all(ref.U[:, 0] < 60.0)  # measured 58.9, 38.3, 28.6, 22.7 A/m^2
    # measured max |dU| 1.3e-11 A/m^2 over the plan: 1e-6 leaves five orders for another
    # BLAS or MUMPS build; the equal-optimum criterion is 1e-3
    np.testing.assert_allclose(sol.U, ref.U, rtol=0, atol=1e-6)
    v = model.output_index("V")
    np.testing.assert_allclose(sol.y_pred[:, v], ref.y_pred[:, v], rtol=0, atol=1e-8)
    # do-mpc's own points only bound V right after each change: 13 A/m^2 away (measured)
    assert np.max(np.abs(own.U - ref.U)) > 5.0


def test_unused_variables_cause_the_hessian_regularization(bench, tf_model, tf_x0z0):
    # the benchmark's explanation of part of do-mpc's IPOPT time, checked: do-mpc's free
    # initial-interval variables (in no constraint, no cost) make IPOPT regularize the
    # Hessian (measured 1e-4, 3.3e-5, ... from the 2nd iteration); fixed, or in lionmpc's
    # NLP, it never does
    cfg = _tf_config(3)
    u0 = np.zeros(1)
    reg = {}
    for fix in (False, True):
        ctrl = bench.DoMPCController(tf_model, cfg, fix_unused=fix)
        ctrl.step(0.0, *tf_x0z0, u0)
        reg[fix] = np.array(ctrl.mpc.S.stats()["iterations"]["regularization_size"])
    lion = NMPC(tf_model, cfg)
    lion.step(0.0, *tf_x0z0, u0)
    reg["lionmpc"] = np.array(lion.transcription._solver.stats()["iterations"][
        "regularization_size"])
    assert np.count_nonzero(reg[False]) >= 3
    assert not np.any(reg[True]) and not np.any(reg["lionmpc"])


def test_dompc_gets_lionmpcs_ipopt_options(bench, tf_model):
    """What do-mpc received (its ``settings.nlpsol_opts``, the dict it passes to
    ``casadi.nlpsol``) against what lionmpc's own collocation transcription passes to
    IPOPT for the same configuration; ``ipopt="do-mpc"`` must differ (the check can fail)."""
    cfg = dataclasses.replace(_tf_config(3), solver_options={"record_time": True})
    lion = NMPC(tf_model, cfg).transcription._nlp_options()
    got = dict(bench.DoMPCController(tf_model, cfg).mpc.settings.nlpsol_opts)
    assert {k: got.get(k) for k in lion} == lion
    # do-mpc adds only its own output suppression on top (print_level 0 etc., as lionmpc)
    assert set(got) - set(lion) <= {"ipopt.print_level", "ipopt.sb", "print_time"}, got
    own = dict(bench.DoMPCController(tf_model, cfg, ipopt="do-mpc").mpc.settings.nlpsol_opts)
    assert own.get("ipopt.mu_init") != lion["ipopt.mu_init"]


def test_unsupported_settings_refused_before_building(bench, tf_model):
    cfg = dataclasses.replace(_tf_config(3), constraint_substeps=2, collocation_elements=2)
    with pytest.raises(ValueError, match="constraint_substeps=1"):
        bench.DoMPCController(tf_model, cfg)
    with pytest.raises(ValueError, match="constraint_points must be"):
        bench.DoMPCController(tf_model, _tf_config(3), constraint_points="colloc")
