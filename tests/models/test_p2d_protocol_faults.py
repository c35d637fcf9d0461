"""Fault injection and hostile input for the P2D protocols (issue 8).

Each test names what it would catch. Integrator faults are injected by wrapping the
IDAS calls of :mod:`lionmpc.models.p2d.simulate.integrators`; the counters compared are
integrator calls (``P2DSolution.stats``), never timings.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lionmpc.models.p2d import (
    P2DCell,
    P2DDiscretization,
    P2DParameters,
    simulate_cc,
    simulate_cccv,
    simulate_cv,
    simulate_profile,
)
from lionmpc.models.p2d.simulate import integrators, protocols
from lionmpc.models.p2d.simulate.events import domain_events, first_fired, voltage_events
from lionmpc.models.simulator import IntegratorOptions, Simulator, make_integrator
from lionmpc.runtime import InterruptGuard, RunInterrupted


@pytest.fixture(scope="module")
def cell() -> P2DCell:
    return P2DCell()


@pytest.fixture
def inject(monkeypatch):
    """``inject(rule)``: every IDAS call ``(n, span [s])`` for which ``rule`` is true
    raises RuntimeError, as a failing IDAS call does. Returns the call log."""
    log: list[tuple[int, float]] = []
    orig = integrators._ChunkIntegrator.__call__

    def install(rule):
        def wrapped(self, *, x0, z0, p):
            n = len(log) + 1
            log.append((n, float(np.ravel(p)[1])))
            if rule(n, float(np.ravel(p)[1])):
                raise RuntimeError("injected IDAS failure")
            return orig(self, x0=x0, z0=z0, p=p)

        monkeypatch.setattr(integrators._ChunkIntegrator, "__call__", wrapped)
        return log

    return install


# ----- cut-offs independent of the output grid --------------------------------------------
#: Measured over dt_out = 1, 7, 10, 45, 120 s (N = 3, default IDAS tolerances 1e-5),
#: fast solid / full solid: v_max switch time spread 0.81 / 3.6 ms, final SOC spread
#: 4e-6 / 1.1e-5 %, i_cut time spread 0.97 / 1.05 s -- the CV tail decays slowly
#: (dI/dt ~ 2e-3 A/m^2/s at 1 A/m^2), so the 1e-5 integrator tolerance on the current
#: moves its crossing by ~1 s while the charge passed agrees. Tolerances: ~3x the worst
#: measured switch spread, ~10x the SOC spread, 2x the i_cut time spread.
SWITCH_TOL_S = 0.01
SOC_TOL = 1e-4
I_CUT_TIME_TOL_S = 2.0


def _grid_runs(cell, current):
    grids = (1.0, 7.0, 10.0, 45.0, 120.0)  # 7 and 45 s: no multiples of the 10 s event step
    return {dt: simulate_cccv(cell, current, 4.2, 0.0, dt_out=dt) for dt in grids}


def _check_grid_independence(runs):
    for dt, s in runs.items():
        assert s.reason == "i_cut reached", (dt, s.reason)
        assert [r for _, r in s.events] == ["v_max reached", "i_cut reached"], dt
        assert np.max(s.V) <= 4.2 + 1e-4, dt  # the cut-off holds on every output point
        assert s.I_app[-1] == pytest.approx(1.0, abs=1e-3)
    sw = [s.events[0][0] for s in runs.values()]
    end = [s.t[-1] for s in runs.values()]
    soc = [s.SOC[-1] for s in runs.values()]
    assert max(sw) - min(sw) <= SWITCH_TOL_S
    assert max(end) - min(end) <= I_CUT_TIME_TOL_S
    assert max(soc) - min(soc) <= SOC_TOL
    # the grids themselves differ: dt_out is honoured (plus the located switch and stop)
    n = [len(runs[dt].t) for dt in sorted(runs)]
    assert n == sorted(n, reverse=True) and len(set(n)) == len(n)


@pytest.mark.parametrize("current", [208.0, 1038.0])
def test_cccv_outcome_does_not_depend_on_output_grid(cell, current):
    """Issue 8 item 2: at dt_out = 120 s the 10C charge skipped its cut-off and ended at
    "theta hit 1, V 12.24 V"; 50C ended at 4.656 V with no CV phase at dt_out = 10 s."""
    _check_grid_independence(_grid_runs(cell, current))


@pytest.mark.slow
@pytest.mark.parametrize("current", [63.0, 208.0, 1038.0])
def test_cccv_grid_independence_full_solid(current):
    _check_grid_independence(_grid_runs(P2DCell(discretization=P2DDiscretization(
        solid="full")), current))


def test_cutoff_found_after_integrator_failure_in_the_same_step(cell, inject):
    """Every IDAS call longer than 4 s fails: the 10 s step that holds the 4.2 V
    crossing fails too, and the cut-off must still be found (the old failure handler
    returned a domain stop without checking the events)."""
    ref = simulate_cc(cell, 63.0, 0.0, v_max=4.2, t_max=1200.0)
    log = inject(lambda n, span: span > 4.0)
    s = simulate_cc(cell, 63.0, 0.0, v_max=4.2, t_max=1200.0)
    assert any(span > 4.0 for _, span in log)  # the fault was really exercised
    assert s.stats["integrator_failures"] > 0
    assert s.reason == "v_max reached"
    assert s.t[-1] == pytest.approx(ref.t[-1], abs=SWITCH_TOL_S)
    assert s.V[-1] == pytest.approx(4.2, abs=1e-4)
    # the output grid is kept: every 10 s up to the stop
    np.testing.assert_allclose(s.t[:-1], ref.t[:-1], atol=1e-9)


def test_transient_failure_costs_a_few_calls_not_the_segment(cell, inject):
    """Issue 8 item 5: one failed call made every later call a single step (313 IDAS
    calls became 19,693; here 244 became 15,322 before the fix)."""
    kw = {"t_max": 3000.0, "dt_out": 1.0, "v_max": 4.2}
    clean = simulate_cc(cell, 5.0, 20.0, **kw)
    inject(lambda n, span: n == 3)
    hurt = simulate_cc(cell, 5.0, 20.0, **kw)
    assert hurt.stats["integrator_failures"] == 1
    assert hurt.reason == clean.reason == "t_max"
    # measured: +9 calls for the retries up to the failure point; margin to 20
    assert hurt.stats["integrator_calls"] <= clean.stats["integrator_calls"] + 20
    np.testing.assert_allclose(hurt.V, clean.V, atol=1e-5)


def test_persistent_failure_stops_with_reason_and_keeps_the_data(cell, inject):
    log = inject(lambda n, span: n > 2)
    s = simulate_cc(cell, 20.0, 50.0, t_max=3000.0)
    assert s.reason.startswith("integrator failure inside the domain (injected")
    assert not s.complete
    assert len(log) <= 40  # bounded: halving 12 times, not an endless retry
    assert len(s.t) > 10 and np.all(np.isfinite(s.V))  # what was computed is kept


def test_idas_step_cap_ends_the_run_with_a_reason_not_a_hang(cell):
    """``max_num_steps`` bounds every IDAS call: with 5 steps no call can cross a step,
    and the run ends (bounded sub-stepping) with a recorded reason."""
    s = simulate_cc(cell, 63.0, 0.0, v_max=4.2, t_max=600.0,
                    options=IntegratorOptions(abstol=1e-5, reltol=1e-5, max_num_steps=5))
    assert s.reason.startswith("integrator failure inside the domain")
    assert not s.complete
    assert s.stats["integrator_calls"] <= 40


def test_work_limit_stops_with_reason(cell, monkeypatch):
    real = protocols._check_work
    monkeypatch.setattr(protocols, "_check_work",
                        lambda *a, **k: (real(*a, **k)[0], 3))
    s = simulate_cc(cell, 1.0, 50.0, t_max=5000.0, chunk=8)
    assert s.reason.startswith("work limit: 3 integrator calls")
    assert s.stats["integrator_calls"] == 3
    assert not s.complete and s.metadata()["complete"] is False
    assert 0 < s.t[-1] < 5000.0


# ----- domain stops before cut-offs ---------------------------------------------------------
def test_discharge_from_empty_is_a_domain_stop_not_a_cutoff():
    """Issue 8 item 6: a 1C discharge from SOC 0 reported "v_min reached ... V -66 V".

    With the fast solid model the surface stoichiometry leaves the domain at t = 0 (the
    polynomial profile has no surface layer), a domain stop. The full radial model
    resolves the surface layer: the voltage falls to 2.5 V in 0.41 s (measured) before
    the surface empties, a genuine cut-off at 2.5 V, not a -66 V one.
    """
    fast = P2DCell(discretization=P2DDiscretization(solid="fast"))
    s = simulate_cc(fast, -21.0, 0.0, v_min=2.5)
    assert s.reason == "domain: particle surface stoichiometry hit 0"
    assert s.metadata()["domain_stop"] is True
    full = simulate_cc(P2DCell(discretization=P2DDiscretization(solid="full")), -21.0, 0.0,
                       v_min=2.5)
    assert full.reason == "v_min reached"
    assert full.V[-1] == pytest.approx(2.5, abs=1e-6)
    assert 0.0 < full.t[-1] < 5.0


def test_domain_event_takes_precedence_at_the_same_point():
    ev = voltage_events(4.2, 2.5) + domain_events()
    names = [e[0] for e in ev]
    i_vmin = names.index("v_min reached")
    i_v = next(i for i, n in enumerate(names) if "cell voltage outside" in n)
    assert ev[first_fired(ev, [i_vmin, i_v])][0].startswith("domain: cell voltage")
    y = {"V": np.array([-66.0]), "c_min": np.array([1000.0]),
         "theta_surf_min": np.array([0.5]), "theta_surf_max": np.array([0.5])}
    assert ev[i_v][1](y) > 0 and ev[i_vmin][1](y) > 0


def test_discharge_to_vmin_is_still_a_cutoff(cell):
    """The precedence does not turn real cut-offs into domain stops."""
    s = simulate_cc(cell, -63.0, 30.0, v_min=3.3, t_max=3600.0)
    assert s.reason == "v_min reached"
    assert s.V[-1] == pytest.approx(3.3, abs=1e-4)


# ----- bounded work --------------------------------------------------------------------------
def test_output_point_cap_is_checked_before_the_run(cell, inject):
    log = inject(lambda n, span: False)
    with pytest.raises(ValueError, match=r"output points .* more than max_points = 200000"):
        simulate_cc(cell, 0.0, 50.0, t_max=1e6, dt_out=1e-3)
    with pytest.raises(ValueError, match="max_points = 50"):
        simulate_profile(cell, [100.0], [1.0], 50.0, dt_out=1.0, max_points=50)
    assert log == []  # nothing was integrated
    s = simulate_profile(cell, [100.0], [1.0], 50.0, dt_out=1.0, max_points=110)
    assert len(s.t) == 101


def test_events_are_checked_every_10_s_whatever_dt_out(cell, inject):
    log = inject(lambda n, span: False)
    s = simulate_cc(cell, 1.0, 50.0, t_max=1000.0, dt_out=1000.0)
    assert len(s.t) == 2  # t = 0 and t_max only
    assert max(span for _, span in log) <= 64 * 10.0 + 1e-9  # calls of <= 64 10-s steps
    assert s.reason == "t_max"


# ----- interrupts -----------------------------------------------------------------------------
@pytest.mark.parametrize(("sig", "code"), [("SIGINT", 130), ("SIGTERM", 143)])
def test_interrupt_stops_at_the_next_call_with_partial_result(cell, inject, sig, code):
    guard = InterruptGuard()

    def rule(n, span):
        if n == 4:
            guard.requested = sig  # what the signal handler does
        return False

    log = inject(rule)
    with pytest.raises(RunInterrupted) as info:
        simulate_cccv(cell, 63.0, 4.2, 0.0, dt_out=1.0, chunk=8, guard=guard)
    err = info.value
    assert err.exit_code == code
    assert len(log) == 4  # stopped before the next call
    sol = err.partial
    assert sol.reason == f"interrupted by {sig}" and sol.interrupted == sig
    assert not sol.complete and sol.metadata()["complete"] is False
    assert sol.t[-1] == pytest.approx(32.0)  # 4 calls of 8 steps of 1 s: all kept
    assert len(sol.t) == 33


# ----- hostile arguments to the public API ----------------------------------------------------
NAN, INF = math.nan, math.inf


def _hostile_api_cases():
    c = lambda: P2DCell()  # noqa: E731
    cases = []
    for name, v in (("I_app", NAN), ("I_app", INF), ("I_app", 1e6), ("I_app", -1e6),
                    ("I_app", "3")):
        cases.append((f"cc {name}={v!r}", lambda v=v: simulate_cc(c(), v, 50.0), "I_app"))
    for kw, match in (
        ({"soc0": NAN}, "soc0"), ({"soc0": -1.0}, "soc0"), ({"soc0": 101.0}, "soc0"),
        ({"t_max": NAN}, "t_max"), ({"t_max": INF}, "t_max"), ({"t_max": 1e300}, "t_max"),
        ({"t_max": 0.0}, "t_max"), ({"dt_out": NAN}, "dt_out"), ({"dt_out": 0.0}, "dt_out"),
        ({"dt_out": 1e-6}, "dt_out"), ({"v_max": NAN}, "v_max"), ({"v_max": INF}, "v_max"),
        ({"v_max": 6.0}, "v_max"), ({"v_min": 1.0}, "v_min"),
        ({"v_max": 3.0, "v_min": 3.5}, "v_min .* must be below v_max"),
        ({"max_points": 0}, "max_points"), ({"max_points": 2.5}, "max_points"),
        ({"chunk": 0}, "chunk"), ({"chunk": NAN}, "chunk"),
        ({"x0": [NAN] * 3}, "x0"),
    ):
        kw2 = {"soc0": 50.0, **kw}
        cases.append((f"cc {kw}", lambda kw2=kw2: simulate_cc(c(), 10.0, **kw2), match))
    for kw, match in (({"V": NAN}, "V must"), ({"V": 1.0}, "V must"), ({"V": 9.0}, "V must"),
                      ({"V": 4.1, "i_cut": NAN}, "i_cut"), ({"V": 4.1, "i_cut": -1.0}, "i_cut"),
                      ({"V": 4.1, "i_cut": 1e9}, "i_cut")):
        cases.append((f"cv {kw}", lambda kw=kw: simulate_cv(c(), soc0=50.0, **kw), match))
    for kw, match in (({"I_app": -10.0}, "I_app must be > 0"), ({"I_app": NAN}, "I_app"),
                      ({"I_app": 10.0, "i_cut": 20.0}, "i_cut must be below"),
                      ({"I_app": 10.0, "i_cut": INF}, "i_cut"),
                      ({"I_app": 10.0, "v_max": NAN}, "v_max")):
        cases.append((f"cccv {kw}", lambda kw=kw: simulate_cccv(c(), soc0=0.0, **kw), match))
    for args, match in ((([], []), "non-empty"), (([1.0], [1.0, 2.0]), "equal length"),
                        (([NAN], [1.0]), r"durations\[0\]"), (([-1.0], [1.0]), r"durations\[0\]"),
                        (([1.0], [INF]), r"currents\[0\]"), (([1e8], [1.0]), r"durations\[0\]"),
                        ((None, [1.0]), "sequences")):
        cases.append((f"profile {args}", lambda a=args: simulate_profile(c(), *a, soc0=50.0),
                      match))
    cases.append(("cc cell=None", lambda: simulate_cc(None, 1.0, 50.0), "cell must be a P2DCell"))
    cases.append(("cc options=collocation",
                  lambda: simulate_cc(c(), 1.0, 50.0, options=IntegratorOptions(
                      method="collocation")), "options.method"))
    cases.append(("cc guard=1", lambda: simulate_cc(c(), 1.0, 50.0, guard=1), "guard"))
    for kw, match in (({"abstol": NAN}, "abstol"), ({"abstol": 0.0}, "abstol"),
                      ({"reltol": INF}, "reltol"), ({"max_num_steps": 0}, "max_num_steps"),
                      ({"max_num_steps": 1e9}, "max_num_steps"), ({"degree": 2.5}, "degree"),
                      ({"finite_elements": -1}, "finite_elements"), ({"jit": "yes"}, "jit"),
                      ({"method": "rk"}, "method"), ({"extra": None}, "extra")):
        cases.append((f"IntegratorOptions {kw}", lambda kw=kw: IntegratorOptions(**kw), match))
    for args, match in (((NAN,), "dt must"), ((0.0,), "dt must"), ((INF,), "dt must"),
                        ((1.0, None, 0), "substeps"), ((1.0, None, NAN), "substeps"),
                        ((1.0, "idas"), "options must be")):
        cases.append((f"Simulator {args}", lambda a=args: Simulator(c().dae, *a), match))
    cases.append(("Simulator model=None", lambda: Simulator(None, 1.0), "model must"))
    for grid in (NAN, [1.0, NAN], [2.0, 1.0], -1.0, []):
        cases.append((f"make_integrator grid={grid}",
                      lambda g=grid: make_integrator(c().dae, g), "grid must be"))
    for kw, match in (({"n_p": 0}, "n_p"), ({"n_s": 13}, "n_s"), ({"n_n": NAN}, "n_n"),
                      ({"n_r": 2.0}, "n_r"), ({"solid": "gel"}, "solid")):
        cases.append((f"P2DDiscretization {kw}", lambda kw=kw: P2DDiscretization(**kw), match))
    for kw, match in (({"name": "a b"}, "name must be an identifier"),
                      ({"params": {"c0": 1.0}}, "params must be P2DParameters")):
        cases.append((f"P2DCell {kw}", lambda kw=kw: P2DCell(**kw), match))
    cases += [
        ("rest_state nan", lambda: c().rest_state(NAN, 0.5), "theta_p must be in"),
        ("initial_state inf", lambda: c().initial_state(INF), "soc must be in"),
        ("profiles sizes", lambda: c().profiles([1.0, 2.0], [3.0]), "nx = 69"),
        ("profiles nan u", lambda: c().profiles(*c().initial_state(50.0), u=NAN), "finite"),
    ]
    return cases


HOSTILE_API = _hostile_api_cases()


@pytest.mark.parametrize(("label", "call", "match"), HOSTILE_API, ids=[h[0] for h in HOSTILE_API])
def test_hostile_api_argument_is_named_before_any_computation(label, call, match, inject):
    log = inject(lambda n, span: False)
    with pytest.raises((ValueError, TypeError), match=match) as info:
        call()
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 300  # one line
    assert ".cpp" not in msg and "Error in Function" not in msg  # not from CasADi internals
    assert log == []  # rejected before any integration


PARAMETER_FIELDS = [n for n in P2DParameters.__dataclass_fields__ if n != "functions"]


@pytest.mark.parametrize("name", PARAMETER_FIELDS)
def test_every_parameter_rejects_nan_inf_and_out_of_range(name):
    from lionmpc.models.p2d.parameters import INTEGER_FIELDS, OPTIONAL_FIELDS, PARAMETER_RANGES

    lo, hi, _, _, _ = PARAMETER_RANGES[name]
    if name in INTEGER_FIELDS:  # a count: any non-integer is a type error
        for bad in (NAN, INF, 1.5, 2.0, True):
            with pytest.raises(TypeError, match=rf"P2DParameters\.{name} must be an integer"):
                P2DParameters(**{name: bad})
        bads: tuple[float, ...] = (int(lo) - 1, int(hi) * 10 + 1)
    else:
        bads = (NAN, INF, -INF, lo - abs(lo) - 1.0, hi * 10 + 1.0)
        with pytest.raises(TypeError, match=rf"P2DParameters\.{name} must be a real number"):
            P2DParameters(**{name: "1"})
    for bad in bads:
        with pytest.raises(ValueError, match=rf"P2DParameters\.{name} must be in .*got") as info:
            P2DParameters(**{name: bad})
        assert "\n" not in str(info.value)
    # Table AIII lies inside every range (an optional quantity it does not give is None)
    value = getattr(P2DParameters(), name)
    assert (value is None and name in OPTIONAL_FIELDS) or lo <= value <= hi
