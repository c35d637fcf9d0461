"""``report.html`` of a study's output folder: its runs side by side
(:func:`write_study_report`)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.report.data import ETA_LABEL, V_LABEL, RunData, find_runs
from lionmpc.report.figures import step_time_figure, trace_figure
from lionmpc.report.html import Page, esc, key_value_table, table, versions_section
from lionmpc.report.metrics import resolve_bounds, run_summary
from lionmpc.report.run import add_run_sections

#: the comparison table's columns (summary keys; absent ones are left out)
COMPARE = ("Outcome", "Time to 80 % SOC [s]", "Time to 95 % SOC [s]", "Time to 99 % SOC [s]",
           "Final SOC [%]", "Charge passed [A.h.m-2]", "Max cell voltage [V]",
           "Min plating overpotential [mV]", "Time below plating bound [s]", "NMPC steps",
           "Failed steps", "Fallback steps", "Deadline misses", "NMPC solve time median [ms]",
           "NMPC solve time p95 [ms]", "NMPC solve time max [ms]", "Duration [s]")

RESIZE_JS = ("<script>document.querySelectorAll('details').forEach(function(d){"
             "d.addEventListener('toggle',function(){d.querySelectorAll('.js-plotly-plot')"
             ".forEach(function(p){Plotly.Plots.resize(p);});});});</script>")


def study_settings(folder: Path) -> dict[str, Any]:
    """A study's settings: ``records/study.json`` (the P2D studies write it), else {}."""
    path = folder / "records" / "study.json"
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        return {}
    return data if isinstance(data, dict) else {}


def study_bounds(settings: Mapping[str, Any]) -> dict[str, tuple[float, float]]:
    """Bounds from a P2D study's settings (``V_min``, ``V_max``, ``eta_min``), used for
    runs without their own configuration (CC-CV)."""
    out: dict[str, tuple[float, float]] = {}
    if "V_max" in settings:
        out[V_LABEL] = (float(settings.get("V_min", -np.inf)), float(settings["V_max"]))
    if "eta_min" in settings:
        out[ETA_LABEL] = (float(settings["eta_min"]), np.inf)
    return out


def comparison_rows(runs: Sequence[RunData], bounds: Mapping[str, tuple[float, float]]
                    ) -> tuple[list[str], list[list[Any]]]:
    """(header, rows) of the side-by-side table, one row per run."""
    sums = [run_summary(r, bounds) for r in runs]
    keys = [k for k in COMPARE if any(k in s for s in sums)]
    rows = []
    for run, s in zip(runs, sums, strict=True):
        row: list[Any] = [run.name]
        for k in keys:
            v = s.get(k, "-")
            if k.startswith("Time to") and isinstance(v, float) and not np.isfinite(v):
                v = "never"
            row.append(v)
        rows.append(row)
    return ["run", *keys], rows


def add_study_sections(page: Page, folder: Path, runs: Sequence[RunData],
                       title: str | None = None, level: int = 2,
                       details: bool = True) -> None:
    """The side-by-side sections of one study folder into ``page``."""
    settings = study_settings(folder)
    bounds = study_bounds(settings)
    if title:
        page.heading(title, level, f"study-{folder.name}")
    page.add(f"<p class='note'>Folder: {esc(folder)}; {len(runs)} runs.</p>")
    header, rows = comparison_rows(runs, bounds)
    page.heading("Runs side by side (computed from each run's tables)", level + 1)
    page.add(table(header, rows))
    bad = [r.name for r in runs if r.closed_loop and r.sidecar.get("outcome") != "completed"]
    if bad:
        page.add("<p class='bad'>Not completed: " + esc(", ".join(
            f"{n} ({next(r for r in runs if r.name == n).sidecar.get('outcome', 'unknown')})"
            for n in bad)) + "</p>")
    page.heading("Input and plant outputs, all runs", level + 1)
    page.para("Dense plant trajectories (click a legend entry to hide a run, double-click "
              "to show it alone). Plating overpotential on a margin axis, bound dashed.",
              "note")
    per_run = {r.name: resolve_bounds(r, bounds) for r in runs}
    page.figure(trace_figure(runs, per_run, sampled=False), f"study-traces:{folder.name}")
    fig = step_time_figure(runs)
    if fig is not None:
        page.heading("NMPC step times, all closed loops", level + 1)
        page.figure(fig, f"study-timing:{folder.name}")
    if settings:
        page.heading("Study settings (records/study.json)", level + 1)
        page.add(key_value_table(settings))
    texts = sorted(folder.glob("*.md"))
    if texts:
        page.heading("The study's own summaries", level + 1)
        for p in texts:
            page.add(f"<details><summary>{esc(p.name)}</summary><pre>"
                     f"{esc(p.read_text(encoding='utf-8'))}</pre></details>")
    pngs = sorted(folder.glob("*.png"))
    if pngs:
        page.heading("Figures written by the study (PNG)", level + 1)
        for p in pngs:
            page.add(f"<details><summary>{esc(p.name)}</summary>")
            page.image(p, p.name)
            page.add("</details>")
    if details:
        page.heading("Each run in detail", level + 1)
        for run in runs:
            page.add(f"<details><summary>{esc(run.name)}</summary>")
            add_run_sections(page, run, bounds, level=level + 2)
            page.add("</details>")
        page.add(RESIZE_JS)


def write_study_report(folder: str | Path, path: str | Path) -> Path:
    """Write the self-contained ``report.html`` of a study's output folder: every run in
    it (closed loops ``<run>.csv`` + ``<run>-dense.csv`` + ``<run>.json``, protocol runs
    such as CC-CV ``<run>.csv``; configuration and predictions from ``records/<run>/``)
    side by side: a comparison table, overlaid figures, step times, the study's settings
    and its own summaries and PNGs, then each run's details.

    Raises FileNotFoundError/ValueError naming the folder when it holds no run.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder")
    runs = find_runs(folder)
    if not runs:
        raise ValueError(f"{folder}: no run tables (<run>.csv) in this folder")
    page = Page(f"lionmpc study report: {folder.name}")
    add_study_sections(page, folder, runs)
    page.add(versions_section({r.name: r.versions for r in runs if r.versions}))
    return page.write(path)
