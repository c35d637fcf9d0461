"""Experiment steps as PyBaMM users write them: a parser of our own for the step grammar.

The grammar is that of ``pybamm.Experiment`` strings (PyBaMM itself is not used)::

    step       := action clause (["or"] clause)*
    action     := ("Charge" | "Discharge") "at" CURRENT | "Hold" "at" VOLTAGE | "Rest"
    clause     := "for" DURATION | "until" CONDITION ("or" CONDITION)*
    CONDITION  := [">" | "<"] VOLTAGE | CURRENT
    CURRENT    := NUMBER ("A" | "mA" | "A/m2" | "A.m-2" | "A/m^2" | "mA/cm2" | "C")
                | "C/" NUMBER
    VOLTAGE    := NUMBER ("V" | "mV")
    DURATION   := NUMBER ("s" | "sec" | "second(s)" | "m" | "min" | "minute(s)"
                          | "h" | "hr" | "hour(s)")

e.g. ``"Charge at 3C until 4.2 V"``, ``"Hold at 4.2 V until C/50"``, ``"Rest for 10
minutes"``, ``"Discharge at C/3 for 2 hours or until 2.5 V"``. A number and its unit
may be written apart or together (``"4.2 V"``, ``"4.2V"``, ``"0.5C"``, ``"0.5 C"``).
Keywords are case-insensitive, units are not (``m`` is milli or minute, ``M`` is
neither). Units beyond PyBaMM's: ``A/m2`` (and its spellings) and ``mA/cm2``, the
current *density* a P2D model of a unit area is driven by.

Decisions where PyBaMM is silent or does something we do not:

* numbers are finite and ``> 0`` (the direction is the word: ``"Charge at -1C"`` is
  rejected, where PyBaMM would discharge); zero current is ``Rest``;
* a voltage termination of a Charge step ends it at ``V >= value``, of a Discharge
  step at ``V <= value`` (as PyBaMM); a Rest step has no direction, so its voltage
  termination needs an operator (``"Rest until > 3.9 V"``; PyBaMM silently ignores
  one without); ``">"`` / ``"<"`` may be given on any voltage termination;
* a current termination ends a Hold step at ``|I| <= value`` (as PyBaMM); a current
  termination on a Charge / Discharge / Rest step, a voltage termination on a Hold
  step (both can never fire) and an operator on a current termination are errors;
* power (W), resistance (Ohm), temperature (oC), periods ("(1 minute period)") and
  drive cycles ("Run ...") are PyBaMM features this model has no input for: each is
  an error that says so (use ``--dt-out`` for the output period, ``--profile`` for a
  current profile);
* several ``until`` conditions (``"until 4.2 V or C/20"`` is invalid for a current
  step, valid ones end the step at the first met) and either clause order are
  accepted, a superset of PyBaMM's grammar.

Every malformed step raises :class:`ExperimentSyntaxError` (a ``ValueError``) whose
message quotes the step and names the offending word by position and text, e.g.
``experiment step 'Charge at 3C untill 4.2 V': at word 4 'untill': expected 'for' or
'until' (did you mean 'until'?)``.

Steps are :class:`~lionmpc.models.p2d.simulate.experiment_steps.ExperimentStep`
(frozen), in the units they were written in until
:meth:`~lionmpc.models.p2d.simulate.experiment_steps.ExperimentStep.resolve` converts
them for one cell (C-rate times the 1C current density, A divided by the electrode
area times the electrode pairs; a step in A on a per-area cell is an error).

Sign convention: positive current **charges** (``"Discharge at 1C"`` is ``-1`` C).
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

from lionmpc.models.p2d.simulate.experiment_steps import (
    CURRENT_UNITS,
    DEFAULT_DURATION_CAPACITIES,
    DEFAULT_DURATION_HOLD_REST,
    TIME_UNITS,
    UNSUPPORTED_UNITS,
    VOLTAGE_UNITS,
    ExperimentStep,
    StepKind,
    Termination,
    Unit,
    termination_problem,
)

_KEYWORDS = ("charge", "discharge", "hold", "rest", "at", "for", "until", "or")
_NUM = r"(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
_QTY = re.compile(rf"(?P<num>{_NUM})(?P<unit>.*)")
_CRATE_FRACTION = re.compile(rf"C/(?P<num>{_NUM})")
_CURRENT_HELP = "A, mA, A/m2 or a C-rate such as 1C or C/2"


class ExperimentSyntaxError(ValueError):
    """A malformed experiment step. The message is one line that quotes the step and
    names the offending word; the attributes locate it.

    Attributes:
        step: the step's text.
        word_index: 1-based index of the offending word (``len(words) + 1`` at the end).
        word: the offending word (``""`` at the end of the step).
        column: 0-based character offset of the word in ``step``.
    """

    def __init__(self, step: str, word_index: int, word: str, column: int, what: str):
        self.step = step
        self.word_index = word_index
        self.word = word
        self.column = column
        self.what = what
        where = (f"at word {word_index} {word!r}" if word
                 else f"at the end (after word {word_index - 1})")
        super().__init__(f"experiment step {step!r}: {where}: {what}")

    def caret(self) -> str:
        """Two lines: the step, and a caret under the offending word."""
        return f"{self.step}\n{' ' * self.column}^"


# ----- the parser ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _Word:
    text: str
    index: int  # 1-based
    column: int


class _Parser:
    """Recursive descent over the whitespace-separated words of one step."""

    def __init__(self, text: str) -> None:
        self.text = text
        self.words = [_Word(m.group(), i + 1, m.start())
                      for i, m in enumerate(re.finditer(r"\S+", text))]
        self.pos = 0

    # ----- helpers ---------------------------------------------------------------------------
    def peek(self, ahead: int = 0) -> _Word | None:
        i = self.pos + ahead
        return self.words[i] if i < len(self.words) else None

    def fail(self, word: _Word | None, what: str) -> ExperimentSyntaxError:
        if word is None:
            return ExperimentSyntaxError(self.text, len(self.words) + 1, "", len(self.text),
                                         what)
        return ExperimentSyntaxError(self.text, word.index, word.text, word.column, what)

    def is_kw(self, word: _Word | None, *kws: str) -> bool:
        return word is not None and word.text.lower() in kws

    def expect_kw(self, kw: str, context: str) -> None:
        w = self.peek()
        if not self.is_kw(w, kw):
            raise self.fail(w, f"expected {kw!r} {context}{_did_you_mean(w, (kw,))}")
        self.pos += 1

    # ----- grammar ---------------------------------------------------------------------------
    def step(self) -> ExperimentStep:
        if not self.words:
            raise self.fail(None, "empty step; expected e.g. 'Charge at 1C until 4.2 V'")
        w = self.words[0]
        head = w.text.lower()
        self.pos = 1
        if head in ("charge", "discharge"):
            self.expect_kw("at", f"after {w.text!r}")
            value, unit = self.current(f"a {w.text} step")
            kind: StepKind = "current"
            value = value if head == "charge" else -value
        elif head == "hold":
            self.expect_kw("at", "after 'Hold'")
            value, unit = self.voltage("a Hold step")
            kind = "voltage"
        elif head == "rest":
            kind, value, unit = "rest", 0.0, None
        elif head == "run":
            raise self.fail(w, "drive cycles ('Run ...') are not supported: give a current "
                               "profile from a CSV file (--profile FILE)")
        else:
            raise self.fail(w, "expected 'Charge', 'Discharge', 'Hold' or 'Rest'"
                               + _did_you_mean(w, ("Charge", "Discharge", "Hold", "Rest")))
        duration, terms = self.clauses(kind)
        try:
            return ExperimentStep(kind=kind, value=value, unit=unit, duration_s=duration,
                                  terminations=tuple(t for t, _ in terms), text=self.text)
        except ValueError as err:  # a semantic problem: point at the condition
            for term, word in terms:
                problem = termination_problem(kind, term)
                if problem:
                    raise self.fail(word, problem) from None
            raise self.fail(None, str(err)) from None

    def clauses(self, kind: StepKind) -> tuple[float | None, list[tuple[Termination, _Word]]]:
        duration: float | None = None
        terms: list[tuple[Termination, _Word]] = []
        first = True
        while True:
            w = self.peek()
            if w is None:
                if first:
                    raise self.fail(None, "expected 'for DURATION' or 'until CONDITION', "
                                          "e.g. 'for 10 minutes' or 'until 4.2 V'")
                return duration, terms
            if not first and self.is_kw(w, "or"):
                self.pos += 1
                w = self.peek()
                if not self.is_kw(w, "for", "until"):
                    raise self.fail(w, "expected 'for' or 'until' after 'or'"
                                       + _did_you_mean(w, ("for", "until")))
            if self.is_kw(w, "for"):
                if duration is not None:
                    raise self.fail(w, "a second duration ('for' was given already)")
                self.pos += 1
                duration = self.duration()
            elif self.is_kw(w, "until"):
                self.pos += 1
                terms.append(self.condition(kind))
                while self.is_kw(self.peek(), "or") and not self.is_kw(
                        self.peek(1), "for", "until"):
                    self.pos += 1
                    terms.append(self.condition(kind))
            else:
                raise self.fail(w, self._unexpected(w, first))
            first = False

    def _unexpected(self, w: _Word, first: bool) -> str:
        t = w.text
        if t.startswith("("):
            return ("a per-step output period is not supported: the output interval is "
                    "--dt-out (dt_out) for the whole experiment")
        if t.lower() == "at":
            return ("a per-step temperature is not supported: the model is isothermal at "
                    "the parameter set's temperature")
        expected = "'for' or 'until'" if first else "'or', 'for' or 'until'"
        return f"expected {expected}" + _did_you_mean(w, ("for", "until", "or"))

    def quantity(self, what: str) -> tuple[float, str, _Word]:
        """A number and its unit (glued or the next word); ``(number, unit, word)``."""
        w = self.peek()
        if w is None:
            raise self.fail(None, f"expected {what}")
        m = _CRATE_FRACTION.fullmatch(w.text)
        if m:
            self.pos += 1
            den = float(m.group("num"))
            if not (math.isfinite(den) and den > 0):
                raise self.fail(w, f"the C-rate divisor must be a finite number > 0, got "
                                   f"{m.group('num')}")
            return 1.0 / den, "C", w
        m = _QTY.fullmatch(w.text)
        if m is None:
            hint = ""
            if w.text.startswith(("-", "+")):
                hint = (": numbers are > 0, the direction is the word (Charge / "
                        "Discharge)")
            raise self.fail(w, f"expected {what}{hint}")
        self.pos += 1
        unit = m.group("unit")
        if not unit:
            nxt = self.peek()
            if nxt is None or nxt.text.lower() in _KEYWORDS:
                raise self.fail(nxt, f"expected the unit of {w.text} ({what})")
            unit = nxt.text
            self.pos += 1
            w_unit = nxt
        else:
            w_unit = w
        num = float(m.group("num"))
        if not math.isfinite(num):
            raise self.fail(w, f"the number {m.group('num')} is not finite")
        if not num > 0:
            raise self.fail(w, f"the number must be > 0 ({what})")
        return num, unit, w_unit

    def current(self, what: str) -> tuple[float, Unit]:
        num, unit, w = self.quantity(f"a current ({_CURRENT_HELP}) for {what}")
        if unit in CURRENT_UNITS:
            canon, factor = CURRENT_UNITS[unit]
            return num * factor, canon  # type: ignore[return-value]
        if unit in VOLTAGE_UNITS:
            raise self.fail(w, f"{what} needs a current ({_CURRENT_HELP}); to hold a "
                               f"voltage write 'Hold at {num:g} {unit}'")
        raise self.fail(w, self._bad_unit(unit, f"a current unit ({_CURRENT_HELP})",
                                          CURRENT_UNITS))

    def voltage(self, what: str) -> tuple[float, Unit]:
        num, unit, w = self.quantity(f"a voltage (V or mV) for {what}")
        if unit in VOLTAGE_UNITS:
            return num * VOLTAGE_UNITS[unit], "V"
        if unit in CURRENT_UNITS:
            raise self.fail(w, f"{what} needs a voltage (V or mV); to apply a current "
                               f"write 'Charge at ...' or 'Discharge at ...'")
        raise self.fail(w, self._bad_unit(unit, "a voltage unit (V or mV)", VOLTAGE_UNITS))

    def duration(self) -> float:
        num, unit, w = self.quantity("a duration, e.g. '10 minutes', '30 s', '1 hour'")
        if unit not in TIME_UNITS:
            raise self.fail(w, self._bad_unit(
                unit, "a time unit (s, seconds, min, minutes, h, hours)", TIME_UNITS))
        value = num * TIME_UNITS[unit]
        if not math.isfinite(value):
            raise self.fail(w, "the duration is not finite")
        return value

    def condition(self, kind: StepKind) -> tuple[Termination, _Word]:
        w = self.peek()
        operator: Literal[">", "<"] | None = None
        if w is not None and w.text[:1] in "<>":
            operator = w.text[0]  # type: ignore[assignment]
            rest = w.text[1:].lstrip("=")
            if rest:  # ">4.2V": split the operator off this word
                self.words[self.pos] = _Word(rest, w.index, w.column + len(w.text) - len(rest))
            else:
                self.pos += 1
        start = self.peek()
        num, unit, wu = self.quantity("a condition: a voltage (e.g. 4.2 V) or a current "
                                      "(e.g. C/50, 1 A/m2)")
        if start is not None and w is not None and start.index == w.index:
            start = w  # report the operator's word as written
        if unit in VOLTAGE_UNITS:
            term = Termination("voltage", num * VOLTAGE_UNITS[unit], "V", operator)
        elif unit in CURRENT_UNITS:
            if operator is not None:
                raise self.fail(w, "an operator ('>' / '<') applies to voltage conditions "
                                   "only; a current condition means |I| <= value")
            canon, factor = CURRENT_UNITS[unit]
            term = Termination("current", num * factor, canon)  # type: ignore[arg-type]
        else:
            raise self.fail(wu, self._bad_unit(
                unit, f"a voltage (V, mV) or current ({_CURRENT_HELP}) unit",
                {**VOLTAGE_UNITS, **CURRENT_UNITS}))
        problem = termination_problem(kind, term)
        if problem:
            raise self.fail(start, problem)
        return term, start  # type: ignore[return-value]

    @staticmethod
    def _bad_unit(unit: str, expected: str, known: Iterable[str]) -> str:
        if unit in UNSUPPORTED_UNITS:
            return (f"{UNSUPPORTED_UNITS[unit]} ({unit}) is not an input of this model; "
                    f"expected {expected}")
        close = difflib.get_close_matches(unit, list(known), n=1, cutoff=0.6)
        return f"unknown unit {unit!r}; expected {expected}" + (
            f" (did you mean {close[0]!r}?)" if close else "")


def _did_you_mean(word: _Word | None, options: Iterable[str]) -> str:
    if word is None:
        return ""
    shown = {o.lower(): o for o in options}
    close = difflib.get_close_matches(word.text.lower(), list(shown), n=1, cutoff=0.7)
    return f" (did you mean {shown[close[0]]!r}?)" if close else ""


def parse_step(text: str) -> ExperimentStep:
    """Parse one step, e.g. ``"Charge at 3C until 4.2 V"``; :class:`ExperimentSyntaxError`
    (a ``ValueError``) naming the offending word if it is malformed. The values keep
    their units (see :meth:`ExperimentStep.resolve`)."""
    if not isinstance(text, str):
        raise ValueError(f"an experiment step must be a string, got {type(text).__name__}")
    if len(text) > 500:
        raise ValueError(f"experiment step {text[:40]!r}... is {len(text)} characters "
                         f"long; at most 500")
    return _Parser(text).step()


def parse_experiment(steps: Iterable[str | ExperimentStep]) -> tuple[ExperimentStep, ...]:
    """Parse every step (strings; :class:`ExperimentStep` are kept); at least one."""
    if isinstance(steps, str):
        steps = [steps]
    out = tuple(s if isinstance(s, ExperimentStep) else parse_step(s) for s in steps)
    if not out:
        raise ValueError("an experiment needs at least one step")
    return out


__all__ = [
    "CURRENT_UNITS",
    "DEFAULT_DURATION_CAPACITIES",
    "DEFAULT_DURATION_HOLD_REST",
    "TIME_UNITS",
    "VOLTAGE_UNITS",
    "ExperimentStep",
    "ExperimentSyntaxError",
    "Termination",
    "parse_experiment",
    "parse_step",
]
