"""InterruptGuard: SIGINT/SIGTERM become a flag; CasADi calls in progress complete."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from lionmpc.runtime import InterruptGuard, RunInterrupted, exit_code_for


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_sets_the_flag_and_handlers_are_restored(sig, code):
    before = signal.getsignal(sig)
    with InterruptGuard() as guard:
        assert guard.requested is None
        os.kill(os.getpid(), sig)
        time.sleep(0.05)  # the handler runs in the main thread at the next bytecode
        assert guard.requested == sig.name
        with pytest.raises(RunInterrupted) as info:
            guard.check(partial="kept")
    assert info.value.exit_code == code == exit_code_for(sig.name)
    assert info.value.partial == "kept"
    assert signal.getsignal(sig) is before


def test_nested_guards_both_see_the_signal():
    with InterruptGuard() as outer, InterruptGuard() as inner:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
    assert inner.requested == outer.requested == "SIGTERM"


def test_guard_is_passive_outside_the_main_thread():
    seen = {}

    def work():
        with InterruptGuard() as g:
            seen["handler"] = signal.getsignal(signal.SIGINT)
            seen["requested"] = g.requested

    before = signal.getsignal(signal.SIGINT)
    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert seen == {"handler": before, "requested": None}


def test_casadi_integration_in_progress_completes():
    # with Python's default handler, a SIGINT during an IDAS call makes CasADi report a
    # failure; inside the guard every call must return normally and finite
    from lionmpc.models.simulator import IntegratorOptions, make_integrator
    from lionmpc.studies.p2d_nmpc import P2DStudy

    plant, _ = P2DStudy().cells()
    x0, z0 = plant.initial_state(10.0)
    F = make_integrator(plant.dae, np.linspace(1, 1500, 3000),
                        IntegratorOptions(abstol=1e-10, reltol=1e-10, max_num_steps=10**6))
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    with InterruptGuard() as guard:
        timer.start()
        t_end = time.monotonic() + 1.5  # ~10 calls of 0.15 s: the signal lands in one
        n = 0
        while time.monotonic() < t_end:
            res = F(x0=x0, z0=z0, p=30.0)
            assert np.all(np.isfinite(np.asarray(res["xf"])))
            n += 1
        timer.join()
    assert guard.requested == "SIGINT" and n >= 2
