"""A constant-current P2D protocol on the compiled Radau IIA stepper (opt-in, fast).

:func:`compiled_cc` is :func:`lionmpc.models.p2d.simulate_cc` (same arguments, same
:class:`~lionmpc.models.p2d.simulate.solution.P2DSolution`, same events: the voltage
cut-offs and the model's domain limits) on adaptive steps of the compiled
simplified-Newton Radau IIA method (:class:`~lionmpc.codegen.plant.RadauStepper`,
RADAU5's step-size control with the tolerances of :class:`~lionmpc.codegen.plant.
RadauSettings`). Output points every ``dt_out`` come from the steps' collocation
polynomials (order 3; their ``z`` is interpolated, not re-solved); an event crossing is
located on the polynomial and the state there recomputed by one more compiled step
from the start of its step (so the stop state is a Radau solution, consistent to the
Newton tolerance).

When a step fails (the step length falls below 1e-6 s, Newton does not converge) the
rest of the run is done by IDAS (:func:`~lionmpc.models.p2d.simulate_cc` with the
protocols' default options) from the last accepted state: the data so far is kept, the
reason is in ``solution.events`` (``"compiled Radau failed: ..."``) and the
``lionmpc.codegen`` log, and ``solution.stats["fallbacks"]`` is 1.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.codegen.cache import CompileError
from lionmpc.codegen.integrators import function_cache
from lionmpc.codegen.plant import (
    H_MIN,
    RadauSettings,
    RadauStepper,
    Step,
    p2d_pivot_point,
)
from lionmpc.models.p2d.model import P2DCell
from lionmpc.models.p2d.simulate import simulate_cc
from lionmpc.models.p2d.simulate.events import (
    REASON_T_MAX,
    IllinoisBracket,
    domain_events,
    first_fired,
    voltage_events,
)
from lionmpc.models.p2d.simulate.integrators import _OutputsMap
from lionmpc.models.p2d.simulate.protocols import (
    MAX_POINTS,
    _check_cell,
    _check_current,
    _check_times,
    _record_initial,
    _start,
)
from lionmpc.models.p2d.simulate.solution import P2DSolution, Recorder

LOG = logging.getLogger("lionmpc.codegen")
#: First step after the start (a current step from rest has a fast transient) [s].
H_FIRST = 1.0
#: Most recomputed steps to locate an event crossing.
LOCATE_STEPS = 8
#: Most step attempts of one run (a work limit: ~100 are needed for a full charge).
MAX_ATTEMPTS = 20000


def radau_stepper(cell: P2DCell, settings: RadauSettings | None = None) -> RadauStepper:
    """The compiled stepper of ``cell`` (built and compiled once per cell and settings;
    kept on the cell like the protocols' integrators)."""
    settings = settings or RadauSettings()
    key = ("radau_stepper", cell.dae.name, repr(settings))
    st = cell._cache.get(key)
    if st is None:
        base_key = ("radau_stepper", cell.dae.name, settings.iterations, settings.compiler,
                    settings.cache_dir)
        base = cell._cache.get(base_key)
        if base is None:
            base = RadauStepper(cell.dae, p2d_pivot_point(cell), settings)
            cell._cache[base_key] = base
        st = base.retuned(settings)
        cell._cache[key] = st
    return st


def _compiled_outputs(cell: P2DCell, settings: RadauSettings
                      ) -> tuple[ca.Function, dict[int, _OutputsMap]]:
    """The model's output function compiled through the cache (as it is without a
    compiler) and a dict for its buffered maps, kept on the cell."""
    key = ("radau_outputs", cell.dae.name, settings.compiler, settings.cache_dir)
    entry = cell._cache.get(key)
    if entry is None:
        f = cell.dae.output_function
        try:
            f = function_cache(settings.cache_dir, settings.compiler).compile(f, ())
        except CompileError as err:
            LOG.warning("%s: output function runs uncompiled (%s)", cell.dae.name, err)
        entry = cell._cache[key] = (f, {})
    return entry


class _Run:
    """Output grid, events and recording of one run."""

    def __init__(self, cell: P2DCell, I_app: float, events: list, dt_out: float,
                 rec: Recorder, settings: RadauSettings) -> None:
        self.cell = cell
        self.output_function, self._maps = _compiled_outputs(cell, settings)
        self.dae = cell.dae
        self.uu = np.array([float(I_app)])
        self.events = events
        self.names = self.dae.output_names
        self.dt_out = dt_out
        self.rec = rec
        self.nx = self.dae.nx

    def outputs(self, W: np.ndarray) -> np.ndarray:
        """Outputs ``Y (len(W), ny)`` at the states ``W (k, n)`` (the output function
        compiled through the cache, mapped and buffered; cached on the cell)."""
        k = len(W)
        f = self._maps.get(k)
        if f is None:
            f = self._maps[k] = _OutputsMap(self.output_function.map(k))
        return f(W[:, :self.nx].T, W[:, self.nx:].T, float(self.uu[0])).T

    def g(self, Y: np.ndarray) -> np.ndarray:
        """Event values ``(n_events, len(Y))``."""
        yd = {n: Y[:, i] for i, n in enumerate(self.names)}
        return np.array([np.asarray(ev[1](yd), dtype=float).ravel() for ev in self.events]
                        ).reshape(len(self.events), -1)

    def record(self, t: np.ndarray, W: np.ndarray, Y: np.ndarray) -> None:
        if len(t):
            self.rec.add(t, Y, W[:, :self.nx], W[:, self.nx:])

    def grid(self, t0: float, t1: float) -> np.ndarray:
        """Output times in ``(t0, t1]``."""
        k0 = math.floor(t0 / self.dt_out + 1e-9) + 1
        k1 = math.floor(t1 / self.dt_out + 1e-9)
        return self.dt_out * np.arange(k0, k1 + 1)


def _locate(run: _Run, stepper: RadauStepper, step: Step, which: list[int],
            last: Step | None) -> Step:
    """The crossing of the events ``which`` inside ``step`` (negative at its start, one
    >= 0 at its end): the Illinois method on the collocation polynomial gives the first
    fraction, then regula falsi on steps recomputed from the step's start (at most
    :data:`LOCATE_STEPS`). Returns the step that ends on the crossing (on the fired
    side, within the event tolerance when the search converged)."""
    tol = float(min(run.events[i][2] for i in which))

    def G_poly(s: float) -> float:
        return float(np.max(run.g(run.outputs(step.at([step.t0 + s * step.h])))[which, 0]))

    def G_end(st: Step) -> float:
        return float(np.max(run.g(run.outputs(st.end[None, :]))[which, 0]))

    br = IllinoisBracket(0.0, 1.0, G_poly(0.0), G_end(step))
    s = 1.0
    for _ in range(40):  # on the polynomial: cheap
        s = br.point()
        Gm = G_poly(s)
        if abs(Gm) <= 0.1 * tol:
            break
        br.update(s, Gm)
    best, br = step, IllinoisBracket(0.0, 1.0, G_poly(0.0), G_end(step))
    for _ in range(LOCATE_STEPS):  # Illinois on recomputed steps
        st, _, _ = stepper.try_step(step.w0, run.uu, step.t0, s * step.h, last)
        if st is None:  # Newton failed on a shorter step than one that converged
            break
        Gm = G_end(st)
        if Gm >= 0:
            best = st
            if Gm <= tol:
                break
        br.update(s, Gm)
        s = br.point()
    return best


def compiled_cc(
    cell: P2DCell, I_app: float, soc0: float | None = None, *, x0: Any = None,
    z0: Any = None, v_max: float | None = None, v_min: float | None = None,
    t_max: float = 3600.0, dt_out: float = 10.0, settings: RadauSettings | None = None,
) -> P2DSolution:
    """Constant current ``I_app`` [A/m^2] (positive charges) until a cut-off or
    ``t_max`` [s], on the compiled Radau IIA stepper (arguments and result as
    :func:`lionmpc.models.p2d.simulate_cc`; ``settings``: :class:`RadauSettings`).
    Unlike :func:`~lionmpc.models.p2d.simulate_cc` there is no interrupt guard (a run
    takes milliseconds) and the output points are capped at
    :data:`~lionmpc.models.p2d.simulate.protocols.MAX_POINTS` by ``t_max / dt_out``.
    The first call for a cell compiles its stepper (about 0.23 M instructions of C,
    minutes of ``gcc``; then loaded from the disk cache in any process)."""
    _check_cell(cell)
    t_max, dt_out = _check_times(t_max, dt_out)
    I_app = _check_current(cell, "I_app", I_app)
    if v_max is not None and v_min is not None and not v_min < v_max:
        raise ValueError(f"v_min must be below v_max, got v_min = {v_min!r}, "
                         f"v_max = {v_max!r}")
    if t_max / dt_out > MAX_POINTS:
        raise ValueError(f"t_max / dt_out = {t_max / dt_out:.0f} output points, more than "
                         f"{MAX_POINTS}: raise dt_out")
    stepper = radau_stepper(cell, settings)
    x, z = _start(cell, soc0, x0, z0)
    rec = Recorder(cell)
    z = _record_initial(cell.dae, x, z, I_app, rec)
    events = domain_events() + voltage_events(v_max, v_min)
    run = _Run(cell, I_app, events, dt_out, rec, stepper.settings)
    calls0, rej0 = stepper.stats.calls, stepper.stats.rejected
    w = np.concatenate([x, z])
    t, h, last = 0.0, min(H_FIRST, t_max), None
    reason = None
    g0 = run.g(run.outputs(w[None, :]))[:, 0]
    fired0 = [int(i) for i in np.flatnonzero(g0 >= 0)]
    if fired0:
        reason = events[first_fired(events, fired0)][0]
    for _ in range(MAX_ATTEMPTS):
        if reason is not None or t >= t_max - 1e-9:
            break
        h_try = min(h, t_max - t)
        step, h_new, why = stepper.try_step(w, run.uu, t, h_try, last)
        if step is None:
            if h_new < H_MIN:
                return _fallback(cell, run, I_app, w, t, t_max, v_max, v_min, dt_out, why,
                                 stepper, calls0, rej0)
            h = h_new
            continue
        W_end = step.end[None, :]
        Y_end = run.outputs(W_end)
        G = run.g(Y_end)[:, 0]
        fired = [int(i) for i in np.flatnonzero(G >= 0)]
        if fired:
            step = _locate(run, stepper, step, fired, last)
            W_end = step.end[None, :]
            Y_end = run.outputs(W_end)
            G = run.g(Y_end)[:, 0]
            tols = np.array([ev[2] for ev in events])
            on = [int(i) for i in np.flatnonzero(-tols <= G)]
            reason = events[first_fired(events, on or fired)][0]
        t_end = step.t0 + step.h
        tg = run.grid(step.t0, t_end)
        inner = tg[tg < t_end - 1e-9 * max(1.0, t_end)]
        if len(inner):
            Wd = step.at(inner)
            run.record(inner, Wd, run.outputs(Wd))
        if reason is not None or (len(tg) and abs(tg[-1] - t_end) <= 1e-9 * max(1.0, t_end)):
            run.record(np.array([t_end]), W_end, Y_end)
        w, t, last = step.end, t_end, step
        h = h_new if h_try >= h or reason else max(h, h_new)
    else:
        reason = f"work limit: {MAX_ATTEMPTS} Radau step attempts"
    if reason is None:
        reason = REASON_T_MAX
        if not rec.t or abs(rec.t[-1] - t) > 1e-9 * max(1.0, t):
            run.record(np.array([t]), w[None, :], run.outputs(w[None, :]))
    return _solution(rec, reason, t, stepper, calls0, rej0, fallbacks=0)


def _solution(rec: Recorder, reason: str, t: float, stepper: RadauStepper, calls0: int,
              rej0: int, fallbacks: int) -> P2DSolution:
    rec.events.append((t, reason))
    rec.calls = stepper.stats.calls - calls0
    rec.failures = stepper.stats.rejected - rej0
    sol = rec.solution(reason, "cc")
    sol.stats["fallbacks"] = fallbacks
    return sol


def _fallback(cell: P2DCell, run: _Run, I_app: float, w: np.ndarray, t: float,
              t_max: float, v_max: float | None, v_min: float | None, dt_out: float,
              why: str, stepper: RadauStepper, calls0: int, rej0: int) -> P2DSolution:
    """The rest of the run by IDAS from the last accepted state (data kept)."""
    note = f"compiled Radau failed at t = {t:.6g} s ({why}): IDAS for the rest"
    LOG.warning("%s: %s", cell.dae.name, note)
    run.rec.events.append((t, note))
    nx = cell.dae.nx
    rest = simulate_cc(cell, I_app, x0=w[:nx], z0=w[nx:], v_max=v_max, v_min=v_min,
                       t_max=t_max - t, dt_out=dt_out)
    Y = np.column_stack([rest.outputs[n] for n in run.names])
    keep = rest.t > 1e-12
    run.rec.add(t + rest.t[keep], Y[keep], rest.x[keep], rest.z[keep])
    sol = _solution(run.rec, rest.reason, t + float(rest.t[-1]), stepper, calls0, rej0,
                    fallbacks=1)
    sol.stats["idas_calls"] = rest.stats.get("integrator_calls", 0)
    return sol
