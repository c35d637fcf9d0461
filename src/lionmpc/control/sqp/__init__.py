"""Structure-exploiting Gauss-Newton SQP transcription (``transcription="sqp"``) with
real-time iterations; see :mod:`lionmpc.control.sqp.transcription`."""

from lionmpc.control.sqp.functions import SQPFunctions, build_functions
from lionmpc.control.sqp.transcription import SQPStepSolution, SQPTranscription

__all__ = ["SQPFunctions", "SQPStepSolution", "SQPTranscription", "build_functions"]
