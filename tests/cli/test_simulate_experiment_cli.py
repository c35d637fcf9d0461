"""``lionmpc simulate --experiment`` / ``--profile`` end to end (in-process, short runs)."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from lionmpc.cli import main


def _run(capsys, *args: str) -> tuple[int, str, str]:
    code = main(["simulate", *args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_experiment_writes_the_protocols_columns_plus_the_step_index(tmp_path, capsys):
    out = tmp_path / "e"
    code, stdout, err = _run(capsys, "--experiment", "Charge at 1C for 2 minutes",
                             "Rest for 1 minute", "--soc0", "30", "--dt-out", "15",
                             "--out", str(out))
    assert code == 0, err
    assert "experiment: end of experiment at t = 180.0 s" in stdout
    assert "steps: 2 of 2 ran" in stdout
    df = pd.read_csv(out / "p2d_experiment.csv")
    # the same columns as a protocol's CSV, plus "Step index" after the time
    ref = tmp_path / "cc"
    assert _run(capsys, "--protocol", "cc", "--t-max", "15", "--out", str(ref))[0] == 0
    cols = list(pd.read_csv(ref / "p2d_cc.csv").columns)
    assert list(df.columns) == [cols[0], "Step index", *cols[1:]]
    for col in ("Time [s]", "Cell voltage [V]", "Lithium plating overpotential [V]"):
        assert df[col].notna().all()
    assert list(df["Step index"]) == [0] * 9 + [1] * 5
    assert list(df["Time [s]"]) == pytest.approx(
        [15.0 * k for k in range(9)] + [120.0 + 15.0 * k for k in range(5)])
    one_c = 20.76739829390142  # the paper cell's 1C [A/m2] (capacity / 1 h)
    assert df["Applied current density [A.m-2]"][:9].tolist() == pytest.approx([one_c] * 9)
    assert (df["Applied current density [A.m-2]"][9:] == 0).all()
    meta = json.loads((out / "p2d_experiment.json").read_text())
    assert meta["complete"] and meta["experiment"]["finished"]
    assert meta["options"]["experiment"] == ["Charge at 1C for 2 minutes", "Rest for 1 minute"]
    assert meta["options"]["protocol"] is None  # --protocol's default did not apply
    assert (out / "p2d_experiment.png").stat().st_size > 0


def test_profile_end_to_end(tmp_path, capsys):
    prof = tmp_path / "drive.csv"
    prof.write_text("Time [s],Current density [A/m^2]\n0,10\n30,-5\n50,\n")
    out = tmp_path / "p"
    code, stdout, err = _run(capsys, "--profile", str(prof), "--soc0", "50", "--dt-out",
                             "10", "--out", str(out))
    assert code == 0, err
    assert "profile: end of profile at t = 50.0 s" in stdout
    df = pd.read_csv(out / "p2d_profile.csv")
    assert list(df["Step index"]) == [0, 0, 0, 0, 1, 1, 1]
    assert list(df["Applied current density [A.m-2]"]) == [10.0] * 4 + [-5.0] * 3
    meta = json.loads((out / "p2d_profile.json").read_text())
    assert meta["profile_file"]["file"] == str(prof.resolve())
    assert len(meta["profile_file"]["sha256"]) == 64


#: (arguments, text the single stderr line must contain)
BAD = [
    (["--experiment", "Charge at 3C untill 4.2 V"], "at word 4 'untill'"),
    (["--experiment", "Rest for 1 s", "Hold at 4.2 V until 4.1 V"], "at word 6 '4.1'"),
    (["--experiment", "Discharge at 2 A until 3.0 V"], "give the current in A/m2 or as a "
                                                      "C-rate"),
    (["--experiment", "Charge at 300C for 1 s"], "experiment step 0 'Charge at 300C for 1 "
                                                 "s': current must be in"),
    (["--experiment", "Rest for 1 s", "--current", "5"], "--current applies to --protocol, "
                                                         "not --experiment"),
    (["--experiment", "Rest for 1 s", "--t-max", "5"], "--t-max applies to --protocol"),
    (["--experiment", "Rest for 1 s", "--v-max", "4.2"], "--v-max applies to --protocol"),
    (["--experiment", "Rest for 100 hours", "--dt-out", "1"], "more than --max-points 200000"),
    (["--experiment", "Rest for 1 s", "--dt-out", "nan"], "--dt-out must be in"),
    (["--experiment", "Rest for 1 s", "--soc0", "101"], "--soc0 must be in"),
    (["--experiment", "Rest for 1 s", "--protocol", "cc"], "not allowed with argument"),
    (["--experiment"], "expected at least one argument"),
    (["--profile", "PROFILE", "--experiment", "Rest for 1 s"], "not allowed with argument"),
    (["--profile", "MISSING"], "no such file"),
    (["--profile", "PROFILE_BAD"], "line 3, column 1 (time [s]): times must increase"),
]


@pytest.mark.parametrize(("args", "expect"), BAD, ids=[" ".join(a)[:60] for a, _ in BAD])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, args, expect):
    good = tmp_path / "good.csv"
    good.write_text("t,i\n0,1\n10,2\n")
    bad = tmp_path / "bad.csv"
    bad.write_text("t,i\n0,1\n0,2\n")
    sub = {"PROFILE": str(good), "PROFILE_BAD": str(bad), "MISSING": str(tmp_path / "no.csv")}
    args = [sub.get(a, a) for a in args]
    out = tmp_path / "out"
    code, _, err = _run(capsys, *args, "--out", str(out))
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert expect in lines[-1], err
    assert "Traceback" not in err
    if "argument" not in lines[-1]:  # argparse prints its usage above; ours one line
        assert len(lines) == 1, err
    assert not (out / "p2d_experiment.csv").exists() and not (out / "log.txt").exists()


def test_a_stopped_experiment_says_where(tmp_path, capsys):
    code, stdout, err = _run(capsys, "--experiment", "Charge at 1C for 3 hours",
                             "Rest for 1 minute", "--soc0", "90", "--dt-out", "60",
                             "--out", str(tmp_path))
    assert code == 0, err  # a domain stop is one of the run's own ends, reported
    assert "domain: particle surface stoichiometry hit 1" in stdout
    assert "STOPPED in step 0 'Charge at 1C for 3 hours'" in stdout
    meta = json.loads((tmp_path / "p2d_experiment.json").read_text())
    assert meta["experiment"]["stopped_at_step"] == 0
    assert not meta["experiment"]["finished"] and meta["domain_stop"]


def test_a_current_in_amperes_with_a_cell_that_has_an_area(tmp_path, capsys):
    from lionmpc.models.p2d import P2DParameters
    from lionmpc.params import save_parameter_set

    cell = save_parameter_set(P2DParameters().replace(electrode_area=0.1), tmp_path / "c.json")
    out = tmp_path / "o"
    code, _, err = _run(capsys, "--params", str(cell), "--experiment",
                             "Charge at 2 A for 20 s", "--soc0", "50", "--out", str(out))
    assert code == 0, err
    df = pd.read_csv(out / "p2d_experiment.csv")
    assert df["Applied current density [A.m-2]"].tolist() == pytest.approx([20.0] * 3)
