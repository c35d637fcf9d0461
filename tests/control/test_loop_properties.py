"""Property tests (hypothesis) of the closed loop: random tunings, bounds, setpoints
(constant, array, callable, some returning NaN mid-run) and initial states.

Invariants: no exception escapes; the input the *plant* received lies within the input
bounds; ``plan_violation`` reports the optimizer's raw plan outside them; every run that
did not complete says why. Examples: ``LIONMPC_HYPOTHESIS_EXAMPLES`` (default 25 thin
film, 10 P2D in the slow variant).
"""

from __future__ import annotations

import functools
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st
from loop_cases import FaultyPlant, thinfilm_models

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.control.problem import ConfigurationError
from lionmpc.control.result import OUTCOMES
from lionmpc.models.thinfilm import thin_film_initial_state

N_EXAMPLES = int(os.environ.get("LIONMPC_HYPOTHESIS_EXAMPLES", "25"))


@functools.cache
def _models():
    return thinfilm_models()


class _Setpoint:
    """A callable setpoint, NaN from ``t_nan`` on (never when t_nan is None)."""

    def __init__(self, a: float, b: float, t_step: float, t_nan: float | None) -> None:
        self.a, self.b, self.t_step, self.t_nan = a, b, t_step, t_nan

    def __call__(self, t: float) -> float:
        if self.t_nan is not None and t >= self.t_nan:
            return float("nan")
        return self.a if t < self.t_step else self.b

    def __repr__(self) -> str:
        return f"_Setpoint({self.a}, {self.b}, {self.t_step}, {self.t_nan})"


frac = st.floats(0.05, 0.95)


@st.composite
def setpoints(draw, dt: float):
    kind = draw(st.sampled_from(["constant", "array", "callable"]))
    if kind == "constant":
        return draw(frac)
    if kind == "array":
        return np.array(draw(st.lists(frac, min_size=1, max_size=8)))
    t_nan = draw(st.one_of(st.none(), st.floats(0.0, 12 * dt)))
    return _Setpoint(draw(frac), draw(frac), draw(st.floats(0.0, 8 * dt)), t_nan)


@st.composite
def cases(draw):
    p = draw(st.integers(1, 4))
    dt = draw(st.sampled_from([30.0, 100.0, 250.0]))
    lb = draw(st.floats(-1.0, 1.0))
    ub = lb + draw(st.floats(0.05, 3.0))
    bounds = {}
    if draw(st.booleans()):
        bounds["z"] = (-math.inf, draw(st.floats(0.40, 0.48)))
    cfg = {
        "p": p, "m": draw(st.integers(1, p)), "dt": dt, "controlled": "y",
        "setpoint": draw(setpoints(dt)),
        "Q": draw(st.floats(0.1, 100.0)), "R": draw(st.sampled_from([0.0, 1e-4, 1e-2, 1.0])),
        "u_bounds": (lb, ub), "output_bounds": bounds,
        "transcription": draw(st.sampled_from(["shooting", "collocation"])),
        "solver": draw(st.sampled_from(["sqpmethod", "ipopt"])),
        "max_iter": draw(st.sampled_from([2, 100])),  # 2: many failed solves -> fallbacks
    }
    # Known CasADi 3.8.2 bug: sqpmethod with limited-memory BFGS and qrqp subproblems on
    # a problem with ONE decision variable (m = 1, one input, no output bounds so no
    # slack) corrupted the heap ("free(): invalid next size") and aborted the process,
    # which no Python code can catch. Found by this test. Single shooting now uses
    # qpOASES subproblems (80 such thin-film runs in a row completed, where qrqp
    # aborted after 52); the case stays excluded until a longer run clears it.
    assume(not (cfg["solver"] == "sqpmethod" and cfg["transcription"] == "shooting"
                and cfg["m"] == 1 and not bounds))
    return cfg, draw(st.floats(0.02, 0.98)), draw(st.integers(1, 6)), draw(
        st.floats(-1.0, 3.0))


def _check_invariants(res, plant, lb, ub, n_steps):
    assert res.outcome in OUTCOMES
    if res.outcome == "completed":
        assert res.n_steps == n_steps and res.stop_reason is None
    else:
        assert isinstance(res.stop_reason, str) and res.stop_reason.strip()
    seen = np.array([u for u in plant.inputs if u is not None]).reshape(-1, 1)
    assert len(seen) >= res.n_steps
    # what the plant received, not what the controller says it applied
    assert np.all(seen >= lb) and np.all(seen <= ub)
    for k in range(res.n_steps):
        plan = res.plan[k]
        if not np.all(np.isfinite(plan)):
            assert math.isnan(res.plan_violation[k])
            continue
        excess = max(0.0, float(np.max(plan - ub)), float(np.max(lb - plan)))
        assert res.plan_violation[k] == pytest.approx(excess, abs=1e-12)
        if excess > 0:
            assert res.plan_violation[k] > 0
    for fb, reason in zip(res.fallback, res.reason, strict=True):
        assert not fb or reason


@settings(max_examples=N_EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(case=cases())
def test_thinfilm_closed_loop_properties(case):
    cfg_kw, y0, n_steps, u0 = case
    model, plant_model = _models()
    try:
        cfg = NMPCConfig(**cfg_kw)
        ctrl = NMPC(model, cfg)
    except ConfigurationError as err:  # rejected up front, naming the setting
        assert "setpoint" in str(err)
        return
    x0, z0 = thin_film_initial_state(plant_model, y0)
    plant = FaultyPlant(plant_model, cfg.dt)
    res = run_closed_loop(ctrl, plant, x0, z0, n_steps, u0=u0)
    lb, ub = cfg.u_bounds
    _check_invariants(res, plant, lb, ub, n_steps)
    event(f"outcome: {res.outcome}")
    event(f"fallback used: {bool(res.fallback.any())}")
    event(f"raw plan outside the bounds: {bool(np.nanmax(res.plan_violation, initial=0) > 0)}")
    sp = cfg_kw["setpoint"]
    if isinstance(sp, _Setpoint) and sp.t_nan is not None and \
            sp.t_nan <= (n_steps - 1 + cfg.p) * cfg.dt:
        # the horizon of some step reaches the NaN: the run must not claim completion
        assert res.outcome != "completed"
    if res.outcome == "callback failed":
        assert "setpoint" in res.stop_reason


@pytest.mark.slow
@settings(max_examples=max(4, (2 * N_EXAMPLES) // 5), deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(soc0=st.floats(0.0, 99.0), I_max=st.floats(5.0, 170.0), p=st.integers(2, 4),
       m_frac=st.floats(0.0, 1.0), formulation=st.sampled_from(["IV", "V"]),
       transcription=st.sampled_from(["collocation", "shooting"]))
def test_p2d_closed_loop_properties(soc0, I_max, p, m_frac, formulation, transcription):
    import dataclasses

    from lionmpc.estimation.state_map import P2DStateMap
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
    from lionmpc.studies.p2d_nmpc import P2DStudy

    study = P2DStudy(n_points=2, plant_n_r=4, model_n_r=3, soc0=soc0, I_max=I_max,
                     transcription=transcription)
    plant_cell, model_cell = study.cells()
    m = max(1, min(p, round(m_frac * p)))
    cfg = dataclasses.replace(study.config(formulation), p=p, m=m)
    plant = FaultyPlant(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=2)
    x0, z0 = plant_cell.initial_state(soc0)
    res = run_closed_loop(NMPC(model_cell.dae, cfg), plant, x0, z0, 4, u0=0.0,
                          estimator=P2DStateMap(plant_cell, model_cell))
    _check_invariants(res, plant, 0.0, I_max, 4)
    event(f"outcome: {res.outcome}")
    event(f"fallback used: {bool(res.fallback.any())}")
