"""Lazy import of PyBaMM with the message naming the optional extra."""

from __future__ import annotations

from typing import Any

_MISSING = ("PyBaMM is not installed: install the optional extra with "
            "`pip install 'lionmpc[pybamm]'`")


def _pybamm() -> Any:
    try:
        import pybamm
    except ImportError as err:  # pragma: no cover - exercised without the extra
        raise ImportError(_MISSING) from err
    return pybamm
