"""Real signals against a closed loop in a child process: SIGINT/SIGTERM stop it cleanly
(completed steps kept, marked interrupted, no traceback); SIGKILL at a random step leaves
a readable record that ``resume=True`` completes to the uninterrupted end state."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from loop_cases import p2d_run, thinfilm_run

from lionmpc.control import ClosedLoopResult
from lionmpc.control.recording import read_checkpoints, read_table

CHILD = Path(__file__).with_name("loop_cases.py")


def _start(case: str, folder: Path, n: int, sleep: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(CHILD), case, str(folder), str(n), str(sleep)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_steps(proc: subprocess.Popen, folder: Path, k: int, timeout: float) -> None:
    """Until the record holds at least ``k`` complete steps."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, proc.communicate()
        try:
            if len(read_checkpoints(folder)[1]) >= k:
                return
        except FileNotFoundError:
            pass
        time.sleep(0.02)
    proc.kill()
    raise AssertionError(f"the child did not reach {k} steps in {timeout} s")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_the_run_cleanly(tmp_path, sig):
    proc = _start("thinfilm", tmp_path, 200, 0.1)
    _wait_for_steps(proc, tmp_path, 3, 60.0)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err  # the loop returns; the caller decides the exit code
    assert "Traceback" not in err
    info = json.loads(out.strip().splitlines()[-1])
    assert info["outcome"] == "interrupted" and info["interrupted"] == sig.name
    assert info["stop_reason"] == f"interrupted by {sig.name}"
    assert 3 <= info["n_steps"] < 200
    side = json.loads((tmp_path / "run.json").read_text())
    assert side["outcome"] == "interrupted" and side["n_steps_done"] == info["n_steps"]
    back = ClosedLoopResult.load(tmp_path)
    assert back.n_steps == info["n_steps"] and back.interrupted == sig.name
    assert len(read_table(tmp_path / "steps.csv")) == info["n_steps"]


def _kill_and_resume(case, run, n, sleep, tmp_path, seed):
    k = random.Random(seed).randint(2, n - 3)
    proc = _start(case, tmp_path, n, sleep)
    _wait_for_steps(proc, tmp_path, k, 300.0)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    killed = ClosedLoopResult.load(tmp_path)
    assert killed.outcome == "incomplete" and k <= killed.n_steps < n
    assert json.loads((tmp_path / "run.json").read_text())["outcome"] == "running"
    res = run(tmp_path, n, resume=True)
    full = run(None, n)
    assert res.outcome == full.outcome == "completed" and res.n_steps == n
    return killed.n_steps, res, full


def test_sigkill_and_resume_thinfilm(tmp_path):
    done, res, full = _kill_and_resume(
        "thinfilm-ekf", lambda f, n, resume=False: thinfilm_run(f, n, ekf=True, resume=resume),
        30, 0.05, tmp_path, seed=os.getpid())
    # SQP single shooting, EKF with measurement noise (RNG and filter state restored).
    # Resumed at every 2nd step of 2..26, the worst differences measured were 2.1e-7 in
    # the input (units of 1e-5 A/cm^2, I_max = 2) and 6.5e-9 in y: the solver instance is
    # fresh after the resume and identical arguments then give multipliers differing at
    # 1e-10, i.e. differences at the solver's tolerance (tol = 1e-8) that the flat
    # objective near the setpoint amplifies. Tolerances: 10x those values.
    np.testing.assert_allclose(res.u, full.u, rtol=0, atol=2e-6, err_msg=f"killed at {done}")
    np.testing.assert_allclose(res.x, full.x, rtol=0, atol=1e-7)


def test_sigkill_and_resume_p2d(tmp_path):
    done, res, full = _kill_and_resume(
        "p2d", lambda f, n, resume=False: p2d_run(f, n, resume=resume), 10, 0.2, tmp_path,
        seed=os.getpid())
    # collocation + IPOPT (the studies' default). Resumed at each step 2..7, the worst
    # differences measured were 2.7e-13 A/m^2 in the current and 5.7e-14 % in the SOC
    # (rounding); tolerances 1e-9 A/m^2 and 1e-10 %, margins for solver-level noise
    np.testing.assert_allclose(res.u, full.u, rtol=0, atol=1e-9, err_msg=f"killed at {done}")
    np.testing.assert_allclose(res.output("SOC", dense=True), full.output("SOC", dense=True),
                               rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.x[-1], full.x[-1], rtol=0, atol=1e-10)
