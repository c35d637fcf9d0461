"""The study's runs: an estimator watching the plant under a fixed current (open loop),
and Formulation V charges with full state feedback or an estimator in the loop.

Every run is an :class:`EstimationRun`: its per-sample table ``steps`` (the CSV
``<run>.csv``) holds the plant at each sample time ``t_k`` (right limit, the input
``u_k`` applied) beside what the estimator made of it, evaluated on the estimator's
model at the estimate with the same input (``Estimated State of charge [%]``,
``Estimated Lithium plating overpotential [V]``, ``Estimated Cell voltage [V]``), the
estimator's own diagnostics (``Estimator <key>`` as the closed loop writes them:
``innovation V`` [V], ``NIS`` [-], parameters; plus ``SOC std [%]``)
and its update time; ``dense`` (``<run>-dense.csv``) is the plant's dense trajectory,
the data the bounds are checked on.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lionmpc.control import NMPC
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d import P2DCell
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.studies._health import OUTCOME_COMPLETED, OUTCOME_FAILED, RunHealth
from lionmpc.studies._report import dense_frame
from lionmpc.studies.estimation.config import EstimationStudy
from lionmpc.studies.estimation.estimators import Tracked, study_estimator
from lionmpc.studies.p2d.runs import LoopMonitor, _closed_loop, from_closed_loop

COL_T = "Time [s]"
COL_SOC = "Plant State of charge [%]"
COL_SOC_HAT = "Estimated State of charge [%]"
COL_ETA = "Plant Lithium plating overpotential [V]"
COL_ETA_HAT = "Estimated Lithium plating overpotential [V]"
COL_V = "Plant Cell voltage [V]"
COL_V_HAT = "Estimated Cell voltage [V]"
COL_I = "Applied current density [A.m-2]"
COL_UPDATE = "Estimator update time [s]"
#: the loop's names of the estimator's diagnostics (``Estimator <key>``, keys of
#: :mod:`lionmpc.estimation.base`: the innovation in V, the NIS dimensionless)
COL_NIS = "Estimator NIS"
COL_INNOV = "Estimator innovation V"
STATE = "state"


@dataclass
class EstimationRun:
    """One run of the study.

    Attributes:
        name: the CSV stem.
        mode: ``"open"`` (estimator beside a fixed current) or ``"charge"`` (in the loop).
        case: ``"open"``, ``"base"`` or ``"stress"``.
        estimator: ``"state"`` (full state feedback), ``"ekf"`` or ``"mhe"``.
        bias: bias-removal kind (``"none"``).
        soc_guess: the estimator's initial SOC [%] (NaN for state feedback).
        steps: per-sample table (pandas); dense: the plant's dense trajectory.
        health: how it ended; closed_loop: the ClosedLoopResult of a charge.
        I_max: the charge's current limit [A/m^2] (NaN in open loop).
        parameters: the per-sample columns of estimated parameters/disturbances.
        eta_min: the charge's plating bound ``eta_plating >= eta_min`` [V] (0 in open
            loop and the base/stress charges).
        n_planned: the samples the run was planned to have (open loop: ``t_open / dt``;
            a charge: ``t_charge / dt``, stopped earlier by ``soc_stop``).
    """

    name: str
    mode: str
    case: str
    estimator: str
    bias: str
    soc_guess: float
    steps: Any
    dense: Any
    health: RunHealth
    closed_loop: Any = None
    I_max: float = float("nan")
    parameters: list[str] = field(default_factory=list)
    eta_min: float = 0.0
    n_planned: int = 0


def run_name(mode: str, case: str, estimator: str, bias: str, guess: float,
             I_max: float, head: str | None = None) -> str:
    """``open-ekf-none-guess05`` / ``charge63-mhe-none-guess65`` / ``charge168-state``
    (``head``: the case's, :meth:`EstimationStudy.case_head`; default ``charge<I>``)."""
    if head is None:
        head = "open" if mode == "open" else f"charge{I_max:.0f}"
    if estimator == STATE:
        return f"{head}-state"
    return f"{head}-{estimator}-{bias}-guess{guess:02.0f}"


def estimate_columns(model_cell: P2DCell, x_hat: np.ndarray, u: np.ndarray,
                     rows: list[dict[str, Any]] | None, update_times: Any = None
                     ) -> dict[str, np.ndarray]:
    """The estimator's columns of the per-sample table: the model's SOC, plating
    overpotential and voltage at each estimate ``x_hat[k]`` under ``u[k]`` (algebraic
    states made consistent), then ``Estimator <key>`` for each diagnostics key."""
    dae = model_cell.dae
    z = model_cell.initial_state(50.0)[1]
    soc, eta, v = [], [], []
    for xh, uk in zip(x_hat, u, strict=True):
        z = dae.consistent_algebraic(xh, uk, z)
        out = dae.evaluate_outputs(xh, z, uk)
        soc.append(out["SOC"])
        eta.append(out["eta_plating"])
        v.append(out["V"])
    cols: dict[str, np.ndarray] = {COL_SOC_HAT: np.array(soc), COL_ETA_HAT: np.array(eta),
                                   COL_V_HAT: np.array(v)}
    n = len(x_hat)
    if rows is not None:
        keys = list(dict.fromkeys(k for r in rows for k in r))
        for key in keys:
            vals = [r.get(key, np.nan) for r in rows[:n]]
            if not all(isinstance(x, int | float | np.floating) for x in vals):
                continue
            cols[_column(key)] = np.array(vals, dtype=float)
    if update_times is not None:
        cols[COL_UPDATE] = np.asarray(update_times, dtype=float)[:n]
    return cols


def _column(key: str) -> str:
    """The table column of a diagnostics key (as the closed loop names it)."""
    return f"Estimator {key}"


class _Timed(Tracked):
    """:class:`Tracked` that also times each update [s]."""

    def __init__(self, inner: Any, model_cell: P2DCell) -> None:
        super().__init__(inner, model_cell)
        self.times: list[float] = []

    def observe(self, y_outputs: Any, u_prev: Any) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        out = super().observe(y_outputs, u_prev)
        self.times.append(time.perf_counter() - t0)
        return out


def run_open_loop(study: EstimationStudy, kind: str, bias: str, soc_guess: float,
                  cells: tuple[P2DCell, P2DCell], guard: Any = None) -> EstimationRun:
    """The estimator ``kind`` watching the plant under :meth:`EstimationStudy.open_current`
    for ``t_open`` seconds (voltage noise ``v_noise``, seed ``seed``; the loop's
    conventions: the estimate at ``t_k`` from the voltage measured at the end of the
    previous interval). A failure of the estimator or the plant ends the run with the
    reason recorded (data kept)."""
    plant_cell, model_cell = cells
    p2d = study.p2d
    name = run_name("open", "open", kind, bias, soc_guess, np.nan)
    est = _Timed(study_estimator(kind, bias, model_cell, study, soc_guess), model_cell)
    plant = Simulator(plant_cell.dae, p2d.dt, DEFAULT_OPTIONS, substeps=p2d.substeps)
    dae = plant_cell.dae
    h, names, labels = dae.output_function, tuple(dae.output_names), dict(dae.output_labels)
    noise = np.zeros(len(names))
    noise[dae.output_index("V")] = study.v_noise
    rng = np.random.default_rng(study.seed)
    x, z = plant_cell.initial_state(study.soc0)
    u_prev = np.zeros(1)
    z = dae.consistent_algebraic(x, u_prev, z)
    y_last = np.asarray(h(x, z, u_prev)).ravel()
    t_all, y_all, k_all, steps_t, steps_u, steps_y, x_hat = [], [], [], [], [], [], []
    n = round(study.t_open / p2d.dt)
    outcome, detail, stage, k = OUTCOME_COMPLETED, f"all {n} samples", "estimator", 0
    try:
        for k in range(n):
            if guard is not None and guard.requested:
                outcome, detail = "interrupted", f"interrupted by {guard.requested}"
                break
            t = k * p2d.dt
            u = np.array([study.open_current(t)])
            y_meas = y_last + noise * rng.standard_normal(len(names))
            stage = "estimator"
            xh, _ = est.observe(y_meas, u_prev)
            if not np.all(np.isfinite(xh)):
                raise FloatingPointError("the estimate is not finite")
            stage = "plant"
            Xs, Zs, z_start = plant.step_dense(x, z, u)
            y_d = [np.asarray(h(x, z_start, u)).ravel()] + [
                np.asarray(h(xs, zs, u)).ravel() for xs, zs in zip(Xs, Zs, strict=True)]
            t_all += [t, *(t + plant.t_sub)]
            y_all += y_d
            k_all += [k] * len(y_d)
            steps_t.append(t)
            steps_u.append(u)
            steps_y.append(y_d[0])
            x_hat.append(np.asarray(xh, dtype=float))
            x, z, u_prev, y_last = np.ravel(Xs[-1]), np.ravel(Zs[-1]), u, y_d[-1]
    except Exception as err:  # recorded, data kept
        outcome = OUTCOME_FAILED
        detail = f"{stage} failed at t = {k * p2d.dt:g} s (sample {k}): " \
                 f"{type(err).__name__}: {' '.join(str(err).split())[:300]}"
    import pandas as pd

    m = len(steps_t)
    Y = np.array(steps_y).reshape(m, len(names))
    U = np.array(steps_u).reshape(m, 1)
    cols: dict[str, Any] = {"Step [-]": np.arange(m), COL_T: np.array(steps_t), COL_I: U[:, 0]}
    cols.update({f"Plant {labels.get(nm, nm)}": Y[:, j] for j, nm in enumerate(names)
                 if nm != "I_app"})
    if m:
        cols.update(estimate_columns(model_cell, np.array(x_hat), U, est.rows, est.times))
    dense = dense_frame(np.array(t_all), np.array(y_all).reshape(-1, len(names)), names,
                        labels)
    dense.insert(0, "Step [-]", np.array(k_all, dtype=int))
    health = RunHealth(name=name, n_steps=m, failed_steps=0, fallback_steps=0,
                       fallback_time_s=0.0, outcome=outcome, detail=detail,
                       signal_name=guard.requested if outcome == "interrupted" else None,
                       controller=False)
    return EstimationRun(name=name, mode="open", case="open", estimator=kind, bias=bias,
                         soc_guess=float(soc_guess), steps=pd.DataFrame(cols), dense=dense,
                         health=health, parameters=[_column(p) for p in est.parameter_labels],
                         n_planned=n)


def run_charge(study: EstimationStudy, case: str, kind: str, bias: str, soc_guess: float,
               cells: tuple[P2DCell, P2DCell], guard: Any = None, progress: Any = False
               ) -> EstimationRun:
    """Formulation V on the plant from ``soc0`` until ``soc_stop`` (or ``t_charge``),
    ``case`` ``"base"`` or ``"stress"``, with full state feedback (``kind="state"``) or
    the estimator ``kind`` on the measured voltage (noise ``v_noise``)."""
    plant_cell, model_cell = cells
    p2d = study.charge_study(case)
    I_max = float(p2d.I_max)
    name = run_name("charge", case, kind, bias, soc_guess, I_max, study.case_head(case))
    plant = Simulator(plant_cell.dae, p2d.dt, DEFAULT_OPTIONS, substeps=p2d.substeps)
    x0, z0 = plant_cell.initial_state(study.soc0)
    steps = round(study.t_charge / p2d.dt)
    monitor = LoopMonitor(steps, study.soc_stop, guard, progress, name)
    cfg = p2d.config("V")
    if not study.backoff(case):
        cfg = dataclasses.replace(cfg, backoff_quantile=None)
    ctrl = NMPC(model_cell.dae, cfg)
    if kind == STATE:
        est: Any = P2DStateMap(plant_cell, model_cell)
        res = _closed_loop(ctrl, plant, x0, z0, steps, monitor, estimator=est)
        rows, times, params = None, None, []
    else:
        est = _Timed(study_estimator(kind, bias, model_cell, study, soc_guess), model_cell)
        res = _closed_loop(ctrl, plant, x0, z0, steps, monitor, estimator=est,
                           measurement_noise={"V": study.v_noise}, seed=study.seed)
        rows, times, params = est.rows, est.times, est.parameter_labels
    run = from_closed_loop(name, res, monitor.health(name, res, p2d.dt))
    frame = res.to_frame()
    if res.n_steps:
        extra = estimate_columns(model_cell, res.x_hat, res.u, rows, times)
        for col, vals in extra.items():
            if col not in frame:  # (a loop that writes its own estimator columns wins)
                frame[col] = vals
    return EstimationRun(name=name, mode="charge", case=case, estimator=kind, bias=bias,
                         soc_guess=float("nan") if kind == STATE else float(soc_guess),
                         steps=frame, dense=run.frame, health=run.health, closed_loop=res,
                         I_max=I_max, parameters=[_column(p) for p in params],
                         eta_min=float(p2d.eta_min), n_planned=steps)
