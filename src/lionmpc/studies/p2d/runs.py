"""One charge on the plant (NMPC or CC-CV) as a :class:`ChargeRun`, with its dense data.

Every metric of a run (times to 80/95/99 % SOC, min plating overpotential, max voltage,
charge passed) is computed from :attr:`ChargeRun.frame`, the *dense* plant trajectory
that is also written to disk (``<run>-dense.csv`` beside the per-step ``<run>.csv`` of
a closed loop; a CC-CV run's ``<run>.csv`` is its dense trajectory). So the summary and
the exported data agree by construction, and a reader can recompute every number.

Every closed loop run here: is checked for SIGINT/SIGTERM between steps (through the
loop's ``stop`` callback) when given an :class:`~lionmpc.runtime.InterruptGuard`, keeps
its progress bar on a stream of the caller's choice (the real terminal while
diagnostics are captured), and carries a :class:`~lionmpc.studies._health.RunHealth`.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from lionmpc.control import NMPC, ClosedLoopResult, run_closed_loop
from lionmpc.control.recording import SIDECAR, read_sidecar, write_json_atomic
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d import P2DCell, simulate_cccv
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS, P2DSolution
from lionmpc.models.simulator import Simulator
from lionmpc.runtime import InterruptGuard
from lionmpc.studies._health import (
    OUTCOME_COMPLETED,
    OUTCOME_FAILED,
    OUTCOME_STOPPED,
    RunHealth,
    closed_loop_health,
    protocol_health,
)
from lionmpc.studies._report import closed_loop_dense_frame, dense_frame, median_time
from lionmpc.studies.p2d.config import P2DStudy

#: dense-frame columns the metrics are computed from
COL_T = "Time [s]"
COL_I = "Applied current density [A.m-2]"
COL_V = "Plant Cell voltage [V]"
COL_SOC = "Plant State of charge [%]"
COL_ETA = "Plant Lithium plating overpotential [V]"

#: how the charge passed is integrated from the dense current (see ChargeRun.summary)
HOLD = "held"
LINEAR = "linear"

Progress = bool | IO[str] | None


@dataclass
class ChargeRun:
    """One charge on the plant, NMPC or CC-CV.

    Attributes:
        name: run name (also the CSV file stem).
        frame: the dense plant trajectory (pandas DataFrame, columns with units:
            ``Time [s]``, ``Applied current density [A.m-2]``, ``Plant Cell voltage [V]``,
            ``Plant State of charge [%]``, ``Plant Lithium plating overpotential [V]``,
            and every other plant output). Closed loops: ``t_0`` and ``substeps``
            points per interval, each with its interval's input; CC-CV: the output
            grid and the located switch and stop events.
        current_rule: ``"held"`` (NMPC: the input is held over each interval, so the
            dense current at the *end* of each dense sub-interval applies to all of it)
            or ``"linear"`` (CC-CV: continuous current, trapezoidal rule).
        setpoint: (sample times [s], setpoint) of a servo run, else None.
        closed_loop: the :class:`ClosedLoopResult` for NMPC runs, else None.
        cccv: the :class:`P2DSolution` of a CC-CV run, else None.
        health: how the run ended (CC-CV: its protocol stop reason, no controller).
        t_sim_call: median time of one plant simulation call over dt [s] (NMPC runs).
        I_cc: CC current [A/m^2] of a CC-CV run (NaN for NMPC).
    """

    name: str
    frame: Any
    current_rule: str
    setpoint: tuple[np.ndarray, np.ndarray] | None = None
    closed_loop: ClosedLoopResult | None = None
    cccv: P2DSolution | None = None
    health: RunHealth | None = None
    t_sim_call: float = float("nan")
    I_cc: float = float("nan")
    _cols: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def _col(self, name: str) -> np.ndarray:
        if name not in self._cols:
            self._cols[name] = self.frame[name].to_numpy(dtype=float)
        return self._cols[name]

    @property
    def t(self) -> np.ndarray:
        """Dense times [s]."""
        return self._col(COL_T)

    @property
    def I_app(self) -> np.ndarray:
        """Applied current density at the dense points [A/m^2]."""
        return self._col(COL_I)

    @property
    def V(self) -> np.ndarray:
        """Plant cell voltage at the dense points [V]."""
        return self._col(COL_V)

    @property
    def SOC(self) -> np.ndarray:
        """Plant SOC at the dense points [%]."""
        return self._col(COL_SOC)

    @property
    def eta_plating(self) -> np.ndarray:
        """Plant plating overpotential at the dense points [V]."""
        return self._col(COL_ETA)

    @property
    def dense_csv(self) -> str:
        """File name of the dense trajectory."""
        return f"{self.name}-dense.csv" if self.closed_loop is not None else f"{self.name}.csv"

    @property
    def per_step_csv(self) -> str | None:
        """File name of the per-step table (closed loops only)."""
        return f"{self.name}.csv" if self.closed_loop is not None else None

    def time_to_soc(self, level: float) -> float:
        """First time [s] the plant SOC reaches ``level`` [%], linearly interpolated
        between dense points (NaN if never)."""
        return time_to_level(self.t, self.SOC, level)

    def summary(self) -> dict[str, float]:
        """Charging metrics from the dense data: times to 80/95/99 % SOC [s], final SOC
        [%], min plating overpotential [V] and time with it below zero [s] (widths of
        the dense sub-intervals ending below zero), max voltage [V], charge passed
        [Ah/m^2] (``current_rule``), duration [s]."""
        t, eta = self.t, self.eta_plating
        dt = np.diff(t)
        return {"t80_s": self.time_to_soc(80.0), "t95_s": self.time_to_soc(95.0),
                "t99_s": self.time_to_soc(99.0), "final_SOC": float(self.SOC[-1]),
                "eta_min_V": float(eta.min()),
                "t_eta_negative_s": float(dt[eta[1:] < 0].sum()),
                "V_max_V": float(self.V.max()),
                "charge_Ah_m2": charge_passed(t, self.I_app, self.current_rule),
                "duration_s": float(t[-1])}

    def to_frame(self) -> Any:
        """The per-step table of a closed loop (pandas), else the dense trajectory."""
        if self.closed_loop is not None:
            return self.closed_loop.to_frame()
        return self.frame


def time_to_level(t: np.ndarray, y: np.ndarray, level: float) -> float:
    """First time [s] at which ``y`` reaches ``level``, linear between points (NaN if
    never)."""
    idx = np.nonzero(level <= y)[0]
    if not idx.size:
        return float("nan")
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    s0, s1, t0, t1 = y[i - 1], y[i], t[i - 1], t[i]
    return float(t0 + (level - s0) / (s1 - s0) * (t1 - t0))


def charge_passed(t: np.ndarray, current: np.ndarray, rule: str) -> float:
    """Charge [Ah/m^2] from dense current [A/m^2] at times [s]: ``"held"`` uses each
    sub-interval's right-end value (exact for an input held over the interval, whose
    dense points after t_k carry u_k), ``"linear"`` the trapezoidal rule."""
    dt = np.diff(t)
    if rule == HOLD:
        return float(np.sum(current[1:] * dt) / 3600.0)
    if rule == LINEAR:
        return float(np.sum(0.5 * (current[1:] + current[:-1]) * dt) / 3600.0)
    raise ValueError(f"current rule must be {HOLD!r} or {LINEAR!r}, got {rule!r}")


def outside_domain(y: dict[str, float]) -> bool:
    """True when the plant outputs of a sample lie outside the P2D model's domain (the
    limits of :func:`domain_exit`; outputs the plant does not have are not checked)."""
    from lionmpc.models.p2d.simulate.events import C_MIN_DOMAIN, THETA_DOMAIN, V_DOMAIN

    checks = (("c_min", lambda v: v < C_MIN_DOMAIN),
              ("theta_surf_min", lambda v: v < THETA_DOMAIN),
              ("theta_surf_max", lambda v: v > 1.0 - THETA_DOMAIN),
              ("V", lambda v: not V_DOMAIN[0] <= v <= V_DOMAIN[1]))
    return any(name in y and (not np.isfinite(y[name]) or bad(float(y[name])))
               for name, bad in checks)


class LoopMonitor:
    """The ``stop`` callback of the study's closed loops: progress bar, interrupt check,
    the model's domain (a plant sample outside it stops the run, which
    :func:`from_closed_loop` then reports as failed) and the SOC stop, all between steps.

    Args:
        n_steps: requested steps (progress-bar length).
        soc_stop: stop once the plant SOC reaches this [%] (None: no SOC stop).
        guard: stop when it has caught SIGINT/SIGTERM (None: no check).
        progress: False/None for no bar, True for a bar on ``sys.stderr``, or a text
            stream for the bar (e.g. the real terminal while diagnostics are captured).
        desc: bar label.
        initial: steps already done (a resumed run's recorded steps; bar start).
    """

    def __init__(self, n_steps: int, soc_stop: float | None, guard: InterruptGuard | None,
                 progress: Progress, desc: str, initial: int = 0) -> None:
        self.soc_stop = soc_stop
        self.guard = guard
        self.interrupted: str | None = None
        self.left_domain = False
        self._bar = None
        if progress:
            from tqdm.auto import tqdm

            stream = sys.stderr if progress is True else progress
            self._bar = tqdm(total=n_steps, initial=initial, desc=desc, unit="step",
                             leave=False, file=stream)

    def __call__(self, y: dict[str, float]) -> bool:
        if self._bar is not None:
            self._bar.update(1)
        if self.guard is not None and self.guard.requested:
            self.interrupted = self.guard.requested
            return True
        if outside_domain(y):  # no point in charging on: the model is not valid there
            self.left_domain = True
            return True
        return self.soc_stop is not None and y["SOC"] >= self.soc_stop

    def close(self) -> None:
        """Close the progress bar."""
        if self._bar is not None:
            self._bar.close()

    def settle(self, res: ClosedLoopResult, record: Path | None) -> None:
        """Correct a loop the monitor stopped on a signal: the loop saw only a "stop
        condition"; the result and its record (``run.json``) are marked interrupted, so
        that ``resume`` continues the run instead of loading it as finished."""
        if self.interrupted is None or res.outcome != "stop condition":
            return
        res.outcome = "interrupted"
        res.interrupted = self.interrupted
        res.stop_reason = f"interrupted by {self.interrupted} (between steps)"
        if record is not None and (record / SIDECAR).exists():
            side = read_sidecar(record)
            side.update(outcome=res.outcome, interrupted=res.interrupted,
                        stop_reason=res.stop_reason)
            write_json_atomic(record / SIDECAR, side)

    def health(self, name: str, res: ClosedLoopResult, dt: float) -> RunHealth:
        """The run's :class:`RunHealth`; a signal caught during the last step (after the
        final stop check) also marks the run interrupted. The SOC stop is read from the
        data (a "stop condition" outcome with the last plant SOC at or above
        ``soc_stop``), so a run loaded from its record gets the same health."""
        sig = self.interrupted
        if sig is None and self.guard is not None and self.guard.requested:
            sig = self.guard.requested
        soc_reached = (self.soc_stop is not None and res.outcome == "stop condition"
                       and res.n_steps > 0
                       and float(res.output("SOC", dense=True)[-1]) >= self.soc_stop)
        stop_met = f"SOC >= {self.soc_stop:g} %" if soc_reached else None
        return closed_loop_health(name, res, dt, stop_met=stop_met, interrupted=sig)


def _recorded_steps(record: Path | None, resume: bool) -> int:
    """Steps already in ``record`` when resuming (0 otherwise or without a record)."""
    if record is None or not resume or not (record / SIDECAR).exists():
        return 0
    try:
        return int(read_sidecar(record).get("n_steps_done", 0))
    except (OSError, ValueError):
        return 0


def _closed_loop(ctrl: NMPC, plant: Simulator, x0: np.ndarray, z0: np.ndarray, steps: int,
                 monitor: LoopMonitor, record: Path | None = None, resume: bool = False,
                 **kwargs: Any) -> ClosedLoopResult:
    if monitor.guard is not None:  # a signal during the set-up: stop before the loop
        monitor.guard.check()
    try:
        res = run_closed_loop(ctrl, plant, x0, z0, steps, u0=0.0, stop=monitor,
                              progress=False, record=record, resume=resume, **kwargs)
    finally:
        monitor.close()
    monitor.settle(res, record)
    return res


#: dense-frame columns of the model's domain limits (see :func:`domain_exit`)
COL_C_MIN = "Plant Minimum electrolyte concentration [mol.m-3]"
COL_THETA_MIN = "Plant Minimum particle surface stoichiometry [-]"
COL_THETA_MAX = "Plant Maximum particle surface stoichiometry [-]"


def domain_exit(frame: Any) -> str | None:
    """Where the plant's dense trajectory first leaves the model's domain (the limits
    the P2D protocols stop on: electrolyte concentration below ``C_MIN_DOMAIN``, a
    particle surface stoichiometry within ``THETA_DOMAIN`` of 0 or 1, the voltage
    outside ``V_DOMAIN``), in words; None if it never does.

    A closed loop's plant does not stop there by itself [decision: the study checks it
    and reports the run as failed, data kept]: beyond the limit the model has no
    physical meaning (e.g. a 3C charge of Chen2020 drives its electrolyte to -9
    mol/m^3 while the loop goes on), so its numbers must not be read as a charge."""
    from lionmpc.models.p2d.simulate.events import C_MIN_DOMAIN, THETA_DOMAIN, V_DOMAIN

    t = frame[COL_T].to_numpy(dtype=float)
    checks = []
    if COL_C_MIN in frame:
        c = frame[COL_C_MIN].to_numpy(dtype=float)
        checks.append((c < C_MIN_DOMAIN, c, "electrolyte concentration below "
                       f"{C_MIN_DOMAIN:g} mol/m3", "min", "mol/m3", np.min))
    if COL_THETA_MIN in frame:
        th = frame[COL_THETA_MIN].to_numpy(dtype=float)
        checks.append((th < THETA_DOMAIN, th, "particle surface stoichiometry at 0",
                       "min", "", np.min))
    if COL_THETA_MAX in frame:
        th = frame[COL_THETA_MAX].to_numpy(dtype=float)
        checks.append((th > 1.0 - THETA_DOMAIN, th, "particle surface stoichiometry at 1",
                       "max", "", np.max))
    v = frame[COL_V].to_numpy(dtype=float)
    checks.append(((v < V_DOMAIN[0]) | (v > V_DOMAIN[1]), v, "cell voltage outside "
                   f"[{V_DOMAIN[0]:g}, {V_DOMAIN[1]:g}] V", "extreme", "V",
                   lambda y: y[np.argmax(np.abs(y - np.mean(V_DOMAIN)))]))
    first = None
    for bad, y, what, word, unit, agg in checks:
        bad = bad | ~np.isfinite(y)
        if bad.any():
            i = int(np.argmax(bad))
            if first is None or t[i] < first[0]:
                first = (float(t[i]), what, word, float(agg(y[np.isfinite(y)])), unit)
    if first is None:
        return None
    t0, what, word, val, unit = first
    return (f"the plant left the model's domain at t = {t0:.0f} s ({what}; {word} "
            f"{val:.4g}{' ' + unit if unit else ''}); its data from there are not physical")


def from_closed_loop(name: str, res: ClosedLoopResult, health: RunHealth,
                     t_sim: float = float("nan")) -> ChargeRun:
    """A :class:`ChargeRun` of a closed loop (metrics from its dense trajectory); a
    plant that left the model's domain (:func:`domain_exit`) makes a completed or
    stopped run failed, with
    the place in its stop reason (every step kept)."""
    sp = (res.t.copy(), res.setpoint[:, 0].copy()) if res.controlled == ("V",) else None
    # the loop's own plant-truth table where it has one (the same column names, plus the
    # step index), else the same table built here from t_dense / y_dense
    frame = res.to_dense_frame() if hasattr(res, "to_dense_frame") else \
        closed_loop_dense_frame(res)
    exit_ = domain_exit(frame) if res.n_steps else None
    # (a run the monitor stopped on leaving the domain ends as "stop condition" with no
    # study stop met: failed by its stop reason, named here by where it left)
    if exit_ is not None and (health.outcome in (OUTCOME_COMPLETED, OUTCOME_STOPPED) or (
            health.outcome == OUTCOME_FAILED and res.outcome == "stop condition")):
        health = dataclasses.replace(health, outcome=OUTCOME_FAILED, detail=exit_)
    return ChargeRun(name=name, frame=frame, current_rule=HOLD,
                     setpoint=sp, closed_loop=res, health=health, t_sim_call=t_sim)


def run_nmpc(
    study: P2DStudy, formulation: str, name: str | None = None, progress: Progress = False,
    n_steps: int | None = None, cells: tuple[P2DCell, P2DCell] | None = None,
    guard: InterruptGuard | None = None, time_sim_call: bool = True,
    record: str | Path | None = None, resume: bool = False,
) -> ChargeRun:
    """Closed-loop charge with Formulation IV, V or VI (full state feedback).

    IV and V stop at ``study.soc_stop``; ``n_steps`` defaults to ``t_max / dt``. With a
    ``guard`` the run stops at the next step after SIGINT/SIGTERM and is marked
    interrupted (its completed steps kept). ``time_sim_call`` also measures one plant
    simulation call over dt (10 repeats, for the timing table; measured again when a
    finished record is loaded: it is a property of this machine, not of the run).
    ``record``/``resume``: stream the run into that folder / continue or load the run
    recorded there (:func:`~lionmpc.control.run_closed_loop`).
    """
    plant_cell, model_cell = cells or study.cells()
    ctrl = NMPC(model_cell.dae, study.config(formulation))
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    x0, z0 = plant_cell.initial_state(study.soc0)
    steps = n_steps or round(study.t_max / study.dt)
    name = name or f"formulation-{formulation}"
    soc_stop = study.soc_stop if formulation in ("IV", "V") else None
    record = Path(record) if record is not None else None
    monitor = LoopMonitor(steps, soc_stop, guard, progress, f"{name}",
                          initial=_recorded_steps(record, resume))
    res = _closed_loop(ctrl, plant, x0, z0, steps, monitor, record, resume,
                       estimator=P2DStateMap(plant_cell, model_cell))
    health = monitor.health(name, res, study.dt)
    t_sim = float("nan")
    if time_sim_call and res.n_steps and health.signal_name is None:
        k = res.n_steps // 2
        x_mid, z_mid, u_mid = res.x[k], res.z[k], res.u[k]
        t_sim = median_time(lambda: plant.step(x_mid, z_mid, u_mid), repeats=10)
    return from_closed_loop(name, res, health, t_sim)


def voltage_ekf(model_cell: P2DCell, dt: float, soc_guess: float, R_v: float,
                Q_w: float = 1e-6, P0: float = 1e-2) -> Any:
    """An :class:`~lionmpc.estimation.ekf.ExtendedKalmanFilter` on ``model_cell``'s DAE
    measuring the cell voltage (``R_v`` [V^2]), from a rested cell at ``soc_guess`` [%],
    its corrected estimates kept in the model's domain (stoichiometries in [1e-4,
    1 - 1e-4], electrolyte ``c / c0`` in [1e-3, 10])."""
    from lionmpc.estimation.ekf import ExtendedKalmanFilter

    dae = model_cell.dae
    xs = model_cell.layout.x_slices()
    lb, ub = np.full(dae.nx, 1e-4), np.full(dae.nx, 1 - 1e-4)  # stoichiometries
    for key in ("c_p", "c_s", "c_n"):  # electrolyte c / c0
        lb[xs[key]], ub[xs[key]] = 1e-3, 10.0
    xg, zg = model_cell.initial_state(soc_guess)
    return ExtendedKalmanFilter(dae, dt, ["V"], Q_w=Q_w, R_v=R_v, x0=xg, z0=zg, P0=P0,
                                options=DEFAULT_OPTIONS, x_lb=lb, x_ub=ub)


def run_nmpc_output_feedback(
    study: P2DStudy, soc_guess: float = 20.0, v_noise: float = 1e-3, Q_w: float = 1e-6,
    name: str = "formulation-IV-ekf", cells: tuple[P2DCell, P2DCell] | None = None,
    n_steps: int | None = None, seed: int = 0, progress: Progress = False,
    guard: InterruptGuard | None = None, record: str | Path | None = None,
    resume: bool = False,
) -> tuple[ChargeRun, np.ndarray]:
    """Formulation IV with *output feedback*: an EKF on the controller's model estimates
    the state from the measured voltage only (noise ``v_noise`` [V] std), starting from
    a wrong initial SOC ``soc_guess`` [%] (the plant starts at ``study.soc0``).
    ``n_steps`` defaults to ``study.ekf_steps``. ``record``/``resume`` as in
    :func:`run_nmpc` (the EKF's state is checkpointed with each step).

    Returns the run and the estimated SOC at each step [%].
    """
    plant_cell, model_cell = cells or study.cells()
    dae = model_cell.dae
    zg = model_cell.initial_state(soc_guess)[1]
    ekf = voltage_ekf(model_cell, study.dt, soc_guess, R_v=v_noise**2, Q_w=Q_w)
    x0, z0 = plant_cell.initial_state(study.soc0)
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    steps = n_steps or study.ekf_steps
    record = Path(record) if record is not None else None
    monitor = LoopMonitor(steps, study.soc_stop, guard, progress, name,
                          initial=_recorded_steps(record, resume))
    res = _closed_loop(NMPC(dae, study.config("IV")), plant, x0, z0, steps, monitor,
                       record, resume,
                       estimator=ekf, measurement_noise={"V": v_noise}, seed=seed)
    u_prev = np.vstack([[0.0], res.u[:-1]])
    soc_hat = np.array([dae.evaluate_outputs(xh, dae.consistent_algebraic(xh, u, zg), u)["SOC"]
                        for xh, u in zip(res.x_hat, u_prev, strict=True)])
    return from_closed_loop(name, res, monitor.health(name, res, study.dt)), soc_hat


def cccv_frame(sol: P2DSolution) -> Any:
    """The dense frame (:func:`dense_frame` columns) of a CC-CV simulation."""
    names = tuple(sol.outputs)
    y = np.column_stack([sol.outputs[k] for k in names])
    return dense_frame(sol.t, y, names, sol.labels)


def run_cccv(study: P2DStudy, name: str = "cccv", plant_cell: P2DCell | None = None,
             I_cc: float | None = None) -> ChargeRun:
    """CC at ``I_cc`` (default ``study.I_max``) [A/m^2] to ``V_max``, then CV at
    ``V_max`` until ``i_cut`` or ``t_max``, on the plant; output every
    ``dt / substeps`` seconds plus the located CC->CV switch and stop."""
    plant_cell = plant_cell or study.cells()[0]
    current = study.I_max if I_cc is None else float(I_cc)
    sol = simulate_cccv(plant_cell, current, v_max=study.V_max, soc0=study.soc0,
                        i_cut=study.i_cut, t_max=study.t_max,
                        dt_out=study.dt / study.substeps)
    return ChargeRun(name=name, frame=cccv_frame(sol), current_rule=LINEAR, cccv=sol,
                     health=protocol_health(name, sol.reason), I_cc=current)

