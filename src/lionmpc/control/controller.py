"""The NMPC controller: one optimization per sample, with a fallback on failure."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lionmpc.control.problem import NMPCConfig
from lionmpc.control.transcription import StepSolution, Transcription
from lionmpc.models.dae import DAEModel


def make_transcription(model: DAEModel, config: NMPCConfig) -> Transcription:
    """Build the transcription named by ``config.transcription``."""
    problem = config.resolve(model)
    if config.transcription == "shooting":
        from lionmpc.control.shooting import SingleShooting

        return SingleShooting(model, problem)
    from lionmpc.control.collocation import DirectCollocation

    return DirectCollocation(model, problem)


@dataclass
class ControlMove:
    """What :meth:`NMPC.step` returns: the input to apply and how it was found.

    Attributes:
        u: input to apply over the next interval (within the input bounds).
        solution: the optimizer's result for this step.
        fallback: True when the solve failed and ``u`` is the fallback input
            (the previous plan shifted by one interval, else the previous input).
        reason: why the fallback was used (empty when it was not), e.g.
            ``"solver failed: Maximum_Iterations_Exceeded"`` or ``"deadline missed"``.
        clipped: the input to apply had to be clipped to the input bounds (the
            optimizer's or the fallback's value lay outside them).
    """

    u: np.ndarray
    solution: StepSolution
    fallback: bool
    reason: str = ""
    clipped: bool = False


class NMPC:
    """Receding-horizon controller (paper Table I) around one transcription.

    Args:
        model: the controller's model (may differ from the plant).
        config: the NMPC configuration.

    ``step(t, x, z, u_prev)`` solves the problem at time ``t`` [s] and returns a
    :class:`ControlMove`. A failed solve never raises: the move falls back to the
    previous plan shifted by one interval (or, before any plan exists, the previous
    input), clipped to the input bounds, and the failure is recorded.
    """

    def __init__(self, model: DAEModel, config: NMPCConfig) -> None:
        self.model = model
        self.config = config
        self.transcription = make_transcription(model, config)
        self.problem = self.transcription.problem
        self._last: StepSolution | None = None
        self._last_good: StepSolution | None = None
        self._steps_since_good = 0

    def reset(self) -> None:
        """Forget the warm start (call before a new closed-loop run)."""
        self._last = self._last_good = None
        self._steps_since_good = 0

    def output_bias(self, x: np.ndarray, z: np.ndarray, u_prev: np.ndarray,
                    y_meas: np.ndarray) -> np.ndarray:
        """Measured minus model output of each bounded output (the correction used when
        ``config.output_correction`` is on).

        ``"prediction"``: against the previous solution's prediction for this sample
        (when the previous move was that solution's, not a fallback); otherwise, and
        for ``"state"``: against the model's output at state ``(x, z)`` under ``u_prev``.
        """
        idx = self.problem.bounded_index
        last = self._last
        if (self.config.output_correction == "prediction" and last is not None
                and last is self._last_good and np.all(np.isfinite(last.y_pred[0]))):
            return np.ravel(y_meas)[idx] - last.y_pred[0][idx]
        z = self.model.consistent_algebraic(x, u_prev, z)
        y_model = np.asarray(self.model.output_function(x, z, u_prev)).ravel()
        return np.ravel(y_meas)[idx] - y_model[idx]

    def step(
        self, t: float, x: np.ndarray, z: np.ndarray, u_prev: np.ndarray,
        y_meas: np.ndarray | None = None,
    ) -> ControlMove:
        """Solve at time ``t`` [s] from state estimate ``(x, z)``; ``u_prev`` was applied
        last; ``y_meas`` are the plant's measured outputs (model output order), used by
        ``output_correction``."""
        v_set = self.problem.setpoint_horizon(t)
        bias = None
        if self.config.output_correction != "off" and y_meas is not None:
            try:
                bias = self.output_bias(x, z, u_prev, y_meas)
            except RuntimeError:  # consistent initialization failed: no correction
                bias = None
        sol = self.transcription.solve(x, z, u_prev, v_set, warm=self._last_good, y_bias=bias)
        usable = sol.success and np.all(np.isfinite(sol.U))
        if usable:
            self._last = self._last_good = sol
            self._steps_since_good = 0
            u = sol.U[0]
            fallback = False
        else:
            self._last = sol
            self._steps_since_good += 1
            k = self._steps_since_good
            if self._last_good is not None and k < self._last_good.U.shape[0]:
                u = self._last_good.U[k]
            else:
                u = np.ravel(u_prev)
            fallback = True
        u = np.clip(np.asarray(u, dtype=float), self.problem.u_lb, self.problem.u_ub)
        return ControlMove(u=u, solution=sol, fallback=fallback)
