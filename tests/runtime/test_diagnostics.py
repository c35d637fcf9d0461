"""capture_diagnostics: solver messages and warnings go to the log, not the terminal."""

from __future__ import annotations

import sys
import warnings

import pytest

from lionmpc.runtime import capture_diagnostics


def test_messages_and_warnings_go_to_the_log(tmp_path, capsys):
    log_path = tmp_path / "logs" / "log.txt"
    real = sys.stderr
    with warnings.catch_warnings(), capture_diagnostics(log_path) as log:
        warnings.simplefilter("always")  # the test suite turns warnings into errors
        print("IDAS: step size too small", file=sys.stderr)
        print("iteration 3")
        warnings.warn("watch out", UserWarning, stacklevel=1)
        assert log.terminal is real
    text = log_path.read_text()
    assert "[stderr] IDAS: step size too small" in text and "[stdout] iteration 3" in text
    assert "[warning]" in text and "watch out" in text
    assert (log.stderr_lines, log.stdout_lines, log.warning_count, log.count) == (1, 1, 1, 3)
    assert "3 solver/integrator diagnostic line(s)" in log.summary()
    out = capsys.readouterr()
    assert "IDAS" not in out.err and "iteration" not in out.out
    assert sys.stderr is real


def test_streams_restored_after_an_exception(tmp_path):
    real_out, real_err, show = sys.stdout, sys.stderr, warnings.showwarning
    with pytest.raises(ZeroDivisionError), capture_diagnostics(None) as log:
        print("x", file=sys.stderr)
        _ = 1 / 0
    assert (sys.stdout, sys.stderr, warnings.showwarning) == (real_out, real_err, show)
    assert log.count == 1 and "discarded" in log.summary()
