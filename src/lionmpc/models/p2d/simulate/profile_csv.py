"""A current profile from a CSV file, as experiment steps.

Format: a header row, then rows ``time [s], current density [A/m^2]`` (positive
charges). Each current holds from its row's time to the next row's time; the last
row's time ends the profile (its current, if given, is not applied: it is checked like
the others and otherwise ignored, so a file may end with ``3600,0`` or ``3600,``).

Checked before anything runs, with an error naming the file, the line and the column:
a header row (its first field not a number), exactly two comma-separated columns per
row, finite numbers, the first time 0, strictly increasing times, at least two data
rows, and with ``params`` the currents within ``+-100C`` of that cell. Blank lines are
skipped, a UTF-8 byte-order mark (spreadsheet export) is accepted. Decision: times in
seconds only and current *density*; a file in A or with a time column in hours is not
guessed at.
"""

from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path
from typing import Any

from lionmpc.models.p2d.simulate.experiment_steps import ExperimentStep

#: Largest profile accepted [rows]: 1 Hz for 11.6 days.
MAX_ROWS = 1_000_000
_COLUMNS = ("time [s]", "current density [A/m^2]")


class ProfileFileError(ValueError):
    """A malformed profile file; the message names the file, the line and the column."""


def _number(path: Path, line: int, col: int, text: str) -> float:
    where = f"{path}: line {line}, column {col} ({_COLUMNS[col - 1]})"
    try:
        v = float(text)
    except ValueError:
        raise ProfileFileError(f"{where}: {text.strip()!r} is not a number") from None
    if not math.isfinite(v):
        raise ProfileFileError(f"{where}: {text.strip()!r} is not a finite number")
    return v


def read_profile(path: str | Path, params: Any = None) -> tuple[ExperimentStep, ...]:
    """The profile in ``path`` as current steps (unit ``A/m2``), one per interval.

    Args:
        path: the CSV file.
        params: optional :class:`~lionmpc.models.p2d.P2DParameters`; if given, every
            current is checked against ``+-100C`` of that cell here (with the line).

    Raises:
        ProfileFileError: (a ``ValueError``) naming the file, the line and the column.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ProfileFileError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ProfileFileError(f"{path}: is a folder, not a CSV file") from None
    except UnicodeDecodeError as err:
        raise ProfileFileError(f"{path}: not a UTF-8 text file ({err.reason} at byte "
                               f"{err.start})") from None
    except OSError as err:
        raise ProfileFileError(f"{path}: cannot be read ({err.strerror or err})") from None
    i_max = None
    if params is not None:
        from lionmpc.models.p2d.simulate.protocols import C_RATE_LIMIT

        i_max = C_RATE_LIMIT * float(params.one_c_current)
    rows: list[tuple[int, float, float | None]] = []
    header_seen = False
    for line_no, fields in enumerate(csv.reader(text.splitlines()), start=1):
        if not fields or all(not f.strip() for f in fields):
            continue
        if len(fields) != 2:
            hint = ""
            if len(fields) == 1 and ";" in fields[0]:
                hint = " (the file looks ';'-separated; use ',')"
            raise ProfileFileError(f"{path}: line {line_no}: expected 2 comma-separated "
                                   f"columns ({', '.join(_COLUMNS)}), got {len(fields)}"
                                   f"{hint}")
        if not header_seen:
            try:
                float(fields[0])
            except ValueError:
                header_seen = True
                continue
            raise ProfileFileError(f"{path}: line {line_no}, column 1: expected a header "
                                   f"row (e.g. 'Time [s],Current density [A/m^2]'), got "
                                   f"the number {fields[0].strip()!r}")
        if len(rows) >= MAX_ROWS:
            raise ProfileFileError(f"{path}: line {line_no}: more than {MAX_ROWS} rows")
        t = _number(path, line_no, 1, fields[0])
        cur: float | None = None
        if fields[1].strip():
            cur = _number(path, line_no, 2, fields[1])
            if i_max is not None and abs(cur) > i_max:
                raise ProfileFileError(
                    f"{path}: line {line_no}, column 2 ({_COLUMNS[1]}): {cur:g} A/m^2 is "
                    f"beyond the cell's +-{i_max:.4g} A/m^2 (100C)")
        if not rows and t != 0.0:
            raise ProfileFileError(f"{path}: line {line_no}, column 1 ({_COLUMNS[0]}): the "
                                   f"first time must be 0, got {fields[0].strip()}")
        if rows and not t > rows[-1][1]:
            raise ProfileFileError(
                f"{path}: line {line_no}, column 1 ({_COLUMNS[0]}): times must increase "
                f"strictly, got {fields[0].strip()} after {rows[-1][1]:g} (line "
                f"{rows[-1][0]})")
        rows.append((line_no, t, cur))
    if not header_seen:
        raise ProfileFileError(f"{path}: empty file; expected a header row and at least "
                               f"two rows 'time [s], current density [A/m^2]'")
    if len(rows) < 2:
        raise ProfileFileError(f"{path}: {len(rows)} data row(s); a profile needs at least "
                               f"two (the last row's time ends the profile)")
    for line_no, _, cur in rows[:-1]:
        if cur is None:
            raise ProfileFileError(f"{path}: line {line_no}, column 2 ({_COLUMNS[1]}): "
                                   f"empty; only the last row's current may be left out")
    return tuple(
        ExperimentStep(kind="current", value=float(c), unit="A/m2", duration_s=t1 - t0,
                       text=f"{path.name} line {n}")
        for (n, t0, c), (_, t1, _) in itertools.pairwise(rows))


__all__ = ["MAX_ROWS", "ProfileFileError", "read_profile"]
