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
