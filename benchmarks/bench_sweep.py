"""Sweep throughput on Dask: closed loops per minute with 1 and 2 workers, threads vs
processes, and the scheduler's overhead per task.

One process runs the same sweep (the paper cell, ``--points`` points over p and the
plant's Ds_p, each a charge of ``--t-max`` s at dt = 60 s, coarse mesh) for each
configuration, every run into a fresh folder (no resume), and prints per run:

* wall time of ``run_sweep`` (cluster start-up included) and closed loops per minute;
* the steady-state rate: rows per minute between the first and the last finished row
  (cluster start-up and the first NLP builds excluded);
* median / p95 / max of the per-point task time (``Wall time [s]`` of the rows);
* the speed-up ratio of 2 workers over 1 (same mode) and of processes over threads.

Then the per-task scheduler overhead: ``--noop`` no-op tasks through the same kind of
cluster, time per task (submit to result, median of 3 batches).

    python benchmarks/bench_sweep.py [--points 12] [--t-max 1800] [--modes threads,processes]

The machine may be loaded by other jobs: read the ratios (same process, same sweep),
not the absolute times.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def _spec(points: int, t_max: float):
    from lionmpc.charge import ChargeConfig
    from lionmpc.sweep.spec import SweepSpec

    base = ChargeConfig(params="paper-controller", plant="paper", i_max=63.0, eta_min=0.0,
                        dt=60.0, t_max=t_max, n_points=2, plant_n_r=4, model_n_r=3)
    p_values = (2, 3, 4)
    n_mis = max(1, -(-points // len(p_values)))
    mis = tuple(float(v) for v in np.linspace(-30.0, 30.0, n_mis))
    return SweepSpec(base=base, grid=(("tuning.p", p_values),),
                     mismatch=(("Ds_p", mis),))


def _noop(i: int) -> int:
    return i


def _overhead(processes: bool, n: int) -> float:
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=processes,
                      dashboard_address=":0", silence_logs=40) as cluster, \
            Client(cluster) as client:
        client.gather(client.map(_noop, range(10), pure=False))  # warm
        per = []
        for _ in range(3):
            t0 = time.perf_counter()
            client.gather(client.map(_noop, range(n), pure=False))
            per.append((time.perf_counter() - t0) / n)
    return float(np.median(per))


def main() -> None:
    from lionmpc.sweep.execute import run_sweep

    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=12)
    ap.add_argument("--t-max", type=float, default=1800.0)
    ap.add_argument("--modes", default="threads,processes")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--noop", type=int, default=200)
    args = ap.parse_args()
    spec = _spec(args.points, args.t_max)
    n = len(spec.points().points)
    print(f"sweep: {n} points, t_max {args.t_max:g} s, dt 60 s (machine possibly loaded)")
    rates: dict[tuple[str, int], float] = {}
    for mode in args.modes.split(","):
        for w in (int(x) for x in args.workers.split(",")):
            with tempfile.TemporaryDirectory() as out:
                stamps: list[float] = []

                def tick(ev, stamps=stamps) -> None:
                    if ev.row is not None:
                        stamps.append(time.perf_counter())

                t0 = time.perf_counter()
                res = run_sweep(spec, out, n_workers=w, processes=(mode == "processes"),
                                resume=False, log=None, progress=tick)
                wall = time.perf_counter() - t0
            steady = (60.0 * (len(stamps) - 1) / (stamps[-1] - stamps[0])
                      if len(stamps) > 1 and stamps[-1] > stamps[0] else float("nan"))
            rows = res.rows
            task = rows["Wall time [s]"].to_numpy(float)
            steps = int(rows["Steps"].sum())
            ok = int((rows["status"] == "completed").sum())
            rate = 60.0 * n / wall
            rates[(mode, w)] = rate
            print(f"{mode:9s} {w} worker(s): wall {wall:7.1f} s, {rate:6.1f} loops/min "
                  f"(steady {steady:6.1f}), "
                  f"task median {np.median(task):.2f} s p95 {np.percentile(task, 95):.2f} s "
                  f"max {task.max():.2f} s; {ok}/{n} completed, {steps} NMPC steps")
    for mode in args.modes.split(","):
        if (mode, 1) in rates and (mode, 2) in rates:
            print(f"speed-up 2 vs 1 worker ({mode}): "
                  f"{rates[(mode, 2)] / rates[(mode, 1)]:.2f}x")
    for w in (1, 2):
        if ("threads", w) in rates and ("processes", w) in rates:
            print(f"processes / threads, {w} worker(s): "
                  f"{rates[('processes', w)] / rates[('threads', w)]:.2f}x")
    for mode in args.modes.split(","):
        per = _overhead(mode == "processes", args.noop)
        print(f"scheduler overhead ({mode}, 2 workers): {1e3 * per:.2f} ms per no-op task")


if __name__ == "__main__":
    main()
