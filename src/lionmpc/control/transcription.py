"""The interface every NMPC transcription implements, and what a solve returns.

A transcription turns one :class:`~lionmpc.control.problem.ResolvedProblem` into a
CasADi NLP once (construction), then solves it cheaply at every sample (``solve``),
warm-started from the shifted previous solution. The receding-horizon loop only
talks to this interface, so the sequential method (``shooting.py``) and the
simultaneous one (``collocation.py``) are interchangeable.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.control.problem import ResolvedProblem
from lionmpc.models.dae import DAEModel


@dataclass
class StepSolution:
    """Result of one NMPC optimization.

    Attributes:
        U: the input plan over the horizon, shape (p, nu) (moves after m held).
        y_pred: predicted model outputs at the p sample points, shape (p, ny).
        success: the NLP solver reported convergence.
        status: the solver's return status (or the exception text).
        iterations: NLP iterations.
        solve_time: wall time of the solver call [s].
        objective: optimal objective value (tracking + move + penalty terms).
        max_slack: largest output-bound relaxation used (0 when all bounds hold in
            the prediction) in the bounded output's units.
        w: the raw decision vector (for warm starts).
        lam_x, lam_g: multipliers (for warm starts).
        prediction_error: largest |transcription prediction - IDAS simulation of the
            same model under the same plan| per bounded/controlled output name over the
            horizon's constraint points, in the output's units (empty when not checked).
        deadline_missed: the solve took longer than ``NMPCConfig.deadline``.
        plan_violation: how far the optimizer's raw plan lies outside the input bounds
            (max over entries, input units; 0 when inside).
    """

    U: np.ndarray
    y_pred: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_time: float
    objective: float
    max_slack: float
    w: np.ndarray | None = None
    lam_x: np.ndarray | None = None
    lam_g: np.ndarray | None = None
    prediction_error: dict[str, float] = field(default_factory=dict)
    deadline_missed: bool = False
    plan_violation: float = 0.0


class Transcription(ABC):
    """Base class: builds the NLP in ``__init__``; ``solve`` does numbers only."""

    #: decision-vector slice holding the scaled free moves, set by subclasses
    _u_slice: slice
    _slack_slice: slice

    def __init__(self, model: DAEModel, problem: ResolvedProblem) -> None:
        self.model = model
        self.problem = problem
        self.config = problem.config

    # -- construction helpers shared by the transcriptions --------------------------------
    def _nlp_options(self) -> dict[str, Any]:
        cfg = self.config
        if cfg.solver == "ipopt":
            opts: dict[str, Any] = {
                "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": cfg.max_iter, "ipopt.tol": cfg.tol,
                "ipopt.acceptable_tol": 1e-6, "error_on_fail": False,
                "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-3,
                "ipopt.warm_start_bound_push": 1e-8, "ipopt.warm_start_mult_bound_push": 1e-8,
            }
        else:
            opts = {
                "qpsol": "qrqp", "qpsol_options": {"print_iter": False, "print_header": False,
                                                   "error_on_fail": False},
                "print_header": False, "print_iteration": False, "print_status": False,
                "print_time": False, "max_iter": cfg.max_iter, "tol_pr": cfg.tol,
                "tol_du": cfg.tol, "error_on_fail": False,
            }
        opts.update(self._default_solver_options())
        opts.update(cfg.solver_options)
        return opts

    def _default_solver_options(self) -> dict[str, Any]:
        return {}

    def _slack_terms(self, n_bounded: int) -> tuple[ca.MX, ca.MX]:
        """(slack vector, L1 penalty) for soft output bounds; empty when hard."""
        if self.config.soft_constraints and n_bounded:
            s = ca.MX.sym("s", n_bounded)
            return s, self.config.soft_penalty * ca.sum1(s)
        return ca.MX(0, 1), ca.MX(0)

    def _bound_rows(
        self, y: Any, s: Any, bias: Any
    ) -> tuple[list[Any], list[float], list[float]]:
        """Constraint rows ``y_LB <= y_j + bias_j (+/- s_j) <= y_UB`` (bounded outputs).

        ``bias`` is the output-correction parameter (zero unless
        ``NMPCConfig.output_correction`` is on).
        """
        prob = self.problem
        rows, lbg, ubg = [], [], []
        for j, idx in enumerate(prob.bounded_index):
            yj = y[int(idx)] + bias[j]
            sj = s[j] if s.numel() else 0
            if np.isfinite(prob.y_ub[j]):
                rows.append(yj - sj)
                lbg.append(-np.inf)
                ubg.append(prob.y_ub[j])
            if np.isfinite(prob.y_lb[j]):
                rows.append(yj + sj)
                lbg.append(prob.y_lb[j])
                ubg.append(np.inf)
        return rows, lbg, ubg

    def _move_cost(self, U: Any, u_prev: Any) -> Any:
        """``sum_i (U_i - U_{i-1})^T R (U_i - U_{i-1})`` for SX or MX moves ``U`` (nu, m)."""
        R = self.problem.R
        J: Any = 0
        if not np.any(R):
            return J
        prev = u_prev
        for i in range(self.config.m):
            du = U[:, i] - prev
            J += ca.mtimes([du.T, ca.DM(R), du])
            prev = U[:, i]
        return J

    def _tracking_cost(self, y: Any, v_set: Any) -> Any:
        """``(v - v_set)^T Q (v - v_set)`` for the controlled entries of outputs ``y``."""
        e = y[[int(i) for i in self.problem.controlled_index]] - v_set
        return ca.mtimes([e.T, ca.DM(self.problem.Q), e])

    def _run_solver(
        self, solver: ca.Function, args: dict[str, Any]
    ) -> tuple[dict[str, Any] | None, dict[str, Any], float, str | None]:
        t0 = time.perf_counter()
        try:
            sol = solver(**args)
            err = None
        except RuntimeError as exc:  # e.g. IDAS failure inside a function evaluation
            sol, err = None, str(exc).strip().splitlines()[-1][:200]
        elapsed = time.perf_counter() - t0
        return sol, solver.stats(), elapsed, err

    # -- the interface ------------------------------------------------------------------
    @abstractmethod
    def solve(
        self, x0: np.ndarray, z0: np.ndarray, u_prev: np.ndarray, v_set: np.ndarray,
        warm: StepSolution | None = None, y_bias: np.ndarray | None = None,
    ) -> StepSolution:
        """Solve the NMPC problem from state ``(x0, z0)``.

        Args:
            x0, z0: current differential and algebraic states (z0 may be a guess).
            u_prev: the input applied over the previous interval (for the move cost).
            v_set: setpoints at the p sample points of the horizon, shape (p, n_v).
            warm: the previous step's solution; its shifted plan is the initial guess.
            y_bias: correction added to each bounded output's prediction (plant minus
                model output at the current state), shape (n_bounded,); default 0.
        """

    def _bias(self, y_bias: np.ndarray | None) -> np.ndarray:
        n = len(self.problem.bounded_outputs)
        return np.zeros(n) if y_bias is None else np.ravel(np.asarray(y_bias, dtype=float))

    def predict(self, x0: np.ndarray, z0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Model outputs at the p sample points for an input plan ``U`` (p, nu)."""
        from lionmpc.models.simulator import make_integrator

        F = make_integrator(self.model, self.config.dt, self.config.integrator)
        x, z = np.ravel(x0), np.ravel(z0)
        ys = []
        for u in np.atleast_2d(U):
            res = F(x0=x, z0=z, p=u)
            x, z = np.asarray(res["xf"]).ravel(), np.asarray(res["zf"]).ravel()
            ys.append(np.asarray(self.model.output_function(x, z, u)).ravel())
        return np.array(ys)


def expand_plan(U_free: np.ndarray, p: int) -> np.ndarray:
    """(m, nu) free moves -> (p, nu) plan with moves after m held."""
    U_free = np.atleast_2d(U_free)
    idx = np.minimum(np.arange(p), U_free.shape[0] - 1)
    return U_free[idx]
