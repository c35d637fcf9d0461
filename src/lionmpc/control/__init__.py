"""NMPC: problem statement, transcriptions (shooting, collocation), controller, closed loop."""

from lionmpc.control.controller import NMPC, ControlMove, make_transcription
from lionmpc.control.loop import ClosedLoopResult, run_closed_loop
from lionmpc.control.problem import ConfigurationError, NMPCConfig
from lionmpc.control.transcription import StepSolution, Transcription

__all__ = [
    "NMPC", "ClosedLoopResult", "ConfigurationError", "ControlMove", "NMPCConfig",
    "StepSolution", "Transcription", "make_transcription", "run_closed_loop",
]
