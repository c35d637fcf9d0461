"""The numbers of a report, computed from a run's tables (:class:`RunData`).

Every value is recomputed here from the per-sample and dense tables (the CSV columns),
not copied from a summary written elsewhere, so the report and the data cannot
disagree [decision]:

* times to 80/95/99 % SOC: first crossing of the dense plant SOC, linear between
  dense points (NaN: never reached);
* charge passed: integral of the dense applied current over time. A closed loop holds
  its input over each interval, and the dense point ending each dense sub-interval
  carries that sub-interval's input, so the right-end value is exact there; a
  protocol run (CC-CV: the current varies continuously in the CV phase) uses the
  trapezoidal rule. In ``A.h.m-2`` for a current density in ``A.m-2``, ``A.h`` for
  ``A``; other input units: the integral in ``<unit>.s``;
* max cell voltage, min plating overpotential: over the dense plant trajectory
  (between-sample extremes included);
* violations: dense points beyond a bound by more than :data:`COUNT_TOL` (the CV
  phase holds 4.2 V to ~1e-12 V, which is not a violation) and the largest excess;
  time below the plating bound: widths of the dense sub-intervals that end below it;
* failed / fallback steps, deadline misses: from the per-sample flags;
* NMPC solve time median / 95th percentile / max: from ``NMPC solve time [s]``.

Bounds [decision]: the controller's output bounds from the run's configuration when
known; else the caller's (a study's ``V_max``/``eta_min``); the plating overpotential
is always checked against a lower bound, 0 V (the plating criterion) when none is
known.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from lionmpc.report.data import ETA_LABEL, SOC_LABEL, T_COL, V_LABEL, RunData, label_unit

#: a dense point counts as outside a bound when beyond it by more than this [output
#: units]
COUNT_TOL = 1e-6
SOC_LEVELS = (80.0, 95.0, 99.0)


def time_to_level(t: np.ndarray, y: np.ndarray, level: float) -> float:
    """First time [s] at which ``y`` reaches ``level``, linear between points (NaN if
    never)."""
    idx = np.nonzero(y >= level)[0]
    if not idx.size:
        return float("nan")
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    return float(t[i - 1] + (level - y[i - 1]) / (y[i] - y[i - 1]) * (t[i] - t[i - 1]))


def input_integral(t: np.ndarray, u: np.ndarray, held: bool) -> float:
    """Integral of ``u`` over ``t`` [unit.s]: right-end values (``held``) or trapezoid."""
    dt = np.diff(t)
    if held:
        return float(np.sum(u[1:] * dt))
    return float(np.sum(0.5 * (u[1:] + u[:-1]) * dt))


def resolve_bounds(run: RunData, fallback: Mapping[str, tuple[float, float]] | None = None
                   ) -> dict[str, tuple[float, float]]:
    """label -> (lower, upper) checked in the report (see the module docstring)."""
    bounds = dict(fallback or {})
    bounds.update(run.output_bounds())
    if ETA_LABEL not in bounds or not np.isfinite(bounds[ETA_LABEL][0]):
        hi = bounds.get(ETA_LABEL, (0.0, np.inf))[1]
        bounds[ETA_LABEL] = (0.0, hi)
    return bounds


def _col(frame: Any, name: str) -> np.ndarray:
    return frame[name].to_numpy(dtype=float)


def _flags(frame: Any, name: str) -> np.ndarray:
    if name not in frame.columns:
        return np.zeros(len(frame), dtype=bool)
    col = frame[name]
    if col.dtype == bool:
        return col.to_numpy()
    return col.astype(str).str.lower().isin(("true", "1")).to_numpy()


def charge_key(input_col: str) -> tuple[str, float]:
    """(summary key, factor from [unit.s]) of the charge passed for an input column."""
    unit = label_unit(input_col)
    if unit in ("A.m-2", "A/m2", "A/m^2"):
        return "Charge passed [A.h.m-2]", 1.0 / 3600.0
    if unit == "A":
        return "Charge passed [A.h]", 1.0 / 3600.0
    return f"Input integral [{unit or '-'}.s]", 1.0


def run_summary(run: RunData, bounds: Mapping[str, tuple[float, float]] | None = None
                ) -> dict[str, Any]:
    """The summary table of one run (keys with units; see the module docstring).
    ``bounds``: label -> (lower, upper) used where the run's configuration has none."""
    d = run.dense
    t = _col(d, T_COL)
    s: dict[str, Any] = {"Outcome": run.sidecar.get("outcome") or
                         ("protocol run (no sidecar)" if not run.closed_loop else "unknown"),
                         "Stop reason": run.sidecar.get("stop_reason") or "",
                         "Duration [s]": float(t[-1] - t[0]) if t.size else float("nan")}
    soc = run.plant_column(SOC_LABEL)
    if soc:
        y = _col(d, soc)
        for level in SOC_LEVELS:
            s[f"Time to {level:g} % SOC [s]"] = time_to_level(t, y, level)
        s["Final SOC [%]"] = float(y[-1])
    u_col = run.input_column
    if u_col:
        key, factor = charge_key(u_col)
        s[key] = input_integral(t, _col(d, u_col), held=run.closed_loop) * factor
    checked = resolve_bounds(run, bounds)
    v = run.plant_column(V_LABEL)
    if v:
        s["Max cell voltage [V]"] = float(_col(d, v).max())
    eta = run.plant_column(ETA_LABEL)
    if eta:
        e = _col(d, eta)
        lo = checked[ETA_LABEL][0]
        s["Min plating overpotential [mV]"] = float(e.min()) * 1e3
        s["Plating bound [mV]"] = lo * 1e3
        below = e[1:] < lo
        s["Time below plating bound [s]"] = float(np.diff(t)[below].sum())
    for label, (lo, hi) in checked.items():
        col = run.plant_column(label)
        if not col:
            continue
        y = _col(d, col)
        unit = label_unit(label)
        name = label[: label.rfind("[")].strip() if "[" in label else label
        if np.isfinite(hi):
            above = y - hi
            s[f"{name}: max above {hi:g} {unit}"] = float(max(above.max(), 0.0))
            s[f"{name}: dense points above {hi:g} {unit}"] = int((above > COUNT_TOL).sum())
        if np.isfinite(lo):
            below = lo - y
            s[f"{name}: max below {lo:g} {unit}"] = float(max(below.max(), 0.0))
            s[f"{name}: dense points below {lo:g} {unit}"] = int((below > COUNT_TOL).sum())
    s["Dense points"] = int(t.size)
    if run.closed_loop:
        st = run.steps
        s["NMPC steps"] = len(st)
        s["Failed steps"] = int((~_flags(st, "NMPC success")).sum())
        s["Fallback steps"] = int(_flags(st, "Fallback input used").sum())
        s["Deadline misses"] = int(_flags(st, "Deadline missed").sum())
        solve = _col(st, "NMPC solve time [s]")
        solve = solve[np.isfinite(solve)]
        for stat, fn in (("median", np.median), ("p95", lambda a: np.percentile(a, 95)),
                         ("max", np.max)):
            s[f"NMPC solve time {stat} [ms]"] = float(fn(solve)) * 1e3 if solve.size \
                else float("nan")
    return s
