"""Small argument checks that raise errors naming the parameter and its legal range."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def check_positive(name: str, value: float, unit: str = "") -> float:
    """Return ``float(value)`` if it is finite and > 0, else raise ``ValueError``."""
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be > 0{(' ' + unit) if unit else ''}, got {value!r}")
    return v


def check_range(
    name: str, value: float, lo: float, hi: float, *, lo_open: bool = False,
    hi_open: bool = False, unit: str = "",
) -> float:
    """Return ``float(value)`` if it lies in the interval, else raise ``ValueError``.

    ``lo_open`` / ``hi_open`` exclude the end points: the message shows the interval
    in the usual bracket notation, e.g. ``porosity must be in (0, 1)``.
    """
    v = float(value)
    ok = math.isfinite(v) or (math.isinf(v) and ((v > 0 and math.isinf(hi)) or
                                                  (v < 0 and math.isinf(lo))))
    ok = ok and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        u = f" {unit}" if unit else ""
        raise ValueError(f"{name} must be in {left}{lo:g}, {hi:g}{right}{u}, got {value!r}")
    return v


def replace_fields(obj: T, what: str, changes: dict[str, Any]) -> T:
    """``dataclasses.replace`` that names unknown fields: ``KeyError`` listing the known
    ones (``what`` names the kind, e.g. ``"P2D"``). The copy is validated by its
    ``__post_init__``."""
    names = [f.name for f in dataclasses.fields(obj)]  # type: ignore[arg-type]
    unknown = sorted(set(changes) - set(names))
    if unknown:
        raise KeyError(f"unknown {what} parameter(s) {', '.join(unknown)}; "
                       f"known: {', '.join(names)}")
    return dataclasses.replace(obj, **changes)  # type: ignore[type-var]


def frame_to_csv(frame: Any, path: str | Path) -> Path:
    """Write a pandas DataFrame to ``path`` (CSV, no index), creating folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(path, index=False)
    return path
