"""Update time of the EKF and the MHE on the P2D, same measurement sequence, one process.

Workload: the paper's plant ("paper", Table AIII, n_r = 10) charged at 2C (42 A/m^2)
from 20 % SOC for 15 min (30 samples of 30 s), voltage measured with 2 mV noise
(seed 0); the estimators use the controller's cell ("paper-controller", Table AIV,
n_r = 4) and start from 50 % SOC (30 points off), with the estimation study's set-up
(``lionmpc.studies.estimation``: covariances along the SOC direction, the EKF with
``EKF_ITERATIONS`` update iterations; voltage only, no bias removal). Each estimator gets the same
measurements, the estimators take turns at every sample (so load changes of a shared
machine hit all of them alike); the time of ``observe`` is taken per sample. Prints
median / p95 / max update time per estimator, the ratio to the EKF, NLP iterations and
the SOC error after 10 min and at the end.

    python benchmarks/bench_estimators.py [--samples 30] [--windows 10 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lionmpc.estimation import ExtendedKalmanFilter, MovingHorizonEstimator
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.studies.estimation.config import EKF_ITERATIONS
from lionmpc.studies.estimation.estimators import covariances
from lionmpc.studies.p2d import P2DStudy


def measurements(n: int, current: float = 42.0, soc0: float = 20.0, noise: float = 2e-3
                 ) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, P2DStudy, object]:
    study = P2DStudy()
    plant, model = study.cells()
    dae = plant.dae
    sim = Simulator(dae, study.dt, DEFAULT_OPTIONS)
    x, z = plant.initial_state(soc0)
    u, rng = np.array([0.0]), np.random.default_rng(0)
    ys, us, soc = [], [], []
    for _ in range(n):
        y = np.asarray(dae.output_function(x, dae.consistent_algebraic(x, u, z), u)).ravel()
        soc.append(y[dae.output_index("SOC")])
        y[dae.output_index("V")] += noise * rng.standard_normal()
        ys.append(y)
        us.append(u)
        u = np.array([current])
        x, z = sim.step(x, z, u)
    return ys, us, np.array(soc), study, model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=30)
    ap.add_argument("--windows", type=int, nargs="+", default=[10, 5])
    args = ap.parse_args()
    ys, us, soc_true, study, model = measurements(args.samples)
    dae = model.dae
    xs = model.layout.x_slices()
    lb, ub = np.full(dae.nx, 1e-4), np.full(dae.nx, 1 - 1e-4)
    for key in ("c_p", "c_s", "c_n"):
        lb[xs[key]], ub[xs[key]] = 1e-3, 10.0
    xg, zg = model.initial_state(50.0)
    P0, Q_w = covariances(model, 50.0)  # the estimation study's
    kw = dict(Q_w=Q_w, R_v=(2e-3) ** 2, x0=xg, z0=zg, P0=P0, options=DEFAULT_OPTIONS,
              x_lb=lb, x_ub=ub)
    estimators: dict[str, object] = {"EKF": ExtendedKalmanFilter(
        dae, study.dt, ["V"], iterations=EKF_ITERATIONS, **kw)}
    build = {}
    for N in args.windows:
        t0 = time.perf_counter()
        estimators[f"MHE N={N}"] = MovingHorizonEstimator(dae, study.dt, ["V"], N=N, **kw)
        build[f"MHE N={N}"] = time.perf_counter() - t0
    i10 = min(20, args.samples - 1)  # 10 min = 20 samples of 30 s
    # interleaved per sample, so that load changes of a shared machine hit all alike
    times: dict[str, list[float]] = {name: [] for name in estimators}
    soc_err: dict[str, list[float]] = {name: [] for name in estimators}
    for y, u, s in zip(ys, us, soc_true, strict=True):
        for name, est in estimators.items():
            t0 = time.perf_counter()
            xh, zh = est.observe(y, u)
            times[name].append(time.perf_counter() - t0)
            soc_err[name].append(dae.evaluate_outputs(
                xh, dae.consistent_algebraic(xh, u, zh), u)["SOC"] - s)
    rows = {}
    for name, est in estimators.items():
        t = np.array(times[name][1:])  # the first sample has no prediction
        rows[name] = (np.median(t), np.percentile(t, 95), t.max(), soc_err[name], est)
    base = rows["EKF"][0]
    print(f"P2D, {args.samples} samples of {study.dt:g} s, 2C from 20 % SOC, estimate "
          "from 50 %, 2 mV noise (machine possibly loaded: compare ratios)")
    print(f"{'estimator':<10} {'median [s]':>10} {'p95 [s]':>9} {'max [s]':>9} "
          f"{'/EKF':>6} {'iter med/max':>12} {'SOC err 10 min':>15} {'end':>7}")
    for name, (med, p95, mx, err, est) in rows.items():
        its = getattr(est, "iterations", None)  # the MHE's per-solve NLP iterations
        it = (f"{np.median(its[1:]):.0f}/{max(its)}" if isinstance(its, list | tuple) and its
              else "-")
        print(f"{name:<10} {med:10.3f} {p95:9.3f} {mx:9.3f} {med / base:6.2f} {it:>12} "
              f"{err[i10]:+14.2f}% {err[-1]:+6.2f}%")
    for name, b in build.items():
        fails = rows[name][4].failed_solves
        print(f"{name}: NLP build {b:.1f} s, failed solves {fails}")


if __name__ == "__main__":
    main()
