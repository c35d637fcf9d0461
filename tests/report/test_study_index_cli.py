"""Study report (runs side by side), index report of reproduce all, ``lionmpc report``."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
from conftest import figures, floats, read_csv_columns, tables

from lionmpc.cli import main
from lionmpc.report import write_index_report, write_study_report


@pytest.fixture(scope="module")
def study_dir(p2d_loop, tmp_path_factory):
    """A study folder: the NMPC run's to_csv files and a CC-CV protocol run (its dense
    table as <run>.csv, as the P2D study writes it)."""
    from lionmpc._validation import frame_to_csv
    from lionmpc.studies.p2d.runs import run_cccv

    out = tmp_path_factory.mktemp("study")
    src = p2d_loop["csv"].parent
    for f in src.iterdir():
        shutil.copy(f, out / f.name)
    study = dataclasses.replace(p2d_loop["study"], t_max=180.0)
    cccv = run_cccv(study, plant_cell=study.cells()[0])
    frame_to_csv(cccv.frame, out / "cccv.csv")
    return out


def _row_table(html):
    for t in tables(html):
        if t and t[0][0] == "run":
            return {r[0]: dict(zip(t[0], r, strict=True)) for r in t[1:]}
    raise AssertionError("no side-by-side table")


def test_study_report_puts_the_runs_side_by_side(study_dir, tmp_path):
    """Both runs in the table and the overlaid figure; the CC-CV charge is the
    trapezoidal integral of its CSV current (continuous current), the NMPC's the held
    inputs times dt; a protocol run has no NMPC steps."""
    html = write_study_report(study_dir, tmp_path / "s.html").read_text()
    rows = _row_table(html)
    assert set(rows) == {"cccv", "nmpc-v"}
    c = read_csv_columns(study_dir / "cccv.csv")
    t, i = floats(c["Time [s]"]), floats(c["Applied current density [A.m-2]"])
    want = float(np.sum(0.5 * (i[1:] + i[:-1]) * np.diff(t)) / 3600.0)
    assert float(rows["cccv"]["Charge passed [A.h.m-2]"]) == pytest.approx(want, rel=5e-5)
    u = floats(read_csv_columns(study_dir / "nmpc-v.csv")["Applied current density [A.m-2]"])
    assert float(rows["nmpc-v"]["Charge passed [A.h.m-2]"]) == pytest.approx(
        u.sum() * 30.0 / 3600.0, rel=5e-5)
    assert rows["cccv"]["NMPC steps"] == "-" and rows["nmpc-v"]["NMPC steps"] == "6"
    eta = floats(c["Plant Lithium plating overpotential [V]"]) * 1e3
    assert float(rows["cccv"]["Min plating overpotential [mV]"]) == pytest.approx(
        eta.min(), rel=5e-5, abs=1e-6)
    fig = figures(html)[f"study-traces:{study_dir.name}"]
    runs = {(tr.get("meta") or {}).get("run") for tr in fig["data"]}
    assert {"cccv", "nmpc-v"} <= runs


@pytest.fixture(scope="module")
def reproduce_dir(study_dir, tmp_path_factory):
    """A reproduce-all folder with only a p2d study (IV and V: the same short run)."""
    out = tmp_path_factory.mktemp("all")
    p2d = out / "p2d"
    p2d.mkdir()
    for form in ("IV", "V"):
        for suffix in (".csv", "-dense.csv", ".json"):
            shutil.copy(study_dir / f"nmpc-v{suffix}", p2d / f"formulation-{form}{suffix}")
    shutil.copy(study_dir / "cccv.csv", p2d / "cccv.csv")
    return out


def test_index_report_states_paper_and_data(reproduce_dir, tmp_path):
    """Table III: our median solve time recomputed from the CSV beside the paper's 45 s;
    missing studies are "not run", not invented; the CC-CV plating verdict follows the
    sign of its data minimum."""
    html = write_index_report(reproduce_dir, tmp_path / "i.html").read_text()
    t3 = next(t for t in tables(html) if t and t[0][0] == "formulation")
    rows = {r[0]: r for r in t3[1:]}
    solve = floats(read_csv_columns(reproduce_dir / "p2d" / "formulation-IV.csv")[
        "NMPC solve time [s]"])
    assert rows["IV"][3].startswith(f"{np.median(solve) * 1e3:.1f} ms")
    assert rows["IV"][4] == "~45 s" and rows["III"][1] == "not run"
    assert "not run (no thinfilm-Imax2/-Imax3" in html
    assert "not run (p2d-model/p2d_convergence.csv missing)" in html
    eta = floats(read_csv_columns(reproduce_dir / "p2d" / "cccv.csv")[
        "Plant Lithium plating overpotential [V]"])
    expect = "Plating, CC-CV: agrees" if eta.min() < 0 else "Plating, CC-CV: differs"
    assert expect in html
    for anchor in ("table-iii", "fig-3", "fig-4", "fig-5", "fig-6", "fig-a1", "fig-a2"):
        assert f"id='{anchor}'" in html


def test_cli_report_writes_each_kind(p2d_loop, study_dir, reproduce_dir, tmp_path, capsys):
    """`lionmpc report DIR` picks the run, study or index report by what DIR holds."""
    for src, kind in ((p2d_loop["record"], "run"), (study_dir, "study"),
                      (reproduce_dir, "index")):
        out = tmp_path / f"{kind}.html"
        assert main(["report", str(src), "--out", str(out)]) == 0
        assert out.stat().st_size > 1_000_000
        assert f"{kind} report: {out}" in capsys.readouterr().out
    assert main(["report", str(p2d_loop["csv"]), "--out", str(tmp_path / "c.html")]) == 0


@pytest.mark.parametrize("args, msg", [
    (["{missing}"], "does not exist"),
    (["{empty}"], "holds no run"),
    (["{record}", "--out", "{empty}"], "is a folder"),
])
def test_cli_report_bad_input_is_one_line_exit_2(p2d_loop, tmp_path, capsys, args, msg):
    (tmp_path / "empty").mkdir()
    sub = {"missing": str(tmp_path / "nope"), "empty": str(tmp_path / "empty"),
           "record": str(p2d_loop["record"])}
    assert main(["report", *[a.format(**sub) for a in args]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0], err
