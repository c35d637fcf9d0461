"""What a closed-loop run produced: :class:`ClosedLoopResult`, its tables and summary.

A result is built from *step records* (one dict per completed NMPC step, see
:func:`ClosedLoopResult.from_records`); the same records are what
:mod:`lionmpc.control.recording` streams to disk, so a result read back with
:meth:`ClosedLoopResult.load` is the one the run held in memory.

Plant truth [decision]: per step k the dense plant trajectory holds the *right limit*
at ``t_k`` (the input ``u_k`` just applied, algebraic states jumped; the instant the
per-sample table holds) followed by the plant's ``substeps`` points inside
``(t_k, t_k + dt]``, the last one being the left limit at ``t_{k+1}`` (still under
``u_k``). So every time ``t_k`` (k >= 1) appears twice, once per input; the
``Step [-]`` column tells which. The rested state before ``t_0`` (under the input
``u0`` applied before the run) is not part of the trajectory: the run does not
control it. :meth:`violation` and :meth:`summary` use these points.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: the outcomes of a run (``ClosedLoopResult.outcome``). ``"recording failed"``: the
#: ``record=`` folder could not be written (e.g. disk full); the steps so far are kept in
#: memory and, up to the failed write, on disk.
OUTCOMES = ("completed", "stop condition", "interrupted", "plant failed", "estimator failed",
            "controller failed", "callback failed", "recording failed")

#: outcome of a result loaded from a record whose run never finished (killed, crashed):
#: its ``run.json`` still says ``"running"``. Such a record can be resumed.
INCOMPLETE = "incomplete"


def _unit(label: str) -> str:
    m = re.search(r"\[[^\]]*\]\s*$", label)
    return m.group(0) if m else "[-]"


@dataclass
class ClosedLoopResult:
    """Everything a closed-loop run produced, per sample and between samples.

    Per completed step k = 0..N-1 (the interval [t_k, t_k + dt)):
        t: sample times t_k [s], shape (N,).
        u: applied input over the interval (as passed to the plant), shape (N, nu).
        y: plant outputs at t_k with the input applied from t_k (the right limit;
            algebraic states jump with the input), shape (N, ny).
        setpoint: ``v_set(t_k)``, shape (N, n_v).
        solve_time: wall time of the NMPC solve [s]; step_time: wall time of the whole
            step (estimate, solve, plant) [s]; iterations; status; success;
        fallback: the fallback input was applied (failed solve or missed deadline);
        reason: why (``ControlMove.reason``, "" when no fallback).
        clipped: the input had to be clipped to the input bounds.
        deadline_missed: the solve exceeded the controller's wall-time budget.
        plan: the optimizer's raw plan ``StepSolution.U`` before any clipping, (N, p, nu).
        plan_violation: how far ``plan`` lies outside the input bounds (input units,
            0 when inside), computed here from ``plan`` and the bounds, (N,).
        prediction_error: output name -> (N,) largest |prediction - IDAS| of the step
            (NaN where the controller did not check it).
        objective, max_slack: optimal cost and largest soft-constraint relaxation.
        y_pred: predicted outputs at the p sample points of each step, (N, p, ny).
        x, z: plant states at t_0..t_N (row 0 consistent with ``u0``; rows k >= 1 at
            the end of interval k-1), (N+1, n).
        x_hat: the controller's state estimate at t_k, (N, nx of the controller model).
        y_hat: the controller model's outputs at the estimate (``x_hat`` with its
            algebraic state consistent with ``u``, the input applied from t_k: the instant
            ``y`` holds), (N, n_hat) with names ``estimate_names``; NaN where they could
            not be evaluated. With state feedback the estimate is the (mapped) plant
            state, so e.g. the estimated SOC is the plant's SOC seen by the model.
        backoff: bounded output name -> (N,) back-off of its bounds [output units]
            (``StepSolution.backoff``; 0 without a covariance, NaN in old records).
        estimator: name -> (N,) the estimator's ``diagnostics()`` after each update
            (output feedback with an estimator that has them; e.g. ``"NIS"``).
    Between samples (the plant truth; see the module docstring):
        t_dense, y_dense, k_dense: times [s], plant outputs and the step index of each
            dense point, shapes (M,), (M, ny), (M,); ``u[k_dense]`` is the input there.
    Run:
        outcome: one of :data:`OUTCOMES` (or :data:`INCOMPLETE` when loaded from a record
            that never finished); stop_reason: human text (None only for "completed");
        interrupted: ``"SIGINT"``/``"SIGTERM"`` when a signal stopped the run, else None;
        n_requested: steps asked for; dt: sampling time [s]; wall_time [s];
        output_names, output_labels, input_names, controlled, prediction_names; meta.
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
    k_dense: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    reason: list[str] = field(default_factory=list)
    clipped: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    deadline_missed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    plan: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 1)))
    plan_violation: np.ndarray = field(default_factory=lambda: np.zeros(0))
    prediction_error: dict[str, np.ndarray] = field(default_factory=dict)
    step_time: np.ndarray = field(default_factory=lambda: np.zeros(0))
    y_hat: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    estimate_names: tuple[str, ...] = ()
    estimate_labels: dict[str, str] = field(default_factory=dict)
    backoff: dict[str, np.ndarray] = field(default_factory=dict)
    estimator: dict[str, np.ndarray] = field(default_factory=dict)
    outcome: str = "completed"
    interrupted: str | None = None
    n_requested: int = 0
    dt: float = float("nan")
    first_step: int = 0

    # ----- construction ----------------------------------------------------------------
    @classmethod
    def from_records(
        cls, records: Sequence[Mapping[str, Any]], *, x0: np.ndarray, z0: np.ndarray,
        output_names: Sequence[str], output_labels: Mapping[str, str],
        input_names: Sequence[str], controlled: Sequence[str],
        prediction_names: Sequence[str], p: int, nu: int, nx_hat: int, dt: float,
        n_requested: int, outcome: str, stop_reason: str | None,
        interrupted: str | None = None, wall_time: float = 0.0,
        meta: Mapping[str, Any] | None = None, first_step: int = 0,
        estimate_names: Sequence[str] = (), estimate_labels: Mapping[str, str] | None = None,
        bounded_outputs: Sequence[str] = (), estimator_keys: Sequence[str] | None = None,
    ) -> ClosedLoopResult:
        """Assemble a result from per-step records (as built by ``run_closed_loop`` and
        stored in a record's ``checkpoint.jsonl``); ``first_step`` is the step index of
        ``records[0]`` (non-zero only for the one-step pieces a record streams).
        Records without ``y_hat``, ``backoff`` or ``estimator`` (format 1) give NaN and
        no estimator columns. ``estimator_keys``: the estimator diagnostics to keep (a
        fixed column set, so streamed CSV rows match their header; missing ones NaN);
        ``None``: every key the records hold."""
        n, ny, n_v = len(records), len(output_names), len(controlled)

        def arr(key: str, shape: tuple[int, ...], dtype: Any = float) -> np.ndarray:
            return np.array([r[key] for r in records], dtype=dtype).reshape(shape)

        x0 = np.ravel(np.asarray(x0, dtype=float))
        z0 = np.ravel(np.asarray(z0, dtype=float))
        X = [x0] + [np.ravel(r["x_end"]) for r in records]
        Z = [z0] + [np.ravel(r["z_end"]) for r in records]
        td = [np.ravel(r["t_dense"]) for r in records]
        kd = [np.full(len(a), first_step + i, dtype=int) for i, a in enumerate(td)]
        yd = [np.asarray(r["y_dense"], dtype=float).reshape(-1, ny) for r in records]
        pe = {name: np.array([float(r["prediction_error"].get(name, np.nan))
                              for r in records]) for name in prediction_names}
        n_hat = len(estimate_names)
        y_hat = np.array([np.ravel(np.asarray(r.get("y_hat", np.full(n_hat, np.nan)),
                                              dtype=float)) for r in records],
                         dtype=float).reshape(n, n_hat)
        backoff = {}
        for j, name in enumerate(bounded_outputs):
            backoff[name] = np.array([float(np.ravel(r["backoff"])[j]) if "backoff" in r
                                      else np.nan for r in records])
        est_keys = (list(dict.fromkeys(k for r in records for k in r.get("estimator", {})))
                    if estimator_keys is None else list(estimator_keys))
        estimator = {}
        for key in est_keys:
            vals = [r.get("estimator", {}).get(key, np.nan) for r in records]
            numeric = all(isinstance(v, int | float | np.number) for v in vals)
            estimator[key] = np.array(vals, dtype=float if numeric else object)
        meta = dict(meta or {})
        meta["prediction_names"] = list(prediction_names)
        return cls(
            t=arr("t", (n,)), u=arr("u", (n, nu)), y=arr("y", (n, ny)),
            setpoint=arr("setpoint", (n, n_v)), solve_time=arr("solve_time", (n,)),
            iterations=arr("iterations", (n,), int), status=[str(r["status"]) for r in records],
            success=arr("success", (n,), bool), fallback=arr("fallback", (n,), bool),
            objective=arr("objective", (n,)), max_slack=arr("max_slack", (n,)),
            y_pred=arr("y_pred", (n, p, ny)), x=np.array(X), z=np.array(Z),
            x_hat=arr("x_hat", (n, nx_hat)),
            t_dense=np.concatenate(td) if td else np.zeros(0),
            y_dense=np.concatenate(yd) if yd else np.zeros((0, ny)),
            k_dense=np.concatenate(kd) if kd else np.zeros(0, dtype=int),
            output_names=tuple(output_names), output_labels=dict(output_labels),
            input_names=tuple(input_names), controlled=tuple(controlled),
            reason=[str(r["reason"]) for r in records], clipped=arr("clipped", (n,), bool),
            deadline_missed=arr("deadline_missed", (n,), bool), plan=arr("plan", (n, p, nu)),
            plan_violation=arr("plan_violation", (n,)), prediction_error=pe,
            step_time=arr("step_time", (n,)), y_hat=y_hat,
            estimate_names=tuple(estimate_names), estimate_labels=dict(estimate_labels or {}),
            backoff=backoff, estimator=estimator, outcome=outcome, stop_reason=stop_reason,
            interrupted=interrupted, n_requested=int(n_requested), dt=float(dt),
            wall_time=float(wall_time), meta=meta, first_step=int(first_step),
        )

    @classmethod
    def load(cls, path: str | Path) -> ClosedLoopResult:
        """Read a run recorded with ``run_closed_loop(..., record=path)`` back.

        Every step whose checkpoint line is complete is returned (a torn last line,
        from a run killed mid-write, is dropped). A run that never finished (its
        ``run.json`` still says ``"running"``) comes back with outcome
        :data:`INCOMPLETE` and a stop reason saying so.
        """
        from lionmpc.control.recording import load_record

        return load_record(path)

    # ----- access ----------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        """Number of completed NMPC steps."""
        return len(self.t)

    @property
    def completed(self) -> bool:
        """True only when every requested step ran (outcome ``"completed"``)."""
        return self.outcome == "completed"

    @property
    def u_dense(self) -> np.ndarray:
        """Applied input at each dense point, (M, nu)."""
        if not len(self.k_dense):
            return np.zeros((0, self.u.shape[1]))
        return self.u[self.k_dense - self.first_step]

    def output(self, name: str, dense: bool = False) -> np.ndarray:
        """One plant output per step (or on the dense grid with ``dense=True``)."""
        try:
            i = self.output_names.index(name)
        except ValueError:
            raise KeyError(f"unknown output {name!r}; known: {self.output_names}") from None
        return (self.y_dense if dense else self.y)[:, i]

    def violation(self, name: str, lower: float = -np.inf, upper: float = np.inf) -> dict:
        """How often and by how much the *plant* output left ``[lower, upper]``.

        Uses the dense plant trajectory (right limit at each t_k and the substep
        points). Returns ``max_above`` and ``max_below`` (>= 0, output units),
        ``n_points`` outside, ``fraction`` of the dense points outside, and
        ``time_outside`` [s]: the trapezoidal integral of the outside-indicator over each
        interval's dense points (a segment with one end outside counts half).
        """
        y = self.output(name, dense=True)
        above = np.maximum(y - upper, 0.0)
        below = np.maximum(lower - y, 0.0)
        out = ((above > 0) | (below > 0)).astype(float)
        same = np.diff(self.k_dense) == 0
        seg = np.diff(self.t_dense) * 0.5 * (out[1:] + out[:-1])
        return {"max_above": float(above.max(initial=0.0)),
                "max_below": float(below.max(initial=0.0)),
                "n_points": int(out.sum()), "fraction": float(out.mean()) if out.size else 0.0,
                "time_outside": float(seg[same].sum()) if seg.size else 0.0}

    def timing(self) -> dict[str, float]:
        """Min, median and max NMPC solve time per step [s]."""
        st = self.solve_time[np.isfinite(self.solve_time)]
        if not st.size:
            return {"min": np.nan, "median": np.nan, "max": np.nan}
        return {"min": float(st.min()), "median": float(np.median(st)), "max": float(st.max())}

    def summary(self) -> dict[str, Any]:
        """The run in one flat dict (keys with units), for reports and the sidecar JSON.

        ``Min/Max <output label>`` come from the dense plant trajectory (the exported
        ``to_dense_frame``), not from the per-sample table. ``Failed steps``: steps whose
        solve did not succeed; ``Fallback time [s]``: fallback steps times ``dt``.
        Solve and step times: median, 95th percentile and max [s] (NaN without steps).
        """
        s: dict[str, Any] = {"Outcome": self.outcome, "Stop reason": self.stop_reason,
                             "Interrupted by": self.interrupted,
                             "Steps completed": self.n_steps,
                             "Steps requested": self.n_requested,
                             "Simulated time [s]": float(self.n_steps * self.dt)}
        for j, name in enumerate(self.output_names):
            label = self.output_labels.get(name, name)
            col = self.y_dense[:, j] if len(self.y_dense) else np.zeros(0)
            s[f"Min {label}"] = float(col.min()) if col.size else float("nan")
            s[f"Max {label}"] = float(col.max()) if col.size else float("nan")
        s["Failed steps"] = int((~self.success).sum())
        s["Fallback steps"] = int(self.fallback.sum())
        s["Fallback time [s]"] = float(self.fallback.sum() * self.dt)
        s["Deadline misses"] = int(self.deadline_missed.sum())
        s["Clipped inputs"] = int(self.clipped.sum())
        pv = self.plan_violation[np.isfinite(self.plan_violation)]
        s["Max plan violation [input units]"] = float(pv.max(initial=0.0))
        for key, vals in (("NMPC solve time", self.solve_time), ("Step time", self.step_time)):
            v = vals[np.isfinite(vals)]
            for stat, fn in (("median", np.median), ("p95", lambda a: np.percentile(a, 95)),
                             ("max", np.max)):
                s[f"{key} {stat} [s]"] = float(fn(v)) if v.size else float("nan")
        s["Wall time [s]"] = float(self.wall_time)
        return s

    # ----- tables ----------------------------------------------------------------------
    def _input_columns(self, u: np.ndarray) -> dict[str, Any]:
        cols: dict[str, Any] = {}
        for j, name in enumerate(self.input_names):
            label = self.output_labels.get(name, name)
            key = label if label.lower().startswith("applied") else f"Applied {label}"
            cols[key] = u[:, j]
        return cols

    def _plant_columns(self, y: np.ndarray) -> dict[str, Any]:
        return {f"Plant {self.output_labels.get(name, name)}": y[:, j]
                for j, name in enumerate(self.output_names) if name not in self.input_names}

    def to_frame(self) -> Any:
        """A tidy pandas DataFrame, one row per completed step, columns with units.

        Plant outputs are the right limits at t_k; ``Estimated <label>`` the controller
        model's outputs at the estimate (the same instant); ``Back-off <label>`` the
        tightening of each bounded output's bounds; ``Estimator <key>`` the estimator's
        diagnostics (output feedback); ``NMPC plan i <input>`` is the optimizer's raw
        (unclipped) move i of the step's plan. ``NMPC iterations [-]`` is NaN (an empty
        cell in the CSV) where the solver reported no count (``iterations`` -1: the
        compiled collocation step, :mod:`lionmpc.control.compiled`).
        """
        import pandas as pd

        cols: dict[str, Any] = {"Step [-]": self.first_step + np.arange(self.n_steps),
                                "Time [s]": self.t}
        cols.update(self._input_columns(self.u))
        cols.update(self._plant_columns(self.y))
        for j, name in enumerate(self.estimate_names):
            if name not in self.input_names:
                cols[f"Estimated {self.estimate_labels.get(name, name)}"] = self.y_hat[:, j]
        for j, name in enumerate(self.controlled):
            cols[f"Setpoint {self.output_labels.get(name, name)}"] = self.setpoint[:, j]
        cols["NMPC solve time [s]"] = self.solve_time
        cols["Step time [s]"] = self.step_time
        it = np.asarray(self.iterations)
        cols["NMPC iterations [-]"] = np.where(it < 0, np.nan, it) if np.any(it < 0) else it
        cols["NMPC status"] = self.status
        cols["NMPC success"] = self.success
        cols["Fallback input used"] = self.fallback
        cols["Fallback reason"] = self.reason
        cols["Input clipped"] = self.clipped
        cols["Deadline missed"] = self.deadline_missed
        unit = _unit(self.output_labels.get(self.input_names[0], "")) if len(
            self.input_names) == 1 else "[input units]"
        cols[f"NMPC plan violation {unit}"] = self.plan_violation
        cols["Max soft-constraint slack"] = self.max_slack
        for name, err in self.prediction_error.items():
            cols[f"NMPC prediction error {self.output_labels.get(name, name)}"] = err
        for name, b in self.backoff.items():
            cols[f"Back-off {self.output_labels.get(name, name)}"] = b
        for key, vals in self.estimator.items():
            cols[f"Estimator {key}"] = vals
        for i in range(self.plan.shape[1]):
            for j, name in enumerate(self.input_names):
                cols[f"NMPC plan {i + 1} {self.output_labels.get(name, name)}"] = \
                    self.plan[:, i, j]
        return pd.DataFrame(cols)

    def to_dense_frame(self) -> Any:
        """The plant truth as a DataFrame: ``Step [-]``, ``Time [s]``, the applied input
        and every plant output at every dense point (see the module docstring). An
        output that is an input itself (e.g. ``I_app``) appears once, as the applied
        input."""
        import pandas as pd

        cols: dict[str, Any] = {"Step [-]": self.k_dense, "Time [s]": self.t_dense}
        cols.update(self._input_columns(self.u_dense))
        cols.update(self._plant_columns(self.y_dense))
        return pd.DataFrame(cols)

    def sidecar(self) -> dict[str, Any]:
        """Outcome, stop reason and :meth:`summary` as a JSON-ready dict."""
        return {"outcome": self.outcome, "stop_reason": self.stop_reason,
                "interrupted": self.interrupted, "n_steps_done": self.n_steps,
                "n_steps_requested": self.n_requested, "summary": self.summary()}

    def to_csv(self, path: str | Path) -> Path:
        """Write both tables and the sidecar; returns the per-sample path.

        ``path`` gets :meth:`to_frame`; ``<stem>-dense.csv`` beside it gets
        :meth:`to_dense_frame`; ``<stem>.json`` gets :meth:`sidecar` (outcome, stop
        reason, summary), so a partial run never looks complete.
        """
        from lionmpc._validation import frame_to_csv
        from lionmpc.control.recording import json_safe

        path = Path(path)
        frame_to_csv(self.to_frame(), path)
        frame_to_csv(self.to_dense_frame(), dense_path_for(path))
        sidecar_path_for(path).write_text(json.dumps(json_safe(self.sidecar()), indent=2) + "\n",
                                          encoding="utf-8")
        return path


def dense_path_for(path: str | Path) -> Path:
    """Where :meth:`ClosedLoopResult.to_csv` writes the dense table for ``path``."""
    path = Path(path)
    return path.with_name(f"{path.stem}-dense.csv")


def sidecar_path_for(path: str | Path) -> Path:
    """Where :meth:`ClosedLoopResult.to_csv` writes the sidecar JSON for ``path``."""
    return Path(path).with_suffix(".json")
