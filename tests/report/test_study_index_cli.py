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


def _write(path, header, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [",".join(header)] + [",".join(repr(float(v)) if not isinstance(v, str) else v
                                           for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")


def test_index_fig3_a1_a2_from_synthetic_tables(tmp_path):
    """Known answers: thin-film runs crossing y = 0.89 at 450 s (I_max = 3) and 700 s
    (I_max = 2); convergence curves offset from N = 5 by 4 mV (N = 1), 12 mV (N = 2),
    0.5 mV (N = 3), and model/plant voltages 25 mV apart. Would fail if the index read the
    wrong column, compared the wrong N, or stated a verdict the data do not support."""
    out = tmp_path / "all"
    t = np.arange(0.0, 1001.0, 50.0)
    for name, t_cross in (("thinfilm-Imax2", 700.0), ("thinfilm-Imax3", 450.0)):
        y = 0.05 + (0.89 - 0.05) * np.minimum(t / t_cross, 1.0)
        _write(out / "thinfilm" / f"{name}-dense.csv",
               ["Time [s]", "Applied current density [1e-5 A.cm-2]",
                "Plant Mole fraction of Ni(OH)2 [-]"],
               [[a, 2.0, b] for a, b in zip(t, y, strict=True)])
        _write(out / "thinfilm" / f"{name}.csv",
               ["Step [-]", "Time [s]", "Applied current density [1e-5 A.cm-2]",
                "Plant Mole fraction of Ni(OH)2 [-]", "NMPC solve time [s]", "NMPC success",
                "Fallback input used"],
               [[str(k), a, 2.0, b, 0.01 * (k + 1), "True", "False"]
                for k, (a, b) in enumerate(zip(t[:-1], y[:-1], strict=True))])
    tc = np.arange(0.0, 901.0, 5.0)
    base = 3.5 + 0.7 * tc / 900.0
    rows = []
    for n, off in ((1, 0.004), (2, -0.012), (3, 0.0005), (5, 0.0)):
        rows += [[str(n), a, v + off, 0.3 - a / 3000.0]
                 for a, v in zip(tc, base, strict=True)]
    _write(out / "p2d-model" / "p2d_convergence.csv",
           ["N", "Time [s]", "Cell voltage [V]", "Lithium plating overpotential [V]"], rows)
    rows = [["plant", a, v] for a, v in zip(tc, base, strict=True)]
    rows += [["model", a, v - 0.025] for a, v in zip(tc, base, strict=True)]
    _write(out / "p2d-model" / "p2d_model_plant.csv", ["Case", "Time [s]", "Cell voltage [V]"],
           rows)
    html = write_index_report(out, tmp_path / "i.html").read_text()
    assert "I_max = 2 at 700 s, I_max = 3 at 450 s" in html
    assert "Agrees: the larger bound is faster." in html
    assert "N = 1: 4.00 mV, N = 2: 12.00 mV, N = 3: 0.50 mV, N = 5: 0.00 mV" in html
    assert "N = 3 within 10 mV of N = 5 (0.50 mV): agrees." in html
    assert "from t = 30 s: 25.0 mV" in html and "yes, agrees." in html
    t3 = next(tb for tb in tables(html) if tb and tb[0][0] == "formulation")
    row = next(r for r in t3 if r[0] == "III")
    solve = np.concatenate([0.01 * (np.arange(20) + 1)] * 2)
    assert row[3].startswith(f"{np.median(solve) * 1e3:.1f} ms")
    assert "not run (formulation-IV / cccv missing)" in html
