"""The shipped paper sets: equal to the dataclass tables, bit-identical functions, and the
model built from a file reproduces the voltage curve of the built-in set exactly."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import paper_reference as ref
import pytest

from lionmpc.models.p2d import P2DCell, P2DParameters, simulate_cc, simulate_cccv
from lionmpc.models.thinfilm import ThinFilmParameters
from lionmpc.params import (
    Table1D,
    check_p2d_functions,
    load_p2d,
    load_parameter_set,
    paper_functions,
    resolve,
    save_parameter_set,
)

REFERENCE = {  # field -> (hand-written Table AII function, is an OCP)
    "U_p": (ref.U_p, True),
    "U_n": (ref.U_n, True),
    "D_e": (ref.electrolyte_diffusivity, False),
    "kappa_e": (ref.electrolyte_conductivity, False),
    "tdf": (ref.thermodynamic_factor, False),
}


def test_shipped_sets_equal_the_dataclass_tables() -> None:
    assert load_p2d("paper") == P2DParameters.table_aiii() == P2DParameters()
    assert load_p2d("paper") == P2DParameters.table_aiv_plant()
    assert load_p2d("paper-controller") == P2DParameters.table_aiv_model()
    assert load_parameter_set("thinfilm").params == ThinFilmParameters()
    assert P2DParameters().functions is paper_functions()


def test_parameters_save_and_from_file(tmp_path: Path) -> None:
    p = P2DParameters.table_aiv_model().replace(T=310.0)
    path = p.save(tmp_path / "warm.json", title="warm controller model")
    assert P2DParameters.from_file(path) == p
    assert load_parameter_set(path).title == "warm controller model"
    assert P2DParameters.from_file("paper-controller") == P2DParameters.table_aiv_model()


def test_shipped_files_are_package_data() -> None:
    for name in ("paper", "paper-controller", "thinfilm"):
        path = resolve(name)
        assert path.is_file() and path.parent.name == "data"
        assert path.parent.parent.name == "params"


def test_paper_functions_pass_their_checks() -> None:
    check_p2d_functions(P2DParameters())
    check_p2d_functions(P2DParameters.table_aiv_model())


@pytest.mark.parametrize("name", list(REFERENCE))
def test_paper_expressions_are_bit_identical_to_the_hand_written_functions(name) -> None:
    """Floats, arrays and the CasADi graph: the same operations in the same order, so
    the results are equal to the last bit and the SX expressions print identically."""
    fun, ocp = REFERENCE[name]
    mine = getattr(paper_functions(), name)
    T = 298.15
    if ocp:
        pts = np.concatenate([np.linspace(1e-4, 1 - 1e-4, 2001), [0.0062209768, 0.79]])

        def theirs(v):
            return fun(v)
    else:
        pts = np.linspace(50.0, 4000.0, 2001)

        def theirs(v):
            return fun(v, T)
    np.testing.assert_array_equal(mine(pts, T), theirs(pts))
    for v in pts[::97]:
        a, b = mine(float(v), T), theirs(float(v))
        assert a == b and isinstance(a, float)
    s = ca.SX.sym("s", 3)
    if name != "tdf":  # tdf: the file writes sqrt(c) twice where the Python code reused
        # one variable, so the graph has two equal sqrt nodes (values still identical)
        assert str(mine(s, T)) == str(theirs(s))
    f_mine = ca.Function("a", [s], [mine(s, T)])
    f_ref = ca.Function("b", [s], [theirs(s)])
    for k in range(0, pts.size - 3, 41):
        x = pts[k:k + 3]
        np.testing.assert_array_equal(np.asarray(f_mine(x)), np.asarray(f_ref(x)))


def test_functions_must_be_a_function_set() -> None:
    with pytest.raises(TypeError, match=r"P2DParameters\.functions must be P2DFunctions"):
        P2DParameters(functions=1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"P2DFunctions.U_p must be a function of "
                                         r"\(theta, T\), got \(c, T\)"):
        dataclasses.replace(paper_functions(), U_p=paper_functions().D_e)


def test_cccv_round_trip_through_a_file_is_bit_identical(tmp_path: Path) -> None:
    """Paper set -> file -> set -> the 3C CC-CV charge of the issue: identical voltage
    curves (array_equal: the same numbers and functions build the same SX graph)."""
    path = save_parameter_set(P2DParameters(), tmp_path / "paper.json")
    loaded = load_p2d(path)
    runs = [simulate_cccv(P2DCell(p), 63.0, 4.2, 0.0, i_cut=1.0, dt_out=10.0)
            for p in (P2DParameters(), loaded)]
    assert runs[0].reason == runs[1].reason == "i_cut reached"
    np.testing.assert_array_equal(runs[0].t, runs[1].t)
    np.testing.assert_array_equal(runs[0].V, runs[1].V)


def test_model_reads_its_functions_from_the_set() -> None:
    """A set whose OCPs are tables of the paper's OCPs gives (almost) the paper's curve,
    and changing the set's conductivity changes the voltage: nothing comes from module
    constants.

    Tables: U_p on 201 uniform points, U_n on 400 points graded towards theta = 0 (its
    exp(-665.8 theta) term). Measured: max |dV| 0.06 mV over the 3C charge to 4.2 V;
    tolerance 0.5 mV (the B-spline's interpolation error of the steep graphite OCP; a
    table that missed the OCP, e.g. extrapolating 0 V, is volts off).
    """
    base = P2DParameters()
    f = base.functions
    th_p = np.linspace(0.0, 1.0, 201)
    th_n = np.concatenate([[0.0], np.geomspace(1e-5, 1.0, 399)])
    tab = dataclasses.replace(
        f, U_p=Table1D(tuple(th_p), tuple(f.U_p(th_p, base.T)), ("theta", "T")),
        U_n=Table1D(tuple(th_n), tuple(f.U_n(th_n, base.T)), ("theta", "T")))
    runs = {}
    for label, p in (("expr", base), ("table", base.replace(functions=tab))):
        runs[label] = simulate_cc(P2DCell(p), 63.0, 0.0, v_max=4.2, dt_out=10.0)
    a, b = runs["expr"], runs["table"]
    assert a.reason == b.reason == "v_max reached"
    t = np.arange(0.0, min(a.t[-1], b.t[-1]), 10.0)
    dv = np.abs(np.interp(t, a.t, a.V) - np.interp(t, b.t, b.V))
    assert np.max(dv) < 5e-4
    # the conductivity is read from the set: halving it raises the charging voltage
    half = dataclasses.replace(f, kappa_e=type(f.kappa_e)("0.5 * (" + f.kappa_e.text + ")",
                                                          ("c", "T")))
    c = simulate_cc(P2DCell(base.replace(functions=half)), 63.0, 0.0, v_max=4.2, t_max=300.0,
                    dt_out=10.0)
    k = np.searchsorted(a.t, 300.0)
    assert c.V[-1] - a.V[k] > 1e-3
