"""The sweep description: TOML parsing, validation before running, skipped combinations,
stable point ids (hypothesis for the parser round trip and the id)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lionmpc.charge import ChargeConfig
from lionmpc.sweep.spec import (
    RandomParameter,
    SweepSpec,
    check_names,
    dumps_spec,
    load_spec,
    loads_spec,
    point_id,
    resolve_config,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "charge-paper-cell.toml"

SPEC = f"""
[base]
config = "{EXAMPLE.as_posix()}"
[base.tuning]
dt = 60.0

[grid]
tuning.p = [1, 2, 4]
tuning.m = [1, 2]
"constraints.eta_min" = [0.0, 0.01]

[mismatch]
Ds_p = [-30, 0, 30]

[random]
n = 2
seed = 3
k_n = {{ dist = "normal", mean = 0.0, std = 10.0 }}
"""


def test_toml_example_points_and_skipped_combinations():
    spec = loads_spec(SPEC)
    assert spec.base.params == "paper-controller" and spec.base.dt == 60.0  # file + table
    pts = spec.points()
    # 3 * 2 * 2 * 3 * 2 = 72 combinations; m = 2 > p = 1 in 1 * 1 * 2 * 3 * 2 = 12 of them
    assert spec.size == 72
    assert len(pts.points) == 60 and len(pts.skipped) == 12
    assert all("must be <= --p" in reason for _, reason in pts.skipped)
    assert all(a["tuning.p"] == 1 and a["tuning.m"] == 2 for a, _ in pts.skipped)
    assert pts.axis_columns == ("tuning.p", "tuning.m", "constraints.eta_min [V]",
                                "mismatch.Ds_p [%]", "random.sample", "random.k_n [%]")
    p0 = pts.points[0]
    axes = dict(p0.axes)
    assert p0.config.p == 1 and p0.config.m == 1 and p0.config.eta_min == 0.0
    assert p0.config.plant_mismatch == f"Ds_p=-30.0%,k_n={axes['random.k_n [%]']!r}%"
    # the derived defaults are resolved: the paper plant's cut-offs, the SOC stop
    assert (p0.config.v_min, p0.config.v_max, p0.config.soc_stop) == (2.8, 4.2, 99.5)
    assert [p.index for p in pts.points] == list(range(60))
    assert len({p.id for p in pts.points}) == 60


def test_zip_pairs_the_axes_and_checks_lengths():
    base = ChargeConfig(params="paper")
    spec = SweepSpec(base=base, grid=(("tuning.p", (2, 4)), ("tuning.dt", (30.0, 60.0))),
                     combine="zip")
    assert [(p.config.p, p.config.dt) for p in spec.points().points] == [(2, 30.0),
                                                                         (4, 60.0)]
    with pytest.raises(ValueError, match=r"zip.*grid.tuning.p: 2, grid.tuning.dt: 3"):
        SweepSpec(base=base, grid=(("tuning.p", (2, 4)), ("tuning.dt", (30.0, 60.0, 90.0))),
                  combine="zip")


@pytest.mark.parametrize(("text", "match"), [
    ("[grid]\ntuning.p = [0, 2]", r"grid.tuning.p\[0\]: --p \(tuning.p\) must be in \[1, 100\]"),
    ("[grid]\ntuning.q = [1]", r"grid.tuning.q: not a charge option; allowed: .*tuning.p"),
    ("[grid]\ncell.plant_mismatch = ['x']", r"cannot be swept \(use \[mismatch\]"),
    ("[grid]\ntuning.p = []", r"grid.tuning.p must be a non-empty list"),
    ("[mismatch]\nDs_p = [-100]", r"mismatch.Ds_p\[0\] must be a relative change in % > -100"),
    ("[random]\nn = 3\nDs_p = { dist = 'beta', a = 1 }", r"random.Ds_p.dist must be one of"),
    ("[random]\nn = 3\nDs_p = { dist = 'normal', mean = 0 }",
     r"random.Ds_p: a normal distribution takes mean and std"),
    ("[random]\nn = 3\nDs_p = { dist = 'normal', mean = 0, std = 0 }",
     r"random.Ds_p.std must be > 0"),
    ("[random]\nDs_p = { dist = 'uniform', low = -5, high = 5 }", r"random.n must be >= 1"),
    ("[mismatch]\nDs_p = [1]\n[random]\nn = 2\nDs_p = { dist = 'uniform', low = -5, high = 5 }",
     r"random.Ds_p: the parameter is already varied by mismatch"),
    ("[base.cell]\nplant_mismatch = 'Ds_p=+5%'\n[mismatch]\nDs_p = [1]",
     r"mismatch.Ds_p: the parameter is already varied by base"),
    ("[base.tuning]\np = 200", r"base.tuning.p: --p \(tuning.p\) must be in \[1, 100\]"),
    ("[base.tuning]\nwindow = 2", r"base.tuning.window: unknown key; allowed: p, m"),
    ("[base.tuning]\np = 2\nm = 3", r"\[base\]: --m \(tuning.m\) must be <= --p"),
    ("[sweep]\ncombine = 'cross'", r"sweep.combine must be one of product, zip"),
    ("[sweep]\nparallel = 2", r"sweep.parallel: unknown key"),
    ("[axes]\np = 1", r"unknown table\(s\) axes; allowed: base, grid"),
])
def test_errors_name_the_key_and_the_allowed_range(text, match):
    with pytest.raises(ValueError, match=match):
        loads_spec(text)


def test_unknown_plant_parameter_is_an_error_naming_the_key(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("[mismatch]\nDs_x = [10]\n")
    with pytest.raises(ValueError, match=r"s.toml: mismatch.Ds_x: 'Ds_x' is not a number "
                                         r"of the plant cell; known: .*Ds_p"):
        load_spec(path)
    check_names(loads_spec("[mismatch]\nDs_p = [10]\n"))  # a known one passes


def test_a_draw_outside_the_plant_range_is_skipped_not_an_error():
    # std 80 %: P(change <= -100 %) = Phi(-1.25) = 0.106 per draw; 40 draws (seed 0)
    spec = SweepSpec(random=(RandomParameter("Ds_p", "normal", 0.0, 80.0),), n_random=40)
    pts = spec.points()
    draws = [dict(p.axes)["random.Ds_p [%]"] for p in pts.points]
    bad = [a["random.Ds_p [%]"] for a, _ in pts.skipped]
    assert len(draws) + len(bad) == 40 and bad and all(v <= -100.0 for v in bad)
    assert all(v > -100.0 for v in draws)


def test_random_samples_are_seeded():
    def draws(seed):
        spec = SweepSpec(random=(RandomParameter("k_n", "uniform", -20.0, 20.0),
                                 RandomParameter("Rp_n", "lognormal", 0.0, 0.1)),
                         n_random=5, seed=seed)
        return [dict(p.axes) for p in spec.points().points]

    a, b, c = draws(1), draws(1), draws(2)
    assert a == b and a != c
    assert all(-20.0 <= d["random.k_n [%]"] <= 20.0 for d in a)
    # lognormal sigma 0.1: the factor exp(N(0, 0.1)) is within exp(+-0.5) for 5 draws
    # (a 5-sigma band), i.e. -39 % .. +65 %
    assert all(100 * (math.exp(-0.5) - 1) < d["random.Rp_n [%]"] < 100 * (math.exp(0.5) - 1)
               for d in a)


def test_id_is_of_the_resolved_configuration():
    # the same charge written two ways: derived defaults explicit or not
    a = resolve_config(ChargeConfig(params="paper"))
    b = resolve_config(ChargeConfig(params="paper", v_min=a.v_min, v_max=a.v_max,
                                    i_max=a.i_max, soc0=0.0, soc_stop=99.5))
    assert point_id(a) == point_id(b)
    assert point_id(a) != point_id(a.replace(p=5))
    # pinned: the id must not change between runs, machines or Python versions
    # (SHA-256 of canonical JSON of the options off their default); a change here
    # breaks every resumed sweep. (Options at their default are left out: the id of
    # this point stayed the same when charge got its `feedback = "mhe"`/`bias` options.)
    assert point_id(ChargeConfig()) == "fb33df3ea37c"
    # a repeated grid value runs once
    pts = SweepSpec(grid=(("tuning.p", (2, 2, 3)),)).points()
    assert len(pts.points) == 2 and pts.skipped[0][1].startswith("duplicate of point")


_P = st.lists(st.integers(1, 100), min_size=1, max_size=3, unique=True)
_DT = st.lists(st.floats(0.1, 3600.0, allow_nan=False), min_size=1, max_size=2, unique=True)
_Q = st.lists(st.floats(0.0, 1e12, allow_nan=False), min_size=1, max_size=2, unique=True)
_MIS = st.lists(st.floats(-99.0, 500.0, allow_nan=False), min_size=1, max_size=2, unique=True)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(p=_P, m=_P, dt=_DT, q=_Q, mis=_MIS, seed=st.integers(0, 2**31 - 1),
       combine=st.sampled_from(["product", "zip"]))
def test_dumps_loads_round_trip_and_ids_are_stable(p, m, dt, q, mis, seed, combine):
    if combine == "zip":  # zip needs equal lengths: cut to the shortest
        k = min(map(len, (p, m, dt, q, mis)))
        p, m, dt, q, mis = (v[:k] for v in (p, m, dt, q, mis))
    spec = SweepSpec(base=ChargeConfig(params="paper"),
                     grid=(("tuning.p", tuple(p)), ("tuning.m", tuple(m)),
                           ("tuning.dt", tuple(dt)), ("tuning.Q", tuple(q))),
                     mismatch=(("k_p", tuple(mis)),),
                     random=(RandomParameter("Ds_n", "uniform", -10.0, 10.0),),
                     n_random=1 if combine == "product" else len(p), seed=seed,
                     combine=combine)
    back = loads_spec(dumps_spec(spec))
    assert back == spec
    a, b = spec.points(), back.points()
    assert [x.id for x in a.points] == [x.id for x in b.points]
    # an id is a function of the configuration alone
    assert all(x.id == point_id(x.config) for x in a.points)
    # every combination is a point or skipped, and skipped ones are exactly m > p
    combos = (list(itertools.product(p, m, dt, q, mis)) if combine == "product"
              else list(zip(p, m, dt, q, mis, strict=True)))
    n_combos = len(combos) * (spec.n_random if combine == "product" else 1)
    assert len(a.points) + len(a.skipped) == n_combos
    n_bad = sum(mm > pp for pp, mm, *_ in combos) * (spec.n_random if combine == "product"
                                                     else 1)
    assert sum("must be <= --p" in r for _, r in a.skipped) == n_bad


def test_every_charge_option_is_classified_for_the_worker_cache():
    """A new `lionmpc charge` option must be declared as shaping the controller's NLP,
    the plant, or neither (a per-run setting): otherwise the worker would reuse a cached
    controller built for another value (as `rti`/`jit` would have been)."""
    from lionmpc.charge.config import OPTIONS
    from lionmpc.sweep.worker import NLP_FIELDS, PLANT_FIELDS

    per_run = {"soc0", "from_run", "feedback", "noise_v", "soc_guess", "bias", "seed",
               "t_max", "soc_stop"}  # start, estimator (built per run) and stop
    unclassified = {o.key for o in OPTIONS} - set(NLP_FIELDS) - set(PLANT_FIELDS) - per_run
    assert not unclassified
