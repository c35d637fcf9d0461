"""Running an experiment (a sequence of :class:`ExperimentStep`) on a P2D cell.

Each step is one constant-input segment of the protocols' engine
(:func:`~lionmpc.models.p2d.simulate.engine.run_segment`): a current step (and a rest)
on the current-controlled DAE, a Hold step on the voltage-controlled DAE
(:attr:`P2DCell.dae_cv`), with the domain events and the step's terminations checked at
least every 10 s of simulated time and located inside their step. Output points are
every ``dt_out`` from each step's start, plus every step's first point and its end.

Semantics (decisions; PyBaMM's where it has one):

* a step ends at its duration or at its first termination met, and the next starts
  from its end state (the algebraic states re-initialized for the new input);
* a step whose termination is already met at its start (evaluated with the step's own
  input applied, e.g. the voltage jump of a charge current) is **skipped**, as PyBaMM
  does; it is recorded (``outcome`` ``"skipped: ..."``) and writes no rows;
* the whole experiment **stops**, with the reason recorded and the data kept, when a
  step cannot start (no consistent state at its input, or outside the model's domain
  at its start), the model leaves its domain, a step given only ``until`` conditions
  reaches its default duration (PyBaMM: "Experiment is infeasible: default duration
  ... reached"; give it a ``for``), the work limit is hit, or on SIGINT / SIGTERM
  (:class:`~lionmpc.runtime.RunInterrupted` carrying the partial result);
* at a step boundary the CSV has two rows at the same time: the end of one step and
  the start of the next (their currents differ), told apart by the step index.

Every step is checked before any computation: currents ``|I| <= 100C``, voltages and
voltage terminations inside the cell's open-circuit range, current terminations in
``(0, 100C]``, the total duration (defaults included) at most 1e7 s and the output
points at most ``max_points``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lionmpc._validation import check_range
from lionmpc.models.dae import ConsistencyError
from lionmpc.models.p2d.model import P2DCell
from lionmpc.models.p2d.simulate.engine import RunContext, run_segment
from lionmpc.models.p2d.simulate.events import (
    REASON_END,
    REASON_INTERRUPTED,
    Event,
    domain_events,
    first_fired,
)
from lionmpc.models.p2d.simulate.experiment import ExperimentStep, parse_experiment
from lionmpc.models.p2d.simulate.protocols import (
    C_RATE_LIMIT,
    DT_OUT_MIN,
    MAX_POINTS,
    T_MAX_LIMIT,
    _check_cell,
    _check_options,
    _check_work,
    _guard,
    _real,
    _start,
)
from lionmpc.models.p2d.simulate.solution import P2DSolution, Recorder
from lionmpc.models.simulator import IntegratorOptions
from lionmpc.runtime import InterruptGuard, RunInterrupted

#: Stop reason when every step ran (or was skipped).
REASON_EXPERIMENT_END = "end of experiment"
#: Stop reason (prefix) when a step given only ``until`` reached its default duration.
REASON_DEFAULT_DURATION = "default duration reached"
#: Outcome of a step that ran for its whole duration.
OUTCOME_DURATION = "duration"
#: Step index of the initial-state row written when no step ran.
NO_STEP = -1


@dataclass
class ExperimentSolution(P2DSolution):
    """A :class:`P2DSolution` with the step of every row.

    Attributes:
        step_index: index of the step (in the list given) that produced each row;
            :data:`NO_STEP` (-1) for the initial state when no step ran at all.
        steps: per step, in order: ``index``, ``text``, ``kind``, ``value`` and
            ``unit`` (model units: A/m^2 or V), ``terminations``, ``duration_limit_s``,
            ``default_duration``, ``t_start_s``, ``t_end_s`` and ``outcome``
            (:data:`OUTCOME_DURATION`, ``"until ..."``, ``"skipped: ..."``, the stop
            reason of the step that stopped the experiment, or ``"not run"``).
        stopped_at_step: index of the step that stopped the experiment early, None if
            every step ran or was skipped.
    """

    step_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    steps: list[dict[str, Any]] = field(default_factory=list)
    stopped_at_step: int | None = None

    @property
    def finished(self) -> bool:
        """True if every step ran to its end or was skipped."""
        return self.stopped_at_step is None and self.complete

    def step_rows(self, index: int) -> np.ndarray:
        """Boolean mask of the rows of step ``index``."""
        return self.step_index == index

    def metadata(self) -> dict[str, Any]:
        meta = super().metadata()
        meta["experiment"] = {
            "finished": self.finished,
            "stopped_at_step": self.stopped_at_step,
            "n_steps": len(self.steps),
            "steps": self.steps,
        }
        return meta

    def to_frame(self) -> Any:
        """:meth:`P2DSolution.to_frame` with a ``"Step index"`` column after the time."""
        df = super().to_frame()
        df.insert(1, "Step index", self.step_index)
        return df


def _termination_events(step: ExperimentStep) -> list[Event]:
    """The step's terminations (resolved: V and A/m^2) as events ``(reason, g, tol)``."""
    events: list[Event] = []
    for term in step.terminations:
        if term.kind == "voltage":
            op = term.operator or (">" if step.value > 0 else "<")
            v = float(term.value)
            if op == ">":
                events.append((f"until V >= {v:g} V", lambda y, v=v: y["V"] - v, 1e-5))
            else:
                events.append((f"until V <= {v:g} V", lambda y, v=v: v - y["V"], 1e-5))
        else:
            c = float(term.value)
            events.append((f"until |I| <= {c:.6g} A/m2",
                           lambda y, c=c: c - np.abs(y["I_app"]), 1e-4))
    return events


def check_steps(params: Any, steps: Sequence[ExperimentStep]
                ) -> tuple[list[ExperimentStep], list[tuple[float, bool]]]:
    """Resolved steps (A/m^2, V) for the cell ``params`` and their ``(duration limit
    [s], is_default)``; every value is range-checked, the step named in the message:
    currents ``|I| <= 100C``, voltages inside the cell's open-circuit range, current
    terminations in ``(0, 100C]``, the total duration at most 1e7 s."""
    i_max = C_RATE_LIMIT * params.one_c_current
    lo, hi = params.ocv_limits
    ocv = "V (the open-circuit voltage range of the cell)"
    resolved, limits = [], []
    for i, step in enumerate(steps):
        if not isinstance(step, ExperimentStep):
            raise TypeError(f"experiment step {i} must be an ExperimentStep or a string, "
                            f"got {type(step).__name__}")
        name = f"experiment step {i} {step.text or step.kind!r}"
        r = step.resolve(params)
        if r.kind == "current":
            check_range(f"{name}: current", r.value, -i_max, i_max,
                        unit=f"A.m-2 (|I| <= {C_RATE_LIMIT:g}C of this cell)")
        elif r.kind == "voltage":
            check_range(f"{name}: voltage", r.value, lo, hi, lo_open=True, hi_open=True,
                        unit=ocv)
        for term in r.terminations:
            if term.kind == "voltage":
                check_range(f"{name}: termination voltage", term.value, lo, hi,
                            lo_open=True, hi_open=True, unit=ocv)
                if term.operator is None and r.value == 0:
                    raise ValueError(f"{name}: a zero current has no direction; give the "
                                     f"voltage termination an operator ('>' or '<')")
            else:
                check_range(f"{name}: termination current", term.value, 0.0, i_max,
                            lo_open=True, unit=f"A.m-2 (<= {C_RATE_LIMIT:g}C of this cell)")
        limit = step.duration_limit(params)
        check_range(f"{name}: duration", limit[0], 0.0, T_MAX_LIMIT, lo_open=True, unit="s")
        resolved.append(r)
        limits.append(limit)
    total = sum(d for d, _ in limits)
    if total > T_MAX_LIMIT:
        raise ValueError(f"the experiment's steps last up to {total:.4g} s (default "
                         f"durations included), more than {T_MAX_LIMIT:g} s")
    return resolved, limits


def output_points(limits: Sequence[tuple[float, bool]], dt_out: float) -> int:
    """Upper bound of the rows an experiment writes: per step ``ceil(duration /
    dt_out)`` plus its first row and its located end, plus one."""
    return sum(math.ceil(d / dt_out - 1e-9) + 2 for d, _ in limits) + 1


def simulate_experiment(
    cell: P2DCell, steps: Sequence[str | ExperimentStep], soc0: float | None = None, *,
    x0: Any = None, z0: Any = None, dt_out: float = 10.0,
    options: IntegratorOptions | None = None, chunk: int = 64,
    max_points: int = MAX_POINTS, guard: InterruptGuard | None = None,
    protocol: str = "experiment",
) -> ExperimentSolution:
    """Run the experiment ``steps`` (strings in PyBaMM's grammar or
    :class:`ExperimentStep`) on ``cell`` (semantics: the module docstring).

    Args:
        cell: the cell.
        steps: the steps, in order (at least one).
        soc0: initial SOC of a rested cell [%] (or give ``x0``, ``z0``).
        dt_out: output interval [s] within each step, >= 1e-3.
        options: integrator options (default: the protocols' accurate settings).
        chunk: event steps per IDAS call (1..1024).
        max_points: cap on the output points (checked before the run).
        guard: interrupt guard to check (default: an own one).
        protocol: the name recorded in the solution (``"experiment"`` or ``"profile"``).

    Returns:
        The :class:`ExperimentSolution`; its ``reason`` is :data:`REASON_EXPERIMENT_END`
        (``"end of profile"`` for ``protocol="profile"``) when every step ran.
    """
    _check_cell(cell)
    parsed = parse_experiment(steps)
    resolved, limits = check_steps(cell.params, parsed)
    dt_out = check_range("dt_out", _real("dt_out", dt_out), DT_OUT_MIN, T_MAX_LIMIT,
                         unit="s")
    options = _check_options(options)
    mp, max_calls = _check_work([d for d, _ in limits], dt_out, max_points, chunk)
    points = output_points(limits, dt_out)
    if points > mp:
        raise ValueError(
            f"the experiment would write up to {points} output points (its step durations "
            f"/ dt_out), more than max_points = {mp}: raise dt_out ({dt_out:g} s), give "
            f"the steps shorter durations or raise max_points")
    x, z = _start(cell, soc0, x0, z0)
    run = _Run(cell, resolved, limits, dt_out, protocol)
    with _guard(guard) as g:
        ctx = RunContext(cell, options, run.rec, int(chunk), g, max_calls)
        return run.execute(ctx, x, z)


class _Run:
    """The state of one experiment run: recorder, step records, row step indices."""

    def __init__(self, cell: P2DCell, steps: list[ExperimentStep],
                 limits: list[tuple[float, bool]], dt_out: float, protocol: str) -> None:
        self.cell = cell
        self.steps = steps
        self.limits = limits
        self.dt_out = dt_out
        self.protocol = protocol
        self.rec = Recorder(cell)
        self.index: list[int] = []
        self.records = [{
            "index": i, "text": s.text, "kind": s.kind, "value": float(s.value),
            "unit": s.unit,
            "terminations": [ev[0] for ev in _termination_events(s)],
            "duration_limit_s": float(d), "default_duration": bool(default),
            "t_start_s": None, "t_end_s": None, "outcome": "not run",
        } for i, (s, (d, default)) in enumerate(zip(steps, limits, strict=True))]

    def _add(self, i: int, t: float, y: np.ndarray, x: np.ndarray, z: np.ndarray) -> None:
        self.rec.add(np.array([t]), y[None, :], x[None, :], z[None, :])
        self.index.append(i)

    def execute(self, ctx: RunContext, x: np.ndarray, z: np.ndarray) -> ExperimentSolution:
        cell = self.cell
        nz = cell.layout.nz
        names = cell.dae.output_names
        i_col = cell.dae.output_index("I_app")
        x_init, z_init = x.copy(), np.asarray(z)[:nz].copy()
        t, i_now, zcc = 0.0, 0.0, np.asarray(z)[:nz]
        for i, (step, (dur, default)) in enumerate(zip(self.steps, self.limits, strict=True)):
            rec = self.records[i]
            stop = ctx.stop_requested()
            if stop:
                return self._finish(stop, t, i, x_init, z_init)
            if step.kind == "voltage":
                dae, u, zs = cell.dae_cv, float(step.value), cell.z_for_cv(zcc, i_now)
            else:
                dae, u, zs = cell.dae, float(step.value), zcc
            uu = np.array([u])
            rec["t_start_s"] = t
            try:
                zs = dae.consistent_algebraic(x, uu, zs)
            except ConsistencyError as err:
                reason = f"domain: no consistent state at the start of the step ({err})"
                return self._stop_at(i, reason, t, x_init, z_init)
            y0 = np.asarray(dae.output_function(x, zs, uu)).ravel()
            yd = {n: np.asarray(y0[k]) for k, n in enumerate(names)}
            terms = _termination_events(step)
            met = [ev[0] for ev in terms if float(ev[1](yd)) >= 0]
            dom = domain_events()
            out = [k for k, ev in enumerate(dom) if float(ev[1](yd)) >= 0]
            if out:
                return self._stop_at(i, dom[first_fired(dom, out)][0], t, x_init, z_init)
            if met:
                rec["t_end_s"] = t
                rec["outcome"] = f"skipped: {met[0]} met at the start"
                self.rec.events.append((t, f"step {i}: {rec['outcome']}"))
                continue
            self._add(i, t, y0, x, zs)
            n0 = len(self.rec.t)
            x, zs, t, reason = run_segment(ctx, dae, u, x, zs, t, dur, self.dt_out,
                                           dom + terms)
            self.index.extend([i] * (len(self.rec.t) - n0))
            # the next step starts at the time of this step's last row (the engine's
            # t0 + duration may differ from it by an ulp: times stay non-decreasing)
            t = float(self.rec.t[-1])
            i_now = float(self.rec.y[-1][i_col])
            zcc = np.asarray(zs)[:nz]
            rec["t_end_s"] = t
            if reason is None and default:
                reason = (f"{REASON_DEFAULT_DURATION}: step {i} {step.text!r} ran its "
                          f"default {dur:.0f} s without meeting its termination; give it a "
                          f"duration ('for ...')")
            if reason is None or reason in {ev[0] for ev in terms}:
                rec["outcome"] = reason or OUTCOME_DURATION
                self.rec.events.append((t, f"step {i}: {rec['outcome']}"))
                continue
            rec["outcome"] = reason
            return self._finish(reason, t, i, x_init, z_init)
        end = REASON_END if self.protocol == "profile" else REASON_EXPERIMENT_END
        return self._finish(end, t, None, x_init, z_init)

    def _stop_at(self, i: int, reason: str, t: float, x0: np.ndarray, z0: np.ndarray
                 ) -> ExperimentSolution:
        self.records[i]["t_end_s"] = t
        self.records[i]["outcome"] = f"could not start: {reason}"
        return self._finish(reason, t, i, x0, z0)

    def _finish(self, reason: str, t: float, stopped: int | None, x0: np.ndarray,
                z0: np.ndarray) -> ExperimentSolution:
        """The solution; an interrupt raises :class:`RunInterrupted` carrying it."""
        rec = self.rec
        if not rec.t:  # no step ran: the initial state (rested, I = 0) is the data
            dae = self.cell.dae
            zr = z0
            with contextlib.suppress(ConsistencyError):
                zr = dae.consistent_algebraic(x0, np.array([0.0]), z0)
            self._add(NO_STEP, 0.0, np.asarray(dae.output_function(x0, zr, 0.0)).ravel(),
                      x0, zr)
        rec.events.append((t, reason))
        base = rec.solution(reason, self.protocol)
        sol = ExperimentSolution(
            **{f: getattr(base, f) for f in (
                "t", "outputs", "labels", "x", "z", "reason", "protocol", "events",
                "stats")},
            step_index=np.array(self.index, dtype=int), steps=self.records,
            stopped_at_step=stopped,
        )
        if reason.startswith(REASON_INTERRUPTED):
            sig = reason[len(REASON_INTERRUPTED):].strip()
            raise RunInterrupted(sig, f"{self.protocol}: {reason} at t = {t:.1f} s",
                                 partial=sol)
        return sol


__all__ = [
    "NO_STEP",
    "OUTCOME_DURATION",
    "REASON_DEFAULT_DURATION",
    "REASON_EXPERIMENT_END",
    "ExperimentSolution",
    "simulate_experiment",
]
