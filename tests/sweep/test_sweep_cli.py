"""``lionmpc sweep``: usage errors (exit 2, one line naming the option) and
``lionmpc report`` on a sweep folder."""

from __future__ import annotations

import pytest

from lionmpc.cli import main


@pytest.mark.parametrize(("args", "needle"), [
    (["sweep", "FILE"], "--out"),
    (["sweep", "FILE", "--out", "X", "--workers", "0"], "--workers"),
    (["sweep", "FILE", "--out", "X", "--workers", "two"], "--workers"),
    (["sweep", "FILE", "--out", "X", "--quiet", "--verbose"], "--verbose"),
    (["sweep", "FILE", "--out", "X", "--bogus"], "--bogus"),
])
def test_argparse_usage_errors_exit_2_naming_the_option(args, needle, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert needle in err


def test_usage_errors_before_anything_runs(tmp_path, capsys):
    spec = tmp_path / "s.toml"
    spec.write_text("", encoding="utf-8")
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--scheduler", "tcp://h:8786",
                 "--workers", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--workers" in err and "--scheduler" in err
    assert main(["sweep", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "missing.toml" in err
    afile = tmp_path / "a-file"
    afile.write_text("x", encoding="utf-8")
    assert main(["sweep", str(spec), "--out", str(afile)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--out" in err
    assert not out.exists()  # nothing was created for a refused command


def test_report_command_detects_a_sweep_folder(tmp_path, capsys):
    pytest.importorskip("pyarrow")
    from sweep_synthetic import synthetic_frame, write_dataset

    write_dataset(tmp_path, synthetic_frame())
    assert main(["report", str(tmp_path)]) == 0
    assert "sweep report" in capsys.readouterr().out
    assert "Safe region of the tuning grid" in (tmp_path / "report.html").read_text("utf-8")


TINY = """
[base.cell]
params = "paper"
n_points = 2
plant_n_r = 4
model_n_r = 3

[base.constraints]
i_max = 168.0
eta_min = 0.05

[base.tuning]
dt = 30.0

[base.start]
soc0 = 30.0

[base.run]
t_max = {t_max}

[grid]
tuning.p = {p}
"""


@pytest.mark.slow
def test_end_to_end_run_resume_and_no_resume(tmp_path, capsys):
    """A 2-point sweep (coarse cell, 3 steps each; ~20 s with the Dask start-up): every
    file written, summary.csv = the Parquet rows, a second call resumes both points."""
    pytest.importorskip("distributed")
    import pandas as pd

    from lionmpc.sweep.schema import read_results

    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY.format(t_max=90.0, p="[1, 2]"), encoding="utf-8")
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    for name in ("sweep.toml", "sweep.json", "summary.csv", "report.html", "log.txt"):
        assert (out / name).is_file(), name
    rows = read_results(out)
    assert len(rows) == 2 and set(rows["tuning.p"]) == {1, 2}
    assert set(rows["status"]) == {"completed"}, rows["reason"].tolist()
    assert (rows["Steps"] == 3).all()
    csv = pd.read_csv(out / "summary.csv")
    assert csv["id"].tolist() == rows["id"].tolist()
    assert csv["Max cell voltage [V]"].tolist() == pytest.approx(
        rows["Max cell voltage [V]"].tolist(), rel=1e-15)
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "Safe region of the tuning grid" in html and "id='incomplete'" not in html
    capsys.readouterr()
    # resume: nothing left to run, same rows
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1"]) == 0
    text = capsys.readouterr().out
    assert "run now 0, resumed 2" in text
    assert read_results(out)["id"].tolist() == rows["id"].tolist()
    # --no-resume refuses the folder, naming the option
    assert main(["sweep", str(spec), "--out", str(out), "--no-resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--no-resume" in err


@pytest.mark.slow
def test_interrupted_sweep_exits_130_and_resumes(tmp_path):
    """SIGINT while points run: exit 130, 'interrupted' said, no point written as failed
    by the interrupt, the report marked INCOMPLETE; the same command then finishes."""
    pytest.importorskip("distributed")
    import os
    import signal
    import subprocess
    import sys
    import time

    from lionmpc.sweep.schema import part_files, read_results

    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY.format(t_max=300.0, p="[1, 2, 3]"), encoding="utf-8")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "lionmpc", "sweep", str(spec), "--out", str(out),
           "--workers", "1", "--quiet"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not part_files(out) and proc.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.2)
    assert proc.poll() is None, "the sweep ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted by SIGINT" in err and "resumes" in err
    rows = read_results(out)
    assert 1 <= len(rows) < 3
    assert not rows["reason"].str.contains("worker lost").any(), rows["reason"].tolist()
    assert "id='incomplete'" in (out / "report.html").read_text(encoding="utf-8")
    done = set(rows["id"])
    env = dict(os.environ)
    rc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert rc.returncode == 0, rc.stderr
    again = read_results(out)
    assert len(again) == 3 and done <= set(again["id"])


def test_shipped_sweep_files_have_the_stated_points():
    """examples/sweeps: small.toml is the dozen loops it says; stress-tuning.toml is the
    study of issue 13 (p 2..8, m 1..p, dt 10/30/60 s, Ds_p and k_p +-30 %, >= 2,000)."""
    from pathlib import Path

    from lionmpc.sweep.spec import load_spec

    root = Path(__file__).parents[2] / "examples" / "sweeps"
    small = load_spec(root / "small.toml").points()
    assert len(small.points) == 12 and not small.skipped
    study = load_spec(root / "stress-tuning.toml")
    pts = study.points()
    axes = [dict(p.axes) for p in pts.points]
    tunings = {(a["tuning.p"], a["tuning.m"], a["tuning.dt [s]"]) for a in axes}
    assert tunings == {(p, m, dt) for p in range(2, 9) for m in range(1, p + 1)
                       for dt in (10.0, 30.0, 60.0)}
    plants = {(a["mismatch.Ds_p [%]"], a["mismatch.k_p [%]"]) for a in axes}
    assert min(plants) == (-30.0, -30.0) and max(plants) == (30.0, 30.0)
    assert len(pts.points) == len(tunings) * len(plants) >= 2000
    base = study.base
    assert (base.params, base.plant, base.i_max, base.eta_min, base.v_max) == (
        "paper-controller", "paper", 168.0, 0.0, 4.2)
