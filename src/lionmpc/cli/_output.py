"""Output folders checked before any computation starts."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any


def check_output_dir(path: str | Path | None, option: str = "--out") -> Path:
    """Create ``path`` if needed and prove it writable; raise ``ValueError`` naming
    ``option`` otherwise (an empty path, an existing file, a folder that cannot be
    created or written). Called before a run starts, so a bad folder costs nothing."""
    if path is None or str(path).strip() == "":
        raise ValueError(f"{option} must name a folder, got an empty path")
    p = Path(path).expanduser()
    if p.exists() and not p.is_dir():
        raise ValueError(f"{option} {str(p)!r} exists and is not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".lionmpc-write-test-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise ValueError(f"{option} {str(p)!r} is not a writable folder: "
                         f"{err.strerror or err}") from None
    return p


def add_verbosity(parser: Any) -> None:
    """``--quiet`` (no progress bars, no summary: only errors and failures) and
    ``--verbose`` (solver and integrator diagnostics on the terminal as well as in
    ``log.txt``), mutually exclusive; one meaning in every command."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--quiet", action="store_true",
                   help="no progress bars and no summary; errors and failures only")
    g.add_argument("--verbose", action="store_true",
                   help="show solver/integrator diagnostics on the terminal too (they "
                        "always go to log.txt)")
