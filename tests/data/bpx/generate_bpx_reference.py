"""PyBaMM DFN reference curves of the BPX test cell (run by hand; needs PyBaMM and bpx).

    .venv/bin/python tests/data/bpx/generate_bpx_reference.py [--check-convergence]

The cell is ``nmc_pouch_cell_bpx.json`` (the NMC111|graphite pouch cell published with
the BPX standard), read by PyBaMM's own BPX reader,
``pybamm.ParameterValues.create_from_bpx``: an independent mapping of the same file
(PyBaMM's conventions and lionmpc's are compared in ``docs/bpx.md``). Only the initial
state is set here, to the rested cell at lionmpc's SOC (``lionmpc.params.bpx``):
SOC 100 % = negative at its maximum, positive at its minimum stoichiometry (the file's
window); SOC 0 % = negative at its minimum, positive at the stoichiometry of the same
lithium inventory (2.6e-6 from the file's maximum, 6.5 uV of OCV). The electrolyte is
at rest at its initial concentration.

Protocols (currents from the file's nominal capacity, 1C = 12.5 A, BPX's C-rate):

* ``discharge_1C``: 12.5 A from SOC 100 % to the lower cut-off 2.7 V;
* ``charge_2C``: 25 A from SOC 0 % to the upper cut-off 4.2 V;
* ``pulse``: from SOC 50 %, the pulse train :data:`PULSE` (discharge and charge
  pulses of 1-3C with rests), with PyBaMM's ``Experiment``.

Numerics: IDAKLU rtol = atol = 1e-8; mesh :data:`FINE_VAR_PTS` with the particles
clustered toward the surface. ``--check-convergence`` reruns on a mesh about twice as
fine in every direction and writes the difference to the JSON header.

Writes ``bpx_<protocol>.csv`` (``Time [s]``, ``Current [A]`` (positive discharges, as
PyBaMM and BPX), ``Cell voltage [V]``) and ``bpx_reference.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
CELL = HERE / "nmc_pouch_cell_bpx.json"
ONE_C_A = 12.5  # the file's nominal cell capacity [A.h] -> 1C [A]
#: pulse train: (current [A], positive discharges; duration [s])
PULSE = (
    (ONE_C_A, 60.0), (0.0, 30.0), (-2 * ONE_C_A, 30.0), (0.0, 30.0),
    (3 * ONE_C_A, 20.0), (0.0, 60.0), (-ONE_C_A, 60.0), (0.0, 30.0),
    (2 * ONE_C_A, 40.0), (0.0, 60.0),
)
PROTOCOLS = {
    "discharge_1C": {"current_A": ONE_C_A, "soc0": 100.0},
    "charge_2C": {"current_A": -2 * ONE_C_A, "soc0": 0.0},
    "pulse": {"profile": PULSE, "soc0": 50.0},
}
FINE_VAR_PTS = {"x_n": 40, "x_s": 20, "x_p": 40, "r_n": 60, "r_p": 60}
FINER_VAR_PTS = {"x_n": 80, "x_s": 40, "x_p": 80, "r_n": 120, "r_p": 120}
RADIAL_STRETCH = 2.0


def lionmpc_params():
    """The lionmpc set of the test cell (``lionmpc.params.bpx.from_bpx``)."""
    from lionmpc.params.bpx import from_bpx

    return from_bpx(CELL).params


def initial_stoichiometries(soc0: float) -> tuple[float, float]:
    """(theta_n, theta_p) of the rested cell at ``soc0`` [%] (lionmpc's SOC)."""
    p = lionmpc_params()
    th_p, th_n = p.stoichiometries(soc0)
    return th_n, th_p


def parameter_values(soc0: float):
    import pybamm

    pv = pybamm.ParameterValues.create_from_bpx(str(CELL))
    th_n, th_p = initial_stoichiometries(soc0)
    pv.update({
        "Initial concentration in negative electrode [mol.m-3]":
            th_n * pv["Maximum concentration in negative electrode [mol.m-3]"],
        "Initial concentration in positive electrode [mol.m-3]":
            th_p * pv["Maximum concentration in positive electrode [mol.m-3]"],
    })
    return pv


def make_simulation(soc0: float, var_pts: dict, current: float | None = None,
                    experiment=None):
    import pybamm

    model = pybamm.lithium_ion.DFN(options={"thermal": "isothermal"})
    pv = parameter_values(soc0)
    if current is not None:
        pv.update({"Current function [A]": current})
    pts = dict(model.default_var_pts)
    pts.update(var_pts)
    types = dict(model.default_submesh_types)
    clustered = pybamm.MeshGenerator(pybamm.Exponential1DSubMesh,
                                     submesh_params={"side": "right",
                                                     "stretch": RADIAL_STRETCH})
    types["negative particle"] = clustered
    types["positive particle"] = clustered
    solver = pybamm.IDAKLUSolver(rtol=1e-8, atol=1e-8)
    return pybamm.Simulation(model, parameter_values=pv, var_pts=pts,
                             submesh_types=types, solver=solver, experiment=experiment)


def run(name: str, var_pts: dict) -> tuple[pd.DataFrame, dict]:
    import pybamm

    spec = PROTOCOLS[name]
    tic = time.perf_counter()
    if "profile" in spec:
        steps = []
        for cur, dur in spec["profile"]:
            if cur == 0.0:
                steps.append(f"Rest for {dur:g} seconds")
            elif cur > 0:
                steps.append(f"Discharge at {cur:g} A for {dur:g} seconds")
            else:
                steps.append(f"Charge at {-cur:g} A for {dur:g} seconds")
        exp = pybamm.Experiment(steps, period="1 second")
        sim = make_simulation(spec["soc0"], var_pts, experiment=exp)
        sol = sim.solve()
        t = sol["Time [s]"].entries
        v = sol["Voltage [V]"].entries
        i = sol["Current [A]"].entries
        keep = np.concatenate([[True], np.diff(t) > 1e-9])
        t, v, i = t[keep], v[keep], i[keep]
        table = pd.DataFrame({"Time [s]": t, "Current [A]": i, "Cell voltage [V]": v})
        summary = {"soc0_percent": spec["soc0"], "profile": [list(s) for s in spec["profile"]],
                   "termination": "end of profile", "t_end_s": float(t[-1])}
    else:
        cur = spec["current_A"]
        sim = make_simulation(spec["soc0"], var_pts, current=cur)
        t_max = 1.3 * 3600.0 * ONE_C_A / abs(cur)
        sol = sim.solve([0.0, t_max])
        t_end = float(sol.t[-1])
        t = np.unique(np.concatenate([[0.0, 1.0, 2.0, 5.0], np.arange(10.0, t_end, 10.0),
                                      np.arange(np.floor(t_end) - 60.0, t_end, 1.0),
                                      [t_end]]))
        t = t[(t >= 0) & (t <= t_end)]
        v = sol["Voltage [V]"](t)
        table = pd.DataFrame({"Time [s]": t, "Current [A]": cur, "Cell voltage [V]": v})
        summary = {"soc0_percent": spec["soc0"], "current_A": cur,
                   "termination": str(sol.termination), "t_end_s": t_end,
                   "capacity_Ah": abs(cur) * t_end / 3600.0}
    summary["wall_time_s"] = time.perf_counter() - tic
    summary["rows"] = len(table)
    return table, summary


def compare(ref: pd.DataFrame, other: pd.DataFrame) -> dict:
    t_end = min(ref["Time [s]"].iloc[-1], other["Time [s]"].iloc[-1])
    t = ref["Time [s]"].to_numpy()
    t = t[t <= t_end]
    d = np.interp(t, other["Time [s]"], other["Cell voltage [V]"]) - np.interp(
        t, ref["Time [s]"], ref["Cell voltage [V]"])
    return {"rms_V_mV": 1e3 * float(np.sqrt(np.mean(d**2))),
            "max_V_mV": 1e3 * float(np.max(np.abs(d)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check-convergence", action="store_true")
    ap.add_argument("--only", choices=list(PROTOCOLS), default=None)
    args = ap.parse_args()
    import pybamm

    out_json = HERE / "bpx_reference.json"
    header = json.loads(out_json.read_text()) if out_json.exists() else {}
    header.update({"cell": CELL.name, "pybamm_version": pybamm.__version__,
                   "var_pts": FINE_VAR_PTS, "radial_stretch": RADIAL_STRETCH,
                   "solver": "IDAKLU rtol=atol=1e-8", "one_C_A": ONE_C_A})
    header.setdefault("protocols", {})
    for name in ([args.only] if args.only else PROTOCOLS):
        table, summary = run(name, FINE_VAR_PTS)
        csv = f"bpx_{name}.csv"
        table.to_csv(HERE / csv, index=False, float_format="%.10g")
        summary["csv"] = csv
        if args.check_convergence:
            fine, s2 = run(name, FINER_VAR_PTS)
            conv = compare(fine, table)
            if "capacity_Ah" in summary:
                conv["capacity_rel_diff"] = summary["capacity_Ah"] / s2["capacity_Ah"] - 1.0
            conv["var_pts"] = FINER_VAR_PTS
            summary["convergence"] = conv
        header["protocols"][name] = summary
        print(name, json.dumps(summary))
        out_json.write_text(json.dumps(header, indent=2) + "\n")


if __name__ == "__main__":
    main()
