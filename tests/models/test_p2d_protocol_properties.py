"""Property-based tests (hypothesis) of the P2D protocols under physical perturbations.

Every Table AIII cell parameter is scaled by a random factor in [0.7, 1.3] (issue 8:
+-30 %); the temperature is moved by +-30 K instead (30 % of 298 K is no physical
perturbation), and the constants F and R are not perturbed. The properties: building
the parameters either succeeds or raises one ``ValueError`` naming the parameter (e.g.
``cs0`` above ``cs_max``, or no SOC window at ``ocv_min``); 4.2 V may lie outside the
perturbed cell's open-circuit range (a ``ValueError`` naming ``v_max``); else a
CC-CV charge from a random SOC at a random current then returns a known stop reason
(never an exception) and its cut-off holds on every output point.

A second strategy scales each ``cs0`` with its ``cs_max`` (stoichiometries kept), so
that most examples build a cell and run the charge. Fast suite: 10 examples each; the
slow-marked runs: 80 each (``pytest -m slow``).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from lionmpc.models.p2d import P2DCell, P2DParameters, simulate_cccv
from lionmpc.models.p2d.parameters import PARAMETER_RANGES

#: the numbers of the set (its functions are not perturbed)
#: (not the cell-level data: cut-offs, area, pairs and capacity do not enter the equations)
PERTURBED = [n for n in PARAMETER_RANGES if n not in (
    "F", "R", "T", "ocv_min", "v_min", "v_max", "electrode_area", "n_electrode_pairs",
    "nominal_capacity")]
V_MAX = 4.2
#: event tolerance 1e-5 V; margin for the located point's re-solved algebraic state
V_TOL = 1e-4
KNOWN = ("i_cut reached", "t_max", "domain: ", "integrator failure")

REJECTED: list[str] = []  # what the rejections named (for a local report)

perturbation = st.fixed_dictionaries({
    **{n: st.floats(0.7, 1.3) for n in PERTURBED},
    "T": st.floats(-30.0, 30.0),
})


#: the same, but each cs0 scaled with its cs_max (the stoichiometries kept): far fewer
#: perturbed cells without a SOC window, so most examples run the CC-CV
balanced_perturbation = st.fixed_dictionaries({
    **{n: st.floats(0.7, 1.3) for n in PERTURBED if not n.startswith("cs0")},
    "T": st.floats(-30.0, 30.0),
})


def _params(factors: dict[str, float]) -> P2DParameters | None:
    base = P2DParameters()
    factors = dict(factors)
    for r in ("p", "n"):
        factors.setdefault(f"cs0_{r}", factors[f"cs_max_{r}"])
    kw = {n: getattr(base, n) * f for n, f in factors.items() if n != "T"}
    kw["T"] = base.T + factors["T"]
    try:
        p = P2DParameters(**kw)
        _ = p.one_c_current  # the SOC window (may not exist for this inventory)
    except ValueError as err:
        msg = str(err)
        assert msg.startswith("P2DParameters") and "\n" not in msg
        REJECTED.append(msg.split(" must")[0].split(":")[0])
        return None
    return p


def _check_cccv(factors, soc0, c_rate):
    p = _params(factors)
    if p is None:
        return "rejected"
    cell = P2DCell(p)
    current = c_rate * cell.I_ref
    i_cut = min(0.05 * cell.I_ref, 0.5 * current)
    try:
        s = simulate_cccv(cell, current, V_MAX, soc0, i_cut=i_cut, t_max=3 * 3600.0,
                          dt_out=30.0)
    except ValueError as err:  # 4.2 V outside this inventory's OCV range: named, clean
        assert str(err).startswith("v_max must be in (") and "\n" not in str(err)
        return "rejected: v_max"
    assert s.reason.startswith(KNOWN), s.reason
    assert s.events[-1][1] == s.reason
    assert np.all(np.isfinite(s.t)) and np.all(np.diff(s.t) > 0)
    if s.t[-1] > 0 or not s.reason.startswith("domain"):
        assert np.max(s.V) <= V_MAX + V_TOL, (s.reason, np.max(s.V))
    assert np.max(s.I_app) <= current * (1 + 1e-12)  # CV never exceeds the CC current
    if s.events[0][1] == "v_max reached":
        cv = s.t > s.events[0][0]
        assert np.all(np.abs(s.V[cv] - V_MAX) < 1e-6)
    return s.reason


@settings(max_examples=10, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(perturbation, st.floats(0.0, 90.0), st.floats(0.2, 8.0))
def test_cccv_under_parameter_perturbations(factors, soc0, c_rate):
    event(_check_cccv(factors, soc0, c_rate).split(" (")[0])


@settings(max_examples=10, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(balanced_perturbation, st.floats(0.0, 90.0), st.floats(0.2, 8.0))
def test_cccv_under_balanced_perturbations(factors, soc0, c_rate):
    event(_check_cccv(factors, soc0, c_rate).split(" (")[0])


@pytest.mark.slow
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(balanced_perturbation, st.floats(0.0, 99.0), st.floats(0.05, 20.0))
def test_cccv_under_balanced_perturbations_long(factors, soc0, c_rate):
    event(_check_cccv(factors, soc0, c_rate).split(" (")[0])


@pytest.mark.slow
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(perturbation, st.floats(0.0, 99.0), st.floats(0.05, 20.0))
def test_cccv_under_parameter_perturbations_long(factors, soc0, c_rate):
    event(_check_cccv(factors, soc0, c_rate).split(" (")[0])


@settings(max_examples=25, deadline=None, derandomize=True)
@given(st.sampled_from([*PARAMETER_RANGES]),
       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**9, 10**9)))
def test_any_parameter_value_is_accepted_or_named(name, value):
    """A random value of any field: accepted (then in its documented range) or a
    one-line ``ValueError`` naming the field."""
    from lionmpc.models.p2d.parameters import INTEGER_FIELDS

    # a non-integer count is a TypeError; anything else out of range a ValueError
    errors = (ValueError, TypeError) if name in INTEGER_FIELDS else ValueError
    try:
        p = P2DParameters(**{name: value})
    except errors as err:
        assert str(err).startswith("P2DParameters") and name in str(err)
        return
    lo, hi, _, _, _ = PARAMETER_RANGES[name]
    assert lo <= getattr(p, name) <= hi
