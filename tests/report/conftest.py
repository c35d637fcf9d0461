"""A short real P2D closed loop shared by the report tests, and HTML parsing helpers.

The loop: Formulation V of the P2D study on coarse settings (2 collocation points per
region, n_r = 4/3), at the stress current (168 A/m^2) from SOC 30 % with a plating
margin of 50 mV (``eta_min = 0.05 V``), 6 steps of 30 s (~4 s on one core). The
overpotential comes within ~11 mV of its bound, so the margin axis has something to
show, and the SOC crosses 50 %.
"""

from __future__ import annotations

import csv
import json
import re
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ETA_MIN = 0.05  # V


@pytest.fixture(scope="session")
def p2d_loop(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """{"result", "record" (run record folder), "csv" (to_csv per-sample file),
    "study"}."""
    from lionmpc.control import NMPC, run_closed_loop
    from lionmpc.estimation.state_map import P2DStateMap
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
    from lionmpc.models.simulator import Simulator
    from lionmpc.studies.p2d import P2DStudy

    study = P2DStudy(n_points=2, plant_n_r=4, model_n_r=3, soc0=30.0,
                     eta_min=ETA_MIN).stress()
    plant_cell, model_cell = study.cells()
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=3)
    x0, z0 = plant_cell.initial_state(study.soc0)
    base = tmp_path_factory.mktemp("p2d-loop")
    record = base / "record"
    res = run_closed_loop(NMPC(model_cell.dae, study.config("V")), plant, x0, z0, 6,
                          u0=0.0, estimator=P2DStateMap(plant_cell, model_cell),
                          record=record)
    assert res.outcome == "completed", res.stop_reason
    csv_path = res.to_csv(base / "run" / "nmpc-v.csv")
    return {"result": res, "record": record, "csv": csv_path, "study": study}


def read_csv_columns(path: Path) -> dict[str, list[str]]:
    """A CSV file as column -> list of cell strings (stdlib csv, not pandas)."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    return {h: [r[i] for r in body] for i, h in enumerate(header)}


def floats(cells: list[str]) -> np.ndarray:
    return np.array([float(c) if c not in ("", "nan") else np.nan for c in cells])


def flags(cells: list[str]) -> np.ndarray:
    return np.array([c.strip().lower() == "true" for c in cells])


def figures(html: str) -> dict[str, dict[str, Any]]:
    """data-name -> plotly figure JSON embedded in the report."""
    out = {}
    pat = re.compile(r"<script type='application/json' class='plotly-figure' id='[^']+' "
                     r"data-name='([^']+)'>(.*?)</script>", re.S)
    for name, body in pat.findall(html):
        out[name] = json.loads(body)
    return out


class _Tables(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tables: list[list[list[str]]] = []
        self._row: list[str] | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: Any) -> None:
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[-1].append(self._row)
            self._row = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def tables(html: str) -> list[list[list[str]]]:
    """Every HTML table as rows of cell texts (header row first)."""
    p = _Tables()
    p.feed(html)
    return p.tables


def summary_of(html: str) -> dict[str, str]:
    """The first quantity/value table (a run's summary) as a dict of cell texts."""
    for t in tables(html):
        if t and t[0] == ["quantity", "value"]:
            return {r[0]: r[1] for r in t[1:]}
    raise AssertionError("no summary table in the report")
