"""``lionmpc simulate --params`` and the accurate default solid model."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pandas as pd
import pytest

from lionmpc.cli import main
from lionmpc.params import resolve


def _paper() -> dict:
    return json.loads(resolve("paper").read_text())


def _bad_files(tmp_path: Path) -> list[tuple[str, str]]:
    broken = tmp_path / "broken.json"
    broken.write_text('{"Header": {"lionmpc": 1,')
    unit = _paper()
    unit["Parameters"]["Separator thickness [um]"] = unit["Parameters"].pop(
        "Separator thickness [m]") * 1e6
    wrong_unit = tmp_path / "unit.json"
    wrong_unit.write_text(json.dumps(unit))
    ocp = _paper()
    ocp["Parameters"]["Positive electrode OCP [V]"] = "3.5 + 0.5 * theta"
    rising = tmp_path / "ocp.json"
    rising.write_text(json.dumps(ocp))
    return [
        (str(tmp_path / "missing.json"), "missing.json: cannot read"),
        (str(broken), "broken.json: not valid JSON"),
        (str(wrong_unit), "unit.json: 'Separator thickness [um]': unit [um] is not the "
                          "expected [m]"),
        (str(rising), "ocp.json: 'Positive electrode OCP [V]' must decrease strictly"),
        ("thinfilm", "holds a 'thin film' set, not a P2D cell"),
        ("", "--params must name a parameter file"),
    ]


def test_bad_params_exit_2_with_one_line_before_anything_runs(tmp_path, capsys):
    for source, expect in _bad_files(tmp_path):
        out = tmp_path / "out"
        code = main(["simulate", "--params", source, "--out", str(out)])
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2, source
        assert len(lines) == 1 and expect in lines[0] and "--params" in lines[0], err
        assert not out.exists()


def _cc(tmp_path: Path, *extra: str) -> pd.DataFrame:
    code = main(["simulate", "--protocol", "cc", "--current", "63", "--t-max", "120",
                 "--dt-out", "10", *extra, "--out", str(tmp_path)])
    assert code == 0
    return pd.read_csv(tmp_path / "p2d_cc.csv")


def test_params_file_is_the_simulated_cell(tmp_path, capsys):
    """The paper file given as a path reproduces the default run exactly; a file with a
    thinner negative electrode (less capacity, so the same current is a higher C-rate)
    gives a different curve; the shipped controller model runs by name."""
    default = _cc(tmp_path / "a")
    same = _cc(tmp_path / "b", "--params", str(resolve("paper")))
    pd.testing.assert_frame_equal(default, same)
    doc = _paper()
    doc["Parameters"]["Negative electrode thickness [m]"] = 40e-6
    thin = tmp_path / "thin.json"
    thin.write_text(json.dumps(doc))
    other = _cc(tmp_path / "c", "--params", str(thin))
    dv = (other["Cell voltage [V]"] - default["Cell voltage [V]"]).abs().max()
    assert dv > 1e-3
    ctrl = _cc(tmp_path / "d", "--params", "paper-controller")
    assert (ctrl["Cell voltage [V]"] - default["Cell voltage [V]"]).abs().max() > 1e-5
    meta = json.loads((tmp_path / "d" / "p2d_cc.json").read_text())
    assert meta["options"]["params"] == "paper-controller"
    assert meta["options"]["solid"] == "full"
    rec = meta["parameter_set"]
    assert rec["source"] == "paper-controller"
    assert rec["sha256"] == hashlib.sha256(resolve("paper-controller").read_bytes()).hexdigest()
    meta_thin = json.loads((tmp_path / "c" / "p2d_cc.json").read_text())
    assert meta_thin["parameter_set"]["file"] == str(thin.resolve())


def test_default_solid_model_is_full(tmp_path, capsys):
    """The default run equals --solid full and differs from --solid fast by the fast
    model's known early error: measured 26.9 mV at t = 60 s of this 3C charge from
    SOC 0 % (t >= 10 s; at t = 0 the fast model's surface jump gives 357 mV)."""
    default = _cc(tmp_path / "a")
    full = _cc(tmp_path / "b", "--solid", "full")
    fast = _cc(tmp_path / "c", "--solid", "fast")
    pd.testing.assert_frame_equal(default, full)
    v = "Cell voltage [V]"
    late = full["Time [s]"] >= 10.0
    dv = (fast[v] - full[v]).abs()[late]
    assert 0.020 < dv.max() < 0.035  # measured 26.9 mV; +-25 % margin
    assert full["Time [s]"][late][dv.idxmax()] == pytest.approx(60.0, abs=15.0)
    capsys.readouterr()


@pytest.mark.parametrize("name", ["paper", "paper-controller"])
def test_shipped_names_are_accepted(name, tmp_path):
    code = main(["simulate", "--protocol", "cc", "--current", "20", "--t-max", "5",
                 "--params", name, "--out", str(tmp_path)])
    assert code == 0
