"""The NMPC step in C on the thin film: the whole RTI step (feedback QP and preparation),
compiled with gcc and loaded through ctypes, drives a closed loop and applies the
Python RTI controller's inputs; the bound-exact QP solves the sample where qrqp alone
failed on the slack QP; the QP certificate rejects wrong points."""

from __future__ import annotations

import dataclasses
import shutil

import casadi as ca
import numpy as np
import pytest

from lionmpc.codegen.nmpc import (
    KKT_TOL,
    feedback_functions,
    kkt_error,
    nmpc_functions,
    preparation_function,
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
    phase = c.phase  # 2: the state 1 % off violates the z bound, the soft QP is needed
    assert st == 0 and c.prepare() == 0 and phase in (1, 2)
    run = run_rti_harness(compile_rti_harness(exp, lib), state, *data, repeats=3)
    assert (run.status_feedback, run.status_prepare, run.phase) == (0, 0, phase)
    np.testing.assert_array_equal(run.u, u_ct)  # the same compiled code, bit for bit
    assert 0 < run.feedback_us[0] <= run.feedback_us[1]
    assert 0 < run.prepare_us[0] <= run.prepare_us[1]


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
    out, phase = qp_solution(hard, soft, base)
    assert phase == 1 and out[3].item() <= KKT_TOL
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
    # soft QP takes over (phase 2) and the slacks become positive; checked against qpOASES
    bo = np.array([0.2])
    hard_args = [*base[:-1], bo]
    out2, phase2 = qp_solution(hard, soft, hard_args)
    assert float(hard(*hard_args)[3]) > KKT_TOL  # the certificate rejects the hard QP
    assert phase2 == 2 and out2[3].item() <= KKT_TOL
    q2 = fb(*args[:6], prepared.it.S[:, 0], prepared.it.Us, x0, np.zeros(1),
            np.full((1, lay.p), 0.9), np.zeros(1), bo)
    q2 = dict(zip(fb.name_out(), q2, strict=True))
    ref2 = np.asarray(qo(**{k: q2[k] for k in ("h", "g", "a", "lba", "uba", "lbx", "ubx")})[
        "x"]).ravel()
    assert np.max(ref2[nU:]) > 1e-3  # really infeasible: slacks active
    dU2 = (np.asarray(out2[1]) - prepared.it.Us).ravel(order="F")
    np.testing.assert_allclose(dU2, ref2[:nU], rtol=0, atol=1e-8)


def _tf_state(model):
    from lionmpc.models.thinfilm import thin_film_initial_state

    return thin_film_initial_state(model, 0.3)


def test_kkt_error_rejects_a_wrong_point():
    # min 1/2 x^2 - x, x <= 0.5: solution x = 0.5, multiplier 0.5 (upper bound)
    h, g, a = ca.DM(1.0), ca.DM(-1.0), ca.DM.zeros(0, 1)
    e = ca.DM.zeros(0, 1)
    ok = float(kkt_error(h, g, a, e, e, -np.inf, 0.5, 0.5, 0.5, e))
    assert ok <= 1e-15
    assert float(kkt_error(h, g, a, e, e, -np.inf, 0.5, 0.4, 0.0, e)) >= 0.05  # not stationary
    assert float(kkt_error(h, g, a, e, e, -np.inf, 0.5, 0.5, -0.5, e)) >= 0.1  # wrong sign
    assert float(kkt_error(h, g, a, e, e, -np.inf, 0.5, 0.6, 0.4, e)) >= 0.09  # infeasible by 0.1
    assert float(kkt_error(h, g, a, e, e, -np.inf, 0.5, np.nan, 0.5, e)) == np.inf


def test_nmpc_functions_are_the_feedbacks_and_the_preparation(tf_model):
    tr = NMPC(tf_model, CFG).transcription
    fns = nmpc_functions(tr)
    assert [f.name() for f in fns] == ["nmpc_feedback", "nmpc_feedback_soft", "nmpc_prepare"]
    assert fns[0].name_out() == ["u", "Us_new", "S_new", "kkt"]
    assert preparation_function(tr).name_out()[-4:] == ["Us_next", "S_next", "K_next", "res"]
    hard_only = NMPC(tf_model, dataclasses.replace(CFG, soft_constraints=False))
    assert feedback_functions(hard_only.transcription)[1] is None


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
