"""The run report of a real (short) P2D closed loop: figures, numbers, axes, offline."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ETA_MIN, figures, flags, floats, read_csv_columns, summary_of

from lionmpc.report import write_run_report

ETA = "Plant Lithium plating overpotential [V]"


@pytest.fixture(scope="module")
def reports(p2d_loop, tmp_path_factory):
    out = tmp_path_factory.mktemp("reports")
    return {"record": write_run_report(p2d_loop["record"], out / "record.html"),
            "csv": write_run_report(p2d_loop["csv"], out / "csv.html"),
            "result": write_run_report(p2d_loop["result"], out / "result.html",
                                       name="in-memory")}


def _html(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def test_every_figure_is_embedded(reports):
    """Would fail if a figure went missing (traces, predictions, step times)."""
    for kind in ("record", "result"):
        names = set(figures(_html(reports[kind])))
        assert {n.split(":")[0] for n in names} >= {"traces", "prediction", "timing"}, names
    # the to_csv tables hold no predictions: the per-step prediction-error columns instead
    names = {n.split(":")[0] for n in figures(_html(reports["csv"]))}
    assert names >= {"traces", "prediction-error", "timing"}, names


@pytest.mark.parametrize("kind", ["record", "csv"])
def test_trace_data_equal_the_csv_columns(p2d_loop, reports, kind):
    """Every data trace equals its CSV column (read here with the csv module) times its
    declared scale; would fail on a wrong column, a dropped point or a wrong unit."""
    folder = p2d_loop["record"] if kind == "record" else p2d_loop["csv"].parent
    tables = ({"dense": read_csv_columns(folder / "dense.csv"),
               "steps": read_csv_columns(folder / "steps.csv")} if kind == "record" else
              {"dense": read_csv_columns(folder / "nmpc-v-dense.csv"),
               "steps": read_csv_columns(folder / "nmpc-v.csv")})
    checked = set()
    for fig in figures(_html(reports[kind])).values():
        for tr in fig["data"]:
            meta = tr.get("meta") or {}
            if "table" not in meta:
                continue
            tab = tables[meta["table"]]
            y = floats(tab[meta["column"]]) * meta["scale"]
            x = (floats(tab[meta["x"]]) if "x" in meta else
                 floats(tab["Time [s]"]) * meta["time_scale"])
            ty = np.array([np.nan if v is None else v for v in tr["y"]], dtype=float)
            # JSON carries the shortest round-trip repr: equal to rounding (1e-15 rel)
            np.testing.assert_allclose(ty, y, rtol=1e-14, atol=0, equal_nan=True)
            np.testing.assert_allclose(np.array(tr["x"], dtype=float), x, rtol=1e-14)
            checked.add((meta["table"], meta["column"]))
    for col in ("Applied current density [A.m-2]", "Plant Cell voltage [V]",
                "Plant State of charge [%]", ETA):
        assert ("dense", col) in checked and ("steps", col) in checked, col
    assert ("steps", "NMPC solve time [s]") in checked


def test_predictions_are_the_controllers(p2d_loop, reports):
    """The predicted points are the result's y_pred at i = 1 (under u_k), at t_k + dt."""
    res = p2d_loop["result"]
    fig = next(f for n, f in figures(_html(reports["record"])).items()
               if n.startswith("prediction:"))
    pred = [t for t in fig["data"] if (t.get("meta") or {}).get("prediction")]
    assert pred, "no prediction traces"
    for tr in pred:
        label = tr["meta"]["prediction"]
        j = [res.output_labels[n] for n in res.output_names].index(label)
        np.testing.assert_allclose(tr["y"], res.y_pred[:, 0, j] * tr["meta"]["scale"],
                                   rtol=1e-14)
        np.testing.assert_allclose(tr["x"], (res.t + res.dt) / 60.0, rtol=1e-14)


def _num(text: str) -> float:
    return float("nan") if text in ("never", "n/a") else float(text)


def _time_to(t: np.ndarray, y: np.ndarray, level: float) -> float:
    for i in range(len(y)):
        if y[i] >= level:
            if i == 0:
                return float(t[0])
            return float(t[i - 1] + (t[i] - t[i - 1]) * (level - y[i - 1]) / (y[i] - y[i - 1]))
    return float("nan")


def test_summary_equals_values_recomputed_from_the_csv(p2d_loop, reports):
    """Each summary number against an independent computation from the CSV files (the
    charge also against the per-sample inputs times dt); tolerance: the report prints 5
    significant digits (relative 5e-5)."""
    rec = p2d_loop["record"]
    dense, steps = read_csv_columns(rec / "dense.csv"), read_csv_columns(rec / "steps.csv")
    t, soc = floats(dense["Time [s]"]), floats(dense["Plant State of charge [%]"])
    eta, v = floats(dense[ETA]), floats(dense["Plant Cell voltage [V]"])
    u_steps = floats(steps["Applied current density [A.m-2]"])
    solve = floats(steps["NMPC solve time [s]"])
    want = {
        "Time to 50 % SOC [s]": _time_to(t, soc, 50.0),
        "Final SOC [%]": soc[-1],
        "Charge passed [A.h.m-2]": float(np.sum(u_steps * 30.0) / 3600.0),
        "Max cell voltage [V]": v.max(),
        "Min plating overpotential [mV]": eta.min() * 1e3,
        "Plating bound [mV]": ETA_MIN * 1e3,
        "NMPC steps": len(solve),
        "Failed steps": int((~flags(steps["NMPC success"])).sum()),
        "Fallback steps": int(flags(steps["Fallback input used"]).sum()),
        "NMPC solve time median [ms]": np.median(solve) * 1e3,
        "NMPC solve time p95 [ms]": np.percentile(solve, 95) * 1e3,
        "NMPC solve time max [ms]": solve.max() * 1e3,
        "Lithium plating overpotential: dense points below 0.05 V": int(
            (eta < ETA_MIN - 1e-6).sum()),
        "Cell voltage: dense points above 4.2 V": int((v > 4.2 + 1e-6).sum()),
    }
    for kind in ("record", "result"):
        got = summary_of(_html(reports[kind]))
        for key, value in want.items():
            if key == "Time to 50 % SOC [s]":
                key = "Time to 80 % SOC [s]"  # the report's levels: 80/95/99 %
                value = _time_to(t, soc, 80.0)
            assert key in got, (kind, key, sorted(got))
            np.testing.assert_allclose(_num(got[key]), value, rtol=5e-5, atol=1e-9,
                                       equal_nan=True, err_msg=f"{kind}: {key}")
    assert soc[0] < 50 < soc[-1]  # the loop really charges (the fixture's promise)


def test_plating_axis_shows_the_margin(p2d_loop, reports):
    """The eta panel's range holds the bound and the data minimum and is tens of mV wide,
    not the 0-800 mV of an autoscaled charge; the bound is drawn as a line."""
    eta = floats(read_csv_columns(p2d_loop["record"] / "dense.csv")[ETA]) * 1e3
    bound = ETA_MIN * 1e3
    assert 0 < eta.min() - bound < 30  # the data come close to the bound
    fig = next(f for n, f in figures(_html(reports["record"])).items()
               if n.startswith("traces:"))
    axis = next(tr.get("yaxis", "y") for tr in fig["data"]
                if (tr.get("meta") or {}).get("column") == ETA)
    key = "yaxis" if axis == "y" else "yaxis" + axis[1:]
    lo, hi = fig["layout"][key]["range"]
    assert lo < bound < hi and lo < eta.min() < hi
    assert hi - lo < 100.0, (lo, hi)
    lines = [s for s in fig["layout"].get("shapes", []) if s.get("yref", "").startswith(axis)
             and s["y0"] == s["y1"]]
    assert any(abs(s["y0"] - bound) < 1e-9 for s in lines), lines


def test_deadline_is_drawn(p2d_loop, reports):
    """The step-time figure carries the controller's deadline (dt = 30 s by default)."""
    fig = next(f for n, f in figures(_html(reports["record"])).items()
               if n.startswith("timing:"))
    ys = [s["y0"] for s in fig["layout"].get("shapes", [])]
    assert 30_000.0 in ys, ys


def test_the_page_loads_nothing(reports):
    """Offline: no script, stylesheet or image from a URL; plotly.js is inline."""
    html = _html(reports["record"])
    assert not re.search(r"<script[^>]*\bsrc\s*=", html, re.I)
    assert not re.search(r"<link[^>]*href\s*=\s*['\"]?(https?:)?//", html, re.I)
    assert not re.search(r"<img[^>]*src\s*=\s*['\"]?(https?:)?//", html, re.I)
    assert "Plotly.newPlot" in html and len(html) > 1_000_000  # plotly.js embedded


def test_configuration_and_versions(p2d_loop, reports):
    """The configuration table comes from run.json (the controller's horizon and bounds),
    the versions table names the five packages."""
    html = _html(reports["record"])
    assert "controller.p" in html and "controller.output_bounds.eta_plating" in html
    for pkg in ("lionmpc", "casadi", "numpy", "python", "plotly"):
        assert f"<td>{pkg}</td>" in html, pkg


def test_an_unfinished_run_says_so(p2d_loop, tmp_path):
    """A record still marked "running" (killed) is reported as incomplete, loudly."""
    import json
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(p2d_loop["record"], rec)
    side = json.loads((rec / "run.json").read_text())
    side["outcome"] = "running"
    (rec / "run.json").write_text(json.dumps(side))
    html = write_run_report(rec, tmp_path / "r.html").read_text()
    assert "class='bad'>Outcome: running" in html


def test_missing_plotly_is_a_clear_error(p2d_loop, tmp_path, monkeypatch):
    for mod in [m for m in sys.modules if m == "plotly" or m.startswith("plotly.")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setitem(sys.modules, "plotly", None)
    with pytest.raises(ModuleNotFoundError, match="pip install 'plotly"):
        write_run_report(p2d_loop["record"], tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists()


def test_bad_sources_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such"):
        write_run_report(tmp_path / "nothing", tmp_path / "r.html")
    with pytest.raises(ValueError, match="holds 0 runs"):
        write_run_report(tmp_path, tmp_path / "r.html")
