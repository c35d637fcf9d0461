"""Closed-loop set-ups shared by the loop tests and their subprocess child.

Run as a script, it is the child process of the signal and SIGKILL tests::

    python loop_cases.py CASE DIR N_STEPS [SLEEP_S] [--resume]

runs ``CASE`` ("thinfilm", "thinfilm-ekf" or "p2d") with ``record=DIR`` (each plant
step sleeps ``SLEEP_S`` seconds, to give the parent time to signal mid-run) and prints
the result's outcome as one JSON line.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

import numpy as np

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.estimation.ekf import ExtendedKalmanFilter
from lionmpc.models.simulator import SimulationError, Simulator
from lionmpc.models.thinfilm import ThinFilmParameters, thin_film_initial_state, thin_film_model

TF_DT = 100.0


class SlowPlant(Simulator):
    """A plant whose every step also sleeps (so a signal arrives mid-run)."""

    def __init__(self, *args: Any, sleep: float = 0.0, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.sleep = sleep

    def step_dense(self, x: Any, z: Any, u: Any) -> Any:
        if self.sleep:
            time.sleep(self.sleep)
        return super().step_dense(x, z, u)


class FaultyPlant(Simulator):
    """Raises ``exc`` on step ``fail_at`` (0-based); logs every input it is given."""

    def __init__(self, *args: Any, fail_at: int | None = None,
                 exc: BaseException | None = None, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.fail_at, self.exc, self.inputs = fail_at, exc, []

    def step_dense(self, x: Any, z: Any, u: Any) -> Any:
        if self.fail_at is not None and len(self.inputs) == self.fail_at:
            self.inputs.append(None)
            raise self.exc if self.exc is not None else SimulationError("test failure")
        self.inputs.append(np.array(u, dtype=float))
        return super().step_dense(x, z, u)


def thinfilm_models() -> tuple[Any, Any]:
    """(controller model, plant model with W + 10 %)."""
    par = ThinFilmParameters()
    return (thin_film_model(par, name="model"),
            thin_film_model(par.replace(W=par.W * 1.1), name="plant"))


def thinfilm_config(**kw: Any) -> NMPCConfig:
    base: dict[str, Any] = {"p": 3, "m": 3, "dt": TF_DT, "controlled": "y", "setpoint": 0.9,
                            "u_bounds": (0.0, 2.0), "solver": "sqpmethod"}  # the study's
    base.update(kw)
    return NMPCConfig(**base)


def thinfilm_ekf(model: Any, iterations: int = 3) -> ExtendedKalmanFilter:
    xg, zg = thin_film_initial_state(model, 0.15)
    return ExtendedKalmanFilter(model, TF_DT, ["z"], Q_w=1e-4, R_v=(1e-3) ** 2, x0=xg, z0=zg,
                                P0=0.01, x_lb=1e-3, x_ub=1 - 1e-3, iterations=iterations)


def thinfilm_run(record: Any = None, n_steps: int = 30, sleep: float = 0.0, ekf: bool = False,
                 resume: bool = False, substeps: int = 3) -> Any:
    """The thin-film closed loop of the resume tests (EKF + noise when ``ekf``)."""
    model, plant_model = thinfilm_models()
    x0, z0 = thin_film_initial_state(plant_model, 0.05)
    kw: dict[str, Any] = {}
    if ekf:
        kw = {"estimator": thinfilm_ekf(model), "measurement_noise": {"z": 1e-3}, "seed": 7}
    plant = SlowPlant(plant_model, TF_DT, substeps=substeps, sleep=sleep)
    return run_closed_loop(NMPC(model, thinfilm_config()), plant, x0, z0, n_steps, u0=0.0,
                           record=record, resume=resume, **kw)


def p2d_run(record: Any = None, n_steps: int = 8, sleep: float = 0.0, resume: bool = False
            ) -> Any:
    """A short P2D charge (Formulation IV of the studies' set-up, coarse plant) with a
    state map; the same transcription and solver as the studies (collocation, IPOPT)."""
    from lionmpc.estimation.state_map import P2DStateMap
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
    from lionmpc.studies.p2d_nmpc import P2DStudy

    study = P2DStudy(n_points=2, plant_n_r=4, model_n_r=3, soc0=85.0)
    plant_cell, model_cell = study.cells()
    plant = SlowPlant(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=2, sleep=sleep)
    x0, z0 = plant_cell.initial_state(study.soc0)
    return run_closed_loop(NMPC(model_cell.dae, study.config("IV")), plant, x0, z0, n_steps,
                           u0=0.0, estimator=P2DStateMap(plant_cell, model_cell),
                           record=record, resume=resume)


def main(argv: list[str]) -> int:
    case, folder, n = argv[0], argv[1], int(argv[2])
    sleep = float(argv[3]) if len(argv) > 3 and not argv[3].startswith("--") else 0.0
    resume = "--resume" in argv
    if case == "p2d":
        res = p2d_run(folder, n, sleep, resume)
    else:
        res = thinfilm_run(folder, n, sleep, ekf=case == "thinfilm-ekf", resume=resume)
    print(json.dumps({"outcome": res.outcome, "interrupted": res.interrupted,
                      "stop_reason": res.stop_reason, "n_steps": res.n_steps}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
