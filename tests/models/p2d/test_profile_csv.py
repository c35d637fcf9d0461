"""Current profiles from CSV files: validation naming file, line and column; the run
equals the protocols' piecewise-constant profile and the equivalent experiment."""

from __future__ import annotations

import numpy as np
import pytest

from lionmpc.models.p2d import P2DCell, P2DParameters, simulate_profile
from lionmpc.models.p2d.simulate import read_profile, simulate_experiment
from lionmpc.models.p2d.simulate.profile_csv import ProfileFileError


@pytest.fixture(scope="module")
def cell() -> P2DCell:
    return P2DCell()


def _write(tmp_path, text: str, name: str = "p.csv"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_profile_reproduces_the_protocol_and_the_experiment(cell, tmp_path):
    one_c = cell.params.one_c_current
    path = _write(tmp_path, f"Time [s],Current density [A/m^2]\n0,{one_c!r}\n600,0\n"
                            f"900,{-one_c!r}\n1500,\n")
    steps = read_profile(path)
    assert [s.duration_s for s in steps] == [600.0, 300.0, 600.0]
    assert [s.value for s in steps] == [one_c, 0.0, -one_c]
    p = simulate_experiment(cell, steps, 50.0, dt_out=30.0, protocol="profile")
    assert p.reason == "end of profile" and p.t[-1] == pytest.approx(1500.0)
    # the protocols' piecewise-constant profile (one row per boundary, the end of the
    # segment): each of its rows is the first of our rows at that time (the end of a
    # step; the second is the next step's start), to 1e-9 V (same engine)
    ref = simulate_profile(cell, [600.0, 300.0, 600.0], [one_c, 0.0, -one_c], 50.0,
                           dt_out=30.0)
    first: dict[float, int] = {}
    for k, t in enumerate(p.t):
        first.setdefault(float(t), k)
    rows = [first[float(t)] for t in ref.t]
    assert len(p.t) == len(ref.t) + 2  # the two boundaries have a start row each
    np.testing.assert_allclose(p.V[rows], ref.V, atol=1e-9)
    np.testing.assert_allclose(p.eta_plating[rows], ref.eta_plating, atol=1e-9)
    # the equivalent experiment written as text
    e = simulate_experiment(cell, ["Charge at 1C for 10 minutes", "Rest for 5 minutes",
                                   "Discharge at 1C for 10 minutes"], 50.0, dt_out=30.0)
    np.testing.assert_allclose(p.t, e.t, atol=1e-9)
    np.testing.assert_allclose(p.V, e.V, atol=1e-9)
    np.testing.assert_array_equal(p.step_index, e.step_index)


def test_bom_blank_lines_and_a_last_current_are_accepted(tmp_path):
    path = tmp_path / "bom.csv"
    path.write_bytes("\ufefftime,current\r\n0,1.5\r\n\r\n10,2\r\n20,7\r\n".encode())
    steps = read_profile(path)
    assert [(s.value, s.duration_s) for s in steps] == [(1.5, 10.0), (2.0, 10.0)]
    assert steps[1].text == "bom.csv line 4"


#: (file text, text the message must contain besides the file name)
BAD = [
    ("", "empty file"),
    ("time,current\n", "0 data row(s)"),
    ("time,current\n0,1\n", "1 data row(s)"),
    ("0,1\n10,2\n", "line 1, column 1: expected a header row"),
    ("time,current\n1,1\n10,2\n", "line 2, column 1 (time [s]): the first time must be 0"),
    ("time,current\n0,1\n10,2\n10,3\n", "line 4, column 1 (time [s]): times must increase "
                                        "strictly, got 10 after 10 (line 3)"),
    ("time,current\n0,1\n10,2\n5,3\n", "line 4, column 1"),
    ("time,current\n0,abc\n10,2\n", "line 2, column 2 (current density [A/m^2]): 'abc' is "
                                    "not a number"),
    ("time,current\n0,nan\n10,2\n", "line 2, column 2 (current density [A/m^2]): 'nan' is "
                                    "not a finite number"),
    ("time,current\n0,1\ninf,2\n", "line 3, column 1 (time [s]): 'inf' is not a finite"),
    ("time,current\n0,1,2\n10,2\n", "line 2: expected 2 comma-separated columns"),
    ("time;current\n0;1\n", "line 1: expected 2 comma-separated columns (time [s], current "
                            "density [A/m^2]), got 1 (the file looks ';'-separated"),
    ("time,current\n0,\n10,2\n", "line 2, column 2 (current density [A/m^2]): empty"),
    ("time,current\n0,1e6\n10,2\n", "line 2, column 2 (current density [A/m^2]): 1e+06 "
                                    "A/m^2 is beyond"),
]


@pytest.mark.parametrize(("text", "fragment"), BAD, ids=[b[1][:40] for b in BAD])
def test_malformed_profiles_name_the_file_line_and_column(tmp_path, text, fragment):
    path = _write(tmp_path, text, "drive.csv")
    with pytest.raises(ProfileFileError) as info:
        read_profile(path, P2DParameters())
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    assert msg.startswith(str(path)) and fragment in msg and "\n" not in msg


def test_unreadable_profiles(tmp_path):
    with pytest.raises(ProfileFileError, match="no such file"):
        read_profile(tmp_path / "missing.csv")
    with pytest.raises(ProfileFileError, match="is a folder"):
        read_profile(tmp_path)
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(ProfileFileError, match="not a UTF-8 text file"):
        read_profile(tmp_path / "bin.csv")
