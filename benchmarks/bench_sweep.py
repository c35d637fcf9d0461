"""Sweep throughput on Dask: closed loops per minute with 1 and 2 workers, threads vs
processes, and the scheduler's overhead per task.

One process runs the same sweep (the paper cell, ``--points`` points over p and the
plant's Ds_p, each a charge of ``--t-max`` s at dt = 60 s, coarse mesh) for each
configuration, every run into a fresh folder (no resume), and prints per run:

* wall time of ``run_sweep`` on an already started cluster and closed loops per
  minute, for each configuration in turn, ``--rounds`` times (interleaved, so a change
  of the machine's load hits every configuration alike; round 0 includes the workers'
  NLP builds, later rounds reuse their caches); the cluster start-up time apart;
* median / p95 / max of the per-point task time (``Wall time [s]`` of the rows) and
  the CPU seconds per point (the workers' processes; threads: this whole process), the
  number that a loaded machine does not blur;
* the speed-up ratio of 2 workers over 1 (same mode) and of processes over threads
  (medians over the rounds).

Then the per-task scheduler overhead: ``--noop`` no-op tasks through the same kind of
cluster, time per task (submit to result, median of 3 batches).

    python benchmarks/bench_sweep.py [--points 12] [--t-max 900] [--rounds 2]
        [--modes threads,processes] [--workers 1,2]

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


def _cpu() -> float:
    return time.process_time()


def _cpu_total(client, processes: bool) -> float:
    """CPU seconds used so far by the cluster's workers (threads: this process)."""
    if not processes:
        return time.process_time()
    return float(sum(client.run(_cpu).values()))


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
    from distributed import Client, LocalCluster

    from lionmpc.sweep.execute import run_sweep

    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=12)
    ap.add_argument("--t-max", type=float, default=900.0)
    ap.add_argument("--modes", default="threads,processes")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--noop", type=int, default=200)
    args = ap.parse_args()
    spec = _spec(args.points, args.t_max)
    n = len(spec.points().points)
    print(f"sweep: {n} points, t_max {args.t_max:g} s, dt 60 s; {args.rounds} rounds, the "
          "configurations interleaved (machine possibly loaded: read the ratios)")
    configs = [(m, int(w)) for m in args.modes.split(",") for w in args.workers.split(",")]
    clusters, clients, startup = {}, {}, {}
    for mode, w in configs:
        t0 = time.perf_counter()
        clusters[(mode, w)] = LocalCluster(n_workers=w, threads_per_worker=1,
                                           processes=(mode == "processes"),
                                           dashboard_address=":0", silence_logs=40)
        clients[(mode, w)] = Client(clusters[(mode, w)])
        startup[(mode, w)] = time.perf_counter() - t0
    rates: dict[tuple[str, int], list[float]] = {c: [] for c in configs}
    tasks: dict[tuple[str, int], list[float]] = {c: [] for c in configs}
    cpu: dict[tuple[str, int], list[float]] = {c: [] for c in configs}
    try:
        for r in range(args.rounds):
            for cfg in configs:
                procs = cfg[0] == "processes"
                with tempfile.TemporaryDirectory() as out:
                    c0 = _cpu_total(clients[cfg], procs)
                    t0 = time.perf_counter()
                    res = run_sweep(spec, out, scheduler=clients[cfg], resume=False, log=None)
                    wall = time.perf_counter() - t0
                    cpu[cfg].append((_cpu_total(clients[cfg], procs) - c0) / n)
                rows = res.rows
                ok = int((rows["status"] == "completed").sum())
                rates[cfg].append(60.0 * n / wall)
                tasks[cfg] += list(rows["Wall time [s]"].to_numpy(float))
                print(f"round {r}: {cfg[0]:9s} {cfg[1]} worker(s): wall {wall:6.1f} s, "
                      f"{60.0 * n / wall:6.1f} loops/min, CPU {cpu[cfg][-1]:.2f} s per point; "
                      f"{ok}/{n} completed, "
                      f"{int(rows['Steps'].sum())} NMPC steps")
    finally:
        for c in clients.values():
            c.close()
        for c in clusters.values():
            c.close()
    print("\nper configuration (all rounds; round 0 includes each worker's NLP builds):")
    med = {}
    for cfg in configs:
        t = np.array(tasks[cfg])
        med[cfg] = float(np.median(rates[cfg]))
        print(f"{cfg[0]:9s} {cfg[1]} worker(s): cluster start {startup[cfg]:5.1f} s; "
              f"{med[cfg]:6.1f} loops/min (median of rounds), CPU per point "
              f"{np.median(cpu[cfg]):.2f} s; task time median "
              f"{np.median(t):.2f} s p95 {np.percentile(t, 95):.2f} s max {t.max():.2f} s")
    for mode in args.modes.split(","):
        if (mode, 1) in med and (mode, 2) in med:
            print(f"speed-up 2 vs 1 worker ({mode}): {med[(mode, 2)] / med[(mode, 1)]:.2f}x")
    for w in (1, 2):
        if ("threads", w) in med and ("processes", w) in med:
            print(f"processes / threads, {w} worker(s): "
                  f"{med[('processes', w)] / med[('threads', w)]:.2f}x")
    for mode in args.modes.split(","):
        per = _overhead(mode == "processes", args.noop)
        print(f"scheduler overhead ({mode}, 2 workers): {1e3 * per:.2f} ms per no-op task")


if __name__ == "__main__":
    main()
