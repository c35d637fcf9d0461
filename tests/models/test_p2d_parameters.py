"""P2D parameters, properties and collocation matrices."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from lionmpc.models.p2d import P2DParameters
from lionmpc.models.p2d import properties as props
from lionmpc.models.p2d.discretization import (
    P2DDiscretization,
    RadialGrid,
    RegionGrid,
)


def test_soc_window_matches_spec() -> None:
    p = P2DParameters()
    # SPEC: theta_min about 0.0062, theta_p about 0.980, capacity about 20.8 Ah/m^2
    assert p.theta_min == pytest.approx(0.0062, abs=2e-4)
    assert p.theta_p_of_theta_n(p.theta_min) == pytest.approx(0.980, abs=2e-3)
    assert p.capacity_Ah_per_m2 == pytest.approx(20.8, abs=0.1)
    # the root is an OCV of exactly ocv_min (root-finder tolerance)
    assert p.ocv_at_soc(0.0) == pytest.approx(2.8, abs=1e-9)
    # Table AIII state is SOC 100, OCV about 4.170 V
    th_p, th_n = p.stoichiometries(100.0)
    assert th_n == pytest.approx(24578 / 31080, rel=1e-12)
    assert th_p == pytest.approx(18646 / 51830, rel=1e-12)
    assert p.ocv_at_soc(100.0) == pytest.approx(4.170, abs=1e-3)


def test_ocv_monotone_in_soc() -> None:
    p = P2DParameters()
    v = [p.ocv_at_soc(s) for s in np.linspace(0, 100, 51)]
    assert np.all(np.diff(v) > 0)


def test_table_aiv_model() -> None:
    m = P2DParameters.table_aiv_model()
    assert (m.Ds_p, m.k_p) == (2.4e-14, 7.567e-10)
    assert P2DParameters.table_aiv_plant() == P2DParameters()


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"l_p": -1e-6}, r"P2DParameters\.l_p must be in \[1e-07, 0\.001\] m, got -1e-06"),
        ({"eps_p": 1.2}, r"eps_p must be in \(0, 1\)"),
        ({"eps_n": 0.0}, r"eps_n must be in \(0, 1\)"),
        ({"eps_p": 0.5, "epsf_p": 0.5}, "eps_p \\+ epsf_p must be < 1"),
        ({"cs0_n": 40000.0}, "cs0_n must be in"),
        ({"T": float("nan")}, r"T must be in \[233\.15, 353\.15\] K, got nan"),
        ({"c0": 1e-6}, r"c0 must be in \[100, 4000\] mol\.m-3, got 1e-06"),
    ],
)
def test_nonphysical_parameters_raise(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        P2DParameters(**kw)


def test_replace() -> None:
    p = P2DParameters().replace(Ds_p=3e-14)
    assert p.Ds_p == 3e-14
    with pytest.raises(KeyError, match=r"unknown P2D parameter.*Ds_x.*known: l_p"):
        P2DParameters().replace(Ds_x=1.0)
    with pytest.raises(ValueError):
        P2DParameters().replace(eps_s=2.0)


def test_properties_casadi_and_float_agree() -> None:
    c, T, th = 1000.0, 298.15, 0.4
    cs = ca.SX.sym("c")
    ths = ca.SX.sym("th")
    for fun, args, sargs in [
        (props.electrolyte_diffusivity, (c, T), (cs, T)),
        (props.electrolyte_conductivity, (c, T), (cs, T)),
        (props.thermodynamic_factor, (c, T), (cs, T)),
    ]:
        f = ca.Function("f", [cs], [fun(*sargs)])
        assert float(f(c)) == pytest.approx(float(fun(*args)), rel=1e-12)
    for fun in (props.U_p, props.U_n):
        f = ca.Function("f", [ths], [fun(ths)])
        assert float(f(th)) == pytest.approx(float(fun(th)), rel=1e-12)
    # plausible magnitudes (Valoen-Reimers at 1 M, 25 C)
    assert 1e-10 < props.electrolyte_diffusivity(1000.0, 298.15) < 1e-9
    assert 0.5 < props.electrolyte_conductivity(1000.0, 298.15) < 1.5


def test_collocation_matrices_exact_for_polynomials() -> None:
    for n in range(1, 6):
        g = RegionGrid.gauss(n)
        x = g.xi
        deg = n + 1  # the interpolant's degree
        f = x**deg
        assert np.max(np.abs(g.D1 @ f - deg * x ** (deg - 1))) < 1e-10
        assert np.max(np.abs(g.D2 @ f - deg * (deg - 1) * x ** max(deg - 2, 0))) < 1e-8
        # Gauss weights integrate the derivative exactly: int_0^1 f' = f(1) - f(0)
        assert g.w @ (g.D1 @ f)[g.interior] == pytest.approx(1.0, abs=1e-12)


def test_radial_grid() -> None:
    rg = RadialGrid.gauss_jacobi(6)
    f = rg.u**3  # (r/Rp)^6: Laplacian 42 r^4, surface gradient 6, volume average 1/3
    assert np.max(np.abs(rg.lap @ f - 42 * rg.u**2)) < 1e-8
    assert rg.grad_surf @ f == pytest.approx(6.0, rel=1e-10)
    assert rg.w_avg @ f[:-1] == pytest.approx(1 / 3, rel=1e-12)


def test_discretization_validation() -> None:
    with pytest.raises(ValueError, match=r"n_p must be an integer in \[1, 12\]"):
        P2DDiscretization(n_p=0)
    with pytest.raises(ValueError, match="solid must be one of"):
        P2DDiscretization(solid="spm")


# ----- cell-level data: electrode Bruggeman exponent, cut-offs, area ------------------------
def test_electrode_bruggeman_exponent_changes_only_the_solid_conductivity():
    """``sigma_eff = sigma (1 - eps - eps_f)^b``: b = 1 is the paper's product exactly
    (bit-identical default), b = 1.5 the independent power."""
    p = P2DParameters()
    frac = 1.0 - p.eps_p - p.epsf_p
    assert p.sigma_eff("p") == p.sigma_p * frac  # exact: the default graph is unchanged
    q = p.replace(brugg_solid_p=1.5, brugg_solid_n=0.0)
    assert q.sigma_eff("p") == pytest.approx(p.sigma_p * frac**1.5, rel=1e-15)
    assert q.sigma_eff("n") == p.sigma_n  # b = 0: no correction at all
    assert q.specific_area("p") == p.specific_area("p")


def test_current_density_needs_an_electrode_area():
    p = P2DParameters()
    with pytest.raises(ValueError, match="no electrode area"):
        p.current_density(1.0)
    q = p.replace(electrode_area=0.1, n_electrode_pairs=4)
    assert q.total_electrode_area == pytest.approx(0.4)
    assert q.current_density(2.0) == pytest.approx(5.0)  # 2 A over 0.4 m^2


def test_voltage_cutoffs_must_be_ordered():
    with pytest.raises(ValueError, match=r"v_min must be < v_max, got v_min = 4.3 V"):
        P2DParameters(v_min=4.3, v_max=4.2)
