"""Tables, paragraphs and figures of the P2D NMPC study (pure functions of the runs).

Every number comes from :meth:`ChargeRun.summary` (the dense plant data written to
``<run>-dense.csv``), the per-step closed-loop result, or :class:`RunHealth`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lionmpc.studies._report import fmt_time, markdown_table
from lionmpc.studies.p2d.config import PAPER_TIMES_S, P2DStudy
from lionmpc.studies.p2d.runs import ChargeRun


def plot_charges(runs: list[ChargeRun], path: Path, title: str, study: P2DStudy) -> None:
    """Current, voltage, SOC and plating overpotential vs time, runs overlaid."""
    from lionmpc.plotting import margin_axis, pyplot

    plt = pyplot()
    fig, ax = plt.subplots(4, 1, figsize=(7, 9), sharex=True)
    for run in runs:
        t = run.t / 60.0
        ax[0].plot(t, run.I_app, label=run.name)
        ax[1].plot(t, run.V, label=run.name)
        if run.setpoint is not None:
            ts, sp = run.setpoint
            ax[1].plot(ts / 60.0, sp, ":", color="gray", label=f"{run.name} setpoint",
                       drawstyle="steps-post")
        ax[2].plot(t, run.SOC, label=run.name)
        ax[3].plot(t, run.eta_plating * 1e3, label=run.name)
    ax[1].axhline(study.V_max, ls="--", color="k", lw=0.8)
    # the plating margin near its bound, not a 0-800 mV axis that hides it
    margin_axis(ax[3], np.concatenate([r.eta_plating for r in runs]), study.eta_min,
                scale=1e3)
    ax[0].set_ylabel("Current density [A.m-2]")
    ax[1].set_ylabel("Cell voltage [V]")
    ax[2].set_ylabel("State of charge [%]")
    ax[3].set_ylabel("Plating overpotential [mV]")
    ax[3].set_xlabel("Time [min]")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    ax[1].legend(fontsize=7)
    ax[0].set_title(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _f(v: float, fmt: str) -> str:
    return "never" if not np.isfinite(v) else format(v, fmt)


def summary_table(runs: list[ChargeRun]) -> str:
    """Markdown table of :meth:`ChargeRun.summary` per run (dense plant data)."""
    rows = []
    for run in runs:
        s = run.summary()
        rows.append([run.name, _f(s["t80_s"], ".0f"), _f(s["t95_s"], ".0f"),
                     _f(s["t99_s"], ".0f"), f"{s['final_SOC']:.2f}",
                     f"{s['eta_min_V'] * 1e3:.2f}", f"{s['t_eta_negative_s']:.0f}",
                     f"{s['V_max_V']:.5f}", f"{s['charge_Ah_m2']:.2f}", run.dense_csv])
    return markdown_table(["run", "t to 80 % [s]", "t to 95 % [s]", "t to 99 % [s]",
                           "final SOC [%]", "min eta_plating [mV]", "time eta < 0 [s]",
                           "max V [V]", "charge [Ah/m2]", "dense data"], rows)


def health_table(runs: list[ChargeRun]) -> str:
    """Per run: steps, failed NMPC steps, fallback steps and time, outcome and stop
    reason ("-" where a CC-CV run has no controller)."""
    rows = []
    for run in runs:
        h = run.health
        if h is None:
            continue
        if h.controller:
            counts = [f"{h.n_steps}", f"{h.failed_steps}", f"{h.failed_share * 100:.1f}",
                      f"{h.fallback_steps}", f"{h.fallback_time_s:.0f}"]
        else:
            counts = ["-"] * 5
        rows.append([run.name, *counts, h.outcome, h.detail])
    return markdown_table(["run", "NMPC steps", "failed steps", "failed [%]",
                           "fallback steps", "fallback time [s]", "outcome",
                           "stop reason"], rows)


def timing_table(runs: dict[str, ChargeRun]) -> str:
    """Paper Table III for our code: per formulation, NMPC step and simulation call."""
    rows = []
    for form, run in runs.items():
        res = run.closed_loop
        if res is None or not res.n_steps:
            continue
        tm = res.timing()
        paper_opt, paper_sim = PAPER_TIMES_S.get(form, (np.nan, np.nan))
        rows.append([form, f"{res.n_steps}", fmt_time(tm["median"]), fmt_time(tm["max"]),
                     f"{paper_opt:.0f} s", f"{paper_opt / tm['median']:.0f}x",
                     fmt_time(run.t_sim_call), f"{paper_sim} s",
                     f"{paper_sim / run.t_sim_call:.0f}x" if np.isfinite(run.t_sim_call)
                     else "n/a", f"{res.wall_time:.2f} s",
                     f"{int(res.fallback.sum())}"])
    return markdown_table(["formulation", "steps", "median NMPC step", "max NMPC step",
                           "paper step", "speed-up", "simulation call (dt)", "paper sim",
                           "speed-up", "whole closed loop", "fallback steps"], rows)


#: a dense point counts as outside a bound when beyond it by more than this [V]: the CV
#: phase holds 4.2 V to ~1e-12 V, which is not a violation
COUNT_TOL_V = 1e-6


def violation_table(runs: list[ChargeRun], study: P2DStudy) -> str:
    """How often and by how much the *plant* violated V_max and eta_plating >= eta_min,
    on the dense trajectory (the exported ``dense data``); points are counted outside
    when beyond the bound by more than :data:`COUNT_TOL_V`. Also the controller's
    largest prediction error against IDAS on its own model over the applied intervals
    (``NMPCConfig.prediction_check``; "-" where the output is not checked)."""
    rows = []
    for run in runs:
        above = np.maximum(run.V - study.V_max, 0.0)
        below = np.maximum(study.eta_min - run.eta_plating, 0.0)
        res = run.closed_loop
        slack = ("-" if res is None or not res.n_steps else
                 f"{max(float(np.nanmax(res.max_slack)), 0.0) * 1e3:.2f}")
        pred = []
        for out in ("V", "eta_plating"):
            err = None if res is None else res.prediction_error.get(out)
            ok = err is not None and np.isfinite(err).any()
            pred.append(f"{np.nanmax(err) * 1e3:.3f}" if ok else "-")
        rows.append([run.name, f"{above.max() * 1e3:.2f}",
                     f"{np.mean(above > COUNT_TOL_V) * 100:.1f}", f"{below.max() * 1e3:.2f}",
                     f"{np.mean(below > COUNT_TOL_V) * 100:.1f}", slack, *pred])
    return markdown_table(["run", "max V above V_max [mV]", "dense points > 1 uV above [%]",
                           "max eta below eta_min [mV]", "dense points > 1 uV below [%]",
                           "max slack used [mV]", "max V prediction error [mV]",
                           "max eta prediction error [mV]"], rows)


def plating_findings(cccv: ChargeRun, form_iv: ChargeRun, stress: list[ChargeRun],
                     study: P2DStudy) -> str:
    """A paragraph on where the plating constraint binds (from the data); for the
    paper's cell, compared with the paper's claim."""
    def neg(run: ChargeRun) -> str:
        s = run.summary()
        if s["eta_min_V"] < 0:
            return (f"goes negative (min {s['eta_min_V'] * 1e3:.2f} mV, "
                    f"{s['t_eta_negative_s']:.0f} s below zero)")
        return f"stays positive (min {s['eta_min_V'] * 1e3:.2f} mV)"

    i_max = f"{float(study.I_max):.4g} A/m2"
    lines = ["\n## Where the plating constraint binds\n"]
    if study.plant.is_paper:
        lines.append("The paper reports eta_plating < 0 under CC-CV and Formulation IV at "
                     "63 A/m2. With the Table AIII parameters as printed (and validated "
                     f"against PyBaMM's DFN) we find: CC-CV at {i_max} {neg(cccv)}; "
                     f"Formulation IV {neg(form_iv)}.")
    else:
        lines.append(f"Plant cell {study.plant.label}: CC-CV at {i_max} {neg(cccv)}; "
                     f"Formulation IV {neg(form_iv)}.")
    lines += ["Stress study: " + "; ".join(f"{r.name} {neg(r)}" for r in stress) + ".",
              "The stress runs use the one-step prediction-error output correction "
              "(output_correction='prediction'): without it a mismatched model "
              "under-predicts the voltage within an interval at the stress current and "
              "the plant can exceed V_max"
              + (" (by 41 mV with m = p = 4 on the paper's cell when this was measured)."
                 if study.plant.is_paper else ".")]
    return "\n".join(lines) + "\n"


def output_feedback_findings(run: ChargeRun, est_err: np.ndarray, full: ChargeRun,
                             study: P2DStudy) -> str:
    """A paragraph on the EKF run: SOC estimation error [%] and the final plant SOC."""
    if not est_err.size:
        return ""
    k = len(est_err) // 3
    return ("\n## Output feedback (the paper's future work)\n\n"
            "Formulation IV with an extended Kalman filter on the controller's model, "
            "measuring only the cell voltage (1 mV noise), from an initial SOC guess of 20 % "
            f"(true {study.soc0:g} %): SOC estimation error {abs(est_err[0]):.1f} % at "
            "t = 0, at most "
            f"{np.max(np.abs(est_err[k:])):.1f} % from t = {run.closed_loop.t[k]:.0f} s, "
            f"{est_err[-1]:+.1f} % at the end; final plant SOC {run.SOC[-1]:.1f} % (full "
            f"state feedback: {full.SOC[-1]:.1f} %)."
            + (" The remaining bias comes from the model-plant mismatch (Table AIV "
               "kinetics and diffusion): with the voltage as the only measurement the "
               "filter reads the model's lower overpotential as a higher SOC."
               if study.plant.is_paper and study.model.digest != study.plant.digest
               else "") + "\n")
