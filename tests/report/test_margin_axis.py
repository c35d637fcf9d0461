"""The plating margin axis, in the PNGs (Matplotlib) and as the range function both use."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lionmpc.plotting import (
    MARGIN_HEADROOM_V,
    MARGIN_PAD_V,
    margin_axis_range,
    plot_closed_loop,
    pyplot,
)

volts = st.floats(-0.5, 1.0, allow_nan=False)


@given(st.lists(volts, min_size=1, max_size=50), volts)
def test_range_holds_bound_and_minimum_and_stays_narrow(values, bound):
    """Both the bound and the data minimum are strictly inside, and the range is no wider
    than their distance plus the headroom, padded by 10 % (or the minimum pad)."""
    lo, hi = margin_axis_range(values, bound)
    vmin = min(values)
    assert lo < min(vmin, bound) and hi >= max(vmin, bound) + MARGIN_HEADROOM_V - 1e-12
    core = abs(vmin - bound) + MARGIN_HEADROOM_V
    assert hi - lo <= core + max(MARGIN_PAD_V, 0.1 * core) + 1e-12


def test_range_ignores_non_finite_values():
    assert margin_axis_range([np.nan, 0.02, np.inf], 0.0) == margin_axis_range([0.02], 0.0)


def test_closed_loop_png_has_a_margin_axis(p2d_loop, tmp_path):
    """plot_closed_loop draws eta_plating on the margin axis with the bound as a line (a
    charge whose eta spans 60-500 mV would autoscale to ~0.6 V)."""
    res = p2d_loop["result"]
    plt = pyplot()
    fig = plot_closed_loop({"run": res}, ["V", "eta_plating"],
                           bounds={"V": (2.8, 4.2), "eta_plating": (0.05, np.inf)},
                           path=tmp_path / "f.png")
    ax = fig.axes[-1]
    lo, hi = ax.get_ylim()
    eta = res.output("eta_plating", dense=True)
    assert lo < 0.05 < hi and lo < eta.min() < hi
    assert hi - lo < 0.1  # V: tens of mV, not the whole 0-0.6 V excursion
    assert eta.max() > hi  # the axis really is zoomed: data above it are cut off
    ys = [line.get_ydata()[0] for line in ax.get_lines() if line.get_linestyle() == "--"]
    assert any(y == pytest.approx(0.05) for y in ys)
    plt.close(fig)
    assert (tmp_path / "f.png").stat().st_size > 0
