"""How a closed-loop run of a study ended: failed NMPC steps, fallbacks, stop reason.

A study's numbers are only worth reading if its controller worked. Every closed-loop
run of a study gets a :class:`RunHealth`, shown in the study's summary, and
``lionmpc reproduce`` exits with :data:`EXIT_CONTROLLER_FAILED` when any run's
controller failed on more than :data:`MAX_FAILED_SHARE` of its steps, or a run ended
by a failure (plant or estimator) instead of its stop condition or its last step
[decision: 5 %: one or two failed steps in a 50-100 step charge are absorbed by the
fallback (the shifted previous plan) and do not change the result; more means the
controller, not the plan, drove the cell].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: largest share of failed NMPC steps in a run that a study still reports as done
MAX_FAILED_SHARE = 0.05

#: exit code of ``lionmpc reproduce`` when a study's controller failed (see module doc)
EXIT_CONTROLLER_FAILED = 3

OUTCOME_COMPLETED = "completed"
OUTCOME_STOPPED = "stop condition"
OUTCOME_INTERRUPTED = "interrupted"
OUTCOME_FAILED = "failed"


@dataclass(frozen=True)
class RunHealth:
    """How one closed-loop run ended.

    Attributes:
        name: run name.
        n_steps: completed NMPC steps.
        failed_steps: steps whose NLP solve did not succeed (``success`` False).
        fallback_steps: steps that applied the fallback input instead of the plan.
        fallback_time_s: time the fallback input was applied [s] (steps x dt).
        outcome: ``"completed"`` (all requested steps), ``"stop condition"`` (e.g. the
            SOC stop), ``"interrupted"`` or ``"failed"``.
        detail: the stop reason in words (the run's ``stop_reason``, or what the study's
            stop condition was).
        signal_name: ``"SIGINT"``/``"SIGTERM"`` for interrupted runs, else None.
        controller: False for a run without a controller (a CC-CV protocol: no steps).
    """

    name: str
    n_steps: int
    failed_steps: int
    fallback_steps: int
    fallback_time_s: float
    outcome: str
    detail: str
    signal_name: str | None = None
    controller: bool = True

    @property
    def failed_share(self) -> float:
        """Failed steps / completed steps (0 for a run without steps)."""
        return self.failed_steps / self.n_steps if self.n_steps else 0.0

    def problem(self, max_share: float = MAX_FAILED_SHARE) -> str | None:
        """A one-line description of why this run makes its study fail, or None."""
        if self.outcome == OUTCOME_FAILED:
            return f"run {self.name!r} ended by a failure: {self.detail}"
        if self.failed_share > max_share:
            return (f"run {self.name!r}: the controller failed on {self.failed_steps} of "
                    f"{self.n_steps} steps ({self.failed_share:.1%} > {max_share:.0%}); "
                    f"fallback input for {self.fallback_time_s:.0f} s")
        return None

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (for JSON)."""
        return {"n_steps": self.n_steps, "failed_steps": self.failed_steps,
                "fallback_steps": self.fallback_steps,
                "fallback_time_s": self.fallback_time_s, "outcome": self.outcome,
                "detail": self.detail, "signal": self.signal_name,
                "controller": self.controller}


def closed_loop_health(name: str, res: Any, dt: float, *, stop_met: str | None = None,
                       interrupted: str | None = None) -> RunHealth:
    """The :class:`RunHealth` of a :class:`~lionmpc.control.loop.ClosedLoopResult`.

    Args:
        name: run name.
        res: the closed-loop result.
        dt: sampling time [s].
        stop_met: the study's own stop condition in words when it ended the run
            (e.g. ``"SOC >= 99.5 %"``), else None.
        interrupted: signal name when the study stopped the run on a signal (the
            result's own ``interrupted`` attribute is read too, where it exists).
    """
    sig = getattr(res, "interrupted", None) or interrupted
    reason = res.stop_reason
    if sig:
        outcome, detail = OUTCOME_INTERRUPTED, f"interrupted by {sig}"
    elif stop_met is not None:
        outcome, detail = OUTCOME_STOPPED, stop_met
    elif reason is None:
        outcome, detail = OUTCOME_COMPLETED, f"all {res.n_steps} steps"
    else:
        outcome, detail = OUTCOME_FAILED, str(reason)
    n_fb = int(np.count_nonzero(res.fallback))
    return RunHealth(name=name, n_steps=int(res.n_steps),
                     failed_steps=int(np.count_nonzero(~np.asarray(res.success, bool))),
                     fallback_steps=n_fb, fallback_time_s=n_fb * float(dt),
                     outcome=outcome, detail=detail, signal_name=sig)


def protocol_health(name: str, reason: str) -> RunHealth:
    """The :class:`RunHealth` of a protocol run (CC-CV) that stopped for ``reason``
    (e.g. ``"i_cut reached"``, ``"t_max"``); a ``"domain: ..."`` stop (the cell left the
    model's domain) is a failure."""
    outcome = OUTCOME_FAILED if reason.startswith("domain") else OUTCOME_COMPLETED
    return RunHealth(name=name, n_steps=0, failed_steps=0, fallback_steps=0,
                     fallback_time_s=0.0, outcome=outcome, detail=reason, controller=False)
