"""The result table of a sweep: one row per point, its columns, and the files it is in.

A sweep folder ``OUT`` holds:

* ``OUT/results/``: the rows, as a Parquet dataset of small files
  ``part-<id>.parquet`` (one row each; written to a temporary name and renamed, so a
  reader sees only complete files). :func:`read_results` reads them all;
* ``OUT/trajectories/<id>.parquet``: the plant's dense trajectory of a point
  (``ClosedLoopResult.to_dense_frame``), when the sweep asks for it;
* ``OUT/sweep.toml``: the sweep description (:mod:`lionmpc.sweep.spec`) and
  ``OUT/sweep.json``: its points (id -> resolved charge configuration) and how many
  combinations were skipped as invalid.

Columns of a row, in this order (:func:`columns`):

* ``id`` (str): the point's stable id (short hash of its resolved charge
  configuration, :func:`lionmpc.sweep.spec.point_id`); ``point`` (int): its position
  in the sweep's enumeration (for a stable order; rows arrive in completion order);
* ``status`` (str, one of :data:`STATUSES`) and ``reason`` (str, ``""`` when there is
  nothing to say): see :data:`STATUSES`;
* one column per axis value (:func:`axis_column`): ``"tuning.p"``,
  ``"tuning.dt [s]"``, ``"constraints.i_max [A/m2]"`` (section.key of the charge option,
  its unit as the option table writes it), ``"mismatch.Ds_p [%]"`` (relative change of
  the plant's number), ``"random.Ds_p [%]"`` (the sampled relative change) and
  ``"random.sample"`` (the sample's index);
* :data:`METRICS`: the charge summary's numbers (the same names as ``summary.json`` of
  ``lionmpc charge``; min/max from the plant's DENSE trajectory), then the step and
  wall times and the ``worker`` that ran the point. A metric that was not reached or
  not computed (a failed point) is NaN; counts of a point that failed before its loop
  ran are 0.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

#: subfolders / files of a sweep folder
RESULTS_DIR = "results"
TRAJECTORIES_DIR = "trajectories"
SPEC_FILE = "sweep.toml"
POINTS_FILE = "sweep.json"
PART_PREFIX = "part-"

#: ``status`` of a row:
#:
#: * ``"completed"``: the charge ran its course (reached its stop SOC, or ``t_max``)
#:   with a healthy controller; ``reason`` says which (e.g. ``"SOC >= 99.5 %"``,
#:   ``"all 180 steps"``);
#: * ``"degraded"``: it ran its course but the controller failed on more than 5 % of
#:   the steps (:data:`lionmpc.studies._health.MAX_FAILED_SHARE`; the fallback drove the
#:   cell); ``reason``: how many;
#: * ``"failed"``: an exception before or during the run (bad configuration for this
#:   cell, solver or integrator failure), the plant left the model's domain, or the
#:   loop ended by a failure; ``reason``: the error or stop reason. Its metrics are
#:   NaN where no data was produced;
#: * ``"stopped"``: the run was interrupted (a signal) before it ran its course. A
#:   resumed sweep runs ``"stopped"`` points again. (Reserved: the worker of
#:   :mod:`lionmpc.sweep.worker` has no interrupt guard and writes no such row; a point
#:   that was running when a sweep was killed has no row at all and runs again.)
STATUSES = ("completed", "degraded", "failed", "stopped")

#: statuses a resumed sweep does not run again
FINAL_STATUSES = ("completed", "degraded", "failed")

#: the fixed leading columns and their types
ID_COLUMNS: tuple[tuple[str, type], ...] = (
    ("id", str), ("point", int), ("status", str), ("reason", str))

#: the metric columns (after the axis columns) and their types
METRICS: tuple[tuple[str, type], ...] = (
    ("Time to 80 % SOC [s]", float),
    ("Time to 95 % SOC [s]", float),
    ("Time to 99 % SOC [s]", float),
    ("Final SOC [%]", float),
    ("Charge passed [A.h.m-2]", float),
    ("Duration [s]", float),
    ("Min lithium plating overpotential [V]", float),
    ("Max cell voltage [V]", float),
    ("Max current [A.m-2]", float),
    # dense plant points beyond any output bound of the controller (voltage window,
    # plating margin, ...) by more than lionmpc.report.metrics.COUNT_TOL
    ("Bound violations", int),
    ("Max voltage violation [V]", float),
    ("Steps", int),
    ("Failed steps", int),
    ("Fallback steps", int),
    ("Step time median [s]", float),
    ("Step time max [s]", float),
    # the point's whole task on the worker: build (or cache hit) + loop + summary
    ("Wall time [s]", float),
    # the worker's name (Dask worker address, or "local")
    ("worker", str),
)

METRIC_NAMES: tuple[str, ...] = tuple(n for n, _ in METRICS)

#: columns that differ between two runs of the same point (not compared by resume tests)
VOLATILE = ("Step time median [s]", "Step time max [s]", "Wall time [s]", "worker")


def axis_column(kind: str, key: str, unit: str = "") -> str:
    """The column name of an axis value: ``axis_column("tuning", "dt", "s")`` ->
    ``"tuning.dt [s]"``; ``axis_column("mismatch", "Ds_p", "%")`` ->
    ``"mismatch.Ds_p [%]"``. ``kind``: the charge option's section for a grid axis,
    ``"mismatch"`` or ``"random"``."""
    return f"{kind}.{key}" + (f" [{unit}]" if unit else "")


def columns(axis_columns: tuple[str, ...]) -> tuple[str, ...]:
    """Every column of a row of a sweep with these axis columns, in order."""
    return (*(n for n, _ in ID_COLUMNS), *axis_columns, *METRIC_NAMES)


def empty_row(point_id: str, index: int, axes: Mapping[str, Any], status: str,
              reason: str, worker: str = "local") -> dict[str, Any]:
    """A row with every metric NaN (counts 0): the start of a row, and the row of a
    point that failed before its loop ran."""
    if status not in STATUSES:
        raise ValueError(f"status must be one of {', '.join(STATUSES)}, got {status!r}")
    row: dict[str, Any] = {"id": point_id, "point": int(index), "status": status,
                           "reason": str(reason)}
    row.update(axes)
    for name, kind in METRICS:
        row[name] = 0 if kind is int else float("nan")
    row["worker"] = worker
    return row


def check_row(row: Mapping[str, Any], axis_columns: tuple[str, ...]) -> None:
    """``ValueError`` naming the column if ``row`` lacks a column, has an extra one, or
    a wrong status."""
    want = columns(axis_columns)
    missing = [c for c in want if c not in row]
    extra = [c for c in row if c not in want]
    if missing or extra:
        raise ValueError(f"sweep row {row.get('id')!r}: missing columns {missing}, "
                         f"unexpected {extra}")
    if row["status"] not in STATUSES:
        raise ValueError(f"sweep row {row['id']!r}: status {row['status']!r} is not one "
                         f"of {', '.join(STATUSES)}")


def part_files(out: str | Path) -> list[Path]:
    """The complete row files of a sweep folder (temporary files excluded)."""
    folder = Path(out) / RESULTS_DIR
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.glob(f"{PART_PREFIX}*.parquet") if p.is_file())


def read_results(out: str | Path) -> Any:
    """Every finished row of the sweep folder ``out`` as a pandas DataFrame, sorted by
    ``point`` (empty frame when there is none; needs pyarrow). Each point has one file
    (a point run again after a ``"stopped"`` row replaces its file atomically)."""
    import pandas as pd

    files = part_files(out)
    if not files:
        return pd.DataFrame()
    frames = [pd.read_parquet(f) for f in files]
    frames = [f for f in frames if len(f)]
    if not frames:
        return pd.DataFrame()
    frame = pd.concat(frames, ignore_index=True)
    return frame.sort_values("point", kind="stable").reset_index(drop=True)
