"""Helpers of :func:`~lionmpc.control.loop.run_closed_loop` (kept apart to keep
``loop.py`` short): argument checks before the run, what defines a run (compared on
resume), whether it can be resumed, and the per-step estimator columns."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.control.controller import NMPC
from lionmpc.control.recording import SIDECAR, describe
from lionmpc.plants.base import Plant, PlantModel, plant_not_resumable


class _StepFailure(Exception):
    """A stage returned unusable values (non-finite, wrong shape)."""


def _one_line(text: Any, limit: int = 400) -> str:
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _finite_vector(name: str, value: Any, size: int | None) -> np.ndarray:
    a = np.ravel(np.asarray(value, dtype=float))
    if size is not None and a.size != size:
        raise _StepFailure(f"{name} has {a.size} entries, expected {size}")
    if not np.all(np.isfinite(a)):
        raise _StepFailure(f"{name} is not finite: {a.tolist()[:8]}")
    return a


def _check_args(controller: NMPC, plant: Plant, x0: Any, z0: Any, n_steps: Any, u0: Any,
                estimator: Any, measurement_noise: Any, seed: Any, stop: Any,
                record: Any, resume: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not isinstance(plant, Plant) or not isinstance(getattr(plant, "model", None),
                                                      PlantModel):
        missing = [a for a in ("model", "dt", "substeps", "t_sub", "options", "step_dense")
                   if not hasattr(plant, a)]
        missing += [f"model.{a}" for a in ("name", "nx", "nz", "nu", "u_names",
                                           "output_names", "output_labels", "output_index",
                                           "output_function", "consistent_algebraic")
                    if hasattr(plant, "model") and not hasattr(plant.model, a)]
        raise ValueError(f"plant must satisfy lionmpc.plants.Plant (a Simulator or a "
                         f"PyBaMMPlant); {type(plant).__name__} lacks {', '.join(missing)}")
    model = plant.model
    if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 1:
        raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    if abs(plant.dt - controller.config.dt) > 1e-12 * controller.config.dt:
        raise ValueError(f"plant dt = {plant.dt} s differs from the controller's dt = "
                         f"{controller.config.dt} s")
    x = np.ravel(np.asarray(x0, dtype=float))
    if x.size != model.nx or not np.all(np.isfinite(x)):
        raise ValueError(f"x0 must hold {model.nx} finite values (the plant's differential "
                         f"states), got {x.size} value(s): {x.tolist()[:6]}")
    z = np.ravel(np.asarray(z0, dtype=float))
    if z.size != model.nz or not np.all(np.isfinite(z)):
        raise ValueError(f"z0 must hold {model.nz} finite values (a guess of the plant's "
                         f"algebraic states), got {z.size} value(s)")
    prob = controller.problem
    if u0 is None:
        u = np.where(np.isfinite(prob.u_lb), prob.u_lb, 0.0)
    else:
        u = np.ravel(np.asarray(u0, dtype=float))
        if u.size == 1:
            u = np.repeat(u, model.nu)
        if u.size != model.nu or not np.all(np.isfinite(u)):
            raise ValueError(f"u0 must be a finite scalar or {model.nu} finite values, got "
                             f"{u0!r}")
    for name, std in (measurement_noise or {}).items():
        model.output_index(name)  # KeyError naming the known outputs
        if not (np.isfinite(std) and std >= 0):
            raise ValueError(f"measurement_noise[{name!r}] must be a finite standard "
                             f"deviation >= 0, got {std!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)
                             or seed < 0):
        raise ValueError(f"seed must be None or an integer >= 0, got {seed!r}")
    if stop is not None and not callable(stop):
        raise ValueError(f"stop must be callable (outputs -> bool) or None, got {stop!r}")
    if estimator is not None and not (callable(estimator) or hasattr(estimator, "observe")):
        raise ValueError("estimator must be None, a callable (x, z) -> (x_hat, z_hat) or an "
                         f"object with observe(y, u_prev); got {type(estimator).__name__}")
    if resume and record is None:
        raise ValueError("resume=True needs record=DIR (the folder of the run to continue)")
    if record is not None:
        folder = Path(record)
        if folder.exists() and not folder.is_dir():
            raise ValueError(f"record must be a folder, got the file {folder}")
        if not resume and (folder / SIDECAR).exists():
            raise FileExistsError(f"record={folder} already holds a recorded run; pass "
                                  "resume=True to continue it, or choose an empty folder")
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ValueError(f"record={folder}: cannot create the folder: {err}") from None
        if not os.access(folder, os.W_OK | os.X_OK):
            raise ValueError(f"record={folder}: the folder is not writable")
    return x, z, u


def _diagnostic_keys(estimator: Any) -> list[str]:
    """The keys of ``estimator.diagnostics()`` (called before the first sample: the
    recorded column set); none when it fails there."""
    try:
        return [str(k) for k in estimator.diagnostics()]
    except Exception:  # an estimator with nothing to say before its first update
        return []


def _diag_value(v: Any) -> float | str:
    """A diagnostics value as stored per step: a float, or its text."""
    if isinstance(v, bool | int | float | np.number):
        return float(v)
    return _one_line(v)


def output_values(model: Any, x: Any, z: Any, u: Any) -> np.ndarray:
    """``h(x, z, u)`` as a vector: a ``DAEModel``'s buffered :meth:`~lionmpc.models.dae.
    DAEModel.outputs_at`, else the plant model's ``output_function``."""
    fast = getattr(model, "outputs_at", None)
    if fast is not None:
        return fast(x, z, u)
    return np.ravel(np.asarray(model.output_function(x, z, u), dtype=float))


def _estimate_outputs(model: Any, x_hat: np.ndarray, z_hat: np.ndarray,
                      u: np.ndarray) -> np.ndarray:
    """The controller model's outputs at the estimate, algebraic state made consistent
    with the input ``u`` applied from the sample (NaN where that fails)."""
    n = len(model.output_names)
    try:
        z = model.consistent_algebraic(x_hat, u, z_hat)
        y = output_values(model, x_hat, z, u)
    except Exception:  # a diagnostic column: never stops the run
        return np.full(n, np.nan)
    return y if y.size == n else np.full(n, np.nan)


def _resumability(controller: Any, estimator: Any, plant: Any) -> str:
    """Why a run with these objects cannot be resumed ("" when it can)."""
    reason = plant_not_resumable(plant)
    if reason:
        return f"the plant ({type(plant).__name__}) cannot be checkpointed: {reason}"
    if not (hasattr(controller, "warm_state") and hasattr(controller, "restore_warm_state")):
        return (f"the controller ({type(controller).__name__}) has no warm_state()/"
                "restore_warm_state()")
    if hasattr(estimator, "observe") and not (hasattr(estimator, "get_state")
                                              and hasattr(estimator, "set_state")):
        return (f"the estimator ({type(estimator).__name__}) has observe() but no "
                "get_state()/set_state()")
    return ""


def _setup_summary(controller: NMPC, plant: Plant, x0: np.ndarray, z0: np.ndarray,
                   n_steps: int, u0: np.ndarray, estimator: Any, noise: Any, seed: Any,
                   stop: Any) -> dict[str, Any]:
    """What defines a run (compared on resume)."""
    model = plant.model
    return describe({
        "controller": controller.config, "controller_type": type(controller).__name__,
        "plant": {"model": model.name, "nx": model.nx, "nz": model.nz, "nu": model.nu,
                  "dt": plant.dt, "substeps": plant.substeps,
                  "integrator": plant.options,
                  # a plant may describe more of itself (e.g. PyBaMMPlant: its cell)
                  **({"description": plant.describe()} if hasattr(plant, "describe")
                     else {})},
        "n_steps": int(n_steps), "x0": x0, "z0": z0, "u0": u0,
        "estimator": "full state feedback" if estimator is None else
        type(estimator).__name__, "measurement_noise": dict(noise or {}),
        "seed": seed, "stop": stop,
    })
