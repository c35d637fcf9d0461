"""The options of ``lionmpc charge``: checks, the mismatch grammar, TOML round trip."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lionmpc.charge import (
    OPTIONS,
    ChargeConfig,
    apply_mismatch,
    config_from_sources,
    dumps_config,
    load_config,
    parse_mismatch,
    reference_markdown,
)
from lionmpc.charge.config import load_voltage_profile
from lionmpc.models.p2d import P2DParameters


def test_every_option_is_a_field_with_its_default() -> None:
    cfg = ChargeConfig()
    assert [o.key for o in OPTIONS] == [f for f in ChargeConfig.__dataclass_fields__]
    for o in OPTIONS:
        assert getattr(cfg, o.key) == o.default, o.key


@pytest.mark.parametrize(("change", "match"), [
    ({"p": 0}, r"--p \(tuning.p\) must be in \[1, 100\], got 0"),
    ({"m": 5}, r"--m \(tuning.m\) must be <= --p \(tuning.p\) = 4"),
    ({"dt": math.nan}, r"--dt \(tuning.dt\) must be in"),
    ({"objective": "fast"}, r"--objective \(objective.objective\) must be one of soc, "
                            "voltage, min-time"),
    ({"objective": "voltage"}, "needs exactly one of --voltage-target"),
    ({"voltage_target": 4.0}, "apply to objective 'voltage', not 'soc'"),
    ({"soc0": 10.0, "from_run": "x"}, "not both"),
    ({"v_min": 4.0, "v_max": 3.9}, "must be <"),
    ({"noise_v": 0.002}, "apply to --feedback ekf"),
    ({"p": 2.5}, "must be an integer"),
    ({"plant_mismatch": "Ds_p=+20%,"}, "item 2 '' is not"),
])
def test_bad_options_are_named(change, match) -> None:
    with pytest.raises(ValueError, match=match):
        ChargeConfig(**change)


def test_mismatch_applies_relative_and_absolute_changes() -> None:
    base = P2DParameters()
    q = apply_mismatch(base, "Ds_p=+20%, k_p=-10%, T=308.15")
    assert q.Ds_p == pytest.approx(base.Ds_p * 1.2, rel=1e-15)
    assert q.k_p == pytest.approx(base.k_p * 0.9, rel=1e-15)
    assert q.T == 308.15
    assert q.Ds_n == base.Ds_n  # untouched
    with pytest.raises(ValueError, match="'k_q' is not a number of the cell"):
        apply_mismatch(base, "k_q=+1%")
    with pytest.raises(ValueError, match=r"--plant-mismatch: P2DParameters.eps_p must be"):
        apply_mismatch(base, "eps_p=+300%")  # out of the physical range after the change


@settings(max_examples=80, deadline=None)
@given(st.dictionaries(st.sampled_from(["Ds_p", "k_p", "Ds_n", "T", "eps_n"]),
                       st.tuples(st.floats(-99.0, 1e3, allow_nan=False), st.booleans()),
                       min_size=1))
def test_mismatch_parser_reads_back_what_is_written(items) -> None:
    text = ",".join(f"{k}={v!r}{'%' if rel else ''}" for k, (v, rel) in items.items())
    assert parse_mismatch(text) == items


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=40))
def test_mismatch_parser_raises_only_value_errors(text) -> None:
    try:
        parse_mismatch(text)
    except ValueError as err:
        assert str(err).startswith("--plant-mismatch") and "\n" not in str(err)


def test_config_file_round_trip_and_cli_override(tmp_path: Path) -> None:
    cfg = ChargeConfig(params="paper-controller", plant="paper", eta_min=0.0, i_max=63.0,
                       m=2, objective="min-time", soc_target=90.0, t_max=600.0)
    path = tmp_path / "c.toml"
    path.write_text(dumps_config(cfg))
    tomllib.loads(path.read_text())  # valid TOML
    values = load_config(path)
    assert ChargeConfig(**values) == cfg
    # the command line overrides the file; options not given there keep the file's
    over = config_from_sources(values, {"m": 1, "p": None, "eta_min": 0.01})
    assert (over.m, over.p, over.eta_min, over.i_max) == (1, 4, 0.01, 63.0)


@pytest.mark.parametrize(("text", "match"), [
    ("[tuning]\np = 'four'\n", r"--p \(tuning.p\) must be a number"),
    ("[tunning]\np = 4\n", r"unknown section \[tunning\]"),
    ("[tuning]\nq = 1.0\n", r"unknown key tuning.q; did you mean 'Q'"),
    ("[tuning]\np = \n", "not valid TOML"),
    ("[cell]\nn_points = 40\n", r"--n-points \(cell.n_points\) must be in \[1, 12\]"),
])
def test_bad_config_files_are_named(tmp_path: Path, text, match) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_config(path)


def test_reference_lists_every_option() -> None:
    ref = reference_markdown()
    for o in OPTIONS:
        assert f"`{o.key}`" in ref and f"`{o.flag}`" in ref


def test_docs_reference_is_the_generated_one() -> None:
    """docs/charge-config.md holds the table generated from OPTIONS (regenerate it with
    ``python -c 'from lionmpc.charge import reference_markdown as r; print(r())'``)."""
    doc = (Path(__file__).parents[2] / "docs" / "charge-config.md").read_text()
    assert reference_markdown() in doc


def test_voltage_profile_is_piecewise_linear_and_checked(tmp_path: Path) -> None:
    path = tmp_path / "v.csv"
    path.write_text("time [s], voltage [V]\n0, 3.7\n600, 3.9\n1200, 3.9\n")
    sp = load_voltage_profile(path)
    assert sp(0.0) == 3.7 and sp(300.0) == pytest.approx(3.8) and sp(5000.0) == 3.9
    path.write_text("time [s], voltage [V]\n0, 3.7\n0, 3.9\n")
    with pytest.raises(ValueError, match="must start at 0 and increase"):
        load_voltage_profile(path)
    path.write_text("time [s], voltage [V]\n0, 3.7\n10, abc\n")
    with pytest.raises(ValueError, match="line 3 must be"):
        load_voltage_profile(path)
