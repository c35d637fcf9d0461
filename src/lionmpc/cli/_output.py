"""Output folders checked before any computation starts."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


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
