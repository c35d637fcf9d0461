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
import statistics
import time
from collections.abc import Callable

from lionmpc.models.p2d import P2DCell, P2DDiscretization, simulate_cc
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import IntegratorOptions, Simulator


def _median(fun: Callable[[], object], repeats: int) -> float:
    fun()  # warm-up (builds integrators)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fun()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_full_charge(solid: str = "fast", repeats: int = 20,
                      options: IntegratorOptions | None = None) -> float:
    """Median seconds of one 3C charge SOC 0 % -> 4.2 V (N = 3)."""
    cell = P2DCell(discretization=P2DDiscretization(n_p=3, n_s=3, n_n=3, solid=solid))
    return _median(lambda: simulate_cc(cell, 63.0, 0.0, v_max=4.2, options=options),
                   repeats)


def bench_step_30s(solid: str = "fast", repeats: int = 50,
                   options: IntegratorOptions | None = None) -> tuple[float, float]:
    """Median seconds of one 30 s ``Simulator.step`` and of its consistent init alone."""
    cell = P2DCell(discretization=P2DDiscretization(solid=solid))
    x, z = simulate_cc(cell, 63.0, 0.0, t_max=300.0).final_state
    sim = Simulator(cell.dae, 30.0, options or DEFAULT_OPTIONS)
    step = _median(lambda: sim.step(x, z, [63.0]), repeats)
    init = _median(lambda: cell.dae.consistent_algebraic(x, [63.0], z), repeats)
    return step, init


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--jit", action="store_true", help="also time JIT-compiled IDAS (gcc)")
    ap.add_argument("--pybamm", action="store_true",
                    help="also time PyBaMM's DFN (pybamm_reference.py) and print ratios")
    args = ap.parse_args(argv)
    variants = {"no jit": DEFAULT_OPTIONS}
    if args.jit:
        variants["jit"] = IntegratorOptions(
            abstol=DEFAULT_OPTIONS.abstol, reltol=DEFAULT_OPTIONS.reltol,
            max_num_steps=DEFAULT_OPTIONS.max_num_steps,
            extra={**DEFAULT_OPTIONS.extra, "jit": True, "compiler": "shell",
                   "jit_options": {"flags": ["-O2"]}})
    for name, opts in variants.items():
        for solid in ("fast", "full"):
            t = bench_full_charge(solid, args.repeats, opts)
            print(f"[{name}] 3C charge SOC 0 -> 4.2 V, N=3, solid={solid}: "
                  f"{t * 1e3:.2f} ms (median of {args.repeats})")
        step, init = bench_step_30s("fast", 5 * args.repeats, opts)
        print(f"[{name}] Simulator.step 30 s, N=3 fast: {step * 1e3:.3f} ms "
              f"(of which consistent init {init * 1e3:.3f} ms)")
    if args.pybamm:
        print(bench_pybamm_comparison(max(3, args.repeats // 4)))


def bench_pybamm_comparison(repeats: int = 5) -> str:
    """lionmpc (N = 3, full solid) against PyBaMM's DFN: timings and PyBaMM/lionmpc ratios.

    PyBaMM (optional) is timed by ``pybamm_reference.py``: the full charge on its default
    mesh and on the coarsest mesh at least as accurate as lionmpc's N = 3 model against
    the converged reference, and 30 s ``solver.step`` calls.
    """
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import pybamm_reference as pr

    err = pr.lionmpc_voltage_error(3, "full")
    pyb = pr.pybamm_timings(err["rms_V_mV"], err["max_V_mV"], repeats)
    ours = {"full_charge": bench_full_charge("full", repeats),
            "step_30s": bench_step_30s("full", 5 * repeats)[0]}
    return (f"lionmpc N=3 full vs PyBaMM reference: V rms {err['rms_V_mV']:.2f} mV, "
            f"max {err['max_V_mV']:.2f} mV\n" + pr.comparison_table(ours, pyb))


if __name__ == "__main__":
    main()
