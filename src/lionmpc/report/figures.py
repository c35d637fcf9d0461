"""Plotly figures of runs (built from :class:`~lionmpc.report.data.RunData` tables).

Every data trace carries ``meta = {"run", "column", "table", "scale", "time_scale"}``:
it plots ``table[column] * scale`` against ``Time [s] * time_scale`` of the run's
``"dense"`` or ``"steps"`` table, so a reader (and the tests) can check each trace
against the CSV files. Arrays are written as plain JSON lists (exact decimal floats).

Axes [decision]: time in minutes; the plating overpotential in mV on a margin axis
(:func:`lionmpc.plotting.margin_axis_range`: from just below the data minimum or the
bound to 30 mV above the larger of the two, the bound drawn as a line); NMPC step
times in ms on a log axis (solve times of ~0.1 s and a 30 s deadline on one axis).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from lionmpc.plotting import margin_axis_range
from lionmpc.report.data import ETA_LABEL, SOC_LABEL, STEP_COL, T_COL, V_LABEL, RunData

TIME_SCALE = 1.0 / 60.0  # s -> min
#: plotted unit and factor of the outputs not plotted in their own unit
DISPLAY = {ETA_LABEL: ("Lithium plating overpotential [mV]", 1e3)}
COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2",
          "#7f7f7f", "#bcbd22", "#17becf")


def plotly_modules() -> tuple[Any, Any]:
    """``(plotly.graph_objects, plotly.subplots)``; a clear error when plotly is missing."""
    try:
        import plotly.graph_objects as go
        from plotly.subplots import make_subplots
    except ImportError as err:
        raise ModuleNotFoundError(
            "the HTML report needs plotly (a lionmpc dependency): install it with "
            "`pip install 'plotly>=5.24'`") from err
    return go, make_subplots


def _list(a: Any) -> list[float | None]:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(a, dtype=float)]


def _display(label: str) -> tuple[str, float]:
    return DISPLAY.get(label, (label, 1.0))


def panel_labels(runs: Sequence[RunData]) -> list[str]:
    """The outputs drawn in the main figure: cell voltage, SOC and plating
    overpotential when the runs have them, plus every controlled output (with a
    setpoint column); for a model without any of them (the thin film), every plant
    output [decision: the P2D's other outputs, e.g. stoichiometries, are in the CSV]."""
    have: list[str] = []
    for run in runs:
        for lab in run.plant_labels():
            if lab not in have:
                have.append(lab)
    chosen = [lab for lab in (V_LABEL, SOC_LABEL, ETA_LABEL) if lab in have]
    for run in runs:
        cols = run.steps.columns if run.steps is not None else []
        for c in cols:
            if c.startswith("Setpoint ") and c[len("Setpoint "):] in have \
                    and c[len("Setpoint "):] not in chosen:
                chosen.append(c[len("Setpoint "):])
    return chosen or have


def trace_figure(runs: Sequence[RunData], bounds: Mapping[str, Mapping[str, tuple]],
                 sampled: bool = True, title: str = "") -> Any:
    """Applied input and plant outputs against time, runs overlaid: the dense plant
    trajectory as lines (right limits included, so input steps and the algebraic jumps
    show), the sampled plant values of closed loops as markers (``sampled``), setpoints
    dotted, bounds dashed. ``bounds``: run name -> label -> (lower, upper)."""
    go, make_subplots = plotly_modules()
    labels = panel_labels(runs)
    inputs = []
    for run in runs:
        if run.input_column and run.input_column not in inputs:
            inputs.append(run.input_column)
    rows = [("input", c) for c in inputs] + [("output", lab) for lab in labels]
    titles = [c if kind == "input" else _display(c)[0] for kind, c in rows]
    fig = make_subplots(rows=len(rows), cols=1, shared_xaxes=True, vertical_spacing=0.04,
                        subplot_titles=titles)
    for i, run in enumerate(runs):
        color = COLORS[i % len(COLORS)]
        t = run.dense[T_COL].to_numpy(dtype=float)
        for r, (kind, key) in enumerate(rows, start=1):
            col = key if kind == "input" else run.plant_column(key)
            if col is None or col not in run.dense.columns:
                continue
            scale = 1.0 if kind == "input" else _display(key)[1]
            y = run.dense[col].to_numpy(dtype=float) * scale
            fig.add_trace(go.Scatter(
                x=_list(t * TIME_SCALE), y=_list(y), mode="lines", name=f"{run.name}",
                legendgroup=run.name, showlegend=r == 1, line={"color": color, "width": 1.6},
                meta={"run": run.name, "column": col, "table": "dense", "scale": scale,
                      "time_scale": TIME_SCALE},
                hovertemplate=f"{run.name}<br>%{{x:.2f}} min<br>%{{y:.5g}}<extra>plant, "
                              "dense</extra>"), row=r, col=1)
            if sampled and run.steps is not None and col in run.steps.columns:
                ts = run.steps[T_COL].to_numpy(dtype=float)
                ys = run.steps[col].to_numpy(dtype=float) * scale
                fig.add_trace(go.Scatter(
                    x=_list(ts * TIME_SCALE), y=_list(ys), mode="markers",
                    name=f"{run.name} sampled", legendgroup=run.name, showlegend=False,
                    marker={"color": color, "size": 5, "symbol": "circle-open"},
                    meta={"run": run.name, "column": col, "table": "steps", "scale": scale,
                          "time_scale": TIME_SCALE},
                    hovertemplate=f"{run.name}<br>%{{x:.2f}} min<br>%{{y:.5g}}<extra>sampled"
                                  " (right limit)</extra>"), row=r, col=1)
            sp = f"Setpoint {key}"
            if kind == "output" and run.steps is not None and sp in run.steps.columns:
                ts = run.steps[T_COL].to_numpy(dtype=float)
                fig.add_trace(go.Scatter(
                    x=_list(ts * TIME_SCALE), y=_list(run.steps[sp].to_numpy(dtype=float)
                                                      * scale),
                    mode="lines", line={"color": color, "dash": "dot", "shape": "hv",
                                        "width": 1}, name=f"{run.name} setpoint",
                    legendgroup=run.name, showlegend=False,
                    meta={"run": run.name, "column": sp, "table": "steps", "scale": scale,
                          "time_scale": TIME_SCALE}), row=r, col=1)
    for r, (kind, key) in enumerate(rows, start=1):
        if kind != "output":
            continue
        scale = _display(key)[1]
        los = {b[key][0] for b in bounds.values() if key in b and np.isfinite(b[key][0])}
        his = {b[key][1] for b in bounds.values() if key in b and np.isfinite(b[key][1])}
        for b in sorted(los | his):
            fig.add_hline(y=b * scale, line={"dash": "dash", "color": "black", "width": 1},
                          annotation_text=f"bound {b * scale:g}", annotation_font_size=9,
                          row=r, col=1)
        if key == ETA_LABEL and los:
            data = np.concatenate([run.dense[c].to_numpy(dtype=float) for run in runs
                                   if (c := run.plant_column(key))])
            lo, hi = margin_axis_range(data, min(los))
            fig.update_yaxes(range=[lo * scale, hi * scale], row=r, col=1)
    fig.update_xaxes(title_text="Time [min]", row=len(rows), col=1)
    fig.update_layout(height=max(260 * len(rows), 400), title=title or None,
                      hovermode="closest", margin={"t": 60, "l": 60, "r": 20, "b": 40},
                      legend={"orientation": "h", "y": 1.02, "yanchor": "bottom"})
    return fig


def left_limits(run: RunData, t_next: np.ndarray, col: str) -> np.ndarray:
    """Plant value at each ``t_next = t_k + dt`` under the input ``u_k`` (the left limit:
    the last dense point of step k, or the first dense point at that time when the
    table has no ``Step [-]`` column); NaN where the dense table has no such point."""
    d = run.dense
    t = d[T_COL].to_numpy(dtype=float)
    y = d[col].to_numpy(dtype=float)
    out = np.full(len(t_next), np.nan)
    if STEP_COL in d.columns and run.steps is not None:
        k = d[STEP_COL].to_numpy(dtype=int)
        ks = run.steps[STEP_COL].to_numpy(dtype=int)
        for i, step in enumerate(ks[: len(t_next)]):
            idx = np.nonzero(k == step)[0]
            if idx.size and np.isclose(t[idx[-1]], t_next[i], rtol=0, atol=1e-9):
                out[i] = y[idx[-1]]
        return out
    for i, tn in enumerate(t_next):
        idx = np.nonzero(np.isclose(t, tn, rtol=0, atol=1e-9))[0]
        if idx.size:
            out[i] = y[idx[0]]
    return out


def prediction_figure(run: RunData, labels: Sequence[str]) -> tuple[Any, list[str]] | None:
    """The controller's one-step-ahead predicted outputs (at t_k + dt, under u_k) beside
    the plant's dense trajectory, one panel per label; None when the run holds no
    predictions. Returns (figure, one line per label with the largest |predicted -
    plant| at the predicted instants)."""
    pred = run.prediction
    if pred is None:
        return None
    go, make_subplots = plotly_modules()
    labels = [lab for lab in labels if lab in pred.labels and run.plant_column(lab)]
    if not labels:
        return None
    fig = make_subplots(rows=len(labels), cols=1, shared_xaxes=True, vertical_spacing=0.06,
                        subplot_titles=[_display(lab)[0] for lab in labels])
    t_next = pred.t + pred.dt
    notes = []
    for r, lab in enumerate(labels, start=1):
        col = run.plant_column(lab)
        scale = _display(lab)[1]
        j = pred.labels.index(lab)
        t = run.dense[T_COL].to_numpy(dtype=float)
        fig.add_trace(go.Scatter(
            x=_list(t * TIME_SCALE), y=_list(run.dense[col].to_numpy(dtype=float) * scale),
            mode="lines", name="plant (dense)", showlegend=r == 1,
            line={"color": COLORS[0], "width": 1.6},
            meta={"run": run.name, "column": col, "table": "dense", "scale": scale,
                  "time_scale": TIME_SCALE}), row=r, col=1)
        yp = pred.y_pred[:, 0, j]
        fig.add_trace(go.Scatter(
            x=_list(t_next * TIME_SCALE), y=_list(yp * scale), mode="markers",
            name="predicted one step ahead", showlegend=r == 1,
            marker={"color": COLORS[1], "size": 6, "symbol": "x"},
            meta={"run": run.name, "prediction": lab, "step": 1, "scale": scale,
                  "time_scale": TIME_SCALE}), row=r, col=1)
        actual = left_limits(run, t_next, col)
        err = np.abs(yp - actual)
        unit, s = _display(lab)[0], scale
        unit = unit[unit.rfind("[") + 1: -1] if "[" in unit else ""
        ok = np.isfinite(err)
        notes.append(f"{lab}: largest |one-step prediction - plant| "
                     + (f"{np.max(err[ok]) * s:.4g} {unit} over {int(ok.sum())} steps"
                        if ok.any() else "n/a (no plant point at the predicted instants)"))
    fig.update_xaxes(title_text="Time [min]", row=len(labels), col=1)
    fig.update_layout(height=max(240 * len(labels), 360), hovermode="closest",
                      margin={"t": 50, "l": 60, "r": 20, "b": 40},
                      legend={"orientation": "h", "y": 1.02, "yanchor": "bottom"})
    return fig, notes


def step_time_figure(runs: Sequence[RunData]) -> Any | None:
    """NMPC solve time (and whole step time) per step [ms], log axis; each run's deadline
    as a dashed line when its configuration is known; fallback steps marked. None when
    no run is a closed loop."""
    go, _ = plotly_modules()
    loops = [r for r in runs if r.closed_loop]
    if not loops:
        return None
    fig = go.Figure()
    for i, run in enumerate(loops):
        color = COLORS[i % len(COLORS)]
        st = run.steps
        k = st[STEP_COL].to_numpy(dtype=float)
        for col, dash, suffix in (("NMPC solve time [s]", "solid", "solve"),
                                  ("Step time [s]", "dot", "whole step")):
            if col not in st.columns:
                continue
            fig.add_trace(go.Scatter(
                x=_list(k), y=_list(st[col].to_numpy(dtype=float) * 1e3),
                mode="lines+markers", name=f"{run.name} {suffix}",
                line={"color": color, "dash": dash, "width": 1.3}, marker={"size": 4},
                meta={"run": run.name, "column": col, "table": "steps", "scale": 1e3,
                      "x": STEP_COL}))
        fb = st["Fallback input used"].astype(str).str.lower().isin(("true", "1")).to_numpy() \
            if "Fallback input used" in st.columns else np.zeros(len(st), dtype=bool)
        if fb.any():
            fig.add_trace(go.Scatter(
                x=_list(k[fb]), y=_list(st["NMPC solve time [s]"].to_numpy(float)[fb] * 1e3),
                mode="markers", name=f"{run.name} fallback applied",
                marker={"color": "red", "symbol": "x-thin-open", "size": 10}))
        if run.deadline is not None:
            fig.add_hline(y=run.deadline * 1e3, line={"dash": "dash", "color": color},
                          annotation_text=f"{run.name} deadline {run.deadline:g} s",
                          annotation_font_size=9)
    fig.update_yaxes(type="log", title_text="Wall time per step [ms]")
    fig.update_xaxes(title_text="NMPC step [-]")
    fig.update_layout(height=380, margin={"t": 30, "l": 60, "r": 20, "b": 40},
                      legend={"orientation": "h", "y": 1.02, "yanchor": "bottom"})
    return fig


def xy_figure(series: Sequence[tuple[str, np.ndarray, np.ndarray]], x_title: str,
              y_title: str, meta: Sequence[Mapping[str, Any]] | None = None,
              y_range: tuple[float, float] | None = None,
              hline: float | None = None) -> Any:
    """Lines (name, x, y) on one axis (for the paper figures of the index)."""
    go, _ = plotly_modules()
    fig = go.Figure()
    for i, (name, x, y) in enumerate(series):
        fig.add_trace(go.Scatter(x=_list(x), y=_list(y), mode="lines", name=name,
                                 line={"color": COLORS[i % len(COLORS)], "width": 1.5},
                                 meta=dict(meta[i]) if meta else None))
    if hline is not None:
        fig.add_hline(y=hline, line={"dash": "dash", "color": "black", "width": 1},
                      annotation_text=f"bound {hline:g}", annotation_font_size=9)
    fig.update_xaxes(title_text=x_title)
    fig.update_yaxes(title_text=y_title)
    if y_range is not None:
        fig.update_yaxes(range=list(y_range))
    fig.update_layout(height=340, margin={"t": 30, "l": 60, "r": 20, "b": 40},
                      legend={"orientation": "h", "y": 1.02, "yanchor": "bottom"})
    return fig
