"""The index report of ``lionmpc reproduce all`` (:func:`write_index_report`).

One page with every paper figure and table the run folder reproduces (Table III,
Figs. 3-6, A1, A2: /work/shared/paper/SPEC.md), each beside what the paper reports
(:data:`PAPER`) and our finding, computed here from the CSV files of the folder, with
the discrepancy stated. The paper gives few numbers: Table III's times, Fig. A1's
10 mV; the rest are qualitative claims (who goes below eta = 0, who charges faster),
which are checked against our data as such.

Expected layout: ``<out>/thinfilm`` (``thinfilm-Imax2``/``-Imax3`` runs),
``<out>/p2d-model`` (``p2d_convergence.csv``, ``p2d_model_plant.csv``), ``<out>/p2d``
(``formulation-IV``/``-V``/``-VI`` and ``cccv`` runs) or ``<out>/cccv``. A missing
part is listed as not run; nothing is invented for it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.report.data import (
    ETA_LABEL,
    T_COL,
    V_LABEL,
    RunData,
    find_runs,
    read_csv_table,
)
from lionmpc.report.figures import trace_figure, xy_figure
from lionmpc.report.html import Page, esc, table, versions_section
from lionmpc.report.metrics import resolve_bounds, run_summary, time_to_level
from lionmpc.report.study import add_study_sections, study_bounds, study_settings

#: what the paper reports (SPEC.md sections 2, 4, 5 and the appendix)
PAPER: dict[str, Any] = {
    "Table III": {"III": (1.0, 0.0088), "IV": (45.0, 0.8), "V": (55.0, 0.8),
                  "VI": (65.0, 0.66)},
    "Fig. 3": "Formulation III (thin film, y_set = 0.9, p = m = 3, dt = 100 s): the larger "
              "current bound (I_max = 3) brings the mole fraction to its setpoint sooner "
              "than I_max = 2.",
    "Fig. 4": "Formulation IV (SOC to 100 %, 2.8-4.2 V, I <= 63 A/m2) follows a CC-CV-like "
              "profile and reaches SOC 100 %; in both NMPC and CC-CV the plating "
              "overpotential goes negative during the charge.",
    "Fig. 5": "Formulation V (IV plus eta_plating > 0): the current is lowered where "
              "plating would occur; the overpotential stays non-negative and the charge "
              "takes longer; CC-CV to the same SOC goes below zero.",
    "Fig. 6": "Formulation VI (voltage servo, p = 3, m = 2): the current follows a "
              "time-varying voltage setpoint (its shape is not given).",
    "Fig. A1": "Orthogonal collocation with 1-5 points per region at a 3C charge: OC >= 3 "
               "agrees within 10 mV in voltage.",
    "Fig. A2": "Model (Table AIV: Ds_p, k_p +20 %) and plant (Table AIII) differ visibly "
               "at 3C.",
}
#: the thin film's setpoint and the tolerance of "reached" [-]
Y_SET, Y_TOL = 0.9, 0.01
Y_LABEL = "Mole fraction of Ni(OH)2 [-]"
#: convergence differences are taken from this time on (SPEC.md: the first seconds
#: after the current step from SOC 0 % are resolution-dominated) [s]
T_COMPARE = 30.0


def _runs(folder: Path) -> dict[str, RunData]:
    return {r.name: r for r in find_runs(folder)} if folder.is_dir() else {}


def _mv(v: float) -> str:
    return f"{v * 1e3:+.2f} mV"


def _time(v: float) -> str:
    return "never (not in this run)" if not np.isfinite(v) else f"{v:.0f} s"


def _section(page: Page, anchor: str, title: str, paper: str, ours: list[str],
             verdict: list[tuple[str, bool | None]]) -> None:
    page.heading(title, 2, anchor)
    rows = [["paper", paper], ["ours (from the CSV data)", " ".join(ours)]]
    page.add(table(["", ""], rows))
    if verdict:
        items = []
        for text, ok in verdict:
            cls = "good" if ok else ("bad" if ok is False else "note")
            items.append(f"<li class='{cls}'>{esc(text)}</li>")
        page.add("<ul>" + "".join(items) + "</ul>")


def _table_iii(page: Page, thin: Mapping[str, RunData], p2d: Mapping[str, RunData],
               out: Path) -> None:
    page.heading("Table III: computation time per NMPC step", 2, "table-iii")
    rows = []
    cases = [("III", [thin.get("thinfilm-Imax2"), thin.get("thinfilm-Imax3")])]
    cases += [(f, [p2d.get(f"formulation-{f}")]) for f in ("IV", "V", "VI")]
    for form, runs in cases:
        runs = [r for r in runs if r is not None and r.closed_loop]
        paper_opt, paper_sim = PAPER["Table III"][form]
        if not runs:
            rows.append([form, "not run", "-", "-", f"~{paper_opt:g} s", "-",
                         f"~{paper_sim:g} s"])
            continue
        solve = np.concatenate([r.steps["NMPC solve time [s]"].to_numpy(dtype=float)
                                for r in runs])
        solve = solve[np.isfinite(solve)]
        med, mx = float(np.median(solve)), float(np.max(solve))
        rows.append([form, ", ".join(r.name for r in runs), int(solve.size),
                     f"{med * 1e3:.1f} ms (max {mx * 1e3:.1f} ms)", f"~{paper_opt:g} s",
                     f"{paper_opt / med:.0f}x", f"~{paper_sim:g} s"])
    page.add(table(["formulation", "runs", "NMPC steps", "median NMPC solve (ours)",
                    "paper: one optimization call", "speed-up", "paper: one simulation "
                    "call"], rows))
    page.para("Ours: wall time of each NMPC solve on this machine (NMPC solve time [s] of "
              "the per-sample CSVs; CasADi, IPOPT or sqpmethod, IDAS), the paper's: MATLAB "
              "fmincon SQP + ode15s. The simulation-call times are measured by the studies "
              "and are not in the CSV data: see the timing tables below.", "note")
    for p in (out / "thinfilm" / "thinfilm-timing.md", out / "p2d" / "p2d-timing.md"):
        if p.exists():
            page.add(f"<details><summary>{esc(p.relative_to(out))} (as written by the "
                     f"study)</summary><pre>{esc(p.read_text(encoding='utf-8'))}</pre>"
                     "</details>")


def _fig3(page: Page, thin: Mapping[str, RunData]) -> None:
    r2, r3 = thin.get("thinfilm-Imax2"), thin.get("thinfilm-Imax3")
    if r2 is None or r3 is None:
        _section(page, "fig-3", "Fig. 3: thin film, Formulation III", PAPER["Fig. 3"],
                 ["not run (no thinfilm-Imax2/-Imax3 in thinfilm/)."], [])
        return
    times = {}
    for r in (r2, r3):
        col = r.plant_column(Y_LABEL)
        t = r.dense[T_COL].to_numpy(dtype=float)
        times[r.name] = time_to_level(t, r.dense[col].to_numpy(dtype=float), Y_SET - Y_TOL) \
            if col else float("nan")
    t2, t3 = times[r2.name], times[r3.name]
    ours = [f"Mole fraction within {Y_TOL:g} of y_set = {Y_SET:g}: I_max = 2 at "
            f"{_time(t2)}, I_max = 3 at {_time(t3)}."]
    ok = bool(np.isfinite(t3) and (not np.isfinite(t2) or t3 < t2))
    _section(page, "fig-3", "Fig. 3: thin film, Formulation III", PAPER["Fig. 3"], ours,
             [("Agrees: the larger bound is faster." if ok else
               "Differs: the larger bound is not faster in our data.", ok)])
    page.figure(trace_figure([r2, r3], {r.name: resolve_bounds(r) for r in (r2, r3)}),
                "paper:fig-3")


def _neg(s: Mapping[str, Any]) -> str:
    e = s.get("Min plating overpotential [mV]", float("nan"))
    if e < 0:
        return (f"goes negative (min {e:.2f} mV, {s.get('Time below plating bound [s]', 0):.0f}"
                " s below the bound)")
    return f"stays non-negative (min {e:.2f} mV)"


def _charge_time(s: Mapping[str, Any]) -> tuple[str, float]:
    """(level, time) of the highest SOC level the run reached: 99, 95 or 80 %."""
    for level in (99, 95, 80):
        v = s.get(f"Time to {level} % SOC [s]", float("nan"))
        if np.isfinite(v):
            return f"{level} %", v
    return "80 %", float("nan")


def _fig4_5_6(page: Page, p2d: Mapping[str, RunData], bounds: Mapping[str, tuple]) -> None:
    iv, v, vi, cccv = (p2d.get(n) for n in ("formulation-IV", "formulation-V",
                                            "formulation-VI", "cccv"))
    sums = {r.name: run_summary(r, bounds) for r in (iv, v, vi, cccv) if r is not None}
    b = {n: resolve_bounds(r, bounds) for n, r in p2d.items()}
    if iv is None or cccv is None:
        _section(page, "fig-4", "Fig. 4: Formulation IV vs CC-CV", PAPER["Fig. 4"],
                 ["not run (formulation-IV / cccv missing)."], [])
    else:
        si, sc = sums[iv.name], sums[cccv.name]
        ours = [f"Formulation IV: final SOC {si.get('Final SOC [%]', float('nan')):.1f} %, "
                f"plating overpotential {_neg(si)}; CC-CV: final SOC "
                f"{sc.get('Final SOC [%]', float('nan')):.1f} %, {_neg(sc)}.",
                f"Time to 99 % SOC: IV {_time(si.get('Time to 99 % SOC [s]', np.nan))}, "
                f"CC-CV {_time(sc.get('Time to 99 % SOC [s]', np.nan))}."]
        verdict = []
        for name, s in (("CC-CV", sc), ("Formulation IV", si)):
            neg = s.get("Min plating overpotential [mV]", np.nan) < 0
            verdict.append((f"Plating, {name}: " + ("agrees (goes negative)." if neg else
                            "differs: the paper has eta_plating < 0, ours stays >= 0 with "
                            "the Table AIII parameters as printed."), neg))
        reached = si.get("Final SOC [%]", 0.0) >= 99.0
        verdict.append(("SOC 100 % (99 %) reached by IV: " + ("yes, agrees." if reached
                        else "no: this run is shorter than a full charge (e.g. --quick) "
                        "or stops early."), reached))
        _section(page, "fig-4", "Fig. 4: Formulation IV vs CC-CV", PAPER["Fig. 4"], ours,
                 verdict)
        page.figure(trace_figure([iv, cccv], b, sampled=False), "paper:fig-4")
    if v is None:
        _section(page, "fig-5", "Fig. 5: Formulation V (plating constraint)",
                 PAPER["Fig. 5"], ["not run (formulation-V missing)."], [])
    else:
        sv = sums[v.name]
        ours = [f"Formulation V: plating overpotential {_neg(sv)}."]
        verdict = [("Plating, Formulation V: " + (
            "agrees (stays >= the bound)." if sv.get("Time below plating bound [s]", 0) == 0
            else "differs: goes below the bound in the plant."),
            sv.get("Time below plating bound [s]", 0) == 0)]
        if iv is not None:
            level, tv = _charge_time(sv)
            ti = sums[iv.name].get(f"Time to {level} SOC [s]", np.nan)
            ours.append(f"Time to {level} SOC: V {_time(tv)}, IV {_time(ti)}.")
            if np.isfinite(tv) and np.isfinite(ti):
                longer = tv > ti
                verdict.append((f"Charge time: V takes {tv - ti:+.0f} s against IV to {level}"
                                + (" (longer, agrees)." if longer else
                                   " (not longer: differs; the plating constraint did not "
                                   "bind before this level)."), longer))
            else:
                verdict.append(("Charge time: not comparable (a SOC level was not reached "
                                "in this run).", None))
        _section(page, "fig-5", "Fig. 5: Formulation V (plating constraint)",
                 PAPER["Fig. 5"], ours, verdict)
        runs = [r for r in (v, iv, cccv) if r is not None]
        page.figure(trace_figure(runs, b, sampled=False), "paper:fig-5")
    if vi is None:
        _section(page, "fig-6", "Fig. 6: Formulation VI (voltage servo)", PAPER["Fig. 6"],
                 ["not run (formulation-VI missing)."], [])
    else:
        st = vi.steps
        sp_col = f"Setpoint {V_LABEL}"
        ours = []
        if sp_col in st.columns and f"Plant {V_LABEL}" in st.columns:
            err = (st[f"Plant {V_LABEL}"] - st[sp_col]).to_numpy(dtype=float)
            t = st[T_COL].to_numpy(dtype=float)
            late = t >= 300.0
            ours.append(f"Voltage tracking RMS error over all {err.size} samples "
                        f"{np.sqrt(np.mean(err ** 2)) * 1e3:.1f} mV"
                        + (f", from t = 300 s {np.sqrt(np.mean(err[late] ** 2)) * 1e3:.1f} mV"
                           if late.any() else "") + "; plating overpotential "
                        f"{_neg(sums[vi.name])}.")
        else:
            ours.append("the per-sample table has no voltage setpoint column.")
        _section(page, "fig-6", "Fig. 6: Formulation VI (voltage servo)", PAPER["Fig. 6"],
                 ours, [("The paper gives no number to compare the tracking with.", None)])
        page.figure(trace_figure([vi], b), "paper:fig-6")


def _fig_a1_a2(page: Page, folder: Path) -> None:
    conv = folder / "p2d_convergence.csv"
    if not conv.exists():
        _section(page, "fig-a1", "Fig. A1: discretization convergence", PAPER["Fig. A1"],
                 ["not run (p2d-model/p2d_convergence.csv missing)."], [])
    else:
        d = read_csv_table(conv)
        ns = sorted(int(n) for n in d["N"].unique())
        ref = d[d["N"] == ns[-1]]
        tr = ref[T_COL].to_numpy(dtype=float)
        rows, series_v, series_e, meta_v, meta_e = [], [], [], [], []
        for n in ns:
            s = d[d["N"] == n]
            t = s[T_COL].to_numpy(dtype=float)
            vv = s[V_LABEL].to_numpy(dtype=float)
            ee = s[ETA_LABEL].to_numpy(dtype=float)
            m = (t >= T_COMPARE) & (t <= min(t[-1], tr[-1]))
            dv = np.abs(vv[m] - np.interp(t[m], tr, ref[V_LABEL].to_numpy(dtype=float)))
            de = np.abs(ee[m] - np.interp(t[m], tr, ref[ETA_LABEL].to_numpy(dtype=float)))
            rows.append([n, float(dv.max()) * 1e3, float(de.max()) * 1e3, float(t[-1])])
            series_v.append((f"N = {n}", t / 60.0, vv))
            series_e.append((f"N = {n}", t / 60.0, ee * 1e3))
            meta_v.append({"file": conv.name, "N": n, "column": V_LABEL, "scale": 1.0})
            meta_e.append({"file": conv.name, "N": n, "column": ETA_LABEL, "scale": 1e3})
        three = next((r for r in rows if r[0] == 3), None)
        ours = [f"max |V - V(N = {ns[-1]})| from t = {T_COMPARE:g} s: "
                + ", ".join(f"N = {r[0]}: {r[1]:.2f} mV" for r in rows) + "."]
        verdict = []
        if three is not None:
            ok = three[1] <= 10.0
            verdict.append((f"N = 3 within 10 mV of N = {ns[-1]} ({three[1]:.2f} mV): "
                            + ("agrees." if ok else "differs."), ok))
        _section(page, "fig-a1", "Fig. A1: discretization convergence", PAPER["Fig. A1"],
                 ours, verdict)
        page.add(table(["N per region", f"max |dV| vs N = {ns[-1]} [mV]",
                        f"max |d eta| vs N = {ns[-1]} [mV]", "time to 4.2 V [s]"], rows))
        page.figure(xy_figure(series_v, "Time [min]", V_LABEL, meta_v), "paper:fig-a1-V")
        page.figure(xy_figure(series_e, "Time [min]", "Lithium plating overpotential [mV]",
                              meta_e), "paper:fig-a1-eta")
    mp = folder / "p2d_model_plant.csv"
    if not mp.exists():
        _section(page, "fig-a2", "Fig. A2: model vs plant", PAPER["Fig. A2"],
                 ["not run (p2d-model/p2d_model_plant.csv missing)."], [])
        return
    d = read_csv_table(mp)
    cases = list(dict.fromkeys(d["Case"]))
    series, meta, ours = [], [], []
    for c in cases:
        s = d[d["Case"] == c]
        series.append((c, s[T_COL].to_numpy(dtype=float) / 60.0,
                       s[V_LABEL].to_numpy(dtype=float)))
        meta.append({"file": mp.name, "Case": c, "column": V_LABEL, "scale": 1.0})
    verdict = []
    if len(cases) >= 2:
        a, b = (d[d["Case"] == c] for c in cases[:2])
        ta, tb = a[T_COL].to_numpy(dtype=float), b[T_COL].to_numpy(dtype=float)
        m = (ta >= T_COMPARE) & (ta <= min(ta[-1], tb[-1]))
        dv = np.abs(a[V_LABEL].to_numpy(dtype=float)[m]
                    - np.interp(ta[m], tb, b[V_LABEL].to_numpy(dtype=float)))
        ours.append(f"max |V({cases[0]}) - V({cases[1]})| from t = {T_COMPARE:g} s: "
                    f"{dv.max() * 1e3:.1f} mV; time to 4.2 V: {ta[-1]:.0f} s vs {tb[-1]:.0f} s.")
        verdict.append(("Visible difference (> 10 mV): " + ("yes, agrees." if dv.max() > 0.01
                        else "no, differs."), bool(dv.max() > 0.01)))
    _section(page, "fig-a2", "Fig. A2: model vs plant", PAPER["Fig. A2"], ours, verdict)
    page.figure(xy_figure(series, "Time [min]", V_LABEL, meta), "paper:fig-a2")


def write_index_report(out_dir: str | Path, path: str | Path) -> Path:
    """Write the index ``report.html`` of a ``lionmpc reproduce all`` folder: Table III,
    Figs. 3-6, A1 and A2 beside the paper's reported values with our discrepancies
    (see the module docstring), then each study folder's runs side by side, then the
    software versions. Raises FileNotFoundError naming ``out_dir`` when it holds none of
    the studies' folders."""
    out = Path(out_dir)
    parts = {n: out / n for n in ("thinfilm", "p2d-model", "p2d", "cccv")
             if (out / n).is_dir()}
    if not parts:
        raise FileNotFoundError(f"{out}: no study folders (thinfilm, p2d-model, p2d, cccv) "
                                "from lionmpc reproduce")
    thin = _runs(parts["thinfilm"]) if "thinfilm" in parts else {}
    p2d_dir = parts.get("p2d") or parts.get("cccv")
    p2d = _runs(p2d_dir) if p2d_dir else {}
    bounds = study_bounds(study_settings(p2d_dir)) if p2d_dir else {}
    page = Page("lionmpc: reproduction of Kolluri et al. 2020 (J. Electrochem. Soc. 167 "
                "063505)")
    page.add("<nav>" + "".join(f"<a href='#{a}'>{esc(t)}</a>" for a, t in (
        ("table-iii", "Table III"), ("fig-3", "Fig. 3"), ("fig-4", "Fig. 4"),
        ("fig-5", "Fig. 5"), ("fig-6", "Fig. 6"), ("fig-a1", "Fig. A1"),
        ("fig-a2", "Fig. A2"), ("studies", "Studies"), ("versions", "Versions"))) + "</nav>")
    page.para(f"Folder: {out}. Studies present: {', '.join(parts)}. Every 'ours' value is "
              "computed from the CSV files in it. Green: agrees with the paper; red: "
              "differs (the reason stated); grey: nothing to compare.", "note")
    log = out / "log.txt"
    if log.exists():
        n = sum(1 for line in log.read_text(encoding="utf-8", errors="replace").splitlines()
                if line.strip())
        page.para(f"Solver and integrator diagnostics: {n} line(s) in log.txt.", "note")
    _table_iii(page, thin, p2d, out)
    _fig3(page, thin)
    _fig4_5_6(page, p2d, bounds)
    _fig_a1_a2(page, parts.get("p2d-model", out / "p2d-model"))
    page.heading("Studies: every run side by side", 2, "studies")
    for name, folder in parts.items():
        runs = find_runs(folder)
        if runs:
            add_study_sections(page, folder, runs, title=name, level=3, details=False)
        else:
            page.heading(name, 3)
            for p in sorted(folder.glob("*.md")):
                page.add(f"<details><summary>{esc(p.name)}</summary><pre>"
                         f"{esc(p.read_text(encoding='utf-8'))}</pre></details>")
            for p in sorted(folder.glob("*.png")):
                page.image(p, f"{name}/{p.name}")
    recorded = {}
    for runs in (thin, p2d):
        for r in runs.values():
            if r.versions:
                recorded[r.name] = r.versions
                break
    page.add(versions_section(recorded))
    return page.write(path)
