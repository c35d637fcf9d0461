"""The optional particle diffusivity and rate-constant factors of a parameter file:
absent -> None, saved only when set, exact round trip, validation naming the key."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lionmpc.models.p2d import P2DParameters
from lionmpc.params import (
    Expression,
    ParameterFileError,
    ParameterSet,
    Table1D,
    dumps_parameter_set,
    load_parameter_set,
    parse_parameter_set,
    resolve,
    save_parameter_set,
)
from lionmpc.params.functions import FACTOR_FIELDS
from lionmpc.params.schema import P2D_OPTIONAL_FUNCTIONS, key

PAPER_TEXT = resolve("paper").read_text()
DS_N = "Negative particle diffusivity factor"
K_P = "Positive electrode reaction rate constant factor"


def _load(**extra) -> ParameterSet:
    doc = json.loads(PAPER_TEXT)
    doc["Parameters"].update(extra)
    return parse_parameter_set(json.dumps(doc), "cell.json")


def test_keys_are_the_optional_fields() -> None:
    assert set(P2D_OPTIONAL_FUNCTIONS) == set(FACTOR_FIELDS)
    assert all(unit == "" for _, unit in P2D_OPTIONAL_FUNCTIONS.values())  # dimensionless


def test_absent_factors_are_none_and_are_not_saved() -> None:
    p = load_parameter_set("paper").params
    assert all(getattr(p.functions, f) is None for f in FACTOR_FIELDS)
    assert p.functions.factors == {}
    text = dumps_parameter_set(load_parameter_set("paper"))
    assert text == PAPER_TEXT and "factor\"" not in text.replace("thermodynamic factor", "")


def test_round_trip_with_an_expression_and_a_table(tmp_path: Path) -> None:
    base = P2DParameters()
    th = np.linspace(0.0, 1.0, 21)
    fn = dataclasses.replace(
        base.functions,
        Ds_n_factor=Expression("exp(-3*theta) + 0.2", ("theta", "T")),
        k_p_factor=Table1D(tuple(th), tuple(0.5 + th**2), ("theta", "T")),
    )
    p = base.replace(functions=fn)
    path = save_parameter_set(p, tmp_path / "cell.json", title="factors")
    doc = json.loads(path.read_text())["Parameters"]
    assert doc[DS_N] == "exp(-3*theta) + 0.2"
    assert doc[K_P]["y"] == list(0.5 + th**2)
    assert "Positive particle diffusivity factor" not in doc  # only the ones set
    q = load_parameter_set(path)
    assert q == ParameterSet("P2D", p, title="factors")
    assert dumps_parameter_set(q) == path.read_text()


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(1e-3, 1e3, allow_nan=False), min_size=4, max_size=40),
       st.sampled_from(FACTOR_FIELDS))
def test_round_trip_of_random_tables(y, field) -> None:
    """File form only (checks off: a B-spline through random positive values may dip
    below zero between them, which the checks reject, tested below)."""
    x = tuple(np.linspace(0.0, 1.0, len(y)).tolist())
    base = P2DParameters()
    p = base.replace(functions=dataclasses.replace(
        base.functions, **{field: Table1D(x, tuple(y), ("theta", "T"))}))
    text = dumps_parameter_set(ParameterSet("P2D", p))
    q = parse_parameter_set(text, check=False)
    assert q.params == p
    assert getattr(q.params.functions, field).y == tuple(y)  # bit-exact
    assert dumps_parameter_set(q) == text


def test_a_dimensionless_key_may_be_written_with_dash_unit() -> None:
    p = _load(**{f"{DS_N} [-]": "1"}).params
    assert p.functions.Ds_n_factor == Expression("1", ("theta", "T"))


@pytest.mark.parametrize(("extra", "match"), [
    # not positive somewhere on [0, 1]
    ({DS_N: "theta - 0.5"}, rf"'{DS_N}' must be finite and > 0 for theta in \[0, 1\] at "
                            r"T = 298.15 K, got -0.5 at theta = 0"),
    # not finite at theta = 0
    ({K_P: "1/theta"}, rf"'{K_P}' must be finite and > 0 .* got inf at theta = 0"),
    # a table whose linear extrapolation goes negative inside [0, 1]
    ({K_P: {"x": [0.2, 0.5, 0.7, 1.0], "y": [0.1, 1.0, 1.0, 1.0]}},
     rf"'{K_P}' must be finite and > 0 .* got -1.085 at theta = 0"),
    # grammar, variables
    ({DS_N: "exp(-3*theta"}, rf"'{DS_N}': "),
    ({DS_N: "c + 1"}, rf"'{DS_N}': .*c"),
    ({DS_N: 1.0}, rf"'{DS_N}': a function must be an expression string or a table"),
    # unit, repetition
    ({f"{DS_N} [m2.s-1]": "1"}, rf"'{DS_N} \[m2.s-1\]': unit \[m2.s-1\] is not the "
                                r"expected none \(dimensionless\)"),
    ({DS_N: "1", f"{DS_N} [-]": "1"}, rf"'{DS_N} \[-\]' gives '{DS_N}' a second time"),
])
def test_errors_name_the_file_and_the_key(extra, match) -> None:
    with pytest.raises(ParameterFileError, match=r"^cell\.json: .*" + match):
        _load(**extra)


def test_p2dfunctions_type_errors_name_the_field() -> None:
    fn = P2DParameters().functions
    with pytest.raises(TypeError, match=r"P2DFunctions.k_n_factor must be an Expression or "
                                        r"a Table1D \(or None\), got float"):
        dataclasses.replace(fn, k_n_factor=1.0)
    with pytest.raises(ValueError, match=r"P2DFunctions.Ds_p_factor must be a function of "
                                         r"\(theta, T\)"):
        dataclasses.replace(fn, Ds_p_factor=Expression("c", ("c", "T")))


def test_factors_may_depend_on_temperature() -> None:
    """A factor of (theta, T) is checked at the set's temperature: an Arrhenius-like
    factor that is positive at 298 K loads; one that is negative there does not."""
    ok = _load(**{K_P: "exp(-1000*(1/T - 1/298.15)) * (0.5 + theta)"}).params
    assert ok.functions.k_p_factor(0.5, 298.15) == pytest.approx(1.0)
    with pytest.raises(ParameterFileError, match=rf"'{K_P}' must be finite and > 0"):
        _load(**{K_P: "T - 300"})


def test_keys_are_listed_in_the_schema() -> None:
    assert key(*P2D_OPTIONAL_FUNCTIONS["Ds_n_factor"]) == DS_N
    assert key(*P2D_OPTIONAL_FUNCTIONS["k_p_factor"]) == K_P
