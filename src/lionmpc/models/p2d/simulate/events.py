"""Stop reasons and event functions of the P2D protocols.

An event is ``(reason, g, tol)``: it fires where ``g(outputs) >= 0`` and is located to
``|g| <= tol``. Every protocol checks the *domain* events (the model's validity limits)
besides its cut-offs, and a domain event takes precedence over a cut-off that fires at
the same point: a cell outside the model's physical range has no meaningful voltage, so
its stop is ``"domain: ..."``, never ``"v_min reached"`` (e.g. a 1C discharge from
SOC 0 %, whose surface stoichiometry is negative, and its voltage -66 V, at t = 0+).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

#: Domain limits checked as events: minimum electrolyte concentration [mol/m^3] and the
#: distance of a particle surface stoichiometry from 0 and 1 [-].
C_MIN_DOMAIN = 1.0
THETA_DOMAIN = 1e-4
#: Physical range of the cell voltage [V]: below 0 V the cell is reversed, above 6 V
#: every carbonate electrolyte decomposes; the model describes neither. (The
#: stoichiometry and concentration limits normally stop a run long before.)
V_DOMAIN = (0.0, 6.0)

# ----- termination reasons -----------------------------------------------------------------
REASON_T_MAX = "t_max"
REASON_V_MAX = "v_max reached"
REASON_V_MIN = "v_min reached"
REASON_I_CUT = "i_cut reached"
REASON_END = "end of profile"
REASON_C_ZERO = "domain: electrolyte concentration hit zero"
REASON_THETA_0 = "domain: particle surface stoichiometry hit 0"
REASON_THETA_1 = "domain: particle surface stoichiometry hit 1"
REASON_V_DOMAIN = (f"domain: cell voltage outside the model's physical range "
                   f"[{V_DOMAIN[0]:g}, {V_DOMAIN[1]:g}] V")
REASON_WORK = "work limit"
REASON_FAILED = "integrator failure"
REASON_INTERRUPTED = "interrupted by"  # + " SIGINT" / " SIGTERM"

Event = tuple[str, Callable[[dict[str, np.ndarray]], np.ndarray], float]
"""(reason, g(outputs) -> array, tolerance): the event fires where ``g >= 0``."""


def is_domain(reason: str) -> bool:
    """True for a ``"domain: ..."`` reason."""
    return reason.startswith("domain:")


def domain_events() -> list[Event]:
    """The model's validity limits as events (electrolyte, stoichiometries, voltage)."""
    return [
        (REASON_C_ZERO, lambda y: C_MIN_DOMAIN - y["c_min"], 1e-3),
        (REASON_THETA_0, lambda y: THETA_DOMAIN - y["theta_surf_min"], 1e-7),
        (REASON_THETA_1, lambda y: y["theta_surf_max"] - (1.0 - THETA_DOMAIN), 1e-7),
        (REASON_V_DOMAIN, lambda y: np.maximum(V_DOMAIN[0] - y["V"], y["V"] - V_DOMAIN[1]),
         1e-5),
    ]


def voltage_events(v_max: float | None, v_min: float | None) -> list[Event]:
    """Voltage cut-offs [V] (``None``: no cut-off on that side)."""
    ev: list[Event] = []
    if v_max is not None:
        ev.append((REASON_V_MAX, lambda y, v=v_max: y["V"] - v, 1e-5))
    if v_min is not None:
        ev.append((REASON_V_MIN, lambda y, v=v_min: v - y["V"], 1e-5))
    return ev


def i_cut_event(i_cut: float) -> Event:
    """End of a CV phase: ``|I_app| <= i_cut`` [A/m^2]."""
    return (REASON_I_CUT, lambda y, c=i_cut: c - np.abs(y["I_app"]), 1e-4)


def domain_reason(y: dict[str, float], err: str, c0: float) -> str:
    """Best guess of which domain limit a persistent integrator failure came from
    (``y``: outputs at the last valid point, ``c0`` [mol/m^3] the initial electrolyte
    concentration); ``"integrator failure ..."`` if no limit is near (the run is then
    not complete: see :attr:`P2DSolution.complete`)."""
    if y["c_min"] < 0.05 * c0:
        return REASON_C_ZERO
    if y["theta_surf_min"] < 0.01:
        return REASON_THETA_0
    if y["theta_surf_max"] > 0.99:
        return REASON_THETA_1
    if not V_DOMAIN[0] <= y["V"] <= V_DOMAIN[1]:
        return REASON_V_DOMAIN
    last = err.strip().splitlines()[-1][:120] if err.strip() else "no message"
    return f"{REASON_FAILED} inside the domain ({last})"


def first_fired(events: list[Event], fired: list[int]) -> int:
    """Of the events ``fired`` at one point, the one that names the stop: a domain
    event before any cut-off, else the first in ``events`` order."""
    for i in fired:
        if is_domain(events[i][0]):
            return i
    return fired[0]


class IllinoisBracket:
    """The bracket of an event crossing searched by the Illinois method (regula falsi
    whose retained end's value is halved when the same end is kept twice running): ``G``
    negative at ``lo`` and ``>= 0`` at ``hi``. Shared by every event location of the P2D
    protocols (IDAS and compiled stepper), which differ only in what ``G(s)`` costs and
    when they stop.

    Args:
        lo, hi: the bracket [any unit: a fraction of a step, a step length in s].
        g_lo, g_hi: ``G`` there (``g_hi`` may be ``inf``: a failed evaluation on the
            fired side; :meth:`point` then bisects and :meth:`update` never halves it).
    """

    def __init__(self, lo: float, hi: float, g_lo: float, g_hi: float) -> None:
        self.lo, self.hi, self.g_lo, self.g_hi = float(lo), float(hi), float(g_lo), float(g_hi)
        self._side = 0

    def point(self, guard: float = 0.0) -> float:
        """The next trial: the secant root of the bracket (its midpoint when ``G(hi)`` is
        not finite or not above ``G(lo)``), kept ``guard`` (a fraction of the width) away
        from both ends."""
        lo, hi, ga, gb = self.lo, self.hi, self.g_lo, self.g_hi
        s = lo - ga * (hi - lo) / (gb - ga) if math.isfinite(gb) and gb > ga else 0.5 * (lo + hi)
        if guard > 0.0:
            s = min(max(s, lo + guard * (hi - lo)), hi - guard * (hi - lo))
        return s

    def update(self, s: float, g: float) -> None:
        """Shrink the bracket to the side of ``s`` where the sign changes (``g`` is
        ``G(s)``; ``inf`` keeps ``G(hi)`` as it was: no value to bracket with)."""
        if g >= 0:
            self.hi = s
            if math.isfinite(g):
                self.g_hi = g
            if self._side == 1:
                self.g_lo /= 2.0
            self._side = 1
        else:
            self.lo, self.g_lo = s, g
            if self._side == -1 and math.isfinite(self.g_hi):
                self.g_hi /= 2.0
            self._side = -1
