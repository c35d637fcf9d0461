"""P2D NMPC timing (paper Table III for our code) on this machine.

For Formulations IV, V and VI (SPEC.md section 4; plant Table AIII with n_r = 10
radial points, controller Table AIV with n_r = 4, 3 collocation points per region):

* simultaneous transcription (direct Radau collocation + IPOPT; the default): a whole
  closed-loop charge (IV, V: to 99.5 % SOC; VI: 60 min), median and max NMPC step,
  wall time of the whole loop, one plant simulation call (30 s);
* sequential transcription (single shooting over IDAS + IPOPT with BFGS; the paper's
  method), the live baseline: the first ``--shooting-steps`` steps of the same loop.

Ratios: against the paper's fixed numbers (45 / 55 / 65 s per step, 0.8 / 0.8 /
0.66 s per simulation call) and shooting / collocation in the same process.

    python benchmarks/bench_p2d_nmpc.py [--shooting-steps 8]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from lionmpc.studies._report import fmt_time
from lionmpc.studies.p2d_nmpc import PAPER_TIMES_S, VI_DURATION_S, P2DStudy, run_nmpc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shooting-steps", type=int, default=8)
    args = ap.parse_args()
    study = P2DStudy()
    cells = study.cells()
    # IPOPT (BFGS Hessian): CasADi's SQP stalls on the bound-active steps of IV here
    shoot = dataclasses.replace(study, transcription="shooting", solver="ipopt")
    print("P2D NMPC, dt = 30 s, plant Table AIII (n_r = 10), model Table AIV (n_r = 4)")
    header = (f"{'formulation':12s} {'steps':>5s} {'median':>9s} {'max':>9s} {'loop':>8s} "
              f"{'vs paper':>9s} {'sim call':>9s} {'vs paper':>9s} {'shooting med':>13s} "
              f"{'shoot/coll':>10s}")
    print(header)
    for form in ("IV", "V", "VI"):
        n = round(VI_DURATION_S / study.dt) if form == "VI" else None
        run = run_nmpc(study, form, cells=cells, n_steps=n)
        res = run.closed_loop
        tm = res.timing()
        base = run_nmpc(shoot, form, cells=cells, n_steps=args.shooting_steps).closed_loop
        # compare like with like: the same first steps of the collocation run
        coll_first = float(np.median(res.solve_time[: args.shooting_steps]))
        t_shoot = base.timing()["median"]
        paper_opt, paper_sim = PAPER_TIMES_S[form]
        print(f"{form:12s} {res.n_steps:5d} {fmt_time(tm['median']):>9s} "
              f"{fmt_time(tm['max']):>9s} {res.wall_time:7.2f}s "
              f"{paper_opt / tm['median']:8.0f}x {fmt_time(run.t_sim_call):>9s} "
              f"{paper_sim / run.t_sim_call:8.0f}x {fmt_time(t_shoot):>13s} "
              f"{t_shoot / coll_first:9.1f}x")
        s = run.summary()
        print(f"{'':12s} final SOC {s['final_SOC']:.2f} %, t99 {s['t99_s']:.0f} s, "
              f"fallbacks {int(res.fallback.sum())} (collocation) / "
              f"{int(base.fallback.sum())} (shooting)")


if __name__ == "__main__":
    main()
