"""Streaming a closed-loop run to disk as it goes, reading it back, resuming it.

A record folder ``DIR`` (``run_closed_loop(..., record=DIR)``) holds:

* ``steps.csv``: one row per completed step (:meth:`ClosedLoopResult.to_frame`).
* ``dense.csv``: the dense plant trajectory (:meth:`ClosedLoopResult.to_dense_frame`).
* ``checkpoint.jsonl``: a header line (initial state), then one JSON line per completed
  step with the step's full record *and* what a resume needs after it: plant ``x, z``,
  ``u_prev``, the measured outputs, the controller's warm state
  (``NMPC.warm_state()``), the estimator's state (``get_state()``) and the noise
  generator's state. A step is complete when its checkpoint line is: the CSV rows are
  written (and fsynced) just before it.
* ``run.json``: outcome, stop reason, steps done/requested, the set-up summary (used to
  refuse resuming with a different set-up), versions. It says ``"running"`` while the
  run runs, so a killed run never looks complete; it is replaced atomically.

Every write is flushed and ``os.fsync``-ed, so after a SIGKILL every completed step is
readable; readers drop a torn (unterminated) last line. Arrays are stored with Python's
shortest round-trip float repr, so a resumed run starts from bit-identical numbers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import io
import json
import os
import platform
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from lionmpc.control.result import INCOMPLETE, ClosedLoopResult

STEPS, DENSE, CHECKPOINT, SIDECAR = "steps.csv", "dense.csv", "checkpoint.jsonl", "run.json"
#: format version of the record folder. 2: the step records add ``y_hat`` (the
#: controller model's outputs at the estimate), ``backoff`` and ``estimator`` (the
#: estimator's diagnostics), the header's ``info`` their names; format-1 records still
#: load (those columns NaN or absent).
FORMAT = 2


# ----- JSON with arrays -------------------------------------------------------------------
def encode(obj: Any) -> Any:
    """A JSON-ready copy of ``obj``: arrays, tuples, dataclasses and non-string dict keys
    are tagged so that :func:`decode` restores them exactly."""
    if isinstance(obj, np.ndarray):
        return {"__nd__": obj.tolist(), "dtype": str(obj.dtype), "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float | int | str | bool) or obj is None:
        return obj
    if isinstance(obj, tuple):
        return {"__tuple__": [encode(v) for v in obj]}
    if isinstance(obj, list):
        return [encode(v) for v in obj]
    if isinstance(obj, Mapping):
        if all(isinstance(k, str) for k in obj):
            return {k: encode(v) for k, v in obj.items()}
        return {"__items__": [[encode(k), encode(v)] for k, v in obj.items()]}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        cls = type(obj)
        return {"__dc__": f"{cls.__module__}:{cls.__qualname__}",
                "fields": {f.name: encode(getattr(obj, f.name))
                           for f in dataclasses.fields(obj) if f.init}}
    raise TypeError(f"cannot store a {type(obj).__name__} in a run record")


def decode(obj: Any) -> Any:
    """Inverse of :func:`encode` (dataclasses only from ``lionmpc`` modules)."""
    if isinstance(obj, list):
        return [decode(v) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "__nd__" in obj:
        return np.array(obj["__nd__"], dtype=obj["dtype"]).reshape(obj["shape"])
    if "__tuple__" in obj:
        return tuple(decode(v) for v in obj["__tuple__"])
    if "__items__" in obj:
        return {decode(k): decode(v) for k, v in obj["__items__"]}
    if "__dc__" in obj:
        mod, _, qual = obj["__dc__"].partition(":")
        if not mod.startswith("lionmpc."):
            raise ValueError(f"run record names a class outside lionmpc: {obj['__dc__']}")
        cls: Any = importlib.import_module(mod)
        for part in qual.split("."):
            cls = getattr(cls, part)
        return cls(**{k: decode(v) for k, v in obj["fields"].items()})
    return {k: decode(v) for k, v in obj.items()}


def json_safe(obj: Any) -> Any:
    """``obj`` with non-finite floats as None and arrays as lists (for run.json)."""
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def describe(obj: Any) -> Any:
    """A JSON-ready description of a configuration value (callables by name)."""
    if callable(obj) and not isinstance(obj, type):
        qual = getattr(obj, "__qualname__", type(obj).__name__)
        return f"<callable {getattr(obj, '__module__', '?')}.{qual}>"
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: describe(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, np.ndarray):
        return describe(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return {str(k): describe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [describe(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return repr(obj)
    return obj if isinstance(obj, int | float | str | bool) or obj is None else repr(obj)


def versions() -> dict[str, str]:
    """Versions of lionmpc, CasADi, NumPy and Python."""
    import casadi

    try:
        from importlib.metadata import version

        lion = version("lionmpc")
    except Exception:  # pragma: no cover - not installed as a distribution
        lion = "unknown"
    return {"lionmpc": lion, "casadi": casadi.__version__, "numpy": np.__version__,
            "python": platform.python_version()}


# ----- reading ----------------------------------------------------------------------------
def complete_lines(path: Path) -> list[str]:
    """The newline-terminated lines of ``path`` (a torn last line is dropped)."""
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    return lines[:-1]  # the part after the last newline is empty or torn


def read_table(path: str | Path) -> Any:
    """A streamed CSV (``steps.csv``/``dense.csv``) as a DataFrame, torn last line dropped."""
    import pandas as pd

    lines = complete_lines(Path(path))
    return pd.read_csv(io.StringIO("\n".join(lines) + "\n"))


def read_checkpoints(folder: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(header, step lines) of ``folder/checkpoint.jsonl``; a torn last line is dropped,
    and so is anything after a line that does not parse."""
    lines = complete_lines(Path(folder) / CHECKPOINT)
    parsed = []
    for line in lines:
        try:
            parsed.append(decode(json.loads(line)))
        except (json.JSONDecodeError, ValueError, TypeError):
            break
    if not parsed or parsed[0].get("k") != -1:
        raise FileNotFoundError(f"{folder}: no run record (missing or empty {CHECKPOINT})")
    steps = parsed[1:]
    for i, s in enumerate(steps):
        if s.get("k") != i:
            steps = steps[:i]
            break
    return parsed[0], steps


def read_sidecar(folder: str | Path) -> dict[str, Any]:
    """``folder/run.json`` (FileNotFoundError naming the folder when absent)."""
    path = Path(folder) / SIDECAR
    if not path.exists():
        raise FileNotFoundError(f"{folder}: no run record ({SIDECAR} missing)")
    return json.loads(path.read_text(encoding="utf-8"))


def result_from_record(header: Mapping[str, Any], steps: list[dict[str, Any]],
                       side: Mapping[str, Any]) -> ClosedLoopResult:
    """Build the result from a record's header, step lines and sidecar."""
    outcome = side.get("outcome", INCOMPLETE)
    stop_reason = side.get("stop_reason")
    if outcome == "running":
        outcome = INCOMPLETE
        stop_reason = (f"the run did not finish (killed or crashed): {len(steps)} of "
                       f"{side.get('n_steps_requested')} steps recorded; resume it with "
                       "run_closed_loop(..., record=DIR, resume=True)")
    wall = float(steps[-1]["wall_time"]) if steps else 0.0
    info = header["info"]
    return ClosedLoopResult.from_records(
        [s["step"] for s in steps], x0=header["x0"], z0=header["z0"],
        output_names=info["output_names"], output_labels=info["output_labels"],
        input_names=info["input_names"], controlled=info["controlled"],
        prediction_names=info["prediction_names"], p=info["p"], nu=info["nu"],
        nx_hat=info["nx_hat"], dt=info["dt"], n_requested=info["n_requested"],
        outcome=outcome, stop_reason=stop_reason, interrupted=side.get("interrupted"),
        wall_time=wall, meta={"record": str(header.get("folder", ""))},
        estimate_names=info.get("estimate_names", ()),
        estimate_labels=info.get("estimate_labels", {}),
        bounded_outputs=info.get("bounded_outputs", ()),
        estimator_keys=info.get("estimator_keys", ()),
    )


def load_record(folder: str | Path) -> ClosedLoopResult:
    """:meth:`ClosedLoopResult.load`: the recorded steps and outcome of ``folder``."""
    side = read_sidecar(folder)
    header, steps = read_checkpoints(folder)
    return result_from_record(header, steps, side)


# ----- writing ----------------------------------------------------------------------------
def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file, fsync, rename."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


class Recorder:
    """Appends completed steps to a record folder (see the module docstring).

    Use :meth:`start` for a new run or :meth:`reopen` to continue one, then
    :meth:`append` after every completed step and :meth:`finish` at the end.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self._files: dict[str, IO[str]] = {}
        self.side: dict[str, Any] = {}

    def _open(self, mode: str) -> None:
        for name in (STEPS, DENSE, CHECKPOINT):
            self._files[name] = open(self.folder / name, mode, encoding="utf-8")  # noqa: SIM115

    def _write(self, name: str, text: str) -> None:
        f = self._files[name]
        f.write(text)
        f.flush()
        os.fsync(f.fileno())

    def start(self, header: Mapping[str, Any], empty: ClosedLoopResult,
              side: Mapping[str, Any]) -> None:
        """Create the files of a new run: CSV headers, the checkpoint header line, and
        ``run.json`` saying ``"running"``."""
        self.folder.mkdir(parents=True, exist_ok=True)
        self.side = {**side, "outcome": "running", "stop_reason": None, "interrupted": None,
                     "n_steps_done": 0}
        write_json_atomic(self.folder / SIDECAR, json_safe(self.side))
        self._open("w")
        self._write(STEPS, empty.to_frame().to_csv(index=False))
        self._write(DENSE, empty.to_dense_frame().to_csv(index=False))
        self._write(CHECKPOINT, json.dumps(encode(dict(header))) + "\n")

    def reopen(self, header: Mapping[str, Any], steps: list[dict[str, Any]],
               done: ClosedLoopResult, side: Mapping[str, Any]) -> None:
        """Continue a record: rewrite the three files to exactly the complete steps (a
        kill may have left a torn line or a CSV row without its checkpoint), then append."""
        self.side = {**side, "outcome": "running", "stop_reason": None, "interrupted": None,
                     "n_steps_done": len(steps)}
        write_json_atomic(self.folder / SIDECAR, json_safe(self.side))
        for name, text in (
            (STEPS, done.to_frame().to_csv(index=False)),
            (DENSE, done.to_dense_frame().to_csv(index=False)),
            (CHECKPOINT, "".join(json.dumps(encode(dict(line))) + "\n"
                                 for line in [header, *steps])),
        ):
            tmp = self.folder / (name + ".tmp")
            with open(tmp, "w", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.folder / name)
        _fsync_dir(self.folder)
        self._open("a")

    def append(self, one_step: ClosedLoopResult, line: Mapping[str, Any]) -> None:
        """Append one completed step: its CSV rows (from a one-step result), then its
        checkpoint line (the commit point)."""
        self._write(STEPS, one_step.to_frame().to_csv(index=False, header=False))
        self._write(DENSE, one_step.to_dense_frame().to_csv(index=False, header=False))
        self._write(CHECKPOINT, json.dumps(encode(dict(line))) + "\n")
        self.side["n_steps_done"] = int(line["k"]) + 1

    def finish(self, result: ClosedLoopResult) -> None:
        """Close the files and write the final ``run.json`` (outcome, reason, summary)."""
        self.close()
        self.side.update(json_safe(result.sidecar()))
        write_json_atomic(self.folder / SIDECAR, self.side)

    def close(self) -> None:
        """Close the open files (idempotent)."""
        for f in self._files.values():
            with contextlib.suppress(OSError):
                f.close()
        self._files.clear()
