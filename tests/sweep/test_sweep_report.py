"""The sweep report and the study's answer, on synthetic datasets whose answer is known
by construction (no closed loop runs here)."""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sweep_synthetic import (
    DS,
    DT,
    FAILS,
    PLANTS,
    TUNINGS,
    M,
    P,
    eta,
    synthetic_frame,
    t95,
    write_dataset,
)

from lionmpc.sweep.report import write_sweep_report
from lionmpc.sweep.safety import (
    COMPLETE,
    ETA,
    SAFE,
    STATUS_OK,
    T95,
    VMAX,
    WORST_ETA,
    WORST_T95,
    SafetyBounds,
    safe_tunings,
    study_answer,
)

pytest.importorskip("pyarrow")

def test_safe_tunings_known_answer():
    tab = safe_tunings(synthetic_frame())
    assert len(tab) == len(TUNINGS)
    key = {(r[P], r[M], r[DT]): r for _, r in tab.iterrows()}
    # by construction: (2,2,30) plates by 3 mV; (4,1,10) has a failed plant; (4,2,10)
    # exceeds 4.2 V by 0.5 mV (> the 0.1 mV tolerance); (2,2,10) misses eta >= 0 by
    # 0.05 mV, inside the tolerance: safe.
    unsafe = {(2, 2, 30.0), (4, 1, 10.0), (4, 2, 10.0)}
    assert {t for t, r in key.items() if not r[SAFE]} == unsafe
    assert key[(2, 2, 10.0)][WORST_ETA] == pytest.approx(-0.00005, abs=1e-12)
    assert "failed" in key[(4, 1, 10.0)]["Why not safe"]
    assert "V > 4.2 V" in key[(4, 2, 10.0)]["Why not safe"]
    assert bool(tab[COMPLETE].all())
    # the fastest safe tuning: the smallest worst-case t95, i.e. the largest 60 p + 30 m
    # - 5 dt among the safe ones: (4, 2, 30) (1800 - 240 - 60 + 150 + 60 + 15 = 1725 s)
    ans = study_answer(tab)
    best = ans["fastest safe"][0]
    assert (best[P], best[M], best[DT]) == (4, 2, 30.0)
    assert best[WORST_T95] == pytest.approx(t95((4, 2, 30.0), -30.0, 30.0))
    assert ans["safe"] == len(TUNINGS) - len(unsafe)
    # with the tolerance at 0, the 0.05 mV miss is a violation
    strict = safe_tunings(synthetic_frame(), SafetyBounds(tol=0.0))
    assert not strict[(strict[P] == 2) & (strict[M] == 2) & (strict[DT] == 10.0)][SAFE].item()


def test_partial_dataset_is_safe_so_far_not_proven():
    frame = synthetic_frame()
    drop = (frame[P] == 4) & (frame[M] == 2) & (frame[DT] == 30.0) & (frame[DS] == -30.0)
    tab = safe_tunings(frame[~drop], n_plants=len(PLANTS))
    row = tab[(tab[P] == 4) & (tab[M] == 2) & (tab[DT] == 30.0)].iloc[0]
    assert row[SAFE] and not row[COMPLETE] and row["Plants run"] == len(PLANTS) - 2
    ans = study_answer(tab)
    assert (4, 2, 30.0) not in {(r[P], r[M], r[DT]) for r in ans["fastest safe"]}
    assert ans["fastest safe so far"][0][P] == 4 and ans["safe so far"] == 1


def test_never_reaching_95_percent_is_the_slowest():
    frame = synthetic_frame()
    sel = (frame[P] == 4) & (frame[M] == 2) & (frame[DT] == 30.0) & (frame[DS] == 0.0)
    frame.loc[sel, T95] = np.nan
    tab = safe_tunings(frame)
    row = tab[(tab[P] == 4) & (tab[M] == 2) & (tab[DT] == 30.0)].iloc[0]
    assert row[SAFE] and np.isinf(row[WORST_T95])
    # the next fastest safe: (2, 2, 10) with 1800 - 120 - 60 + 50 + 60 + 15 = 1745 s
    best = study_answer(tab)["fastest safe"][0]
    assert (best[P], best[M], best[DT]) == (2, 2, 10.0)
    assert best[WORST_T95] == pytest.approx(1745.0)


def test_safe_tunings_refuses_a_frame_without_its_columns():
    with pytest.raises(ValueError, match="lacks the columns"):
        safe_tunings(synthetic_frame().drop(columns=[VMAX]))
    with pytest.raises(ValueError, match="tol"):
        SafetyBounds(tol=-1.0)


@settings(max_examples=10, deadline=None)
@given(st.permutations(range(len(TUNINGS) * len(PLANTS))),
       st.floats(min_value=-0.004, max_value=0.006))
def test_safe_means_every_plant_within_bounds(order, eta_min):
    """Invariant: a tuning is safe iff each of its rows finished with eta >= eta_min - tol
    and V <= V_max + tol (checked row by row here), whatever the row order."""
    frame = synthetic_frame().iloc[list(order)]
    b = SafetyBounds(eta_min=eta_min)
    tab = safe_tunings(frame, b)
    for _, r in tab.iterrows():
        rows = frame[(frame[P] == r[P]) & (frame[M] == r[M]) & (frame[DT] == r[DT])]
        expect = all(s == STATUS_OK and e >= eta_min - b.tol and v <= 4.2 + b.tol
                     for s, e, v in zip(rows["status"], rows[ETA], rows[VMAX], strict=True))
        assert bool(r[SAFE]) == expect


class _Tables(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self._cls: str | None = None
        self._row: list[str] | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: Any) -> None:
        if tag == "table":
            self._cls = dict(attrs).get("class", "")
            self.tables.setdefault(self._cls, [])
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._row is not None and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None and self._cls is not None:
            self.tables[self._cls].append(self._row)
            self._row = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def _figures(html: str) -> dict[str, dict[str, Any]]:
    pat = re.compile(r"<script type='application/json' class='plotly-figure' id='[^']+' "
                     r"data-name='([^']+)'>(.*?)</script>", re.S)
    return {name: json.loads(body) for name, body in pat.findall(html)}


def test_report_html_holds_the_heatmaps_data_and_the_safe_region(tmp_path):
    frame = synthetic_frame()
    write_dataset(tmp_path, frame)
    path = write_sweep_report(tmp_path)
    assert path == tmp_path / "report.html"
    html = path.read_text(encoding="utf-8")
    assert "<script src=" not in html  # self-contained
    figs = _figures(html)
    # time to 95 % over p x m, one panel per dt: the worst plant's time [min]
    hm = figs["heatmap-t95"]["data"]
    assert [tr["meta"]["facet_value"] for tr in hm] == [10.0, 30.0]
    for tr in hm:
        dt = tr["meta"]["facet_value"]
        assert tr["x"] == [1.0, 2.0] and tr["y"] == [2.0, 4.0]
        for i, p in enumerate(tr["y"]):
            for j, m in enumerate(tr["x"]):
                t = (int(p), int(m), dt)
                worst = max(t95(t, ds, kp) for ds, kp in PLANTS if FAILS.get(t) != (ds, kp))
                assert tr["z"][i][j] == pytest.approx(worst / 60.0, rel=1e-12)
    # min eta_plating over the mismatch grid, worst over the tunings [mV]
    mm = figs["heatmap-eta-mismatch"]["data"][0]
    assert mm["x"] == [-30.0, 0.0, 30.0] and mm["y"] == [-30.0, 30.0]
    for i, kp in enumerate(mm["y"]):
        for j, ds in enumerate(mm["x"]):
            worst = min(eta(t, ds, kp) for t in TUNINGS if FAILS.get(t) != (ds, kp))
            assert mm["z"][i][j] == pytest.approx(1e3 * worst, rel=1e-12)
    assert "heatmap-eta-mismatch-best" in figs and "scatter-eta" in figs
    # the safe-region table: one row per tuning, Safe as constructed
    tabs = _Tables()
    tabs.feed(html)
    rows = tabs.tables["safe-region"]
    head, body = rows[0], rows[1:]
    assert len(body) == len(TUNINGS)
    col = {h: i for i, h in enumerate(head)}
    safe = {(int(r[col["p"]]), int(r[col["m"]]), float(r[col["dt [s]"]])): r[col["Safe"]] == "True"
            for r in body}
    assert {t for t, s in safe.items() if not s} == {(2, 2, 30.0), (4, 1, 10.0), (4, 2, 10.0)}
    # the answer: the fastest safe tuning first, (4, 2, 30) by construction
    best = tabs.tables["fastest-safe"]
    assert best[0][:3] == ["p", "m", "dt [s]"] and best[1][:3] == ["4", "2", "30"]
    # the unsafe tunings closest to the bounds: (4, 2, 10) exceeds 4.2 V by 0.5 mV,
    # (2, 2, 30) plates by 3.4 mV (the one with a failed plant is left out)
    close = tabs.tables["closest"]
    assert [r[:3] for r in close[1:]] == [["4", "2", "10"], ["2", "2", "30"]]
    assert float(close[1][3]) == pytest.approx(0.5, rel=1e-9)
    # the failed point with its reason
    failed = tabs.tables["failed"]
    assert len(failed) == 2 and "IDAS failed" in failed[1][failed[0].index("reason")]


def test_bounds_are_the_points_strictest():
    from lionmpc.sweep.report import bounds_of

    pts = {"a": {"config": {"v_max": 4.2, "eta_min": 0.0}},
           "b": {"config": {"v_max": 4.1, "eta_min": 0.01}}}
    b, note = bounds_of(pts)
    assert (b.v_max, b.eta_min) == (4.1, 0.01) and note.count("strictest") == 2
    b, note = bounds_of({"a": {"config": {"v_max": 4.15, "eta_min": 0.002}}})
    assert (b.v_max, b.eta_min, note) == (4.15, 0.002, "")
