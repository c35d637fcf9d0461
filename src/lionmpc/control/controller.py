"""The NMPC controller: one optimization per sample, with a fallback on failure."""

from __future__ import annotations

import contextlib
import dataclasses
import time
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.control.problem import NMPCConfig, ResolvedProblem
from lionmpc.control.transcription import StepSolution, Transcription
from lionmpc.models.dae import ConsistencyError, DAEModel
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.numerics.buffered import PerThread


def make_transcription(model: DAEModel, config: NMPCConfig) -> Transcription:
    """Build the transcription named by ``config.transcription``."""
    problem = config.resolve(model)
    if config.transcription == "shooting":
        from lionmpc.control.shooting import SingleShooting

        return SingleShooting(model, problem)
    if config.transcription == "sqp":
        from lionmpc.control.sqp import SQPTranscription

        return SQPTranscription(model, problem)
    if config.jit:  # the whole solver compiled (collocation, sqpmethod)
        from lionmpc.control.compiled import CompiledCollocation

        return CompiledCollocation(model, problem)
    from lionmpc.control.collocation import DirectCollocation

    return DirectCollocation(model, problem)


@dataclass
class ControlMove:
    """What :meth:`NMPC.step` returns: the input to apply and how it was found.

    Attributes:
        u: input to apply over the next interval (within the input bounds).
        solution: the optimizer's result for this step.
        fallback: True when the solve failed and ``u`` is the fallback input
            (the previous plan shifted by one interval, else the previous input).
        reason: why the fallback was used (empty when it was not), e.g.
            ``"solver failed: Maximum_Iterations_Exceeded"`` or ``"deadline missed"``.
        clipped: the input to apply had to be clipped to the input bounds (the
            optimizer's or the fallback's value lay outside them).
    """

    u: np.ndarray
    solution: StepSolution
    fallback: bool
    reason: str = ""
    clipped: bool = False


#: integrator of the prediction check (``NMPCConfig.prediction_check``): IDAS at
#: tolerances tight enough (1e-8) that its own error is below 1 uV on the P2D cell
#: (at 1e-5 it adds up to 0.07 mV of its own)
CHECK_INTEGRATOR = IntegratorOptions(abstol=1e-8, reltol=1e-8, max_num_steps=100000)

#: a plan entry more than this far outside the input bounds (relative to u_scale) is
#: reported as ``plan_violation`` and the applied input marked ``clipped``
PLAN_BOUND_TOL = 1e-6


class PredictionCheck:
    """Simulates a plan with IDAS on the controller's model and compares the outputs
    with the transcription's predictions at the constraint points (bounded outputs) and
    at the sample points (controlled outputs)."""

    def __init__(self, model: DAEModel, problem: ResolvedProblem) -> None:
        cfg = problem.config
        self.model, self.problem = model, problem
        n = cfg.constraint_substeps
        #: the check's integrator settings: :data:`CHECK_INTEGRATOR`, its residual and
        #: Jacobian (and the consistent initialization after the input change) compiled
        #: with ``NMPCConfig.jit`` (same results to round-off; on the P2D controller's
        #: 30 s interval 4.3 ms uncompiled, 1.2 ms IDAS + 0.03 ms initialization
        #: compiled, measured)
        self.options = dataclasses.replace(CHECK_INTEGRATOR, jit=bool(cfg.jit))
        self._sim = Simulator(model, cfg.dt, self.options, substeps=n, role="check")
        # the outputs at the interval start (after the input change) and its n points
        # in one call: columns of (x, z) with the interval's input
        xs, zs = ca.MX.sym("x", model.nx, n + 1), ca.MX.sym("z", model.nz, n + 1)
        us = ca.MX.sym("u", model.nu)
        h = model.output_function.map(n + 1)
        self._outputs = PerThread(ca.Function("check_outputs", [xs, zs, us],
                                              [h(xs, zs, ca.repmat(us, 1, n + 1))]))

    def errors(self, x0: np.ndarray, z0: np.ndarray, sol: StepSolution) -> dict[str, float]:
        """``{output name: max |prediction - IDAS|}`` [output units] over the first
        interval or the whole horizon (``NMPCConfig.prediction_check``)."""
        prob, cfg = self.problem, self.problem.config
        x, z = np.ravel(x0), np.ravel(z0)
        y_con, y_end = [], []
        n_int = cfg.p if cfg.prediction_check == "horizon" else 1
        for i in range(n_int):
            u = np.ravel(sol.U[i])
            # the start state made consistent with u (the transcription's point j = 0
            # of a move interval), then the interval's points
            X, Z, z_start = self._sim.step_dense(x, z, u)
            Y = self._outputs(np.column_stack([x, X.T]), np.column_stack([z_start, Z.T]),
                              u)[0].T
            y_con += list(Y if i < cfg.m else Y[1:])
            x, z = X[-1], Z[-1]
            y_end.append(Y[-1])
        err: dict[str, float] = {}
        if sol.y_con is not None and len(prob.bounded_index):
            d = np.abs(np.asarray(sol.y_con)[: len(y_con)] - np.array(y_con))
            for name, idx in zip(prob.bounded_outputs, prob.bounded_index, strict=True):
                err[name] = float(np.max(d[:, int(idx)]))
        d = np.abs(np.asarray(sol.y_pred)[:n_int] - np.array(y_end))
        for name, idx in zip(cfg.controlled, prob.controlled_index, strict=True):
            err[name] = max(err.get(name, 0.0), float(np.max(d[:, int(idx)])))
        return err


class NMPC:
    """Receding-horizon controller (paper Table I) around one transcription.

    Args:
        model: the controller's model (may differ from the plant).
        config: the NMPC configuration.

    ``step(t, x, z, u_prev)`` solves the problem at time ``t`` [s] and returns a
    :class:`ControlMove`. A failed solve never raises, and neither does a missed
    deadline (``NMPCConfig.deadline``): the move falls back to the last good plan
    shifted by the number of steps since it was computed, and once that plan is used
    up to the safe input (``NMPCConfig.safe_input``, by default zero current); the
    reason is recorded (``ControlMove.reason``). The applied input is always clipped to
    the input bounds; a raw plan outside them is reported
    (``StepSolution.plan_violation``, ``ControlMove.clipped``).
    """

    def __init__(self, model: DAEModel, config: NMPCConfig) -> None:
        self.model = model
        self.config = config
        self.transcription = make_transcription(model, config)
        self.problem = self.transcription.problem
        self._check = (PredictionCheck(model, self.problem)
                       if config.prediction_check != "off" else None)
        self._last: StepSolution | None = None
        self._last_good: StepSolution | None = None
        self._steps_since_good = 0

    def reset(self) -> None:
        """Forget the warm start (call before a new closed-loop run)."""
        self._last = self._last_good = None
        self._steps_since_good = 0

    # -- warm state, for checkpoints and resumed runs -------------------------------------
    _ARRAYS = ("U", "y_pred", "w", "lam_x", "lam_g")

    @classmethod
    def _pack(cls, sol: StepSolution | None) -> dict[str, Any] | None:
        if sol is None:
            return None
        d: dict[str, Any] = {k: (None if getattr(sol, k) is None else
                                 np.asarray(getattr(sol, k)).tolist()) for k in cls._ARRAYS}
        d.update(success=bool(sol.success), status=str(sol.status))
        return d

    @classmethod
    def _unpack(cls, d: dict[str, Any] | None) -> StepSolution | None:
        if d is None:
            return None
        arr = {k: (None if d.get(k) is None else np.asarray(d[k], dtype=float))
               for k in cls._ARRAYS}
        return StepSolution(U=arr["U"], y_pred=arr["y_pred"], success=bool(d["success"]),
                            status=str(d["status"]), iterations=0, solve_time=0.0,
                            objective=float("nan"), max_slack=0.0, w=arr["w"],
                            lam_x=arr["lam_x"], lam_g=arr["lam_g"])

    def warm_state(self) -> dict[str, Any]:
        """The controller's memory between steps (warm start, fallback plan, counter) as
        plain JSON-serializable data; :meth:`restore_warm_state` takes it back."""
        same = self._last is self._last_good
        return {"last_good": self._pack(self._last_good),
                "last": None if same else self._pack(self._last),
                "last_is_good": same, "steps_since_good": int(self._steps_since_good)}

    def restore_warm_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`warm_state` returned (e.g. when resuming a run)."""
        self._last_good = self._unpack(state["last_good"])
        self._last = self._last_good if state["last_is_good"] else self._unpack(state["last"])
        self._steps_since_good = int(state["steps_since_good"])

    @cached_property
    def _bound_sensitivity(self) -> ca.Function:
        """``(x, z, u) -> (h_x, h_z, g_x, g_z)`` of the bounded outputs ``h``."""
        m = self.model
        h = ca.vertcat(*[m.outputs[n] for n in self.problem.bounded_outputs])
        return ca.Function("bound_sensitivity", [m.x, m.z, m.u],
                           [ca.jacobian(h, m.x), ca.jacobian(h, m.z),
                            ca.jacobian(m.alg, m.x), ca.jacobian(m.alg, m.z)])

    def output_sigma(self, x: np.ndarray, z: np.ndarray, u: np.ndarray,
                     covariance: np.ndarray) -> np.ndarray:
        """``sigma_j = sqrt(c_j P c_j^T)`` per bounded output [output units]: the standard
        deviation of each bounded output implied by the covariance ``P`` of the
        differential-state estimate, with ``c_j = h_x - h_z g_z^-1 g_x`` the total
        derivative at ``(x, z, u)``. ``z`` is first re-solved on *this* (the controller's)
        model, ``g(x, z, u) = 0`` from ``z`` as guess: an estimator on another model
        (e.g. ``bias="parameters"``'s augmented model) returns a ``z`` consistent with
        its own algebraic equations only. If that solve fails, the given ``z`` is
        used (the transcription's own initialization then reports the failure)."""
        nb = len(self.problem.bounded_outputs)
        if not nb:
            return np.zeros(0)
        with contextlib.suppress(ConsistencyError):  # keep the given z (see above)
            z = self.model.consistent_algebraic(x, u, z)
        hx, hz, gx, gz = (np.asarray(a) for a in self._bound_sensitivity(x, z, u))
        C = hx - hz @ np.linalg.solve(gz, gx) if self.model.nz else hx
        var = np.einsum("ij,jk,ik->i", C, covariance, C)
        return np.sqrt(np.maximum(var, 0.0))

    def backoff(self, x: np.ndarray, z: np.ndarray, u_prev: np.ndarray,
                covariance: Any) -> np.ndarray:
        """The back-off ``b_j = q sigma_j`` per bounded output (see
        :attr:`NMPCConfig.backoff_quantile`), capped at half of a two-sided window;
        zeros when ``covariance`` is None or the quantile is None/0. ``ValueError``
        naming the argument when ``covariance`` is not a finite nx x nx matrix."""
        prob, q = self.problem, self.config.backoff_quantile
        nb = len(prob.bounded_outputs)
        if covariance is None or not q or not nb:
            return np.zeros(nb)
        nx = self.model.nx
        P = np.asarray(covariance, dtype=float)
        if P.shape != (nx, nx) or not np.all(np.isfinite(P)):
            raise ValueError(f"covariance must be a finite {nx}x{nx} matrix (the covariance "
                             f"of the estimate of the controller model's differential "
                             f"states), got shape {P.shape}")
        b = float(q) * self.output_sigma(x, z, u_prev, P)
        return np.minimum(b, 0.5 * (prob.y_ub - prob.y_lb))

    def output_bias(self, x: np.ndarray, z: np.ndarray, u_prev: np.ndarray,
                    y_meas: np.ndarray) -> np.ndarray:
        """Measured minus model output of each bounded output (the correction used when
        ``config.output_correction`` is on).

        ``"prediction"``: against the previous solution's prediction for this sample
        (when the previous move was that solution's, not a fallback); otherwise, and
        for ``"state"``: against the model's output at state ``(x, z)`` under ``u_prev``.
        """
        idx = self.problem.bounded_index
        last = self._last
        if (self.config.output_correction == "prediction" and last is not None
                and last is self._last_good and np.all(np.isfinite(last.y_pred[0]))):
            return np.ravel(y_meas)[idx] - last.y_pred[0][idx]
        z = self.model.consistent_algebraic(x, u_prev, z)
        y_model = self.model.outputs_at(x, z, u_prev)
        return np.ravel(y_meas)[idx] - y_model[idx]

    def step(
        self, t: float, x: np.ndarray, z: np.ndarray, u_prev: np.ndarray,
        y_meas: np.ndarray | None = None, covariance: np.ndarray | None = None,
    ) -> ControlMove:
        """Solve at time ``t`` [s] from state estimate ``(x, z)``; ``u_prev`` was applied
        last; ``y_meas`` are the plant's measured outputs (model output order), used by
        ``output_correction``; ``covariance`` is the covariance of the estimate ``x``
        (output feedback), from which the bounds' back-off is computed
        (:attr:`NMPCConfig.backoff_quantile`; none without it)."""
        cfg, prob = self.config, self.problem
        v_set = prob.setpoint_horizon(t)
        b = self.backoff(x, z, u_prev, covariance)
        bias = None
        if cfg.output_correction != "off" and y_meas is not None:
            try:
                bias = self.output_bias(x, z, u_prev, y_meas)
            except RuntimeError:  # consistent initialization failed: no correction
                bias = None
        sol = self.transcription.solve(x, z, u_prev, v_set, warm=self._last_good, y_bias=bias,
                                       **({"backoff": b} if np.any(b) else {}))
        sol.backoff = b
        finite = bool(np.all(np.isfinite(sol.U)))
        if finite:
            below = np.max(prob.u_lb - sol.U, initial=0.0)
            above = np.max(sol.U - prob.u_ub, initial=0.0)
            sol.plan_violation = float(max(below, above, 0.0))
        else:
            sol.plan_violation = float("nan")
        # IPOPT stops itself at the budget (max_wall_time); others are checked after
        sol.deadline_missed = bool(sol.solve_time > cfg.deadline
                                   or "WallTime" in str(sol.status))
        reason = ""
        if sol.deadline_missed:
            reason = (f"deadline missed: solve took {sol.solve_time:.3g} s > "
                      f"{cfg.deadline:.3g} s ({sol.status})")
        elif not sol.success:
            reason = f"solver failed: {sol.status}"
            if np.any(b):
                reason += (" (bounds tightened by the back-off "
                           + ", ".join(f"{n} {v:.3g}" for n, v in
                                       zip(prob.bounded_outputs, b, strict=True)) + ")")
        elif not finite:
            reason = "solver returned a non-finite plan"
        if not reason and self._check is not None:
            # the check counts against the step's budget: skipped (NaN) when the solve
            # has left less than half of it, and a check that overruns it is a miss
            t_check = time.perf_counter()
            nan = {n: float("nan") for n in (*prob.bounded_outputs, *cfg.controlled)}
            if sol.solve_time < 0.5 * cfg.deadline:
                try:
                    sol.prediction_error = self._check.errors(x, z, sol)
                except RuntimeError:  # the check's IDAS run failed: say so, keep the plan
                    sol.prediction_error = nan
            else:
                sol.prediction_error = nan
            step_time = sol.solve_time + time.perf_counter() - t_check
            if step_time > cfg.deadline:
                sol.deadline_missed = True
                reason = (f"deadline missed: solve and prediction check took "
                          f"{step_time:.3g} s > {cfg.deadline:.3g} s")
        if not reason:
            self._last = self._last_good = sol
            self._steps_since_good = 0
            u_cand = sol.U[0]
            fallback = False
        else:
            self._last = sol
            self._steps_since_good += 1
            k = self._steps_since_good
            if self._last_good is not None and k < self._last_good.U.shape[0]:
                u_cand = self._last_good.U[k]
                reason += f"; applied the plan of {k} step(s) ago"
            else:
                u_cand = prob.u_safe
                reason += "; no plan left: applied the safe input"
            fallback = True
        u_cand = np.asarray(u_cand, dtype=float)
        u = np.clip(u_cand, prob.u_lb, prob.u_ub)
        tol = PLAN_BOUND_TOL * prob.u_scale
        clipped = bool(np.any(np.abs(u - u_cand) > tol))
        if clipped and not fallback:
            reason = (f"plan outside the input bounds by {sol.plan_violation:.3g}: "
                      "applied input clipped")
        return ControlMove(u=u, solution=sol, fallback=fallback, reason=reason,
                           clipped=clipped)
