"""The interface every NMPC transcription implements, and what a solve returns.

A transcription turns one :class:`~lionmpc.control.problem.ResolvedProblem` into a
CasADi NLP once (construction), then solves it cheaply at every sample (``solve``),
warm-started from the shifted previous solution. The receding-horizon loop only
talks to this interface, so the sequential method (``shooting.py``) and the
simultaneous one (``collocation.py``) are interchangeable.

Back-off [decision]: every transcription registers which rows of its constraint vector
``g`` are output bounds (:attr:`Transcription.bound_rows`: row, bounded output, side,
constraint point) with :meth:`Transcription._set_constraints`, and builds the solver's
``lbg``/``ubg`` at solve time with :meth:`Transcription.constraint_bounds`, so a bound
tightened by ``backoff`` (``[y_LB + b, y_UB - b]``) needs no NLP rebuild and every
transcription (shooting, collocation, an SQP) tightens the same rows the same way.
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
        iterations: NLP iterations (-1 when the solver does not report them: the compiled
            solver of ``jit`` with collocation, :mod:`lionmpc.control.compiled`).
        solve_time: wall time of the solver call [s].
        objective: optimal objective value (tracking + move + penalty terms).
        max_slack: largest output-bound relaxation used (0 when all bounds hold in
            the prediction) in the bounded output's units.
        w: the raw decision vector (for warm starts).
        lam_x, lam_g: multipliers (for warm starts).
        t_con, y_con: the constraint points' times after the sample [s] and the
            transcription's predicted outputs there, shapes (n_con,), (n_con, ny) (see
            :meth:`~lionmpc.control.problem.ResolvedProblem.constraint_points`).
        prediction_error: largest |transcription prediction - IDAS simulation of the
            same model under the same plan| per bounded/controlled output name over the
            horizon's constraint points, in the output's units (empty when not checked).
        deadline_missed: the solve took longer than ``NMPCConfig.deadline``.
        backoff: the back-off the bounds were tightened by, per bounded output (output
            units, shape (n_bounded,); zeros when none), set by the controller.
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
    t_con: np.ndarray | None = None
    y_con: np.ndarray | None = None
    prediction_error: dict[str, float] = field(default_factory=dict)
    deadline_missed: bool = False
    plan_violation: float = 0.0
    backoff: np.ndarray | None = None


@dataclass(frozen=True)
class BoundRows:
    """Which rows of a transcription's constraint vector ``g`` are output bounds.

    Attributes:
        index: row of ``g`` (int, shape (n_rows,)).
        output: index into ``ResolvedProblem.bounded_outputs`` of the row's output.
        side: +1 for an upper-bound row (``y (- s) <= y_UB``), -1 for a lower-bound row
            (``y (+ s) >= y_LB``).
        point: ``(interval i, point j)`` of the row's constraint point (see
            :meth:`~lionmpc.control.problem.ResolvedProblem.constraint_points`).
    """

    index: np.ndarray
    output: np.ndarray
    side: np.ndarray
    point: tuple[tuple[int, int], ...]

    @classmethod
    def from_keys(cls, first_row: int, keys: list[tuple]) -> BoundRows:
        """Rows ``first_row, first_row + 1, ...`` with the keys ``(i, j, output, side)``
        that :meth:`Transcription._bound_items` gives them."""
        return cls(index=first_row + np.arange(len(keys), dtype=int),
                   output=np.array([int(k[2]) for k in keys], dtype=int),
                   side=np.array([1 if k[3] == "ub" else -1 for k in keys], dtype=int),
                   point=tuple((int(k[0]), int(k[1])) for k in keys))


class Transcription(ABC):
    """Base class: builds the NLP in ``__init__``; ``solve`` does numbers only."""

    #: decision-vector slice holding the scaled free moves, set by subclasses
    _u_slice: slice
    _slack_slice: slice
    #: the untightened constraint bounds, set by :meth:`_set_constraints`
    _lbg: np.ndarray
    _ubg: np.ndarray
    #: the output-bound rows of ``g``, set by :meth:`_set_constraints`
    bound_rows: BoundRows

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
                "ipopt.max_wall_time": float(cfg.deadline),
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

    def _bound_items(self, y: Any, bias: Any, key: tuple) -> list[tuple[Any, float, float,
                                                                        tuple]]:
        """Constraint rows ``y_LB <= y_j + bias_j <= y_UB`` of one constraint point as
        ``(expression, lower, upper, key)``: one row per bounded output and finite side.

        ``bias`` is the output-correction parameter (zero unless
        ``NMPCConfig.output_correction`` is on); ``key`` = (interval, point) names the
        point (used to shift multipliers for warm starts).
        """
        prob = self.problem
        items = []
        for j, idx in enumerate(prob.bounded_index):
            yj = y[int(idx)] + bias[j]
            if np.isfinite(prob.y_ub[j]):
                items.append((yj, -np.inf, float(prob.y_ub[j]), (*key, j, "ub")))
            if np.isfinite(prob.y_lb[j]):
                items.append((yj, float(prob.y_lb[j]), np.inf, (*key, j, "lb")))
        return items

    def _soft_rows(self, items: list, sym: type) -> tuple[Any, Any, list, list, list, list]:
        """Turn bound items into NLP rows, with one slack per row when soft (exact L1).

        Returns ``(s, penalty, rows, lbg, ubg, keys)``: ``s`` the slack symbols (>= 0,
        one per row; empty when hard), ``penalty = soft_penalty * sum(s)``; an upper
        bound row reads ``y - s_r <= y_UB``, a lower one ``y + s_r >= y_LB``.
        """
        cfg = self.config
        soft = cfg.soft_constraints and bool(items)
        s = sym.sym("s", len(items)) if soft else sym(0, 1)
        rows, lbg, ubg, keys = [], [], [], []
        for r, (expr, lo, hi, key) in enumerate(items):
            if soft:
                expr = expr - s[r] if np.isfinite(hi) else expr + s[r]
            rows.append(expr)
            lbg.append(lo)
            ubg.append(hi)
            keys.append(key)
        penalty = cfg.soft_penalty * ca.sum1(s) if soft else sym(0)
        return s, penalty, rows, lbg, ubg, keys

    def _set_constraints(self, lbg: list[float], ubg: list[float], first_bound_row: int,
                         bound_keys: list[tuple]) -> None:
        """Store the NLP's untightened ``lbg``/``ubg`` and which rows are output bounds:
        the ``len(bound_keys)`` rows from ``first_bound_row`` on, with the keys that
        :meth:`_soft_rows` returned (every transcription calls this once it has built
        ``g``; :meth:`constraint_bounds` then tightens those rows)."""
        self._lbg, self._ubg = np.array(lbg, dtype=float), np.array(ubg, dtype=float)
        rows = BoundRows.from_keys(first_bound_row, bound_keys)
        if rows.index.size and rows.index[-1] >= self._lbg.size:
            raise ValueError(f"bound rows up to {rows.index[-1]} beyond the {self._lbg.size} "
                             "constraint rows")
        self.bound_rows = rows

    def check_backoff(self, backoff: Any) -> np.ndarray:
        """``backoff`` as a float array of shape (n_bounded,): finite and >= 0 (``None``:
        zeros), no larger than half of each two-sided window (the tightened interval
        ``[y_LB + b, y_UB - b]`` must not be empty). ``ValueError`` naming the output
        otherwise."""
        prob = self.problem
        n = len(prob.bounded_outputs)
        if backoff is None:
            return np.zeros(n)
        b = np.ravel(np.asarray(backoff, dtype=float))
        if b.shape != (n,):
            raise ValueError(f"backoff must have one entry per bounded output "
                             f"{list(prob.bounded_outputs)} (shape ({n},)), got shape "
                             f"{np.shape(backoff)}")
        for j, name in enumerate(prob.bounded_outputs):
            if not (np.isfinite(b[j]) and b[j] >= 0):
                raise ValueError(f"backoff of {name!r} must be finite and >= 0, got {b[j]!r}")
            half = 0.5 * (prob.y_ub[j] - prob.y_lb[j])
            if b[j] > half:
                raise ValueError(
                    f"backoff of {name!r} ({b[j]:.6g}) exceeds half its window "
                    f"[{prob.y_lb[j]:.6g}, {prob.y_ub[j]:.6g}]: the tightened bound would be "
                    "empty")
        return b

    def constraint_bounds(self, backoff: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """The solver's ``(lbg, ubg)`` with each output-bound row tightened by its
        output's back-off: upper rows get ``y_UB - b``, lower rows ``y_LB + b`` (copies;
        the stored bounds are unchanged, so ``backoff=None`` or zeros give them bit for
        bit). Soft rows stay soft: the slack relaxes the tightened bound."""
        b = self.check_backoff(backoff)
        if not np.any(b):
            return self._lbg, self._ubg
        lbg, ubg = self._lbg.copy(), self._ubg.copy()
        rows = self.bound_rows
        upper = rows.side > 0
        ubg[rows.index[upper]] -= b[rows.output[upper]]
        lbg[rows.index[~upper]] += b[rows.output[~upper]]
        return lbg, ubg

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
        try:  # stats() itself raises when the solver failed before its first iteration
            stats = dict(solver.stats())
        except RuntimeError:
            stats = {}
        return sol, stats, elapsed, err

    # -- warm starts of the multipliers ---------------------------------------------------
    @staticmethod
    def _shift_map(keys: list[tuple]) -> np.ndarray:
        """Index map for shifting per-interval quantities by one interval: entry r is the
        index of the row with key ``(i + 1, *rest)`` for row r's key ``(i, *rest)``, or
        the row itself when there is none (the last interval repeats); -1 for rows
        without an interval key (set to zero)."""
        where = {k: r for r, k in enumerate(keys)}
        out = np.arange(len(keys))
        for r, k in enumerate(keys):
            if k is None:
                out[r] = -1
                continue
            nxt = (k[0] + 1, *k[1:])
            out[r] = where.get(nxt, r)
        return out

    @staticmethod
    def _apply_shift(values: np.ndarray | None, index: np.ndarray) -> np.ndarray | None:
        if values is None or values.size != index.size:
            return None
        out = values[np.maximum(index, 0)].copy()
        out[index < 0] = 0.0
        return out

    def _dual_guess(self, warm: StepSolution | None, args: dict[str, Any]) -> None:
        """Add the shifted multipliers of ``warm`` to the solver arguments ``args``."""
        if warm is None or not self.config.warm_start_duals:
            return
        lam_x = self._apply_shift(warm.lam_x, self._x_shift)
        lam_g = self._apply_shift(warm.lam_g, self._g_shift)
        if lam_x is not None and lam_g is not None:
            args["lam_x0"] = lam_x
            args["lam_g0"] = lam_g

    # -- the interface ------------------------------------------------------------------
    @abstractmethod
    def solve(
        self, x0: np.ndarray, z0: np.ndarray, u_prev: np.ndarray, v_set: np.ndarray,
        warm: StepSolution | None = None, y_bias: np.ndarray | None = None,
        backoff: np.ndarray | None = None,
    ) -> StepSolution:
        """Solve the NMPC problem from state ``(x0, z0)``.

        Args:
            x0, z0: current differential and algebraic states (z0 may be a guess).
            u_prev: the input applied over the previous interval (for the move cost).
            v_set: setpoints at the p sample points of the horizon, shape (p, n_v).
            warm: the previous step's solution; its shifted plan is the initial guess.
            y_bias: correction added to each bounded output's prediction (plant minus
                model output at the current state), shape (n_bounded,); default 0.
            backoff: tightening of each bounded output's bounds to ``[y_LB + b,
                y_UB - b]``, shape (n_bounded,), >= 0; default 0 (the bounds as
                configured). Applied with :meth:`constraint_bounds` (no rebuild).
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
            ys.append(self.model.outputs_at(x, z, u))
        return np.array(ys)


def expand_plan(U_free: np.ndarray, p: int) -> np.ndarray:
    """(m, nu) free moves -> (p, nu) plan with moves after m held."""
    U_free = np.atleast_2d(U_free)
    idx = np.minimum(np.arange(p), U_free.shape[0] - 1)
    return U_free[idx]
