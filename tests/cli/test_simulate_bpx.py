"""``lionmpc simulate --params cell_bpx.json``: a BPX file as it is."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from lionmpc.cli import main

pytest.importorskip("bpx")
pytestmark = [pytest.mark.bpx, pytest.mark.filterwarnings("ignore::UserWarning")]

CELL = Path(__file__).resolve().parents[1] / "data" / "bpx" / "nmc_pouch_cell_bpx.json"


def test_simulate_runs_a_bpx_file(tmp_path, capsys):
    """A 1C (12.5 A = 21.87 A/m2 over 34 x 0.016808 m2) discharge from SOC 100 %: the
    first voltage is below the file's OCV at its SOC-100 % stoichiometries (bpx's own
    evaluation of the two OCP expressions, 4.2018 V) by the drop of a 1C step, as in
    PyBaMM's DFN of the same file (4.1004 V at t = 0; ours 4.1000 V, bound 2 mV), and
    the run ends at the file's lower cut-off 2.7 V when PyBaMM's does (3734.7 s)."""
    import bpx

    doc = json.loads(CELL.read_text())["Parameterisation"]
    u_p = bpx.Function(doc["Positive electrode"]["OCP [V]"]).to_python_function()
    u_n = bpx.Function(doc["Negative electrode"]["OCP [V]"]).to_python_function()
    ocv100 = u_p(0.42424) - u_n(0.75668)
    i = -12.5 / (0.016808 * 34)
    code = main(["simulate", "--params", str(CELL), "--protocol", "cc", "--current",
                 f"{i:.6f}", "--soc0", "100", "--v-min", "2.7", "--t-max", "5000",
                 "--dt-out", "60", "--out", str(tmp_path)])
    capsys.readouterr()
    assert code == 0
    df = pd.read_csv(tmp_path / "p2d_cc.csv")
    v = df["Cell voltage [V]"]
    assert ocv100 - v.iloc[0] > 0.05
    assert v.iloc[0] == pytest.approx(4.100438918, abs=2e-3)
    assert v.iloc[-1] == pytest.approx(2.7, abs=1e-5)  # event location: 1.3 uV measured
    # PyBaMM's DFN on the same file: 3734.7 s (tests/data/bpx/bpx_reference.json)
    assert df["Time [s]"].iloc[-1] == pytest.approx(3734.7, rel=2e-3)
    meta = json.loads((tmp_path / "p2d_cc.json").read_text())
    assert meta["parameter_set"]["file"] == str(CELL.resolve())


def test_malformed_bpx_file_exits_2_with_one_line_naming_the_field(tmp_path, capsys):
    doc = json.loads(CELL.read_text())
    doc["Parameterisation"]["Separator"]["Porosity"] = 1.5
    bad = tmp_path / "bad_bpx.json"
    bad.write_text(json.dumps(doc))
    out = tmp_path / "out"
    code = main(["simulate", "--params", str(bad), "--out", str(out)])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2
    assert len(err) == 1 and "--params" in err[0] and "Separator > Porosity" in err[0], err
    assert not out.exists()
