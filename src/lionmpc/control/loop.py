"""The receding-horizon closed loop (paper Table I) and its result object.

The loop is the do-mpc contract, in three lines per sample (estimate, optimize,
apply)::

    x_hat, z_hat = estimator(x, z)                   # full state feedback (default), or
    x_hat, z_hat = estimator.observe(y, u_prev)      # output feedback (e.g. an EKF)
    move = controller.step(t, x_hat, z_hat, u_prev)  # optimize, take U_1
    x, z = plant.step(x, z, move.u)                  # the plant is a separate model

A plant failure (e.g. the plant leaves its model's domain) stops the run and is
recorded in ``ClosedLoopResult.stop_reason``: the data up to that point are kept.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc._validation import frame_to_csv
from lionmpc.control.controller import NMPC
from lionmpc.models.simulator import SimulationError, Simulator


@dataclass
class ClosedLoopResult:
    """Everything a closed-loop run produced, per sample and between samples.

    Per step k = 0..N-1 (the interval [t_k, t_k + dt)):
        t: sample times t_k [s], shape (N,).
        u: applied input over the interval, shape (N, nu).
        y: plant outputs at t_k, evaluated with the input applied from t_k (the
            right limit; algebraic states jump with the input), shape (N, ny).
        setpoint: ``v_set(t_k)``, shape (N, n_v).
        solve_time: wall time of the NMPC solve [s]; iterations; status; success;
        fallback: True where the solve failed and the fallback input was applied.
        objective, max_slack: optimal cost and largest soft-constraint relaxation.
        y_pred: predicted outputs at the p sample points of each step, (N, p, ny).
        x, z: plant states at t_k (before the step's input is applied), (N+1, n).
        x_hat: the controller's state estimate at t_k, (N, nx of the controller model).
    Between samples (for constraint checks in the plant):
        t_dense, y_dense: plant outputs at ``substeps`` points per interval and at
            t_0 (with each interval's own input), shapes (M,), (M, ny).
    Also: output_names, output_labels, input_names, controlled, stop_reason
    (None when all requested steps ran), wall_time of the whole run [s].
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    setpoint: np.ndarray
    solve_time: np.ndarray
    iterations: np.ndarray
    status: list[str]
    success: np.ndarray
    fallback: np.ndarray
    objective: np.ndarray
    max_slack: np.ndarray
    y_pred: np.ndarray
    x: np.ndarray
    z: np.ndarray
    x_hat: np.ndarray
    t_dense: np.ndarray
    y_dense: np.ndarray
    output_names: tuple[str, ...]
    output_labels: dict[str, str]
    input_names: tuple[str, ...]
    controlled: tuple[str, ...]
    stop_reason: str | None = None
    wall_time: float = 0.0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        """Number of completed NMPC steps."""
        return len(self.t)

    def output(self, name: str, dense: bool = False) -> np.ndarray:
        """One plant output per step (or on the dense grid with ``dense=True``)."""
        try:
            i = self.output_names.index(name)
        except ValueError:
            raise KeyError(f"unknown output {name!r}; known: {self.output_names}") from None
        return (self.y_dense if dense else self.y)[:, i]

    def violation(self, name: str, lower: float = -np.inf, upper: float = np.inf) -> dict:
        """How often and by how much the *plant* output left ``[lower, upper]``.

        Uses the dense (between-sample) plant trajectory. Returns a dict with
        ``max_above`` and ``max_below`` (>= 0, in the output's units), ``n_points``
        outside and ``fraction`` of the dense points outside, and ``time_outside`` [s]
        (points outside times the dense spacing).
        """
        y = self.output(name, dense=True)
        above = np.maximum(y - upper, 0.0)
        below = np.maximum(lower - y, 0.0)
        out = (above > 0) | (below > 0)
        spacing = float(np.median(np.diff(self.t_dense))) if len(self.t_dense) > 1 else 0.0
        return {"max_above": float(above.max(initial=0.0)),
                "max_below": float(below.max(initial=0.0)),
                "n_points": int(out.sum()), "fraction": float(out.mean()) if out.size else 0.0,
                "time_outside": float(out.sum() * spacing)}

    def timing(self) -> dict[str, float]:
        """Min, median and max NMPC solve time per step [s]."""
        st = self.solve_time[np.isfinite(self.solve_time)]
        if not st.size:
            return {"min": np.nan, "median": np.nan, "max": np.nan}
        return {"min": float(st.min()), "median": float(np.median(st)), "max": float(st.max())}

    def to_frame(self) -> Any:
        """A tidy pandas DataFrame, one row per step, columns with units."""
        import pandas as pd

        cols: dict[str, Any] = {"Time [s]": self.t}
        for j, name in enumerate(self.input_names):
            label = self.output_labels.get(name, name)
            key = label if label.lower().startswith("applied") else f"Applied {label}"
            cols[key] = self.u[:, j]
        for j, name in enumerate(self.output_names):
            if name in self.input_names:
                continue
            cols[f"Plant {self.output_labels.get(name, name)}"] = self.y[:, j]
        for j, name in enumerate(self.controlled):
            cols[f"Setpoint {self.output_labels.get(name, name)}"] = self.setpoint[:, j]
        cols["NMPC solve time [s]"] = self.solve_time
        cols["NMPC iterations [-]"] = self.iterations
        cols["NMPC status"] = self.status
        cols["NMPC success"] = self.success
        cols["Fallback input used"] = self.fallback
        cols["Max soft-constraint slack"] = self.max_slack
        return pd.DataFrame(cols)

    def to_csv(self, path: str | Path) -> Path:
        """Write :meth:`to_frame` to ``path`` (CSV); returns the path."""
        return frame_to_csv(self.to_frame(), path)


def run_closed_loop(
    controller: NMPC,
    plant: Simulator,
    x0: np.ndarray,
    z0: np.ndarray,
    n_steps: int,
    u0: np.ndarray | float | None = None,
    estimator: Any = None,
    measurement_noise: Mapping[str, float] | None = None,
    seed: int | None = None,
    stop: Callable[[dict[str, float]], bool] | None = None,
    progress: bool = False,
    desc: str = "NMPC",
) -> ClosedLoopResult:
    """Run the receding-horizon loop for ``n_steps`` samples.

    Args:
        controller: the NMPC (its model may differ from the plant's).
        plant: the plant simulator; its ``dt`` must equal the controller's.
        x0, z0: initial plant state (z0 a guess; made consistent with the first input).
        n_steps: number of NMPC steps (>= 1).
        u0: input applied before t = 0 (for the move cost); default the lower bound
            if finite, else 0.
        estimator: full state feedback by default (the identity). A callable
            ``(x, z) -> (x_hat, z_hat)`` maps the plant state to the controller's model
            (e.g. :class:`~lionmpc.estimation.state_map.P2DStateMap`). An object with
            ``observe(y, u_prev) -> (x_hat, z_hat)`` (e.g.
            :class:`~lionmpc.estimation.ekf.ExtendedKalmanFilter`) gets only the measured
            plant outputs: output feedback.
        measurement_noise: standard deviation per output name of Gaussian noise added
            to the plant outputs the controller and estimator see (output units).
        seed: seed of the measurement-noise generator.
        stop: optional early stop ``stop(outputs) -> bool``, called before each step
            (after the first) with the plant outputs (name -> value) at the end of the
            previous interval.
        progress: show a progress bar (tqdm, on stderr).
        desc: progress-bar label.
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    if abs(plant.dt - controller.config.dt) > 1e-12 * controller.config.dt:
        raise ValueError(f"plant dt = {plant.dt} s differs from the controller's dt = "
                         f"{controller.config.dt} s")
    model, prob = plant.model, controller.problem
    if u0 is None:
        u_prev = np.where(np.isfinite(prob.u_lb), prob.u_lb, 0.0)
    else:
        u_prev = np.broadcast_to(np.asarray(u0, dtype=float), (model.nu,)).copy()
    rng = np.random.default_rng(seed)
    noise_std = np.zeros(len(model.output_names))
    for name, std in (measurement_noise or {}).items():
        noise_std[model.output_index(name)] = float(std)
    output_feedback = hasattr(estimator, "observe")
    if estimator is None:
        def estimator(x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return x, z
    controller.reset()
    h = plant.model.output_function
    names = model.output_names

    x = np.ravel(np.asarray(x0, dtype=float))
    z = model.consistent_algebraic(x, u_prev, z0)
    rows: dict[str, list] = {k: [] for k in (
        "t", "u", "y", "sp", "st", "it", "status", "ok", "fb", "obj", "slack", "pred")}
    X, Z, X_hat = [x], [z], []
    t_dense = [0.0]
    y_dense = [np.asarray(h(x, z, u_prev)).ravel()]
    stop_reason = None
    t_start = time.perf_counter()
    steps = range(n_steps)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc=desc, unit="step", leave=False)
    for k in steps:
        t = k * plant.dt
        if stop is not None and k > 0 and stop(dict(zip(names, y_dense[-1], strict=True))):
            stop_reason = "stop condition met"
            break
        y_meas = y_dense[-1] + noise_std * rng.standard_normal(noise_std.size)
        try:
            if output_feedback:
                xh, zh = estimator.observe(y_meas, u_prev)
            else:
                xh, zh = estimator(x, z)
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as err:
            stop_reason = f"estimator failed at t = {t:g} s: {err}"
            break
        move = controller.step(t, xh, zh, u_prev, y_meas=y_meas)
        sol = move.solution
        try:
            Xs, Zs, z_start = plant.step_dense(x, z, move.u)
        except SimulationError as err:
            stop_reason = f"plant failed at t = {t:g} s: {err}"
            break
        rows["t"].append(t)
        X_hat.append(xh)
        rows["u"].append(move.u)
        rows["y"].append(np.asarray(h(x, z_start, move.u)).ravel())
        rows["sp"].append(prob.setpoint_at(t))
        rows["st"].append(sol.solve_time)
        rows["it"].append(sol.iterations)
        rows["status"].append(sol.status)
        rows["ok"].append(sol.success)
        rows["fb"].append(move.fallback)
        rows["obj"].append(sol.objective)
        rows["slack"].append(sol.max_slack)
        rows["pred"].append(sol.y_pred)
        for ts, xs, zs in zip(plant.t_sub, Xs, Zs, strict=True):
            t_dense.append(t + ts)
            y_dense.append(np.asarray(h(xs, zs, move.u)).ravel())
        x, z = Xs[-1], Zs[-1]
        X.append(x)
        Z.append(z)
        u_prev = move.u
    n = len(rows["t"])
    ny = len(names)
    return ClosedLoopResult(
        t=np.array(rows["t"]),
        u=np.array(rows["u"]).reshape(n, model.nu),
        y=np.array(rows["y"]).reshape(n, ny),
        setpoint=np.array(rows["sp"]).reshape(n, controller.config.n_v),
        solve_time=np.array(rows["st"], dtype=float),
        iterations=np.array(rows["it"], dtype=int),
        status=rows["status"],
        success=np.array(rows["ok"], dtype=bool),
        fallback=np.array(rows["fb"], dtype=bool),
        objective=np.array(rows["obj"], dtype=float),
        max_slack=np.array(rows["slack"], dtype=float),
        y_pred=np.array(rows["pred"]).reshape(n, controller.config.p, ny),
        x=np.array(X), z=np.array(Z), x_hat=np.array(X_hat),
        t_dense=np.array(t_dense), y_dense=np.array(y_dense),
        output_names=names, output_labels=dict(model.output_labels),
        input_names=tuple(model.u_names) or tuple(f"u{i}" for i in range(model.nu)),
        controlled=tuple(controller.config.controlled),
        stop_reason=stop_reason, wall_time=time.perf_counter() - t_start,
    )
