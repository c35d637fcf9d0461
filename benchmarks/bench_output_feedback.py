"""Output feedback timing: the estimator's update and NMPC + estimator per sample, beside
the NMPC alone (full state feedback), in one process on the same charge.

The workload: Formulation V on the paper's cell (plant Table AIII, n_r = 10; controller
and estimator model Table AIV, n_r = 4), 63 A/m^2, from a rested plant at 35 % SOC
until 95 % (or ``--steps``), 2 mV voltage noise, the estimator starting at 5 % (the
estimation study's settings, ``lionmpc.studies.estimation``). Per run: median, p95 and
max of the estimator update (``observe``: predict + update) and of NMPC solve +
estimator update per sample; ratios against the state-feedback run's NMPC solve. The
estimators alone (no NMPC) are timed by ``benchmarks/bench_estimators.py``.

    python benchmarks/bench_output_feedback.py [--steps 20] [--estimators ekf mhe]
        [--bias parameters|none|disturbance] [--iterations 3]

Defaults: the estimation study's set-up (parameter estimation, the EKF's 3 update
iterations).
"""

from __future__ import annotations

import argparse

import numpy as np

from lionmpc.studies._report import fmt_time
from lionmpc.studies.estimation import EstimationStudy, run_charge
from lionmpc.studies.estimation.config import EKF_ITERATIONS
from lionmpc.studies.estimation.estimators import available
from lionmpc.studies.estimation.runs import COL_UPDATE

SOLVE = "NMPC solve time [s]"


def _stats(v: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(v)), float(np.percentile(v, 95)), float(np.max(v))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=None,
                    help="closed-loop steps (default: until 95 %% SOC, ~33 steps)")
    ap.add_argument("--estimators", nargs="+", default=["ekf", "mhe"])
    ap.add_argument("--bias", default="parameters", help="bias removal of the "
                    "estimators (parameters: the study's, none, disturbance)")
    ap.add_argument("--iterations", type=int, default=EKF_ITERATIONS,
                    help="the EKF's update iterations (default: the study's)")
    args = ap.parse_args()
    changes = {"t_charge": 30.0 * args.steps} if args.steps else {}
    study = EstimationStudy(ekf_iterations=args.iterations, **changes)
    cells = study.p2d.cells()
    print("Formulation V, 63 A/m2, plant Table AIII from 35 % SOC, model Table AIV, "
          f"dt = {study.p2d.dt:g} s, 2 mV noise, estimate from 5 %, bias removal "
          f"{args.bias}, EKF iterations {args.iterations}")
    state = run_charge(study, "base", "state", "none", float("nan"), cells).steps
    base = _stats(state[SOLVE].to_numpy(dtype=float))
    print(f"{'run':10s} {'steps':>5s} {'update med':>11s} {'p95':>9s} {'max':>9s} "
          f"{'NMPC+est med':>13s} {'p95':>9s} {'max':>9s} {'vs NMPC alone':>14s}")
    print(f"{'state':10s} {len(state):5d} {'-':>11s} {'-':>9s} {'-':>9s} "
          f"{fmt_time(base[0]):>13s} {fmt_time(base[1]):>9s} {fmt_time(base[2]):>9s} "
          f"{1.0:13.2f}x")
    for kind in args.estimators:
        if not available(kind):
            print(f"{kind:10s} not available in this version")
            continue
        s = run_charge(study, "base", kind, args.bias, 5.0, cells).steps
        upd = s[COL_UPDATE].to_numpy(dtype=float)
        tot = upd + s[SOLVE].to_numpy(dtype=float)
        u, t = _stats(upd), _stats(tot)
        print(f"{kind:10s} {len(s):5d} {fmt_time(u[0]):>11s} {fmt_time(u[1]):>9s} "
              f"{fmt_time(u[2]):>9s} {fmt_time(t[0]):>13s} {fmt_time(t[1]):>9s} "
              f"{fmt_time(t[2]):>9s} {t[0] / base[0]:13.2f}x")
    print("(ratio: median NMPC + estimator per sample / median NMPC solve with state "
          "feedback, same process)")


if __name__ == "__main__":
    main()
