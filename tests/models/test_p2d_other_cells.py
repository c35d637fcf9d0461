"""lionmpc's P2D on cells that are not the paper's, against PyBaMM's DFN (issue 9 item 5).

Cells: the shipped sets ``chen2020`` and ``marquis2019`` (converted from PyBaMM). The
reference curves are PyBaMM's DFN on PyBaMM's *own* parameter sets, mesh-converged, in
``tests/data/pybamm_<cell>_<protocol>.csv`` with the header
``tests/data/pybamm_other_cells.json`` (written by
``tests/data/generate_pybamm_other_cells.py``, which needs PyBaMM; these tests do not).
Protocols: 1C discharge from SOC 100 % to the lower cut-off, 2C charge from SOC 0 % to
the upper cut-off (both compared from t = 30 s), and a pulse profile from SOC 50 %
(2C/1C/3C/2C/5C pulses with rests, compared at every half second). The measured error
table is in ``docs/validation.md``.

Tolerances: the measured value (when the test was last calibrated) x 1.3 + 0.1 mV for
voltages, x 1.3 + 2e-5 for the relative capacity error: the errors are the collocation's
(deterministic); the margin covers the IDAS tolerance and CasADi/SUNDIALS versions. A
regression of a fraction of a millivolt fails.
"""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lionmpc.models import p2d
from lionmpc.params import load_p2d

DATA = Path(__file__).resolve().parents[1] / "data"
HEADER = json.loads((DATA / "pybamm_other_cells.json").read_text())
CASES = [(cell, name) for cell, entry in HEADER["cells"].items()
         for name in entry["protocols"]]
CC_FROM = float(HEADER["cc_compare_from_s"])
#: lionmpc's cut-off events and the end of the pulse profile
REASONS = {"discharge_1C": "v_min reached", "charge_2C": "v_max reached",
           "pulse": "end of profile"}

#: (cell, protocol) -> measured (V rms [mV], V max [mV], |capacity error| [-]) at the
#: default discretization (N = 3 per region, n_r = 10). The Chen2020 2C charge is
#: 5.3 mV RMS off: the default is NOT within 2 mV there (the graphite-SiOx electrode's
#: steep staging OCP needs more points in the negative electrode; n_n = 8 with
#: n_p = n_s = 3 gives 0.84 mV).
MEASURED_DEFAULT: dict[tuple[str, str], tuple[float, float, float]] = {
    ("chen2020", "discharge_1C"): (0.285, 0.927, 1.4e-05),
    ("chen2020", "charge_2C"): (5.297, 9.547, 1.6e-02),
    ("chen2020", "pulse"): (0.253, 1.510, 0.0),
    ("marquis2019", "discharge_1C"): (0.304, 0.934, 4.5e-06),
    ("marquis2019", "charge_2C"): (0.666, 1.531, 6.2e-04),
    ("marquis2019", "pulse"): (0.154, 0.739, 0.0),
}
#: points per region (n_r = 10) needed for <= 2 mV RMS on every case: from N = 6 on,
#: every N up to 12 is (N = 4 gives 1.89 mV on the Chen2020 charge but N = 5
#: 2.60 mV, so 4 is not a safe choice); see docs/validation.md.
RECOMMENDED_N = 6
MEASURED_RECOMMENDED: dict[tuple[str, str], tuple[float, float, float]] = {
    ("chen2020", "discharge_1C"): (0.090, 0.110, 5.2e-06),
    ("chen2020", "charge_2C"): (1.637, 2.890, 6.2e-03),
    ("chen2020", "pulse"): (0.149, 0.803, 0.0),
    ("marquis2019", "discharge_1C"): (0.104, 0.222, 4.8e-06),
    ("marquis2019", "charge_2C"): (0.211, 0.338, 2.2e-04),
    ("marquis2019", "pulse"): (0.129, 0.536, 0.0),
}


def _bound(measured: float, margin: float) -> float:
    return 1.3 * measured + margin


@cache
def reference(cell: str, name: str) -> pd.DataFrame:
    return pd.read_csv(DATA / HEADER["cells"][cell]["protocols"][name]["csv"])


@cache
def ours(cell: str, name: str, n: int, n_r: int) -> pd.DataFrame:
    """lionmpc's run of a case with ``n`` points per region and ``n_r`` radial."""
    p = load_p2d(cell)
    spec = HEADER["cells"][cell]["protocols"][name]
    segments = spec["segments_s_A_m2"]
    model = p2d.P2DCell(p, p2d.P2DDiscretization(n_p=n, n_s=n, n_n=n, n_r=n_r))
    sol = p2d.simulate_profile(model, [d for d, _ in segments], [c for _, c in segments],
                               spec["initial_soc_percent"], v_max=p.v_max, v_min=p.v_min,
                               dt_out=0.5)
    assert sol.reason == REASONS[name], f"{cell}/{name} N={n}: stopped by {sol.reason!r}"
    return pd.DataFrame({"Time [s]": np.asarray(sol.t, dtype=float),
                         "Cell voltage [V]": np.asarray(sol.V, dtype=float)})


def compare(cell: str, name: str, mine: pd.DataFrame) -> dict[str, float]:
    """RMS / max voltage difference [mV] on the reference's times (CC: t >= 30 s), and
    the relative error of the time (= capacity) to the cut-off (CC only)."""
    ref = reference(cell, name)
    t_ref = ref["Time [s]"].to_numpy()
    t_end = min(t_ref[-1], float(mine["Time [s]"].iloc[-1]))
    t_min = 0.0 if name == "pulse" else CC_FROM
    t = t_ref[(t_ref >= t_min) & (t_ref <= t_end)]
    diff = (np.interp(t, mine["Time [s]"], mine["Cell voltage [V]"])
            - np.interp(t, t_ref, ref["Cell voltage [V]"]))
    out = {"rms_V_mV": 1e3 * float(np.sqrt(np.mean(diff**2))),
           "max_V_mV": 1e3 * float(np.max(np.abs(diff))), "capacity_rel_err": 0.0}
    if name != "pulse":
        t_cut = HEADER["cells"][cell]["protocols"][name]["t_end_s"]
        out["capacity_rel_err"] = float(mine["Time [s]"].iloc[-1]) / t_cut - 1.0
    return out


def _report(capsys, label: str, res: dict[str, float]) -> None:
    with capsys.disabled():
        print(f"\n[p2d vs PyBaMM] {label}: V rms {res['rms_V_mV']:.2f} mV, max "
              f"{res['max_V_mV']:.2f} mV; capacity {100 * res['capacity_rel_err']:+.3f} %")


def _check(res: dict[str, float], measured: tuple[float, float, float]) -> None:
    rms, vmax, cap = measured
    assert all(math.isfinite(v) for v in res.values())
    assert res["rms_V_mV"] <= _bound(rms, 0.1)
    assert res["max_V_mV"] <= _bound(vmax, 0.1)
    assert abs(res["capacity_rel_err"]) <= _bound(cap, 2e-5)


# ----- the reference data (no model run) ---------------------------------------------------
@pytest.mark.parametrize(("cell", "name"), CASES)
def test_reference_files_are_consistent(cell, name):
    ref = reference(cell, name)
    spec = HEADER["cells"][cell]["protocols"][name]
    p = load_p2d(cell)
    t = ref["Time [s]"].to_numpy()
    assert np.all(np.diff(t) > 0) and len(ref) == spec["rows"] < 2000
    assert (DATA / spec["csv"]).stat().st_size < 150_000
    # the applied current in the file is the protocol's (sign: + charges), per segment
    ends = np.cumsum([d for d, _ in spec["segments_s_A_m2"]])
    seg = np.searchsorted(ends, t, side="right").clip(max=len(ends) - 1)
    want = np.array([spec["segments_s_A_m2"][k][1] for k in seg])
    np.testing.assert_allclose(ref["Applied current density [A.m-2]"], want, rtol=1e-6,
                               atol=1e-9)
    if name == "pulse":
        assert np.all(np.abs(t - np.round(t)) == 0.5)  # never at a step boundary
        assert spec["termination"] == "end of profile"
    else:
        v_cut = p.v_max if name == "charge_2C" else p.v_min
        assert ref["Cell voltage [V]"].iloc[-1] == pytest.approx(v_cut, abs=1e-6)
    # mesh convergence of the stored (finer) curve: documented bound on its own error
    conv = spec["convergence"]
    assert conv["rms_V_mV"] < 0.5 and conv["max_V_mV"] < 2.0


def test_reference_window_is_the_shipped_sets():
    """The reference starts from lionmpc's SOC of the shipped sets."""
    for cell, entry in HEADER["cells"].items():
        p = load_p2d(cell)
        assert entry["theta_n_min"] == pytest.approx(p.theta_min, rel=1e-12)
        assert entry["theta_n_max"] == pytest.approx(p.theta_max, rel=1e-12)
        assert entry["one_c_A_m2"] == pytest.approx(p.one_c_current, rel=1e-12)
        assert (entry["v_min"], entry["v_max"]) == (p.v_min, p.v_max)


# ----- lionmpc against the reference ---------------------------------------------------------
@pytest.mark.parametrize(("cell", "name"), CASES)
def test_default_discretization_against_pybamm(cell, name, capsys):
    res = compare(cell, name, ours(cell, name, 3, 10))
    _report(capsys, f"{cell}/{name}, default N=3 n_r=10", res)
    _check(res, MEASURED_DEFAULT[(cell, name)])


@pytest.mark.parametrize(("cell", "name"), CASES)
def test_recommended_discretization_is_within_2_mV_rms(cell, name, capsys):
    res = compare(cell, name, ours(cell, name, RECOMMENDED_N, 10))
    _report(capsys, f"{cell}/{name}, N={RECOMMENDED_N} n_r=10", res)
    assert res["rms_V_mV"] <= 2.0
    _check(res, MEASURED_RECOMMENDED[(cell, name)])


def _sweep_cases() -> list[tuple[str, str, int, int]]:
    out = []
    for cell, name in CASES:
        for key in HEADER["cells"][cell]["protocols"][name].get("lionmpc", {}):
            n, n_r = (int(v.split("=")[1]) for v in key.split(","))
            out.append((cell, name, n, n_r))
    return out


@pytest.mark.slow
@pytest.mark.parametrize(("cell", "name", "n", "n_r"), _sweep_cases())
def test_discretization_sweep_against_pybamm(cell, name, n, n_r, capsys):
    """Every discretization of the generator's sweep, held to the error it had then."""
    measured = HEADER["cells"][cell]["protocols"][name]["lionmpc"][f"N={n},n_r={n_r}"]
    res = compare(cell, name, ours(cell, name, n, n_r))
    _report(capsys, f"{cell}/{name}, N={n} n_r={n_r}", res)
    _check(res, (measured["rms_V_mV"], measured["max_V_mV"],
                 abs(measured.get("capacity_rel_err", 0.0))))
