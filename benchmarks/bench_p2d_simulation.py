"""Timing of P2D simulations (median over repeats, ``time.perf_counter``).

Run: ``python benchmarks/bench_p2d_simulation.py [--repeats N]``.
Measurements (one function each, returning seconds):

* full 63 A/m^2 (3C) charge from SOC 0 % to 4.2 V, N = 3 per region, fast and full
  solid models (``simulate_cc``: IDAS, output every 10 s, v_max event located);
* one 30 s plant step (``Simulator(cell.dae, 30).step``) from a mid-charge state,
  with its consistent-initialization share.

A PyBaMM comparison can be added as further ``bench_*`` functions and listed in main.
"""

from __future__ import annotations

import argparse
import dataclasses

from lionmpc.models.p2d import P2DCell, P2DDiscretization, simulate_cc
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.studies._report import median_time


def bench_full_charge(solid: str = "fast", repeats: int = 20,
                      options: IntegratorOptions | None = None, n_r: int = 10) -> float:
    """Median seconds of one 3C charge SOC 0 % -> 4.2 V (N = 3)."""
    cell = P2DCell(discretization=P2DDiscretization(n_p=3, n_s=3, n_n=3, solid=solid,
                                                    n_r=n_r))
    return median_time(lambda: simulate_cc(cell, 63.0, 0.0, v_max=4.2, options=options),
                       repeats=repeats)


def bench_step_30s(solid: str = "fast", repeats: int = 50,
                   options: IntegratorOptions | None = None, n_r: int = 10
                   ) -> tuple[float, float]:
    """Median seconds of one 30 s ``Simulator.step`` and of its consistent init alone."""
    cell = P2DCell(discretization=P2DDiscretization(solid=solid, n_r=n_r))
    x, z = simulate_cc(cell, 63.0, 0.0, t_max=300.0).final_state
    sim = Simulator(cell.dae, 30.0, options or DEFAULT_OPTIONS)
    step = median_time(lambda: sim.step(x, z, [63.0]), repeats=repeats)
    init = median_time(lambda: cell.dae.consistent_algebraic(x, [63.0], z), repeats=repeats)
    return step, init


#: settings timed: the defaults, and the fastest at equal accuracy (IDAS tolerance 1e-4:
#: 0.04 mV from 1e-10; n_r = 5: same 0.2 mV error against PyBaMM as n_r = 10; JIT)
SETTINGS = {
    "default (tol 1e-5, n_r 10)": (DEFAULT_OPTIONS, 10),
    "tol 1e-4, n_r 5": (dataclasses.replace(DEFAULT_OPTIONS, abstol=1e-4, reltol=1e-4), 5),
    "tol 1e-4, n_r 5, jit": (dataclasses.replace(DEFAULT_OPTIONS, abstol=1e-4, reltol=1e-4,
                                                 jit=True), 5),
}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-jit", action="store_true", help="skip the JIT settings (no gcc)")
    ap.add_argument("--pybamm", action="store_true",
                    help="also time PyBaMM's DFN (pybamm_reference.py) and print ratios")
    args = ap.parse_args(argv)
    settings = {k: v for k, v in SETTINGS.items() if not (args.no_jit and v[0].jit)}
    ours = {}
    for name, (opts, n_r) in settings.items():
        t_full = bench_full_charge("full", args.repeats, opts, n_r=n_r)
        t_fast = bench_full_charge("fast", args.repeats, opts)
        step, init = bench_step_30s("full", 5 * args.repeats, opts, n_r=n_r)
        ours[name] = {"full_charge": t_full, "step_30s": step, "n_r": n_r}
        print(f"[{name}] 3C charge SOC 0 -> 4.2 V, N=3: full solid {t_full * 1e3:.2f} ms, "
              f"fast solid {t_fast * 1e3:.2f} ms; one 30 s step (full solid) "
              f"{step * 1e3:.3f} ms (consistent init {init * 1e3:.3f} ms)")
    if args.pybamm:
        print(bench_pybamm_comparison(ours, max(3, args.repeats // 4)))


def bench_pybamm_comparison(ours: dict[str, dict], repeats: int = 5) -> str:
    """lionmpc (N = 3, full solid) against PyBaMM's DFN: timings and PyBaMM/lionmpc ratios.

    ``ours``: setting name -> {"full_charge", "step_30s" (median seconds), "n_r"}, as
    measured by :func:`main` before PyBaMM is imported. PyBaMM (optional) is timed by
    ``pybamm_reference.py``: the full charge on its default mesh and on the coarsest
    mesh at least as accurate as lionmpc's N = 3 model against the converged
    reference, and 30 s ``solver.step`` calls; model built once, solve only (as for
    lionmpc: integrators, and JIT code, are built in the warm-up call).
    """
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import pybamm_reference as pr

    err = pr.lionmpc_voltage_error(3, "full")
    pyb = pr.pybamm_timings(err["rms_V_mV"], err["max_V_mV"], repeats)
    out = []
    for name, t in ours.items():
        e = pr.lionmpc_voltage_error(3, "full", n_r=t["n_r"])
        out.append(f"lionmpc [{name}] vs PyBaMM reference: V rms {e['rms_V_mV']:.2f} mV, "
                   f"max {e['max_V_mV']:.2f} mV\n" + pr.comparison_table(t, pyb))
    return "\n".join(out)


if __name__ == "__main__":
    main()
