"""The experiment step parser: PyBaMM's grammar, errors that point at the word.

Independent values: the expected numbers are written out by hand from the strings
(and, where PyBaMM is installed, taken from ``pybamm.step.string``); the hypothesis
round trip builds each string from numbers it chose and checks the parser returns them.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lionmpc.models.p2d import P2DParameters
from lionmpc.models.p2d.simulate.experiment import (
    ExperimentStep,
    ExperimentSyntaxError,
    Termination,
    parse_experiment,
    parse_step,
)

V, I_ = "voltage", "current"
#: (text, kind, value, unit, duration [s], terminations as (kind, value, unit, operator))
VALID = [
    ("Charge at 3C until 4.2 V", "current", 3.0, "C", None, [(V, 4.2, "V", None)]),
    ("Charge at 30 A/m2 for 10 minutes", "current", 30.0, "A/m2", 600.0, []),
    ("Charge at 30 A.m-2 for 10 min", "current", 30.0, "A/m2", 600.0, []),
    ("Charge at 2 mA/cm2 for 10 m", "current", 20.0, "A/m2", 600.0, []),
    ("Discharge at 1C until 2.8 V", "current", -1.0, "C", None, [(V, 2.8, "V", None)]),
    ("Discharge at 2 A until 3.0 V", "current", -2.0, "A", None, [(V, 3.0, "V", None)]),
    ("Discharge at 200mA for 45 minutes", "current", -0.2, "A", 2700.0, []),
    ("Hold at 4.2 V until C/50", "voltage", 4.2, "V", None, [(I_, 0.02, "C", None)]),
    ("Hold at 4.2 V until 1 A/m2", "voltage", 4.2, "V", None, [(I_, 1.0, "A/m2", None)]),
    ("Hold at 4100 mV until 50mA", "voltage", 4.1, "V", None, [(I_, 0.05, "A", None)]),
    ("Rest for 10 minutes", "rest", 0.0, None, 600.0, []),
    ("Rest for 1 hour", "rest", 0.0, None, 3600.0, []),
    ("Rest for 30 s", "rest", 0.0, None, 30.0, []),
    ("Rest for 2 hours", "rest", 0.0, None, 7200.0, []),
    ("Rest for 1.5 h", "rest", 0.0, None, 5400.0, []),
    ("Rest for 90 seconds", "rest", 0.0, None, 90.0, []),
    ("Rest until > 3.9 V", "rest", 0.0, None, None, [(V, 3.9, "V", ">")]),
    ("Rest for 1 hour or until <3.5V", "rest", 0.0, None, 3600.0, [(V, 3.5, "V", "<")]),
    ("Charge at 1C for 1 hour or until 4.2 V", "current", 1.0, "C", 3600.0,
     [(V, 4.2, "V", None)]),
    ("Discharge at C/3 for 2 hours or until 2.5 V", "current", -1 / 3, "C", 7200.0,
     [(V, 2.5, "V", None)]),
    ("Charge at 0.5C until 4.2V", "current", 0.5, "C", None, [(V, 4.2, "V", None)]),
    ("Charge at 0.5 C until 4.2V", "current", 0.5, "C", None, [(V, 4.2, "V", None)]),
    ("Charge at C/2 for 1e3 s", "current", 0.5, "C", 1000.0, []),
    ("charge AT 1c until 4.1 V".replace("1c", "1C"), "current", 1.0, "C", None,
     [(V, 4.1, "V", None)]),  # keywords are case-insensitive
    ("Charge at 1C until 4.1 V or for 30 minutes", "current", 1.0, "C", 1800.0,
     [(V, 4.1, "V", None)]),
    ("Hold at 4.2 V for 2 h or until C/20 or 0.1 A/m2", "voltage", 4.2, "V", 7200.0,
     [(I_, 0.05, "C", None), (I_, 0.1, "A/m2", None)]),
    ("  Rest   for  5   minutes ", "rest", 0.0, None, 300.0, []),
]


@pytest.mark.parametrize(("text", "kind", "value", "unit", "duration", "terms"), VALID,
                         ids=[v[0] for v in VALID])
def test_valid_steps_parse_to_the_written_numbers(text, kind, value, unit, duration, terms):
    s = parse_step(text)
    assert (s.kind, s.unit, s.text) == (kind, unit, text)
    assert s.value == pytest.approx(value, rel=1e-15)
    assert s.duration_s == (None if duration is None else pytest.approx(duration, rel=1e-15))
    got = [(t.kind, t.value, t.unit, t.operator) for t in s.terminations]
    assert len(got) == len(terms)
    for (k, v, u, o), (k2, v2, u2, o2) in zip(got, terms, strict=True):
        assert (k, u, o) == (k2, u2, o2)
        assert v == pytest.approx(v2, rel=1e-15)


#: (text, 1-based word index pointed at, the word, text the message must contain)
INVALID = [
    ("Charge at 3C untill 4.2 V", 4, "untill", "did you mean 'until'"),
    ("Chrage at 1C for 1 h", 1, "Chrage", "did you mean 'Charge'"),
    ("Charge 3C for 1 h", 2, "3C", "expected 'at'"),
    ("Charge at 3C", 4, "", "expected 'for DURATION' or 'until CONDITION'"),
    ("Charge at 4.2 V until 1 A", 4, "V", "write 'Hold at 4.2 V'"),
    ("Hold at 1C until 4.2 V", 3, "1C", "needs a voltage"),
    ("Hold at 4.2 V until 4.1 V", 6, "4.1", "can never end a Hold step"),
    ("Charge at 1C until C/50", 5, "C/50", "can never end a constant-current step"),
    ("Rest until 3.9 V", 3, "3.9", "'until > 3.9 V' or 'until < 3.9 V'"),
    ("Rest until C/50", 3, "C/50", "can never end a Rest step"),
    ("Rest until > C/50", 3, ">", "applies to voltage conditions only"),
    ("Charge at 1 for 10 minutes", 4, "for", "expected the unit of 1"),
    ("Charge at 1W for 1 h", 3, "1W", "power (W) is not an input"),
    ("Hold at 2 Ohm for 1 h", 4, "Ohm", "resistance (Ohm) is not an input"),
    ("Charge at 1C for 10 minuts", 6, "minuts", "did you mean 'minutes'"),
    ("Charge at 1C for 10 V", 6, "V", "expected a time unit"),
    ("Charge at 1C for 10 minutes at 25oC", 7, "at", "temperature is not supported"),
    ("Charge at 1C for 1 hour (1 minute period)", 7, "(1", "period is not supported"),
    ("Charge at -1C for 1 h", 3, "-1C", "the direction is the word"),
    ("Charge at 0C for 1 h", 3, "0C", "must be > 0"),
    ("Hold at 0 V for 1 h", 3, "0", "must be > 0"),
    ("Rest for 0 s", 3, "0", "must be > 0"),
    ("Charge at 1e999C for 1 h", 3, "1e999C", "not finite"),
    ("Rest for 1e400 h", 3, "1e400", "not finite"),
    ("Charge at C/0 for 1 h", 3, "C/0", "divisor must be a finite number > 0"),
    ("Charge at nan C for 1 h", 3, "nan", "expected a current"),
    ("Charge at 1C for 1 h for 2 h", 7, "for", "a second duration"),
    ("Charge at 1C until 4.2 V or", 8, "", "expected a condition"),
    ("Charge at 1C for 1 h or 2 h", 8, "2", "expected 'for' or 'until' after 'or'"),
    ("Run US06", 1, "Run", "--profile"),
    ("", 1, "", "empty step"),
    ("Charge at 1C until 4.2 volts", 6, "volts", "unknown unit 'volts'"),
    ("Discharge at 1 c until 2.8 V", 4, "c", "unknown unit 'c'"),
    ("Charge at 1C for 1 h 5", 7, "5", "expected 'or', 'for' or 'until'"),
]


@pytest.mark.parametrize(("text", "index", "word", "fragment"), INVALID,
                         ids=[v[0] or "<empty>" for v in INVALID])
def test_malformed_steps_point_at_the_word(text, index, word, fragment):
    with pytest.raises(ExperimentSyntaxError) as info:
        parse_step(text)
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.word_index, err.word) == (index, word)
    msg = str(err)
    assert "\n" not in msg  # one line (the CLI prints it as is)
    assert repr(text) in msg
    assert fragment in msg
    if word:
        assert f"at word {index} {word!r}" in msg
        # the caret sits under the word
        line, caret = err.caret().split("\n")
        assert line == text and text[caret.index("^"):].startswith(word)
    else:
        assert "at the end" in msg


def test_parse_experiment_and_step_objects():
    steps = parse_experiment(["Rest for 1 s", ExperimentStep("rest", 0.0, None, 2.0)])
    assert [s.duration_s for s in steps] == [1.0, 2.0]
    with pytest.raises(ValueError, match="at least one step"):
        parse_experiment([])
    with pytest.raises(ValueError, match="must be a string"):
        parse_step(42)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="needs a duration or a termination"):
        ExperimentStep("current", 1.0, "C")
    with pytest.raises(ValueError, match="can never end a constant-current step"):
        ExperimentStep("current", 1.0, "C", 10.0, (Termination("current", 1.0, "C"),))
    with pytest.raises(ValueError, match="finite"):
        ExperimentStep("current", math.nan, "A/m2", 10.0)
    with pytest.raises(ValueError, match="operator"):
        Termination("current", 1.0, "A", ">")
    step = parse_step("Charge at 1C for 1 s")
    with pytest.raises(AttributeError):
        step.value = 2.0  # type: ignore[misc]  # frozen


def test_resolve_to_the_cells_units():
    per_area = SimpleNamespace(one_c_current=20.0)
    s = parse_step("Discharge at C/2 for 10 s").resolve(per_area)
    assert (s.value, s.unit) == (-10.0, "A/m2")
    h = parse_step("Hold at 4.2 V until C/50").resolve(per_area)
    assert (h.value, h.terminations[0].value, h.terminations[0].unit) == (4.2, 0.4, "A/m2")
    # a current in A: divided by area x electrode pairs (0.05 m2 x 4 = 0.2 m2)
    paper = P2DParameters()
    cell = paper.replace(electrode_area=0.05, n_electrode_pairs=4)
    assert parse_step("Charge at 3 A for 1 s").resolve(cell).value == pytest.approx(15.0)
    assert parse_step("Hold at 4 V until 100 mA").resolve(cell).terminations[0].value \
        == pytest.approx(0.5)
    assert parse_step("Charge at 1C for 1 s").resolve(cell).value == paper.one_c_current
    for params in (per_area, paper):  # the paper's cell is described per m^2
        with pytest.raises(ValueError, match=r"'Charge at 3 A for 1 s'.*A/m2 or as a C-rate"):
            parse_step("Charge at 3 A for 1 s").resolve(params)
    # default durations (PyBaMM's rules): twice the capacity time for a current step
    assert parse_step("Charge at 2C until 4.2 V").duration_limit(per_area) == (3600.0, True)
    assert parse_step("Charge at 5 A/m2 until 4.2 V").duration_limit(per_area) \
        == (4 * 2 * 3600.0, True)
    assert parse_step("Hold at 4.2 V until C/50").duration_limit(per_area) == (86400.0, True)
    assert parse_step("Rest for 3 s").duration_limit(per_area) == (3.0, False)


# ----- hypothesis -------------------------------------------------------------------------
_TIME = {"s": 1.0, "seconds": 1.0, "sec": 1.0, "min": 60.0, "minutes": 60.0, "m": 60.0,
         "minute": 60.0, "h": 3600.0, "hours": 3600.0, "hour": 3600.0, "hr": 3600.0}
_CUR = {"A": ("A", 1.0), "mA": ("A", 1e-3), "A/m2": ("A/m2", 1.0), "A.m-2": ("A/m2", 1.0),
        "C": ("C", 1.0)}
_VOLT = {"V": 1.0, "mV": 1e-3}
numbers = st.floats(min_value=1e-3, max_value=1e4, allow_nan=False)


def _num(x: float, style: int) -> str:
    return repr(x) if style == 0 else f"{x:.6e}" if style == 1 else f"{x:g}"


@st.composite
def step_strings(draw):
    """A valid step string and the numbers it must parse to."""
    glue = draw(st.sampled_from(["", " "]))
    style = draw(st.integers(0, 2))
    kind = draw(st.sampled_from(["Charge", "Discharge", "Hold", "Rest"]))
    text, expect = kind, {}
    x = draw(numbers)
    xs = _num(x, style)
    x = float(xs)
    if kind in ("Charge", "Discharge"):
        if draw(st.booleans()):
            u = draw(st.sampled_from(sorted(_CUR)))
            text += f" at {xs}{glue}{u}"
            unit, f = _CUR[u]
        else:  # "C/x"
            text += f" at C/{xs}"
            unit, f, x = "C", 1.0, 1.0 / x
        expect.update(kind="current", value=(x if kind == "Charge" else -x) * f, unit=unit)
    elif kind == "Hold":
        u = draw(st.sampled_from(sorted(_VOLT)))
        text += f" at {xs}{glue}{u}"
        expect.update(kind="voltage", value=x * _VOLT[u], unit="V")
    else:
        expect.update(kind="rest", value=0.0, unit=None)
    clauses = []
    dur = None
    if kind in ("Rest", "Hold") or draw(st.booleans()):
        d = float(_num(draw(numbers), style))
        tu = draw(st.sampled_from(sorted(_TIME)))
        clauses.append(f"for {_num(d, style)}{glue}{tu}")
        dur = d * _TIME[tu]
    terms = []
    if kind in ("Charge", "Discharge") or (kind == "Hold" and draw(st.booleans())):
        y = float(_num(draw(numbers), style))
        if kind == "Hold":
            u = draw(st.sampled_from(sorted(_CUR)))
            clauses.append(f"until {_num(y, style)}{glue}{u}")
            terms.append(("current", y * _CUR[u][1], _CUR[u][0], None))
        else:
            u = draw(st.sampled_from(sorted(_VOLT)))
            op = draw(st.sampled_from(["", "> ", "<", "< "]))
            clauses.append(f"until {op}{_num(y, style)}{glue}{u}")
            terms.append(("voltage", y * _VOLT[u], "V", op.strip() or None))
    if not clauses:
        d = float(_num(draw(numbers), style))
        clauses.append(f"for {_num(d, style)} s")
        dur = d
    if len(clauses) == 2 and draw(st.booleans()):
        clauses.reverse()
    text += " " + draw(st.sampled_from([" ", " or "])).join(clauses)
    expect.update(duration=dur, terms=terms)
    return text, expect


@settings(max_examples=400, deadline=None)
@given(step_strings())
def test_generated_steps_round_trip_to_the_same_numbers(case):
    text, e = case
    s = parse_step(text)
    assert (s.kind, s.unit) == (e["kind"], e["unit"])
    assert s.value == pytest.approx(e["value"], rel=1e-12)
    if e["duration"] is None:
        assert s.duration_s is None
    else:
        assert s.duration_s == pytest.approx(e["duration"], rel=1e-12)
    got = [(t.kind, t.value, t.unit, t.operator) for t in s.terminations]
    assert [(k, u, o) for k, _, u, o in got] == [(k, u, o) for k, _, u, o in e["terms"]]
    for (_, v, _, _), (_, v2, _, _) in zip(got, e["terms"], strict=True):
        assert v == pytest.approx(v2, rel=1e-12)


_VOCAB = ["Charge", "Discharge", "Hold", "Rest", "at", "for", "until", "or", "1C", "C/2",
          "C/", "3", "4.2", "V", "mV", "A", "A/m2", "s", "minutes", "h", ">", "<", "-1",
          "0", "1e999", "(1", "period)", "25oC", "W", "Run", "nan", "inf", ".", "e5"]


@settings(max_examples=500, deadline=None)
@given(st.one_of(st.text(max_size=60),
                 st.lists(st.sampled_from(_VOCAB), max_size=10).map(" ".join)))
def test_garbage_raises_only_value_errors(text):
    try:
        step = parse_step(text)
    except ExperimentSyntaxError as err:
        assert 1 <= err.word_index <= len(text.split()) + 1
        assert "\n" not in str(err)
        return
    except ValueError:  # e.g. an over-long step
        return
    # what parses is a valid step: positive finite numbers and a way to end
    assert isinstance(step, ExperimentStep)
    assert step.duration_s is not None or step.terminations
    assert math.isfinite(step.value)


# ----- PyBaMM's own parse ---------------------------------------------------------------
PYBAMM_CASES = [
    "Charge at 3C until 4.2 V", "Discharge at 1C until 2.8 V", "Discharge at 2 A until 3.0 V",
    "Hold at 4.2 V until C/50", "Hold at 4.1 V until 50mA", "Rest for 10 minutes",
    "Rest for 1 hour", "Charge at 0.5C for 45 minutes", "Discharge at C/3 for 2 hours or "
    "until 2.5 V", "Charge at 200mA for 45 minutes", "Rest for 30 s",
]


@pytest.mark.pybamm
@pytest.mark.parametrize("text", PYBAMM_CASES)
def test_parse_equals_pybamms(text):
    pybamm = pytest.importorskip("pybamm")
    ref = pybamm.step.string(text)
    ours = parse_step(text)
    kind = type(ref).__name__
    # PyBaMM's currents are positive on discharge, ours on charge
    if kind == "CRate":
        assert ours.unit == "C" and ours.value == pytest.approx(-float(ref.value), rel=1e-12)
    elif kind == "Current":
        assert ours.unit == "A" and ours.value == pytest.approx(-float(ref.value), rel=1e-12)
    elif kind == "Voltage":
        assert ours.kind == "voltage" and ours.value == pytest.approx(float(ref.value))
    else:
        assert kind == "Rest" and ours.kind == "rest"
    if ours.duration_s is not None:
        assert ours.duration_s == pytest.approx(float(ref.duration), rel=1e-12)
    names = {"VoltageTermination": ("voltage", "V"), "CurrentTermination": ("current", "A"),
             "CRateTermination": ("current", "C")}
    refs = [(names[type(t).__name__], float(t.value)) for t in ref.termination]
    assert [((t.kind, t.unit), t.value) for t in ours.terminations] == [
        (k, pytest.approx(v, rel=1e-12)) for k, v in refs]


def _plain(x: float) -> str:
    """A number PyBaMM's unit splitter reads (no exponent: it strips only digits,
    '.', '-', 'e', 'E' and spaces before the unit)."""
    return f"{x:.6f}".rstrip("0").rstrip(".")


@st.composite
def pybamm_strings(draw):
    """Steps inside the grammar both parsers share (PyBaMM: 'for' before 'until', one
    'until', capitalized keywords, its units)."""
    glue = draw(st.sampled_from(["", " "]))
    num = st.floats(0.01, 1000.0).map(_plain).filter(lambda s: float(s) > 0)
    kind = draw(st.sampled_from(["Charge", "Discharge", "Hold", "Rest"]))
    if kind == "Rest":
        text = "Rest"
    elif kind == "Hold":
        text = f"Hold at {draw(num)}{glue}{draw(st.sampled_from(['V', 'mV']))}"
    elif draw(st.booleans()):
        text = f"{kind} at C/{draw(num)}"
    else:
        text = f"{kind} at {draw(num)}{glue}{draw(st.sampled_from(['C', 'A', 'mA']))}"
    parts = []
    if kind == "Rest" or draw(st.booleans()):
        unit = draw(st.sampled_from(["s", "seconds", "minutes", "min", "hours", "hour", "h"]))
        parts.append(f"for {draw(num)}{glue}{unit}")
    if kind in ("Charge", "Discharge") and (not parts or draw(st.booleans())):
        parts.append(f"until {draw(num)}{glue}{draw(st.sampled_from(['V', 'mV']))}")
    elif kind == "Hold" and (not parts or draw(st.booleans())):
        if draw(st.booleans()):
            parts.append(f"until C/{draw(num)}")
        else:
            parts.append(f"until {draw(num)}{glue}{draw(st.sampled_from(['A', 'mA']))}")
    return f"{text} {' or '.join(parts)}"


@pytest.mark.pybamm
@settings(max_examples=300, deadline=None)
@given(pybamm_strings())
def test_generated_steps_parse_as_pybamm_parses_them(text):
    pytest.importorskip("pybamm")
    test_parse_equals_pybamms(text)
