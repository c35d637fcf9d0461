"""Validation of the lionmpc P2D model against PyBaMM's DFN with the same parameters.

The reference curves are in ``tests/data`` (written by
``tests/data/generate_pybamm_reference.py``, which documents how every SPEC section 3
term is mapped onto PyBaMM); PyBaMM itself is only needed by the optional
regeneration check at the end.

Experiments: (a) 63 A/m^2 (3C) charge from SOC 0 % to 4.2 V; (b) 21 A/m^2 (1C)
discharge from SOC 100 % to 2.8 V. The reference is mesh-converged (doubling every
PyBaMM mesh dimension changes the voltage by < 0.3 mV max, the capacity by < 2e-5).

Curves are compared on the reference's output times with t >= 30 s (SPEC numerical
note: the first seconds after the current step from SOC 0 % are stiff and resolution
dependent), up to the earlier of the two cut-off times.

Tolerances for the paper's discretization (3 collocation points per region, full
radial solid model):

* voltage RMS <= 5 mV, max <= 15 mV: the paper (Fig. A1) shows OC >= 3 within 10 mV of
  its converged solution; the max is dominated by the last seconds before a cut-off,
  where dV/dt is large and a small shift in time becomes a large voltage difference.
* capacity to cut-off within 0.5 %: a time shift of ~5 s at 3C, ~15 s at 1C.
* plating overpotential (Phi1 - Phi2 at x = lp + ls) within 5 mV, the margin the
  plating-constrained NMPC (Formulation V) can afford.

The other discretizations (N = 1, 2, 4, 5 full solid and N = 3 with the fast solid
model) are *reported* (numbers printed) and asserted only against the looser bounds of
:data:`SWEEP_BOUNDS` (the values measured when the test was written, with margin), so a
regression in any of them is still caught.
"""

from __future__ import annotations

import importlib.util
import json
import math
from functools import cache
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

DATA = Path(__file__).resolve().parents[1] / "data"
HEADER = json.loads((DATA / "pybamm_reference.json").read_text())
EXPERIMENTS = tuple(HEADER["experiments"])
T_MIN = float(HEADER["compare_from_s"])  # 30 s

V_RMS_TOL_MV = 5.0
V_MAX_TOL_MV = 15.0
CAPACITY_REL_TOL = 5e-3
ETA_TOL_MV = 5.0


def _generator():
    """``tests/data/generate_pybamm_reference.py`` as a module (imports PyBaMM lazily)."""
    spec = importlib.util.spec_from_file_location(
        "generate_pybamm_reference", DATA / "generate_pybamm_reference.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@cache
def reference(name: str) -> pd.DataFrame:
    """The stored PyBaMM curve of experiment ``name``."""
    return pd.read_csv(DATA / HEADER["experiments"][name]["csv"])


def _p2d():
    return pytest.importorskip("lionmpc.models.p2d")


#: output interval of lionmpc's runs [s]: fine enough that linear interpolation onto the
#: reference times adds < 0.1 mV even in the last seconds before a cut-off
DT_OUT = 1.0


@cache
def ours(name: str, n: int, solid: str) -> pd.DataFrame:
    """lionmpc's curve of experiment ``name`` with ``n`` points per region."""
    p2d = _p2d()
    exp = HEADER["experiments"][name]
    current, soc0 = exp["current_density_A_m2"], exp["initial_soc_percent"]
    cell = p2d.P2DCell(p2d.P2DParameters(), p2d.P2DDiscretization(n_p=n, n_s=n, n_n=n, solid=solid))
    sol = p2d.simulate_cc(
        cell,
        current,
        soc0,
        v_max=4.2,
        v_min=2.8,
        t_max=1.2 * exp["time_to_cutoff_s"],
        dt_out=DT_OUT,
    )
    expected = "v_max reached" if current > 0 else "v_min reached"
    assert sol.reason == expected, f"{name}, N={n} {solid}: stopped by {sol.reason!r}"
    t = np.asarray(sol.t, dtype=float)
    current_t = np.asarray(sol.I_app, dtype=float)
    passed = np.concatenate([[0.0], np.cumsum(0.5 * (current_t[1:] + current_t[:-1]) * np.diff(t))])
    return pd.DataFrame(
        {
            "Time [s]": t,
            "Cell voltage [V]": np.asarray(sol.V, dtype=float),
            "Lithium plating overpotential [V]": np.asarray(sol.eta_plating, dtype=float),
            "Charge passed [A.h.m-2]": passed / 3600.0,
        }
    )


def compare(name: str, mine: pd.DataFrame) -> dict[str, float]:
    """Differences of ``mine`` against the reference of ``name``, t >= 30 s."""
    ref = reference(name)
    t_ref = ref["Time [s]"].to_numpy()
    t_end = min(t_ref[-1], mine["Time [s]"].iloc[-1])
    t = t_ref[(t_ref >= T_MIN) & (t_ref <= t_end)]
    out: dict[str, float] = {}
    for col, key in (("Cell voltage [V]", "V"), ("Lithium plating overpotential [V]", "eta")):
        diff = np.interp(t, mine["Time [s]"], mine[col]) - np.interp(t, t_ref, ref[col])
        out[f"rms_{key}_mV"] = 1e3 * float(np.sqrt(np.mean(diff**2)))
        out[f"max_{key}_mV"] = 1e3 * float(np.max(np.abs(diff)))
    cap_ref = HEADER["experiments"][name]["capacity_to_cutoff_Ah_m2"]
    cap = abs(float(mine["Charge passed [A.h.m-2]"].iloc[-1]))
    out["capacity_rel_err"] = cap / cap_ref - 1.0
    return out


def _report(capsys, label: str, res: dict[str, float]) -> None:
    with capsys.disabled():
        print(
            f"\n[p2d vs PyBaMM] {label}: V rms {res['rms_V_mV']:.2f} mV, max "
            f"{res['max_V_mV']:.2f} mV; capacity {100 * res['capacity_rel_err']:+.3f} %; "
            f"eta_plating rms {res['rms_eta_mV']:.2f} mV, max {res['max_eta_mV']:.2f} mV"
        )


# ----- the reference itself (no lionmpc model, no PyBaMM needed) -------------------------
@pytest.mark.parametrize("name", EXPERIMENTS)
def test_reference_files_are_consistent(name):
    ref = reference(name)
    exp = HEADER["experiments"][name]
    t = ref["Time [s]"].to_numpy()
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert len(ref) == exp["rows"] and len(ref) < 1000
    assert (DATA / exp["csv"]).stat().st_size < 100_000
    v_cut = 4.2 if exp["current_density_A_m2"] > 0 else 2.8
    assert ref["Cell voltage [V]"].iloc[-1] == pytest.approx(v_cut, abs=1e-6)
    assert exp["capacity_to_cutoff_Ah_m2"] == pytest.approx(
        abs(ref["Charge passed [A.h.m-2]"].iloc[-1]), rel=1e-6
    )
    conv = exp["convergence"]
    assert conv["max_V_mV"] < 1.0 and abs(conv["capacity_rel_diff"]) < 1e-4


def test_reference_soc_window_matches_lionmpc_parameters():
    """The reference's initial states are lionmpc's SOC 0 % and 100 %."""
    p2d = _p2d()
    params = p2d.P2DParameters()
    assert HEADER["theta_n_min"] == pytest.approx(params.theta_min, rel=1e-9)
    assert HEADER["theta_n_max"] == pytest.approx(params.theta_max, rel=1e-12)
    assert HEADER["theta_p_at_soc0"] == pytest.approx(
        params.theta_p_of_theta_n(params.theta_min), rel=1e-9
    )
    assert HEADER["nominal_capacity_Ah_m2"] == pytest.approx(params.capacity_Ah_per_m2, rel=1e-9)
    assert HEADER["constants"] == {"F": params.F, "R": params.R, "T": params.T}


def test_reference_ocp_matches_lionmpc_properties():
    """The generator's OCPs (copied into PyBaMM) are lionmpc's."""
    props = pytest.importorskip("lionmpc.models.p2d.properties")
    gen = _generator()
    theta = np.linspace(0.001, 0.999, 101)
    np.testing.assert_allclose(gen.u_p(theta), props.U_p(theta), rtol=0, atol=1e-13)
    np.testing.assert_allclose(gen.u_n(theta), props.U_n(theta), rtol=0, atol=1e-13)


# ----- lionmpc against the reference -----------------------------------------------------
@pytest.mark.parametrize("name", EXPERIMENTS)
def test_p2d_n3_full_solid_matches_pybamm(name, capsys):
    res = compare(name, ours(name, 3, "full"))
    _report(capsys, f"{name}, N=3 full", res)
    assert res["rms_V_mV"] <= V_RMS_TOL_MV
    assert res["max_V_mV"] <= V_MAX_TOL_MV
    assert abs(res["capacity_rel_err"]) <= CAPACITY_REL_TOL
    assert res["max_eta_mV"] <= ETA_TOL_MV


#: (n, solid) -> bounds on (V rms, V max, eta_plating max) [mV] and |capacity error| [-].
#: Measured when written (worst of the two experiments, mV): N=1 full 4.2 / 7.4 / 6.3,
#: 0.22 %; N=2 full 0.8 / 1.6 / 1.5; N=4 and 5 full <= 0.1 / 0.44 / 0.44; N=3 fast
#: 5.2 / 26.9 / 21.4, 0.13 % -- the two-parameter polynomial particle model is poor in
#: the first ~100 s after the current step from SOC 0 % (max error at t = 60 s) and
#: within 1.5 mV after 120 s. Cases that meet the N = 3 thresholds are held to them.
_N3 = (V_RMS_TOL_MV, V_MAX_TOL_MV, ETA_TOL_MV, CAPACITY_REL_TOL)
SWEEP_BOUNDS: dict[tuple[int, str], tuple[float, float, float, float]] = {
    (1, "full"): (8.0, V_MAX_TOL_MV, 12.0, CAPACITY_REL_TOL),
    (2, "full"): _N3,
    (4, "full"): _N3,
    (5, "full"): _N3,
    (3, "fast"): (10.0, 40.0, 30.0, CAPACITY_REL_TOL),
}


@pytest.mark.slow
@pytest.mark.parametrize(("n", "solid"), list(SWEEP_BOUNDS))
@pytest.mark.parametrize("name", EXPERIMENTS)
def test_p2d_discretization_sweep_against_pybamm(name, n, solid, capsys):
    res = compare(name, ours(name, n, solid))
    _report(capsys, f"{name}, N={n} {solid}", res)
    rms, vmax, etamax, cap = SWEEP_BOUNDS[(n, solid)]
    assert all(math.isfinite(v) for v in res.values())
    assert res["rms_V_mV"] <= rms
    assert res["max_V_mV"] <= vmax
    assert res["max_eta_mV"] <= etamax
    assert abs(res["capacity_rel_err"]) <= cap


# ----- the generator still reproduces the stored reference (needs PyBaMM) ----------------
@pytest.mark.slow
def test_generator_reproduces_stored_reference():
    pytest.importorskip("pybamm")
    gen = _generator()
    name = "charge_63"
    ref = reference(name)
    table, summary = gen.run(name, HEADER["var_pts"], t_out=ref["Time [s]"].to_numpy())
    assert summary["time_to_cutoff_s"] == pytest.approx(
        HEADER["experiments"][name]["time_to_cutoff_s"], rel=1e-5
    )
    n = min(len(table), len(ref))
    for col in ("Cell voltage [V]", "Lithium plating overpotential [V]"):
        np.testing.assert_allclose(table[col][:n], ref[col][:n], rtol=0, atol=1e-5)
