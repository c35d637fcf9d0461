"""PyBaMM interoperability (lionmpc.params.pybamm): conversion both ways.

Independent references: PyBaMM's own parameter functions evaluated directly on floats
(the functions of its parameter files, not our converted text), its electrode-SOH
solver, and its DFN run on its own parameter set. Tests that need PyBaMM are marked
``pybamm`` and skip without it; the shipped files and the missing-extra message are
tested without PyBaMM.

Tolerances (measured when written, plus margin): converted functions agree with
PyBaMM's to <= 4e-15 relative (round-off of the reordered tree; tests: 1e-12);
numbers to <= 1e-15 relative (tests: 1e-12); lionmpc's theta_min vs PyBaMM's x_0:
5e-17 (Chen2020), 9e-14 (Marquis2019, repaired OCP) (tests: 1e-9, the electrode-SOH
solver's own tolerance); Chen2020 -> lionmpc -> PyBaMM DFN vs Chen2020's own DFN:
5.6e-9 V max on a 1C discharge (test: 1e-6 V, a margin for the IDAKLU step sequence).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from lionmpc.models import p2d
from lionmpc.params import check_p2d_functions, load_parameter_set
from lionmpc.params.tables import Table1D

T_REF = 298.15


def _pb():
    return pytest.importorskip("pybamm")


def _float_eval(value, *args):
    """A PyBaMM parameter (number or function) evaluated directly on floats."""
    pybamm = sys.modules["pybamm"]
    if not callable(value):
        return float(value)
    out = value(*args)
    return float(out.evaluate()) if isinstance(out, pybamm.Symbol) else float(out)


# ----- without PyBaMM ----------------------------------------------------------------------
def test_missing_pybamm_names_the_extra(monkeypatch):
    from lionmpc.params import pybamm as bridge

    monkeypatch.setitem(sys.modules, "pybamm", None)  # "import pybamm" raises ImportError
    with pytest.raises(ImportError, match=r"lionmpc\[pybamm\]"):
        bridge.from_pybamm("Chen2020")
    with pytest.raises(ImportError, match=r"lionmpc\[pybamm\]"):
        bridge.to_pybamm(p2d.P2DParameters())


@pytest.mark.parametrize("name", ["chen2020", "marquis2019"])
def test_shipped_pybamm_sets_load_and_validate_without_pybamm(name, monkeypatch):
    monkeypatch.setitem(sys.modules, "pybamm", None)
    pset = load_parameter_set(name)  # validates, the OCP monotonicity check included
    p = pset.params
    check_p2d_functions(p)
    assert "PyBaMM" in pset.references
    # SOC 100 % OCV is the set's upper cut-off, SOC 0 % its lower one (PyBaMM's window)
    assert p.ocv_at_soc(100.0) == pytest.approx(p.v_max, abs=1e-6)
    assert p.ocv_at_soc(0.0) == pytest.approx(p.v_min, abs=1e-9)


# ----- PyBaMM -> lionmpc --------------------------------------------------------------------
@pytest.mark.pybamm
def test_chen2020_numbers_by_name():
    pybamm = _pb()
    from lionmpc.params.pybamm import convert_pybamm

    pv = pybamm.ParameterValues("Chen2020")
    conv = convert_pybamm("Chen2020")
    p = conv.params
    F = pybamm.constants.F.value
    assert p.l_n == pv["Negative electrode thickness [m]"] == 8.52e-5
    assert p.eps_s == 0.47 and p.epsf_n == 0.0 and p.epsf_p == 0.0
    assert p.cs_max_p == 63104.0 and p.Rp_n == 5.86e-6
    assert p.Ds_n == 3.3e-14 and p.Ds_p == 4e-15
    assert p.sigma_n == 215.0 and p.brugg_solid_n == 0.0
    assert p.t_plus == 0.2594 and p.c0 == 1000.0
    R = pybamm.constants.R.value
    assert p.F == F
    assert p.R == R
    # j0 = m_ref c_e^0.5 cs^0.5 (cs_max - cs)^0.5 with m_ref of the parameter file
    assert p.k_n == pytest.approx(6.48e-7 / F, rel=1e-12)
    assert p.k_p == pytest.approx(3.42e-6 / F, rel=1e-12)
    assert (p.v_min, p.v_max, p.ocv_min) == (2.5, 4.2, 2.5)
    assert p.electrode_area == pytest.approx(0.065 * 1.58, rel=1e-15)
    assert p.nominal_capacity == 5.0 and p.n_electrode_pairs == 1
    # tdf = (1 - t+) x PyBaMM's thermodynamic factor (1)
    assert p.functions.tdf(1000.0, T_REF) == pytest.approx(1 - 0.2594, rel=1e-15)


@pytest.mark.pybamm
@pytest.mark.parametrize("name", ["Chen2020", "Marquis2019"])
def test_converted_functions_equal_pybamm_functions(name):
    pybamm = _pb()
    from lionmpc.params.pybamm import convert_pybamm

    pv = pybamm.ParameterValues(name)
    p = convert_pybamm(name, repair_ocp=True).params
    T_set = pv["Reference temperature [K]"]
    for fld, dom in (("U_p", "Positive"), ("U_n", "Negative")):
        fun = getattr(p.functions, fld)
        if isinstance(fun, Table1D):
            continue  # the repaired Marquis2019 graphite OCP: see the repair test
        for T in (T_REF, 318.15):  # entropic term (T - T_ref) dU/dT (Marquis2019)
            for th in np.linspace(0.02, 0.98, 25):
                ref = _float_eval(pv[f"{dom} electrode OCP [V]"], th) + (T - T_set) * _float_eval(
                    pv[f"{dom} electrode OCP entropic change [V.K-1]"], th)
                assert fun(th, T) == pytest.approx(ref, rel=1e-12, abs=1e-13)
    for fld, key in (("D_e", "Electrolyte diffusivity [m2.s-1]"),
                     ("kappa_e", "Electrolyte conductivity [S.m-1]")):
        for T in (273.15, T_REF, 318.15):  # Arrhenius factors stay T-dependent
            for c in np.linspace(50.0, 3000.0, 25):
                ref = _float_eval(pv[key], c, T)
                assert getattr(p.functions, fld)(c, T) == pytest.approx(ref, rel=1e-12)


@pytest.mark.pybamm
def test_marquis2019_arrhenius_numbers_at_the_set_temperature():
    pybamm = _pb()
    from lionmpc.params.pybamm import from_pybamm

    pv = pybamm.ParameterValues("Marquis2019")
    F = pybamm.constants.F.value
    for T in (T_REF, 308.15):
        p = from_pybamm("Marquis2019", temperature=T, repair_ocp=True)
        assert p.T == T
        assert p.Ds_n == pytest.approx(_float_eval(
            pv["Negative particle diffusivity [m2.s-1]"], 0.5, T), rel=1e-12)
        cs_max = p.cs_max_p
        j0 = _float_eval(pv["Positive electrode exchange-current density [A.m-2]"],
                         1000.0, 0.3 * cs_max, cs_max, T)
        assert p.k_p == pytest.approx(j0 / (F * np.sqrt(1000.0 * 0.3 * cs_max * 0.7 * cs_max)),
                                      rel=1e-12)
    # PyBaMM: sigma_pb (1 - eps)^1.5 with 1 - eps = active + filler; ours: (active)^1.5
    p = from_pybamm("Marquis2019", repair_ocp=True)
    assert p.sigma_eff("n") == pytest.approx(100.0 * (1 - 0.3) ** 1.5, rel=1e-14)
    assert p.sigma_eff("p") == pytest.approx(10.0 * (1 - 0.3) ** 1.5, rel=1e-14)


@pytest.mark.pybamm
@pytest.mark.parametrize("name", ["Chen2020", "Marquis2019"])
def test_soc_window_is_pybamms_electrode_soh(name):
    pybamm = _pb()
    from lionmpc.params.pybamm import convert_pybamm

    pv = pybamm.ParameterValues(name)
    x0, x100, y100, y0 = pybamm.lithium_ion.get_min_max_stoichiometries(pv)
    p = convert_pybamm(name, repair_ocp=True).params
    assert p.theta_max == pytest.approx(x100, rel=1e-12)
    assert p.cs0_p / p.cs_max_p == pytest.approx(y100, rel=1e-12)
    assert p.theta_min == pytest.approx(x0, abs=1e-9)
    assert p.theta_p_of_theta_n(p.theta_min) == pytest.approx(y0, abs=1e-9)


@pytest.mark.pybamm
def test_non_monotone_ocp_raises_or_is_repaired():
    _pb()
    from lionmpc.params.pybamm import convert_pybamm

    with pytest.raises(ValueError, match=r"U_n: .*not strictly decreasing.*0\.313"):
        convert_pybamm("Marquis2019")
    conv = convert_pybamm("Marquis2019", repair_ocp=True)
    assert isinstance(conv.params.functions.U_n, Table1D)
    check_p2d_functions(conv.params)  # what the loader checks
    # the deviation is measured and stated: <= 0.1 mV (72 uV when written)
    assert 1e-6 < conv.table_errors["U_n"] < 1e-4
    assert any("bridged" in n for n in conv.notes)


@pytest.mark.pybamm
def test_ecker2015_fails_loudly_on_its_stoichiometry_dependent_diffusivity():
    _pb()
    from lionmpc.params.pybamm import from_pybamm

    with pytest.raises(ValueError, match=r"diffusivity.*nco_diffusivity_Ecker2015.*not "
                                         r"constant"):
        from_pybamm("Ecker2015")


@pytest.mark.pybamm
def test_interpolant_ocp_is_tabulated_with_its_error_reported():
    pybamm = _pb()
    from lionmpc.params.pybamm import convert_pybamm

    pv = pybamm.ParameterValues("Chen2020")
    exact = pv["Positive electrode OCP [V]"]
    x = np.linspace(0.0, 1.0, 201)
    y = np.array([_float_eval(exact, v) for v in x])

    def ocp_table(sto):
        return pybamm.Interpolant(x, y, sto, name="U_p_data", interpolator="cubic")

    pv.update({"Positive electrode OCP [V]": ocp_table})
    conv = convert_pybamm(pv)
    table = conv.params.functions.U_p
    assert isinstance(table, Table1D)
    note = next(n for n in conv.notes if n.startswith("U_p"))
    assert "Interpolant" in note and "tabulated" in note
    # the reported error is what it is against PyBaMM's own interpolant
    th = np.linspace(0.27, 0.85, 301)
    ref = pybamm.Interpolant(x, y, pybamm.InputParameter("s"), interpolator="cubic")
    ref_v = np.array([ref.evaluate(inputs={"s": v}).item() for v in th])
    err = float(np.max(np.abs(table(th) - ref_v)))
    assert err <= 1.5 * conv.table_errors["U_p"] + 1e-9
    assert conv.table_errors["U_p"] < 1e-4


@pytest.mark.pybamm
def test_exchange_current_of_another_form_is_an_error_naming_it():
    pybamm = _pb()
    from lionmpc.params.pybamm import from_pybamm

    pv = pybamm.ParameterValues("Chen2020")

    def j0_power(c_e, c_s_surf, c_s_max, T):
        return 1e-6 * c_e**0.6 * c_s_surf**0.5 * (c_s_max - c_s_surf) ** 0.5

    pv.update({"Negative electrode exchange-current density [A.m-2]": j0_power})
    with pytest.raises(ValueError, match=r"j0_power.*not of the form F k c_e\^0\.5"):
        from_pybamm(pv)


@pytest.mark.pybamm
def test_unsupported_settings_are_refused():
    pybamm = _pb()
    from lionmpc.params.pybamm import from_pybamm

    pv = pybamm.ParameterValues("Chen2020")
    pv.update({"Contact resistance [Ohm]": 0.01})
    with pytest.raises(ValueError, match="Contact resistance"):
        from_pybamm(pv)


# ----- lionmpc -> PyBaMM -> lionmpc ---------------------------------------------------------
@pytest.mark.pybamm
def test_paper_set_round_trip_through_pybamm():
    _pb()
    from lionmpc.params.pybamm import convert_pybamm, pybamm_constants, to_pybamm

    p = p2d.P2DParameters()
    with pybamm_constants(p.F, p.R):
        q = convert_pybamm(to_pybamm(p, soc=37.0)).params
    a, b = p.as_dict(), q.as_dict()
    # a per-m^2 cell goes to PyBaMM as 1 m^2 of electrode with its window's capacity
    assert b.pop("electrode_area") == 1.0 and a.pop("electrode_area") is None
    assert b.pop("nominal_capacity") == pytest.approx(p.capacity_Ah_per_m2, rel=1e-12)
    a.pop("nominal_capacity")
    for k, v in a.items():
        assert b[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k
    th = np.linspace(0.005, 0.995, 199)
    c = np.linspace(100.0, 3600.0, 199)
    for T in (283.15, 298.15):
        for f in ("U_p", "U_n"):
            np.testing.assert_allclose(getattr(q.functions, f)(th, T),
                                       getattr(p.functions, f)(th, T), rtol=1e-12, atol=0)
        for f in ("D_e", "kappa_e", "tdf"):
            np.testing.assert_allclose(getattr(q.functions, f)(c, T),
                                       getattr(p.functions, f)(c, T), rtol=1e-12, atol=0)


@pytest.mark.pybamm
def test_chen2020_through_lionmpc_runs_like_chen2020_in_pybamms_dfn():
    pybamm = _pb()
    from lionmpc.params.pybamm import from_pybamm, to_pybamm

    p = from_pybamm("Chen2020")
    th_p, th_n = p.stoichiometries(100.0)
    own = pybamm.ParameterValues("Chen2020")
    own.update({"Initial concentration in negative electrode [mol.m-3]": th_n * p.cs_max_n,
                "Initial concentration in positive electrode [mol.m-3]": th_p * p.cs_max_p,
                "Current function [A]": p.one_c_current * p.total_electrode_area})
    ours = to_pybamm(p, soc=100.0, current_density=-p.one_c_current)
    sols = []
    for pv in (own, ours):
        model = pybamm.lithium_ion.DFN(options={"thermal": "isothermal"})
        sim = pybamm.Simulation(model, parameter_values=pv,
                                solver=pybamm.IDAKLUSolver(rtol=1e-9, atol=1e-9))
        sols.append(sim.solve([0.0, 4000.0]))
    assert "Minimum voltage" in str(sols[0].termination)
    t_end = [float(s.t[-1]) for s in sols]
    assert t_end[1] == pytest.approx(t_end[0], rel=1e-9)
    t = np.linspace(0.0, min(t_end), 400)
    dv = sols[1]["Voltage [V]"](t) - sols[0]["Voltage [V]"](t)
    assert np.max(np.abs(dv)) < 1e-6


@pytest.mark.pybamm
def test_exported_table_is_the_same_b_spline_in_pybamm():
    """marquis2019's tabulated graphite OCP becomes a PyBaMM cubic Interpolant, which
    PyBaMM evaluates with CasADi's B-spline: the same function (2e-16 V measured)."""
    pybamm = _pb()
    import casadi as ca

    from lionmpc.params import load_p2d
    from lionmpc.params.pybamm import to_pybamm

    p = load_p2d("marquis2019")
    assert isinstance(p.functions.U_n, Table1D)
    pv = to_pybamm(p, soc=50.0)
    s = pybamm.InputParameter("s")
    sym = pv.process_symbol(pv["Negative electrode OCP [V]"](s))
    x = ca.MX.sym("x")
    f = ca.Function("f", [x], [sym.to_casadi(inputs={"s": x})])
    th = np.linspace(p.theta_min, p.theta_max, 301)
    got = np.array([float(f(t)) for t in th])
    np.testing.assert_allclose(got, p.U_n(th), rtol=0, atol=1e-12)


def _random_trees():
    from hypothesis import strategies as st

    leaves = st.one_of(st.just("theta"), st.floats(-3.0, 3.0, allow_nan=False))
    unary = ("exp", "tanh", "atan", "sinh", "cosh", "neg", "abs", "sqrt_abs", "log_abs")
    binary = ("+", "-", "*", "/", "**2")

    def extend(children):
        return st.one_of(
            st.tuples(st.sampled_from(unary), children),
            st.tuples(st.sampled_from(binary), children, children),
        )

    return st.recursive(leaves, extend, max_leaves=8)


def _build(tree, theta, lib):
    if isinstance(tree, str):
        return theta
    if isinstance(tree, float):
        return tree
    op, *args = tree
    vals = [_build(a, theta, lib) for a in args]
    if op == "neg":
        return -vals[0]
    if op in ("exp", "tanh", "atan", "sinh", "cosh"):
        return lib[op](vals[0] * 0.3)  # keep exp/sinh/cosh in range
    if op == "abs":
        return lib["abs"](vals[0])
    if op == "sqrt_abs":
        return lib["sqrt"](lib["abs"](vals[0]) + 0.5)
    if op == "log_abs":
        return lib["log"](lib["abs"](vals[0]) + 0.5)
    a, b = vals
    if op == "+":
        return a + b
    if op == "-":
        return a - b
    if op == "*":
        return a * b
    if op == "/":
        return a / (b * b + 1.0)
    return a**2


@pytest.mark.pybamm
def test_random_pybamm_trees_convert_to_the_same_function():
    """Property: any tree of PyBaMM nodes in our grammar converts to text whose value
    equals PyBaMM's own CasADi evaluation of the tree (10 random stoichiometries)."""
    pybamm = _pb()
    import casadi as ca
    from hypothesis import given, settings

    from lionmpc.params.expressions import Expression
    from lionmpc.params.pybamm import symbol_to_text

    lib = {"exp": pybamm.exp, "tanh": pybamm.tanh, "atan": pybamm.arctan,
           "sinh": pybamm.sinh, "cosh": pybamm.cosh, "abs": pybamm.AbsoluteValue,
           "sqrt": pybamm.sqrt, "log": pybamm.log}
    th = np.linspace(0.01, 0.99, 10)

    @settings(max_examples=60, deadline=None)
    @given(_random_trees())
    def check(tree):
        sym = _build(tree, pybamm.InputParameter("theta"), lib)
        if not isinstance(sym, pybamm.Symbol):
            return  # a plain number: nothing of PyBaMM's to convert
        x = ca.MX.sym("x")
        f = ca.Function("f", [x], [sym.to_casadi(inputs={"theta": x})])
        ref = np.array([float(f(t)) for t in th])
        expr = Expression(symbol_to_text(sym, {"theta": "theta"}), ("theta", "T"))
        got = np.asarray(expr(th, 298.15), dtype=float) * np.ones_like(th)
        finite = np.isfinite(ref)
        assert np.array_equal(finite, np.isfinite(got))
        np.testing.assert_allclose(got[finite], ref[finite], rtol=1e-12, atol=1e-12)

    check()


@pytest.mark.pybamm
@pytest.mark.parametrize(("shipped", "name"), [("chen2020", "Chen2020"),
                                               ("marquis2019", "Marquis2019")])
def test_shipped_sets_are_a_fresh_conversion(shipped, name):
    """The shipped files are what the converter gives today (regenerate them with
    tests/data/generate_pybamm_sets.py if PyBaMM's set changes)."""
    _pb()
    from lionmpc.params import load_p2d
    from lionmpc.params.pybamm import from_pybamm

    ship, fresh = load_p2d(shipped), from_pybamm(name, repair_ocp=True)
    for k, v in ship.as_dict().items():
        assert fresh.as_dict()[k] == pytest.approx(v, rel=1e-12), k
    th = np.linspace(ship.stoichiometries(0.0)[1], ship.theta_max, 101)
    c = np.linspace(100.0, 3000.0, 101)
    for f in ("U_n", "U_p"):
        np.testing.assert_allclose(getattr(fresh.functions, f)(th, ship.T),
                                   getattr(ship.functions, f)(th, ship.T), rtol=1e-12)
    for f in ("D_e", "kappa_e", "tdf"):
        np.testing.assert_allclose(getattr(fresh.functions, f)(c, ship.T),
                                   getattr(ship.functions, f)(c, ship.T), rtol=1e-12)


@pytest.mark.pybamm
def test_to_pybamm_refuses_bad_arguments_before_building():
    _pb()
    from lionmpc.params.pybamm import to_pybamm

    p = p2d.P2DParameters()
    with pytest.raises(ValueError, match="current_density"):
        to_pybamm(p, current_density=float("nan"))
    with pytest.raises(ValueError, match="soc"):
        to_pybamm(p, soc=120.0)
    with pytest.raises(TypeError, match="P2DParameters"):
        to_pybamm({"l_p": 1e-5})
