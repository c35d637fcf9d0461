"""Clean interrupts: SIGINT / SIGTERM become a flag that a run checks between steps.

CasADi polls Python's signal handlers from inside IDAS and the NLP solvers; with
Python's default SIGINT handler the poll raises and CasADi reports the interrupt as
a solver or integrator *failure*, which a closed loop would then treat as an
ordinary failed step (and a study might write as a finished result). Inside an
:class:`InterruptGuard` the handler only records the signal, so the step in progress
completes normally; the run then stops at its next check, keeps every completed step
and is marked interrupted (:class:`RunInterrupted`, exit code 130 for SIGINT and 143
for SIGTERM, the shell convention 128 + signal number).

Guards nest: an inner guard (e.g. the one in ``run_closed_loop``) forwards the signal
to the outer one (e.g. the CLI's), so both see it.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType
from typing import Any

#: the signals a guard handles
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class RunInterrupted(Exception):
    """A run was stopped by SIGINT or SIGTERM; completed work was kept.

    Attributes:
        signal_name: ``"SIGINT"`` or ``"SIGTERM"``.
        partial: whatever the interrupted run had produced (e.g. a partial result).
    """

    def __init__(self, signal_name: str, message: str = "", partial: Any = None) -> None:
        self.signal_name = signal_name
        self.partial = partial
        super().__init__(message or f"interrupted by {signal_name}")

    @property
    def exit_code(self) -> int:
        """128 + the signal number (130 for SIGINT, 143 for SIGTERM)."""
        return exit_code_for(self.signal_name)


def exit_code_for(signal_name: str) -> int:
    """Shell exit code of a run stopped by ``signal_name`` (128 + signal number)."""
    return 128 + int(getattr(signal, signal_name, signal.SIGINT))


class InterruptGuard:
    """Context manager: SIGINT and SIGTERM set :attr:`requested` instead of raising.

    Outside the main thread (where Python cannot install handlers) the guard is
    passive: :attr:`requested` stays None and signals behave as usual.

    Example::

        with InterruptGuard() as guard:
            for k in range(n):
                if guard.requested:
                    break          # stop cleanly; the data so far are kept
                do_one_step()
    """

    def __init__(self) -> None:
        self.requested: str | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.requested is None:
            self.requested = signal.Signals(signum).name
        prev = self._previous.get(signum)
        if isinstance(getattr(prev, "__self__", None), InterruptGuard):
            prev(signum, frame)  # nested guards: the outer one is told too

    def __enter__(self) -> InterruptGuard:
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNALS:
                self._previous[sig] = signal.getsignal(sig)
                signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, prev in self._previous.items():
            signal.signal(sig, prev if prev is not None else signal.SIG_DFL)
        self._previous.clear()

    def check(self, partial: Any = None) -> None:
        """Raise :class:`RunInterrupted` if a signal arrived."""
        if self.requested:
            raise RunInterrupted(self.requested, partial=partial)
