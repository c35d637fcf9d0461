"""``capture_diagnostics(echo=True)`` (``--verbose``): diagnostics in the log and on the
terminal; without it only in the log."""

from __future__ import annotations

import io
import sys
import warnings

from lionmpc.runtime import capture_diagnostics


def _run(tmp_path, echo):
    term = io.StringIO()
    old = sys.stderr
    sys.stderr = term  # the "terminal" the capture saves
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always")  # shown, not raised (pytest: error)
            with capture_diagnostics(tmp_path / "log.txt", echo=echo) as log:
                print("IDAS: step size too small")
                warnings.warn("a solver warning", RuntimeWarning, stacklevel=1)
    finally:
        sys.stderr = old
    return term.getvalue(), (tmp_path / "log.txt").read_text(), log.count


def test_verbose_echoes_to_the_terminal(tmp_path):
    term, logged, count = _run(tmp_path, echo=True)
    assert "step size too small" in term and "a solver warning" in term
    assert "[stdout] IDAS: step size too small" in logged and count == 2


def test_default_keeps_the_terminal_quiet(tmp_path):
    term, logged, count = _run(tmp_path, echo=False)
    assert term == "" and "step size too small" in logged and count == 2
