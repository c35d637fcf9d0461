"""The plating-free CC-CV search: the returned current is plating-free in the plant and
the current one tolerance above it plates, both checked on the plant's dense data."""

from __future__ import annotations

import pytest

from lionmpc.models.p2d import simulate_cccv
from lionmpc.studies.p2d import P2DStudy, fastest_plating_free_cccv, run_cccv
from lionmpc.studies.p2d.comparison import (
    SEARCH_LOWER_PLATES,
    SEARCH_OK,
    SEARCH_UPPER_FREE,
    cv_switch_time,
)

STUDY = P2DStudy()


@pytest.fixture(scope="module")
def plant():
    return STUDY.cells()[0]


@pytest.fixture(scope="module")
def search(plant):
    return fastest_plating_free_cccv(STUDY, plant)


def test_bisection_result_is_plating_free_and_tol_above_plates(search, plant):
    assert search.status == SEARCH_OK
    assert search.bracket == (STUDY.I_max, STUDY.stress_I_max)
    assert 0.0 < search.plating_current - search.current <= search.tol == STUDY.cccv_search_tol
    safe = search.safe
    assert safe.I_cc == search.current
    # plating-free on its dense trajectory, and it did reach the CV phase (the minimum
    # of eta_plating is at the CC->CV switch: a charge that never switched proves nothing)
    assert safe.eta_plating.min() >= STUDY.eta_min
    assert cv_switch_time(safe) < STUDY.t_max
    # independent re-simulation one tolerance above: plates
    over = run_cccv(STUDY, "over", plant, I_cc=search.current + search.tol)
    assert over.eta_plating.min() < STUDY.eta_min
    # and on a 1 s output grid (not the study's 10 s) the returned current still does
    # not plate: the minimum is located, not sampled
    fine = simulate_cccv(plant, search.current, v_max=STUDY.V_max, soc0=STUDY.soc0,
                         i_cut=STUDY.i_cut, t_max=STUDY.t_max, dt_out=1.0)
    assert fine.eta_plating.min() >= STUDY.eta_min
    # every evaluation is on the side the search put it
    for current, eta in search.evaluations:
        if current <= search.current:
            assert eta >= STUDY.eta_min
        if current >= search.plating_current:
            assert eta < STUDY.eta_min


def test_bracket_ends(plant):
    # 63 and 70 A/m2 are both plating-free (about +50 mV and +40 mV): the answer is the
    # upper end; 160-168 A/m2 both plate: no plating-free current in the bracket
    up = fastest_plating_free_cccv(STUDY, plant, bracket=(63.0, 70.0))
    assert up.status == SEARCH_UPPER_FREE and up.current == 70.0 and up.iterations == 2
    assert up.safe.eta_plating.min() >= 0.0
    low = fastest_plating_free_cccv(STUDY, plant, bracket=(160.0, 168.0))
    assert low.status == SEARCH_LOWER_PLATES and low.safe is None
    assert low.plating.eta_plating.min() < 0.0 and low.iterations == 1


@pytest.mark.parametrize(("kw", "match"), [({"bracket": (168.0, 63.0)}, "bracket"),
                                           ({"bracket": (0.5, 63.0)}, "i_cut"),
                                           ({"bracket": (63.0, float("inf"))}, "finite"),
                                           ({"tol": 0.0}, "tol"),
                                           ({"tol": float("nan")}, "tol")])
def test_bad_search_arguments_are_named(plant, kw, match):
    with pytest.raises(ValueError, match=match):
        fastest_plating_free_cccv(STUDY, plant, **kw)


@pytest.mark.parametrize(("field", "value"), [("I_max", float("nan")), ("dt", 0.0),
                                              ("cccv_search_tol", -1.0), ("ekf_steps", 0)])
def test_bad_study_settings_are_named(field, value):
    with pytest.raises(ValueError, match=field):
        P2DStudy(**{field: value})
