"""``lionmpc simulate`` end to end: hostile options, output folders, interrupts, noise.

The hostile cases run in-process through :func:`lionmpc.cli.main` (fast); the
interrupt and diagnostics tests run the real command in a subprocess.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from lionmpc.cli import _join_negative_values, main

# ----- hostile options: exit 2, one line naming the option, nothing computed -------------
#: (arguments, text the one-line message must contain)
HOSTILE: list[tuple[list[str], str]] = [
    (["--protocol", "cc", "--current", "nan"], "--current must be in"),
    (["--protocol", "cc", "--current", "inf"], "--current must be in"),
    (["--protocol", "cc", "--current", "-inf"], "--current must be in"),
    (["--protocol", "cc", "--current", "1e6"], "--current must be in"),
    (["--protocol", "cc", "--current", "-1e6"], "--current must be in"),
    (["--protocol", "cc", "--current", "1e999"], "--current must be in"),
    (["--current", "-63"], "--current must be > 0 A.m-2 for cccv"),
    (["--current", "0.5", "--i-cut", "1"], "--i-cut (1 A.m-2) must be below --current"),
    (["--current", "abc"], "argument --current: invalid float value"),
    (["--current"], "argument --current: expected one argument"),
    (["--soc0", "nan"], "--soc0 must be in [0, 100]"),
    (["--soc0", "-1"], "--soc0 must be in [0, 100]"),
    (["--soc0", "100.5"], "--soc0 must be in [0, 100]"),
    (["--v-max", "nan"], "--v-max must be in"),
    (["--v-max", "5"], "--v-max must be in"),
    (["--v-max", "-4.2"], "--v-max must be in"),
    (["--protocol", "cc", "--v-max", "3.0", "--v-min", "3.5"],
     "--v-min (3.5 V) must be below --v-max (3 V)"),
    (["--v-max", "3.0", "--v-min", "3.5"], "--v-min applies to --protocol cc"),
    (["--protocol", "cc", "--v-min", "inf"], "--v-min must be in"),
    (["--protocol", "cv"], "--protocol cv needs --voltage V"),
    (["--protocol", "cv", "--voltage", "nan"], "--voltage must be in"),
    (["--protocol", "cv", "--voltage", "1.0"], "--voltage must be in"),
    (["--protocol", "cv", "--voltage", "4.1", "--i-cut", "0"], "--i-cut must be in"),
    (["--protocol", "cv", "--voltage", "4.1", "--i-cut", "-1e-3"], "--i-cut must be in"),
    (["--protocol", "cv", "--voltage", "4.1", "--current", "10"],
     "--current applies to --protocol cc or cccv"),
    (["--voltage", "4.1"], "--voltage applies to --protocol cv"),
    (["--i-cut", "nan"], "--i-cut must be in"),
    (["--t-max", "1e300"], "--t-max must be in (0, 1e+07] s"),
    (["--t-max", "0"], "--t-max must be in"),
    (["--t-max", "-5"], "--t-max must be in"),
    (["--t-max", "nan"], "--t-max must be in"),
    (["--protocol", "cc", "--current", "0", "--t-max", "1e300"], "--t-max must be in"),
    (["--dt-out", "1e-6"], "--dt-out must be in [0.001, 1e+07] s"),
    (["--dt-out", "0"], "--dt-out must be in"),
    (["--dt-out", "nan"], "--dt-out must be in"),
    (["--dt-out", "-inf"], "--dt-out must be in"),
    (["--t-max", "1e7", "--dt-out", "1"], "more than --max-points 200000"),
    (["--dt-out", "1e-3"], "more than --max-points"),
    (["--max-points", "5"], "--max-points must be in"),
    (["--max-points", "1e9"], "argument --max-points: invalid int value"),
    (["--n-points", "0"], "--n-points must be in [1, 12]"),
    (["--n-points", "13"], "--n-points must be in [1, 12]"),
    (["--n-points", "3.5"], "argument --n-points: invalid int value"),
    (["--solid", "gel"], "argument --solid: invalid choice"),
    (["--protocol", "ccc"], "argument --protocol: invalid choice"),
    (["--bogus", "1"], "unrecognized arguments"),
]


@pytest.mark.parametrize(("args", "expect"), HOSTILE, ids=[" ".join(a) for a, _ in HOSTILE])
def test_hostile_option_exits_2_with_one_line(args, expect, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["simulate", *args, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    last = lines[-1]
    assert expect in last, err
    assert "Traceback" not in err
    if not last.startswith("lionmpc simulate: error: argument") and "unrecognized" not in last:
        assert len(lines) == 1  # our own checks print exactly one line
    assert not (out / "p2d_cccv.csv").exists() and not (out / "log.txt").exists()


def _bad_out_cases(tmp_path: Path) -> list[tuple[str, str]]:
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [("", "--out must name a folder"), (str(a_file), "exists and is not a folder"),
             (str(a_file / "sub"), "is not a writable folder"),
             ("/proc/x", "is not a writable folder")]
    if os.geteuid() != 0:  # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        cases.append((str(ro / "x"), "is not a writable folder"))
    return cases


def test_bad_out_fails_before_the_run(tmp_path, capsys, monkeypatch):
    import lionmpc.models.p2d.simulate.protocols as protocols

    def boom(*a, **k):  # the protocol must not even start
        raise AssertionError("the simulation ran")

    monkeypatch.setattr(protocols, "_profile", boom)
    for out, expect in _bad_out_cases(tmp_path):
        code = main(["simulate", "--protocol", "cc", "--t-max", "10", "--out", out])
        err = capsys.readouterr().err.strip()
        assert code == 2, out
        assert err.count("\n") == 0 and expect in err and "--out" in err, err


def test_negative_values_in_exponent_notation_are_values():
    assert _join_negative_values(["simulate", "--current", "-1e6", "--soc0", "5"]) == [
        "simulate", "--current=-1e6", "--soc0", "5"]
    assert _join_negative_values(["--current", "-inf"]) == ["--current=-inf"]
    assert _join_negative_values(["--out", "-x"]) == ["--out", "-x"]


# ----- successful runs ---------------------------------------------------------------------
def test_cc_discharge_writes_csv_json_png_and_honours_vmin(tmp_path, capsys):
    code = main(["simulate", "--protocol", "cc", "--current", "-63", "--soc0", "30",
                 "--v-min", "3.3", "--t-max", "3600", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0
    df = pd.read_csv(tmp_path / "p2d_cc.csv")
    meta = json.loads((tmp_path / "p2d_cc.json").read_text())
    assert meta["reason"] == "v_min reached" and meta["complete"] is True
    assert meta["options"]["current"] == -63.0 and meta["exit_code"] == 0
    v = df["Cell voltage [V]"]
    assert v.min() >= 3.3 - 1e-4 and abs(v.iloc[-1] - 3.3) < 1e-4
    assert (df["Applied current density [A.m-2]"] == -63.0).all()
    assert meta["t_end_s"] == pytest.approx(df["Time [s]"].iloc[-1])
    assert (tmp_path / "p2d_cc.png").stat().st_size > 10_000
    assert "v_min reached" in out and "done" not in out


def test_discharge_from_empty_reports_a_domain_stop(tmp_path, capsys):
    """Issue 8: "v_min reached ... V -66.09 V" for a 1C discharge from SOC 0 (the fast
    solid model leaves the domain at t = 0; the full model's case is in
    tests/models/test_p2d_protocol_faults.py: a genuine 2.5 V cut-off after 0.41 s)."""
    code = main(["simulate", "--protocol", "cc", "--current", "-21", "--soc0", "0",
                 "--v-min", "2.5", "--solid", "fast", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    meta = json.loads((tmp_path / "p2d_cc.json").read_text())
    assert code == 0
    assert meta["reason"].startswith("domain:") and meta["domain_stop"] is True
    assert "v_min reached" not in out


# ----- exit-code mapping of main -------------------------------------------------------------
def _errors():
    from lionmpc.models.dae import ConsistencyError
    from lionmpc.runtime import RunInterrupted

    return [
        (lambda: RunInterrupted("SIGTERM"), 143, "interrupted by SIGTERM"),
        (lambda: RunInterrupted("SIGINT"), 130, "interrupted by SIGINT"),
        (lambda: KeyboardInterrupt(), 130, "interrupted by SIGINT"),
        (lambda: ConsistencyError("no consistent state\nsecond line"), 2,
         "error: ConsistencyError: no consistent state second line"),
        (lambda: ValueError("bad"), 2, "error: bad"),
        (lambda: OSError(28, "No space left on device"), 1, "No space left on device"),
    ]


@pytest.mark.parametrize(("exc", "code", "text"), _errors(), ids=[e[2] for e in _errors()])
def test_main_maps_errors_to_exit_codes(monkeypatch, capsys, exc, code, text):
    import lionmpc.cli.simulate as sim

    def raiser(args):
        raise exc()

    monkeypatch.setattr(sim, "run", raiser)
    assert main(["simulate"]) == code
    err = capsys.readouterr().err
    assert text in err and err.strip().count("\n") == 0 and "Traceback" not in err


def test_main_lets_a_bug_show_its_traceback(monkeypatch):
    import lionmpc.cli.simulate as sim

    def raiser(args):
        raise ZeroDivisionError("a bug, not bad input")

    monkeypatch.setattr(sim, "run", raiser)
    with pytest.raises(ZeroDivisionError):
        main(["simulate"])


# ----- property-based: random option values ---------------------------------------------------
HOSTILE_FLOATS = st.sampled_from(["nan", "inf", "-inf", "1e999", "-1e6", "1e300", "0", "-0",
                                  "1e-300", "-1e-9", "abc", ""])


def _mostly(valid):
    """Hostile one time in four, else a value from ``valid``."""
    return st.integers(0, 3).flatmap(lambda i: HOSTILE_FLOATS if i == 0 else valid)


#: values that keep a valid run short (t-max <= 120 s, dt-out >= 5 s)
OPTION_VALUES = {
    "--current": _mostly(st.floats(-3000, 3000).map(repr)),
    "--soc0": _mostly(st.floats(-10, 110).map(repr)),
    "--v-max": _mostly(st.floats(2.0, 5.0).map(repr)),
    "--v-min": _mostly(st.floats(2.0, 5.0).map(repr)),
    "--i-cut": _mostly(st.floats(-5, 100).map(repr)),
    "--voltage": _mostly(st.floats(2.0, 5.0).map(repr)),
    "--t-max": _mostly(st.floats(1.0, 120.0).map(repr)),
    "--dt-out": _mostly(st.floats(5.0, 60.0).map(repr)),
    "--n-points": st.integers(0, 3).flatmap(
        lambda i: st.sampled_from(["0", "13", "-1", "2.5", "x"]) if i == 0
        else st.integers(1, 3).map(str)),
}
#: options of each protocol (other protocols' options are drawn one time in five)
OWN = {"cc": ["--current", "--soc0", "--v-max", "--v-min", "--t-max", "--dt-out", "--n-points"],
       "cv": ["--voltage", "--soc0", "--i-cut", "--t-max", "--dt-out", "--n-points"],
       "cccv": ["--current", "--soc0", "--v-max", "--i-cut", "--t-max", "--dt-out",
                "--n-points"]}


@st.composite
def simulate_args(draw):
    proto = draw(st.sampled_from(["cc", "cv", "cccv"]))
    args = ["--protocol", proto]
    pool = sorted(OPTION_VALUES) if draw(st.integers(0, 4)) == 0 else OWN[proto]
    opts = draw(st.lists(st.sampled_from(pool), unique=True, max_size=5))
    if proto == "cv" and "--voltage" not in opts and draw(st.booleans()):
        opts.append("--voltage")
    for opt in opts:
        args += [opt, draw(OPTION_VALUES[opt])]
    if "--t-max" not in opts:  # keep valid runs short
        args += ["--t-max", "60", "--dt-out", "10"] if "--dt-out" not in opts else [
            "--t-max", "60"]
    return args


def _check_fuzzed_run(args, out, capsys):
    code = main(["simulate", *args, "--out", str(out)])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    assert code in (0, 1, 2), (args, code, cap.err)
    event(f"exit {code}")
    if code == 2:
        lines = [ln for ln in cap.err.splitlines() if ln.strip()]
        assert lines[-1].startswith("lionmpc simulate: error: ")
        assert "--" in lines[-1] or "argument" in lines[-1]  # names the option
    else:
        meta = json.loads(next(out.glob("p2d_*.json")).read_text())
        assert meta["reason"] and meta["exit_code"] == code
        df = pd.read_csv(next(out.glob("p2d_*.csv")))
        assert len(df) >= 1 and df["Time [s]"].is_monotonic_increasing
        v = df["Cell voltage [V]"]
        o = meta["options"]
        if o["protocol"] == "cccv" and len(df) > 1:
            v_max = 4.2 if o["v_max"] is None else o["v_max"]
            assert v.iloc[1:].max() <= v_max + 1e-4
        if o["protocol"] == "cc" and o["v_max"] is not None and len(df) > 1 and not math.isnan(
                v.iloc[0]) and v.iloc[0] < o["v_max"]:
            assert v.max() <= o["v_max"] + 1e-4
    return code


@settings(max_examples=12, deadline=None, derandomize=True)
@given(simulate_args())
def test_fuzzed_options_give_a_clean_error_or_a_run(tmp_path_factory, args):
    out = tmp_path_factory.mktemp("fuzz")
    capsys = _Capture()
    with capsys:
        _check_fuzzed_run(args, out, capsys)


@pytest.mark.slow
@settings(max_examples=150, deadline=None)
@given(simulate_args())
def test_fuzzed_options_long(tmp_path_factory, args):
    out = tmp_path_factory.mktemp("fuzz")
    capsys = _Capture()
    with capsys:
        _check_fuzzed_run(args, out, capsys)


class _Capture:
    """A tiny capsys for use inside hypothesis examples (fixtures are per test)."""

    def __enter__(self):
        import io

        self._old = sys.stdout, sys.stderr
        sys.stdout, sys.stderr = self._out, self._err = io.StringIO(), io.StringIO()
        return self

    def __exit__(self, *exc):
        sys.stdout, sys.stderr = self._old

    def readouterr(self):
        class R:
            pass

        r = R()
        r.out, r.err = self._out.getvalue(), self._err.getvalue()
        return r


# ----- subprocess: signals and diagnostics -----------------------------------------------------
def _lionmpc(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from lionmpc.cli import main; "
            "sys.exit(main(sys.argv[1:]))", *args]


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_stops_the_run_and_keeps_a_marked_partial_result(tmp_path, sig, code):
    # a rest of 1e7 s: ~100 s of work, far longer than the test waits
    proc = subprocess.Popen(
        _lionmpc("simulate", "--protocol", "cc", "--current", "0", "--soc0", "50",
                 "--t-max", "1e7", "--dt-out", "100", "--out", str(tmp_path)),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tmp_path / "log.txt"
    deadline = time.monotonic() + 60
    while not log.exists() and time.monotonic() < deadline:  # the run has started
        time.sleep(0.1)
    time.sleep(1.5)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, (out, err)
    name = signal.Signals(sig).name
    meta = json.loads((tmp_path / "p2d_cc.json").read_text())
    assert meta["reason"] == f"interrupted by {name}"
    assert meta["complete"] is False and meta["exit_code"] == code
    df = pd.read_csv(tmp_path / "p2d_cc.csv")
    assert len(df) > 2 and df["Time [s]"].iloc[-1] == pytest.approx(meta["t_end_s"])
    assert df["Time [s]"].iloc[-1] < 1e7
    assert (tmp_path / "p2d_cc.png").exists()
    assert "done" not in out.lower() and "Traceback" not in err
    assert f"interrupted by {name}" in err


def test_integrator_diagnostics_go_to_the_log_not_the_terminal(tmp_path):
    """A 10C CC-CV whose first IDAS call fails (the corrector message comes from
    SUNDIALS through CasADi): nothing of it on the terminal, one count line instead."""
    res = subprocess.run(_lionmpc("simulate", "--current", "208", "--dt-out", "10",
                                  "--out", str(tmp_path)),
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    meta = json.loads((tmp_path / "p2d_cccv.json").read_text())
    assert meta["stats"]["integrator_failures"] >= 1  # the case really has failures
    log = (tmp_path / "log.txt").read_text()
    assert "corrector convergence failed" in log
    assert "corrector" not in res.stderr and "At t =" not in res.stderr
    assert res.stderr.strip().count("\n") == 0
    assert "diagnostic line(s) in" in res.stderr and meta["diagnostics_lines"] >= 1


def test_one_cut_off_given_against_the_cells_other_is_a_usage_error(tmp_path, capsys):
    """Found by test_fuzzed_options_long: ``--v-max 2.5`` below the cell's own lower
    cut-off (2.8 V) was refused by the protocol with a message naming no option."""
    code = main(["simulate", "--protocol", "cc", "--v-max", "2.5", "--t-max", "60",
                 "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and "--v-max" in err and "--v-min" in err
