"""``report.html`` of a sweep's output folder (:func:`write_sweep_report`): the answer
(which tunings keep the bounds on every plant, the fastest of them:
:mod:`lionmpc.sweep.safety`), the safe-region table, heatmaps over the tuning grid and
the mismatch grid, scatter plots, the worst runs (their charge configurations written to
``configs/<id>.toml``, so ``lionmpc charge --config`` repeats one) and the failed points
with their reasons. Self-contained: plotly's JavaScript is embedded
(:class:`lionmpc.report.html.Page`); every number is computed from the Parquet rows.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from lionmpc.report.html import Page, esc, table, versions_section
from lionmpc.sweep import safety
from lionmpc.sweep.report_figures import heatmap_figure, num_text, scatter_figure, short_name
from lionmpc.sweep.safety import (
    COMPLETE,
    ETA,
    FAILED,
    MEDIAN_T95,
    PLANTS,
    SAFE,
    T95,
    VMAX,
    WHY,
    WORST_ETA,
    WORST_T95,
    WORST_V,
    SafetyBounds,
    axis_columns,
    final_rows,
    is_ok,
    mismatch_columns,
    safe_tunings,
    study_answer,
    tuning_axis,
    tuning_columns,
    tuning_label,
)
from lionmpc.sweep.schema import RESULTS_DIR

#: where the report writes the charge configuration of its worst and failed points
CONFIGS_DIR = "configs"


def load_results(folder: str | Path) -> pd.DataFrame:
    """The rows of a sweep's results folder (``DIR/results/``, a Parquet dataset);
    FileNotFoundError naming the folder when there is none."""
    from lionmpc.sweep.schema import read_results

    frame = read_results(folder)
    if not len(frame):
        raise FileNotFoundError(f"{folder}: no sweep results (no Parquet rows under "
                                f"{Path(folder) / RESULTS_DIR})")
    return frame


def is_sweep_folder(path: str | Path) -> bool:
    """Whether ``path`` is a sweep's output folder (row files under ``results/``)."""
    from lionmpc.sweep.schema import part_files

    return bool(part_files(path))


def _sweep_file(folder: Path) -> str:
    """The text of the sweep file kept in ``folder`` (``sweep.toml``), "" when absent."""
    from lionmpc.sweep.schema import SPEC_FILE

    try:
        return (folder / SPEC_FILE).read_text(encoding="utf-8")
    except OSError:
        return ""


def points_of(folder: Path) -> dict[str, dict[str, Any]]:
    """The sweep's points from ``sweep.json``: id -> {"index", "axes" (axis column ->
    value), "config" (the resolved charge configuration)}; {} when the folder has no
    readable points file (a dataset copied without it)."""
    from lionmpc.sweep.schema import POINTS_FILE

    try:
        data = json.loads((folder / POINTS_FILE).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}
    pts = data.get("points", {}) if isinstance(data, dict) else {}
    return {str(k): dict(v) for k, v in pts.items()
            if isinstance(v, dict) and isinstance(v.get("config"), dict)}


def bounds_of(points: Mapping[str, Mapping[str, Any]]) -> tuple[SafetyBounds, str]:
    """The safe region's bounds: ``v_max`` and ``eta_min`` of the points' charge
    configurations (the smallest v_max and largest eta_min when they differ), ``v_max``
    else from the plant cell's upper cut-off; and a note of what was assumed."""
    cfgs = [dict(p["config"]) for p in points.values()]
    v = [float(c["v_max"]) for c in cfgs if c.get("v_max") is not None]
    e = [float(c["eta_min"]) for c in cfgs if c.get("eta_min") is not None]
    note = []
    if v:
        v_max = min(v)
        if max(v) > v_max:
            note.append(f"v_max differs between the points ({v_max:g} to {max(v):g} V): "
                        f"the strictest, {v_max:g} V, is checked on every point")
    else:
        v_max = _plant_v_max(cfgs[0]) if cfgs else None
        if v_max is None:
            v_max = 4.2
            note.append("V_max = 4.2 V assumed (no v_max in the sweep's points and the "
                        "plant's cut-off could not be read)")
    if e:
        eta_min = max(e)
        if min(e) < eta_min:
            note.append(f"eta_min differs between the points ({min(e):g} to {eta_min:g} "
                        f"V): the strictest, {eta_min:g} V, is checked on every point")
    else:
        eta_min = 0.0
        note.append("eta_min = 0 V (the points have no plating bound: the no-plating "
                    "condition is checked)")
    return SafetyBounds(eta_min=eta_min, v_max=v_max), "; ".join(note)


def _plant_v_max(cfg: Mapping[str, Any]) -> float | None:
    from lionmpc.charge import ChargeConfig
    from lionmpc.charge.run import resolve_cells

    try:
        plant, _ = resolve_cells(ChargeConfig(**{k: v for k, v in cfg.items()
                                                if k in ChargeConfig.__dataclass_fields__}))
        return float(plant.v_max)
    except Exception:  # an unreadable cell: the caller says what it assumed
        return None


def expected_plants(points: Mapping[str, Mapping[str, Any]], frame: pd.DataFrame) -> int:
    """How many plants (mismatch combinations) each tuning has: the most any tuning has
    among the sweep's points (``sweep.json``), else the distinct plant combinations
    recorded in the dataset; 1 without plant axes."""
    mcols = mismatch_columns(frame)
    if not mcols:
        return 1
    if points:
        axes = pd.DataFrame([p.get("axes", {}) for p in points.values()])
        tcols = tuning_columns(axes)
        if len(axes) and not set(mcols) - set(axes.columns):
            return int(axes.groupby(tcols).size().max()) if tcols else len(axes)
    return int(frame[mcols].drop_duplicates().shape[0])


def write_point_config(folder: Path, run_id: str, cfg: Mapping[str, Any] | None) -> Path | None:
    """Write ``folder/configs/<id>.toml`` (the point's charge configuration, so that
    ``lionmpc charge --config`` repeats it); its path, None without a configuration."""
    if not cfg:
        return None
    from lionmpc.charge import ChargeConfig, dumps_config

    try:
        text = dumps_config(ChargeConfig(**{k: v for k, v in cfg.items()
                                            if k in ChargeConfig.__dataclass_fields__}))
    except (TypeError, ValueError):
        return None
    path = folder / CONFIGS_DIR / f"{run_id}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def _config_cell(folder: Path, run_id: str, points: Mapping[str, Any]) -> str:
    from lionmpc.sweep.schema import TRAJECTORIES_DIR

    cfg = write_point_config(folder, run_id, points.get(run_id, {}).get("config"))
    links = []
    if cfg is not None:
        rel = cfg.relative_to(folder).as_posix()
        links.append(f"<a href='{esc(rel)}'>{esc(rel)}</a>")
    traj = folder / TRAJECTORIES_DIR / f"{run_id}.parquet"
    if traj.exists():
        rel = traj.relative_to(folder).as_posix()
        links.append(f"<a href='{esc(rel)}'>{esc(rel)}</a>")
    return " ".join(links) or "-"


def _worst_rows(frame: pd.DataFrame, folder: Path, col: str, ascending: bool, n: int,
                cols: Sequence[str], points: Mapping[str, Any]) -> str:
    rows = frame[is_ok(frame)].sort_values(col, ascending=ascending).head(n)
    out = []
    for _, r in rows.iterrows():
        cells = "".join(f"<td class=num>{esc(num_text(r[c]))}</td>" for c in cols)
        out.append(f"<tr><td>{esc(r['id'])}</td>{cells}"
                   f"<td class=num>{1e3 * float(r[ETA]):.3f}</td>"
                   f"<td class=num>{float(r[VMAX]):.5f}</td>"
                   f"<td class=num>{esc(_fmt_t(r[T95]))}</td>"
                   f"<td>{_config_cell(folder, str(r['id']), points)}</td></tr>")
    head = "".join(f"<th>{esc(h)}</th>" for h in
                   ["id", *[short_name(c) for c in cols], "min eta_plating [mV]", "max V [V]",
                    "t95 [s]", "configuration / trajectory"])
    return (f"<table class='worst'><thead><tr>{head}</tr></thead>"
            f"<tbody>{''.join(out)}</tbody></table>")


def _fmt_t(v: Any) -> str:
    v = float(v)
    return "never" if not np.isfinite(v) else f"{v:.0f}"


def _answer_html(ans: Mapping[str, Any], bounds: SafetyBounds, n_plants: int) -> str:
    crit = (f"eta_plating >= {1e3 * bounds.eta_min:g} mV and V <= {bounds.v_max:g} V on "
            f"every plant's dense trajectory, tolerance {1e3 * bounds.tol:g} mV")
    parts = [f"<p><b>{ans['safe']}</b> of {ans['tunings']} tunings are safe on all "
             f"{n_plants} mismatched plants ({esc(crit)}); <b>{ans['safe so far']}</b> more "
             "are safe on the plants run so far.</p>"]
    for key, what in (("fastest safe", "Fastest safe tunings (worst-case time to 95 % SOC "
                       "over the plants)"),
                      ("fastest safe so far", "Fastest tunings safe so far (not all plants "
                       "run)")):
        rows = ans[key]
        if not rows:
            continue
        names = [k for k in rows[0] if k not in (WORST_T95, WORST_ETA, WORST_V, PLANTS)]
        parts.append(f"<h3>{esc(what)}</h3>" + table(
            [*map(short_name, names), "worst t95 [s]", "worst min eta_plating [mV]",
             "worst max V [V]", "plants"],
            [[*[r[k] for k in names], _fmt_t(r[WORST_T95]), 1e3 * r[WORST_ETA], r[WORST_V],
              r[PLANTS]] for r in rows], cls=key.replace(" ", "-")))
    if not ans["safe"] and not ans["safe so far"]:
        parts.append("<p class='bad'>No tuning of the sweep is safe.</p>")
    close = ans.get("closest")
    if close:
        names = [k for k in close[0] if k not in (WORST_T95, WORST_ETA, WORST_V, PLANTS,
                                                   "excess")]
        parts.append("<h3>Unsafe tunings closest to the bounds (smallest worst excess "
                     "over the plants; why each is not safe: the safe-region table)</h3>"
                     + table(
                         [*map(short_name, names), "worst excess [mV] (< 0: inside)",
                          "worst t95 [s]",
                          "worst min eta_plating [mV]", "worst max V [V]", "plants"],
                         [[*[r[k] for k in names], 1e3 * r["excess"], _fmt_t(r[WORST_T95]),
                           1e3 * r[WORST_ETA], r[WORST_V], r[PLANTS]] for r in close],
                         cls="closest"))
    return "".join(parts)


def _tuning_heatmaps(page: Page, tab: pd.DataFrame, tcols: Sequence[str]) -> None:
    if len(tcols) < 2:
        return
    p, m, dt = (tuning_axis(tcols, k) for k in ("p", "m", "dt"))
    x, y = (m, p) if p and m else tcols[:2]
    rest = [c for c in tcols if c not in (x, y)]
    facet = dt if dt in rest else (rest[0] if rest else None)
    note = ("" if len(rest) <= 1 else
            f" (other axes {[short_name(c) for c in rest if c != facet]}: the best over them)")
    page.figure(heatmap_figure(tab, x, y, WORST_T95, "min",
                               f"Worst-case time to 95 % SOC over the plants [min]{note}",
                               facet=facet, scale=1 / 60, unit="min", reverse=True),
                "heatmap-t95")
    page.figure(heatmap_figure(tab, x, y, WORST_ETA, "max",
                               f"Worst minimum plating overpotential over the plants [mV]"
                               f"{note}", facet=facet, scale=1e3, unit="mV"),
                "heatmap-eta-tuning")


def _mismatch_heatmaps(page: Page, frame: pd.DataFrame, mcols: Sequence[str],
                       best: Mapping[str, Any] | None, tcols: Sequence[str]) -> None:
    ok = frame[is_ok(frame)]
    if len(mcols) >= 2 and len(ok):
        x, y = mcols[0], mcols[1]
        page.figure(heatmap_figure(ok, x, y, ETA, "min", "Minimum plating overpotential "
                                   "over the mismatch grid, worst over all tunings [mV]",
                                   scale=1e3, unit="mV"), "heatmap-eta-mismatch")
        if best is not None:
            sel = np.ones(len(ok), dtype=bool)
            for c in tcols:
                sel &= (ok[c] == best[c]).to_numpy()
            page.figure(heatmap_figure(ok[sel], x, y, ETA, "min",
                                       "Minimum plating overpotential over the mismatch "
                                       f"grid, fastest safe tuning ({tuning_label(best, tcols)})"
                                       " [mV]", scale=1e3, unit="mV"),
                        "heatmap-eta-mismatch-best")


def write_sweep_report(folder: str | Path, path: str | Path | None = None,
                       bounds: SafetyBounds | None = None) -> Path:
    """Write the self-contained ``report.html`` of a sweep's output folder (default
    ``folder/report.html``); returns its path. Everything is computed from the rows."""
    folder = Path(folder)
    frame = load_results(folder)
    spec = _sweep_file(folder)
    points = points_of(folder)
    note = ""
    if bounds is None:
        bounds, note = bounds_of(points)
    tcols, mcols = tuning_columns(frame), mismatch_columns(frame)
    n_plants = expected_plants(points, frame)
    tab = safe_tunings(frame, bounds, n_plants=n_plants)
    ans = study_answer(tab, bounds)
    proven = tab[tab[SAFE] & tab[COMPLETE]]
    best = proven.iloc[0].to_dict() if len(proven) else None
    ok = is_ok(frame)
    page = Page(f"Sweep report: {folder.name}")
    total = len(points) or None
    final = final_rows(frame)
    n_ok = int(is_ok(final).sum())
    page.add(f"<p class='note'>Folder: {esc(folder)}; {len(final)} closed loops recorded"
             f"{'' if total is None else f' of {total}'} ({n_ok} ran their course, "
             f"{len(final) - n_ok} failed); {len(tab)} tunings x {n_plants} plants. Axes: "
             f"{esc(', '.join(axis_columns(frame)))}.</p>")
    if total is not None and len(final) < total:
        page.add(f"<p class='bad' id='incomplete'>INCOMPLETE: {total - len(final)} of "
                 f"{total} points have no result yet (the same lionmpc sweep command "
                 "resumes the sweep); every answer below is about the points run so far.</p>")
    if note:
        page.add(f"<p class='note'>Bounds: {esc(note)}.</p>")
    page.add("<nav><a href='#answer'>answer</a><a href='#safe'>safe region</a>"
             "<a href='#heatmaps'>heatmaps</a><a href='#scatter'>scatter</a>"
             "<a href='#worst'>worst runs</a><a href='#failed'>failed</a></nav>")
    page.heading("Which tunings are safe, and which charges fastest", anchor="answer")
    page.add(_answer_html(ans, bounds, n_plants))
    page.heading("Safe region of the tuning grid", anchor="safe")
    page.para(safety.__doc__.split("The safe region [decision]: ", 1)[1].split("\n\n")[0]
              .replace("\n", " ").replace("``", ""), "note")
    shown = tab.copy()
    shown[WORST_ETA] = shown[WORST_ETA] * 1e3
    for c in (WORST_T95, MEDIAN_T95):
        shown[c] = [_fmt_t(v) for v in shown[c]]
    page.add(table([*[short_name(c) for c in tcols], PLANTS, FAILED,
                    "Worst min eta_plating [mV]", WORST_V, WORST_T95, MEDIAN_T95, SAFE,
                    COMPLETE, WHY], _rows(shown), cls="safe-region"))
    page.heading("Heatmaps", anchor="heatmaps")
    _tuning_heatmaps(page, tab, tcols)
    _mismatch_heatmaps(page, frame, mcols, best, tcols)
    page.heading("Scatter plots", anchor="scatter")
    good = frame[ok]
    if len(good) and tcols:
        x = tuning_axis(tcols, "p") or tcols[0]
        dt = tuning_axis(tcols, "dt")
        color = dt if dt and x != dt else None
        page.figure(scatter_figure(good, x, T95, color, "Time to 95 % SOC of every closed "
                                   "loop against the tuning", 1 / 60,
                                   "Time to 95 % SOC [min]"), "scatter-t95")
    if len(good) and mcols:
        page.figure(scatter_figure(good, mcols[0], ETA, mcols[1] if len(mcols) > 1 else None,
                                   "Plating margin of every closed loop against the "
                                   "mismatch", 1e3, "Minimum plating overpotential [mV]",
                                   hline=1e3 * bounds.eta_min), "scatter-eta")
    page.heading("Worst runs", anchor="worst")
    acols = axis_columns(frame)
    page.add("<h3>Lowest plating margin</h3>" + _worst_rows(frame, folder, ETA, True, 10, acols,
                                                            points))
    page.add("<h3>Highest voltage</h3>" + _worst_rows(frame, folder, VMAX, False, 10,
                                                        acols, points))
    page.heading("Failed points", anchor="failed")
    bad = frame[~ok]
    if len(bad):
        head = "".join(f"<th>{esc(h)}</th>" for h in
                       ["id", "status", *[short_name(c) for c in acols], "reason",
                        "configuration"])
        body = "".join(
            f"<tr><td>{esc(r['id'])}</td><td>{esc(r['status'])}</td>"
            + "".join(f"<td class=num>{esc(num_text(r[c]))}</td>" for c in acols)
            + f"<td>{esc(r['reason'])}</td><td>{_config_cell(folder, str(r['id']), points)}"
            "</td></tr>" for _, r in bad.iterrows())
        page.add(f"<table class='failed'><thead><tr>{head}</tr></thead><tbody>{body}"
                 "</tbody></table>")
    else:
        page.para("None: every recorded closed loop finished.", "good")
    if spec:
        page.heading("Sweep file", anchor="spec")
        page.add(f"<pre>{esc(spec)}</pre>")
    page.add(versions_section())
    return page.write(Path(path) if path is not None else folder / "report.html")


def _rows(frame: pd.DataFrame) -> list[list[Any]]:
    return [list(r) for r in frame.itertuples(index=False, name=None)]
