"""The protocols: CC, CV, CC-CV and piecewise-constant current profiles.

Every argument is checked before any computation, with an error naming it, its
value and the allowed range. The allowed ranges (decisions, for the Table AIII cell
and any other :class:`P2DParameters`):

* currents ``|I_app| <= 100 C`` (:data:`C_RATE_LIMIT` times
  :attr:`P2DParameters.one_c_current`, 2084 A/m^2 for Table AIII): the whole
  capacity in 36 s; beyond that the model has long left its validity (electrolyte
  depletion within a fraction of a second) and nothing physical is learnt;
* voltages (``v_max``, ``v_min``, the CV voltage) inside the open-circuit voltage
  range of the cell's lithium inventory, ``v_min < v_max``;
* ``0 < t_max <= 1e7`` s (:data:`T_MAX_LIMIT`, 116 days), ``dt_out >= 1e-3`` s
  (:data:`DT_OUT_MIN`);
* at most ``max_points`` output points (default :data:`MAX_POINTS`, ~1 kB each: the
  cap keeps a run's memory near 200 MB), counted from ``t_max / dt_out`` before the
  run starts.

Sign convention: ``I_app > 0`` [A/m^2] **charges** the cell.

Interrupts: each protocol checks an :class:`~lionmpc.runtime.InterruptGuard` (the one
given, or its own) before every IDAS call. On SIGINT / SIGTERM it stops there and
raises :class:`~lionmpc.runtime.RunInterrupted` whose ``partial`` is the
:class:`P2DSolution` so far, with the reason ``"interrupted by SIGINT"``.
"""

from __future__ import annotations

import contextlib
import math
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np

from lionmpc._validation import check_range
from lionmpc.models.dae import ConsistencyError, DAEModel
from lionmpc.models.p2d.model import P2DCell
from lionmpc.models.p2d.simulate.engine import DT_CHECK, RunContext, run_segment
from lionmpc.models.p2d.simulate.events import (
    REASON_END,
    REASON_INTERRUPTED,
    REASON_T_MAX,
    REASON_V_MAX,
    REASON_WORK,
    domain_events,
    i_cut_event,
    voltage_events,
)
from lionmpc.models.p2d.simulate.solution import P2DSolution, Recorder
from lionmpc.models.simulator import IntegratorOptions
from lionmpc.runtime import InterruptGuard, RunInterrupted

#: Integrator settings of the protocols: IDAS, tolerances 1e-5 on the O(1) scaled
#: unknowns. Against tolerances of 1e-10 (N = 3, n_r = 10): 3C charge max |dV| 5 uV,
#: |d eta_plating| 4 uV, cut-off time to 1 ms; 1C discharge 14 uV; well below the
#: 0.5 mV spatial error, and ~25 % faster than 1e-6.
DEFAULT_OPTIONS = IntegratorOptions(
    abstol=1e-5, reltol=1e-5, max_num_steps=50000,
    extra={"disable_internal_warnings": True, "show_eval_warnings": False},
)

#: Largest current magnitude, in multiples of the cell's 1C current density.
C_RATE_LIMIT = 100.0
#: Longest simulated time [s] (116 days).
T_MAX_LIMIT = 1e7
#: Shortest output interval [s].
DT_OUT_MIN = 1e-3
#: Default cap on the number of output points of one run.
MAX_POINTS = 200_000
#: Bounds of ``max_points`` and ``chunk``.
MAX_POINTS_RANGE = (10, 10_000_000)
CHUNK_RANGE = (1, 1024)


# ----- argument checks -----------------------------------------------------------------------
def _real(name: str, value: Any) -> float:
    """``float(value)`` for a real number (not a bool), else ``ValueError`` naming it."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real | np.floating
                                                 | np.integer):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    return float(value)


def _integer(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    if not lo <= int(value) <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def _check_cell(cell: Any) -> P2DCell:
    if not isinstance(cell, P2DCell):
        raise TypeError(f"cell must be a P2DCell, got {type(cell).__name__}")
    return cell


def _check_current(cell: P2DCell, name: str, value: Any) -> float:
    i_max = C_RATE_LIMIT * cell.params.one_c_current
    return check_range(name, _real(name, value), -i_max, i_max,
                       unit=f"A.m-2 (|I| <= {C_RATE_LIMIT:g}C of this cell)")


def _check_voltage(cell: P2DCell, name: str, v: Any) -> float | None:
    if v is None:
        return None
    lo, hi = cell.params.ocv_limits
    return check_range(name, _real(name, v), lo, hi, lo_open=True, hi_open=True,
                       unit="V (the open-circuit voltage range of the cell)")


def _check_window(v_max: float | None, v_min: float | None) -> None:
    if v_max is not None and v_min is not None and not v_min < v_max:
        raise ValueError(f"v_min ({v_min:g} V) must be below v_max ({v_max:g} V)")


def _check_times(t_max: Any, dt_out: Any) -> tuple[float, float]:
    t = check_range("t_max", _real("t_max", t_max), 0.0, T_MAX_LIMIT, lo_open=True, unit="s")
    d = check_range("dt_out", _real("dt_out", dt_out), DT_OUT_MIN, T_MAX_LIMIT, unit="s")
    return t, d


def _check_i_cut(cell: P2DCell, i_cut: Any) -> float:
    i_max = C_RATE_LIMIT * cell.params.one_c_current
    return check_range("i_cut", _real("i_cut", i_cut), 0.0, i_max, lo_open=True,
                       unit="A.m-2")


def _check_work(durations: Sequence[float], dt_out: float, max_points: Any, chunk: Any,
                n_segments_max: int | None = None) -> tuple[int, int]:
    """Output-point cap (checked now, before the run) and the IDAS call budget."""
    mp = _integer("max_points", max_points, *MAX_POINTS_RANGE)
    _integer("chunk", chunk, *CHUNK_RANGE)
    points = sum(math.ceil(d / dt_out - 1e-9) for d in durations) + len(durations) + 2
    if points > mp:
        raise ValueError(
            f"the run would write {points:.3g} output points (t_max / dt_out), more than "
            f"max_points = {mp}: raise dt_out ({dt_out:g} s), shorten t_max or raise "
            f"max_points (at most {MAX_POINTS_RANGE[1]})")
    steps = sum(math.ceil(d / min(dt_out, DT_CHECK) - 1e-9) for d in durations)
    # every event step costs at most one call when all goes well; failures and event
    # location cost a few more (bounded per failure): 4x and a fixed reserve
    return mp, 4 * steps + 2000 * (n_segments_max or len(durations))


def _check_options(options: Any) -> IntegratorOptions:
    if options is None:
        return DEFAULT_OPTIONS
    if not isinstance(options, IntegratorOptions):
        raise TypeError(f"options must be IntegratorOptions, got {type(options).__name__}")
    if options.method != "idas":
        raise ValueError(f"options.method must be 'idas' for the P2D protocols, got "
                         f"{options.method!r}")
    return options


def _start(
    cell: P2DCell, soc0: Any, x0: Any, z0: Any,
) -> tuple[np.ndarray, np.ndarray]:
    if x0 is not None:
        x = np.asarray(x0, dtype=float).ravel()
        if x.size != cell.dae.nx:
            raise ValueError(f"x0 has {x.size} entries, the cell has nx = {cell.dae.nx}")
        if not np.all(np.isfinite(x)):
            raise ValueError("x0 must be finite, got non-finite entries")
        if z0 is None:
            z = cell.rest_state(0.5, 0.5)[1]
        else:
            z = np.asarray(z0, dtype=float).ravel()[: cell.layout.nz]
            if z.size != cell.layout.nz or not np.all(np.isfinite(z)):
                raise ValueError(f"z0 must have nz = {cell.layout.nz} finite entries")
        return x, z
    if soc0 is None:
        raise ValueError("give soc0 [%] or an initial state x0 (and z0)")
    check_range("soc0", _real("soc0", soc0), 0.0, 100.0, unit="%")
    return cell.initial_state(float(soc0))


def _guard(guard: InterruptGuard | None) -> contextlib.AbstractContextManager[InterruptGuard]:
    if guard is None:
        return InterruptGuard()
    if not isinstance(guard, InterruptGuard):
        raise TypeError(f"guard must be an InterruptGuard, got {type(guard).__name__}")
    return contextlib.nullcontext(guard)


def _finish(rec: Recorder, reason: str, protocol: str, t: float) -> P2DSolution:
    """The solution; an interrupted run raises :class:`RunInterrupted` carrying it."""
    rec.events.append((t, reason))
    sol = rec.solution(reason, protocol)
    if reason.startswith(REASON_INTERRUPTED):
        sig = reason[len(REASON_INTERRUPTED):].strip()
        raise RunInterrupted(sig, f"{protocol}: {reason} at t = {t:.1f} s", partial=sol)
    return sol


def _record_initial(
    dae: DAEModel, x: np.ndarray, z: np.ndarray, u: float, rec: Recorder,
) -> np.ndarray:
    """Record the t = 0 point, consistent with the first input (if possible)."""
    uu = np.array([u])
    with contextlib.suppress(ConsistencyError):
        z = dae.consistent_algebraic(x, uu, z)
    y = np.asarray(dae.output_function(x, z, uu)).ravel()
    rec.add(np.array([0.0]), y[None, :], x[None, :], z[None, :])
    return z


# ----- protocols ---------------------------------------------------------------------------------
def simulate_profile(
    cell: P2DCell, durations: Sequence[float], currents: Sequence[float],
    soc0: float | None = None, *, x0: Any = None, z0: Any = None,
    v_max: float | None = None, v_min: float | None = None, dt_out: float = 10.0,
    options: IntegratorOptions | None = None, chunk: int = 64,
    max_points: int = MAX_POINTS, guard: InterruptGuard | None = None,
) -> P2DSolution:
    """Piecewise-constant current: ``currents[i]`` [A/m^2] for ``durations[i]`` [s].

    Stops early at ``v_max`` / ``v_min`` [V] or on leaving the model's domain; else
    the reason is ``"end of profile"``. Start from a rested cell at ``soc0`` [%] or
    from a given state ``(x0, z0)``. ``max_points`` caps the output points (checked
    before the run), ``guard`` is the interrupt guard to check (default: an own one).
    """
    return _profile(cell, durations, currents, soc0, x0=x0, z0=z0, v_max=v_max,
                    v_min=v_min, dt_out=dt_out, options=options, chunk=chunk,
                    max_points=max_points, guard=guard, protocol="profile")


def _profile(
    cell: P2DCell, durations: Sequence[float], currents: Sequence[float],
    soc0: Any, *, x0: Any, z0: Any, v_max: Any, v_min: Any, dt_out: Any,
    options: Any, chunk: Any, max_points: Any, guard: Any, protocol: str,
    t_max: Any = None,
) -> P2DSolution:
    _check_cell(cell)
    try:
        n = len(durations)
        m = len(currents)
    except TypeError:
        raise ValueError("durations and currents must be sequences of numbers") from None
    if n != m or n == 0:
        raise ValueError(f"durations and currents must be non-empty and of equal length, "
                         f"got {n} and {m}")
    dts = [check_range(f"durations[{i}]", _real(f"durations[{i}]", d), 0.0, T_MAX_LIMIT,
                       lo_open=True, unit="s") for i, d in enumerate(durations)]
    if sum(dts) > T_MAX_LIMIT:
        raise ValueError(f"the durations add up to {sum(dts):.4g} s, more than "
                         f"{T_MAX_LIMIT:g} s")
    cur = [_check_current(cell, f"currents[{i}]", c) for i, c in enumerate(currents)]
    if t_max is None:
        dt_out = check_range("dt_out", _real("dt_out", dt_out), DT_OUT_MIN, T_MAX_LIMIT,
                             unit="s")
    v_max = _check_voltage(cell, "v_max", v_max)
    v_min = _check_voltage(cell, "v_min", v_min)
    _check_window(v_max, v_min)
    options = _check_options(options)
    _, max_calls = _check_work(dts, dt_out, max_points, chunk)
    x, z = _start(cell, soc0, x0, z0)
    rec = Recorder(cell)
    dae = cell.dae
    with _guard(guard) as g:
        ctx = RunContext(cell, options, rec, int(chunk), g, max_calls)
        z = _record_initial(dae, x, z, cur[0], rec)
        events = domain_events() + voltage_events(v_max, v_min)
        t = 0.0
        for d, c in zip(dts, cur, strict=True):
            x, z, t, reason = run_segment(ctx, dae, c, x, z, t, d, dt_out, events)
            if reason is not None:
                return _finish(rec, reason, protocol, t)
            rec.events.append((t, "segment end"))
        rec.events.pop()
        return _finish(rec, REASON_END if t_max is None else REASON_T_MAX, protocol, t)


def simulate_cc(
    cell: P2DCell, I_app: float, soc0: float | None = None, *, x0: Any = None,
    z0: Any = None, v_max: float | None = None, v_min: float | None = None,
    t_max: float = 3600.0, dt_out: float = 10.0, options: IntegratorOptions | None = None,
    chunk: int = 64, max_points: int = MAX_POINTS, guard: InterruptGuard | None = None,
) -> P2DSolution:
    """Constant current ``I_app`` [A/m^2] (positive charges) until a cut-off or ``t_max``.

    Args:
        cell: the cell.
        I_app: applied current density [A/m^2], ``|I_app| <= 100C``.
        soc0: initial SOC of a rested cell [%] (or give ``x0``, ``z0``).
        v_max, v_min: voltage cut-offs [V] (inside the cell's OCV range, v_min < v_max).
        t_max: time limit [s], in (0, 1e7].
        dt_out: output interval [s], >= 1e-3.
        options: integrator options (default :data:`DEFAULT_OPTIONS`).
        chunk: event steps per IDAS call (1..1024).
        max_points: cap on the output points (checked before the run).
        guard: interrupt guard to check (default: an own one).
    """
    _check_cell(cell)
    t_max, dt_out = _check_times(t_max, dt_out)
    I_app = _check_current(cell, "I_app", I_app)
    return _profile(cell, [t_max], [I_app], soc0, x0=x0, z0=z0, v_max=v_max, v_min=v_min,
                    dt_out=dt_out, options=options, chunk=chunk, max_points=max_points,
                    guard=guard, protocol="cc", t_max=t_max)


def simulate_cv(
    cell: P2DCell, V: float, soc0: float | None = None, *, x0: Any = None, z0: Any = None,
    i_cut: float | None = None, t_max: float = 3600.0, dt_out: float = 10.0,
    options: IntegratorOptions | None = None, chunk: int = 64,
    max_points: int = MAX_POINTS, guard: InterruptGuard | None = None,
) -> P2DSolution:
    """Constant voltage ``V`` [V] until ``|I_app| <= i_cut`` [A/m^2] or ``t_max`` [s]
    (arguments as in :func:`simulate_cc`)."""
    _check_cell(cell)
    t_max, dt_out = _check_times(t_max, dt_out)
    V = _check_voltage(cell, "V", V)
    if i_cut is not None:
        i_cut = _check_i_cut(cell, i_cut)
    options = _check_options(options)
    _, max_calls = _check_work([t_max], dt_out, max_points, chunk)
    x, z = _start(cell, soc0, x0, z0)
    rec = Recorder(cell)
    dae = cell.dae_cv
    zc = cell.z_for_cv(z, 0.0)
    try:
        zc = dae.consistent_algebraic(x, np.array([V]), zc)
    except ConsistencyError as err:
        y = np.asarray(cell.dae.output_function(x, z, 0.0)).ravel()
        rec.add(np.array([0.0]), y[None, :], x[None, :], z[None, :])
        return _finish(rec, f"domain: no consistent state at V = {V} V ({err})", "cv", 0.0)
    y = np.asarray(dae.output_function(x, zc, V)).ravel()
    rec.add(np.array([0.0]), y[None, :], x[None, :], zc[None, :])
    events = domain_events() + ([i_cut_event(i_cut)] if i_cut is not None else [])
    with _guard(guard) as g:
        ctx = RunContext(cell, options, rec, int(chunk), g, max_calls)
        x, zc, t, reason = run_segment(ctx, dae, V, x, zc, 0.0, t_max, dt_out, events)
        return _finish(rec, reason or REASON_T_MAX, "cv", t)


def simulate_cccv(
    cell: P2DCell, I_app: float, v_max: float | None = None, soc0: float | None = None, *,
    x0: Any = None, z0: Any = None, i_cut: float = 1.0, t_max: float = 7200.0,
    dt_out: float = 10.0, options: IntegratorOptions | None = None, chunk: int = 64,
    max_points: int = MAX_POINTS, guard: InterruptGuard | None = None,
) -> P2DSolution:
    """CC-CV charge: ``I_app`` [A/m^2] > 0 until ``v_max`` [V], then CV at ``v_max`` until
    the current falls to ``i_cut`` [A/m^2], or ``t_max`` [s] in total (arguments as in
    :func:`simulate_cc`; ``0 < i_cut < I_app``; ``v_max`` defaults to the cell's upper
    cut-off ``P2DParameters.v_max``)."""
    _check_cell(cell)
    if v_max is None:
        v_max = cell.params.v_max
    t_max, dt_out = _check_times(t_max, dt_out)
    I_app = _check_current(cell, "I_app", I_app)
    if not I_app > 0:
        raise ValueError(f"I_app must be > 0 A.m-2 (CC-CV charges), got {I_app!r}")
    i_cut = _check_i_cut(cell, i_cut)
    if i_cut >= I_app:
        raise ValueError(f"i_cut must be below the CC current I_app = {I_app:g} A.m-2, "
                         f"got {i_cut:g}")
    v_max = _check_voltage(cell, "v_max", v_max)
    options = _check_options(options)
    _, max_calls = _check_work([t_max], dt_out, max_points, chunk, n_segments_max=2)
    max_calls *= 2  # the CV phase may last up to t_max as well
    x, z = _start(cell, soc0, x0, z0)
    rec = Recorder(cell)
    with _guard(guard) as g:
        ctx = RunContext(cell, options, rec, int(chunk), g, max_calls)
        z = _record_initial(cell.dae, x, z, I_app, rec)
        events = domain_events() + voltage_events(v_max, None)
        x, z, t, reason = run_segment(ctx, cell.dae, I_app, x, z, 0.0, t_max, dt_out,
                                      events)
        if reason != REASON_V_MAX:
            return _finish(rec, reason or REASON_T_MAX, "cccv", t)
        rec.events.append((t, REASON_V_MAX))
        i_now = float(rec.y[-1][cell.dae.output_index("I_app")])
        zc = cell.z_for_cv(z, i_now)
        if t == 0.0 and len(rec.t) == 1:
            # v_max is exceeded as soon as the CC current flows: the charge starts in
            # CV, and its t = 0 point is the CV state, not the never-applied CC one
            with contextlib.suppress(ConsistencyError):
                zc = cell.dae_cv.consistent_algebraic(x, np.array([v_max]), zc)
                y = np.asarray(cell.dae_cv.output_function(x, zc, v_max)).ravel()
                rec.t.clear(), rec.y.clear(), rec.x.clear(), rec.z.clear()
                rec.add(np.array([0.0]), y[None, :], x[None, :], zc[None, :])
        ev_cv = [*domain_events(), i_cut_event(i_cut)]
        reason = None
        if t_max - t > 1e-9:
            x, zc, t, reason = run_segment(ctx, cell.dae_cv, v_max, x, zc, t, t_max - t,
                                           dt_out, ev_cv)
        return _finish(rec, reason or REASON_T_MAX, "cccv", t)


__all__ = [
    "C_RATE_LIMIT",
    "DEFAULT_OPTIONS",
    "DT_OUT_MIN",
    "MAX_POINTS",
    "REASON_WORK",
    "T_MAX_LIMIT",
    "simulate_cc",
    "simulate_cccv",
    "simulate_cv",
    "simulate_profile",
]
