"""Plotly figures of a sweep's rows: heatmaps over two axes and scatter plots.

Every trace carries ``meta`` naming the dataset column it shows, the aggregation and
the scale, so a reader (and the tests) can check it against the Parquet rows.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from lionmpc.report.figures import COLORS, plotly_modules
from lionmpc.report.html import esc


def short_name(col: str) -> str:
    """``"tuning.dt"`` -> ``"dt"``, ``"mismatch.Ds_p [%]"`` -> ``"Ds_p [%]"``."""
    return str(col).split(".", 1)[1] if "." in str(col) else str(col)


def num_text(v: Any) -> str:
    if isinstance(v, float | np.floating) and float(v).is_integer():
        return str(int(v))
    return f"{v:g}" if isinstance(v, float | np.floating) else str(v)


def _json_list(values: Any) -> list[Any]:
    out = []
    for v in np.asarray(values, dtype=object).ravel():
        if isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool):
            out.append(float(v) if np.isfinite(float(v)) else None)
        else:
            out.append(str(v))
    return out


def pivot(frame: pd.DataFrame, x: str, y: str, value: str, how: str
          ) -> tuple[list[Any], list[Any], list[list[float | None]]]:
    """``(x values, y values, z[y][x])`` of ``value`` over ``x`` and ``y``, aggregated
    with ``how`` ("min", "max", "median") over the other columns; missing cells None."""
    vals = frame[value].astype(float).replace([np.inf, -np.inf], np.nan)
    tab = (frame.assign(_v=vals).groupby([y, x], dropna=False)["_v"].agg(how)
           .unstack(x))
    xs = sorted(frame[x].dropna().unique())
    ys = sorted(frame[y].dropna().unique())
    tab = tab.reindex(index=ys, columns=xs)
    z = [[None if not np.isfinite(v) else float(v) for v in row] for row in tab.to_numpy(float)]
    return _json_list(xs), _json_list(ys), z


def heatmap_figure(frame: pd.DataFrame, x: str, y: str, value: str, how: str, title: str,
                   facet: str | None = None, scale: float = 1.0, unit: str = "",
                   reverse: bool = False) -> Any:
    """Heatmaps of ``value * scale`` over ``x`` and ``y``, one panel per ``facet`` value.

    Each trace's ``meta`` = {"column", "agg", "facet", "facet_value", "scale"}: the
    z values are ``pivot(rows of the panel, x, y, column, agg) * scale`` (tests and readers
    can check them against the dataset)."""
    go, make_subplots = plotly_modules()
    facets = sorted(frame[facet].dropna().unique()) if facet else [None]
    fig = make_subplots(rows=1, cols=len(facets), horizontal_spacing=0.06,
                        subplot_titles=[f"{short_name(facet)} = {num_text(f)}" if facet else ""
                                        for f in facets])
    for i, f in enumerate(facets):
        part = frame if facet is None else frame[frame[facet] == f]
        xs, ys, z = pivot(part, x, y, value, how)
        zs = [[None if v is None else v * scale for v in row] for row in z]
        text = [["" if v is None else f"{v:.4g}" for v in row] for row in zs]
        fig.add_trace(go.Heatmap(
            x=xs, y=ys, z=zs, text=text, texttemplate="%{text}", coloraxis="coloraxis",
            hovertemplate=(f"{short_name(x)}=%{{x}}<br>{short_name(y)}=%{{y}}<br>"
                           f"{how} {esc(value)}: %{{z:.4g}} {unit}<extra></extra>"),
            meta={"column": value, "agg": how, "facet": facet,
                  "facet_value": None if f is None else _json_list([f])[0], "scale": scale}),
            row=1, col=i + 1)
        fig.update_xaxes(title_text=short_name(x), type="category", row=1, col=i + 1)
        fig.update_yaxes(title_text=short_name(y) if i == 0 else None, type="category",
                         row=1, col=i + 1)
    fig.update_layout(title={"text": title, "font": {"size": 13}},
                      coloraxis={"colorscale": "Viridis_r" if reverse else "Viridis",
                                 "colorbar": {"title": unit}},
                      height=360, margin={"t": 70, "l": 60, "r": 20, "b": 40})
    return fig


def scatter_figure(frame: pd.DataFrame, x: str, y: str, color: str | None, title: str,
                   y_scale: float = 1.0, y_title: str = "", hline: float | None = None
                   ) -> Any:
    """Points ``y * y_scale`` against ``x``, one trace per ``color`` value; each trace's
    ``meta`` = {"x", "y", "color", "color_value", "scale"}, hover names the row id."""
    go, _ = plotly_modules()
    fig = go.Figure()
    groups = frame.groupby(color, sort=True) if color else [(None, frame)]
    for i, (c, g) in enumerate(groups):
        c = c[0] if isinstance(c, tuple) else c
        yv = g[y].astype(float).replace([np.inf, -np.inf], np.nan) * y_scale
        fig.add_trace(go.Scatter(
            x=_json_list(g[x]), y=_json_list(yv), mode="markers",
            name=f"{short_name(color)} = {num_text(c)}" if color else short_name(y),
            text=[str(v) for v in g["id"]], hovertemplate="%{text}: %{x}, %{y:.4g}",
            marker={"color": COLORS[i % len(COLORS)], "size": 7, "opacity": 0.75},
            meta={"x": x, "y": y, "color": color,
                  "color_value": None if c is None else _json_list([c])[0],
                  "scale": y_scale}))
    if hline is not None:
        fig.add_hline(y=hline, line={"dash": "dash", "color": "black", "width": 1},
                      annotation_text=f"bound {hline:g}", annotation_font_size=9)
    fig.update_xaxes(title_text=short_name(x))
    fig.update_yaxes(title_text=y_title or y)
    fig.update_layout(title={"text": title, "font": {"size": 13}}, height=360,
                      margin={"t": 60, "l": 60, "r": 20, "b": 40},
                      legend={"orientation": "h", "y": 1.02, "yanchor": "bottom"})
    return fig
