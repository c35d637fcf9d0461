"""The thin-film study's configurations (paper Formulation III): default and ``jit``."""

from __future__ import annotations

import numpy as np

from lionmpc.studies.thinfilm import ThinFilmStudy, run_thinfilm, time_to_setpoint


def test_jit_config_is_the_same_problem_solved_by_the_compiled_step():
    base, fast = ThinFilmStudy().config(3.0), ThinFilmStudy(jit=True).config(3.0)
    assert (base.transcription, base.solver, base.jit) == ("shooting", "sqpmethod", False)
    assert (fast.transcription, fast.solver, fast.jit, fast.warm_start) == (
        "collocation", "sqpmethod", True, "shift")
    same = ("p", "m", "dt", "controlled", "setpoint", "Q", "R", "u_bounds", "tol",
            "prediction_check", "output_bounds")
    assert all(getattr(base, k) == getattr(fast, k) for k in same)


def test_jit_study_reaches_the_setpoint_like_the_default(tmp_path, monkeypatch):
    monkeypatch.setenv("LIONMPC_CACHE_DIR", str(tmp_path))
    study = ThinFilmStudy(I_max=(3.0,), n_steps=25, jit=True)
    fast = run_thinfilm(study)[3.0]
    assert not fast.fallback.any()
    # compiled, or uncompiled without a C compiler: the jit step solved every sample
    assert all(s.startswith("Solve_Succeeded (jit, ") for s in fast.status)
    # the default's time to within 0.01 of y_set on this run (sample times, 100 s apart):
    # measured 1000 s; the compiled step's plant y differs by 3e-7, so the same sample
    assert time_to_setpoint(fast, study.y_set) == 1000.0
    assert np.all(fast.u >= 0.0) and np.all(fast.u <= 3.0)
