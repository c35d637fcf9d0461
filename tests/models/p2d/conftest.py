"""Markers of the P2D tests."""

from __future__ import annotations


def pytest_configure(config) -> None:
    # PyBaMM cross-checks (CI runs them with -m "slow or pybamm" after installing the
    # extra); registered here as well so --strict-markers accepts them on any branch
    config.addinivalue_line("markers", "pybamm: needs the optional PyBaMM package")
