"""The NMPC step in C on the thin film: the whole RTI step (feedback QP and preparation),
compiled with gcc and loaded through ctypes, drives a closed loop and applies the
Python RTI controller's inputs; the bound-exact QP solves the sample where qrqp alone
failed on the slack QP, the elastic sequence the samples where a row multiplier exceeds
the penalty (where qrqp on the slack QP failed too), both equal to qpOASES on the slack
QP; the QP certificate rejects wrong points; a failed C feedback leaves no stale state."""

from __future__ import annotations

import dataclasses
import shutil

import casadi as ca
import numpy as np
import pytest

from lionmpc.codegen.export import ExportError
from lionmpc.codegen.nmpc import (
    KKT_TOL,
    elastic_iterations,
    feedback_functions,
    kkt_error,
    nmpc_functions,
    preparation_function,
    prepared_state,
    qp_solution,
)
from lionmpc.codegen.rti import CRTIController, build_library, c_closed_loop, export_rti
from lionmpc.codegen.rti_harness import compile_rti_harness, run_rti_harness
from lionmpc.control import NMPC, NMPCConfig
from lionmpc.models.simulator import Simulator

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc on PATH")

#: the thin-film closed loop of tests/control/sqp (bounded: the z bound is active)
CFG = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 2),
                 output_bounds={"z": (-np.inf, 0.46)}, transcription="sqp", rti=True)


def _rel(a, b):
    # relative to max(|u|, 1e-3) so that an input at the lower bound 0 is compared
    # absolutely (1e-3 of the thin film's input range 0..2)
    a, b = np.ravel(a), np.ravel(b)
    return np.abs(a - b) / np.maximum(np.abs(b), 1e-3)


@needs_gcc
def test_c_rti_controller_applies_the_python_inputs_on_a_closed_loop(
        tf_model, tf_plant_model, tf_x0z0, tmp_path):
    ctrl = NMPC(tf_model, CFG)
    exp = export_rti(ctrl.transcription, tmp_path, name="tf")
    lib = build_library(exp)
    c = CRTIController(lib, exp)
    res = c_closed_loop(ctrl, c, Simulator(tf_plant_model, 100.0), *tf_x0z0, 20)
    # the Python reference ran real-time iterations at every sample after the start-up
    assert all(s.startswith("rti") for s in res.py_status[1:]), res.py_status
    # every C step succeeded and solved the bound-exact QP (certified by its KKT error)
    assert np.all(res.status_feedback[1:] == 0) and np.all(res.status_prepare[1:] == 0)
    assert np.all(res.phase[1:] == 1) and np.all(res.kkt[1:] <= KKT_TOL)
    assert np.all(res.n_qp[1:] == 1)  # the bound-exact QP only
    # the loop has both regimes: 11 samples on the upper current bound, then the z bound
    # limits the input (from sample 10 on, where the z bound enters the plan: there qrqp
    # on the slack QP had failed)
    assert np.sum(res.u_c[1:, 0] >= 2.0 - 1e-12) >= 5
    assert np.sum(res.u_c[1:, 0] < 1.9) >= 5
    # the 1e-6 relative on every applied input; measured 2.4e-12 (19 samples;
    # the C and Python closed loops drift apart by round-off only)
    assert np.max(_rel(res.u_c[1:], res.u_py[1:])) <= 1e-6
    # the C harness (no Python) computes the same step from the last prepared state, at
    # a measured state 1 % off the predicted one
    state = c.state()
    x0 = state[exp.offsets["S"][0]:exp.offsets["S"][0] + exp.sizes.nx] * 1.01
    data = (x0, res.u_c[-1], np.full((1, CFG.p), 0.9), np.zeros(1), np.zeros(1))
    u_ct, st = c.feedback(*data)
    # measured: the state 1 % off makes the linearized z bound infeasible: the
    # bound-exact QP fails, the elastic QP with every row released is certified (2 QPs)
    assert st == 0 and c.prepare() == 0 and (c.phase, c.qp_count) == (2, 2)
    run = run_rti_harness(compile_rti_harness(exp, lib), state, *data, repeats=3)
    assert (run.status_feedback, run.status_prepare, run.phase) == (0, 0, 2)
    np.testing.assert_array_equal(run.u, u_ct)  # the same compiled code, bit for bit
    assert 0 < run.feedback_us[0] <= run.feedback_us[1]
    assert 0 < run.prepare_us[0] <= run.prepare_us[1]
    # a failed feedback (a NaN in the measured state: no QP is certified) leaves no
    # stale state: every call is refused until init, which restores the controller
    c.init(state)
    bad = (np.full(exp.sizes.nx, np.nan), *data[1:])
    u_bad, st = c.feedback(*bad)
    assert (st, c.phase) == (1, 0) and not np.isfinite(c.kkt)
    np.testing.assert_array_equal(u_bad, u_ct)  # u untouched
    # the NaN releases no row (the elastic sequence stops after the bound-exact QP),
    # then the slack QP: 2 QPs
    assert c.qp_count == 2 < elastic_iterations(exp.sizes.n_slack)
    assert c.feedback(*data)[1] == -2 and c.prepare() == -2
    with pytest.raises(ExportError, match="no prepared state"):
        c.state()
    c.init(state)
    u_again, st = c.feedback(*data)
    assert st == 0 and c.phase == 2
    np.testing.assert_array_equal(u_again, u_ct)


@needs_gcc
def test_c_controller_solves_the_elastic_qp_where_a_multiplier_exceeds_the_penalty(
        tf_model, tmp_path):
    # soft_penalty 1, y0 0.7: the bound-exact QP is feasible but a row multiplier (1.08)
    # exceeds the penalty c; before the elastic sequence the C feedback returned 1 here
    # (qrqp on the slack QP failed: KKT error 2.7e-3, |dU| off by 1e-2)
    cfg = dataclasses.replace(CFG, soft_penalty=1.0)
    ctrl = NMPC(tf_model, cfg)
    base, ref = _sample(ctrl.transcription, 0.7)
    exp = export_rti(ctrl.transcription, tmp_path, name="tfe")
    c = CRTIController(build_library(exp), exp)
    c.init(prepared_state(ctrl.transcription))
    u, st = c.feedback(*base[11:])
    assert st == 0 and c.phase == 2 and c.kkt <= KKT_TOL
    assert c.qp_count == 2  # measured: one release of the rows, then certified
    tr = ctrl.transcription
    u_ref = np.clip((tr._prepared.it.Us[:, 0] + ref[:tr.lay.nu]) * tr.problem.u_scale,
                    tr.problem.u_lb, tr.problem.u_ub)
    # measured 1e-15; 1e-8 is the certificate's resolution
    np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-8)
    assert c.prepare() == 0


def test_bound_exact_qp_is_the_soft_qp_solution_and_falls_back_when_infeasible(tf_model):
    tr = NMPC(tf_model, CFG).transcription
    hard, soft = feedback_functions(tr, name="tf_fb")
    assert soft is not None
    lay = tr.lay
    nU = lay.nu * lay.m
    # a prepared linearization from a converged solve; then the sample's data
    sol = tr.solve(*_tf_state(tf_model), np.zeros(1), np.full((lay.p, 1), 0.9))
    assert sol.success
    prepared = tr._prepared
    assert prepared is not None
    args = [np.asarray(prepared.prep[k]) for k in ("rho0", "Jx", "Ju", "yb0", "Yx", "Yu",
                                                     "Tx", "Tu", "t")]
    x0 = prepared.it.S[:, 0].copy()
    base = [*args, prepared.it.Us, prepared.it.S, x0, np.zeros(1), np.full((1, lay.p), 0.9),
            np.zeros(1), np.zeros(1)]
    out, phase, n_qp = qp_solution(hard, soft, base)
    assert (phase, n_qp) == (1, 1) and out[3].item() <= KKT_TOL
    # the same QP by qpOASES (the Python controller's solver): same step
    fb = tr.fns.feedback
    q = fb(*args[:6], prepared.it.S[:, 0], prepared.it.Us, x0, np.zeros(1),
           np.full((1, lay.p), 0.9), np.zeros(1), np.zeros(1))
    q = dict(zip(fb.name_out(), q, strict=True))
    qo = ca.conic("ref", "qpoases", {"h": fb.sparsity_out("h"), "a": fb.sparsity_out("a")},
                  {"printLevel": "none"})
    ref = qo(**{k: q[k] for k in ("h", "g", "a", "lba", "uba", "lbx", "ubx")})
    dU_ref = np.asarray(ref["x"]).ravel()[:nU]
    dU = (np.asarray(out[1]) - prepared.it.Us).ravel(order="F")
    np.testing.assert_allclose(dU, dU_ref, rtol=0, atol=1e-10)  # measured 1e-16
    # a back-off beyond what any input can meet: the bound-exact QP is infeasible, the
    # elastic sequence takes over (phase 2: the violated rows released, one more QP) and
    # the slacks become positive; checked against qpOASES
    bo = np.array([0.2])
    hard_args = [*base[:-1], bo]
    out2, phase2, n_qp2 = qp_solution(hard, soft, hard_args)
    E0 = np.zeros(tr.lay.n_rows)
    assert float(hard(*hard_args, E0)[3]) > KKT_TOL  # the certificate rejects the hard QP
    assert (phase2, n_qp2) == (2, 2) and out2[3].item() <= KKT_TOL
    q2 = fb(*args[:6], prepared.it.S[:, 0], prepared.it.Us, x0, np.zeros(1),
            np.full((1, lay.p), 0.9), np.zeros(1), bo)
    q2 = dict(zip(fb.name_out(), q2, strict=True))
    ref2 = np.asarray(qo(**{k: q2[k] for k in ("h", "g", "a", "lba", "uba", "lbx", "ubx")})[
        "x"]).ravel()
    assert np.max(ref2[nU:]) > 1e-3  # really infeasible: slacks active
    dU2 = (np.asarray(out2[1]) - prepared.it.Us).ravel(order="F")
    np.testing.assert_allclose(dU2, ref2[:nU], rtol=0, atol=1e-8)


def _tf_state(model, y0=0.3):
    from lionmpc.models.thinfilm import thin_film_initial_state

    return thin_film_initial_state(model, y0)


def _sample(tr, y0):
    """A converged solve from ``y0``, then the feedback's arguments at the predicted state
    and qpOASES' solution of the slack QP there: ``(args, x_ref)``."""
    lay = tr.lay
    sol = tr.solve(*_tf_state(tr.model, y0), np.zeros(1), np.full((lay.p, 1), 0.9))
    assert sol.success
    pr = tr._prepared
    args = [np.asarray(pr.prep[k]) for k in ("rho0", "Jx", "Ju", "yb0", "Yx", "Yu", "Tx",
                                             "Tu", "t")]
    x0 = pr.it.S[:, 0].copy()
    data = [x0, np.zeros(1), np.full((1, lay.p), 0.9), np.zeros(1), np.zeros(1)]
    fb = tr.fns.feedback
    q = dict(zip(fb.name_out(), fb(*args[:6], pr.it.S[:, 0], pr.it.Us, *data),
                 strict=True))
    qo = ca.conic("ref", "qpoases", {"h": fb.sparsity_out("h"), "a": fb.sparsity_out("a")},
                  {"printLevel": "none"})
    ref = qo(**{k: q[k] for k in ("h", "g", "a", "lba", "uba", "lbx", "ubx")})
    assert qo.stats()["success"]
    return [*args, pr.it.Us, pr.it.S, *data], np.asarray(ref["x"]).ravel()


#: (soft_penalty, y0) where the bound-exact QP's certificate fails and qrqp on the slack
#: QP failed too (the review's cases): the multiplier of a feasible row above c, or
#: the linearized bound infeasible
ELASTIC_CASES = [(1.0, 0.7), (0.1, 0.75), (0.1, 0.8), (0.01, 0.7), (0.01, 0.75),
                 (0.01, 0.8)]


@pytest.mark.parametrize(("penalty", "y0"), ELASTIC_CASES)
def test_elastic_sequence_is_the_slack_qp_solution_where_qrqp_failed(tf_model, penalty,
                                                                    y0):
    tr = NMPC(tf_model, dataclasses.replace(CFG, soft_penalty=penalty)).transcription
    hard, soft = feedback_functions(tr, name="tf_fb")
    base, ref = _sample(tr, y0)
    nU = tr.lay.nu * tr.lay.m
    assert np.max(ref[nU:]) > 1e-3  # qpOASES: the slack QP's solution violates a row
    assert float(hard(*base, np.zeros(tr.lay.n_rows))[3]) > KKT_TOL  # bound-exact rejected
    # qrqp on the slack QP alone is not certified here (measured KKT error 2.7e-3..1.7e-2)
    assert float(soft(*base)[3]) > KKT_TOL
    out, phase, n_qp = qp_solution(hard, soft, base)
    # measured: 2-5 QPs
    assert phase == 2 and n_qp <= 5 and out[3].item() <= KKT_TOL
    dU = (out[1] - base[9]).ravel(order="F")
    np.testing.assert_allclose(dU, ref[:nU], rtol=0, atol=1e-8)  # measured <= 2.2e-15


def test_certificate_is_not_loosened_by_the_penalty(tf_model):
    # default penalty (c = 1e4 in the slacks' gradient): qpOASES' point is accepted, the
    # same point with the first move shifted by 1e-6 is not (before the per-component
    # scaling a 1e-3 shift was accepted, its error divided by 1 + |g| ~ 1e4)
    tr = NMPC(tf_model, CFG).transcription
    base, ref = _sample(tr, 0.7)
    fb = tr.fns.feedback
    q = dict(zip(fb.name_out(), fb(*base[:6], base[10][:, 0], base[9], *base[11:]),
                 strict=True))
    qp = [q[k] for k in ("h", "g", "a", "lba", "uba", "lbx", "ubx")]
    # multipliers of the reference point from its active set, as qpOASES returns them
    qo = ca.conic("ref", "qpoases", {"h": fb.sparsity_out("h"), "a": fb.sparsity_out("a")},
                  {"printLevel": "none"})
    r = qo(**dict(zip(("h", "g", "a", "lba", "uba", "lbx", "ubx"), qp, strict=True)))
    lam_x, lam_a = np.asarray(r["lam_x"]).ravel(), np.asarray(r["lam_a"]).ravel()
    assert float(kkt_error(*qp, ref, lam_x, lam_a)) <= KKT_TOL
    x = ref.copy()
    d = 1e-6 if x[0] + 1e-6 <= float(q["ubx"][0]) else -1e-6
    x[0] += d
    # measured 1.2e-7 (before: 3.6e-12, accepted); 1e-7 gives 1.2e-8, the resolution
    assert float(kkt_error(*qp, x, lam_x, lam_a)) > 10 * KKT_TOL


def test_kkt_error_rejects_a_wrong_point():
    # min 1/2 x^2 - x, x <= 0.5: solution x = 0.5, multiplier 0.5 (upper bound)
    h, g, a = ca.DM(1.0), ca.DM(-1.0), ca.DM.zeros(0, 1)
    e = ca.DM.zeros(0, 1)
    ok = float(kkt_error(h, g, a, e, e, -np.inf, 0.5, 0.5, 0.5, e))
    assert ok <= 1e-15
    assert float(kkt_error(h, g, a, e, e, -np.inf, 0.5, 0.4, 0.0, e)) >= 0.05  # not stationary
    assert float(kkt_error(h, g, a, e, e, -np.inf, 0.5, 0.6, 0.4, e)) >= 0.09  # infeasible by 0.1
    # min 1/2 x^2 + x, x <= 0.5 at x = 0.5 with multiplier -1.5: stationary (0.5 + 1 -
    # 1.5 = 0) and feasible, only the multiplier's sign is wrong (a lower-bound
    # multiplier on an upper bound): complementarity rejects it, 1.5 min(inf, 1) / 2.5
    g1 = ca.DM(1.0)
    assert float(kkt_error(h, g1, a, e, e, -np.inf, 0.5, 0.5, -1.5, e)) == pytest.approx(0.6)
    assert float(kkt_error(h, g1, a, e, e, -np.inf, 0.5, -1.0, 0.0, e)) <= 1e-15  # interior
    # NaN anywhere fails the certificate (CasADi's fmax/mmax would drop it)
    nan = np.nan
    assert float(kkt_error(h, g, a, e, e, -np.inf, 0.5, nan, 0.5, e)) == np.inf
    assert float(kkt_error(h, g, a, e, e, -np.inf, 0.5, 0.5, nan, e)) == np.inf
    assert float(kkt_error(h, ca.DM(nan), a, e, e, -np.inf, 0.5, 0.5, 0.5, e)) == np.inf
    assert float(kkt_error(ca.DM(nan), g, a, e, e, -np.inf, 0.5, 0.5, 0.5, e)) == np.inf
    assert float(kkt_error(h, g, a, e, e, -np.inf, nan, 0.5, 0.5, e)) == np.inf
    assert float(kkt_error(h, g, a, e, e, nan, 0.5, 0.5, 0.5, e)) == np.inf
    # and a row's data
    a1, one = ca.DM(1.0), ca.DM(1.0)
    assert float(kkt_error(h, g, a1, -np.inf, 0.5, -np.inf, one, 0.5, 0.0, 0.5)) <= 1e-15
    assert float(kkt_error(h, g, a1, -np.inf, nan, -np.inf, one, 0.5, 0.0, 0.5)) == np.inf
    assert float(kkt_error(h, g, ca.DM(nan), -np.inf, 0.5, -np.inf, one, 0.5, 0.0,
                           0.5)) == np.inf


def test_nan_state_is_not_certified_by_any_phase(tf_model):
    tr = NMPC(tf_model, CFG).transcription
    hard, soft = feedback_functions(tr, name="tf_fb")
    base, _ = _sample(tr, 0.7)
    base[13] = np.full_like(base[13], np.nan)  # v_set: NaN in the gradient
    out, phase, n_qp = qp_solution(hard, soft, base)
    assert phase == 0 and out[3].item() == np.inf and n_qp == 2


def test_nmpc_functions_are_the_feedbacks_and_the_preparation(tf_model):
    tr = NMPC(tf_model, CFG).transcription
    fns = nmpc_functions(tr)
    assert [f.name() for f in fns] == ["nmpc_feedback", "nmpc_feedback_soft", "nmpc_prepare"]
    assert fns[0].name_out() == ["u", "Us_new", "S_new", "kkt", "E_next"]
    assert fns[0].name_in()[-1] == "E" and fns[0].size1_in("E") == tr.lay.n_rows
    assert fns[1].name_out() == ["u", "Us_new", "S_new", "kkt"]
    assert preparation_function(tr).name_out()[-4:] == ["Us_next", "S_next", "K_next", "res"]
    hard_only = NMPC(tf_model, dataclasses.replace(CFG, soft_constraints=False))
    hard, soft = feedback_functions(hard_only.transcription)
    assert soft is None and hard.size1_in("E") == 0  # hard bounds: no elastic rows


def test_wrong_controllers_are_refused_before_any_work(tf_model, tmp_path):
    coll = NMPC(tf_model, dataclasses.replace(CFG, transcription="collocation", rti=False))
    with pytest.raises(TypeError, match="SQPTranscription"):
        export_rti(coll.transcription, tmp_path)
    with pytest.raises(ValueError, match="rti=True"):
        c_closed_loop(coll, None, Simulator(tf_model, 100.0), np.zeros(1), np.zeros(1), 5)
    with pytest.raises(ValueError, match="n_steps"):
        c_closed_loop(NMPC(tf_model, CFG), None, Simulator(tf_model, 100.0), np.zeros(1),
                      np.zeros(1), 1)
    assert not any(tmp_path.iterdir())


@needs_gcc
def test_compiled_transcription_functions_are_refused(tf_model, tmp_path):
    # NMPCConfig(jit=True) replaces the Functions by compiled libraries (casadi.external),
    # which cannot be generated again: said before anything is written
    from lionmpc.codegen import FunctionCache

    tr = NMPC(tf_model, CFG).transcription
    fb = FunctionCache(tmp_path / "cache").compile(tr.fns.feedback, ())
    tr.fns = dataclasses.replace(tr.fns, feedback=fb)
    with pytest.raises(ValueError, match="jit=False"):
        export_rti(tr, tmp_path / "out")
    assert not (tmp_path / "out").exists()
