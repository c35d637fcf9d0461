"""Formulation V on Chen2020 with PyBaMM's DFN as the plant, against lionmpc's plant.

The same controller (Formulation V: SOC tracking with ``V <= V_max`` and
``eta_plating >= eta_min``, full state feedback) charges the Chen2020 cell twice:

* on lionmpc's own plant (the P2D collocation model of the same set, full radial
  solid, :class:`~lionmpc.studies.p2d.config.P2DStudy`'s plant discretization), fed
  through :class:`~lionmpc.estimation.state_map.P2DStateMap`;
* on PyBaMM's DFN (:class:`~lionmpc.plants.pybamm.PyBaMMPlant`, converged mesh), fed
  through :class:`~lionmpc.plants.state_map.PyBaMMStateMap`.

Set-up [decisions]: the controller model is lionmpc's shipped ``chen2020`` set (converted
from ``pybamm.ParameterValues("Chen2020")``) with the study's controller discretization;
the current limit is 3C of that set (the paper's 63 A/m^2 is 3C of its cell), the
voltage window the set's cut-offs (2.5-4.2 V); every other setting is
:class:`P2DStudy`'s (p = 4, m = 1, dt = 30 s, eta_min = 0, SOC 0 % rested start,
3 dense points per interval). A charge stops when the plant SOC reaches
``soc_stop`` (default 80 %, the level whose time is reported; the plating-limited part
of the charge lies below it). Every metric is computed from the plant's dense
trajectory (:meth:`~lionmpc.studies.p2d.runs.ChargeRun.summary`).

Run it with ``python -m lionmpc.studies.p2d.pybamm_plant`` (needs ``lionmpc[pybamm]``).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from typing import Any

import numpy as np

from lionmpc.control import NMPC, run_closed_loop
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d import P2DCell, P2DDiscretization, P2DParameters
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.studies.p2d.config import P2DStudy
from lionmpc.studies.p2d.runs import ChargeRun, LoopMonitor, from_closed_loop

#: C-rate of the current limit (of the set's 1C current density)
C_RATE_MAX = 3.0


def chen2020_study(**changes: Any) -> tuple[P2DStudy, P2DParameters]:
    """The P2DStudy for Chen2020 (current limit, voltage window from the set) and the
    lionmpc parameter set."""
    from lionmpc.params.io import load_p2d

    par = load_p2d("chen2020")
    # the study's cells are the set itself (plant and controller model); the voltage
    # window and the current limit follow from it (P2DStudy)
    base: dict[str, Any] = {"plant_params": "chen2020", "model_params": "chen2020",
                            "c_rate": C_RATE_MAX, "soc_stop": 80.0, "t_max": 3600.0}
    base.update(changes)
    return P2DStudy(**base), par  # type: ignore[arg-type]


def _charge(name: str, study: P2DStudy, ctrl_cell: P2DCell, plant: Any, x0: np.ndarray,
            z0: np.ndarray, estimator: Any, progress: bool) -> ChargeRun:
    steps = round(study.t_max / study.dt)
    monitor = LoopMonitor(steps, study.soc_stop, None, progress, name)
    try:
        res = run_closed_loop(NMPC(ctrl_cell.dae, study.config("V")), plant, x0, z0, steps,
                              u0=0.0, estimator=estimator, stop=monitor)
    finally:
        monitor.close()
    run = from_closed_loop(name, res, monitor.health(name, res, study.dt))
    if res.n_steps:
        k = res.n_steps // 2
        ticks = []
        for _ in range(3):
            tic = time.perf_counter()
            plant.step(res.x[k], res.z[k], res.u[k])
            ticks.append(time.perf_counter() - tic)
        run.t_sim_call = float(np.median(ticks))
    return run


def compare_plants(study: P2DStudy | None = None, progress: bool = False,
                   plant_options: Any = None) -> dict[str, Any]:
    """Run Formulation V on lionmpc's plant and on PyBaMM's DFN (see the module
    docstring); returns ``{"lionmpc": ChargeRun, "pybamm": ChargeRun, "table": {plant:
    metrics}}`` with per plant: time to 80 % SOC [s], min plating overpotential [V],
    max voltage [V] (dense plant trajectory), outcome, steps, median NMPC solve time,
    median loop step time and median plant call [s]."""
    import pybamm

    from lionmpc.plants.pybamm import PyBaMMPlant
    from lionmpc.plants.state_map import PyBaMMStateMap

    if study is None:
        study, par = chen2020_study()
    else:
        from lionmpc.params.io import load_p2d

        par = load_p2d("chen2020")
    n = study.n_points
    ctrl_cell = P2DCell(par, P2DDiscretization.uniform(n, solid=study.model_solid,
                                                       n_r=study.model_n_r), name="model")
    own_cell = P2DCell(par, P2DDiscretization.uniform(n, solid=study.plant_solid,
                                                      n_r=study.plant_n_r), name="plant")
    own = Simulator(own_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    x0, z0 = own_cell.initial_state(study.soc0)
    runs = {"lionmpc": _charge("formulation-V-lionmpc-plant", study, ctrl_cell, own, x0, z0,
                               P2DStateMap(own_cell, ctrl_cell), progress)}
    pb = PyBaMMPlant(pybamm.ParameterValues("Chen2020"), study.dt,
                     soc_window=(par.theta_min, par.theta_max), substeps=study.substeps,
                     options=plant_options)
    xp, zp = pb.rest_state(*par.stoichiometries(study.soc0))
    runs["pybamm"] = _charge("formulation-V-pybamm-plant", study, ctrl_cell, pb, xp, zp,
                             PyBaMMStateMap(pb, ctrl_cell), progress)
    table = {}
    for key, run in runs.items():
        res = run.closed_loop
        s = run.summary()
        table[key] = {"t80_s": s["t80_s"], "eta_min_V": s["eta_min_V"],
                      "V_max_V": s["V_max_V"], "final_SOC": s["final_SOC"],
                      "outcome": res.outcome, "steps": res.n_steps,
                      "solve_time_median_s": float(np.median(res.solve_time)),
                      "step_time_median_s": float(np.median(res.step_time)),
                      "plant_call_median_s": run.t_sim_call,
                      "I_max_A_m2": study.I_max}
    return {"lionmpc": runs["lionmpc"], "pybamm": runs["pybamm"], "table": table,
            "study": dataclasses.asdict(study)}


def main() -> None:
    """Print the comparison table as JSON."""
    out = compare_plants(progress=True)
    json.dump(out["table"], sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
