"""``report.html`` of one closed-loop run (:func:`write_run_report`)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lionmpc.report.data import (
    ETA_LABEL,
    SOC_LABEL,
    STEP_COL,
    V_LABEL,
    RunData,
    find_runs,
    is_record_folder,
    run_from_csv,
    run_from_record,
    run_from_result,
)
from lionmpc.report.figures import (
    panel_labels,
    prediction_figure,
    step_time_figure,
    trace_figure,
    xy_figure,
)
from lionmpc.report.html import Page, esc, flatten, key_value_table, table, versions_section
from lionmpc.report.metrics import resolve_bounds, run_summary


def as_run(source: Any, name: str | None = None,
           config: Mapping[str, Any] | None = None) -> RunData:
    """A :class:`RunData` from a :class:`ClosedLoopResult`, a :class:`RunData`, a run
    record folder, a per-sample (or protocol) CSV file, or a folder holding exactly one
    run. Raises FileNotFoundError / ValueError naming the path otherwise."""
    if isinstance(source, RunData):
        return source
    if hasattr(source, "to_frame") and hasattr(source, "to_dense_frame"):
        return run_from_result(source, name or "run", dict(config or {}))
    if not isinstance(source, str | Path):
        raise TypeError(f"write_run_report: expected a ClosedLoopResult or a path, got "
                        f"{type(source).__name__}")
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.is_file():
        run = run_from_csv(path)
    elif is_record_folder(path):
        run = run_from_record(path)
    else:
        runs = find_runs(path)
        if len(runs) != 1:
            raise ValueError(f"{path}: holds {len(runs)} runs, not one (a run record "
                             "folder, or a folder with one <run>.csv); use "
                             "write_study_report for several")
        run = runs[0]
    if config:
        run.setup = dict(config)
    if name:
        run.name = name
    return run


def display_summary(summary: Mapping[str, Any]) -> dict[str, Any]:
    """The summary for a table: a time to a level that was never reached reads
    "never"."""
    return {k: ("never" if k.startswith("Time to") and isinstance(v, float) and v != v
                else v) for k, v in summary.items()}


def outcome_html(run: RunData) -> str:
    """One line on how the run ended; loud when it did not complete."""
    outcome = run.sidecar.get("outcome")
    reason = run.sidecar.get("stop_reason") or ""
    if not run.closed_loop:
        return f"<p>Protocol run (no controller){': ' + esc(reason) if reason else ''}.</p>"
    if outcome == "completed":
        return "<p class='good'>Outcome: completed (every requested step ran).</p>"
    if outcome is None:
        return ("<p class='bad'>Outcome unknown: no sidecar JSON beside the tables; do not "
                "take this run as complete.</p>")
    return (f"<p class='bad'>Outcome: {esc(outcome)}: {esc(reason)}. The report shows the "
            "steps recorded so far.</p>")


def prediction_labels(run: RunData) -> list[str]:
    """Outputs whose prediction is shown: controlled and bounded ones, V, SOC, eta."""
    labels = []
    if run.steps is not None:
        labels += [c[len("Setpoint "):] for c in run.steps.columns if c.startswith("Setpoint ")]
    labels += [*list(run.output_bounds()), V_LABEL, SOC_LABEL, ETA_LABEL]
    have = set(run.plant_labels())
    return [lab for lab in dict.fromkeys(labels) if lab in have] or panel_labels([run])


def add_run_sections(page: Page, run: RunData,
                     bounds: Mapping[str, tuple[float, float]] | None = None,
                     level: int = 2) -> None:
    """Summary, figures, configuration of one run into ``page``."""
    checked = resolve_bounds(run, bounds)
    page.add(f"<p class='note'>Data: {esc(run.source)}</p>")
    page.add(outcome_html(run))
    page.heading("Summary (computed from the per-sample and dense tables)", level,
                 f"summary-{run.name}")
    page.add(key_value_table(display_summary(run_summary(run, bounds))))
    page.add("<p class='note'>Bounds checked: " + esc("; ".join(
        f"{k}: [{lo:g}, {hi:g}]" for k, (lo, hi) in checked.items())) + ". Times to SOC "
        "levels: first crossing on the dense plant trajectory; extremes over the dense "
        "points (between samples included).</p>")
    page.heading("Input and plant outputs", level, f"traces-{run.name}")
    page.para("Lines: the plant's dense trajectory between samples (at each sample time "
              "both limits, before and after the input step). Markers: the sampled values "
              "(right limits, the per-sample table). Plating overpotential: axis scaled to "
              "the margin to its bound (Autoscale in the toolbar shows the whole trace).",
              "note")
    page.figure(trace_figure([run], {run.name: checked}), f"traces:{run.name}")
    page.heading("Predicted vs actual outputs", level, f"prediction-{run.name}")
    made = prediction_figure(run, prediction_labels(run)) if run.closed_loop else None
    if made is not None:
        fig, notes = made
        page.para("The controller's prediction at t_k + dt (under the input it applied, "
                  "on its own model) against the plant's value there (left limit).", "note")
        page.figure(fig, f"prediction:{run.name}")
        page.add("<ul>" + "".join(f"<li>{esc(n)}</li>" for n in notes) + "</ul>")
    elif run.closed_loop:
        cols = [c for c in run.steps.columns if c.startswith("NMPC prediction error ")]
        page.para("This run's tables hold no predicted outputs (only a ClosedLoopResult "
                  "and a run record's checkpoint.jsonl do); shown instead: the per-step "
                  "largest |prediction - IDAS| on the controller's own model"
                  + (" (NMPC prediction error columns)." if cols else ": not recorded."),
                  "note")
        if cols:
            k = run.steps[STEP_COL].to_numpy(dtype=float)
            page.figure(xy_figure([(c, k, run.steps[c].to_numpy(dtype=float)) for c in cols],
                                  "NMPC step [-]", "prediction error [output units]",
                                  meta=[{"run": run.name, "column": c, "table": "steps",
                                         "scale": 1.0, "x": STEP_COL} for c in cols]),
                        f"prediction-error:{run.name}")
    else:
        page.para("Protocol run: no controller, no predictions.", "note")
    fig = step_time_figure([run])
    if fig is not None:
        page.heading("NMPC step times", level, f"timing-{run.name}")
        dl = run.deadline
        page.para("Wall time of each NMPC solve and of the whole step (estimate, solve, "
                  "plant), log axis; " + (f"deadline {dl:g} s dashed." if dl is not None
                                          else "deadline not known (no configuration)."),
                  "note")
        page.figure(fig, f"timing:{run.name}")
    page.heading("Configuration", level, f"config-{run.name}")
    if run.setup:
        items = flatten(run.setup)
        page.add(table(["setting", "value"], [[k, v] for k, v in items.items()]))
    else:
        page.para("No configuration recorded with this run (a run record's run.json holds "
                  "it; to_csv tables do not).", "note")


def write_run_report(result_or_folder: Any, path: str | Path, *, name: str | None = None,
                     config: Mapping[str, Any] | None = None,
                     bounds: Mapping[str, tuple[float, float]] | None = None) -> Path:
    """Write the self-contained ``report.html`` of one closed-loop run.

    Args:
        result_or_folder: a :class:`~lionmpc.control.ClosedLoopResult`; a run record
            folder (``record=DIR``); a ``<run>.csv`` written by
            :meth:`ClosedLoopResult.to_csv` (with ``<run>-dense.csv`` and ``<run>.json``
            beside it); or a folder holding exactly one such run.
        path: the HTML file to write (folders created).
        name: the run's name in the report (default: the file or folder name).
        config: the run's configuration for the configuration table (default: the
            record's ``run.json`` setup when there is one).
        bounds: label -> (lower, upper) checked where the configuration has none (e.g.
            ``{"Cell voltage [V]": (2.8, 4.2)}``); the plating overpotential is checked
            against 0 V when nothing else is known.
    Returns the path written. Raises plotly's absence as ModuleNotFoundError with the
    install command, a bad path as FileNotFoundError/ValueError, before writing.
    """
    run = as_run(result_or_folder, name, config)
    if not len(run.dense):
        raise ValueError(f"{run.source}: the run has no dense plant data (no completed "
                         "step); nothing to report")
    page = Page(f"lionmpc run report: {run.name}")
    add_run_sections(page, run, bounds)
    page.add(versions_section({run.name: run.versions}))
    return page.write(path)

