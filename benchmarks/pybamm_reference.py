"""PyBaMM DFN timings for the lionmpc P2D benchmark (PyBaMM is optional: imported inside).

The DFN is the one of ``tests/data/generate_pybamm_reference.py`` (SPEC section 3
parameters, the paper's F and R, isothermal, no SEI). Each function builds the model,
mesh and solver once, runs one untimed solve (solver set-up, JIT compilation of the
CasADi functions), then times only repeated solves with ``pybamm.IDAKLUSolver``
(wall clock, ``time.perf_counter``; the solver's own ``solve_time`` is reported too).

Usable from ``bench_p2d_simulation.py`` with ``benchmarks/`` on ``sys.path``::

    from pybamm_reference import time_full_charge, time_stepping, equal_accuracy_mesh

or as a script: ``/work/venv/bin/python benchmarks/pybamm_reference.py [--target-rms MV]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from functools import cache
from pathlib import Path
from types import ModuleType

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
GENERATOR = HERE.parent / "tests" / "data" / "generate_pybamm_reference.py"

#: charge experiment of the benchmark: 63 A/m^2 (3C) from SOC 0 % to 4.2 V
CHARGE = "charge_63"
#: PyBaMM's IDAKLUSolver defaults, used for all timings
SOLVER_RTOL, SOLVER_ATOL = 1e-4, 1e-6


@cache
def reference_module() -> ModuleType:
    """``tests/data/generate_pybamm_reference.py`` imported as a module."""
    spec = importlib.util.spec_from_file_location("generate_pybamm_reference", GENERATOR)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, module)
    spec.loader.exec_module(module)
    return module


def reference_table(name: str = CHARGE) -> pd.DataFrame:
    """The converged reference curve stored in ``tests/data``."""
    return pd.read_csv(GENERATOR.parent / f"pybamm_{name}.csv")


def uniform_var_pts(n_x: int, n_r: int) -> dict[str, int]:
    """``var_pts`` with ``n_x`` finite volumes per region and ``n_r`` per particle."""
    return {"x_n": n_x, "x_s": n_x, "x_p": n_x, "r_n": n_r, "r_p": n_r}


def _built(
    var_pts: dict | None,
    name: str = CHARGE,
    radial_stretch: float | None = None,
    rtol: float = SOLVER_RTOL,
    atol: float = SOLVER_ATOL,
):
    """(discretised model, solver, t_max) for one experiment.

    ``radial_stretch=None`` keeps PyBaMM's default (uniform) submeshes; a number
    clusters the particle mesh toward the surface (``Exponential1DSubMesh``).
    """
    ref = reference_module()
    current, soc0 = ref.EXPERIMENTS[name]
    sim = ref.make_simulation(current, soc0, var_pts, radial_stretch, rtol=rtol, atol=atol)
    sim.build()
    t_max = 3600.0 * 1.2 * ref.nominal_capacity() / abs(current)
    return sim.built_model, sim.solver, t_max


def _stats(samples: list[float]) -> dict[str, float]:
    return {
        "min_s": min(samples),
        "median_s": statistics.median(samples),
        "max_s": max(samples),
        "n": len(samples),
    }


def n_states(var_pts: dict | None) -> int:
    """Number of DAE unknowns of the discretised DFN on ``var_pts``."""
    model, _, _ = _built(var_pts)
    return int(model.concatenated_initial_conditions.shape[0])


def time_full_charge(
    var_pts: dict | None = None,
    repeats: int = 5,
    radial_stretch: float | None = None,
    rtol: float = SOLVER_RTOL,
    atol: float = SOLVER_ATOL,
) -> dict:
    """Time the full 63 A/m^2 charge from SOC 0 % to 4.2 V (``var_pts=None``: default mesh).

    Returns min/median/max wall time of the solve [s], the solver's own median
    ``solve_time``, the number of states and the time at which 4.2 V was reached.
    """
    model, solver, t_max = _built(var_pts, CHARGE, radial_stretch, rtol, atol)
    solver.solve(model, [0.0, t_max])  # set-up and warm-up, not timed
    walls, inner = [], []
    for _ in range(repeats):
        tic = time.perf_counter()
        sol = solver.solve(model, [0.0, t_max])
        walls.append(time.perf_counter() - tic)
        inner.append(float(sol.solve_time.value))
    return {
        "var_pts": dict(var_pts) if var_pts else "default",
        "n_states": int(model.concatenated_initial_conditions.shape[0]),
        "t_end_s": float(sol.t[-1]),
        "termination": str(sol.termination),
        **_stats(walls),
        "solver_solve_time_median_s": statistics.median(inner),
    }


def time_stepping(
    var_pts: dict | None = None,
    dt: float = 30.0,
    max_steps: int = 200,
    radial_stretch: float | None = None,
    rtol: float = SOLVER_RTOL,
    atol: float = SOLVER_ATOL,
) -> dict:
    """Charge at 63 A/m^2 in ``dt`` steps with ``solver.step`` until 4.2 V.

    This is the pattern of a receding-horizon plant: one call per sampling interval,
    keeping the solver and its state between calls. Returns per-step statistics.
    """
    model, solver, _ = _built(var_pts, CHARGE, radial_stretch, rtol, atol)
    solver.step(None, model, dt, save=False)  # set-up and warm-up, not timed
    steps = []
    sol = None
    for _ in range(max_steps):
        tic = time.perf_counter()
        sol = solver.step(sol, model, dt, save=False)
        steps.append(time.perf_counter() - tic)
        if sol.termination != "final time":
            break
    return {
        "var_pts": dict(var_pts) if var_pts else "default",
        "dt_s": dt,
        "t_end_s": float(sol.t[-1]),
        "termination": str(sol.termination),
        **_stats(steps),
    }


def voltage_error(
    var_pts: dict | None,
    name: str = CHARGE,
    t_min: float = 30.0,
    radial_stretch: float | None = None,
    rtol: float = SOLVER_RTOL,
    atol: float = SOLVER_ATOL,
) -> dict:
    """RMS/max voltage difference [mV] of a PyBaMM mesh against the converged reference.

    Solved with the given solver tolerances, so the error includes the solver's own.
    """
    model, solver, t_max = _built(var_pts, name, radial_stretch, rtol, atol)
    ref_table = reference_table(name)
    t_ref = ref_table["Time [s]"].to_numpy()
    sol = solver.solve(model, [0.0, t_max])
    t_end = min(float(sol.t[-1]), t_ref[-1])
    t = t_ref[(t_ref >= t_min) & (t_ref <= t_end)]
    v = sol["Voltage [V]"](t)
    dv = v - np.interp(t, t_ref, ref_table["Cell voltage [V]"])
    cap = abs(reference_module().EXPERIMENTS[name][0]) * float(sol.t[-1]) / 3600.0
    cap_ref = abs(reference_module().EXPERIMENTS[name][0]) * t_ref[-1] / 3600.0
    return {
        "var_pts": dict(var_pts) if var_pts else "default",
        "n_states": int(model.concatenated_initial_conditions.shape[0]),
        "rms_V_mV": 1e3 * float(np.sqrt(np.mean(dv**2))),
        "max_V_mV": 1e3 * float(np.max(np.abs(dv))),
        "capacity_rel_err": cap / cap_ref - 1.0,
    }


def mesh_sweep(
    n_x_values=(3, 4, 5, 6, 8, 10, 20),
    n_r_values=(5, 10, 15, 20, 30, 40, 60, 80, 120),
    radial_stretch: float | None = None,
    rtol: float = SOLVER_RTOL,
    atol: float = SOLVER_ATOL,
) -> pd.DataFrame:
    """Voltage error of PyBaMM finite-volume meshes ``uniform_var_pts(n_x, n_r)``.

    (PyBaMM needs at least 3 finite volumes per region.)
    """
    rows = []
    for n_x in n_x_values:
        for n_r in n_r_values:
            try:
                row = voltage_error(
                    uniform_var_pts(n_x, n_r), radial_stretch=radial_stretch, rtol=rtol, atol=atol
                )
            except Exception as err:  # a very coarse mesh may fail to solve
                row = {"n_states": -1, "rms_V_mV": np.inf, "max_V_mV": np.inf, "error": str(err)}
            rows.append({"n_x": n_x, "n_r": n_r, **row})
    return pd.DataFrame(rows).drop(columns="var_pts", errors="ignore")


def equal_accuracy_mesh(
    target_rms_mV: float, target_max_mV: float = np.inf, sweep: pd.DataFrame | None = None
) -> dict:
    """Smallest PyBaMM mesh (fewest states) at least as accurate as the target.

    The targets are the RMS and max voltage errors [mV] of lionmpc's model (N = 3, full
    solid) against the same converged reference on the 63 A/m^2 charge.
    """
    sweep = mesh_sweep() if sweep is None else sweep
    ok = sweep[(sweep["rms_V_mV"] <= target_rms_mV) & (sweep["max_V_mV"] <= target_max_mV)]
    ok = ok.sort_values(["n_states", "rms_V_mV"])
    if ok.empty:
        raise ValueError(
            f"no mesh in the sweep reaches {target_rms_mV} mV RMS and {target_max_mV} mV max"
        )
    best = ok.iloc[0]
    return {
        "var_pts": uniform_var_pts(int(best["n_x"]), int(best["n_r"])),
        "n_states": int(best["n_states"]),
        "rms_V_mV": float(best["rms_V_mV"]),
        "max_V_mV": float(best["max_V_mV"]),
    }


def pybamm_timings(
    target_rms_mV: float,
    target_max_mV: float = np.inf,
    repeats: int = 5,
    radial_stretch: float | None = None,
    sweep: pd.DataFrame | None = None,
) -> dict:
    """The three benchmark timings: default mesh, equal-accuracy mesh, 30 s steps.

    The equal-accuracy mesh is searched on PyBaMM's default (uniform) submeshes unless
    ``radial_stretch`` is given (particles clustered toward the surface).
    """
    if sweep is None:
        sweep = mesh_sweep(
            n_x_values=(3, 4, 5, 6, 8),
            n_r_values=(10, 20, 30, 40, 60, 80, 100),
            radial_stretch=radial_stretch,
        )
    equal = equal_accuracy_mesh(target_rms_mV, target_max_mV, sweep)
    kw = {"radial_stretch": radial_stretch}
    return {
        "default_full_charge": time_full_charge(None, repeats),
        "default_accuracy": voltage_error(None),
        "default_step_30s": time_stepping(None),
        "equal_accuracy_mesh": equal,
        "equal_accuracy_full_charge": time_full_charge(equal["var_pts"], repeats, **kw),
        "equal_accuracy_step_30s": time_stepping(equal["var_pts"], **kw),
        "sweep": sweep,
    }


def comparison_table(lionmpc: dict[str, float], pybamm: dict) -> str:
    """Side-by-side timings and PyBaMM / lionmpc ratios.

    ``lionmpc`` holds median seconds under the keys ``"full_charge"`` and ``"step_30s"``
    (lionmpc's N = 3 model); ``pybamm`` is the output of :func:`pybamm_timings`.
    """
    rows = [
        ("full charge, PyBaMM default mesh", "full_charge", "default_full_charge"),
        ("full charge, PyBaMM equal-accuracy mesh", "full_charge", "equal_accuracy_full_charge"),
        ("one 30 s step, PyBaMM default mesh", "step_30s", "default_step_30s"),
        ("one 30 s step, PyBaMM equal-accuracy mesh", "step_30s", "equal_accuracy_step_30s"),
    ]
    lines = [f"{'case':44s} {'lionmpc [ms]':>13s} {'PyBaMM [ms]':>12s} {'PyBaMM/lionmpc':>15s}"]
    for label, ours, theirs in rows:
        a, b = lionmpc[ours], pybamm[theirs]["median_s"]
        lines.append(f"{label:44s} {1e3 * a:13.2f} {1e3 * b:12.2f} {b / a:15.2f}")
    eq = pybamm["equal_accuracy_mesh"]
    lines.append(
        f"(equal-accuracy PyBaMM mesh: {eq['var_pts']}, {eq['n_states']} states, "
        f"V rms {eq['rms_V_mV']:.2f} mV, max {eq['max_V_mV']:.2f} mV vs the reference)"
    )
    return "\n".join(lines)


def lionmpc_timings(n: int = 3, solid: str = "full", repeats: int = 5) -> dict:
    """Quick lionmpc timings for :func:`comparison_table` (the real benchmark is
    ``bench_p2d_simulation.py``): full 63 A/m^2 charge with ``simulate_cc`` and one
    30 s step of the plant ``Simulator``; median wall time [s], after one warm-up."""
    from lionmpc.models.p2d import P2DCell, P2DDiscretization, P2DParameters, simulate_cc
    from lionmpc.models.simulator import Simulator

    cell = P2DCell(P2DParameters(), P2DDiscretization(n_p=n, n_s=n, n_n=n, solid=solid))

    def charge():
        return simulate_cc(cell, 63.0, 0.0, v_max=4.2, t_max=1500.0)

    charge()
    walls = []
    for _ in range(repeats):
        tic = time.perf_counter()
        sol = charge()
        walls.append(time.perf_counter() - tic)
    sim = Simulator(cell.dae, 30.0)
    x, z = cell.initial_state(0.0)
    steps = []
    for _ in range(int(sol.t[-1] // 30.0)):
        tic = time.perf_counter()
        x, z = sim.step(x, z, [63.0])
        steps.append(time.perf_counter() - tic)
    return {"full_charge": statistics.median(walls), "step_30s": statistics.median(steps)}


def main() -> None:
    parser = argparse.ArgumentParser(description="PyBaMM DFN timings for the benchmark")
    parser.add_argument(
        "--target-rms",
        type=float,
        default=None,
        help="RMS voltage error [mV] to match (default: lionmpc's N = 3 full-solid error)",
    )
    parser.add_argument("--target-max", type=float, default=np.inf, help="max error [mV]")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--radial-stretch", type=float, default=None, help="cluster particle meshes (e.g. 2)"
    )
    args = parser.parse_args()
    target_rms, target_max = args.target_rms, args.target_max
    if target_rms is None:
        ours = lionmpc_voltage_error()
        target_rms, target_max = ours["rms_V_mV"], ours["max_V_mV"]
        print(f"lionmpc N=3 full: V rms {target_rms:.3f} mV, max {target_max:.3f} mV")
    out = pybamm_timings(target_rms, target_max, args.repeats, args.radial_stretch)
    with pd.option_context("display.width", 160):
        print(out["sweep"].drop(columns="error", errors="ignore").to_string(index=False))
    for key, value in out.items():
        if key != "sweep":
            print(f"{key}: {value}")
    print(comparison_table(lionmpc_timings(repeats=args.repeats), out))


def lionmpc_voltage_error(n: int = 3, solid: str = "full", n_r: int = 10) -> dict:
    """lionmpc's RMS/max voltage error [mV] on the 63 A/m^2 charge (vs the reference)."""
    from lionmpc.models.p2d import P2DCell, P2DDiscretization, P2DParameters, simulate_cc

    cell = P2DCell(P2DParameters(), P2DDiscretization(n_p=n, n_s=n, n_n=n, solid=solid,
                                                      n_r=n_r))
    sol = simulate_cc(cell, 63.0, 0.0, v_max=4.2, t_max=1500.0, dt_out=1.0)
    ref = reference_table(CHARGE)
    t_ref = ref["Time [s]"].to_numpy()
    t = t_ref[(t_ref >= 30.0) & (t_ref <= min(t_ref[-1], sol.t[-1]))]
    dv = np.interp(t, sol.t, sol.V) - np.interp(t, t_ref, ref["Cell voltage [V]"])
    return {
        "rms_V_mV": 1e3 * float(np.sqrt(np.mean(dv**2))),
        "max_V_mV": 1e3 * float(np.max(np.abs(dv))),
    }


if __name__ == "__main__":
    main()
