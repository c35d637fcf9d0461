"""Numerical helpers shared by the models, the controllers and the simulators:
evaluation of CasADi Functions into NumPy buffers (:mod:`lionmpc.numerics.buffered`)."""

from lionmpc.numerics.buffered import Buffered, PerThread

__all__ = ["Buffered", "PerThread"]
