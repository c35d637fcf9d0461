"""The data a report is built from: one run's tables as written to disk.

A :class:`RunData` holds what a closed-loop (or protocol) run wrote, as pandas frames
with the files' column names, so that every number of a report is computed from the
same data a reader finds in the CSV files:

* ``steps``: the per-sample table (``<run>.csv`` of :meth:`ClosedLoopResult.to_csv`,
  ``steps.csv`` of a record folder); None for a protocol run (CC-CV), which has no
  controller;
* ``dense``: the dense plant trajectory (``<run>-dense.csv`` / ``dense.csv``; a CC-CV
  run's ``<run>.csv`` is its dense trajectory);
* ``sidecar``: the run's JSON sidecar (``<run>.json`` / ``run.json``: outcome, stop
  reason, summary); ``setup``: the run's configuration (``run.json["setup"]`` of a run
  record; for a ``to_csv`` folder the record ``records/<run>/run.json`` beside it when
  present, as the studies write it);
* ``prediction``: the controller's predicted outputs per step (only a
  :class:`ClosedLoopResult` and a run record's ``checkpoint.jsonl`` hold them; the CSV
  files do not).

Which files make a run [decision]: a per-sample table is a CSV with the columns
``Step [-]``, ``Time [s]`` and ``NMPC solve time [s]``; its dense table is
``<stem>-dense.csv`` beside it. A CSV that has ``Time [s]`` and at least one ``Plant ...``
column, is not a ``-dense`` table of a per-sample table and has no solve times, is a
protocol run (its own dense table). Other CSV files (convergence tables, profiles) are
not runs.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

T_COL = "Time [s]"
STEP_COL = "Step [-]"
SOLVE_COL = "NMPC solve time [s]"
#: labels (PyBaMM-style) of the outputs the report knows by meaning
V_LABEL = "Cell voltage [V]"
SOC_LABEL = "State of charge [%]"
ETA_LABEL = "Lithium plating overpotential [V]"
#: the P2D model's output names of those labels (``lionmpc.models.p2d.model``)
KNOWN_NAMES = {"V": V_LABEL, "SOC": SOC_LABEL, "eta_plating": ETA_LABEL}

RECORD_STEPS, RECORD_DENSE, RECORD_SIDECAR, RECORD_CHECKPOINT = (
    "steps.csv", "dense.csv", "run.json", "checkpoint.jsonl")


@dataclass
class Prediction:
    """The controller's predicted outputs per step.

    Attributes:
        t: sample times t_k [s], (N,).
        dt: sampling time [s].
        y_pred: predicted outputs at t_k + i dt, i = 1..p, (N, p, ny); the prediction
            at i = 1 is under the applied input u_k, i.e. the plant's *left* limit at
            t_{k+1}.
        labels: the ny output labels (``Cell voltage [V]``, ...), as in the CSV columns
            without ``Plant``.
    """

    t: np.ndarray
    dt: float
    y_pred: np.ndarray
    labels: tuple[str, ...]


@dataclass
class RunData:
    """One run's tables (see the module docstring). ``source``: where it was read from."""

    name: str
    dense: Any
    steps: Any = None
    sidecar: dict[str, Any] = field(default_factory=dict)
    setup: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=dict)
    prediction: Prediction | None = None
    output_labels: dict[str, str] = field(default_factory=dict)
    source: str = ""

    @property
    def closed_loop(self) -> bool:
        """True for an NMPC run (it has a per-sample table with solve times)."""
        return self.steps is not None

    @property
    def input_column(self) -> str | None:
        """The dense table's applied-input column (``Applied ...``), None if absent."""
        cols = [c for c in self.dense.columns if c.startswith("Applied ")]
        return cols[0] if cols else None

    def plant_column(self, label: str) -> str | None:
        """The dense table's column of the plant output ``label``, None if absent."""
        col = f"Plant {label}"
        return col if col in self.dense.columns else None

    def plant_labels(self) -> list[str]:
        """Labels of every plant output in the dense table (file order)."""
        return [c[len("Plant "):] for c in self.dense.columns if c.startswith("Plant ")]

    @property
    def dt(self) -> float:
        """Sampling time [s]: the controller's (setup), else the spacing of the sample
        times in the per-sample table, else NaN."""
        ctrl = self.setup.get("controller", {}) if isinstance(self.setup, dict) else {}
        if isinstance(ctrl, dict) and _finite(ctrl.get("dt")):
            return float(ctrl["dt"])
        if self.steps is not None and len(self.steps) > 1:
            return float(np.median(np.diff(self.steps[T_COL].to_numpy(dtype=float))))
        return float("nan")

    @property
    def deadline(self) -> float | None:
        """The controller's wall-time budget per step [s] (``NMPCConfig.deadline``; its
        documented default, ``None``, means the sampling time); None when the run's
        configuration is not known."""
        ctrl = self.setup.get("controller") if isinstance(self.setup, dict) else None
        if not isinstance(ctrl, dict):
            return None
        if _finite(ctrl.get("deadline")):
            return float(ctrl["deadline"])
        return self.dt if "deadline" in ctrl and _finite(self.dt) else None

    def output_bounds(self) -> dict[str, tuple[float, float]]:
        """label -> (lower, upper) of the controller's output bounds (setup), by label."""
        ctrl = self.setup.get("controller") if isinstance(self.setup, dict) else None
        bounds = ctrl.get("output_bounds") if isinstance(ctrl, dict) else None
        out: dict[str, tuple[float, float]] = {}
        for name, pair in (bounds or {}).items():
            label = self.output_labels.get(name) or KNOWN_NAMES.get(name)
            if label and isinstance(pair, list | tuple) and len(pair) == 2:
                out[label] = (_to_float(pair[0]), _to_float(pair[1]))
        return out


def _to_float(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and bool(np.isfinite(v))


def read_csv_table(path: Path) -> Any:
    """A CSV table as a pandas DataFrame (a torn last line, from a killed run, dropped)."""
    from lionmpc.control.recording import read_table

    return read_table(path)  # drops a torn last line (a record of a killed run)


def _read_json(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    return data if isinstance(data, dict) else {}


def _columns(path: Path) -> list[str]:
    with open(path, encoding="utf-8") as f:
        head = f.readline()
    import csv

    return next(csv.reader([head]), [])


def is_per_sample_csv(path: Path) -> bool:
    """A closed loop's per-sample table (see the module docstring)."""
    cols = _columns(path)
    return STEP_COL in cols and T_COL in cols and SOLVE_COL in cols


def is_protocol_csv(path: Path) -> bool:
    """A protocol run's dense table (see the module docstring)."""
    if path.stem.endswith("-dense") and path.with_name(
            path.stem[:-len("-dense")] + ".csv").exists():
        return False
    cols = _columns(path)
    return (T_COL in cols and SOLVE_COL not in cols
            and any(c.startswith("Plant ") for c in cols))


def is_record_folder(path: Path) -> bool:
    """A run record of ``run_closed_loop(..., record=DIR)``."""
    return (path / RECORD_SIDECAR).exists() and (path / RECORD_STEPS).exists()


def _prediction_from_result(res: Any) -> Prediction | None:
    y_pred = np.asarray(getattr(res, "y_pred", np.zeros(0)), dtype=float)
    if y_pred.ndim != 3 or not y_pred.shape[0]:
        return None
    labels = tuple(res.output_labels.get(n, n) for n in res.output_names)
    return Prediction(t=np.asarray(res.t, dtype=float), dt=float(res.dt), y_pred=y_pred,
                      labels=labels)


def _record_extras(folder: Path) -> tuple[Prediction | None, dict[str, str]]:
    """Predicted outputs and output labels of a run record (empty when unreadable)."""
    if not (folder / RECORD_CHECKPOINT).exists():
        return None, {}
    from lionmpc.control.recording import load_record

    try:
        res = load_record(folder)
    except (FileNotFoundError, ValueError, KeyError, TypeError):
        return None, {}
    return _prediction_from_result(res), dict(res.output_labels)


def run_from_result(result: Any, name: str = "run",
                    config: dict[str, Any] | None = None) -> RunData:
    """A :class:`RunData` of an in-memory :class:`ClosedLoopResult`: the same tables
    :meth:`ClosedLoopResult.to_csv` writes, plus its predicted outputs. ``config``: the
    run's configuration (bounds checked, deadline, configuration table); else
    ``result.meta["setup"]``, else the ``run.json`` of the run's record folder
    (``result.meta["record"]``, set by ``record=DIR``). Without any, the report says the
    configuration is unknown and checks only the plating overpotential against 0 V."""
    from lionmpc.control.recording import json_safe, versions

    setup = dict(config or result.meta.get("setup") or {})
    recorded = result.meta.get("record")
    if not setup and recorded:  # a run with record=DIR: its run.json holds the set-up
        setup = _read_json(Path(recorded) / RECORD_SIDECAR).get("setup") or {}
    return RunData(name=name, dense=result.to_dense_frame(), steps=result.to_frame(),
                   sidecar=json_safe(result.sidecar()), setup=json_safe(setup),
                   versions=versions(), prediction=_prediction_from_result(result),
                   output_labels=dict(result.output_labels), source="in-memory result")


def run_from_record(folder: str | Path) -> RunData:
    """A :class:`RunData` of a run record folder (``steps.csv``, ``dense.csv``,
    ``run.json``, ``checkpoint.jsonl``)."""
    folder = Path(folder)
    side = _read_json(folder / RECORD_SIDECAR)
    pred, labels = _record_extras(folder)
    return RunData(name=folder.name, dense=read_csv_table(folder / RECORD_DENSE),
                   steps=read_csv_table(folder / RECORD_STEPS), sidecar=side,
                   setup=side.get("setup") or {}, versions=side.get("versions") or {},
                   prediction=pred, output_labels=labels, source=str(folder))


def run_from_csv(path: str | Path) -> RunData:
    """A :class:`RunData` of ``<run>.csv`` (per-sample table with ``<run>-dense.csv``
    and ``<run>.json`` beside it, or a protocol run's dense table). The configuration
    and predictions come from the run record ``records/<run>/`` beside it when there is
    one (the studies stream every closed loop there)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    name = path.stem
    record = path.parent / "records" / name
    side = _read_json(path.with_suffix(".json"))
    rec_side = _read_json(record / RECORD_SIDECAR) if record.is_dir() else {}
    if is_per_sample_csv(path):
        dense_path = path.with_name(f"{name}-dense.csv")
        if not dense_path.exists():
            raise FileNotFoundError(f"{path}: its dense plant table {dense_path.name} is "
                                    "missing")
        pred, labels = _record_extras(record) if record.is_dir() else (None, {})
        return RunData(name=name, dense=read_csv_table(dense_path), steps=read_csv_table(path),
                       sidecar=side or rec_side, setup=rec_side.get("setup") or {},
                       versions=rec_side.get("versions") or {}, prediction=pred,
                       output_labels=labels, source=str(path))
    if is_protocol_csv(path):
        return RunData(name=name, dense=read_csv_table(path), sidecar=side, source=str(path))
    raise ValueError(f"{path}: not a run table (a per-sample table needs the columns "
                     f"{STEP_COL!r}, {T_COL!r}, {SOLVE_COL!r}; a protocol run {T_COL!r} "
                     "and 'Plant ...' outputs)")


def find_runs(folder: str | Path) -> list[RunData]:
    """Every run in ``folder`` (not its sub-folders; see the module docstring), in file
    name order; a record folder is one run."""
    folder = Path(folder)
    if is_record_folder(folder):
        return [run_from_record(folder)]
    runs = []
    for path in sorted(folder.glob("*.csv")):
        if is_per_sample_csv(path) or is_protocol_csv(path):
            runs.append(run_from_csv(path))
    return runs


def label_unit(label: str) -> str:
    """The unit of a PyBaMM-style label (``"Cell voltage [V]"`` -> ``"V"``; ``""``)."""
    m = re.search(r"\[([^\]]*)\]\s*$", label)
    return m.group(1) if m else ""
