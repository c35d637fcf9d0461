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

Tolerances are the values measured when the test was last calibrated plus a stated
margin: 1.3x the measured value + 0.1 mV for voltages (the error is the spatial
discretization's, deterministic; the margin covers the IDAS tolerance, 5-14 uV, and
CasADi/SUNDIALS versions that move the integrator's steps), 1.3x + 2e-5 for the
relative capacity error. A regression of a fraction of a millivolt fails the test.
Measured (3 collocation points per region, full radial solid model, the paper's
discretization), worst of the two experiments: V RMS 0.20 mV, V max 0.49 mV, plating
overpotential max 0.49 mV, capacity 0.003 %. The max sits in the last seconds before
a cut-off, where dV/dt is large.

The other discretizations (N = 1, 2, 4, 5 full solid and N = 3 with the fast solid
model) are held to their own measured values with the same margin
(:data:`SWEEP_BOUNDS`).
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

# lionmpc's own modules are imported plainly: an import error of ours fails the tests
# (only PyBaMM, an optional third-party package, is importorskip'ed below)
from lionmpc.models import p2d
from lionmpc.models.p2d import properties as props

DATA = Path(__file__).resolve().parents[1] / "data"
HEADER = json.loads((DATA / "pybamm_reference.json").read_text())
EXPERIMENTS = tuple(HEADER["experiments"])
T_MIN = float(HEADER["compare_from_s"])  # 30 s

# measured 0.20 / 0.49 / 0.49 mV and 3e-5; margin 1.3x + 0.1 mV (1.3x + 2e-5), see above
V_RMS_TOL_MV = 0.36
V_MAX_TOL_MV = 0.74
CAPACITY_REL_TOL = 6e-5
ETA_TOL_MV = 0.74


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


#: output interval of lionmpc's runs [s]: fine enough that linear interpolation onto the
#: reference times adds < 0.1 mV even in the last seconds before a cut-off
DT_OUT = 1.0


@cache
def ours(name: str, n: int, solid: str) -> pd.DataFrame:
    """lionmpc's curve of experiment ``name`` with ``n`` points per region."""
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
#: Measured (worst of the two experiments): N=1 full 4.24 / 7.38 / 6.30, 0.223 %;
#: N=2 full 0.76 / 1.61 / 1.54, 0.029 %; N=4 and 5 full 0.09 / 0.45 / 0.44, 0.005 %;
#: N=3 fast 5.19 / 26.87 / 21.44, 0.131 % -- the two-parameter polynomial particle
#: model is poor in the first ~100 s after the current step from SOC 0 % (max error at
#: t = 60 s) and within 1.5 mV after 120 s. Bounds: 1.3x measured + 0.1 mV (capacity
#: 1.3x + 2e-5), as for N = 3.
SWEEP_BOUNDS: dict[tuple[int, str], tuple[float, float, float, float]] = {
    (1, "full"): (5.6, 9.7, 8.3, 3.0e-3),
    (2, "full"): (1.1, 2.2, 2.1, 4.0e-4),
    (4, "full"): (0.22, 0.69, 0.68, 9e-5),
    (5, "full"): (0.22, 0.69, 0.68, 9e-5),
    (3, "fast"): (6.8, 35.0, 28.0, 1.8e-3),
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
