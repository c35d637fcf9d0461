"""Run-time services shared by the closed loop, the protocols and the CLI: clean
interrupts (SIGINT/SIGTERM) and capture of solver diagnostics into a log file."""

from lionmpc.runtime.diagnostics import DiagnosticsLog, capture_diagnostics
from lionmpc.runtime.interrupt import InterruptGuard, RunInterrupted, exit_code_for

__all__ = ["DiagnosticsLog", "InterruptGuard", "RunInterrupted", "capture_diagnostics",
           "exit_code_for"]
