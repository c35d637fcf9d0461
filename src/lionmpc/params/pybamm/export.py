"""lionmpc P2D parameter set -> ``pybamm.ParameterValues`` (see the package docstring)."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import Any

from lionmpc.params.pybamm._common import _pybamm
from lionmpc.params.pybamm.trees import function_to_pybamm


@contextlib.contextmanager
def pybamm_constants(F: float, R: float) -> Iterator[None]:
    """Use these F [C/mol] and R [J/(mol K)] while a PyBaMM model is being built.

    ``pybamm.LithiumIonParameters`` copies ``pybamm.constants.F`` and ``.R`` when a model
    is constructed, so building the DFN inside this context makes every F and R of its
    expression tree ours (the paper's cell uses F = 96487); restored on exit.
    """
    pybamm = _pybamm()
    old_f, old_r = pybamm.constants.F, pybamm.constants.R
    pybamm.constants.F = pybamm.Constant(F, "F")
    pybamm.constants.R = pybamm.Constant(R, "R")
    try:
        yield
    finally:
        pybamm.constants.F, pybamm.constants.R = old_f, old_r


def to_pybamm(params: Any, *, soc: float = 100.0, current_density: float = 0.0) -> Any:
    """``pybamm.ParameterValues`` of a lionmpc P2D set, for PyBaMM's isothermal DFN.

    Args:
        params: the :class:`~lionmpc.models.p2d.P2DParameters`.
        soc: initial SOC [%] of the rested cell (uniform concentrations, c = c0), on
            our SOC window (:meth:`P2DParameters.stoichiometries`).
        current_density: "Current function [A]" as our current density [A/m^2],
            positive *charging* (PyBaMM's positive current discharges, so PyBaMM gets
            ``-current_density`` x the total electrode area).

    Geometry: a cell without an electrode area is 1 m^2 (height = width = 1 m, one
    pair), so PyBaMM's current [A] is our density [A/m^2]; otherwise height = area,
    width = 1 m. F and R are not parameters in PyBaMM: build the model inside
    :func:`pybamm_constants` ``(params.F, params.R)`` when they differ from
    ``pybamm.constants`` (the paper's F = 96487). The exchange-current functions carry
    ``params.F`` as a number, so ``j0 = F k sqrt(c_e cs (cs_max - cs))`` holds
    whatever F the model is built with. The solid conductivity is passed so that
    PyBaMM's ``sigma_pb (1 - eps)^b`` equals our ``sigma (1 - eps - eps_f)^b``.
    """
    pybamm = _pybamm()
    from lionmpc.models.p2d.parameters import P2DParameters

    if not isinstance(params, P2DParameters):
        raise TypeError(f"params must be P2DParameters, got {type(params).__name__}")
    p = params
    if isinstance(current_density, bool) or not isinstance(current_density, int | float) \
            or not math.isfinite(current_density):
        raise ValueError(f"current_density must be a finite number [A/m2], got "
                         f"{current_density!r}")
    th_p, th_n = p.stoichiometries(soc)
    fn = p.functions
    F = p.F
    area = 1.0 if p.electrode_area is None else p.electrode_area
    n_pairs = 1 if p.electrode_area is None else p.n_electrode_pairs
    u_p = function_to_pybamm(fn.U_p, "U_p")
    u_n = function_to_pybamm(fn.U_n, "U_n")
    d_e = function_to_pybamm(fn.D_e, "D_e")
    kappa = function_to_pybamm(fn.kappa_e, "kappa_e")
    tdf = function_to_pybamm(fn.tdf, "tdf")
    T, t_plus = p.T, p.t_plus

    def ocp_p(sto: Any) -> Any:
        return u_p(sto, T)

    def ocp_n(sto: Any) -> Any:
        return u_n(sto, T)

    def thermodynamic_factor(c_e: Any, temp: Any) -> Any:
        # PyBaMM: chi = 2 (1 - t+) TDF; ours is the product (1 - t+) TDF
        return tdf(c_e, temp) / (1.0 - t_plus)

    def j0(k: float) -> Callable[..., Any]:
        def j0_fun(c_e: Any, c_s_surf: Any, c_s_max: Any, temp: Any) -> Any:
            return F * k * c_e**0.5 * c_s_surf**0.5 * (c_s_max - c_s_surf) ** 0.5
        return j0_fun

    def sigma_pb(r: str) -> float:
        b = getattr(p, f"brugg_solid_{r}")
        eps = getattr(p, f"eps_{r}")
        sigma = getattr(p, f"sigma_{r}")
        return sigma * (p.solid_fraction(r) / (1.0 - eps)) ** b if b else sigma

    values: dict[str, Any] = {
        "Electrode height [m]": area,
        "Electrode width [m]": 1.0,
        "Number of electrodes connected in parallel to make a cell": float(n_pairs),
        "Number of cells connected in series to make a battery": 1.0,
        "Negative electrode thickness [m]": p.l_n,
        "Separator thickness [m]": p.l_s,
        "Positive electrode thickness [m]": p.l_p,
        "Negative current collector thickness [m]": 1e-5,  # unused (uniform collectors)
        "Positive current collector thickness [m]": 1e-5,
        "Negative current collector conductivity [S.m-1]": 1e8,
        "Positive current collector conductivity [S.m-1]": 1e8,
        "Contact resistance [Ohm]": 0.0,
        "Negative electrode porosity": p.eps_n,
        "Separator porosity": p.eps_s,
        "Positive electrode porosity": p.eps_p,
        "Negative electrode active material volume fraction": p.solid_fraction("n"),
        "Positive electrode active material volume fraction": p.solid_fraction("p"),
        "Negative electrode Bruggeman coefficient (electrolyte)": p.brugg_n,
        "Separator Bruggeman coefficient (electrolyte)": p.brugg_s,
        "Positive electrode Bruggeman coefficient (electrolyte)": p.brugg_p,
        "Negative electrode Bruggeman coefficient (electrode)": p.brugg_solid_n,
        "Positive electrode Bruggeman coefficient (electrode)": p.brugg_solid_p,
        "Negative electrode conductivity [S.m-1]": sigma_pb("n"),
        "Positive electrode conductivity [S.m-1]": sigma_pb("p"),
        "Negative particle radius [m]": p.Rp_n,
        "Positive particle radius [m]": p.Rp_p,
        "Negative particle diffusivity [m2.s-1]": p.Ds_n,
        "Positive particle diffusivity [m2.s-1]": p.Ds_p,
        "Maximum concentration in negative electrode [mol.m-3]": p.cs_max_n,
        "Maximum concentration in positive electrode [mol.m-3]": p.cs_max_p,
        "Negative electrode OCP [V]": ocp_n,
        "Positive electrode OCP [V]": ocp_p,
        "Negative electrode OCP entropic change [V.K-1]": 0.0,
        "Positive electrode OCP entropic change [V.K-1]": 0.0,
        "Negative electrode exchange-current density [A.m-2]": j0(p.k_n),
        "Positive electrode exchange-current density [A.m-2]": j0(p.k_p),
        "Negative electrode charge transfer coefficient": 0.5,
        "Positive electrode charge transfer coefficient": 0.5,
        "Negative electrode double-layer capacity [F.m-2]": 0.2,  # unused (no DL option)
        "Positive electrode double-layer capacity [F.m-2]": 0.2,
        "Initial concentration in electrolyte [mol.m-3]": p.c0,
        "Cation transference number": t_plus,
        "Thermodynamic factor": thermodynamic_factor,
        "Electrolyte diffusivity [m2.s-1]": d_e,
        "Electrolyte conductivity [S.m-1]": kappa,
        "Reference temperature [K]": T,
        "Ambient temperature [K]": T,
        "Initial temperature [K]": T,
        "Total heat transfer coefficient [W.m-2.K-1]": 10.0,
        "Initial concentration in negative electrode [mol.m-3]": th_n * p.cs_max_n,
        "Initial concentration in positive electrode [mol.m-3]": th_p * p.cs_max_p,
        "Nominal cell capacity [A.h]": (p.nominal_capacity if p.nominal_capacity
                                        is not None and p.electrode_area is not None
                                        else p.capacity_Ah_per_m2 * area * n_pairs),
        "Current function [A]": -current_density * area * n_pairs,
        "Lower voltage cut-off [V]": p.v_min,
        "Upper voltage cut-off [V]": p.v_max,
        "Open-circuit voltage at 0% SOC [V]": p.ocv_min,
        "Open-circuit voltage at 100% SOC [V]": p.ocv_at_soc(100.0),
    }
    return pybamm.ParameterValues(values)
