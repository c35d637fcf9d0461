"""Parameter files: round trips, validation errors naming file and key, malformed input."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from lionmpc.models.p2d import P2DParameters
from lionmpc.models.p2d.parameters import PARAMETER_RANGES
from lionmpc.models.thinfilm import ThinFilmParameters
from lionmpc.params import (
    Expression,
    P2DFunctions,
    ParameterFileError,
    ParameterSet,
    Table1D,
    dumps_parameter_set,
    load_p2d,
    load_parameter_set,
    parse_parameter_set,
    resolve,
    save_parameter_set,
)
from lionmpc.params.schema import P2D_FUNCTIONS, P2D_NUMBERS, key

PAPER_TEXT = resolve("paper").read_text()


def _doc() -> dict:
    return json.loads(PAPER_TEXT)


def _load(doc: dict, check: bool = True):
    return parse_parameter_set(json.dumps(doc), "cell.json", check=check)


def _with(**changes) -> dict:
    doc = _doc()
    for k, v in changes.items():
        if v is None:
            del doc["Parameters"][k]
        else:
            doc["Parameters"][k] = v
    return doc


# ----- round trips ---------------------------------------------------------------------------
def test_shipped_files_are_what_saving_writes() -> None:
    for name in ("paper", "paper-controller", "thinfilm"):
        assert dumps_parameter_set(load_parameter_set(name)) == resolve(name).read_text()


def test_save_load_round_trip_with_tables(tmp_path: Path) -> None:
    base = P2DParameters()
    th = np.linspace(0.0, 1.0, 30)
    f = dataclasses.replace(base.functions, U_p=Table1D(
        tuple(th), tuple(base.functions.U_p(th, 298.15)), ("theta", "T")))
    p = base.replace(functions=f, Ds_p=2.345678901234567e-14)
    path = save_parameter_set(p, tmp_path / "cell.json", title="mine")
    q = load_parameter_set(path)
    assert q == ParameterSet("P2D", p, title="mine")
    assert dumps_parameter_set(q) == path.read_text()


_numbers = {f: st.floats(lo, hi, exclude_min=lo_open, exclude_max=hi_open,
                         allow_nan=False, allow_infinity=False)
            for f, (lo, hi, lo_open, hi_open, _) in PARAMETER_RANGES.items()}
_numbers["n_electrode_pairs"] = st.integers(1, 10_000)
for _f in ("electrode_area", "nominal_capacity"):  # optional: absent (None) or a number
    _numbers[_f] = st.none() | _numbers[_f]


def _expr_texts(variables: tuple[str, ...]) -> st.SearchStrategy[str]:
    """Random grammar-valid expression texts over ``variables`` (and x)."""
    from lionmpc.params.expressions import FUNCTIONS, format_tree

    leaves = (st.floats(0.0, 1e6, allow_nan=False).map(lambda v: ("num", v))
              | st.sampled_from((*variables, "x")).map(lambda v: ("var", v)))
    trees = st.recursive(leaves, lambda ch: (
        st.tuples(st.just("neg"), ch)
        | st.tuples(st.just("bin"), st.sampled_from(("+", "-", "*", "/", "**")), ch, ch)
        | st.tuples(st.just("call"), st.sampled_from(sorted(FUNCTIONS)), ch)), max_leaves=8)
    return trees.map(format_tree)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.fixed_dictionaries(_numbers),
       st.lists(_expr_texts(("theta", "T")), min_size=2, max_size=2),
       st.lists(_expr_texts(("c", "T")), min_size=3, max_size=3))
def test_round_trip_of_random_values_and_expressions(nums, th_texts, c_texts) -> None:
    """Any in-range numbers and grammar-valid expressions survive file -> set -> file
    exactly (the function checks are off: random functions are not physical)."""
    nums = dict(nums)
    for r in "pn":  # keep the cross-checks satisfied
        nums[f"epsf_{r}"] = nums[f"epsf_{r}"] * (1 - nums[f"eps_{r}"]) * 0.99
        nums[f"cs0_{r}"] = nums[f"cs_max_{r}"] * min(max(nums[f"cs0_{r}"] / 5e5, 1e-6), 0.999)
    nums["v_min"], nums["v_max"] = sorted((nums["v_min"], nums["v_max"]))
    assume(nums["v_min"] < nums["v_max"])
    funs = {n: Expression(t, ("theta", "T")) for n, t in zip(("U_p", "U_n"), th_texts,
                                                               strict=True)}
    funs.update({n: Expression(t, ("c", "T")) for n, t in zip(("D_e", "kappa_e", "tdf"),
                                                               c_texts, strict=True)})
    try:
        p = P2DParameters(**nums, functions=P2DFunctions(**funs))
    except ValueError:
        assume(False)  # e.g. eps + epsf rounded up to 1
    text = dumps_parameter_set(ParameterSet("P2D", p))
    q = parse_parameter_set(text, check=False)
    assert q.params == p
    assert dumps_parameter_set(q) == text
    assert all(getattr(q.params, f) == getattr(p, f) for f in nums)  # bit-exact numbers


# ----- validation errors --------------------------------------------------------------------
_TH = np.linspace(0.4, 0.9, 30)
#: the paper's U_p tabulated on [0.4, 0.9]: short of its window [0.36, 0.98]
_UP_TABLE = {"x": list(_TH), "y": list(P2DParameters().U_p(_TH))}


@pytest.mark.parametrize(("change", "match"), [
    ({"Positive electrode thickness [m]": None, "Positive electrode thickness [um]": 41.6},
     r"'Positive electrode thickness \[um\]': unit \[um\] is not the expected \[m\]"),
    ({"Positive particle radius [m]": None, "Positive particle radios [m]": 1e-5},
     r"unknown parameter 'Positive particle radios \[m\]'; did you mean 'Positive particle "
     r"radius \[m\]'"),
    ({"Separator porosity": None}, r"missing parameter\(s\): 'Separator porosity'"),
    ({"Separator porosity": True}, "'Separator porosity' must be a number, got true"),
    ({"Separator porosity": "0.4"}, "'Separator porosity' must be a number"),
    ({"Separator porosity": 1.2}, r"'Separator porosity' must be in \(0, 1\), got 1.2"),
    ({"Temperature [K]": 400}, r"'Temperature \[K\]' must be in \[233.15, 353.15\] K"),
    ({"Positive electrode filler volume fraction": 0.75},
     r"'Positive electrode porosity' \+ 'Positive electrode filler volume fraction' must be "
     r"< 1 \(no room left for active material\), got 1.05"),
    ({"Separator porosity [-]": 0.5}, r"'Separator porosity \[-\]' gives 'Separator "
                                      "porosity' a second time"),
    ({"Charged-state concentration in positive electrode [mol.m-3]": 6e4},
     r"'Charged-state concentration in positive electrode \[mol.m-3\]' must be in \(0, "
     "51830\\)"),
    ({"Positive electrode OCP [V]": "4 + 0.1 * theta"},
     r"'Positive electrode OCP \[V\]' must decrease strictly in theta over the "
     "stoichiometry window"),
    ({"Negative electrode OCP [V]": _doc()["Parameters"]["Negative electrode OCP [V]"]
      + " + 0.002 * sin(300 * theta)"},
     r"'Negative electrode OCP \[V\]' must decrease strictly"),
    ({"Electrolyte conductivity [S.m-1]": "1 - c / 1000"},
     r"'Electrolyte conductivity \[S.m-1\]' must be finite and > 0 .* got -0.00392 at c = 1003.92"),
    ({"Electrolyte diffusivity [m2.s-1]": "1e-10 * exp(c) ** 3"},
     r"'Electrolyte diffusivity \[m2.s-1\]' must be finite"),
    ({"Electrolyte diffusivity [m2.s-1]": "1e-10 * open(c)"},
     r"'Electrolyte diffusivity \[m2.s-1\]': open at column 9 is not an allowed function"),
    ({"Positive electrode OCP [V]": "4.2 - c"},
     r"'Positive electrode OCP \[V\]': unknown name 'c'"),
    ({"Positive electrode OCP [V]": {"x": [0, 1], "y": [1, 0]}},
     r"'Positive electrode OCP \[V\]': a table needs 4"),
    ({"Positive electrode OCP [V]": {"x": [0, 1, 2, 3], "z": [1, 0]}},
     "a table must have keys x, y"),
    ({"Positive electrode OCP [V]": 4.2}, "must be an expression string or a table"),
    ({"Positive electrode OCP [V]": _UP_TABLE},
     r"'Positive electrode OCP \[V\]': the table covers theta in \[0.4, 0.9\], not the "
     r"whole stoichiometry window \[0.35\d+, 0.9"),
    ({"Open-circuit voltage at SOC 0 % [V]": 1.6},
     "the OCPs do not give a stoichiometry window"),
])
def test_errors_name_the_file_and_the_key(change, match) -> None:
    with pytest.raises(ParameterFileError, match=match) as err:
        _load(_with(**change))
    msg = str(err.value)
    assert msg.startswith("cell.json: ") and "\n" not in msg


@pytest.mark.parametrize(("text", "match"), [
    ("", "not valid JSON: Expecting value at line 1 column 1"),
    ("{\"Header\": ", "not valid JSON"),
    ("[1, 2]", "must hold a JSON object, got list"),
    ("{\"Header\": {}, \"Parameters\": {}, \"x\": 1}", "exactly the members Header and"),
    ("{\"Header\": {\"lionmpc\": 2, \"Kind\": \"P2D\"}, \"Parameters\": {}}",
     "format version 1, got 2"),
    ("{\"Header\": {\"lionmpc\": 1, \"Kind\": \"SPM\"}, \"Parameters\": {}}",
     "Header.Kind must be one of"),
    ("{\"Header\": {\"lionmpc\": 1, \"Kind\": \"P2D\", \"Author\": \"me\"}, \"Parameters\": {}}",
     r"unknown Header key\(s\) \['Author'\]"),
    # a BPX file is read by the BPX importer (lionmpc.params.bpx; tests/params/test_bpx.py)
    ("{\"Header\": {\"BPX\": \"1.0.0\"}, \"Parameterisation\": {}}",
     r"BPX Header > Model: Field required|lionmpc\[bpx\]"),
    ("{\"Header\": {\"lionmpc\": 1, \"lionmpc\": 1}}", "key 'lionmpc' appears twice"),
    ("{\"Header\": {\"lionmpc\": NaN}}", "NaN is not a JSON number"),
    (b"\xff\xfe", "not UTF-8"),
    ("[" * 100000, "nested too deeply|not valid JSON"),
])
def test_malformed_files(text, match) -> None:
    with pytest.raises(ParameterFileError, match=match):
        parse_parameter_set(text, "f.json")


def test_many_missing_keys_are_counted_not_all_listed() -> None:
    doc = {"Header": {"lionmpc": 1, "Kind": "P2D"}, "Parameters": {"Separator porosity": 0.4}}
    with pytest.raises(ParameterFileError, match=r"missing parameter\(s\): 'Positive "
                       r"electrode thickness \[m\]', .* and 31 more \(every parameter"):
        _load(doc)


def test_missing_file_names_the_shipped_sets(tmp_path: Path) -> None:
    with pytest.raises(ParameterFileError, match=r"nope.json: cannot read .*paper, "
                                                 "paper-controller, thinfilm"):
        load_parameter_set(tmp_path / "nope.json")


def test_load_p2d_refuses_a_thin_film_set() -> None:
    with pytest.raises(ParameterFileError, match="holds a 'thin film' set, not a P2D cell"):
        load_p2d("thinfilm")


def test_thin_film_errors_name_the_key() -> None:
    doc = json.loads(resolve("thinfilm").read_text())
    doc["Parameters"]["Film density [g.cm-3]"] = -3.4
    with pytest.raises(ParameterFileError, match=r"'Film density \[g.cm-3\]' must be > 0"):
        parse_parameter_set(json.dumps(doc), "tf.json")
    assert load_parameter_set("thinfilm").params == ThinFilmParameters()


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_mutated_files_load_or_fail_with_one_clear_error(data) -> None:
    """Random edits of the paper file: cut a slice, insert junk, or replace a value with
    random JSON; the result is a valid set or a one-line ParameterFileError."""
    text = PAPER_TEXT
    kind = data.draw(st.sampled_from(["cut", "insert", "value"]))
    if kind == "cut":
        i = data.draw(st.integers(0, len(text) - 1))
        text = text[:i] + text[i + data.draw(st.integers(1, 40)):]
    elif kind == "insert":
        i = data.draw(st.integers(0, len(text)))
        text = text[:i] + data.draw(st.text(max_size=8)) + text[i:]
    else:
        doc = json.loads(text)
        k = data.draw(st.sampled_from(sorted(doc["Parameters"])))
        doc["Parameters"][k] = data.draw(st.recursive(
            st.none() | st.booleans() | st.floats(allow_nan=False, allow_infinity=False)
            | st.integers() | st.text(max_size=12),
            lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=3), ch,
                                                                  max_size=3),
            max_leaves=6))
        text = json.dumps(doc)
    try:
        pset = parse_parameter_set(text, "m.json")
    except ParameterFileError as err:
        msg = str(err)
        assert msg.startswith("m.json: ") and "\n" not in msg and len(msg) < 2000
    else:
        assert pset.kind == "P2D"


def test_number_keys_cover_every_field() -> None:
    fields = {f.name for f in dataclasses.fields(P2DParameters)} - {"functions"}
    assert set(P2D_NUMBERS) == fields == set(PARAMETER_RANGES)
    # the shipped paper set writes every key but the optional ones it does not give
    given = {key(*v) for f, v in P2D_NUMBERS.items() if getattr(P2DParameters(), f) is not None}
    assert given | {key(*v) for v in P2D_FUNCTIONS.values()} == set(_doc()["Parameters"])
