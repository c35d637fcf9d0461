"""Shared fixtures."""

from __future__ import annotations

import pytest

from lionmpc.models.thinfilm import ThinFilmParameters, thin_film_initial_state, thin_film_model


@pytest.fixture(scope="session")
def tf_params() -> ThinFilmParameters:
    return ThinFilmParameters()


@pytest.fixture(scope="session")
def tf_model(tf_params):
    return thin_film_model(tf_params, name="model")


@pytest.fixture(scope="session")
def tf_plant_model(tf_params):
    return thin_film_model(tf_params.replace(W=tf_params.W * 1.1), name="plant")


@pytest.fixture(scope="session")
def tf_x0z0(tf_model):
    return thin_film_initial_state(tf_model, 0.05)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """CI (``.ci/run``): with ``LIONMPC_CI_SKIPPED`` set, append the id of every skipped
    test to that file, so the second stage (extras installed) reruns exactly the tests the
    README's run skipped instead of the whole fast suite."""
    import os

    path = os.environ.get("LIONMPC_CI_SKIPPED")
    if path and report.skipped and report.when in ("setup", "call"):
        with open(path, "a", encoding="utf-8") as f:
            f.write(report.nodeid + "\n")


def pytest_collectreport(report: pytest.CollectReport) -> None:
    """The same for a module skipped at import (``pytest.importorskip`` at module level):
    its collection report is skipped, no test report is (runs in xdist workers too)."""
    import os

    path = os.environ.get("LIONMPC_CI_SKIPPED")
    if path and report.skipped and report.nodeid:
        with open(path, "a", encoding="utf-8") as f:
            f.write(report.nodeid + "\n")
