"""Solver and integrator diagnostics into a log file instead of the terminal.

CasADi writes the messages of IDAS, the rootfinders and the NLP solvers (e.g.
"Newton/Linesearch algorithm failed to converge.") through Python's ``sys.stderr``
and ``sys.stdout``; Python warnings go through :mod:`warnings`. Inside
:func:`capture_diagnostics` all three go to the run's ``log.txt`` (with a count),
while :attr:`DiagnosticsLog.terminal` is the real stderr for progress bars and
messages meant for the user.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, TextIO


class _CountingWriter(io.TextIOBase):
    """A text stream that appends to a file and counts the non-empty lines written."""

    def __init__(self, sink: IO[str], tag: str, echo: IO[str] | None = None) -> None:
        self._sink = sink
        self._tag = tag
        self._echo = echo
        self.lines = 0
        self._at_line_start = True

    def writable(self) -> bool:
        return True

    def write(self, s: str) -> int:
        for part in s.splitlines(keepends=True):
            if self._at_line_start and part.strip():
                self.lines += 1
                self._sink.write(f"[{self._tag}] ")
            self._sink.write(part)
            self._at_line_start = part.endswith("\n")
        self._sink.flush()
        if self._echo is not None:  # --verbose: on the terminal too
            self._echo.write(s)
            self._echo.flush()
        return len(s)

    def flush(self) -> None:
        self._sink.flush()


@dataclass
class DiagnosticsLog:
    """What :func:`capture_diagnostics` yields.

    Attributes:
        path: the log file (None: diagnostics are discarded).
        terminal: the stderr stream that was active before the capture; write progress
            bars and user messages here.
        stdout_lines, stderr_lines, warning_count: what was captured so far.
    """

    path: Path | None
    terminal: TextIO
    _writers: list[_CountingWriter] = field(default_factory=list)
    warning_count: int = 0

    @property
    def stdout_lines(self) -> int:
        return self._writers[0].lines if self._writers else 0

    @property
    def stderr_lines(self) -> int:
        return self._writers[1].lines if len(self._writers) > 1 else 0

    @property
    def count(self) -> int:
        """Number of captured diagnostic lines and warnings."""
        return self.stdout_lines + self.stderr_lines + self.warning_count

    def summary(self) -> str:
        """One line for the terminal, e.g. ``"12 solver/integrator messages in log.txt"``
        (empty when nothing was captured)."""
        if not self.count:
            return ""
        where = f" in {self.path}" if self.path is not None else " (discarded)"
        return f"{self.count} solver/integrator diagnostic line(s){where}"


@contextlib.contextmanager
def capture_diagnostics(path: str | Path | None, echo: bool = False
                        ) -> Iterator[DiagnosticsLog]:
    """Send ``sys.stdout``, ``sys.stderr`` and Python warnings to ``path`` (appended).

    ``path=None`` discards them (still counted). ``echo=True`` (``--verbose``) also
    writes them to the terminal (the stderr active before the capture). The previous
    streams are restored on exit, also after an exception.
    """
    terminal = sys.stderr
    if path is None:
        sink: IO[str] = open(os.devnull, "w")  # noqa: SIM115
    else:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        sink = open(path, "a", encoding="utf-8")  # noqa: SIM115
    tee = terminal if echo else None
    out_w, err_w = (_CountingWriter(sink, "stdout", tee), _CountingWriter(sink, "stderr", tee))
    log = DiagnosticsLog(path=path, terminal=terminal, _writers=[out_w, err_w])

    def _show(message: Any, category: type[Warning], filename: str, lineno: int,
              file: Any = None, line: Any = None) -> None:
        log.warning_count += 1
        text = warnings.formatwarning(message, category, filename, lineno)
        sink.write(f"[warning] {text}")
        sink.flush()
        if tee is not None:
            tee.write(text)

    old_show = warnings.showwarning
    warnings.showwarning = _show
    try:
        with contextlib.redirect_stdout(out_w), contextlib.redirect_stderr(err_w):
            yield log
    finally:
        warnings.showwarning = old_show
        sink.close()
