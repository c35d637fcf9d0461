"""The Illinois bracket shared by the P2D protocols' event location."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lionmpc.models.p2d.simulate.events import IllinoisBracket


def _search(g, lo: float, hi: float, tol: float, n: int = 60, guard: float = 0.0):
    br = IllinoisBracket(lo, hi, g(lo), g(hi))
    for k in range(n):
        s = br.point(guard)
        gs = g(s)
        if abs(gs) <= tol:
            return s, k + 1, br
        br.update(s, gs)
        assert br.g_lo < 0 and (br.g_hi >= 0 or math.isinf(br.g_hi))  # still a bracket
        assert lo <= br.lo < br.hi <= hi
    return None, n, br


@settings(max_examples=100, deadline=None)
@given(st.floats(0.02, 0.98), st.floats(0.2, 20.0), st.floats(0.0, 50.0))
def test_finds_the_root_of_monotone_and_convex_functions(root, k, curvature):
    # a crossing with strong curvature (exp) is where plain regula falsi stalls on one
    # end; Illinois halves the stuck end (one halving per factor 2 of G's range), so it
    # converges: measured on a 25 x 4 x 26 grid of this family, at most 75 trials (G
    # spanning 21 orders of magnitude at curvature 50), 100 allowed
    def g(s: float) -> float:
        return math.expm1(curvature * (s - root)) + k * (s - root)

    s, n, _ = _search(g, 0.0, 1.0, 1e-12, n=100)
    assert s is not None, f"no convergence in {n} trials"
    assert abs(s - root) <= 1e-10


def test_a_failed_evaluation_on_the_fired_side_bisects():
    # G = inf (a failed step) keeps the bracket's upper value, and the next trial is the
    # midpoint until a finite value is known there
    br = IllinoisBracket(0.0, 8.0, -1.0, math.inf)
    assert br.point() == 4.0
    br.update(4.0, math.inf)
    assert (br.hi, br.g_hi) == (4.0, math.inf)
    assert br.point() == 2.0
    br.update(2.0, 0.5)
    assert br.g_hi == 0.5
    # the lower end was kept twice running: its value halved, so the secant through
    # (0, -0.5) and (2, 0.5)
    assert br.g_lo == -0.5
    assert br.point() == 1.0


def test_the_guard_keeps_trials_inside():
    br = IllinoisBracket(0.0, 1.0, -1e-9, 1e3)
    assert br.point() < 1e-3
    assert br.point(guard=1e-3) == 1e-3
    assert np.isclose(IllinoisBracket(0.0, 1.0, -1e3, 1e-9).point(guard=1e-3), 1 - 1e-3)
