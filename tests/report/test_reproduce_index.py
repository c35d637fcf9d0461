"""The index report of a real ``lionmpc reproduce all --quick`` folder (slow: ~1 min).

Guards the report against the studies' file layout: would fail if a study stopped
writing a table the index reads (every paper item must be found, none "not run")."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import figures, floats, read_csv_columns, tables

from lionmpc.cli import main
from lionmpc.report import write_index_report, write_study_report

pytestmark = pytest.mark.slow


def test_index_of_reproduce_all_quick(tmp_path):
    out = tmp_path / "all"
    assert main(["reproduce", "all", "--quick", "--no-progress", "--out", str(out)]) == 0
    html = write_index_report(out, tmp_path / "index.html").read_text()
    assert "not run" not in html
    t3 = next(t for t in tables(html) if t and t[0][0] == "formulation")
    for form in ("IV", "V", "VI"):
        row = next(r for r in t3 if r[0] == form)
        solve = floats(read_csv_columns(out / "p2d" / f"formulation-{form}.csv")[
            "NMPC solve time [s]"])
        assert row[3].startswith(f"{np.median(solve) * 1e3:.1f} ms"), row
    names = set(figures(html))
    for item in ("fig-3", "fig-4", "fig-5", "fig-6", "fig-a1-V", "fig-a1-eta", "fig-a2"):
        assert f"paper:{item}" in names, item
    html = write_study_report(out / "p2d", tmp_path / "p2d.html").read_text()
    rows = next(t for t in tables(html) if t and t[0][0] == "run")
    assert {r[0] for r in rows[1:]} >= {"formulation-IV", "formulation-V", "formulation-VI",
                                        "cccv", "stress-cccv"}
