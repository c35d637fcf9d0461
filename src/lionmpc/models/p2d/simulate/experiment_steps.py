"""Experiment steps (:class:`ExperimentStep`, :class:`Termination`), their units and
their conversion to the model's units for one cell.

A step keeps the unit it was written in (``"C"``, ``"A"``, ``"A/m2"``, ``"V"``);
:meth:`ExperimentStep.resolve` turns it into the model's units (``A/m2`` or ``V``):

* a C-rate is multiplied by :attr:`P2DParameters.one_c_current` [A/m^2];
* a current in A is divided by :attr:`P2DParameters.total_electrode_area`
  (``electrode_area * n_electrode_pairs`` [m^2]); a cell without an area is a per-area
  cell, and such a step is an error naming the step.

Sign convention: positive current **charges**. The step grammar that builds these from
text is :mod:`lionmpc.models.p2d.simulate.experiment`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Literal

StepKind = Literal["current", "voltage", "rest"]
Unit = Literal["C", "A", "A/m2", "V"]

#: Current units: spelling -> (canonical unit, factor to it).
CURRENT_UNITS: dict[str, tuple[str, float]] = {
    "A": ("A", 1.0), "mA": ("A", 1e-3),
    "A/m2": ("A/m2", 1.0), "A.m-2": ("A/m2", 1.0), "A/m^2": ("A/m2", 1.0),
    "mA/cm2": ("A/m2", 10.0), "mA.cm-2": ("A/m2", 10.0), "mA/cm^2": ("A/m2", 10.0),
    "C": ("C", 1.0),
}
#: Voltage units: spelling -> factor to V.
VOLTAGE_UNITS: dict[str, float] = {"V": 1.0, "mV": 1e-3}
#: Time units: spelling -> factor to s (PyBaMM's, plus plural abbreviations).
TIME_UNITS: dict[str, float] = {
    **dict.fromkeys(("s", "sec", "secs", "second", "seconds"), 1.0),
    **dict.fromkeys(("m", "min", "mins", "minute", "minutes"), 60.0),
    **dict.fromkeys(("h", "hr", "hrs", "hour", "hours"), 3600.0),
}
#: PyBaMM units that this model has no input for.
UNSUPPORTED_UNITS: dict[str, str] = {
    "W": "power", "mW": "power", "kW": "power", "W/m2": "power", "W.m-2": "power",
    "Ohm": "resistance", "mOhm": "resistance", "oC": "temperature", "K": "temperature",
}
#: Default duration of a step that is given only ``until`` conditions [s]: a current
#: step gets twice its time to pass the capacity (PyBaMM's rule for C-rates, also
#: applied here to A and A/m2), a Hold or Rest step 24 h (PyBaMM's). Reaching it stops
#: the experiment (PyBaMM: "Experiment is infeasible: default duration ... reached").
DEFAULT_DURATION_HOLD_REST = 24 * 3600.0
DEFAULT_DURATION_CAPACITIES = 2.0


@dataclass(frozen=True)
class Termination:
    """A condition that ends a step.

    Attributes:
        kind: ``"voltage"`` (the cell voltage) or ``"current"`` (``|I|``).
        value: > 0, in ``unit``.
        unit: ``"V"`` for a voltage; ``"C"``, ``"A"`` or ``"A/m2"`` for a current.
        operator: ``">"`` (ends at ``V >= value``), ``"<"`` (``V <= value``) or None
            (voltage: the step's direction; current: ``|I| <= value``).
    """

    kind: Literal["voltage", "current"]
    value: float
    unit: Unit
    operator: Literal[">", "<"] | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("voltage", "current"):
            raise ValueError(f"Termination kind must be 'voltage' or 'current', got "
                             f"{self.kind!r}")
        allowed = ("V",) if self.kind == "voltage" else ("C", "A", "A/m2")
        if self.unit not in allowed:
            raise ValueError(f"a {self.kind} termination's unit must be one of "
                             f"{', '.join(allowed)}, got {self.unit!r}")
        _positive_finite("termination value", self.value)
        if self.operator not in (None, ">", "<"):
            raise ValueError(f"operator must be '>', '<' or None, got {self.operator!r}")
        if self.operator is not None and self.kind == "current":
            raise ValueError("an operator ('>' / '<') applies to voltage terminations only")

    def describe(self) -> str:
        """E.g. ``"4.2 V"``, ``"> 3.9 V"``, ``"C/50"`` written as ``"0.02 C"``."""
        op = f"{self.operator} " if self.operator else ""
        return f"{op}{self.value:g} {self.unit}"


@dataclass(frozen=True)
class ExperimentStep:
    """One step of an experiment.

    Attributes:
        kind: ``"current"`` (constant current), ``"voltage"`` (constant voltage) or
            ``"rest"`` (zero current).
        value: the current (signed, > 0 charges) in ``unit`` for a current step, the
            voltage [V] of a voltage step, 0 for a rest.
        unit: ``"C"``, ``"A"`` or ``"A/m2"`` (current), ``"V"`` (voltage), None (rest).
        duration_s: the step's duration [s] (``for``), None if only ``until``.
        terminations: conditions that end the step early; the first met ends it.
        text: the step as written (for messages), or a description.
    """

    kind: StepKind
    value: float
    unit: Unit | None
    duration_s: float | None = None
    terminations: tuple[Termination, ...] = ()
    text: str = ""

    def __post_init__(self) -> None:
        units = {"current": ("C", "A", "A/m2"), "voltage": ("V",), "rest": (None,)}
        if self.kind not in units:
            raise ValueError(f"step kind must be 'current', 'voltage' or 'rest', got "
                             f"{self.kind!r}")
        if self.unit not in units[self.kind]:
            raise ValueError(f"a {self.kind} step's unit must be one of "
                             f"{units[self.kind]}, got {self.unit!r}")
        if isinstance(self.value, bool) or not math.isfinite(float(self.value)):
            raise ValueError(f"step value must be a finite number, got {self.value!r}")
        if self.kind == "voltage":
            _positive_finite("voltage", self.value)
        if self.kind == "rest" and self.value != 0:
            raise ValueError(f"a rest step's value must be 0, got {self.value!r}")
        if self.duration_s is not None:
            _positive_finite("duration_s", self.duration_s)
        if not isinstance(self.terminations, tuple) or not all(
                isinstance(t, Termination) for t in self.terminations):
            raise ValueError("terminations must be a tuple of Termination")
        if self.duration_s is None and not self.terminations:
            raise ValueError(f"step {self.text or self.kind!r} needs a duration or a "
                             f"termination")
        for term in self.terminations:
            problem = termination_problem(self.kind, term)
            if problem:
                raise ValueError(f"step {self.text or self.kind!r}: {problem}")

    @property
    def resolved(self) -> bool:
        """True if the values are in the model's units (A/m2 and V)."""
        return self.unit in ("A/m2", "V", None) and all(
            t.unit in ("A/m2", "V") for t in self.terminations)

    def resolve(self, params: Any) -> ExperimentStep:
        """This step in the model's units for the cell ``params``
        (:class:`~lionmpc.models.p2d.P2DParameters`): currents in A/m^2, voltages in V.

        ``ValueError`` naming the step for a current in A on a cell without an
        electrode area.
        """
        value, unit = self.value, self.unit
        if self.kind == "current":
            value, unit = _to_density(self, self.value, self.unit, params), "A/m2"
        terms = tuple(
            t if t.kind == "voltage" else
            replace(t, value=_to_density(self, t.value, t.unit, params), unit="A/m2")
            for t in self.terminations)
        return replace(self, value=value, unit=unit, terminations=terms)

    def duration_limit(self, params: Any) -> tuple[float, bool]:
        """``(duration [s], is_default)``: the step's ``for`` duration, else its default
        (:data:`DEFAULT_DURATION_HOLD_REST`; a current step
        :data:`DEFAULT_DURATION_CAPACITIES` times the time to pass the capacity)."""
        if self.duration_s is not None:
            return float(self.duration_s), False
        if self.kind == "current":
            i = abs(self.resolve(params).value)
            if i > 0:
                return DEFAULT_DURATION_CAPACITIES * 3600.0 * params.one_c_current / i, True
        return DEFAULT_DURATION_HOLD_REST, True


def _positive_finite(name: str, value: Any) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def termination_problem(kind: str, term: Termination) -> str | None:
    """Why ``term`` cannot end a step of ``kind`` (None if it can)."""
    if kind == "current" and term.kind == "current":
        return ("a current termination can never end a constant-current step (it ends a "
                "Hold step); use a voltage or a duration")
    if kind == "voltage" and term.kind == "voltage":
        return ("a voltage termination can never end a Hold step (the voltage is held); "
                "use a current such as C/50 or a duration")
    if kind == "rest" and term.kind == "current":
        return "a current termination can never end a Rest step (the current is zero)"
    if kind == "rest" and term.operator is None:
        return (f"a Rest step has no direction: write 'until > {term.value:g} V' or "
                f"'until < {term.value:g} V'")
    return None


def _to_density(step: ExperimentStep, value: float, unit: str | None, params: Any) -> float:
    """A current in ``unit`` as a current density [A/m^2] of the cell ``params``."""
    if unit == "A/m2":
        return float(value)
    if unit == "C":
        return float(value) * float(params.one_c_current)
    if unit == "A":
        # electrode_area x n_electrode_pairs [m2]; None for a per-m^2 cell
        area = getattr(params, "total_electrode_area", None)
        if area is None:
            raise ValueError(
                f"experiment step {step.text or step.kind!r}: a current in A needs the "
                f"cell's electrode area, and this parameter set is a per-area cell "
                f"(no electrode area): give the current in A/m2 or as a C-rate")
        return float(value) / float(area)
    raise ValueError(f"not a current unit: {unit!r}")


__all__ = [
    "CURRENT_UNITS",
    "DEFAULT_DURATION_CAPACITIES",
    "DEFAULT_DURATION_HOLD_REST",
    "TIME_UNITS",
    "UNSUPPORTED_UNITS",
    "VOLTAGE_UNITS",
    "ExperimentStep",
    "Termination",
    "termination_problem",
]
