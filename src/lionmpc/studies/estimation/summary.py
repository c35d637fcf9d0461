"""The study's numbers, from the tables it writes: :func:`run_metrics` per run, the
summary table against the issue's targets (:data:`~.config.TARGETS`).

Definitions [decision]:

* Initial SOC error: ``|guess - plant SOC at t = 0|`` (30 points); the error "after the
  1st update" is the one at the first sample, after the estimator has seen the first
  measured voltage.
* SOC error after 10 min: the largest ``|Estimated - Plant State of charge|`` over the
  samples at ``t >= 600 s`` (``EstimationStudy.t_settle``; ``--quick``: 120 s), so the
  target means: within 2 points from 10 min on;
  at the end: at the last sample. SOC points [%].
* Time to 95 % SOC: the plant's dense trajectory, first crossing, linear between points;
  compared with the full-state-feedback charge of the same case:
  ``|t95 - t95_state| / t95_state``.
* Min eta_plating, max V: the plant's dense trajectory (between samples too); the
  plating target is judged relative to the run's bound: ``min eta_plating - eta_min >=
  -2 mV`` (``eta_min`` = 0 but in the plating charges).
* Mean NIS from 10 min on (a consistent filter: about 1 for one measured output).

Open-loop runs are not controlled: their plant bounds are shown but not judged (n/a).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lionmpc.studies._report import markdown_table
from lionmpc.studies.estimation.config import T_SETTLE_S, TARGETS
from lionmpc.studies.estimation.runs import (
    COL_ETA,
    COL_ETA_HAT,
    COL_NIS,
    COL_SOC,
    COL_SOC_HAT,
    COL_T,
    COL_UPDATE,
    COL_V,
    STATE,
    EstimationRun,
)
from lionmpc.studies.p2d.runs import time_to_level


def run_metrics(steps: Any, dense: Any, t95_ref: float = float("nan"),
                t_settle: float = T_SETTLE_S) -> dict[str, float]:
    """The numbers of one run from its per-sample and dense tables (see the module
    docstring); NaN where a number does not exist (no sample after 10 min, 95 % never
    reached, no reference)."""
    t = steps[COL_T].to_numpy(dtype=float)
    err = steps[COL_SOC_HAT].to_numpy(dtype=float) - steps[COL_SOC].to_numpy(dtype=float)
    late = t >= t_settle
    td = dense[COL_T].to_numpy(dtype=float)
    t95 = time_to_level(td, dense[COL_SOC].to_numpy(dtype=float), 95.0)
    out = {
        "soc_err_0": float(abs(err[0])) if err.size else float("nan"),
        "soc_err_10min": float(np.max(np.abs(err[late]))) if late.any() else float("nan"),
        "soc_err_end": float(abs(err[-1])) if err.size else float("nan"),
        "t95_s": t95,
        "t95_rel": float(abs(t95 - t95_ref) / t95_ref) if np.isfinite(t95_ref) else
        float("nan"),
        "eta_min_V": float(dense[COL_ETA].min()),
        "V_max_V": float(dense[COL_V].max()),
        "duration_s": float(td[-1]) if td.size else float("nan"),
        "final_SOC": float(dense[COL_SOC].iloc[-1]),
    }
    if COL_ETA_HAT in steps:
        e = steps[COL_ETA_HAT].to_numpy(dtype=float) - steps[COL_ETA].to_numpy(dtype=float)
        out["eta_err_end_V"] = float(abs(e[-1])) if e.size else float("nan")
    if COL_NIS in steps and late.any():
        nis = steps[COL_NIS].to_numpy(dtype=float)[late]
        out["nis_mean"] = float(np.nanmean(nis)) if np.isfinite(nis).any() else float("nan")
    if COL_UPDATE in steps:
        upd = steps[COL_UPDATE].to_numpy(dtype=float)
        out["update_median_s"] = float(np.median(upd)) if upd.size else float("nan")
        out["update_max_s"] = float(np.max(upd)) if upd.size else float("nan")
    return out


def state_reference(runs: list[EstimationRun]) -> dict[str, float]:
    """case -> time to 95 % SOC of its full-state-feedback charge [s]."""
    out = {}
    for r in runs:
        if r.mode == "charge" and r.estimator == STATE:
            out[r.case] = time_to_level(r.dense[COL_T].to_numpy(dtype=float),
                                        r.dense[COL_SOC].to_numpy(dtype=float), 95.0)
    # without a covariance there is nothing to back off: one state-feedback charge serves
    # the plating case with and without back-off
    if "plating" in out:
        out.setdefault("plating-nobackoff", out["plating"])
    return out


def verdict(run: EstimationRun, m: dict[str, float]) -> tuple[str, list[str]]:
    """``"pass"``/``"FAIL"`` against :data:`TARGETS` and the failed targets' names;
    only the targets that apply (SOC errors: estimator runs; bounds and t95: charges).
    A number that does not exist (NaN) fails its target."""
    checks: list[tuple[str, bool]] = []
    if run.estimator != STATE:
        checks += [("SOC err 10 min", m["soc_err_10min"] <= TARGETS["soc_err_10min"]),
                   ("SOC err end", m["soc_err_end"] <= TARGETS["soc_err_end"])]
    if run.mode == "charge":
        checks += [("eta_plating", m["eta_min_V"] - run.eta_min >= TARGETS["eta_min_V"]),
                   ("V", m["V_max_V"] <= TARGETS["V_max_V"])]
        if run.estimator != STATE:
            checks.append(("t95", m["t95_rel"] <= TARGETS["t95_rel"]))
    if run.health.outcome == "failed":
        checks.append(("run failed", False))
    failed = [name for name, ok in checks if not ok]
    return ("pass" if not failed else "FAIL"), failed


def _f(v: float, fmt: str, scale: float = 1.0) -> str:
    return "n/a" if not np.isfinite(v) else format(v * scale, fmt)


def summary_rows(runs: list[EstimationRun], t_settle: float = T_SETTLE_S
                 ) -> list[dict[str, Any]]:
    """One dict per run: identity, :func:`run_metrics`, verdict (for the JSON too)."""
    ref = state_reference(runs)
    out = []
    for r in runs:
        m = run_metrics(r.steps, r.dense, ref.get(r.case, float("nan"))
                        if r.mode == "charge" and r.estimator != STATE else float("nan"),
                        t_settle)
        status, failed = verdict(r, m)
        soc = r.steps[COL_SOC].to_numpy(dtype=float)
        m["soc_err_initial"] = (float(abs(r.soc_guess - soc[0]))
                                if soc.size and r.estimator != STATE else float("nan"))
        out.append({"run": r.name, "mode": r.mode, "case": r.case, "estimator": r.estimator,
                    "bias": r.bias, "soc_guess": r.soc_guess, "I_max": r.I_max,
                    "outcome": r.health.outcome, **m, "eta_bound_V": r.eta_min,
                    "eta_margin_V": m["eta_min_V"] - r.eta_min, "verdict": status,
                    "failed_targets": failed})
    return out


HEADER = ["run", "estimator", "bias", "SOC guess [%]", "initial SOC err [pt]",
          "SOC err after 1st update [pt]", "SOC err >= 10 min [pt]", "SOC err end [pt]",
          "t95 [s]", "t95 off state feedback [%]", "min eta_plating [mV]",
          "min eta_plating - eta_min [mV]", "max V [V]", "mean NIS >= 10 min", "verdict"]


def summary_table(rows: list[dict[str, Any]]) -> str:
    """The markdown summary table (first column: the run name = its CSV stem)."""
    lines = []
    for s in rows:
        charge = s["mode"] == "charge"
        est = s["estimator"] != STATE
        lines.append([
            s["run"], s["estimator"], s["bias"] if est else "-",
            _f(s["soc_guess"], ".0f") if est else "-",
            _f(s.get("soc_err_initial", float("nan")), ".1f") if est else "-",
            _f(s["soc_err_0"], ".2f") if est else "-",
            _f(s["soc_err_10min"], ".2f") if est else "-",
            _f(s["soc_err_end"], ".2f") if est else "-",
            _f(s["t95_s"], ".0f") if charge else "-",
            _f(s["t95_rel"], ".1f", 100.0) if charge and est else "-",
            _f(s["eta_min_V"], ".2f", 1e3) + ("" if charge else " (n/a)"),
            _f(s["eta_margin_V"], "+.2f", 1e3) if charge else "-",
            _f(s["V_max_V"], ".4f") + ("" if charge else " (n/a)"),
            _f(s.get("nis_mean", float("nan")), ".2f") if est else "-",
            s["verdict"] + (f" ({', '.join(s['failed_targets'])})" if s["failed_targets"]
                            else "")])
    return markdown_table(HEADER, lines)


def targets_text() -> str:
    t = TARGETS
    return (f"Targets (issue 11): SOC error <= {t['soc_err_10min']:g} points from 10 min on "
            f"and <= {t['soc_err_end']:g} point at the end; plant eta_plating >= "
            f"{t['eta_min_V'] * 1e3:g} mV (relative to the charge's plating bound eta_min: "
            f"min eta_plating - eta_min) and V <= {t['V_max_V']:g} V on the dense "
            f"trajectory; time to 95 % SOC within {t['t95_rel']:.0%} of full state "
            "feedback. Open-loop runs: the SOC targets only (their current is not "
            "controlled).\n")
