"""Run a sweep on Dask distributed, one Parquet row per finished point, resumable.

:func:`run_sweep` validates the description and enumerates its points before anything
runs, writes ``sweep.toml`` / ``sweep.json`` into the sweep folder, skips the points
whose row is already there (``resume``), and submits the rest to a Dask cluster: a
``LocalCluster`` of its own (one single-threaded worker per core by default) or an
existing scheduler's address, used as it is. Each row is written as soon as its point
finishes (``results/part-<id>.parquet``: written to a hidden temporary file, then
renamed, so a reader never sees half a file), so a sweep that is killed loses only the
points that were running, and the same call resumes it.

Threads or processes [decision, measured with ``benchmarks/bench_sweep.py``]: the
default is worker *processes*, one single-threaded worker per core. CasADi's Python
calls (IPOPT solves, IDAS steps) hold the GIL, so worker threads of one process cannot
run closed loops side by side: on 2 cores, 2 threads ran the benchmark's 12-point sweep
at 0.70x the rate of 1 thread (the loops interleave and contend), and two threads
solving at once crashed the process (a segmentation fault in 1 of 2 runs of the
10-point test sweep). Threads of one process therefore take turns
(:data:`lionmpc.sweep.worker._RUN_LOCK`), and parallel points need processes. The CPU
time of a point is the same in both within 20 % (0.60 s in-process, 0.69-0.75 s in a
Dask worker process, whose statistical profiler takes ~7 %); what processes cost is
their start-up (9-12 s for 1-2 workers on the loaded machine, against 0.3 s for
threads; the first point of each process also builds its NLPs), so
``processes=False`` is the cheaper choice for a sweep of a few short points or a
debugger. A dead worker process (a solver crash) costs only its point: Dask reruns the
tasks it held elsewhere, and a point that keeps killing workers becomes a ``"failed"``
row (``KilledWorker``).

Trajectories (``SweepSpec.trajectories``) are written by the workers into ``OUT``: with
an external scheduler, ``OUT`` must be a folder the workers share.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lionmpc.sweep.schema import (
    FINAL_STATUSES,
    ID_COLUMNS,
    METRICS,
    PART_PREFIX,
    POINTS_FILE,
    RESULTS_DIR,
    SPEC_FILE,
    check_row,
    empty_row,
    part_files,
    read_results,
)
from lionmpc.sweep.spec import SweepSpec, check_names, dumps_spec, spec_as_dict

#: tasks kept in flight per worker thread (the rest wait in the client): enough to keep
#: every worker busy while a finished row is written, few enough that a killed sweep has
#: little queued work and a huge sweep does not flood the scheduler
IN_FLIGHT_PER_THREAD = 2


@dataclass(frozen=True)
class SweepProgress:
    """What the ``progress`` callback of :func:`run_sweep` gets, once at the start
    (``row`` None) and after each finished point.

    Attributes:
        done: points finished in this call; total: points this call runs;
        resumed: points skipped because their row was already there;
        skipped: invalid combinations (never run); row: the finished point's row.
        dashboard: the Dask dashboard link, or None where there is none.
    """

    done: int
    total: int
    resumed: int
    skipped: int
    row: dict[str, Any] | None
    dashboard: str | None


@dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` returns: the sweep folder, the counts and every row there
    (:func:`~lionmpc.sweep.schema.read_results`)."""

    out: Path
    n_points: int
    n_run: int
    n_resumed: int
    n_skipped: int
    n_failed: int
    rows: Any


def _arrow_type(value: Any) -> Any:
    import pyarrow as pa

    if isinstance(value, bool):
        return pa.bool_()
    if isinstance(value, int):
        return pa.int64()
    if isinstance(value, float):
        return pa.float64()
    return pa.string()


def arrow_schema(axes: dict[str, Any]) -> Any:
    """The pyarrow schema of a row with these axis values (the same for every row of a
    sweep: an axis holds values of one charge option, all of its type)."""
    import pyarrow as pa

    kinds = {int: pa.int64(), float: pa.float64(), str: pa.string()}
    fields = [(n, kinds[k]) for n, k in ID_COLUMNS]
    fields += [(n, _arrow_type(v)) for n, v in axes.items()]
    fields += [(n, kinds[k]) for n, k in METRICS]
    return pa.schema(fields)


def write_row(out: Path, row: dict[str, Any], axis_columns: tuple[str, ...]) -> Path:
    """Write one row to ``out/results/part-<id>.parquet`` atomically (temporary file,
    then rename); returns the file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    check_row(row, axis_columns)
    folder = out / RESULTS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    schema = arrow_schema({c: row[c] for c in axis_columns})
    table = pa.Table.from_pylist([row], schema=schema)
    final = folder / f"{PART_PREFIX}{row['id']}.parquet"
    tmp = folder / f".{final.name}.{os.getpid()}.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, final)
    return final


def finished_ids(out: str | Path) -> set[str]:
    """Ids of the points of ``out`` with a final row (:data:`FINAL_STATUSES`)."""
    import pyarrow.parquet as pq

    done: set[str] = set()
    for f in part_files(out):
        t = pq.read_table(f, columns=["id", "status"]).to_pydict()
        done.update(i for i, s in zip(t["id"], t["status"], strict=True)
                    if s in FINAL_STATUSES)
    return done


def _write_description(out: Path, spec: SweepSpec, pts: Any) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / SPEC_FILE).write_text(dumps_spec(spec), encoding="utf-8")
    doc = {"spec": spec_as_dict(spec), "axis_columns": list(pts.axis_columns),
           "points": {p.id: {"index": p.index, "axes": dict(p.axes),
                             "config": p.task()["config"]} for p in pts.points},
           "skipped": [{"axes": a, "reason": r} for a, r in pts.skipped],
           "n_points": len(pts.points), "n_skipped": len(pts.skipped)}
    tmp = out / f".{POINTS_FILE}.tmp"
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=True) + "\n", encoding="utf-8")
    os.replace(tmp, out / POINTS_FILE)


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _dashboard(client: Any) -> str | None:
    try:
        import bokeh  # noqa: F401  (Dask serves its dashboard only with bokeh)
    except ImportError:
        return None
    return getattr(client, "dashboard_link", None)


def _check_args(n_workers: int | None, threads_per_worker: int) -> None:
    if n_workers is not None and (isinstance(n_workers, bool) or not isinstance(
            n_workers, int) or not 1 <= n_workers <= 1024):
        raise ValueError(f"n_workers must be an integer in [1, 1024], got {n_workers!r}")
    if isinstance(threads_per_worker, bool) or not isinstance(threads_per_worker, int) \
            or not 1 <= threads_per_worker <= 64:
        raise ValueError("threads_per_worker must be an integer in [1, 64], got "
                         f"{threads_per_worker!r}")


def run_sweep(spec: SweepSpec, out: str | Path, scheduler: str | Any | None = None,
              n_workers: int | None = None, processes: bool = True, resume: bool = True,
              progress: Callable[[SweepProgress], None] | None = None,
              threads_per_worker: int = 1, log: Callable[[str], None] | None = _log
              ) -> SweepResult:
    """Run the sweep ``spec`` into the folder ``out``.

    Args:
        spec: the sweep (validated again here: parameter names against the plant).
        out: the sweep folder (created; see :mod:`lionmpc.sweep.schema`).
        scheduler: None for a ``LocalCluster`` of this call; a scheduler address
            (``"tcp://host:8786"``) or a ``distributed.Client``, used unchanged.
        n_workers: workers of the local cluster (default: one per core).
        processes: worker processes (default; see the module docstring) or threads.
        resume: skip the points whose row is in ``out`` (``"stopped"`` rows run again);
            False: ``out`` must not hold rows yet (``ValueError``).
        progress: called with a :class:`SweepProgress` at the start and per row.
        threads_per_worker: threads of each local worker (1: one closed loop per core).
        log: where the dashboard link and the counts are written (None: nowhere).

    Returns:
        The :class:`SweepResult`. A point that fails is a ``"failed"`` row; an exception
        here (e.g. raised by ``progress``, or KeyboardInterrupt) stops the sweep with
        every finished row kept, and the same call resumes it.
    """
    _check_args(n_workers, threads_per_worker)
    check_names(spec)
    pts = spec.points()
    out = Path(out)
    if not resume and part_files(out):
        raise ValueError(f"out {out} already holds sweep rows; resume=True continues that "
                         "sweep, or choose another folder")
    _write_description(out, spec, pts)
    done_ids = finished_ids(out) if resume else set()
    todo = [p for p in pts.points if p.id not in done_ids]
    resumed = len(pts.points) - len(todo)
    emit = log or (lambda _t: None)
    emit(f"lionmpc sweep: {len(pts.points)} points ({len(pts.skipped)} invalid "
         f"combinations skipped), {resumed} already done, {len(todo)} to run -> {out}")
    n_failed = 0
    if todo:
        n_failed = _execute(todo, pts, spec, out, scheduler, n_workers, processes,
                            threads_per_worker, progress, resumed, emit)
    elif progress is not None:
        progress(SweepProgress(0, 0, resumed, len(pts.skipped), None, None))
    return SweepResult(out=out, n_points=len(pts.points), n_run=len(todo),
                       n_resumed=resumed, n_skipped=len(pts.skipped), n_failed=n_failed,
                       rows=read_results(out))


def _client(scheduler: Any, n_workers: int | None, processes: bool,
            threads_per_worker: int) -> tuple[Any, Any]:
    """``(client, cluster or None)``: the cluster is this call's and closed after it."""
    from distributed import Client, LocalCluster

    if scheduler is None:
        cluster = LocalCluster(n_workers=n_workers or os.cpu_count() or 1,
                               threads_per_worker=threads_per_worker, processes=processes,
                               dashboard_address=":0", silence_logs=40)
        return Client(cluster), cluster
    if isinstance(scheduler, Client):
        return scheduler, None
    return Client(scheduler), None


def _failed_row(point: Any, err: BaseException) -> dict[str, Any]:
    return empty_row(point.id, point.index, dict(point.axes), "failed",
                     f"worker lost: {type(err).__name__}: {err}", "unknown")


def _execute(todo: list[Any], pts: Any, spec: SweepSpec, out: Path, scheduler: Any,
             n_workers: int | None, processes: bool, threads_per_worker: int,
             progress: Callable[[SweepProgress], None] | None, resumed: int,
             emit: Callable[[str], None]) -> int:
    from distributed import as_completed

    from lionmpc.sweep.worker import run_point

    client, cluster = _client(scheduler, n_workers, processes, threads_per_worker)
    own_client = scheduler is None or isinstance(scheduler, str)
    try:
        dash = _dashboard(client)
        if dash:
            emit(f"lionmpc sweep: Dask dashboard at {dash}")
        threads = sum(client.nthreads().values()) or 1
        window = max(1, IN_FLIGHT_PER_THREAD * threads)
        queue = iter(todo)
        by_key: dict[str, Any] = {}

        def submit() -> Any | None:
            point = next(queue, None)
            if point is None:
                return None
            task = point.task(spec.trajectories)
            task["out"] = str(out.resolve())
            fut = client.submit(run_point, task, key=f"lionmpc-sweep-{point.id}",
                                pure=False)
            by_key[fut.key] = point
            return fut

        first = [f for f in (submit() for _ in range(window)) if f is not None]
        if progress is not None:
            progress(SweepProgress(0, len(todo), resumed, len(pts.skipped), None, dash))
        ac = as_completed(first)
        n_done = n_failed = 0
        try:
            for fut in ac:
                point = by_key.pop(fut.key)
                try:
                    row = fut.result()
                except Exception as err:  # the worker died (KilledWorker) or was lost
                    row = _failed_row(point, err)
                fut.release()
                write_row(out, row, pts.axis_columns)
                n_done += 1
                n_failed += row["status"] == "failed"
                nxt = submit()
                if nxt is not None:
                    ac.add(nxt)
                if progress is not None:
                    progress(SweepProgress(n_done, len(todo), resumed, len(pts.skipped),
                                           row, dash))
        finally:
            pending = [f for f in ac.futures] if hasattr(ac, "futures") else []
            if pending:
                client.cancel(pending)
        emit(f"lionmpc sweep: {n_done} points run ({n_failed} failed)")
        return n_failed
    finally:
        if own_client:
            client.close()
        if cluster is not None:
            cluster.close()


def describe(result: SweepResult) -> str:
    """One line of counts."""
    frame = result.rows
    counts = (frame["status"].value_counts().to_dict() if len(frame) else {})
    parts = ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
    wall = frame["Wall time [s]"].sum() if len(frame) else math.nan
    return (f"{result.n_points} points ({parts}); run now {result.n_run}, resumed "
            f"{result.n_resumed}, invalid combinations skipped {result.n_skipped}; "
            f"task time {wall:.1f} s")
