"""P2D operation: protocols, events, domain exits, results."""

from __future__ import annotations

import numpy as np
import pytest

from lionmpc.models.p2d import (
    P2DCell,
    simulate_cc,
    simulate_cccv,
    simulate_cv,
    simulate_profile,
)


@pytest.fixture(scope="module")
def cell() -> P2DCell:
    return P2DCell()


def test_cv_holds_voltage(cell: P2DCell) -> None:
    s = simulate_cv(cell, 4.1, 50.0, i_cut=1.0, t_max=4000.0)
    assert np.max(np.abs(s.V - 4.1)) < 1e-8
    assert s.reason == "i_cut reached"
    assert s.I_app[-1] == pytest.approx(1.0, abs=1e-3)
    assert np.all(np.diff(s.I_app[1:]) < 0)  # current tapers


def test_cccv_switches_and_ends(cell: P2DCell) -> None:
    s = simulate_cccv(cell, 63.0, 4.2, 0.0, i_cut=2.0)
    assert s.reason == "i_cut reached"
    assert [r for _, r in s.events] == ["v_max reached", "i_cut reached"]
    t_sw = s.events[0][0]
    cc = s.t <= t_sw
    assert np.all(s.I_app[cc] == 63.0)
    assert np.max(s.V[cc]) == pytest.approx(4.2, abs=1e-4)
    cv = s.t > t_sw
    assert np.max(np.abs(s.V[cv] - 4.2)) < 1e-6
    assert s.I_app[-1] == pytest.approx(2.0, abs=1e-3)
    assert 98.0 < s.SOC[-1] < 102.0


def test_profile_and_v_min(cell: P2DCell) -> None:
    s = simulate_profile(cell, [100.0, 50.0, 100.0], [20.0, 0.0, -20.0], 50.0, dt_out=10.0)
    assert s.reason == "end of profile"
    assert s.t[-1] == pytest.approx(250.0)
    i = s.I_app
    assert set(np.round(i, 9)) == {20.0, 0.0, -20.0}
    d = simulate_cc(cell, -63.0, 30.0, v_min=3.3, t_max=3600.0)
    assert d.reason == "v_min reached"
    assert d.V[-1] == pytest.approx(3.3, abs=1e-4)


def test_huge_discharge_leaves_domain_without_exception(cell: P2DCell) -> None:
    s = simulate_cc(cell, -600.0, 50.0, t_max=600.0)
    assert s.reason.startswith("domain:")
    assert len(s.t) >= 1 and np.all(np.isfinite(s.V))


def test_bad_inputs(cell: P2DCell) -> None:
    with pytest.raises(ValueError, match=r"soc0 must be in \[0, 100\]"):
        simulate_cc(cell, 10.0, 120.0)
    with pytest.raises(ValueError, match="v_max must be in"):
        simulate_cc(cell, 10.0, 50.0, v_max=6.0)
    with pytest.raises(ValueError, match="V must be in"):
        simulate_cv(cell, 1.0, 50.0)
    with pytest.raises(ValueError, match="i_cut"):
        simulate_cccv(cell, 10.0, 4.2, 0.0, i_cut=20.0)
    with pytest.raises(ValueError, match=r"t_max must be in \(0, 1e\+07\] s, got -1.0"):
        simulate_cc(cell, 10.0, 50.0, t_max=-1.0)


def test_solution_frame_and_csv(cell: P2DCell, tmp_path) -> None:
    s = simulate_cc(cell, 63.0, 0.0, t_max=60.0)
    df = s.to_frame()
    for col in ("Time [s]", "Applied current density [A.m-2]", "Cell voltage [V]",
                "State of charge [%]", "Lithium plating overpotential [V]"):
        assert col in df.columns
    assert len(df) == len(s.t) == 7
    path = s.to_csv(tmp_path / "run.csv")
    import pandas as pd

    back = pd.read_csv(path)
    assert np.allclose(back["Cell voltage [V]"], s.V)


def test_restart_from_state(cell: P2DCell) -> None:
    a = simulate_cc(cell, 63.0, 0.0, t_max=200.0)
    x, z = a.final_state
    b = simulate_cc(cell, 63.0, x0=x, z0=z, t_max=100.0)
    c = simulate_cc(cell, 63.0, 0.0, t_max=300.0)
    assert b.V[-1] == pytest.approx(c.V[-1], abs=1e-5)
