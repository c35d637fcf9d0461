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
