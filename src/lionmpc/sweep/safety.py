"""The answer of a tuning sweep: the safe region of the tuning grid and its fastest
tunings, from the sweep's rows (:func:`safe_tunings`, :func:`study_answer`).

One row of the dataset is one finished closed loop (``lionmpc.sweep.schema``): its
axis values (``"tuning.p"``, ``"mismatch.Ds_p [%]"``, ...), its status and reason, and
its summary metrics measured on the PLANT's dense trajectory ("Min lithium plating
overpotential [V]", "Max cell voltage [V]", "Time to 95 % SOC [s]", ...).
A *tuning* is one combination of the axes that are not plant mismatch (every axis
not under ``mismatch.``: p, m, dt, weights, ...); its *plants* are the rows with the
same tuning and different mismatch values.

The safe region [decision]: a tuning is *safe* when every one of its plants ran its
course with a healthy controller (status ``completed``) with
``eta_plating >= eta_min - tol`` and ``V <= V_max + tol`` on the plant's dense
trajectory. ``tol`` is 0.1 mV by default: the plant's IDAS runs at reltol = abstol =
1e-5 (``lionmpc.models.p2d`` DEFAULT_OPTIONS), about 0.04 mV on 4.2 V, so a smaller
miss cannot be told from the integrator's error, and a larger one is a violation.
A ``failed`` plant makes its tuning not safe (nothing is proven about it), and so does
a ``degraded`` one (the controller failed on more than 5 % of the steps: the
fallback, not the tuning, drove the cell). ``stopped`` rows (interrupted) are points
still to run. A tuning with fewer plants than the sweep has (a partial, resumable
dataset) is "safe so far": reported apart, never as proven.

The fastest safe tuning [decision]: the smallest WORST-CASE time to 95 % SOC over the
tuning's plants (a tuning is as fast as its slowest mismatched plant); a plant that
never reaches 95 % gives the tuning an infinite time.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from lionmpc.sweep.report_figures import num_text, short_name

T95 = "Time to 95 % SOC [s]"
T80 = "Time to 80 % SOC [s]"
T99 = "Time to 99 % SOC [s]"
ETA = "Min lithium plating overpotential [V]"
VMAX = "Max cell voltage [V]"
#: the status of a closed loop that ran its course with a healthy controller
STATUS_OK = "completed"
#: ran its course, but the controller failed on > 5 % of the steps (metrics valid)
STATUS_DEGRADED = "degraded"
#: interrupted before it ran its course: not a result (a resumed sweep runs it again)
STATUS_STOPPED = "stopped"
#: the axis sections that are the plant (mismatch grids, random draws): everything
#: else is part of a tuning
PLANT_PREFIXES = ("mismatch.", "random.")
#: sections of a sweep's axis columns (the charge configuration's and the plant's)
AXIS_SECTIONS = ("cell.", "objective.", "constraints.", "tuning.", "start.", "feedback.",
                 "run.", *PLANT_PREFIXES)
#: the safe region's tolerance on both bounds [V] (module docstring)
TOL = 1e-4

# the safe-region table's columns
PLANTS = "Plants run"
FAILED = "Plants failed"
WORST_ETA = "Worst minimum plating overpotential [V]"
WORST_V = "Worst maximum voltage [V]"
WORST_T95 = "Worst time to 95 % SOC [s]"
MEDIAN_T95 = "Median time to 95 % SOC [s]"
SAFE = "Safe"
COMPLETE = "Complete"
WHY = "Why not safe"


@dataclass(frozen=True)
class SafetyBounds:
    """The bounds a safe tuning keeps on every plant's dense trajectory.

    Attributes:
        eta_min: lower bound on the plating overpotential [V] (0: no plating).
        v_max: upper bound on the cell voltage [V].
        tol: tolerance on both [V] (module docstring: 0.1 mV).
    """

    eta_min: float = 0.0
    v_max: float = 4.2
    tol: float = TOL

    def __post_init__(self) -> None:
        for name in ("eta_min", "v_max", "tol"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"SafetyBounds.{name} must be finite, got "
                                 f"{getattr(self, name)!r}")
        if self.tol < 0:
            raise ValueError(f"SafetyBounds.tol must be >= 0 V, got {self.tol!r}")


def axis_columns(frame: pd.DataFrame) -> list[str]:
    """The sweep's axis columns of ``frame`` (``"<section>.<name>"``), in frame order."""
    return [c for c in frame.columns if str(c).startswith(AXIS_SECTIONS)]


def mismatch_columns(frame: pd.DataFrame) -> list[str]:
    """The axis columns that are plant mismatch."""
    return [c for c in axis_columns(frame) if str(c).startswith(PLANT_PREFIXES)]


def tuning_columns(frame: pd.DataFrame) -> list[str]:
    """The axis columns that make a tuning (every axis that is not mismatch)."""
    return [c for c in axis_columns(frame) if not str(c).startswith(PLANT_PREFIXES)]


def tuning_axis(cols: Sequence[str], key: str) -> str | None:
    """The column of tuning option ``key`` among ``cols`` (``"dt"`` -> ``"tuning.dt [s]"``),
    None when the sweep does not vary it."""
    for c in cols:
        if str(c).split(" [")[0] == f"tuning.{key}":
            return str(c)
    return None


def is_ok(frame: pd.DataFrame) -> pd.Series:
    """Rows whose closed loop ran its course (metrics valid): completed or degraded."""
    return frame["status"].astype(str).isin((STATUS_OK, STATUS_DEGRADED))


def final_rows(frame: pd.DataFrame) -> pd.DataFrame:
    """The rows that are results (``"stopped"`` rows are points still to run)."""
    return frame[frame["status"].astype(str) != STATUS_STOPPED]


def safe_tunings(frame: pd.DataFrame, bounds: SafetyBounds | None = None,
                 n_plants: int | None = None) -> pd.DataFrame:
    """One row per tuning: its worst plating margin, voltage and charge time over its
    plants, and whether it is safe (module docstring), sorted safe-and-complete first,
    then safe so far, then the rest, each by worst-case time to 95 % SOC.

    Args:
        frame: the sweep's rows (one per closed loop).
        bounds: the bounds and tolerance (default: eta_plating >= 0, V <= 4.2 V, 0.1 mV).
        n_plants: how many plants each tuning should have (default: the number of
            distinct mismatch combinations in ``frame``, 1 without mismatch axes).

    Returns:
        a DataFrame with the tuning columns and ``Plants run``, ``Plants failed``,
        ``Worst minimum plating overpotential [V]``, ``Worst maximum voltage [V]``,
        ``Worst time to 95 % SOC [s]`` (inf: a plant never reached it),
        ``Median time to 95 % SOC [s]``, ``Safe``, ``Complete`` and ``Why not safe``.
    """
    b = bounds or SafetyBounds()
    missing = [c for c in ("status", ETA, VMAX, T95) if c not in frame.columns]
    if missing:
        raise ValueError(f"safe_tunings: the frame lacks the columns {missing}")
    frame = final_rows(frame)
    tcols = tuning_columns(frame)
    mcols = mismatch_columns(frame)
    if n_plants is None:
        n_plants = int(frame[mcols].drop_duplicates().shape[0]) if mcols else 1
    if n_plants < 1:
        raise ValueError(f"safe_tunings: n_plants must be >= 1, got {n_plants}")
    groups = frame.groupby(tcols, dropna=False, sort=True) if tcols else [((), frame)]
    out: list[dict[str, Any]] = []
    for key, g in groups:
        key = key if isinstance(key, tuple) else (key,)
        ok = is_ok(g)
        good = g[ok]
        n_degraded = int((g["status"].astype(str) == STATUS_DEGRADED).sum())
        t95 = good[T95].astype(float).fillna(np.inf).to_numpy()
        eta = good[ETA].astype(float).to_numpy()
        vmax = good[VMAX].astype(float).to_numpy()
        row: dict[str, Any] = dict(zip(tcols, key, strict=True))
        n_run = int(g[mcols].drop_duplicates().shape[0]) if mcols else int(len(g) > 0)
        row[PLANTS] = n_run
        row[FAILED] = int((~ok).sum())
        row[WORST_ETA] = float(np.min(eta)) if eta.size else np.nan
        row[WORST_V] = float(np.max(vmax)) if vmax.size else np.nan
        row[WORST_T95] = float(np.max(t95)) if t95.size else np.nan
        row[MEDIAN_T95] = float(np.median(t95)) if t95.size else np.nan
        why = []
        if row[FAILED]:
            why.append(f"{row[FAILED]} plant(s) failed")
        if n_degraded:
            why.append(f"controller degraded (> 5 % failed steps) in {n_degraded} plant(s)")
        n_eta = int(np.sum(~(eta >= b.eta_min - b.tol)))  # NaN counts as a violation
        if n_eta:
            why.append(f"eta_plating < {b.eta_min:g} V in {n_eta} plant(s) "
                       f"(worst {1e3 * row[WORST_ETA]:.2f} mV)")
        n_v = int(np.sum(~(vmax <= b.v_max + b.tol)))
        if n_v:
            why.append(f"V > {b.v_max:g} V in {n_v} plant(s) (worst {row[WORST_V]:.4f} V)")
        row[SAFE] = not why and len(good) > 0
        row[COMPLETE] = n_run >= n_plants
        row[WHY] = "; ".join(why) if why else ("" if len(good) else "no finished plant")
        out.append(row)
    res = pd.DataFrame(out, columns=[*tcols, PLANTS, FAILED, WORST_ETA, WORST_V, WORST_T95,
                                     MEDIAN_T95, SAFE, COMPLETE, WHY])
    rank = np.where(res[SAFE] & res[COMPLETE], 0, np.where(res[SAFE], 1, 2))
    res = res.assign(_rank=rank).sort_values(["_rank", WORST_T95, *tcols], kind="stable")
    return res.drop(columns="_rank").reset_index(drop=True)


def study_answer(table_: pd.DataFrame, bounds: SafetyBounds | None = None, n_best: int = 5
                 ) -> dict[str, Any]:
    """The answer of a tuning study from :func:`safe_tunings`' table (made with
    ``bounds``): how many tunings are safe (proven: every plant ran; so far: some plants
    still to run), the ``n_best`` fastest of each, and the unsafe tunings without a
    failed plant closest to the bounds (``"excess"``: the larger of the worst V above
    V_max and the worst eta_plating below eta_min [V])."""
    bounds = bounds or SafetyBounds()
    safe = table_[table_[SAFE] & table_[COMPLETE]]
    so_far = table_[table_[SAFE] & ~table_[COMPLETE]]
    tcols = [c for c in table_.columns if str(c).startswith(AXIS_SECTIONS)]

    def describe(rows: pd.DataFrame) -> list[dict[str, Any]]:
        return [{**{c: r[c] for c in tcols}, WORST_T95: r[WORST_T95],
                 WORST_ETA: r[WORST_ETA], WORST_V: r[WORST_V], PLANTS: r[PLANTS]}
                for _, r in rows.head(n_best).iterrows()]

    unsafe = table_[~table_[SAFE] & (table_[FAILED] == 0)]
    excess = np.maximum(unsafe[WORST_V] - bounds.v_max, bounds.eta_min - unsafe[WORST_ETA])
    closest = unsafe.assign(excess=excess).sort_values(["excess", WORST_T95], kind="stable")
    return {"tunings": len(table_), "safe": len(safe), "safe so far": len(so_far),
            "fastest safe": describe(safe), "fastest safe so far": describe(so_far),
            "closest": [{**d, "excess": float(e)} for d, e in
                        zip(describe(closest), closest["excess"], strict=False)]}


def tuning_label(row: Mapping[str, Any], cols: Sequence[str]) -> str:
    """``"p=4, m=1, dt=30"`` of a tuning row."""
    return ", ".join(f"{short_name(c).split(' [')[0]}={num_text(row[c])}" for c in cols)
