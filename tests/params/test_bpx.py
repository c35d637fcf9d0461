"""BPX import/export (lionmpc.params.bpx): mapping, round trips, errors, validation.

Independent references: the numbers of the BPX file itself (read as JSON here, not
through our importer), BPX's own expression evaluation (``bpx.Function``), the BPX
definition of the exchange-current density, and PyBaMM's DFN built with PyBaMM's own BPX
reader (``pybamm.ParameterValues.create_from_bpx``; committed curves written by
``tests/data/bpx/generate_bpx_reference.py``, so the comparison needs no PyBaMM).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import sys
import warnings
from functools import cache
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lionmpc.models import p2d
from lionmpc.params import ParameterFileError, load_p2d, load_parameter_set

bpx = pytest.importorskip("bpx")

from lionmpc.params.bpx import (  # noqa: E402  (after the importorskip of bpx)
    UD_TDF,
    from_bpx,
    parse_bpx,
    to_bpx,
    window_mismatch,
)

pytestmark = [pytest.mark.bpx,
              pytest.mark.filterwarnings("ignore::UserWarning")]

DATA = Path(__file__).resolve().parents[1] / "data" / "bpx"
CELL = DATA / "nmc_pouch_cell_bpx.json"


def _doc() -> dict:
    return json.loads(CELL.read_text())


@cache
def _cell() -> p2d.P2DParameters:
    return from_bpx(CELL).params


def _bpx_fn(text: str):
    """BPX's own evaluation of an expression (``bpx.Function``)."""
    return bpx.Function(text).to_python_function()


# ----- mapping numbers --------------------------------------------------------------------
def test_mapping_of_the_numbers():
    d = _doc()["Parameterisation"]
    p = _cell()
    ne, pe, se = d["Negative electrode"], d["Positive electrode"], d["Separator"]
    for r, e in (("n", ne), ("p", pe), ("s", se)):
        assert getattr(p, f"l_{r}") == e["Thickness [m]"]
        assert getattr(p, f"eps_{r}") == e["Porosity"]
        # eps^b is the file's transport efficiency
        assert getattr(p, f"eps_{r}") ** getattr(p, f"brugg_{r}") == pytest.approx(
            e["Transport efficiency"], rel=1e-14)
    for r, e in (("n", ne), ("p", pe)):
        assert p.specific_area(r) == pytest.approx(e["Surface area per unit volume [m-1]"],
                                                   rel=1e-13)
        assert getattr(p, f"Rp_{r}") == e["Particle radius [m]"]
        assert getattr(p, f"cs_max_{r}") == e["Maximum concentration [mol.m-3]"]
        assert getattr(p, f"Ds_{r}") == e["Diffusivity [m2.s-1]"]  # T = T_ref: factor 1
        # BPX's conductivity is the effective one (brugg_solid = 0)
        assert p.sigma_eff(r) == e["Conductivity [S.m-1]"]
    assert p.epsf_n == pytest.approx(1 - 0.253991 - 499522 * 4.12e-6 / 3, rel=1e-12)
    assert p.brugg_n == pytest.approx(math.log(0.128) / math.log(0.253991), rel=1e-14)
    cell = d["Cell"]
    assert (p.v_min, p.v_max) == (2.7, 4.2)
    assert p.electrode_area == cell["Electrode area [m2]"]
    assert p.n_electrode_pairs == 34
    assert p.nominal_capacity == 12.5
    assert (p.T, p.c0, p.t_plus) == (298.15, 1000.0, 0.2594)
    # BPX has no thermodynamic factor (1): our product (1 - t+) * 1
    assert p.functions.tdf(np.array([500.0, 1000.0, 2000.0]), p.T) == pytest.approx(0.7406)
    # a 1 A current is 1 / (area * pairs) A/m2
    assert p.current_density(1.0) == pytest.approx(1.0 / (0.016808 * 34), rel=1e-15)


def test_exchange_current_density_matches_the_bpx_definition():
    """BPX: i0 = F K sqrt((c/c0) (cs/cs_max) (1 - cs/cs_max)); ours F k sqrt(c) sqrt(cs
    (cs_max - cs)); at several (c, theta) the two agree (the factor k = K/(cs_max sqrt c0))."""
    d = _doc()["Parameterisation"]
    p = _cell()
    c0 = 1000.0
    for r, sec in (("n", "Negative electrode"), ("p", "Positive electrode")):
        K = d[sec]["Reaction rate constant [mol.m-2.s-1]"]
        csmax = d[sec]["Maximum concentration [mol.m-3]"]
        for c in (300.0, 1000.0, 2500.0):
            for th in (0.05, 0.5, 0.93):
                cs = th * csmax
                i0_bpx = p.F * K * math.sqrt(c / c0 * th * (1 - th))
                i0_ours = p.F * getattr(p, f"k_{r}") * math.sqrt(c) * math.sqrt(
                    csmax - cs) * math.sqrt(cs)
                assert i0_ours == pytest.approx(i0_bpx, rel=1e-13)


def test_functions_evaluate_as_bpx_evaluates_them():
    d = _doc()["Parameterisation"]
    p = _cell()
    th = np.linspace(0.01, 0.99, 41)
    for r, sec in (("n", "Negative electrode"), ("p", "Positive electrode")):
        ref = np.array([_bpx_fn(d[sec]["OCP [V]"])(float(t)) for t in th])
        np.testing.assert_allclose(getattr(p.functions, f"U_{r}")(th, p.T), ref, rtol=0,
                                   atol=1e-10)
    c = np.linspace(100.0, 3000.0, 30)
    for f, key in (("D_e", "Diffusivity [m2.s-1]"), ("kappa_e", "Conductivity [S.m-1]")):
        ref = np.array([_bpx_fn(d["Electrolyte"][key])(float(v)) for v in c])
        np.testing.assert_allclose(getattr(p.functions, f)(c, p.T), ref, rtol=1e-13)


def test_soc_window_is_the_files():
    """SOC 100 %: negative at its maximum, positive at its minimum stoichiometry; SOC 0 %:
    theta_min (ocv_min along the inventory) reproduces the file's minimum negative
    stoichiometry; the positive end is within 2.6e-6 (6.5 uV) of the file's maximum
    (measured; bound 1e-5 / 0.05 mV)."""
    p = _cell()
    assert p.theta_max == pytest.approx(0.75668, rel=1e-15)
    assert p.cs0_p / p.cs_max_p == pytest.approx(0.42424, rel=1e-15)
    assert p.theta_min == pytest.approx(0.005504, rel=1e-9)
    assert p.stoichiometries(100.0) == pytest.approx((0.42424, 0.75668), rel=1e-12)
    mis = window_mismatch(p, _doc())
    assert abs(mis["difference"]) < 1e-5
    assert abs(mis["ocv_difference_V"]) < 5e-5
    # the window's OCVs bracket the cut-offs as bpx checks them (its own evaluation)
    d = _doc()["Parameterisation"]
    u_p, u_n = (_bpx_fn(d[s]["OCP [V]"]) for s in ("Positive electrode", "Negative electrode"))
    assert p.ocv_min == pytest.approx(u_p(mis["theta_p_model"]) - u_n(0.005504), abs=1e-10)


def test_temperature_other_than_reference_applies_arrhenius_and_entropic_terms():
    doc = _doc()
    doc["State"]["Thermal environment"]["Ambient temperature [K]"] = 308.15
    q = parse_bpx(doc).params
    p = _cell()
    R, T, Tr = q.R, 308.15, 298.15

    def arr(ea: float) -> float:
        return math.exp(ea / R * (1 / Tr - 1 / T))

    assert q.T == T
    assert q.Ds_n == pytest.approx(p.Ds_n * arr(30000), rel=1e-13)
    assert q.k_p == pytest.approx(p.k_p * arr(35000), rel=1e-13)
    c = np.array([500.0, 1500.0])
    np.testing.assert_allclose(q.functions.D_e(c, T), p.functions.D_e(c, Tr) * arr(17100),
                               rtol=1e-13)
    th = np.array([0.5, 0.8])
    # positive entropic coefficient -1e-4 V/K: 10 K lower the OCP by 1 mV
    np.testing.assert_allclose(q.functions.U_p(th, T) - p.functions.U_p(th, Tr), -1e-3,
                               atol=1e-12)


# ----- round trips ------------------------------------------------------------------------
def _curve(pp: p2d.P2DParameters, current: float, soc0: float) -> tuple[np.ndarray, ...]:
    sol = p2d.simulate_cc(p2d.P2DCell(pp), current, soc0, v_max=4.2, v_min=2.8, t_max=5000,
                          dt_out=10.0)
    return np.asarray(sol.t), np.asarray(sol.V)


@pytest.mark.parametrize("current_c, soc0", [(-1.0, 100.0), (2.0, 0.0)])
def test_paper_set_bpx_round_trip_gives_the_same_voltage_curve(current_c, soc0):
    """paper -> BPX -> set. Everything but U_n maps exactly (with U_n put back the
    curves agree to 1e-9 V); U_n calls atan, which BPX lacks, so it is written as a table
    (linear-interpolation error <= 1 uV, our B-spline through it 3e-8 V): measured 2.0 uV
    max on the 1C discharge, 1.2 uV on the 2C charge; bound 10 uV (the integrator's
    tolerance is of that order)."""
    p = p2d.P2DParameters()
    doc = to_bpx(p)
    assert isinstance(doc["Parameterisation"]["Negative electrode"]["OCP [V]"], dict)
    q = parse_bpx(doc).params
    I = current_c * p.one_c_current
    ta, va = _curve(p, I, soc0)
    tb, vb = _curve(q, I, soc0)
    assert len(ta) == len(tb) and np.max(np.abs(ta - tb)) < 1e-3
    assert np.max(np.abs(va - vb)) < 1e-5
    exact = q.replace(functions=dataclasses.replace(q.functions, U_n=p.functions.U_n))
    tc, vc = _curve(exact, I, soc0)
    assert len(tc) == len(ta) and np.max(np.abs(vc - va)) < 1e-9


def test_thermodynamic_factor_travels_in_user_defined():
    """Without the User-defined field the file is a BPX cell with tdf = 1 - t+ (6.3 mV
    off in a 1C discharge of the paper cell, measured; docs/bpx.md)."""
    p = p2d.P2DParameters()
    doc = to_bpx(p)
    c = np.linspace(200.0, 3000.0, 15)
    q = parse_bpx(doc).params
    np.testing.assert_allclose(q.functions.tdf(c, p.T), p.functions.tdf(c, p.T), rtol=1e-14)
    del doc["Parameterisation"]["User-defined"][UD_TDF]
    q2 = parse_bpx(doc).params
    assert q2.functions.tdf(c, p.T) == pytest.approx(1 - 0.38)


def _same_document(a, b, path=""):
    """Equal structure and strings; numbers to 1e-14 relative (the tabulated U_n is
    evaluated by the installed numpy's atan/exp: one ulp apart between releases)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), path
        for k in a:
            _same_document(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same_document(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and not isinstance(a, bool):
        assert b == pytest.approx(a, rel=1e-14, abs=0.0), path
    else:
        assert a == b, path


def test_committed_paper_export_is_current():
    doc = json.loads((DATA / "paper_bpx.json").read_text())
    _same_document(doc, json.loads(json.dumps(to_bpx(load_parameter_set("paper")))))


def test_bpx_to_set_to_bpx_gives_the_same_fields():
    orig = _doc()
    again = to_bpx(from_bpx(CELL))
    po, pa = orig["Parameterisation"], again["Parameterisation"]
    for k, v in po["Cell"].items():
        if k in pa["Cell"]:
            assert pa["Cell"][k] == pytest.approx(v, rel=1e-15), k
    assert set(po["Cell"]) - set(pa["Cell"]) == {
        "Specific heat capacity [J.K-1.kg-1]", "Density [kg.m-3]",
        "External surface area [m2]", "Volume [m3]"}  # thermal: not used
    for sec in ("Negative electrode", "Positive electrode", "Separator", "Electrolyte"):
        for k, v in po[sec].items():
            if "activation energy" in k or "Entropic" in k:
                assert k not in pa[sec]  # T = T_ref: no factor, no entropic term
                continue
            w = pa[sec][k]
            if isinstance(v, str):
                x = np.linspace(0.01, 0.99, 25) if "OCP" in k else np.linspace(100, 3000, 25)
                a = [_bpx_fn(v)(float(t)) for t in x]
                b = [_bpx_fn(w)(float(t)) for t in x]
                np.testing.assert_allclose(b, a, rtol=1e-13, atol=1e-13, err_msg=k)
            elif (sec, k) == ("Positive electrode", "Maximum stoichiometry"):
                # our SOC 0 % is the inventory-consistent end (test_soc_window_is_the_files)
                assert w == pytest.approx(v, abs=1e-5)
            else:
                assert w == pytest.approx(v, rel=1e-12), (sec, k)
    assert again["State"]["Initial conditions"]["Initial electrolyte concentration "
                                                "[mol.m-3]"] == 1000.0
    assert again["State"]["Thermal environment"]["Ambient temperature [K]"] == 298.15


# ----- --params / io ----------------------------------------------------------------------
def test_load_p2d_reads_a_bpx_file_as_it_is():
    p = load_p2d(CELL)
    assert p == _cell()
    pset = load_parameter_set(str(CELL))
    assert pset.kind == "P2D" and pset.title.startswith("NMC111")


def test_missing_bpx_package_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "bpx", None)
    with pytest.raises(ParameterFileError, match=r"lionmpc\[bpx\]"):
        load_p2d(CELL)


def test_old_bpx_package_is_refused_with_the_version(monkeypatch):
    monkeypatch.setattr(bpx, "__version__", "0.5.0")
    with pytest.raises(ParameterFileError, match=r"bpx >= 1.1 .*found bpx 0.5.0"):
        load_p2d(CELL)


def _err(doc) -> str:
    with pytest.raises(ParameterFileError) as info:
        parse_bpx(doc, "cell.json")
    msg = str(info.value)
    assert "\n" not in msg
    return msg


def test_malformed_files_give_one_line_errors_naming_the_field():
    cases = []
    d = _doc()
    del d["Parameterisation"]["Negative electrode"]["Porosity"]
    cases.append((d, "Negative electrode > Porosity"))
    d = _doc()
    d["Parameterisation"]["Separator"]["Transport efficiency"] = "lots"
    cases.append((d, "Separator > Transport efficiency"))
    d = _doc()
    d["Parameterisation"]["Positive electrode"]["Transport efficiency"] = 1.2
    cases.append((d, "Positive electrode > Transport efficiency"))
    d = _doc()
    d["Parameterisation"]["Negative electrode"]["Diffusivity [m2.s-1]"] = "3e-14 * x"
    cases.append((d, "Negative electrode > Diffusivity [m2.s-1]: a stoichiometry-dependent"))
    d = _doc()
    d["Parameterisation"]["Negative electrode"]["Surface area per unit volume [m-1]"] = 2e6
    cases.append((d, "Negative electrode > Surface area per unit volume [m-1]"))
    d = _doc()
    d["Parameterisation"]["Electrolyte"]["Conductivity [S.m-1]"] = "atan2(x, 1)"
    cases.append((d, "Electrolyte > Conductivity [S.m-1]"))
    d = _doc()
    d["Parameterisation"]["Positive electrode"]["OCP [V]"] = "3.0 + x"
    cases.append((d, "Positive electrode > OCP [V]"))
    d = _doc()
    # a syntax error that bpx's own parser lets through its validator (pyparsing)
    d["Parameterisation"]["Positive electrode"]["Entropic change coefficient [V.K-1]"] = "exp(x"
    cases.append((d, "Positive electrode > Entropic change coefficient [V.K-1]: the "
                     "expression does not parse"))
    d = _doc()
    d["Parameterisation"]["Positive electrode"]["OCP [V]"] = "3.0 + foo(x)"
    cases.append((d, "Positive electrode > OCP [V]: rejected by the bpx package: NameError"))
    d = _doc()
    d["Parameterisation"]["Cell"]["Bogus [m]"] = 1.0
    cases.append((d, "Parameterisation > Cell > Bogus [m]: Extra inputs are not permitted"))
    d = _doc()
    d["Header"]["Model"] = "SPM"
    cases.append((d, "Header > Model"))
    d = _doc()
    d["Parameterisation"]["Cell"]["Lower voltage cut-off [V]"] = 0.2
    cases.append((d, "Cell > Lower voltage cut-off [V]"))
    for doc, expect in cases:
        msg = _err(doc)
        assert msg.startswith("cell.json: ") and expect in msg, (expect, msg)


def _leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, (*path, k))
    yield path


LEAVES = [p for p in _leaves(_doc()) if p]
VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.sampled_from(["x", "exp(x", "1/0*x", "x**1e9", "tanh(x)", "sqrt(x)", "__import__"]),
    st.lists(st.floats(0, 1), max_size=3), st.just({"x": [0, 1], "y": [1]}),
    st.just({"x": [0, 0.5, 0.7, 1], "y": [1, 0.5, 0.2, 0]}),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(path=st.sampled_from(LEAVES), value=VALUES, delete=st.booleans())
def test_random_field_perturbations_load_or_raise_parameter_file_error(path, value, delete):
    doc = _doc()
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if delete:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            pset = parse_bpx(doc, "f.json")
        except ParameterFileError as err:
            assert "\n" not in str(err) and str(err).startswith("f.json: ")
            return
    assert isinstance(pset.params, p2d.P2DParameters)


# ----- validation against PyBaMM's DFN (committed curves) -----------------------------------
HEADER = json.loads((DATA / "bpx_reference.json").read_text())
#: seconds after each current step excluded from the comparison: at the instant of a
#: step the voltage jumps with the particle-surface concentration, whose value at t = 0+
#: depends on the radial resolution (21 mV at t = 0 of the 2C charge with n_r = 10,
#: 0.3 mV 1 s later)
STEP_SKIP_S = 1.0


def _ours(name: str, n: int) -> tuple[np.ndarray, np.ndarray, str]:
    s = HEADER["protocols"][name]
    p = _cell()
    area = p.total_electrode_area
    cell = p2d.P2DCell(p, p2d.P2DDiscretization(n_p=n, n_s=n, n_n=n))
    if "profile" in s:
        sol = p2d.simulate_profile(cell, [d for _, d in s["profile"]],
                                   [-c / area for c, _ in s["profile"]], s["soc0_percent"],
                                   dt_out=1.0)
    else:
        sol = p2d.simulate_cc(cell, -s["current_A"] / area, s["soc0_percent"],
                              v_max=p.v_max, v_min=p.v_min, t_max=1.2 * s["t_end_s"],
                              dt_out=1.0)
    return np.asarray(sol.t), np.asarray(sol.V), sol.reason


def compare(name: str, n: int) -> dict[str, float]:
    """RMS/max voltage difference [mV] on the reference's times (t >= 1 s after every
    current step, up to the earlier end) and the capacity error [%]."""
    s = HEADER["protocols"][name]
    ref = pd.read_csv(DATA / s["csv"])
    t, v, reason = _ours(name, n)
    tr = ref["Time [s]"].to_numpy()
    cur = ref["Current [A]"].to_numpy()
    steps = np.concatenate([[0.0], tr[1:][np.abs(np.diff(cur)) > 1e-9]])
    ok = np.ones(tr.shape, bool)
    for ts in steps:
        ok &= ~((tr >= ts - 1e-9) & (tr < ts + STEP_SKIP_S))
    ok &= tr <= min(tr[-1], t[-1])
    d = np.interp(tr[ok], t, v) - ref["Cell voltage [V]"].to_numpy()[ok]
    out = {"rms_mV": 1e3 * float(np.sqrt(np.mean(d**2))),
           "max_mV": 1e3 * float(np.max(np.abs(d))), "reason": reason}
    if "capacity_Ah" in s:
        out["capacity_pct"] = 100 * (abs(s["current_A"]) * t[-1] / 3600 / s["capacity_Ah"] - 1)
    return out


#: protocol -> (V RMS, V max [mV], |capacity| [%]) bounds at the default discretization
#: (3 points per region, full radial model with 10 points). Measured (docs/bpx.md):
#: 1C discharge 0.064 / 0.157 mV, +0.0006 %; 2C charge 0.138 / 0.290 mV, -0.0126 %;
#: pulse 0.088 / 0.249 mV. Bounds: 1.3x measured + 0.1 mV (capacity 1.3x + 0.005 %), the
#: margin covering integrator tolerances and CasADi/SUNDIALS versions; a regression of a
#: few tenths of a millivolt fails.
BOUNDS = {
    "discharge_1C": (0.19, 0.31, 0.006),
    "charge_2C": (0.28, 0.48, 0.022),
    "pulse": (0.22, 0.43, None),
}


def test_reference_is_converged_and_consistent():
    for name, s in HEADER["protocols"].items():
        ref = pd.read_csv(DATA / s["csv"])
        assert len(ref) == s["rows"] and (DATA / s["csv"]).stat().st_size < 100_000
        conv = s["convergence"]
        assert conv["max_V_mV"] < 0.5, name
        if "capacity_Ah" in s:
            v_cut = 2.7 if s["current_A"] > 0 else 4.2
            assert ref["Cell voltage [V]"].iloc[-1] == pytest.approx(v_cut, abs=1e-6)
            assert abs(conv["capacity_rel_diff"]) < 1e-4


@pytest.mark.parametrize("name", list(BOUNDS))
def test_p2d_default_discretization_matches_pybamm_dfn_on_the_bpx_cell(name, capsys):
    res = compare(name, 3)
    with capsys.disabled():
        print(f"\n[bpx cell vs PyBaMM] {name}, N=3: {res}")
    rms, vmax, cap = BOUNDS[name]
    expected = {"discharge_1C": "v_min reached", "charge_2C": "v_max reached",
                "pulse": "end of profile"}[name]
    assert res["reason"] == expected
    assert res["rms_mV"] <= rms and res["max_mV"] <= vmax
    if cap is not None:
        assert abs(res["capacity_pct"]) <= cap


def test_fewer_points_are_measurably_worse():
    """N = 1 is outside the 2 mV RMS target on the 2C charge (measured 5.8 mV), N = 2
    within it: the comparison resolves the discretization error."""
    assert compare("charge_2C", 1)["rms_mV"] > 2.0
    assert compare("charge_2C", 2)["rms_mV"] <= 2.0


@pytest.mark.pybamm
def test_pybamm_reads_the_same_cell():
    """PyBaMM's own BPX reader gives the quantities our mapping gives (conventions:
    effective conductivity, k, active fraction, Bruggeman)."""
    pybamm = pytest.importorskip("pybamm")
    pv = pybamm.ParameterValues.create_from_bpx(str(CELL))
    p = _cell()
    assert pv["Negative electrode Bruggeman coefficient (electrode)"] == 0
    assert pv["Negative electrode conductivity [S.m-1]"] == p.sigma_eff("n")
    assert pv["Negative electrode active material volume fraction"] == pytest.approx(
        p.solid_fraction("n"), rel=1e-13)
    assert pv["Separator Bruggeman coefficient (electrolyte)"] == pytest.approx(p.brugg_s,
                                                                              rel=1e-14)
    assert pv["Initial concentration in electrolyte [mol.m-3]"] == p.c0
    j0 = pv["Positive electrode exchange-current density [A.m-2]"]
    cs = 0.6 * p.cs_max_p
    val = pv.evaluate(j0(pybamm.Scalar(800.0), pybamm.Scalar(cs), pybamm.Scalar(p.cs_max_p),
                         pybamm.Scalar(p.T)))
    ours = p.F * p.k_p * math.sqrt(800.0) * math.sqrt(cs * (p.cs_max_p - cs))
    assert float(val) == pytest.approx(ours, rel=1e-12)


def test_copy_of_doc_is_not_mutated():
    doc = _doc()
    before = copy.deepcopy(doc)
    parse_bpx(doc)
    assert doc == before
