"""The receding-horizon closed loop (paper Table I).

The loop is the do-mpc contract, in three lines per sample (estimate, optimize,
apply)::

    x_hat, z_hat = estimator(x, z)                   # full state feedback (default), or
    x_hat, z_hat = estimator.observe(y, u_prev)      # output feedback (e.g. an EKF)
    move = controller.step(t, x_hat, z_hat, u_prev,  # optimize, take U_1; bounds backed
                           covariance=estimator.covariance)  # off by the estimate's P
    x, z = plant.step(x, z, move.u)                  # the plant is a separate model

Nothing escapes :func:`run_closed_loop` [decision]: arguments are checked before any
computation (``ValueError``/``FileExistsError`` naming the argument); once the run has
started, any exception of the plant, the estimator, the controller, the ``stop``
callback or the setpoint function, a non-finite estimate, input or plant output, and
SIGINT/SIGTERM (through :class:`~lionmpc.runtime.InterruptGuard`, checked after each
completed step) stop the run. The result keeps every completed step and says why it
stopped (``outcome``, ``stop_reason``, ``interrupted``); the caller decides what to do
(e.g. a study raises :class:`~lionmpc.runtime.RunInterrupted` when ``res.interrupted``).
Only ``SystemExit`` and similar non-``Exception`` exits are re-raised, after the record
has been closed with outcome ``"interrupted"``.

With ``record=DIR`` every completed step is streamed to disk as it finishes, and
``resume=True`` continues a partial record (see :mod:`lionmpc.control.recording`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.control.controller import NMPC
from lionmpc.control.loop_setup import (
    _check_args,
    _diag_value,
    _diagnostic_keys,
    _estimate_outputs,
    _finite_vector,
    _one_line,
    _resumability,
    _setup_summary,
    _StepFailure,
    output_values,
)
from lionmpc.control.recording import (
    FORMAT,
    SIDECAR,
    Recorder,
    read_checkpoints,
    read_sidecar,
    result_from_record,
    versions,
)
from lionmpc.control.result import ClosedLoopResult
from lionmpc.plants.base import Plant
from lionmpc.runtime import InterruptGuard

__all__ = ["ClosedLoopResult", "run_closed_loop"]

#: which outcome an exception in each stage of a step gives
_STAGE_OUTCOME = {"stop": "callback failed", "setpoint": "callback failed",
                  "estimator": "estimator failed", "controller": "controller failed",
                  "plant": "plant failed", "record": "recording failed"}
_STAGE_TEXT = {"stop": "stop callback", "setpoint": "setpoint", "estimator": "estimator",
               "controller": "controller", "plant": "plant", "record": "recording"}


#: recorded outcomes a resume continues; any other recorded outcome is final and loaded
_RESUMABLE = ("running", "interrupted", "recording failed")


def run_closed_loop(
    controller: NMPC,
    plant: Plant,
    x0: np.ndarray,
    z0: np.ndarray,
    n_steps: int,
    u0: np.ndarray | float | None = None,
    estimator: Any = None,
    measurement_noise: Mapping[str, float] | None = None,
    seed: int | None = None,
    stop: Callable[[dict[str, float]], bool] | None = None,
    progress: bool = False,
    desc: str = "NMPC",
    record: str | Path | None = None,
    resume: bool = False,
) -> ClosedLoopResult:
    """Run the receding-horizon loop for ``n_steps`` samples; never raises once started.

    Args:
        controller: the NMPC (its model may differ from the plant's).
        plant: the plant, any :class:`~lionmpc.plants.base.Plant` (a
            :class:`~lionmpc.models.simulator.Simulator` of a lionmpc model, or
            :class:`~lionmpc.plants.pybamm.PyBaMMPlant`); its ``dt`` must equal the
            controller's.
        x0, z0: initial plant state (z0 a guess; made consistent with the first input).
        n_steps: number of NMPC steps (>= 1).
        u0: input applied before t = 0 (for the move cost); default the lower bound
            if finite, else 0.
        estimator: full state feedback by default (the identity). A callable
            ``(x, z) -> (x_hat, z_hat)`` maps the plant state to the controller's model
            (e.g. :class:`~lionmpc.estimation.state_map.P2DStateMap`; it must be a pure
            function to be resumable). An object with ``observe(y, u_prev) -> (x_hat,
            z_hat)`` (e.g. :class:`~lionmpc.estimation.ekf.ExtendedKalmanFilter`) gets
            only the measured plant outputs: output feedback; to be resumed it needs
            ``get_state()``/``set_state(d)``. An output-feedback estimator with a
            ``covariance`` (of its estimate, after ``observe``) has it passed to the
            controller, which backs the output bounds off by it
            (:attr:`~lionmpc.control.problem.NMPCConfig.backoff_quantile`); one with
            ``diagnostics() -> dict`` has that recorded each step (``Estimator <key>``
            columns; the keys are fixed by a call before the first sample).
        measurement_noise: standard deviation per output name of Gaussian noise added
            to the plant outputs the controller and estimator see (output units).
        seed: seed of the measurement-noise generator.
        stop: optional early stop ``stop(outputs) -> bool``, called before each step
            (after the first) with the plant outputs (name -> value) at the end of the
            previous interval.
        progress: show a progress bar (tqdm, on stderr).
        desc: progress-bar label.
        record: a folder to stream the run into as it goes (see
            :mod:`lionmpc.control.recording`); it must not hold a run unless ``resume``.
        resume: continue the run recorded in ``record`` (same set-up required; checked
            before any computation) to the same end state as an uninterrupted run: runs
            recorded as running (killed), interrupted or "recording failed". A record
            whose run ended otherwise (completed, stop condition, a failure of the plant,
            estimator, controller or a callback: a deterministic rerun would end the same
            way) is loaded without recomputation; a missing or empty folder starts anew.

    Returns:
        The :class:`ClosedLoopResult` with ``outcome``, ``stop_reason`` and
        ``interrupted`` set. The setpoint function is evaluated by the loop as well as by
        the controller (it must be a function of time only).
    """
    x_init, z_guess, u_init = _check_args(controller, plant, x0, z0, n_steps, u0, estimator,
                                          measurement_noise, seed, stop, record, resume)
    n_steps = int(n_steps)
    model, prob, cfg = plant.model, controller.problem, controller.config
    names = tuple(model.output_names)
    ny, nu, p = len(names), model.nu, cfg.p
    noise_std = np.zeros(ny)
    for name, std in (measurement_noise or {}).items():
        noise_std[model.output_index(name)] = float(std)
    output_feedback = hasattr(estimator, "observe")
    ctrl_model = getattr(controller, "model", model)
    pred_names = tuple(dict.fromkeys((*prob.bounded_outputs, *cfg.controlled)))
    has_cov = output_feedback and hasattr(estimator, "covariance")
    has_diag = output_feedback and callable(getattr(estimator, "diagnostics", None))
    info = {"output_names": list(names), "output_labels": dict(model.output_labels),
            "input_names": list(model.u_names) or [f"u{i}" for i in range(nu)],
            "controlled": list(cfg.controlled), "prediction_names": list(pred_names),
            "p": p, "nu": nu, "nx_hat": ctrl_model.nx, "dt": plant.dt,
            "n_requested": n_steps,
            "estimate_names": list(ctrl_model.output_names),
            "estimate_labels": dict(ctrl_model.output_labels),
            "bounded_outputs": list(prob.bounded_outputs),
            "estimator_keys": _diagnostic_keys(estimator) if has_diag else []}
    setup = _setup_summary(controller, plant, x_init, z_guess, n_steps, u_init, estimator,
                           measurement_noise, seed, stop)
    not_resumable = _resumability(controller, estimator, plant)
    folder = Path(record) if record is not None else None

    def build(records: list[dict[str, Any]], x0_: Any, z0_: Any, outcome: str,
              reason: str | None, interrupted: str | None = None, wall: float = 0.0,
              first: int = 0) -> ClosedLoopResult:
        return ClosedLoopResult.from_records(
            records, x0=x0_, z0=z0_, output_names=names, output_labels=info["output_labels"],
            input_names=info["input_names"], controlled=info["controlled"],
            prediction_names=pred_names, p=p, nu=nu, nx_hat=info["nx_hat"], dt=plant.dt,
            n_requested=n_steps, outcome=outcome, stop_reason=reason,
            interrupted=interrupted, wall_time=wall, first_step=first,
            meta={"record": str(folder)} if folder is not None else {},
            estimate_names=info["estimate_names"], estimate_labels=info["estimate_labels"],
            bounded_outputs=info["bounded_outputs"], estimator_keys=info["estimator_keys"])

    # ----- a new run or the continuation of a recorded one ------------------------------
    rng = np.random.default_rng(seed)
    records: list[dict[str, Any]] = []
    wall_before = 0.0
    start_k = 0
    recorder: Recorder | None = None
    side: dict[str, Any] = {}
    if folder is not None and resume and (folder / SIDECAR).exists():
        side = read_sidecar(folder)
        try:
            header, steps = read_checkpoints(folder)
        except FileNotFoundError:  # killed before the first checkpoint line: start anew
            side = {}
    resumed = bool(side)
    if resumed:
        assert folder is not None
        diff = [k for k in setup if setup[k] != side.get("setup", {}).get(k)]
        if diff:
            k0 = diff[0]
            raise ValueError(
                f"resume: {folder} was recorded with a different set-up ({', '.join(diff)}"
                f" differ; e.g. {k0}: recorded {side.get('setup', {}).get(k0)!r}, now "
                f"{setup[k0]!r})")
        if side.get("outcome") not in _RESUMABLE:
            return result_from_record(header, steps, side)  # a finished run: no recompute
        if not side.get("resumable", False):
            raise ValueError(f"resume: the run in {folder} cannot be resumed: "
                             f"{side.get('not_resumable', 'unknown reason')}")
        if not_resumable:
            raise ValueError(f"resume: cannot resume with these objects: {not_resumable}")
        x0_rec, z0_rec = header["x0"], header["z0"]
        # the recorded column set (the streamed CSV rows must match their header)
        info["estimator_keys"] = list(header["info"].get("estimator_keys",
                                                         info["estimator_keys"]))
        records = [s["step"] for s in steps]
        controller.reset()
        if steps:
            st = steps[-1]["state"]
            x, z = np.asarray(st["x"], float), np.asarray(st["z"], float)
            u_prev, y_last = np.asarray(st["u_prev"], float), np.asarray(st["y_last"], float)
            controller.restore_warm_state(st["warm"])
            if output_feedback:
                estimator.set_state(st["estimator"])
            rng.bit_generator.state = st["rng"]
            wall_before = float(steps[-1]["wall_time"])
        else:
            x, z = np.asarray(x0_rec, float), np.asarray(z0_rec, float)
            u_prev, y_last = np.asarray(header["u_prev"], float), np.asarray(header["y_last"],
                                                                              float)
            if output_feedback:
                estimator.set_state(header["estimator"])
        start_k = len(steps)
        recorder = Recorder(folder)
        recorder.reopen(header, steps, build(records, x0_rec, z0_rec, "completed", None), side)
    else:
        if resume and not_resumable:
            raise ValueError(f"resume=True: this run could not be resumed: {not_resumable}")
        controller.reset()
        x, u_prev = x_init, u_init
        z = z_guess
        x0_rec, z0_rec = x_init, z_guess
        y_last = None
    if estimator is None:
        def estimator(x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return x, z

    # ----- the loop -------------------------------------------------------------------
    outcome, stop_reason, interrupted = "completed", None, None
    t_start = time.perf_counter()
    stage, t, k = "plant", 0.0, start_k
    bar = None
    try:
        with InterruptGuard() as guard:
            try:
                if not resumed:
                    stage = "plant"  # consistent initial algebraic state and outputs
                    z = model.consistent_algebraic(x, u_prev, z_guess)
                    z0_rec = z
                    y_last = _finite_vector("plant outputs at t = 0",
                                            output_values(model, x, z, u_prev), ny)
                    if folder is not None:
                        stage = "record"
                        header = {"k": -1, "format": FORMAT, "info": info, "x0": x, "z0": z,
                                  "u_prev": u_prev, "y_last": y_last,
                                  "estimator": estimator.get_state()
                                  if output_feedback and not not_resumable else None}
                        recorder = Recorder(folder)
                        recorder.start(header, build([], x, z, "completed", None), {
                            "format": FORMAT, "setup": setup, "versions": versions(),
                            "n_steps_requested": n_steps, "resumable": not not_resumable,
                            "not_resumable": not_resumable or None})
                if progress:
                    from tqdm.auto import tqdm

                    bar = tqdm(total=n_steps, initial=start_k, desc=desc, unit="step",
                               leave=False)
                for k in range(start_k, n_steps):
                    t = k * plant.dt
                    t_step = time.perf_counter()
                    stage = "stop"
                    if stop is not None and k > 0 and stop(dict(zip(names, y_last.tolist(),
                                                                    strict=True))):
                        outcome = "stop condition"
                        stop_reason = f"stop condition met at t = {t:g} s"
                        break
                    stage = "setpoint"
                    sp = prob.setpoint_at(t)
                    prob.setpoint_horizon(t)
                    y_meas = y_last + noise_std * rng.standard_normal(ny)
                    stage = "estimator"
                    xh, zh = (estimator.observe(y_meas, u_prev) if output_feedback
                              else estimator(x, z))
                    xh = _finite_vector("the state estimate x_hat", xh, info["nx_hat"])
                    zh = _finite_vector("the algebraic estimate z_hat", zh, None)
                    cov = np.asarray(estimator.covariance, dtype=float) if has_cov else None
                    diag = dict(estimator.diagnostics()) if has_diag else {}
                    stage = "controller"
                    move = controller.step(t, xh, zh, u_prev, y_meas=y_meas,
                                           **({"covariance": cov} if has_cov else {}))
                    sol = move.solution
                    u_ctrl = _finite_vector("the controller's input", move.u, nu)
                    u = np.clip(u_ctrl, prob.u_lb, prob.u_ub)
                    b = getattr(sol, "backoff", None)
                    b = (np.zeros(len(prob.bounded_outputs)) if b is None
                         else np.ravel(np.asarray(b, dtype=float)))
                    y_hat = _estimate_outputs(ctrl_model, xh, zh, u)
                    plan = np.asarray(sol.U, dtype=float)
                    plan = plan.reshape(p, nu) if plan.size == p * nu else np.full((p, nu),
                                                                                  np.nan)
                    pv = float(sol.plan_violation)  # computed by NMPC.step from this plan
                    y_pred = np.asarray(sol.y_pred, dtype=float)
                    y_pred = y_pred.reshape(p, ny) if y_pred.size == p * ny else np.full(
                        (p, ny), np.nan)
                    stage = "plant"
                    Xs, Zs, z_start = plant.step_dense(x, z, u)
                    t_d = np.concatenate([[t], t + np.asarray(plant.t_sub, dtype=float)])
                    y_d = np.array([output_values(model, x, z_start, u)]
                                   + [output_values(model, xs, zs, u)
                                      for xs, zs in zip(Xs, Zs, strict=True)])
                    bad = ~np.all(np.isfinite(y_d), axis=0)
                    if bad.any():
                        which = [names[i] for i in np.nonzero(bad)[0]]
                        raise _StepFailure(f"plant output(s) {which} not finite in the interval")
                    x_end, z_end = np.ravel(Xs[-1]).copy(), np.ravel(Zs[-1]).copy()
                    rec = {
                        "t": t, "u": u, "y": y_d[0], "setpoint": sp,
                        "solve_time": float(sol.solve_time),
                        "step_time": time.perf_counter() - t_step,
                        "iterations": int(sol.iterations), "status": _one_line(sol.status),
                        "success": bool(sol.success), "fallback": bool(move.fallback),
                        "objective": float(sol.objective), "max_slack": float(sol.max_slack),
                        "y_pred": y_pred, "x_hat": xh, "y_hat": y_hat, "backoff": b,
                        "estimator": {str(k_): _diag_value(v) for k_, v in diag.items()},
                        "reason": _one_line(getattr(move, "reason", "")),
                        "clipped": bool(getattr(move, "clipped", False))
                        or bool(np.any(u != u_ctrl)),
                        "deadline_missed": bool(getattr(sol, "deadline_missed", False)),
                        "plan": plan, "plan_violation": pv,
                        "prediction_error": {str(n_): float(v) for n_, v in
                                             dict(getattr(sol, "prediction_error", {})).items()},
                        "t_dense": t_d, "y_dense": y_d, "x_end": x_end, "z_end": z_end,
                    }
                    records.append(rec)
                    x, z, u_prev, y_last = x_end, z_end, u, y_d[-1]
                    if recorder is not None:
                        stage = "record"
                        state = {"x": x, "z": z, "u_prev": u_prev, "y_last": y_last,
                                 "warm": controller.warm_state() if not not_resumable else None,
                                 "estimator": estimator.get_state()
                                 if output_feedback and not not_resumable else None,
                                 "rng": rng.bit_generator.state}
                        recorder.append(
                            build([rec], x, z, "completed", None, first=k),
                            {"k": k, "step": rec, "state": state,
                             "wall_time": wall_before + time.perf_counter() - t_start})
                    if bar is not None:
                        bar.update(1)
                    if guard.requested:
                        interrupted = guard.requested
                        outcome, stop_reason = "interrupted", f"interrupted by {interrupted}"
                        break
            except KeyboardInterrupt:
                interrupted = "SIGINT"
                outcome = "interrupted"
                stop_reason = (f"interrupted by SIGINT (KeyboardInterrupt in the "
                               f"{_STAGE_TEXT[stage]} at t = {t:g} s, step {k})")
            except Exception as err:  # every failure is recorded, not raised
                outcome = _STAGE_OUTCOME[stage]
                if stage == "setpoint" and not callable(cfg.setpoint):
                    outcome = "controller failed"
                what = "" if isinstance(err, _StepFailure) else f"{type(err).__name__}: "
                stop_reason = (f"{_STAGE_TEXT[stage]} failed at t = {t:g} s (step {k}): "
                               f"{what}{_one_line(err)}")
    except BaseException as err:  # SystemExit & co.: close the record, then re-raise
        res = build(records, x0_rec, z0_rec, "interrupted",
                    f"stopped by {type(err).__name__} at t = {t:g} s (step {k})",
                    wall=wall_before + time.perf_counter() - t_start)
        if recorder is not None:
            recorder.finish(res)
        raise
    finally:
        if bar is not None:
            bar.close()
    res = build(records, x0_rec, z0_rec, outcome, stop_reason, interrupted,
                wall=wall_before + time.perf_counter() - t_start)
    if recorder is not None:
        try:
            recorder.finish(res)
        except OSError as err:
            res.outcome = "recording failed"
            res.stop_reason = f"{stop_reason + '; ' if stop_reason else ''}writing " \
                              f"{folder / SIDECAR} failed: {err}"
    return res

