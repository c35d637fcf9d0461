"""Helpers shared by the studies: timing of simulation calls, markdown tables and the
dense plant trajectory of a closed loop as a table."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def call_times(fn: Callable[[], object], repeats: int = 20, warmup: int = 1) -> np.ndarray:
    """Wall times of ``repeats`` calls of ``fn()`` [s] (after ``warmup`` calls)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return np.array(times)


def median_time(fn: Callable[[], object], repeats: int = 20, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls [s] (after ``warmup`` calls)."""
    return float(np.median(call_times(fn, repeats, warmup)))


def fmt_time(seconds: float) -> str:
    """Seconds as a short human string (us, ms or s)."""
    if not np.isfinite(seconds):
        return "n/a"
    if seconds < 1e-3:
        return f"{seconds * 1e6:.0f} us"
    if seconds < 1.0:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.2f} s"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub-flavoured markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path``, creating folders."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def dense_frame(t: np.ndarray, y: np.ndarray, names: Sequence[str],
                labels: dict[str, str]) -> Any:
    """A dense plant trajectory as a pandas DataFrame: ``Time [s]``, the applied input
    (the model's ``I_app`` output, evaluated with each point's own input, under its
    label, e.g. ``Applied current density [A.m-2]``), then ``Plant <label>`` for every
    other output."""
    import pandas as pd

    names = tuple(names)
    cols: dict[str, Any] = {"Time [s]": np.asarray(t, dtype=float)}
    for j, name in enumerate(names):
        label = labels.get(name, name)
        cols[label if name == "I_app" else f"Plant {label}"] = np.asarray(y)[:, j]
    return pd.DataFrame(cols)


def closed_loop_dense_frame(res: Any) -> Any:
    """:func:`dense_frame` of a closed loop's ``t_dense`` / ``y_dense`` (the plant at
    t_0 and ``substeps`` points per interval: the data its violations are measured on)."""
    return dense_frame(res.t_dense, res.y_dense, res.output_names, res.output_labels)
