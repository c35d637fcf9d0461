"""The thin-film study's configurations (paper Formulation III): default and ``jit``."""

from __future__ import annotations

import numpy as np

from lionmpc.studies.thinfilm import ThinFilmStudy, run_thinfilm, time_to_setpoint


def test_default_config_is_the_same_problem_solved_by_the_compiled_step():
    """The default is the compiled collocation step (thinfilm.py's decision); jit=False
    is the paper's single shooting, the same problem."""
    base, fast = ThinFilmStudy(jit=False).config(3.0), ThinFilmStudy().config(3.0)
    assert (base.transcription, base.solver, base.jit) == ("shooting", "sqpmethod", False)
    assert (fast.transcription, fast.solver, fast.jit, fast.warm_start) == (
        "collocation", "sqpmethod", True, "shift")
    same = ("p", "m", "dt", "controlled", "setpoint", "Q", "R", "u_bounds", "tol",
            "prediction_check", "output_bounds")
    assert all(getattr(base, k) == getattr(fast, k) for k in same)


def test_default_study_reaches_the_setpoint_like_shooting(tmp_path, monkeypatch):
    monkeypatch.setenv("LIONMPC_CACHE_DIR", str(tmp_path))
    study = ThinFilmStudy(I_max=(3.0,), n_steps=25)
    fast = run_thinfilm(study)[3.0]
    assert not fast.fallback.any()
    # compiled, or uncompiled without a C compiler: the jit step solved every sample
    assert all(s.startswith("Solve_Succeeded (jit, ") for s in fast.status)
    # single shooting's time to within 0.01 of y_set on this run (sample times, 100 s
    # apart): measured 1000 s; the compiled step's plant y differs by 3e-7, the same sample
    assert time_to_setpoint(fast, study.y_set) == 1000.0
    assert np.all(fast.u >= 0.0) and np.all(fast.u <= 3.0)


def test_default_study_runs_without_a_c_compiler(tmp_path, monkeypatch):
    """No compiler on PATH: the same step runs uncompiled (CasADi's virtual machine), the
    same plans to round-off (tests/control/test_compiled.py), said so in the status."""
    monkeypatch.setenv("LIONMPC_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("PATH", str(tmp_path))  # no gcc
    res = run_thinfilm(ThinFilmStudy(I_max=(2.0,), n_steps=6))[2.0]
    assert all(s.startswith("Solve_Succeeded (jit, uncompiled;") for s in res.status), \
        res.status
    assert not res.fallback.any()
    assert not list(tmp_path.glob("*.so"))  # nothing was built
    # charging flat out at the bound while y is far below the setpoint (as shooting)
    np.testing.assert_allclose(res.u[:3, 0], 2.0, atol=1e-6)
