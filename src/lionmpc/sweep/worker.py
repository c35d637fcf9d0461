"""One point of a sweep on a worker: build (or reuse) the controller and the plant, run
the charge, return its row (:mod:`lionmpc.sweep.schema`).

A task is plain data (:meth:`lionmpc.sweep.spec.Point.task`: the point's charge
configuration as a dict); the CasADi objects are built on the worker and kept in its
:class:`WorkerCache`, so a worker builds each NLP once and reuses it for every point
that shares it [decision: the NLP of a controller depends on the controller's cell and
discretization, the tuning, the objective and the bounds (:func:`controller_key`); a
plant mismatch changes only the plant, whose integrator is cheap next to the NLP and is
cached by its own key (:func:`plant_key`)]. The controller is reset by
``run_closed_loop`` before each run, so a cached one carries no warm start between
points.

The run is the one ``lionmpc charge`` does (the pieces of :mod:`lionmpc.charge.run`:
cells, resolved settings, NMPC configuration, start state, estimator, the charge
summary), without the run folder. A failure of any kind becomes a ``"failed"`` row with
its reason: it never raises.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.charge.config import ChargeConfig
from lionmpc.sweep.schema import TRAJECTORIES_DIR, empty_row

#: the fields of a charge configuration that shape the controller's NLP (with the
#: resolved bounds, see :func:`controller_key`)
NLP_FIELDS = ("params", "n_points", "model_n_r", "objective", "soc_target",
              "voltage_target", "voltage_profile", "v_min", "v_max", "i_max", "eta_min",
              "theta_surf_max", "c_min", "p", "m", "dt", "Q", "R", "transcription",
              "solver", "rti", "jit")
#: the fields that shape the plant (its cell, mismatch included, and integrator)
PLANT_FIELDS = ("params", "plant", "plant_mismatch", "n_points", "plant_n_r", "dt",
                "substeps")
#: the fields of the controller's cell
MODEL_FIELDS = ("params", "n_points", "model_n_r")


def controller_key(cfg: ChargeConfig, resolved: dict[str, Any]) -> tuple:
    """The cache key of the controller of ``cfg`` (``resolved``: the run's derived
    settings: voltage window and current limit)."""
    vals = {k: getattr(cfg, k) for k in NLP_FIELDS}
    vals.update({k: resolved[k] for k in ("v_min", "v_max", "i_max")})
    return tuple(vals.items())


def plant_key(cfg: ChargeConfig) -> tuple:
    """The cache key of the plant of ``cfg``."""
    return tuple((k, getattr(cfg, k)) for k in PLANT_FIELDS)


def model_key(cfg: ChargeConfig) -> tuple:
    """The cache key of the controller's cell of ``cfg``."""
    return tuple((k, getattr(cfg, k)) for k in MODEL_FIELDS)


@dataclass
class WorkerCache:
    """The built objects of one worker (thread): controllers, plants, model cells, each
    an LRU of at most ``max_entries``; ``builds`` / ``hits`` count per kind
    (``"controller"``, ``"plant"``, ``"model"``)."""

    max_entries: int = 16
    builds: Counter = field(default_factory=Counter)
    hits: Counter = field(default_factory=Counter)
    _store: dict[str, OrderedDict] = field(default_factory=dict)

    def get(self, kind: str, key: Hashable, build: Callable[[], Any]) -> Any:
        """The cached object of ``kind`` under ``key``, built by ``build()`` if absent."""
        store = self._store.setdefault(kind, OrderedDict())
        if key in store:
            store.move_to_end(key)
            self.hits[kind] += 1
            return store[key]
        obj = build()
        self.builds[kind] += 1
        store[key] = obj
        while len(store) > self.max_entries:
            store.popitem(last=False)
        return obj


_LOCAL = threading.local()

#: one closed loop at a time per process [decision, measured]: CasADi's calls hold the
#: GIL (two worker threads ran the benchmark sweep at 0.7x the rate of one) and two
#: threads solving at once crashed the process (a segmentation fault in 1 of 2 runs of
#: the 10-point test sweep on 2 threads; IPOPT's linear solver MUMPS is not
#: thread-safe). Worker threads of one process therefore take turns; parallel points
#: need worker processes (the default of ``run_sweep``).
_RUN_LOCK = threading.Lock()


def worker_cache() -> WorkerCache:
    """This thread's :class:`WorkerCache` (a Dask worker runs its tasks on a fixed pool
    of threads; one cache per thread keeps a controller to one thread at a time)."""
    cache = getattr(_LOCAL, "cache", None)
    if cache is None:
        cache = _LOCAL.cache = WorkerCache()
    return cache


def worker_name() -> str:
    """The Dask worker's address, or ``"local"`` outside a worker."""
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return "local"


def cache_stats() -> dict[str, dict[str, int]]:
    """This thread's cache counters (``{"builds": {...}, "hits": {...}}``)."""
    cache = worker_cache()
    return {"builds": dict(cache.builds), "hits": dict(cache.hits)}


def _bound_violations(res: Any, ncfg: Any) -> int:
    """Dense plant points beyond any output bound of the controller by more than
    :data:`lionmpc.report.metrics.COUNT_TOL`."""
    from lionmpc.report.metrics import COUNT_TOL

    n = 0
    for name, (lo, hi) in ncfg.output_bounds.items():
        if name not in res.output_names:
            continue
        n += res.violation(name, lo - COUNT_TOL, hi + COUNT_TOL)["n_points"]
    return int(n)


def _status(health: Any) -> tuple[str, str]:
    from lionmpc.studies._health import OUTCOME_FAILED, OUTCOME_INTERRUPTED

    if health.outcome == OUTCOME_FAILED:
        return "failed", health.detail
    if health.outcome == OUTCOME_INTERRUPTED:
        return "stopped", health.detail
    problem = health.problem()
    if problem is not None:
        return "degraded", problem
    return "completed", health.detail


def _write_trajectory(res: Any, folder: Path, point_id: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".{point_id}.parquet.tmp"
    res.to_dense_frame().to_parquet(tmp, index=False)
    tmp.replace(folder / f"{point_id}.parquet")


def _run(cfg: ChargeConfig, cache: WorkerCache, row: dict[str, Any],
         trajectory: Path | None) -> None:
    from lionmpc.charge.run import (
        RUN_NAME,
        _estimator,
        _make_plant,
        _start_state,
        nmpc_config,
        resolve_cells,
        resolved_settings,
        summarize,
    )
    from lionmpc.control import NMPC, run_closed_loop
    from lionmpc.models.p2d import P2DCell, P2DDiscretization
    from lionmpc.studies.p2d.runs import LoopMonitor, from_closed_loop

    plant_p, model_p = cache.get("cells", (cfg.params, cfg.plant, cfg.plant_mismatch),
                                 lambda: resolve_cells(cfg))
    res_set = resolved_settings(cfg, plant_p, model_p)
    ncfg = nmpc_config(cfg, res_set)
    plant, plant_cell = cache.get("plant", plant_key(cfg), lambda: _make_plant(cfg, plant_p))
    model_cell = cache.get("model", model_key(cfg), lambda: P2DCell(
        model_p, P2DDiscretization.uniform(cfg.n_points, solid="full", n_r=cfg.model_n_r),
        name="model"))
    ctrl = cache.get("controller", controller_key(cfg, res_set),
                     lambda: NMPC(model_cell.dae, ncfg))
    x0, z0 = _start_state(cfg, plant, plant_cell, plant_p, res_set)
    soc_start = float(plant.model.evaluate_outputs(x0, z0, np.zeros(1))["SOC"])
    res_set["soc_start"] = min(max(soc_start, 0.0), 100.0)
    estimator = _estimator(cfg, plant, plant_cell, model_cell, res_set)
    steps = max(1, round(cfg.t_max / cfg.dt))
    monitor = LoopMonitor(steps, res_set["soc_stop"], None, False, RUN_NAME)
    noise = {"V": cfg.noise_v} if cfg.feedback == "ekf" and cfg.noise_v > 0 else None
    try:
        res = run_closed_loop(ctrl, plant, x0, z0, steps, u0=0.0, stop=monitor,
                              estimator=estimator, measurement_noise=noise, seed=cfg.seed)
    finally:
        monitor.close()
    run = from_closed_loop(RUN_NAME, res, monitor.health(RUN_NAME, res, cfg.dt))
    row["status"], row["reason"] = _status(run.health)
    row["Steps"] = int(res.n_steps)
    loop = res.summary()
    for k in ("Failed steps", "Fallback steps"):
        row[k] = int(loop[k])
    row["Step time median [s]"] = loop["Step time median [s]"]
    row["Step time max [s]"] = loop["Step time max [s]"]
    if res.n_steps:
        summary = summarize(run, res, res_set, cfg)
        for k in ("Time to 80 % SOC [s]", "Time to 95 % SOC [s]", "Time to 99 % SOC [s]",
                  "Final SOC [%]", "Charge passed [A.h.m-2]", "Duration [s]",
                  "Min lithium plating overpotential [V]", "Max cell voltage [V]",
                  "Max current [A.m-2]", "Max voltage violation [V]"):
            row[k] = float(summary[k])
        row["Bound violations"] = _bound_violations(res, ncfg)
        if trajectory is not None:
            _write_trajectory(res, trajectory, row["id"])


def run_point(task: dict[str, Any], cache: WorkerCache | None = None) -> dict[str, Any]:
    """Run one point (``task``: :meth:`~lionmpc.sweep.spec.Point.task`, optionally with
    ``"out"``: the sweep folder, for the trajectory file) and return its row. Never
    raises: an error becomes a ``"failed"`` row whose reason names it."""
    t0 = time.perf_counter()
    cache = worker_cache() if cache is None else cache
    row = empty_row(task["id"], task["index"], task["axes"], "failed", "", worker_name())
    try:
        cfg = ChargeConfig(**task["config"])
        out = task.get("out")
        trajectory = Path(out) / TRAJECTORIES_DIR if task.get("trajectory") and out else None
        with _RUN_LOCK:
            _run(cfg, cache, row, trajectory)
    except Exception as err:  # a point's failure is its row, never the sweep's
        row["status"] = "failed"
        row["reason"] = f"{type(err).__name__}: {err}".strip()
    row["Wall time [s]"] = time.perf_counter() - t0
    for k, v in row.items():  # NaN, not None, for a metric never set
        if v is None:
            row[k] = math.nan
    return row
