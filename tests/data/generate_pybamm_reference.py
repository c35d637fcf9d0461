"""Generate the PyBaMM DFN reference curves for the lionmpc P2D model (run by hand).

    /work/venv/bin/python tests/data/generate_pybamm_reference.py [--check-convergence]

PyBaMM is an optional, test-only dependency: the tests read the CSV files this
script writes (``pybamm_charge_63.csv``, ``pybamm_discharge_21.csv`` and the
header ``pybamm_reference.json``) and never need PyBaMM themselves.

The DFN is set up from scratch (no named parameter set) to reproduce SPEC section 3
(paper Tables AII-AIII) term by term, by :func:`lionmpc.params.pybamm.to_pybamm` of
lionmpc's paper set:

* isothermal at 298.15 K, no SEI, no plating, no lumped contact or current-collector
  resistance; electrode height x width = 1 m^2, so PyBaMM's current [A] is our current
  density [A/m^2]. PyBaMM's positive current *discharges*; ours charges, so
  ``"Current function [A]" = -I_app``.
* PyBaMM's x runs from the negative collector; ours from the positive one. The
  negative-electrode/separator interface (our x = lp + ls) is PyBaMM's x = L_n.
* electrolyte transport efficiency eps^1.5 in all regions (Bruggeman 1.5).
* solid conductivity: PyBaMM uses sigma_pb * (1 - eps)^b_s, where 1 - eps includes the
  filler; SPEC's sigma_eff = sigma * (1 - eps - eps_f) (b_s = 1), so PyBaMM gets
  b_s = 1 and sigma_pb = sigma * (1 - eps - eps_f) / (1 - eps). (Until the mapping
  moved into :func:`lionmpc.params.pybamm.to_pybamm` this script passed b_s = 0 and
  sigma_eff; the two agree to round-off, and the committed curves are unchanged.)
* active material volume fraction 1 - eps - eps_f, so PyBaMM's a = 3 eps_s / Rp is
  SPEC's a_i.
* Butler-Volmer with alpha = 0.5: PyBaMM's j = 2 j0 sinh(F eta / 2RT) [A/m^2] equals
  F times SPEC's molar flux when j0 = F k c_e^0.5 cs^0.5 (cs_max - cs)^0.5.
* electrolyte: PyBaMM's chi = 2 (1 - t+) TDF; SPEC gives the product
  (1 - t+)(1 + dln f/dln c) directly, so TDF = that product / (1 - t+) with t+ = 0.38.
* F = 96487 C/mol and R = 8.314 J/(mol K) as in the paper: PyBaMM reads them from
  ``pybamm.constants`` when a model's parameter object is built, so they are swapped
  in for the construction of the DFN (see :func:`paper_constants`) and restored.
* the only term that cannot be removed through parameters is PyBaMM's OCP barrier
  ``U_asymptotes`` (about 1 mV at stoichiometry 1e-3 or 1 - 1e-3 and decaying with
  exp(-6910 * sto)); at the stoichiometries these runs reach (theta_n >= 0.005,
  theta_p <= 0.985 at the particle surface) it is below 1e-9 V.

Initial state: a rested cell (uniform concentrations, c = c_0) at the SOC of SPEC's
[choice] window: theta_n,max = 24578/31080 (SOC 100 %, with theta_p = 18646/51830),
theta_n,min where the OCV of the same cyclable-lithium inventory is 2.8 V.

Numerics: the fine reference mesh clusters the radial grid toward the particle
surface (``pybamm.Exponential1DSubMesh``, side "right"), because the first seconds
after the current step from SOC 0 % are stiff (U_n is steep at theta_n = 0.006).
``--check-convergence`` reruns both experiments on a mesh twice as fine in every
direction and reports the difference, which is written to the JSON header.
Comparisons with lionmpc are made for t >= 30 s (SPEC numerical note).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import brentq

HERE = Path(__file__).resolve().parent

# ----- SPEC section 3 (paper Tables AII-AIII) -----------------------------------------
F = 96487.0  # C/mol
R_GAS = 8.314  # J/(mol K)
T_REF = 298.15  # K

L_P, L_S, L_N = 41.6e-6, 25e-6, 48e-6  # m
EPS_P, EPS_S, EPS_N = 0.3, 0.4, 0.3  # porosity
EPS_F_P, EPS_F_N = 0.12, 0.038  # filler
EPS_SOLID_P = 1.0 - EPS_P - EPS_F_P  # active material volume fraction
EPS_SOLID_N = 1.0 - EPS_N - EPS_F_N
BRUGG = 1.5
CS_MAX_P, CS_MAX_N = 51830.0, 31080.0  # mol/m^3
CS0_P, CS0_N = 18646.0, 24578.0  # charged state (SOC 100 %)
C_E0 = 1200.0  # mol/m^3
DS_P, DS_N = 2e-14, 1.5e-14  # m^2/s
K_P, K_N = 6.3066e-10, 6.3466e-10  # m^2.5/(mol^0.5 s)
RP_P, RP_N = 7.5e-6, 10e-6  # m
SIGMA_P, SIGMA_N = 100.0, 100.0  # S/m
T_PLUS = 0.38
V_MIN, V_MAX = 2.8, 4.2  # V

THETA_N_MAX = CS0_N / CS_MAX_N
THETA_P_AT_MAX = CS0_P / CS_MAX_P
#: cyclable lithium per electrode area [mol/m^2]
LITHIUM_INVENTORY = (
    EPS_SOLID_N * L_N * CS_MAX_N * THETA_N_MAX + EPS_SOLID_P * L_P * CS_MAX_P * THETA_P_AT_MAX
)

#: the two experiments: name -> (current density [A/m^2], positive charges; initial SOC [%])
EXPERIMENTS = {
    "charge_63": (63.0, 0.0),
    "discharge_21": (-21.0, 100.0),
}

#: fine reference mesh (PyBaMM ``var_pts``) and radial clustering toward the surface
FINE_VAR_PTS = {"x_n": 80, "x_s": 40, "x_p": 80, "r_n": 120, "r_p": 120}
RADIAL_STRETCH = 2.0


# ----- OCPs and SOC window (plain NumPy, also used by the tests) -----------------------
def u_p(theta):
    """Positive-electrode OCP [V] (SPEC section 3)."""
    return -10.72 * theta**4 + 23.88 * theta**3 - 16.77 * theta**2 + 2.595 * theta + 4.563


def u_n(theta, exp=np.exp, arctan=np.arctan):
    """Negative-electrode OCP [V] (SPEC section 3); ``exp``/``arctan`` of NumPy or PyBaMM."""
    return (
        0.1493
        + 0.8493 * exp(-61.79 * theta)
        + 0.3824 * exp(-665.8 * theta)
        - exp(39.42 * theta - 41.92)
        - 0.03131 * arctan(25.59 * theta - 4.099)
        - 0.009434 * arctan(32.49 * theta - 15.74)
    )


def theta_p_from_theta_n(theta_n: float) -> float:
    """Positive stoichiometry holding the cyclable-lithium inventory fixed."""
    return (LITHIUM_INVENTORY - EPS_SOLID_N * L_N * CS_MAX_N * theta_n) / (
        EPS_SOLID_P * L_P * CS_MAX_P
    )


def theta_n_min() -> float:
    """Negative stoichiometry at SOC 0 %: OCV of the inventory = 2.8 V."""
    return brentq(lambda th: u_p(theta_p_from_theta_n(th)) - u_n(th) - V_MIN, 1e-4, 0.1, xtol=1e-14)


def stoichiometries(soc: float) -> tuple[float, float]:
    """(theta_n, theta_p) of a rested cell at ``soc`` [%] (SPEC Eq. 17 window)."""
    th_min = theta_n_min()
    theta_n = th_min + soc / 100.0 * (THETA_N_MAX - th_min)
    return theta_n, theta_p_from_theta_n(theta_n)


def nominal_capacity() -> float:
    """Capacity of the SOC window [A.h/m^2]."""
    return F * EPS_SOLID_N * L_N * CS_MAX_N * (THETA_N_MAX - theta_n_min()) / 3600.0


# ----- PyBaMM set-up -------------------------------------------------------------------
def paper_params():
    """lionmpc's paper cell (Table AIII with the Table AII functions)."""
    from lionmpc.models.p2d import P2DParameters

    return P2DParameters()


def paper_constants():
    """Use the paper's F and R while a PyBaMM model is being built
    (:func:`lionmpc.params.pybamm.pybamm_constants`)."""
    from lionmpc.params.pybamm import pybamm_constants

    return pybamm_constants(F, R_GAS)


def parameter_values(soc0: float, current: float):
    """``pybamm.ParameterValues`` for SPEC section 3 at initial SOC ``soc0`` [%].

    ``current`` is our current density [A/m^2], positive charging. The mapping is
    :func:`lionmpc.params.pybamm.to_pybamm` of lionmpc's paper set (this module's
    docstring lists it term by term); the solid conductivity is passed as
    ``sigma (1 - eps - eps_f) / (1 - eps)`` with PyBaMM's electrode Bruggeman
    coefficient 1, so that PyBaMM's ``sigma_pb (1 - eps)`` is SPEC's sigma_eff.
    """
    from lionmpc.params.pybamm import to_pybamm

    params = paper_params()
    if params.F != F or params.R != R_GAS or params.T != T_REF:
        raise AssertionError("lionmpc's paper set no longer has the paper's F, R and T")
    return to_pybamm(params, soc=soc0, current_density=current)


def build_model():
    """The PyBaMM DFN (isothermal, no SEI, no side reactions) with the paper's F and R."""
    import pybamm

    with paper_constants():
        model = pybamm.lithium_ion.DFN(options={"thermal": "isothermal", "SEI": "none"})
    return model


def submesh_types(model, radial_stretch: float | None = RADIAL_STRETCH) -> dict:
    """Default PyBaMM submeshes, with the particles clustered toward the surface."""
    import pybamm

    types = dict(model.default_submesh_types)
    if radial_stretch:
        clustered = pybamm.MeshGenerator(
            pybamm.Exponential1DSubMesh, submesh_params={"side": "right", "stretch": radial_stretch}
        )
        types["negative particle"] = clustered
        types["positive particle"] = clustered
    return types


def make_simulation(
    current: float,
    soc0: float,
    var_pts: dict | None = None,
    radial_stretch: float | None = RADIAL_STRETCH,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    output_variables: list[str] | None = None,
):
    """A ``pybamm.Simulation`` of a constant current ``current`` [A/m^2, + charges]."""
    import pybamm

    model = build_model()
    pts = dict(model.default_var_pts)
    pts.update(var_pts or {})
    solver = pybamm.IDAKLUSolver(rtol=rtol, atol=atol, output_variables=output_variables or [])
    return pybamm.Simulation(
        model,
        parameter_values=parameter_values(soc0, current),
        var_pts=pts,
        submesh_types=submesh_types(model, radial_stretch),
        solver=solver,
    )


#: PyBaMM variables saved (PyBaMM name -> CSV column)
SAVED = {
    "Voltage [V]": "Cell voltage [V]",
    "Negative electrode surface potential difference at separator interface [V]": (
        "Lithium plating overpotential [V]"
    ),
    "Discharge capacity [A.h]": "Discharge capacity [A.h.m-2]",
}


def run(
    name: str,
    var_pts: dict | None = None,
    radial_stretch: float | None = RADIAL_STRETCH,
    t_out: np.ndarray | None = None,
) -> tuple[pd.DataFrame, dict]:
    """Run one experiment; returns (table, summary)."""
    current, soc0 = EXPERIMENTS[name]
    sim = make_simulation(current, soc0, var_pts, radial_stretch)
    t_max = 3600.0 * 1.2 * nominal_capacity() / abs(current)
    tic = time.perf_counter()
    sol = sim.solve([0.0, t_max])
    wall = time.perf_counter() - tic
    t_end = float(sol.t[-1])
    if t_out is None:
        t_out = default_output_times(t_end)
    t_out = np.asarray(t_out, dtype=float)
    t_out = t_out[t_out <= t_end]
    table = pd.DataFrame({"Time [s]": t_out})
    for var, col in SAVED.items():
        table[col] = sol[var](t_out)
    table["Applied current density [A.m-2]"] = current
    table["Charge passed [A.h.m-2]"] = current * t_out / 3600.0
    v_end = float(sol["Voltage [V]"].entries[-1])
    summary = {
        "current_density_A_m2": current,
        "initial_soc_percent": soc0,
        "termination": str(sol.termination),
        "time_to_cutoff_s": t_end,
        "voltage_at_end_V": v_end,
        "capacity_to_cutoff_Ah_m2": abs(current) * t_end / 3600.0,
        "wall_time_s": wall,
    }
    return table, summary


def default_output_times(t_end: float) -> np.ndarray:
    """Dense output in the first 30 s, every 10 s, every 1 s in the last 40 s, and t_end.

    The voltage bends sharply just before a cut-off, so the last seconds are sampled
    densely enough for linear interpolation to stay well below 1 mV.
    """
    early = np.array([0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0, 20.0, 25.0])
    late = np.arange(30.0, t_end, 10.0)
    end = np.arange(np.floor(t_end) - 40.0, t_end, 1.0)
    return np.unique(np.concatenate([early, late, end, [t_end]]))


def compare(ref: pd.DataFrame, other: pd.DataFrame, t_min: float = 30.0) -> dict:
    """RMS/max differences of voltage and plating overpotential on common times."""
    t_end = min(ref["Time [s]"].iloc[-1], other["Time [s]"].iloc[-1])
    t = ref["Time [s]"].to_numpy()
    t = t[(t >= t_min) & (t <= t_end)]
    out = {}
    for col, key in (("Cell voltage [V]", "V"), ("Lithium plating overpotential [V]", "eta")):
        a = np.interp(t, ref["Time [s]"], ref[col])
        b = np.interp(t, other["Time [s]"], other[col])
        out[f"rms_{key}_mV"] = 1e3 * float(np.sqrt(np.mean((a - b) ** 2)))
        out[f"max_{key}_mV"] = 1e3 * float(np.max(np.abs(a - b)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--check-convergence",
        action="store_true",
        help="rerun on a mesh twice as fine in every direction and report the difference",
    )
    parser.add_argument("--out", type=Path, default=HERE, help="output directory")
    args = parser.parse_args()

    import pybamm

    th_min = theta_n_min()
    header = {
        "source": "tests/data/generate_pybamm_reference.py",
        "pybamm_version": pybamm.__version__,
        "model": "pybamm.lithium_ion.DFN(thermal=isothermal, SEI=none)",
        "solver": "IDAKLUSolver(rtol=1e-8, atol=1e-8)",
        "var_pts": FINE_VAR_PTS,
        "particle_submesh": f"Exponential1DSubMesh(side='right', stretch={RADIAL_STRETCH})",
        "constants": {"F": F, "R": R_GAS, "T": T_REF},
        "sign_convention": "positive current density charges (PyBaMM current = -I_app)",
        "theta_n_min": th_min,
        "theta_p_at_soc0": theta_p_from_theta_n(th_min),
        "theta_n_max": THETA_N_MAX,
        "theta_p_at_soc100": THETA_P_AT_MAX,
        "nominal_capacity_Ah_m2": nominal_capacity(),
        "plating_overpotential": (
            "PyBaMM 'Negative electrode surface potential difference at separator "
            "interface [V]' = boundary_value(phi_s_n - phi_e_n, right): linear "
            "extrapolation of the cell-centre values to the n/s interface"
        ),
        "compare_from_s": 30.0,
        "experiments": {},
    }
    for name in EXPERIMENTS:
        table, summary = run(name, FINE_VAR_PTS)
        path = args.out / f"pybamm_{name}.csv"
        table.to_csv(path, index=False, float_format="%.8g")
        if args.check_convergence:
            finer = {k: 2 * v for k, v in FINE_VAR_PTS.items()}
            fine_table, fine_summary = run(name, finer, t_out=table["Time [s]"].to_numpy())
            summary["convergence"] = {
                "finer_var_pts": finer,
                **compare(fine_table, table),
                "capacity_rel_diff": (
                    summary["capacity_to_cutoff_Ah_m2"] / fine_summary["capacity_to_cutoff_Ah_m2"]
                    - 1.0
                ),
            }
        header["experiments"][name] = {"csv": path.name, "rows": len(table), **summary}
        print(name, json.dumps(summary, indent=1))
    (args.out / "pybamm_reference.json").write_text(json.dumps(header, indent=2) + "\n")


if __name__ == "__main__":
    main()
