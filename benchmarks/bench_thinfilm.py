"""Thin-film NMPC timing (paper Table III, Formulation III) on this machine.

Prints the median and max NMPC step time over a closed loop, one simulation call,
and ratios against (a) the paper's fixed numbers and (b) a live baseline run in the
same process: the same NMPC with IPOPT instead of the default SQP.

    python benchmarks/bench_thinfilm.py
"""

from __future__ import annotations

import dataclasses

from lionmpc.control import NMPC, run_closed_loop
from lionmpc.models.simulator import Simulator
from lionmpc.models.thinfilm import ThinFilmParameters, thin_film_initial_state, thin_film_model
from lionmpc.studies._report import fmt_time, median_time
from lionmpc.studies.thinfilm import PAPER_OPTIMIZATION_S, PAPER_SIMULATION_S, ThinFilmStudy


def closed_loop_timing(solver: str, I_max: float) -> dict[str, float]:
    study = ThinFilmStudy()
    params = ThinFilmParameters()
    model = thin_film_model(params)
    plant = Simulator(thin_film_model(params.replace(W=params.W * 1.1)), study.dt)
    x0, z0 = thin_film_initial_state(model, study.y0)
    cfg = dataclasses.replace(study.config(I_max), solver=solver)
    res = run_closed_loop(NMPC(model, cfg), plant, x0, z0, study.n_steps)
    return res.timing()


def main() -> None:
    params = ThinFilmParameters()
    sim = Simulator(thin_film_model(params), 100.0)
    x0, z0 = thin_film_initial_state(sim.model, 0.05)
    t_sim = median_time(lambda: sim.step(x0, z0, [2.0]), repeats=200)
    print("Thin-film NMPC (Formulation III, p = m = 3, dt = 100 s), 50 closed-loop steps")
    print(f"{'case':28s} {'median':>10s} {'max':>10s} {'vs paper 1 s':>13s} {'vs IPOPT':>9s}")
    for I_max in (2.0, 3.0):
        base = closed_loop_timing("ipopt", I_max)
        ours = closed_loop_timing("sqpmethod", I_max)
        for name, tm in (("sqpmethod (default)", ours), ("ipopt (baseline)", base)):
            print(f"I_max={I_max:g} {name:20s} {fmt_time(tm['median']):>10s} "
                  f"{fmt_time(tm['max']):>10s} {PAPER_OPTIMIZATION_S / tm['median']:>12.0f}x "
                  f"{base['median'] / tm['median']:>8.2f}x")
    print(f"one simulation call (100 s, IDAS): {fmt_time(t_sim)}  "
          f"(paper {PAPER_SIMULATION_S * 1e3:.1f} ms: {PAPER_SIMULATION_S / t_sim:.0f}x faster)")


if __name__ == "__main__":
    main()
