"""NMPC against CC-CV at equal safety: charging times, plating margin, and why NMPC tapers.

Two comparisons, all metrics from the plant's dense trajectories (:class:`ChargeRun`):

(a) **Same current limit** (``I_max``; the paper's cell: 63 A/m^2, ~3C): CC-CV at
    ``I_max`` against Formulations IV and V. With p = 4, m = 1 the single move is held
    over the whole 120 s horizon and must keep the *predicted* voltage <= ``V_max`` at
    every horizon sample, the last one included; so the current leaves ``I_max``
    while the cell is still below ``V_max``, earlier than CC-CV switches to CV.
    :func:`taper_onset` finds the first step below ``I_max`` and the voltage the
    controller predicted at the end of its horizon there.
(b) **At the stress limit**: the fastest plating-free CC-CV, the largest constant
    current whose CC-CV (CV at ``V_max``, same ``i_cut``) keeps ``eta_plating >=
    eta_min`` on the plant's dense trajectory, found by bisection
    (:func:`fastest_plating_free_cccv`), against Formulation V with ``I_max =
    stress_I_max`` (the paper's cell: 168 A/m^2; m = 1 and m = p = 4).

A CC-CV charge counts as plating-free only if it also stays in the model's domain
(a run stopped by a ``"domain: ..."`` event, e.g. the electrolyte depleted at a
current the cell cannot take, is not safe, whatever its margin up to the stop).

Assumption of the bisection [stated]: the minimum plating overpotential of a CC-CV
charge decreases with its CC current (more current, more anode overpotential at the
CC->CV switch, where the minimum lies). The result is checked, not assumed: the
returned current's run is plating-free and the bracket's upper end, within the
tolerance, plates (both on their dense data; ``tests/studies`` re-simulates
``current + tol``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lionmpc.models.p2d import P2DCell
from lionmpc.models.p2d.simulate.events import is_domain
from lionmpc.runtime import InterruptGuard
from lionmpc.studies._report import markdown_table
from lionmpc.studies.p2d.config import P2DStudy
from lionmpc.studies.p2d.runs import ChargeRun, run_cccv, time_to_level

SEARCH_OK = "bisection"
SEARCH_UPPER_FREE = "upper end plating-free"
SEARCH_LOWER_PLATES = "lower end plates"


@dataclass(frozen=True)
class CCCVSearch:
    """Result of :func:`fastest_plating_free_cccv`.

    Attributes:
        current: the largest plating-free CC current found [A/m^2] (NaN if even the
            bracket's lower end plates).
        plating_current: the smallest CC current found to plate [A/m^2] (NaN if the
            upper end is plating-free); ``plating_current - current <= tol``.
        bracket: (low, high) searched [A/m^2]; tol: stopping width [A/m^2].
        eta_min: the plating-free criterion ``min eta_plating >= eta_min`` [V].
        evaluations: (CC current [A/m^2], min eta_plating [V]) of every CC-CV run, in
            the order run.
        safe, plating: the CC-CV runs at ``current`` and ``plating_current`` (or None).
        status: ``"bisection"``, ``"upper end plating-free"`` or ``"lower end plates"``.
    """

    current: float
    plating_current: float
    bracket: tuple[float, float]
    tol: float
    eta_min: float
    evaluations: tuple[tuple[float, float], ...]
    safe: ChargeRun | None
    plating: ChargeRun | None
    status: str

    @property
    def iterations(self) -> int:
        """Number of CC-CV simulations run."""
        return len(self.evaluations)


def fastest_plating_free_cccv(
    study: P2DStudy, plant_cell: P2DCell | None = None,
    bracket: tuple[float, float] | None = None, tol: float | None = None,
    guard: InterruptGuard | None = None, name: str = "cccv-plating-free",
) -> CCCVSearch:
    """Bisection for the largest CC current whose CC-CV keeps ``eta_plating >=
    study.eta_min`` in the plant (on the dense trajectory: every ``dt / substeps``
    seconds plus the located CC->CV switch, where the minimum lies).

    Args:
        study: CC-CV settings (``V_max``, ``i_cut``, ``t_max``, ``soc0``, ``eta_min``).
        plant_cell: the plant (default ``study.cells()[0]``).
        bracket: (low, high) [A/m^2], default ``(study.I_max, study.stress_I_max)``.
        tol: stop when ``high - low <= tol`` [A/m^2], default ``study.cccv_search_tol``.
        guard: checked after every CC-CV run; raises
            :class:`~lionmpc.runtime.RunInterrupted` (with the runs so far as
            ``partial``) when it has caught a signal.
        name: stem of the run names (``<name>`` for the result, ``<name>-plates`` for
            the plating run at the upper end of the final bracket).
    """
    lo, hi = bracket or (study.I_max, study.stress_I_max)
    tol = study.cccv_search_tol if tol is None else float(tol)
    if not (math.isfinite(lo) and math.isfinite(hi) and study.i_cut < lo < hi):
        raise ValueError(f"bracket must satisfy i_cut ({study.i_cut} A.m-2) < low < high, "
                         f"both finite, got ({lo}, {hi}) A.m-2")
    if not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be finite and > 0 A.m-2, got {tol}")
    plant_cell = plant_cell or study.cells()[0]
    evaluations: list[tuple[float, float]] = []
    kept: dict[str, ChargeRun] = {}

    def charge(current: float) -> tuple[ChargeRun, bool]:
        run = run_cccv(study, f"{name}-{current:.2f}A", plant_cell, I_cc=current)
        eta = float(run.eta_plating.min())
        evaluations.append((current, eta))
        if guard is not None:
            guard.check(partial=dict(kept))
        # a charge that left the model's domain (e.g. electrolyte depleted) is no safe
        # charge, whatever its plating margin up to there
        return run, eta >= study.eta_min and not is_domain(run.cccv.reason)

    low_run, ok = charge(lo)
    if not ok:
        return CCCVSearch(float("nan"), lo, (lo, hi), tol, study.eta_min, tuple(evaluations),
                          None, _renamed(low_run, f"{name}-plates"), SEARCH_LOWER_PLATES)
    kept["safe"] = low_run
    high_run, ok = charge(hi)
    if ok:
        return CCCVSearch(hi, float("nan"), (lo, hi), tol, study.eta_min, tuple(evaluations),
                          _renamed(high_run, name), None, SEARCH_UPPER_FREE)
    safe, plating = low_run, high_run
    a, b = lo, hi
    while b - a > tol:
        mid = 0.5 * (a + b)
        run, ok = charge(mid)
        if ok:
            a, safe = mid, run
        else:
            b, plating = mid, run
        kept["safe"] = safe
    return CCCVSearch(a, b, (lo, hi), tol, study.eta_min, tuple(evaluations),
                      _renamed(safe, name), _renamed(plating, f"{name}-plates"), SEARCH_OK)


def _renamed(run: ChargeRun, name: str) -> ChargeRun:
    run.name = name
    if run.health is not None:
        run.health = dataclasses.replace(run.health, name=name)
    return run


@dataclass(frozen=True)
class TaperOnset:
    """The first NMPC step whose applied current is below ``I_max``.

    Attributes:
        step: step index k; t_s: its time t_k [s]; I_app: the current applied [A/m^2].
        V_before: plant voltage just before t_k, under the previous current [V].
        SOC: plant SOC at t_k [%].
        V_pred_end: the controller's predicted voltage at the end of its horizon,
            t_k + p dt, for this move [V]; V_pred_max: its max over the p samples [V].
        horizon_s: p dt [s].
    """

    step: int
    t_s: float
    I_app: float
    V_before: float
    SOC: float
    V_pred_end: float
    V_pred_max: float
    horizon_s: float


def taper_onset(run: ChargeRun, I_max: float, rel_tol: float = 1e-3) -> TaperOnset | None:
    """The first step of a closed loop with ``I_app < I_max (1 - rel_tol)`` (None if
    the current never leaves ``I_max``; ``rel_tol`` ignores solver round-off)."""
    res = run.closed_loop
    if res is None or not res.n_steps:
        return None
    u = res.u[:, 0]
    below = np.nonzero(u < I_max * (1.0 - rel_tol))[0]
    below = below[below > 0]  # step 0 starts from rest; the first move is the CC one
    if not below.size:
        return None
    k = int(below[0])
    iV = res.output_names.index("V")
    t_k = float(res.t[k])
    # the first dense point at t_k is the left limit (the previous input), also when the
    # dense data carry a right-limit point at t_k as well
    i_before = min(int(np.searchsorted(run.t, t_k - 1e-9 * max(t_k, 1.0))), len(run.t) - 1)
    pred = res.y_pred[k, :, iV]
    p = pred.shape[0]
    return TaperOnset(step=k, t_s=t_k, I_app=float(u[k]), V_before=float(run.V[i_before]),
                      SOC=float(res.output("SOC")[k]), V_pred_end=float(pred[-1]),
                      V_pred_max=float(np.max(pred)), horizon_s=p * float(np.diff(res.t[:2])[0])
                      if res.n_steps > 1 else float("nan"))


def cv_switch_time(run: ChargeRun) -> float:
    """Time [s] a CC-CV run switched to CV (its ``v_max reached`` event), NaN if never."""
    if run.cccv is None:
        return float("nan")
    for t, reason in run.cccv.events:
        if reason.startswith("v_max"):
            return float(t)
    return float("nan")


def _f(v: float, fmt: str, scale: float = 1.0) -> str:
    return "never" if not np.isfinite(v) else format(v * scale, fmt)


def comparison_table(rows: list[tuple[str, float, ChargeRun]]) -> str:
    """Markdown table of (label, current limit [A/m^2], run): times to 80/95/99 % SOC
    [s], min eta_plating [mV], max V [V], charge [Ah/m^2], final SOC [%]."""
    body = []
    for label, limit, run in rows:
        s = run.summary()
        body.append([label, f"{limit:.2f}", _f(s["t80_s"], ".0f"), _f(s["t95_s"], ".0f"),
                     _f(s["t99_s"], ".0f"), f"{s['eta_min_V'] * 1e3:.2f}",
                     f"{s['V_max_V']:.4f}", f"{s['charge_Ah_m2']:.2f}",
                     f"{s['final_SOC']:.2f}"])
    return markdown_table(["run", "current limit [A/m2]", "t to 80 % [s]", "t to 95 % [s]",
                           "t to 99 % [s]", "min eta_plating [mV]", "max V [V]",
                           "charge [Ah/m2]", "final SOC [%]"], body)


def _later(a: float, b: float, name_a: str, name_b: str, level: int) -> str:
    if not (np.isfinite(a) and np.isfinite(b)):
        which = [n for n, v in ((name_a, a), (name_b, b)) if not np.isfinite(v)]
        return f"{' and '.join(which)} never reached {level} % SOC in this run"
    if abs(a - b) < 0.5:
        return f"{name_a} and {name_b} reach {level} % SOC at the same time ({a:.0f} s)"
    word = "later" if a > b else "earlier"
    return (f"{name_a} reaches {level} % SOC {abs(a - b):.0f} s {word} than {name_b} "
            f"({a:.0f} s against {b:.0f} s)")


def same_limit_text(cccv: ChargeRun, iv: ChargeRun, v: ChargeRun, study: P2DStudy) -> str:
    """Part (a): table and the data-driven explanation of the earlier NMPC taper."""
    s_c, s_iv = cccv.summary(), iv.summary()
    lines = [f"### (a) Same current limit: {study.I_max:g} A/m2\n",
             comparison_table([(f"CC-CV ({study.I_max:g} A/m2, CV at {study.V_max} V, "
                                f"i_cut {study.i_cut:g} A/m2)", study.I_max, cccv),
                               ("Formulation IV (p = 4, m = 1)", study.I_max, iv),
                               ("Formulation V (p = 4, m = 1, eta_plating >= "
                                f"{study.eta_min * 1e3:g} mV)", study.I_max, v)]),
             "",
             f"{_later(s_iv['t99_s'], s_c['t99_s'], 'Formulation IV', 'CC-CV', 99)}; "
             f"{_later(s_iv['t80_s'], s_c['t80_s'], 'Formulation IV', 'CC-CV', 80)}."]
    onset = taper_onset(iv, study.I_max)
    t_cv = cv_switch_time(cccv)
    if onset is not None:
        v_cc = float(np.interp(onset.t_s, cccv.t, cccv.V))
        lines.append(
            f"Why NMPC tapers earlier: with m = {study.m_charge} the move is held over "
            f"the whole {onset.horizon_s:.0f} s horizon, and the voltage bound applies at "
            f"every horizon sample, the last one included. Formulation IV first applies less "
            f"than {study.I_max:g} A/m2 at t = {onset.t_s:.0f} s (step {onset.step}: "
            f"{onset.I_app:.1f} A/m2, SOC {onset.SOC:.1f} %), when the plant is at "
            f"{onset.V_before:.4f} V, {(study.V_max - onset.V_before) * 1e3:.0f} mV "
            f"below {study.V_max} V; the controller's predicted voltage at the horizon "
            f"end t + {onset.horizon_s:.0f} s is {onset.V_pred_end:.4f} V (max over the "
            f"horizon {onset.V_pred_max:.4f} V): the end-of-horizon bound is what cuts "
            f"the current. CC-CV is at {v_cc:.4f} V at that time and keeps "
            f"{study.I_max:g} A/m2 until it reaches {study.V_max} V at t = {t_cv:.0f} s, "
            f"{t_cv - onset.t_s:.0f} s later.")
        if np.isfinite(t_cv):
            soc_c = float(np.interp(t_cv, cccv.t, cccv.SOC))
            soc_iv = float(np.interp(t_cv, iv.t, iv.SOC))
            lines.append(f"At the CC-CV switch (t = {t_cv:.0f} s) CC-CV has charged to "
                         f"{soc_c:.1f} % SOC, Formulation IV to {soc_iv:.1f} % "
                         f"({soc_c - soc_iv:+.1f} % for CC-CV). With only the current "
                         "and voltage bounds, CC-CV (the largest current until the voltage "
                         "bound, then the voltage on it) is what a faster NMPC would have "
                         "to beat; here the move held over the horizon makes it lag.")
    else:
        lines.append("Formulation IV never applied less than I_max in this run, so there "
                     "is no taper to explain (the run is too short).")
    return "\n".join(lines) + "\n"


def stress_text(search: CCCVSearch, stress_cccv: ChargeRun, v1: ChargeRun, v4: ChargeRun,
                study: P2DStudy) -> str:
    """Part (b): the fastest plating-free CC-CV against Formulation V at the stress
    limit; the search's bracket, tolerance and evaluations are stated."""
    lo, hi = search.bracket
    rows: list[tuple[str, float, ChargeRun]] = []
    if search.safe is not None:
        rows.append((f"fastest plating-free CC-CV ({search.current:.2f} A/m2)",
                     search.current, search.safe))
    if search.plating is not None and search.plating.I_cc != study.stress_I_max:
        rows.append((f"CC-CV {search.plating_current:.2f} A/m2 (plates)",
                     search.plating_current, search.plating))
    rows += [(f"CC-CV {study.stress_I_max:g} A/m2", study.stress_I_max, stress_cccv),
             ("Formulation V (p = 4, m = 1)", study.stress_I_max, v1),
             ("Formulation V (m = p = 4)", study.stress_I_max, v4)]
    evals = ", ".join(f"{i:.2f} ({e * 1e3:+.2f} mV)" for i, e in search.evaluations)
    if search.status == SEARCH_OK:
        found = (f"the largest plating-free CC current is {search.current:.2f} A/m2 "
                 f"(min eta_plating {search.safe.summary()['eta_min_V'] * 1e3:+.2f} mV); "
                 f"{search.plating_current:.2f} A/m2 plates")
    elif search.status == SEARCH_UPPER_FREE:
        found = f"CC-CV at the upper end {hi:g} A/m2 is already plating-free"
    else:
        low = search.plating
        why = (f"leaves the model's domain ({low.cccv.reason})"
               if low is not None and low.cccv is not None and is_domain(low.cccv.reason)
               else "plates")
        found = (f"even the lower end {lo:.4g} A/m2 {why}: no plating-free CC-CV in the "
                 "bracket")
    lines = [f"### (b) At the stress limit: fastest plating-free CC-CV against Formulation V "
             f"with I_max = {study.stress_I_max:g} A/m2\n",
             f"Bisection on the CC current in [{lo:g}, {hi:g}] A/m2 to a width of "
             f"{search.tol:g} A/m2 ({search.iterations} CC-CV charges, each CV at "
             f"{study.V_max} V to i_cut {study.i_cut:g} A/m2; plating-free = min "
             f"eta_plating >= {study.eta_min * 1e3:g} mV on the plant's dense trajectory): "
             f"{found}. Runs: {evals}.\n",
             comparison_table(rows), ""]
    if search.safe is not None:
        s_c, s1, s4 = search.safe.summary(), v1.summary(), v4.summary()
        ref = "the plating-free CC-CV"
        for lvl in (80, 95, 99):
            key = f"t{lvl}_s"
            lines.append(f"- {_later(s1[key], s_c[key], 'Formulation V (m = 1)', ref, lvl)}; "
                         f"{_later(s4[key], s_c[key], 'Formulation V (m = p = 4)', ref, lvl)}.")
        lines.append(f"- Minimum plating overpotential: plating-free CC-CV "
                     f"{s_c['eta_min_V'] * 1e3:+.2f} mV, Formulation V (m = 1) "
                     f"{s1['eta_min_V'] * 1e3:+.2f} mV, (m = p = 4) "
                     f"{s4['eta_min_V'] * 1e3:+.2f} mV"
                     + (" (below the bound in the plant: model-plant mismatch and the "
                        "controller's prediction error)"
                        if min(s1["eta_min_V"], s4["eta_min_V"]) < study.eta_min else "")
                     + ".")
    return "\n".join(lines) + "\n"


def plot_cccv_comparison(same: list[ChargeRun], stress: list[ChargeRun], path: Path,
                         study: P2DStudy, zoom_mV: tuple[float, float] = (-3.0, 12.0)) -> None:
    """``cccv-comparison.png``: current, voltage, SOC (80/95/99 % marked) and plating
    overpotential [mV] against time, (a) left and (b) right; the last row zooms the
    plating axis to ``zoom_mV`` around the bound, where the margin is decided (bound
    drawn; each run's minimum in the legend)."""
    from lionmpc.plotting import pyplot

    plt = pyplot()
    styles = ("-", "--", "-.", ":", (0, (5, 1, 1, 1)))
    fig, ax = plt.subplots(5, 2, figsize=(12, 12))
    for col in range(2):  # rows 0-3 share time; the zoom row has its own window
        for r in range(1, 4):
            ax[r, col].sharex(ax[0, col])
    for col, (runs, title) in enumerate(
            ((same, f"(a) current limit {study.I_max:g} A/m2"),
             (stress, f"(b) stress limit {study.stress_I_max:g} A/m2"))):
        etas, t_mins = [], []
        for j, run in enumerate(runs):
            t = run.t / 60.0
            s = run.summary()
            kw = {"ls": styles[j % len(styles)], "lw": 1.3}
            label = f"{run.name} (min {s['eta_min_V'] * 1e3:+.2f} mV)"
            line, = ax[0, col].plot(t, run.I_app, label=label, **kw)
            kw["color"] = line.get_color()
            ax[1, col].plot(t, run.V, **kw)
            ax[2, col].plot(t, run.SOC, **kw)
            for lvl in (80.0, 95.0, 99.0):
                tl = time_to_level(run.t, run.SOC, lvl)
                if np.isfinite(tl):
                    ax[2, col].plot(tl / 60.0, lvl, "o", color=kw["color"], ms=4)
            ax[3, col].plot(t, run.eta_plating * 1e3, **kw)
            ax[4, col].plot(t, run.eta_plating * 1e3, **kw)
            etas.append(s["eta_min_V"] * 1e3)
            t_mins.append(float(run.t[np.argmin(run.eta_plating)]) / 60.0)
        low = min(min(etas, default=0.0), study.eta_min * 1e3)
        ax[3, col].set_ylim(low - 3.0, max(max(etas, default=0.0), 0.0) + 30.0)
        ax[4, col].set_ylim(*zoom_mV)
        if t_mins:  # time window around the runs' minima
            ax[4, col].set_xlim(max(min(t_mins) - 2.0, 0.0), max(t_mins) + 2.0)
        if etas and min(etas) > zoom_mV[1]:
            ax[4, col].text(0.5, 0.5, f"every run stays >= {min(etas):.1f} mV (off this "
                            "scale)", transform=ax[4, col].transAxes, ha="center")
        for r in (3, 4):
            ax[r, col].axhline(study.eta_min * 1e3, ls="--", color="k", lw=0.9,
                               label=f"bound eta_plating >= {study.eta_min * 1e3:g} mV")
        ax[1, col].axhline(study.V_max, ls="--", color="k", lw=0.9)
        # the upper 0.8 V of the window (the paper's cell: 3.4-4.25 V), where the runs differ
        ax[1, col].set_ylim(max(study.V_min, study.V_max - 0.8), study.V_max + 0.05)
        ax[0, col].set_title(title)
        ax[0, col].legend(fontsize=7)
        ax[4, col].legend(fontsize=7, loc="upper right")
        ax[3, col].set_xlabel("Time [min]")
        ax[4, col].set_xlabel("Time [min] (window around the minima)")
    for a, lab in zip(ax[:, 0], ("Current density [A.m-2]", "Cell voltage [V]",
                                 "State of charge [%]\n(dots: 80/95/99 %)",
                                 "Plating overpotential [mV]",
                                 "Plating overpotential [mV]\n(zoom on the bound)"),
                      strict=True):
        a.set_ylabel(lab)
    for a in ax.ravel():
        a.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
