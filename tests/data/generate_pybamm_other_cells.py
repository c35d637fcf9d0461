"""PyBaMM DFN reference curves of the shipped cells chen2020 and marquis2019 (run by hand).

    .venv/bin/python tests/data/generate_pybamm_other_cells.py --check-convergence --sweep

Writes ``pybamm_<cell>_<protocol>.csv`` and the header ``pybamm_other_cells.json``;
``tests/models/test_p2d_other_cells.py`` compares lionmpc's P2D with them without
PyBaMM. ``--sweep`` also runs lionmpc's P2D for a range of collocation points and writes
the errors into the header (the table of ``docs/validation.md``).

The reference is **PyBaMM's own parameter set** (``pybamm.ParameterValues("Chen2020")``,
``"Marquis2019"``), not our conversion of it: only the initial concentrations (uniform,
at the stoichiometries of lionmpc's SOC, :meth:`P2DParameters.stoichiometries`, of the
shipped set) and the current are set. So the comparison also covers the conversion
(:mod:`lionmpc.params.pybamm`); the Marquis2019 graphite OCP of the shipped set differs
from PyBaMM's by up to 72 uV (its non-monotone stretch is bridged, see the set's
description).

Model: ``pybamm.lithium_ion.DFN(thermal="isothermal")`` (no SEI, no plating, no contact
resistance in these sets), IDAKLU rtol = atol = 1e-8. Mesh: :data:`FINE_VAR_PTS` with
the particles clustered toward the surface (``Exponential1DSubMesh``, stretch 2), as in
``generate_pybamm_reference.py``. ``--check-convergence`` also runs every case on a mesh
twice as fine in every direction and stores *that* curve, with its difference from the
:data:`FINE_VAR_PTS` run in the header (an upper bound of the stored curve's mesh error).

Protocols (current densities in C-rates of the shipped set's window,
``P2DParameters.one_c_current``; PyBaMM's current = -density x electrode area x pairs):

* ``discharge_1C``: 1C discharge from SOC 100 % to the lower cut-off;
* ``charge_2C``: 2C charge from SOC 0 % to the upper cut-off;
* ``pulse``: from SOC 50 %, the piecewise-constant profile :data:`PULSE` (PyBaMM
  ``Experiment`` steps); sampled at the half seconds, never at a step boundary.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
CELLS = {"chen2020": "Chen2020", "marquis2019": "Marquis2019"}
FINE_VAR_PTS = {"x_n": 60, "x_s": 30, "x_p": 60, "r_n": 80, "r_p": 80}
RADIAL_STRETCH = 2.0
#: pulse profile: (duration [s], current [C-rate], + charges), from SOC 50 %
PULSE = (
    (30.0, -2.0), (60.0, 0.0), (60.0, 1.0), (60.0, 0.0), (20.0, -3.0), (60.0, 0.0),
    (30.0, 2.0), (60.0, 0.0), (10.0, -5.0), (90.0, 0.0),
)
PROTOCOLS = ("discharge_1C", "charge_2C", "pulse")
#: CC comparisons from this time [s] (as the paper cell's reference, SPEC numerical note)
CC_COMPARE_FROM_S = 30.0


def params(cell: str):
    """The shipped lionmpc set of ``cell``."""
    from lionmpc.params import load_p2d

    return load_p2d(cell)


def protocol(cell: str, name: str) -> dict:
    """Current density [A/m^2] (+ charges), initial SOC [%], segments of a protocol."""
    p = params(cell)
    one_c = p.one_c_current
    if name == "discharge_1C":
        return {"soc0": 100.0, "segments": [(1.3 * 3600.0, -one_c)]}
    if name == "charge_2C":
        return {"soc0": 0.0, "segments": [(1.3 * 1800.0, 2.0 * one_c)]}
    if name == "pulse":
        return {"soc0": 50.0, "segments": [(d, c * one_c) for d, c in PULSE]}
    raise KeyError(name)


def parameter_values(cell: str, soc0: float):
    """PyBaMM's own set of ``cell``, started from lionmpc's SOC ``soc0`` [%]."""
    import pybamm

    p = params(cell)
    pv = pybamm.ParameterValues(CELLS[cell])
    th_p, th_n = p.stoichiometries(soc0)
    pv.update({
        "Initial concentration in negative electrode [mol.m-3]": th_n * p.cs_max_n,
        "Initial concentration in positive electrode [mol.m-3]": th_p * p.cs_max_p,
        "Ambient temperature [K]": p.T,
        "Initial temperature [K]": p.T,
    })
    return pv


def _submeshes(model):
    import pybamm

    types = dict(model.default_submesh_types)
    clustered = pybamm.MeshGenerator(
        pybamm.Exponential1DSubMesh, submesh_params={"side": "right", "stretch": RADIAL_STRETCH})
    types["negative particle"] = clustered
    types["positive particle"] = clustered
    return types


def cc_output_times(t_end: float) -> np.ndarray:
    """Dense in the first 30 s, every 10 s, every 1 s in the last 40 s, and t_end."""
    early = np.array([0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0, 20.0, 25.0])
    late = np.arange(30.0, t_end, 10.0)
    end = np.arange(np.floor(t_end) - 40.0, t_end, 1.0)
    return np.unique(np.concatenate([early, late, end, [t_end]]))


def pulse_output_times() -> np.ndarray:
    """Half seconds of the pulse profile (never a step boundary: durations are whole s)."""
    total = sum(d for d, _ in PULSE)
    return np.arange(0.5, total, 1.0)


def run_pybamm(cell: str, name: str, var_pts: dict, t_out: np.ndarray | None = None
               ) -> tuple[pd.DataFrame, dict]:
    """PyBaMM DFN run of ``cell``/``name``: (table, summary)."""
    import pybamm

    p = params(cell)
    spec = protocol(cell, name)
    area = p.total_electrode_area
    model = pybamm.lithium_ion.DFN(options={"thermal": "isothermal"})
    pts = dict(model.default_var_pts)
    pts.update(var_pts)
    pv = parameter_values(cell, spec["soc0"])
    solver = pybamm.IDAKLUSolver(rtol=1e-8, atol=1e-8)
    tic = time.perf_counter()
    if name == "pulse":
        steps = []
        for d, c in spec["segments"]:
            amps = abs(c) * area
            if c == 0:
                steps.append(f"Rest for {d:g} seconds")
            elif c > 0:
                steps.append(f"Charge at {amps:.12g} A for {d:g} seconds")
            else:
                steps.append(f"Discharge at {amps:.12g} A for {d:g} seconds")
        experiment = pybamm.Experiment(steps, period="0.5 seconds")
        sim = pybamm.Simulation(model, parameter_values=pv, var_pts=pts,
                                submesh_types=_submeshes(model), solver=solver,
                                experiment=experiment)
        sol = sim.solve()
        t_out = pulse_output_times() if t_out is None else t_out
        termination = "end of profile"
    else:
        (duration, current), = spec["segments"]
        pv.update({"Current function [A]": -current * area})
        sim = pybamm.Simulation(model, parameter_values=pv, var_pts=pts,
                                submesh_types=_submeshes(model), solver=solver)
        sol = sim.solve([0.0, duration])
        termination = str(sol.termination)
        if t_out is None:
            t_out = cc_output_times(float(sol.t[-1]))
    wall = time.perf_counter() - tic
    t_end = float(sol.t[-1])
    t_out = np.asarray(t_out, dtype=float)
    t_out = t_out[t_out <= t_end]
    table = pd.DataFrame({"Time [s]": t_out})
    table["Cell voltage [V]"] = sol["Voltage [V]"](t_out)
    # PyBaMM's current [A], positive discharging -> our density [A/m^2], positive charging
    table["Applied current density [A.m-2]"] = -sol["Current [A]"](t_out) / area
    summary = {
        "pybamm_set": CELLS[cell],
        "initial_soc_percent": spec["soc0"],
        "segments_s_A_m2": spec["segments"],
        "termination": termination,
        "t_end_s": t_end,
        "wall_time_s": wall,
    }
    if name != "pulse":
        summary["capacity_to_cutoff_Ah_m2"] = abs(spec["segments"][0][1]) * t_end / 3600.0
        summary["voltage_at_end_V"] = float(sol["Voltage [V]"].entries[-1])
    return table, summary


def run_lionmpc(cell: str, name: str, n: int, n_r: int, solid: str = "full") -> pd.DataFrame:
    """lionmpc's P2D run (``n`` points per region, ``n_r`` radial) of ``cell``/``name``."""
    from lionmpc.models import p2d

    p = params(cell)
    spec = protocol(cell, name)
    cell_model = p2d.P2DCell(p, p2d.P2DDiscretization(n_p=n, n_s=n, n_n=n, n_r=n_r,
                                                      solid=solid))
    durations = [d for d, _ in spec["segments"]]
    currents = [c for _, c in spec["segments"]]
    sol = p2d.simulate_profile(cell_model, durations, currents, spec["soc0"], v_max=p.v_max,
                               v_min=p.v_min, dt_out=0.5)
    want = {"discharge_1C": "v_min reached", "charge_2C": "v_max reached",
            "pulse": "end of profile"}[name]
    if sol.reason != want:
        raise RuntimeError(f"{cell}/{name} N={n} n_r={n_r}: stopped by {sol.reason!r}")
    return pd.DataFrame({"Time [s]": np.asarray(sol.t, dtype=float),
                         "Cell voltage [V]": np.asarray(sol.V, dtype=float)})


def compare(name: str, ref: pd.DataFrame, mine: pd.DataFrame, summary: dict) -> dict:
    """RMS / max voltage difference [mV] on the reference times (CC: t >= 30 s) and the
    relative capacity difference (CC only)."""
    t_ref = ref["Time [s]"].to_numpy()
    t_end = min(t_ref[-1], float(mine["Time [s]"].iloc[-1]))
    t_min = 0.0 if name == "pulse" else CC_COMPARE_FROM_S
    t = t_ref[(t_ref >= t_min) & (t_ref <= t_end)]
    diff = (np.interp(t, mine["Time [s]"], mine["Cell voltage [V]"])
            - np.interp(t, t_ref, ref["Cell voltage [V]"]))
    out = {"rms_V_mV": 1e3 * float(np.sqrt(np.mean(diff**2))),
           "max_V_mV": 1e3 * float(np.max(np.abs(diff)))}
    if name != "pulse":
        out["capacity_rel_err"] = float(mine["Time [s]"].iloc[-1]) / summary["t_end_s"] - 1.0
    return out


#: lionmpc discretizations of ``--sweep``: (points per region, radial points)
SWEEP = (*((n, 10) for n in range(2, 13)), (3, 5), (6, 5), (6, 15), (6, 20), (8, 20))


def header_path(out: Path) -> Path:
    return out / "pybamm_other_cells.json"


def run_references(out: Path, check_convergence: bool) -> dict:
    """PyBaMM runs of every cell and protocol; writes the CSVs and the header.

    With ``check_convergence`` the stored curve is the run on the mesh twice as fine as
    :data:`FINE_VAR_PTS` in every direction, and the header records its difference
    from the :data:`FINE_VAR_PTS` run (an upper bound of the stored curve's own mesh
    error, which is about a quarter of it for PyBaMM's second-order finite volumes).
    """
    import pybamm

    header = {
        "source": "tests/data/generate_pybamm_other_cells.py",
        "pybamm_version": pybamm.__version__,
        "model": "pybamm.lithium_ion.DFN(thermal=isothermal), PyBaMM's own parameter set",
        "solver": "IDAKLUSolver(rtol=1e-8, atol=1e-8)",
        "var_pts": {k: 2 * v for k, v in FINE_VAR_PTS.items()} if check_convergence
        else FINE_VAR_PTS,
        "particle_submesh": f"Exponential1DSubMesh(side='right', stretch={RADIAL_STRETCH})",
        "cc_compare_from_s": CC_COMPARE_FROM_S,
        "pulse_c_rates": PULSE,
        "cells": {},
    }
    for cell in CELLS:
        p = params(cell)
        entry = {"one_c_A_m2": p.one_c_current, "v_min": p.v_min, "v_max": p.v_max,
                 "theta_n_min": p.theta_min, "theta_n_max": p.theta_max, "protocols": {}}
        for name in PROTOCOLS:
            if check_convergence:
                finer = {k: 2 * v for k, v in FINE_VAR_PTS.items()}
                table, summary = run_pybamm(cell, name, finer)
                coarse_table, coarse = run_pybamm(cell, name, FINE_VAR_PTS,
                                                  t_out=table["Time [s]"].to_numpy())
                conv = compare(name, table, coarse_table, summary)
                if name != "pulse":
                    conv["capacity_rel_err"] = coarse["t_end_s"] / summary["t_end_s"] - 1.0
                summary["convergence"] = {"coarser_var_pts": FINE_VAR_PTS,
                                          "coarser_t_end_s": coarse["t_end_s"], **conv}
            else:
                table, summary = run_pybamm(cell, name, FINE_VAR_PTS)
            path = out / f"pybamm_{cell}_{name}.csv"
            table.to_csv(path, index=False, float_format="%.8g")
            entry["protocols"][name] = {"csv": path.name, "rows": len(table), **summary}
            print(cell, name, json.dumps(summary, indent=1), flush=True)
        header["cells"][cell] = entry
    header_path(out).write_text(json.dumps(header, indent=2) + "\n")
    return header


def run_sweep(out: Path) -> dict:
    """lionmpc's errors for :data:`SWEEP` against the stored curves (no PyBaMM needed);
    written into the header under ``"lionmpc"`` of each protocol."""
    header = json.loads(header_path(out).read_text())
    for cell, entry in header["cells"].items():
        for name, summary in entry["protocols"].items():
            ref = pd.read_csv(out / summary["csv"])
            summary["lionmpc"] = {}
            for n, n_r in SWEEP:
                res = compare(name, ref, run_lionmpc(cell, name, n, n_r), summary)
                summary["lionmpc"][f"N={n},n_r={n_r}"] = res
                print(cell, name, n, n_r, res, flush=True)
    header_path(out).write_text(json.dumps(header, indent=2) + "\n")
    return header


def markdown_table(out: Path) -> str:
    """The error table of the header's sweep (docs/validation.md)."""
    header = json.loads(header_path(out).read_text())
    lines = ["| cell | protocol | N per region | n_r | V RMS [mV] | V max [mV] | capacity [%] |",
             "|---|---|---|---|---|---|---|"]
    for cell, entry in header["cells"].items():
        for name, summary in entry["protocols"].items():
            for key, res in summary.get("lionmpc", {}).items():
                n, n_r = (v.split("=")[1] for v in key.split(","))
                cap = (f"{100 * res['capacity_rel_err']:+.3f}" if "capacity_rel_err" in res
                       else "-")
                lines.append(f"| {cell} | {name} | {n} | {n_r} | {res['rms_V_mV']:.2f} | "
                             f"{res['max_V_mV']:.2f} | {cap} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check-convergence", action="store_true",
                        help="store the run on a mesh twice as fine, with its difference")
    parser.add_argument("--sweep", action="store_true", help="then run lionmpc's sweep")
    parser.add_argument("--sweep-only", action="store_true",
                        help="only lionmpc's sweep against the stored curves")
    parser.add_argument("--table", action="store_true",
                        help="only print the error table of the stored header")
    parser.add_argument("--out", type=Path, default=HERE)
    args = parser.parse_args()
    if args.table:
        print(markdown_table(args.out))
        return
    if not args.sweep_only:
        run_references(args.out, args.check_convergence)
    if args.sweep or args.sweep_only:
        run_sweep(args.out)


if __name__ == "__main__":
    main()
