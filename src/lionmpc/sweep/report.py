"""``report.html`` of a sweep's results folder, and the answer of a tuning study.

One row of the dataset is one finished closed loop (``lionmpc.sweep.schema``): its
axis values (``"tuning.p"``, ``"mismatch.Ds_p [%]"``, ...), its status and reason, and
its summary metrics measured on the PLANT's dense trajectory ("Minimum plating
overpotential [V]", "Maximum voltage [V]", "Time to 95 % SOC [s]", ...).

A *tuning* is one combination of the axes that are not plant mismatch (every axis
not under ``mismatch.``: p, m, dt, weights, ...); its *plants* are the rows with the
same tuning and different mismatch values.

The safe region [decision]: a tuning is *safe* when every one of its plants finished
(status ok) with ``eta_plating >= eta_min - tol`` and ``V <= V_max + tol`` on the
plant's dense trajectory. ``tol`` is 0.1 mV by default: the bounds are enforced in
the controller's model (IPOPT's constraint tolerance 1e-8 on scaled outputs), and a
miss of less than 0.1 mV is below the plant integrator's own error on these outputs
(IDAS, reltol 1e-6 on states of order 1 to 1e4) - a tuning that misses by more is
not called safe. A failed plant makes its tuning not safe (nothing is proven about
it). A tuning with fewer plants than the sweep asks for (a partial, resumable
dataset) is "safe so far": reported apart, never as proven.

The fastest safe tuning [decision]: the smallest WORST-CASE time to 95 % SOC over the
tuning's plants (a tuning is as fast as its slowest mismatched plant); a plant that
never reaches 95 % gives the tuning an infinite time.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from lionmpc.report.figures import COLORS, plotly_modules
from lionmpc.report.html import Page, esc, table, versions_section

T95 = "Time to 95 % SOC [s]"
T80 = "Time to 80 % SOC [s]"
T99 = "Time to 99 % SOC [s]"
ETA = "Minimum plating overpotential [V]"
VMAX = "Maximum voltage [V]"
#: the status of a closed loop that finished (its metrics are valid)
STATUS_OK = "ok"
#: the axis sections that are plant mismatch (everything else is part of a tuning)
MISMATCH_PREFIX = "mismatch."
#: sections of a sweep's axis columns (the charge configuration's and the mismatch)
AXIS_SECTIONS = ("cell.", "objective.", "constraints.", "tuning.", "start.", "feedback.",
                 "run.", MISMATCH_PREFIX)
#: the safe region's tolerance on both bounds [V] (module docstring)
TOL = 1e-4
#: the resolved sweep file and the per-run folders in a sweep's output folder
SWEEP_FILE = "sweep.toml"
RUNS_DIR = "runs"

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
    return [c for c in axis_columns(frame) if str(c).startswith(MISMATCH_PREFIX)]


def tuning_columns(frame: pd.DataFrame) -> list[str]:
    """The axis columns that make a tuning (every axis that is not mismatch)."""
    return [c for c in axis_columns(frame) if not str(c).startswith(MISMATCH_PREFIX)]


def is_ok(frame: pd.DataFrame) -> pd.Series:
    """Rows whose closed loop finished (metrics valid)."""
    return frame["status"].astype(str) == STATUS_OK


def _short(col: str) -> str:
    """``"tuning.dt"`` -> ``"dt"``, ``"mismatch.Ds_p [%]"`` -> ``"Ds_p [%]"``."""
    return str(col).split(".", 1)[1] if "." in str(col) else str(col)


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


def study_answer(table_: pd.DataFrame, n_best: int = 5) -> dict[str, Any]:
    """The answer of a tuning study from :func:`safe_tunings`' table: the safe tunings
    (proven: every plant ran; so far: some plants still to run) and the fastest of them."""
    safe = table_[table_[SAFE] & table_[COMPLETE]]
    so_far = table_[table_[SAFE] & ~table_[COMPLETE]]
    tcols = [c for c in table_.columns if str(c).startswith(AXIS_SECTIONS)]

    def describe(rows: pd.DataFrame) -> list[dict[str, Any]]:
        return [{**{_short(c): r[c] for c in tcols}, WORST_T95: r[WORST_T95],
                 WORST_ETA: r[WORST_ETA], WORST_V: r[WORST_V], PLANTS: r[PLANTS]}
                for _, r in rows.head(n_best).iterrows()]

    return {"tunings": len(table_), "safe": len(safe), "safe so far": len(so_far),
            "fastest safe": describe(safe), "fastest safe so far": describe(so_far)}


def tuning_label(row: Mapping[str, Any], cols: Sequence[str]) -> str:
    """``"p=4, m=1, dt=30"`` of a tuning row."""
    return ", ".join(f"{_short(c).split(' [')[0]}={_num(row[c])}" for c in cols)


def _num(v: Any) -> str:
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
                        subplot_titles=[f"{_short(facet)} = {_num(f)}" if facet else ""
                                        for f in facets])
    for i, f in enumerate(facets):
        part = frame if facet is None else frame[frame[facet] == f]
        xs, ys, z = pivot(part, x, y, value, how)
        zs = [[None if v is None else v * scale for v in row] for row in z]
        text = [["" if v is None else f"{v:.4g}" for v in row] for row in zs]
        fig.add_trace(go.Heatmap(
            x=xs, y=ys, z=zs, text=text, texttemplate="%{text}", coloraxis="coloraxis",
            hovertemplate=(f"{_short(x)}=%{{x}}<br>{_short(y)}=%{{y}}<br>"
                           f"{how} {esc(value)}: %{{z:.4g}} {unit}<extra></extra>"),
            meta={"column": value, "agg": how, "facet": facet,
                  "facet_value": None if f is None else _json_list([f])[0], "scale": scale}),
            row=1, col=i + 1)
        fig.update_xaxes(title_text=_short(x), type="category", row=1, col=i + 1)
        fig.update_yaxes(title_text=_short(y) if i == 0 else None, type="category",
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
            name=f"{_short(color)} = {_num(c)}" if color else _short(y),
            text=[str(v) for v in g["id"]], hovertemplate="%{text}: %{x}, %{y:.4g}",
            marker={"color": COLORS[i % len(COLORS)], "size": 7, "opacity": 0.75},
            meta={"x": x, "y": y, "color": color,
                  "color_value": None if c is None else _json_list([c])[0],
                  "scale": y_scale}))
    if hline is not None:
        fig.add_hline(y=hline, line={"dash": "dash", "color": "black", "width": 1},
                      annotation_text=f"bound {hline:g}", annotation_font_size=9)
    fig.update_xaxes(title_text=_short(x))
    fig.update_yaxes(title_text=y_title or y)
    fig.update_layout(title={"text": title, "font": {"size": 13}}, height=360,
                      margin={"t": 60, "l": 60, "r": 20, "b": 40},
                      legend={"orientation": "h", "y": 1.02, "yanchor": "bottom"})
    return fig


def load_results(folder: str | Path) -> pd.DataFrame:
    """The rows of a sweep's results folder (``DIR/results/``, a Parquet dataset);
    FileNotFoundError naming the folder when there is none."""
    path = Path(folder) / "results"
    if not path.is_dir() or not any(path.rglob("*.parquet")):
        raise FileNotFoundError(f"{folder}: no sweep results (no Parquet files under "
                                f"{path})")
    return pd.read_parquet(path)


def is_sweep_folder(path: str | Path) -> bool:
    """Whether ``path`` is a sweep's output folder (a ``results/`` Parquet dataset)."""
    p = Path(path) / "results"
    return p.is_dir() and any(p.rglob("*.parquet"))


def _sweep_file(folder: Path) -> dict[str, Any]:
    """The resolved sweep file of ``folder`` (``sweep.toml``), {} when absent."""
    import tomllib

    path = folder / SWEEP_FILE
    if not path.exists():
        return {}
    with path.open("rb") as fh:
        return tomllib.load(fh)


def bounds_of(spec: Mapping[str, Any]) -> tuple[SafetyBounds, str]:
    """The safe region's bounds from a resolved sweep file's base configuration
    (``[base.constraints] v_max`` / ``eta_min``), and a note of where they came from."""
    cons = dict(spec.get("base", {}).get("constraints", {}))
    v_max = cons.get("v_max")
    eta_min = cons.get("eta_min")
    note = []
    if v_max is None:
        v_max = 4.2
        note.append("V_max = 4.2 V (not in the sweep file: the paper cell's cut-off)")
    if eta_min is None:
        eta_min = 0.0
        note.append("eta_min = 0 V (not in the sweep file)")
    return SafetyBounds(eta_min=float(eta_min), v_max=float(v_max)), "; ".join(note)


def expected_plants(spec: Mapping[str, Any], frame: pd.DataFrame) -> int:
    """How many plants (mismatch combinations) each tuning has in the sweep: from the
    dataset (the distinct mismatch combinations recorded; 1 without mismatch axes)."""
    mcols = mismatch_columns(frame)
    return int(frame[mcols].drop_duplicates().shape[0]) if mcols else 1


def expected_total(spec: Mapping[str, Any]) -> int | None:
    """How many closed loops the sweep has (None when the sweep file is not known)."""
    return None


def run_config_path(folder: Path, run_id: Any) -> Path:
    """Where the sweep keeps the configuration of closed loop ``run_id``."""
    return folder / RUNS_DIR / str(run_id) / "config.toml"


def _worst_rows(frame: pd.DataFrame, folder: Path, col: str, ascending: bool, n: int,
                cols: Sequence[str]) -> str:
    rows = frame[is_ok(frame)].sort_values(col, ascending=ascending).head(n)
    out = []
    for _, r in rows.iterrows():
        cfg = run_config_path(folder, r["id"])
        link = (f"<a href='{esc(cfg.relative_to(folder).as_posix())}'>{esc(r['id'])}</a>"
                if cfg.exists() else esc(r["id"]))
        cells = "".join(f"<td class=num>{esc(_num(r[c]))}</td>" for c in cols)
        out.append(f"<tr><td>{link}</td>{cells}<td class=num>{1e3 * float(r[ETA]):.3f}</td>"
                   f"<td class=num>{float(r[VMAX]):.5f}</td>"
                   f"<td class=num>{esc(_fmt_t(r[T95]))}</td>"
                   f"<td>{esc(cfg.relative_to(folder).as_posix())}</td></tr>")
    head = "".join(f"<th>{esc(h)}</th>" for h in
                   ["id", *[_short(c) for c in cols], "min eta_plating [mV]", "max V [V]",
                    "t95 [s]", "configuration"])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(out)}</tbody></table>"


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
            [*names, "worst t95 [s]", "worst min eta_plating [mV]", "worst max V [V]",
             "plants"],
            [[*[r[k] for k in names], _fmt_t(r[WORST_T95]), 1e3 * r[WORST_ETA], r[WORST_V],
              r[PLANTS]] for r in rows]))
    if not ans["safe"] and not ans["safe so far"]:
        parts.append("<p class='bad'>No tuning of the sweep is safe.</p>")
    return "".join(parts)


def _tuning_heatmaps(page: Page, tab: pd.DataFrame, tcols: Sequence[str]) -> None:
    if len(tcols) < 2:
        return
    x, y = ("tuning.m", "tuning.p") if {"tuning.m", "tuning.p"} <= set(tcols) else tcols[:2]
    rest = [c for c in tcols if c not in (x, y)]
    facet = "tuning.dt" if "tuning.dt" in rest else (rest[0] if rest else None)
    note = ("" if len(rest) <= 1 else
            f" (other axes {[_short(c) for c in rest if c != facet]}: the best over them)")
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
    note = ""
    if bounds is None:
        bounds, note = bounds_of(spec)
    tcols, mcols = tuning_columns(frame), mismatch_columns(frame)
    n_plants = expected_plants(spec, frame)
    tab = safe_tunings(frame, bounds, n_plants=n_plants)
    ans = study_answer(tab)
    proven = tab[tab[SAFE] & tab[COMPLETE]]
    best = proven.iloc[0].to_dict() if len(proven) else None
    ok = is_ok(frame)
    page = Page(f"Sweep report: {spec.get('name', folder.name)}")
    total = expected_total(spec)
    page.add(f"<p class='note'>Folder: {esc(folder)}; {len(frame)} closed loops recorded"
             f"{'' if total is None else f' of {total}'} ({int(ok.sum())} finished, "
             f"{int((~ok).sum())} failed); {len(tab)} tunings x {n_plants} plants. Axes: "
             f"{esc(', '.join(axis_columns(frame)))}.</p>")
    if note:
        page.add(f"<p class='note'>Bounds: {esc(note)}.</p>")
    page.add("<nav><a href='#answer'>answer</a><a href='#safe'>safe region</a>"
             "<a href='#heatmaps'>heatmaps</a><a href='#scatter'>scatter</a>"
             "<a href='#worst'>worst runs</a><a href='#failed'>failed</a></nav>")
    page.heading("Which tunings are safe, and which charges fastest", anchor="answer")
    page.add(_answer_html(ans, bounds, n_plants))
    page.heading("Safe region of the tuning grid", anchor="safe")
    page.para(__doc__.split("The safe region [decision]: ", 1)[1].split("\n\n")[0]
              .replace("\n", " "), "note")
    shown = tab.copy()
    shown[WORST_ETA] = shown[WORST_ETA] * 1e3
    for c in (WORST_T95, MEDIAN_T95):
        shown[c] = [_fmt_t(v) for v in shown[c]]
    page.add(table([*[_short(c) for c in tcols], PLANTS, FAILED,
                    "Worst min eta_plating [mV]", WORST_V, WORST_T95, MEDIAN_T95, SAFE,
                    COMPLETE, WHY], _rows(shown), cls="safe-region"))
    page.heading("Heatmaps", anchor="heatmaps")
    _tuning_heatmaps(page, tab, tcols)
    _mismatch_heatmaps(page, frame, mcols, best, tcols)
    page.heading("Scatter plots", anchor="scatter")
    good = frame[ok]
    if len(good) and tcols:
        x = "tuning.p" if "tuning.p" in tcols else tcols[0]
        color = "tuning.dt" if "tuning.dt" in tcols and x != "tuning.dt" else None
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
    page.add("<h3>Lowest plating margin</h3>" + _worst_rows(frame, folder, ETA, True, 10, acols))
    page.add("<h3>Highest voltage</h3>" + _worst_rows(frame, folder, VMAX, False, 10, acols))
    page.heading("Failed points", anchor="failed")
    bad = frame[~ok]
    if len(bad):
        page.add(table(["id", "status", *[_short(c) for c in acols], "reason"],
                       [[r["id"], r["status"], *[r[c] for c in acols], r["reason"]]
                        for _, r in bad.iterrows()], cls="failed"))
    else:
        page.para("None: every recorded closed loop finished.", "good")
    if spec:
        page.heading("Sweep file", anchor="spec")
        page.add(f"<pre>{esc(json.dumps(spec, indent=1, default=str))}</pre>")
    page.add(versions_section())
    return page.write(Path(path) if path is not None else folder / "report.html")


def _rows(frame: pd.DataFrame) -> list[list[Any]]:
    return [list(r) for r in frame.itertuples(index=False, name=None)]
