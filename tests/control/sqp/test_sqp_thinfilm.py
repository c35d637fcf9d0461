"""The SQP transcription on the thin film: same optimum as IPOPT collocation, exact soft
bounds, back-off, the fallback, config errors, the exported Functions."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from lionmpc.control import NMPC, ConfigurationError, NMPCConfig, run_closed_loop
from lionmpc.control.sqp import SQPStepSolution, SQPTranscription
from lionmpc.models.simulator import Simulator

BASE = NMPCConfig(p=3, m=2, dt=100.0, controlled="y", setpoint=0.2, u_bounds=(0, 3))
#: an output bound that is active (the thin film's z would exceed 0.40 under the optimum plan)
BOUNDED = dataclasses.replace(BASE, setpoint=0.9, m=3, output_bounds={"z": (-np.inf, 0.40)})


def _step(model, x0z0, cfg, **kw):
    return NMPC(model, cfg).transcription.solve(*x0z0, np.array([0.0]),
                                                np.full((cfg.p, 1), float(cfg.setpoint)), **kw)


def test_same_optimum_as_ipopt_collocation(tf_model, tf_x0z0):
    coll = _step(tf_model, tf_x0z0, dataclasses.replace(BASE, transcription="collocation"))
    sqp = _step(tf_model, tf_x0z0, dataclasses.replace(BASE, transcription="sqp"))
    assert coll.success and sqp.success, sqp.status
    assert isinstance(sqp, SQPStepSolution) and sqp.status.startswith("sqp: converged")
    assert 0.1 < sqp.U[1, 0] < 2.9  # an interior move: the optimum is not only bounds
    # the same discretization: the plans agree to the solvers' tolerances (measured
    # 2.7e-8 in U and y, 2.3e-8 relative in the objective; IPOPT's tol 1e-8): 1e-6
    np.testing.assert_allclose(sqp.U, coll.U, atol=1e-6)
    np.testing.assert_allclose(sqp.y_con, coll.y_con, atol=1e-6)
    assert sqp.objective == pytest.approx(coll.objective, rel=1e-6)


def test_soft_bounds_exact_and_hard_equal(tf_model, tf_x0z0):
    soft = _step(tf_model, tf_x0z0, dataclasses.replace(BOUNDED, transcription="sqp"))
    hard = _step(tf_model, tf_x0z0, dataclasses.replace(BOUNDED, transcription="sqp",
                                                        soft_constraints=False))
    coll = _step(tf_model, tf_x0z0, dataclasses.replace(BOUNDED, transcription="collocation"))
    assert soft.success and hard.success and coll.success
    j = tf_model.output_index("z")
    # the bound is active (else this test would test nothing) and held without slack
    assert np.max(soft.y_con[:, j]) == pytest.approx(0.40, abs=1e-6)
    assert soft.max_slack <= 1e-9
    # exact penalty: the soft problem has the hard problem's solution (measured 4e-15;
    # against IPOPT collocation 4.5e-8)
    np.testing.assert_allclose(soft.U, hard.U, atol=1e-9)
    np.testing.assert_allclose(soft.U, coll.U, atol=1e-6)


def test_soft_bounds_relax_only_where_needed(tf_model, tf_x0z0):
    # a bound the current state already violates: the soft problem pays slack at the
    # first points only, and the same as IPOPT collocation
    z0 = tf_x0z0[1]
    cfg = dataclasses.replace(BOUNDED, output_bounds={"z": (-np.inf, float(z0[0]) - 0.01)},
                              soft_penalty=1e2)
    sqp = _step(tf_model, tf_x0z0, dataclasses.replace(cfg, transcription="sqp"))
    coll = _step(tf_model, tf_x0z0, dataclasses.replace(cfg, transcription="collocation"))
    assert sqp.success and coll.success, sqp.status
    # the state is 0.01 past the bound: that is the slack (measured: 0.01 both, plans
    # 1e-8 apart)
    assert sqp.max_slack == pytest.approx(0.01, abs=1e-6)
    assert sqp.max_slack == pytest.approx(coll.max_slack, abs=1e-6)
    np.testing.assert_allclose(sqp.U, coll.U, atol=1e-6)


def test_backoff_tightens_the_bounds(tf_model, tf_x0z0):
    cfg = dataclasses.replace(BOUNDED, transcription="sqp")
    b = 0.02
    sol = _step(tf_model, tf_x0z0, cfg, backoff=np.array([b]))
    assert sol.success, sol.status
    j = tf_model.output_index("z")
    assert np.max(sol.y_con[:, j]) == pytest.approx(0.40 - b, abs=1e-6)
    tr = NMPC(tf_model, cfg).transcription
    # the rows are the base class's (the back-off interface): one upper row per point
    assert np.all(tr.bound_rows.side == 1) and tr.bound_rows.point[0] == (0, 0)
    with pytest.raises(ValueError, match="backoff of 'z' must be finite and >= 0"):
        tr.solve(*tf_x0z0, np.array([0.0]), np.full((3, 1), 0.9), backoff=np.array([-1.0]))


def test_fallback_recorded_when_not_converged(tf_model, tf_x0z0):
    # one SQP iteration from a cold start cannot converge: IPOPT collocation takes over
    # (with its own limit, at least NMPCConfig's default 100 iterations)
    cfg = dataclasses.replace(BASE, transcription="sqp", max_iter=1)
    sol = _step(tf_model, tf_x0z0, cfg)
    assert sol.status.startswith("sqp: not converged in max_iter = 1 iteration(s); "
                                 "fallback ipopt: Solve_Succeeded"), sol.status
    assert sol.success
    ref = _step(tf_model, tf_x0z0, dataclasses.replace(BASE, transcription="collocation"))
    np.testing.assert_allclose(sol.U, ref.U, atol=1e-9)
    # the fallback's solution is the next warm start, in the SQP's layout
    nxt = NMPC(tf_model, dataclasses.replace(BASE, transcription="sqp")).transcription.solve(
        *tf_x0z0, np.array([0.0]), np.full((3, 1), 0.2), warm=sol)
    assert nxt.status.startswith("sqp: converged"), nxt.status
    np.testing.assert_allclose(nxt.U, sol.U, atol=1e-5)  # the same problem again


def test_closed_loop_same_as_collocation_and_rti_close(tf_model, tf_plant_model, tf_x0z0):
    cfg = dataclasses.replace(BOUNDED, u_bounds=(0, 2), output_bounds={"z": (-np.inf, 0.46)})
    plant = Simulator(tf_plant_model, 100.0)
    runs = {name: run_closed_loop(NMPC(tf_model, dataclasses.replace(cfg, **ch)), plant,
                                  *tf_x0z0, 20)
            for name, ch in (("coll", {"transcription": "collocation"}),
                             ("sqp", {"transcription": "sqp"}),
                             ("rti", {"transcription": "sqp", "rti": True}))}
    assert not any(r.fallback.any() for r in runs.values())
    # measured max |dU| 1.7e-6 (SQP) against IPOPT collocation: 2e-5
    assert np.max(np.abs(runs["sqp"].u - runs["coll"].u)) < 2e-5
    assert all(s.startswith("rti: one iteration") for s in runs["rti"].status[1:])
    # RTI against the converged SQP: measured 5.4e-6 (the plan is mostly at the bounds,
    # where one Gauss-Newton step is exact): 5e-5
    assert np.max(np.abs(runs["rti"].u - runs["sqp"].u)) < 5e-5


def test_config_errors():
    with pytest.raises(ConfigurationError, match=r"rti .* needs transcription='sqp'"):
        dataclasses.replace(BASE, rti=True)
    with pytest.raises(ConfigurationError, match="rti must be True or False"):
        dataclasses.replace(BASE, transcription="sqp", rti=1)
    with pytest.raises(ConfigurationError, match="'shooting' or 'collocation' or 'sqp'"):
        dataclasses.replace(BASE, transcription="rti")
    with pytest.raises(ConfigurationError, match="multiple of constraint_substeps"):
        dataclasses.replace(BASE, transcription="sqp", constraint_substeps=2)
    with pytest.raises(ConfigurationError, match=r"jit .* needs transcription='sqp'"):
        dataclasses.replace(BASE, transcription="collocation", jit=True)
    with pytest.raises(ConfigurationError, match="jit must be True or False"):
        dataclasses.replace(BASE, transcription="sqp", jit="yes")


@pytest.mark.slow
def test_jit_same_closed_loop_and_cached(tf_model, tf_plant_model, tf_x0z0, tmp_path,
                                         monkeypatch):
    """``jit=True``: the Functions are compiled libraries (loaded from the disk cache the
    second time) and the closed loop is the uncompiled one's (same arithmetic: measured
    |dU| 0 here; 1e-12 allows the compiler's reordering of floating-point operations)."""
    from lionmpc.codegen import FunctionCache

    if not FunctionCache(tmp_path / "probe").available:
        pytest.skip("no working C compiler")
    monkeypatch.setenv("LIONMPC_CACHE_DIR", str(tmp_path / "cache"))
    cfg = dataclasses.replace(BOUNDED, transcription="sqp", rti=True,
                              u_bounds=(0, 2), output_bounds={"z": (-np.inf, 0.46)})
    plant = Simulator(tf_plant_model, 100.0)
    ref = run_closed_loop(NMPC(tf_model, cfg), plant, *tf_x0z0, 6)
    ctrl = NMPC(tf_model, dataclasses.replace(cfg, jit=True))
    tr = ctrl.transcription
    assert tr.jit_messages == []
    # the thin film has no operating point: the exact Newton Functions are compiled
    assert tf_model.operating_point is None and not tr.simplified
    for name in ("linearize", "simulate", "feedback", "prepare", "evaluate"):
        assert getattr(tr.fns, name).class_name() == "External", name
    libs = sorted(p.name for p in (tmp_path / "cache").glob("*.so"))
    # the five SQP Functions, and the prediction check's compiled consistent
    # initialization (its IDAS functions are serialized, *.casadi)
    prefixes = ("sqp_linearize", "sqp_simulate", "sqp_feedback", "sqp_prepare", "evaluate",
                f"{tf_model.name}_init")
    assert sorted(n.rsplit("_", 1)[0] for n in libs) == sorted(prefixes), libs
    res = run_closed_loop(ctrl, plant, *tf_x0z0, 6)
    assert not res.fallback.any() and not ref.fallback.any()
    np.testing.assert_allclose(res.u, ref.u, atol=1e-12, rtol=0)
    # a second controller loads the libraries: nothing compiled again
    again = NMPC(tf_model, dataclasses.replace(cfg, jit=True)).transcription
    assert sorted(p.name for p in (tmp_path / "cache").glob("*.so")) == libs
    assert again.fns.linearize.class_name() == "External"


def test_functions_are_casadi_and_generate(tf_model, tmp_path, monkeypatch):
    tr = NMPC(tf_model, dataclasses.replace(BOUNDED, transcription="sqp")).transcription
    assert isinstance(tr, SQPTranscription)
    fns = tr.functions()
    assert {"prepare", "feedback", "linearize", "evaluate", "rootfinder", "qp"} <= set(fns)
    assert all(isinstance(f, ca.Function) for f in fns.values())
    monkeypatch.chdir(tmp_path)
    for name in ("prepare", "feedback", "linearize"):
        f = fns[name]
        assert not f.has_free()
        f.generate(f"{name}.c", {"with_header": True})
        text = (tmp_path / f"{name}.c").read_text()
        assert f"int {f.name()}(" in text  # the entry point, with the Newton solves inside


@pytest.mark.parametrize("rti", [False, True])
def test_output_correction_as_collocation(tf_model, tf_plant_model, tf_x0z0, rti):
    # the plant differs (W + 10 %): "prediction" output correction keeps its z at the
    # bound; the SQP takes the same bias (a parameter of its QP) as IPOPT collocation
    cfg = dataclasses.replace(BOUNDED, u_bounds=(0, 2), output_correction="prediction")
    plant = Simulator(tf_plant_model, 100.0)
    ref = run_closed_loop(NMPC(tf_model, dataclasses.replace(cfg, transcription="collocation")),
                          plant, *tf_x0z0, 20)
    res = run_closed_loop(NMPC(tf_model, dataclasses.replace(cfg, transcription="sqp",
                                                             rti=rti)), plant, *tf_x0z0, 20)
    assert not res.fallback.any()
    # measured max |dU| 5.7e-7 (converged), 8.8e-5 (RTI); plant z max 0.4 - 2.4e-8 in both
    assert np.max(np.abs(res.u - ref.u)) < (1e-3 if rti else 1e-5)
    assert res.output("z").max() <= 0.40 + 1e-6


def test_contraction_test_stops_earlier_at_the_same_closed_loop(tf_model, tf_plant_model,
                                                                tf_x0z0, monkeypatch):
    """The converged SQP's contraction test (``ConvergedSQP.contraction_test``) saves
    linearizations but not accuracy: the applied inputs equal those of the SQP that
    iterates until a step below the tolerance, within twice the tolerance's input
    equivalent."""
    cfg = dataclasses.replace(BOUNDED, u_bounds=(0, 2), output_bounds={"z": (-np.inf, 0.46)},
                              transcription="sqp")
    plant = Simulator(tf_plant_model, 100.0)
    runs = {}
    for on in (True, False):
        monkeypatch.setattr(SQPTranscription, "contraction_test", on)
        runs[on] = run_closed_loop(NMPC(tf_model, cfg), plant, *tf_x0z0, 20)
        assert all(s.startswith("sqp: converged") for s in runs[on].status), runs[on].status
    # fewer QPs with it (measured 36 against 41 here)
    assert np.sum(runs[True].iterations) < np.sum(runs[False].iterations)
    # each stop is within 100 tol (scaled moves) of the optimum by the contraction bound;
    # u_scale 1 here: 2e-6 (measured 7e-12)
    assert np.max(np.abs(runs[True].u - runs[False].u)) <= 2 * 100 * cfg.tol
