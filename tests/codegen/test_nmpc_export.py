"""The NMPC step in C: the RTI feedback of transcription="sqp" (prepared linearization ->
condensed QP by qrqp -> input), compiled with gcc, applies the Python controller's
inputs on a closed loop (the issue's acceptance test)."""

from __future__ import annotations

import inspect
import shutil

import numpy as np
import pytest

from lionmpc.codegen.export import compile_harness, export_c, run_harness
from lionmpc.codegen.nmpc import feedback_arguments, nmpc_functions, rti_feedback
from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.models.simulator import Simulator

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc on PATH")

#: the thin-film closed loop of tests/control/sqp (bounded: the z bound is active)
CFG = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 2),
                 output_bounds={"z": (-np.inf, 0.46)}, transcription="sqp", rti=True)


def _record_rti(ctrl: NMPC) -> list[tuple[list[np.ndarray], float]]:
    """Wrap the transcription's RTI feedback: per RTI sample, the feedback's inputs and
    the input the Python feedback computed (qpOASES)."""
    tr = ctrl.transcription
    calls: list[tuple[list[np.ndarray], float]] = []
    inner = tr._rti_feedback  # private: the only place the prepared data and x0 meet
    sig = inspect.signature(inner)

    def spy(*args, **kwargs):
        sol = inner(*args, **kwargs)
        a = sig.bind(*args, **kwargs).arguments
        if sol.status.startswith("rti"):  # a feedback, not its fallback
            calls.append((feedback_arguments(tr, a["prepared"], a["x0"], a["u_prev"],
                                             a["v_set"], a["bias"], a["bo"]),
                          float(sol.U[0, 0])))
        return sol

    tr._rti_feedback = spy
    return calls


@needs_gcc
def test_c_feedback_applies_the_python_inputs_on_a_closed_loop(tf_model, tf_plant_model,
                                                              tf_x0z0, tmp_path):
    ctrl = NMPC(tf_model, CFG)
    calls = _record_rti(ctrl)
    res = run_closed_loop(ctrl, Simulator(tf_plant_model, 100.0), *tf_x0z0, 20)
    assert not res.fallback.any() and len(calls) == 19  # every sample after the first
    fb = rti_feedback(ctrl.transcription, name="tf_feedback")
    exe = compile_harness(export_c([fb], tmp_path, name="nmpc"))
    applied = np.asarray(res.u).ravel()
    rel, failed = [], []
    for k, (args, u_py) in enumerate(calls, start=1):
        status, out = run_harness(exe, args)
        u_c = out[0]
        assert u_py == pytest.approx(applied[k], abs=1e-12)  # the loop applied it
        if status:  # qrqp failed (then the C and VM iterates may differ: not compared)
            failed.append(k)
            continue
        # the C function is the same computation as the Python-side function (qrqp)
        py = fb(*args)
        assert int(py[2]) == 0
        assert u_c == pytest.approx(float(np.asarray(py[0])[0, 0]), rel=1e-12, abs=1e-14)
        rel.append(abs(u_c - u_py) / max(abs(u_py), 1e-3))
    # qrqp (C) against qpOASES (Python) on the same QPs, where qrqp succeeded: the
    # issue's 1e-6 relative (relative to max(|u|, 1e-3 A/m^2), so that an input at
    # the lower bound 0 is compared absolutely); measured 3.2e-14 over 18 samples (10
    # at the upper bound 2, 8 interior from 1.88 down to 0.0044)
    assert max(rel) < 1e-6, rel
    # known: qrqp reaches its iteration limit (constraint violation 3e-5) on the sample
    # where the z bound becomes active (the QP is an LP in the slacks there, degenerate;
    # qpOASES solves it); the C step reports it by status 1: measured 1 of 19 (sample 10)
    assert len(failed) <= 1, failed


def test_nmpc_functions_are_the_feedback_and_the_preparation(tf_model):
    tr = NMPC(tf_model, CFG).transcription
    fns = nmpc_functions(tr)
    assert [f.name() for f in fns] == ["nmpc_feedback", tr.functions()["prepare"].name()]
    assert fns[0].name_out() == ["u", "Us_new", "status"]
