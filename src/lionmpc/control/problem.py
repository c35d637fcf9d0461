"""The NMPC problem statement (paper Formulation II, Table I).

At each sampling instant t_k the controller solves, over ``p`` intervals of length
``dt`` with ``m <= p`` free moves (moves beyond ``m`` are held)::

    min_U  sum_{i=1..p} (v_i - v_set,i)^T Q (v_i - v_set,i)
         + sum_{i=1..m} (U_i - U_{i-1})^T R (U_i - U_{i-1})
    s.t.   DAE over each interval with input U_i,  U_j = U_m for j > m,
           u_LB <= U_i <= u_UB,   y_LB <= y(t_k + i dt) <= y_UB  (named outputs)

``v`` are named outputs of the model (the controlled variables) and ``v_set`` may be
constant, an array on the sample grid, or a function of time (servo problem).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lionmpc.models.dae import DAEModel
from lionmpc.models.simulator import DT_RANGE, SUBSTEPS_RANGE, IntegratorOptions

Setpoint = float | Sequence[float] | np.ndarray | Callable[[float], Any]


class ConfigurationError(ValueError):
    """An NMPC configuration is inconsistent or out of range."""


def _as_matrix(name: str, value: Any, n: int) -> np.ndarray:
    """Scalar -> s*I, vector -> diag, matrix -> itself; must be symmetric PSD, n x n."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        a = float(a) * np.eye(n)
    elif a.ndim == 1:
        if a.size != n:
            raise ConfigurationError(f"{name} has {a.size} entries, expected {n}")
        a = np.diag(a)
    if a.shape != (n, n):
        raise ConfigurationError(f"{name} must be a scalar, a vector of {n} or a {n}x{n} matrix,"
                                 f" got shape {a.shape}")
    if not np.all(np.isfinite(a)) or not np.allclose(a, a.T):
        raise ConfigurationError(f"{name} must be finite and symmetric")
    if np.min(np.linalg.eigvalsh(a)) < -1e-12:
        raise ConfigurationError(f"{name} must be positive semi-definite")
    return a


def _as_bounds(name: str, value: Any, n: int) -> tuple[np.ndarray, np.ndarray]:
    lb, ub = value
    lb = np.broadcast_to(np.asarray(lb, dtype=float), (n,)).copy()
    ub = np.broadcast_to(np.asarray(ub, dtype=float), (n,)).copy()
    if np.any(np.isnan(lb)) or np.any(np.isnan(ub)):
        raise ConfigurationError(f"{name} must not contain NaN")
    if np.any(lb > ub):
        raise ConfigurationError(f"{name}: lower bound {lb.tolist()} above upper bound "
                                 f"{ub.tolist()}")
    return lb, ub


@dataclass(frozen=True)
class NMPCConfig:
    """Configuration of a nonlinear MPC (validated and immutable).

    Attributes:
        p: prediction horizon, in sampling intervals (>= 1).
        m: control horizon, free moves (1 <= m <= p); moves m+1..p repeat move m.
        dt: sampling time [s] (> 0).
        controlled: name(s) of the model outputs tracked in the objective (``v``).
        setpoint: ``v_set``: a constant (scalar or one value per controlled variable),
            an array on the sample grid (``setpoint[k]`` is the target at ``t = k dt``;
            shape (N,) or (N, n_v); held after its end), or a function ``t [s] -> value``.
        Q: tracking weight: scalar, vector (diagonal) or n_v x n_v matrix.
        R: move-suppression weight on ``U_i - U_{i-1}``: scalar, vector or nu x nu matrix.
        u_bounds: ``(u_LB, u_UB)``, scalars or one value per input, in the input's units.
        output_bounds: ``{output name: (lower, upper)}`` enforced at the constraint
            points of the horizon (use ``-inf``/``inf`` for one-sided bounds).
        constraint_substeps: ``n``, the constraint points per interval, the same in
            every transcription. In interval i (input ``U_i``, from ``t_k + i dt``) the
            output bounds hold at ``t_k + i dt + j dt / n`` for j = 1..n (j = n is the
            sample point; n = 1 is the paper's choice) and, where the input may change
            (i < m), also at j = 0 *just after* the input change (the right limit: the
            algebraic states, and with them V and eta_plating, jump with the current).
            The collocation transcription needs ``collocation_elements`` to be a
            multiple of n (the points are element ends).
        soft_constraints: relax output bounds with slacks and an exact L1 penalty, so a
            plant state already past a bound (model-plant mismatch) gives a solvable
            problem instead of an infeasible one. With hard constraints such a step fails
            and the fallback input is used.
        soft_penalty: weight of the exact L1 penalty: one slack ``s_r >= 0`` per
            constraint row (per point, output and side), the cost adds
            ``soft_penalty * sum_r s_r`` (per unit of the output). It is exact (the soft
            problem has the hard problem's solution whenever that is feasible) when it
            exceeds the constraints' multipliers; a point that needs slack does not
            relax any other point.
        transcription: ``"shooting"`` (sequential; the paper's method),
            ``"collocation"`` (simultaneous; direct collocation, the paper's future work)
            or ``"sqp"`` (the collocation's discretization per interval, its unknowns
            eliminated by Newton's method; multiple shooting, condensed Gauss-Newton SQP
            with a dense qpOASES QP, IPOPT collocation as the fallback:
            :mod:`lionmpc.control.sqp`). With ``"sqp"``, ``max_iter`` and ``tol`` are the
            SQP's (converged: scaled input step and defects <= ``100 tol``).
        rti: real-time iterations (``transcription="sqp"`` only): one SQP iteration per
            sample from the shifted previous solution instead of a converged solve; the
            linearization is prepared after the previous feedback and the feedback is the
            QP alone (``StepSolution.solve_time`` is that delay). Opt-in: its deviation
            from the converged optimum is stated in :mod:`lionmpc.control.sqp`.
        jit: compile the transcription's CasADi Functions to machine code through the
            disk cache :class:`lionmpc.codegen.FunctionCache`. One meaning: only the speed
            changes; the results are those of ``jit=False`` to round-off, and a compiled
            solve that fails is redone uncompiled. Without a C compiler the Functions run
            uncompiled (slower; the reason is logged). Also the prediction check's IDAS
            (``prediction_check``: its residual and Jacobian, ``IntegratorOptions(jit=
            True)``). With ``transcription="sqp"``: the SQP's Functions, on P2D cells
            with the intervals by simplified Newton (the first build compiles for about
            a minute per configuration; later runs load the cached libraries, about
            0.1 s each; measured gain in :mod:`lionmpc.control.sqp`). With
            ``transcription="collocation"`` and ``solver="sqpmethod"``: the whole solver
            (``sqpmethod`` with ``qrqp``, the predictions and the KKT residuals) as one
            compiled Function called once per step; generated code reports no success
            flag, so a compiled solution is accepted when it passes sqpmethod's own
            convergence test recomputed (KKT residuals <= ``tol``, everything finite),
            otherwise the step is solved again by the uncompiled solver, whose success
            flag decides as with ``jit=False`` (:mod:`lionmpc.control.compiled`, measured
            there). Other combinations raise: IPOPT cannot be generated as C, nor can the
            IDAS inside single shooting (its residual and Jacobian Functions can:
            ``integrator=IntegratorOptions(jit=True)``).
        solver: NLP solver: ``"ipopt"`` (default) or ``"sqpmethod"`` (CasADi's SQP; with
            qpOASES subproblems in single shooting). IPOPT is the default of both
            transcriptions because it is the robust one on the P2D: in single shooting
            it backs off from trial points where IDAS fails, where sqpmethod gives up
            (11 of 43 failed steps at 8C with m = p = 4, and a few
            ``Search_Direction_Becomes_Too_Small`` near the end of a 3C charge).
            sqpmethod is about 2x faster on the thin film
            (``benchmarks/bench_thinfilm.py``), whose study opts into it.
        integrator: integrator used in the prediction model of the shooting method.
        max_iter: iteration limit of the NLP solver.
        tol: NLP convergence tolerance.
        collocation_degree: Radau collocation degree per interval (collocation only).
        collocation_elements: finite elements per interval (collocation only). The
            default, one element of degree 4, predicts the P2D cell's voltage and
            plating overpotential within 0.18 mV of IDAS at the constraint points after
            any current step up to 8C (degree 2: 11 mV; degree 5: 0.06 mV at 1.25x the
            step time; tests/control/test_p2d_prediction_accuracy.py).
        warm_start: initial guess of the collocation states at each sample:
            ``"simulate"`` (simulate the shifted plan from the measured state; robust)
            or ``"shift"`` (shift the previous solution by one interval; cheaper).
        warm_start_duals: also pass the previous solution's multipliers, shifted by one
            interval like the primal guess, to the solver (``lam_x0``, ``lam_g0``).
        deadline: wall-time budget of one NMPC step [s]; ``None`` (default): the sampling
            time ``dt``. A solve that takes longer is not applied: the fallback input is
            (the last good plan shifted, then ``safe_input``) and the step is marked.
            IPOPT is also told the budget (``max_wall_time``); CasADi's sqpmethod has no
            time limit, so there it is checked after the solve.
        safe_input: the input applied when no usable plan is left (failed solves or
            missed deadlines beyond the last plan); ``None`` (default): the input inside
            ``u_bounds`` nearest to zero (no current).
        prediction_check: after each solve, re-simulate the chosen plan with IDAS at
            tight tolerances (``controller.CHECK_INTEGRATOR``, 1e-8) on the same model
            and report the largest difference to the transcription's prediction, per
            bounded output at the constraint points and per controlled output at the
            sample points (``StepSolution.prediction_error``): ``"first"`` (default:
            the first interval, the one the plant receives before the next solve; about
            5 % of a P2D step), ``"horizon"`` (all p intervals; 15-30 %) or ``"off"``.
        output_correction: offset-free constraint handling: the bounded outputs'
            predictions are shifted over the whole horizon by a measured mismatch (a
            constant output-disturbance model), so model-plant mismatch does not make the
            plant overshoot a bound the model respects. ``"off"``; ``"state"``: measured
            plant output minus the model's output at the estimated state; ``"prediction"``:
            measured output minus the one-step-ahead prediction made at the previous
            sample (captures dynamic mismatch; ``"state"`` is used at the first sample
            and after a fallback). Needs the measured outputs (``run_closed_loop`` passes
            them).
        backoff_quantile: ``q``, the one-sided standard-normal quantile of the back-off
            from the estimator's uncertainty (output feedback). When
            :meth:`~lionmpc.control.controller.NMPC.step` is given the estimate's
            covariance ``P`` (``run_closed_loop`` passes ``estimator.covariance``), every
            bounded output j has its bounds tightened to ``[y_LB + b_j, y_UB - b_j]``
            with ``b_j = q sigma_j``, ``sigma_j = sqrt(c_j P c_j^T)`` [output units] and
            ``c_j`` the total derivative of output j with respect to the differential
            state at the estimate under the last applied input (algebraic states
            eliminated: ``h_x - h_z g_z^-1 g_x``); ``b_j`` is capped at half a two-sided
            window and recorded per step (``StepSolution.backoff``). The default 1.645
            (5 % one-sided exceedance if the estimation error were normal with covariance
            ``P``) [decision, measured]: on the P2D output-feedback loop (paper plant,
            paper-controller model, EKF on V with 2 mV noise, 3C charges) the model's V
            at the estimate exceeded the plant's by more than 1.645 sigma_V at 1 % of the
            samples (95th percentile of error / sigma_V: 1.02-1.06); the plating
            overpotential's error was 5-20x its sigma (``P`` does not know the
            model-plant mismatch) but on the safe side, so a smaller q is not justified
            by these data. The cost there: 2.3-2.5 mV less V headroom, +0.44 % time to
            95 % SOC (tests/control/test_backoff.py). Without a covariance (state
            feedback) there is no back-off, bit for bit, and ``None`` or 0 switches it
            off. ``P`` is not propagated along the horizon [decision]: only the first
            interval is applied before the next measurement update, while the open-loop
            ``A P A^T + Q_w`` of the EKF grows sigma_V 1.3-1.4x in one interval (1.8-3.6x at
            the horizon's end, p = 4), which would tighten the later points for
            uncertainty the loop never sees.
            Parameter uncertainty [decision]: with an estimator that also estimates
            model parameters or biases (``lionmpc.estimation.augment``, e.g.
            ``bias="parameters"``), ``P`` is the physical-state block of the augmented
            covariance, the marginal covariance of ``x`` (its uncertainty due to the
            uncertain parameters included through the cross-covariance). The parameter
            block itself is not propagated: the controller's model runs with its own
            nominal parameters, so its outputs have no derivative with respect to the
            estimated ones (no ``c_j`` to apply it to).
        cost_scale: the NLP solver minimizes ``cost_scale * J`` (reported objectives are
            unscaled). Choose it so that the scaled cost is O(1)-O(100): e.g. 1e-4 for
            SOC tracking in % (J ~ 1e4), which the SQP's absolute tolerances need.
        u_scale: typical magnitude of each input, used to scale the decision variables.
        solver_options: extra options passed to ``casadi.nlpsol``.
    """

    p: int
    m: int
    dt: float
    controlled: str | Sequence[str]
    setpoint: Setpoint
    Q: Any = 1.0
    R: Any = 0.0
    u_bounds: tuple[Any, Any] = (-math.inf, math.inf)
    output_bounds: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    constraint_substeps: int = 1
    soft_constraints: bool = True
    soft_penalty: float = 1e4
    transcription: str = "shooting"
    rti: bool = False
    jit: bool = False
    solver: str = "ipopt"
    integrator: IntegratorOptions = field(default_factory=IntegratorOptions)
    max_iter: int = 100
    tol: float = 1e-8
    collocation_degree: int = 4
    collocation_elements: int = 1
    warm_start: str = "simulate"
    warm_start_duals: bool = True
    deadline: float | None = None
    safe_input: Any = None
    prediction_check: str = "first"
    output_correction: str = "off"
    backoff_quantile: float | None = 1.645
    cost_scale: float = 1.0
    u_scale: Any = 1.0
    solver_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.p, int | np.integer) or self.p < 1:
            raise ConfigurationError(f"p (prediction horizon) must be an integer >= 1, got "
                                     f"{self.p!r}")
        if not isinstance(self.m, int | np.integer) or not 1 <= self.m <= self.p:
            raise ConfigurationError(f"m (control horizon) must be an integer in [1, p={self.p}]"
                                     f", got {self.m!r}")
        if not (isinstance(self.dt, int | float) and math.isfinite(self.dt) and self.dt > 0):
            raise ConfigurationError(f"dt (sampling time) must be > 0 s, got {self.dt!r}")
        if not DT_RANGE[0] <= self.dt <= DT_RANGE[1]:  # the plant's and the check's range
            raise ConfigurationError(f"dt (sampling time) must be in [{DT_RANGE[0]:g}, "
                                     f"{DT_RANGE[1]:g}] s, got {self.dt!r}")
        if isinstance(self.controlled, str):
            object.__setattr__(self, "controlled", (self.controlled,))
        else:
            object.__setattr__(self, "controlled", tuple(self.controlled))
        if not self.controlled:
            raise ConfigurationError("controlled must name at least one model output")
        if (not isinstance(self.constraint_substeps, int | np.integer)
                or not SUBSTEPS_RANGE[0] <= self.constraint_substeps <= SUBSTEPS_RANGE[1]):
            raise ConfigurationError("constraint_substeps must be an integer in "
                                     f"[{SUBSTEPS_RANGE[0]}, {SUBSTEPS_RANGE[1]}], got "
                                     f"{self.constraint_substeps!r}")
        if self.transcription not in ("shooting", "collocation", "sqp"):
            raise ConfigurationError("transcription must be 'shooting' or 'collocation' or "
                                     f"'sqp', got {self.transcription!r}")
        if not isinstance(self.rti, bool | np.bool_):
            raise ConfigurationError(f"rti must be True or False, got {self.rti!r}")
        if self.rti and self.transcription != "sqp":
            raise ConfigurationError("rti (real-time iterations) needs transcription='sqp', "
                                     f"got transcription={self.transcription!r}")
        if not isinstance(self.jit, bool | np.bool_):
            raise ConfigurationError(f"jit must be True or False, got {self.jit!r}")
        if self.jit and not (self.transcription == "sqp" or (
                self.transcription == "collocation" and self.solver == "sqpmethod")):
            raise ConfigurationError(
                "jit (compiled Functions) needs transcription='sqp', or "
                "transcription='collocation' with solver='sqpmethod' (the whole solver "
                f"compiled); got transcription={self.transcription!r}, solver={self.solver!r}"
                + ("; single shooting solves through IDAS, which cannot be generated as "
                   "C: to compile IDAS's residual and Jacobian Functions use "
                   "integrator=IntegratorOptions(jit=True) with jit=False"
                   if self.transcription == "shooting" else
                   "; IPOPT cannot be generated as C: use solver='sqpmethod'"
                   if self.solver == "ipopt" else ""))
        if self.solver not in ("ipopt", "sqpmethod"):
            raise ConfigurationError(f"solver must be 'ipopt' or 'sqpmethod', got "
                                     f"{self.solver!r}")
        if self.deadline is None:
            object.__setattr__(self, "deadline", float(self.dt))
        if not (isinstance(self.deadline, int | float) and math.isfinite(self.deadline)
                and self.deadline > 0):
            raise ConfigurationError(f"deadline must be > 0 s (or None for dt), got "
                                     f"{self.deadline!r}")
        if self.backoff_quantile is not None and (
                isinstance(self.backoff_quantile, bool)
                or not isinstance(self.backoff_quantile, int | float)
                or not (math.isfinite(self.backoff_quantile) and self.backoff_quantile >= 0)):
            raise ConfigurationError("backoff_quantile must be None or a finite number >= 0 "
                                     f"(a standard-normal quantile), got "
                                     f"{self.backoff_quantile!r}")
        if not (math.isfinite(self.cost_scale) and self.cost_scale > 0):
            raise ConfigurationError(f"cost_scale must be > 0, got {self.cost_scale!r}")
        if not (math.isfinite(self.soft_penalty) and self.soft_penalty > 0):
            raise ConfigurationError(f"soft_penalty must be > 0 and finite, got "
                                     f"{self.soft_penalty!r}")
        if not isinstance(self.max_iter, int | np.integer) or self.max_iter < 1:
            raise ConfigurationError(f"max_iter must be an integer >= 1, got {self.max_iter!r}")
        if not (math.isfinite(self.tol) and self.tol > 0):
            raise ConfigurationError(f"tol must be > 0, got {self.tol!r}")
        if self.prediction_check not in ("off", "first", "horizon"):
            raise ConfigurationError("prediction_check must be 'off', 'first' or 'horizon', "
                                     f"got {self.prediction_check!r}")
        if self.output_correction not in ("off", "state", "prediction"):
            raise ConfigurationError("output_correction must be 'off', 'state' or "
                                     f"'prediction', got {self.output_correction!r}")
        if self.warm_start not in ("simulate", "shift"):
            raise ConfigurationError("warm_start must be 'simulate' or 'shift', got "
                                     f"{self.warm_start!r}")
        if self.collocation_degree < 1 or self.collocation_elements < 1:
            raise ConfigurationError("collocation_degree and collocation_elements must be >= 1")
        if (self.transcription in ("collocation", "sqp")
                and self.collocation_elements % self.constraint_substeps):
            raise ConfigurationError(
                f"collocation_elements ({self.collocation_elements}) must be a multiple of "
                f"constraint_substeps ({self.constraint_substeps}): the constraint points "
                "are element ends")
        for name, b in self.output_bounds.items():
            _as_bounds(f"output_bounds[{name!r}]", b, 1)
        if self.safe_input is not None and not np.all(np.isfinite(
                np.asarray(self.safe_input, dtype=float))):
            raise ConfigurationError(f"safe_input must be finite, got {self.safe_input!r}")
        if not callable(self.setpoint):
            sp = np.asarray(self.setpoint, dtype=float)
            if not np.all(np.isfinite(sp)):
                raise ConfigurationError("setpoint must be finite")

    @property
    def n_v(self) -> int:
        """Number of controlled variables."""
        return len(self.controlled)

    def resolve(self, model: DAEModel) -> ResolvedProblem:
        """Check the configuration against a model and return the numeric problem data."""
        for name in (*self.controlled, *self.output_bounds):
            try:
                model.output_index(name)
            except KeyError as err:
                raise ConfigurationError(err.args[0]) from None
        u_lb, u_ub = _as_bounds("u_bounds", self.u_bounds, model.nu)
        names = tuple(self.output_bounds)
        y_lb = np.array([float(self.output_bounds[n][0]) for n in names])
        y_ub = np.array([float(self.output_bounds[n][1]) for n in names])
        u_scale = np.broadcast_to(np.asarray(self.u_scale, dtype=float), (model.nu,)).copy()
        if np.any(~np.isfinite(u_scale)) or np.any(u_scale <= 0):
            raise ConfigurationError(f"u_scale must be > 0 and finite, got {self.u_scale!r}")
        if self.safe_input is None:
            u_safe = np.clip(np.zeros(model.nu), u_lb, u_ub)
        else:
            u_safe = np.broadcast_to(np.asarray(self.safe_input, dtype=float),
                                     (model.nu,)).copy()
            if np.any(u_safe < u_lb) or np.any(u_safe > u_ub):
                raise ConfigurationError(f"safe_input {u_safe.tolist()} must lie within "
                                         f"u_bounds [{u_lb.tolist()}, {u_ub.tolist()}]")
        # validate the setpoint shape once, on a probe horizon
        prob = ResolvedProblem(
            config=self, Q=_as_matrix("Q", self.Q, self.n_v), R=_as_matrix("R", self.R, model.nu),
            u_lb=u_lb, u_ub=u_ub, bounded_outputs=names, y_lb=y_lb, y_ub=y_ub,
            controlled_index=np.array([model.output_index(n) for n in self.controlled]),
            bounded_index=np.array([model.output_index(n) for n in names], dtype=int),
            u_scale=u_scale, u_safe=u_safe,
        )
        prob.setpoint_horizon(0.0)
        return prob


@dataclass(frozen=True)
class ResolvedProblem:
    """Numeric data of an :class:`NMPCConfig` checked against one model."""

    config: NMPCConfig
    Q: np.ndarray
    R: np.ndarray
    u_lb: np.ndarray
    u_ub: np.ndarray
    bounded_outputs: tuple[str, ...]
    y_lb: np.ndarray
    y_ub: np.ndarray
    controlled_index: np.ndarray
    bounded_index: np.ndarray
    u_scale: np.ndarray
    u_safe: np.ndarray

    def constraint_points(self) -> list[tuple[int, int]]:
        """The constraint points of the horizon, in time order, as ``(i, j)``: interval
        i = 0..p-1, point j = 0..n (time ``i dt + j dt / n`` after the sample; j = 0
        is the right limit just after the input change and is present only for i < m,
        where the input may change). See :attr:`NMPCConfig.constraint_substeps`."""
        cfg = self.config
        n = cfg.constraint_substeps
        return [(i, j) for i in range(cfg.p) for j in range(0 if i < cfg.m else 1, n + 1)]

    def constraint_times(self) -> np.ndarray:
        """Times of :meth:`constraint_points` after the sample instant [s]."""
        cfg = self.config
        n = cfg.constraint_substeps
        return np.array([(i + j / n) * cfg.dt for i, j in self.constraint_points()])

    def setpoint_at(self, t: float) -> np.ndarray:
        """``v_set`` at time ``t`` [s], shape (n_v,)."""
        cfg = self.config
        n_v = cfg.n_v
        if callable(cfg.setpoint):
            val = np.asarray(cfg.setpoint(float(t)), dtype=float)
        else:
            sp = np.asarray(cfg.setpoint, dtype=float)
            if sp.ndim == 0 or (sp.ndim == 1 and sp.size == n_v and n_v > 1):
                val = np.broadcast_to(sp, (n_v,))
            else:
                if sp.ndim == 1:
                    sp = sp[:, None]
                k = min(max(round(t / cfg.dt), 0), sp.shape[0] - 1)
                val = sp[k]
        val = np.ravel(val)
        if val.size == 1 and n_v > 1:
            val = np.repeat(val, n_v)
        if val.shape != (n_v,):
            raise ConfigurationError(
                f"setpoint must give {n_v} value(s) per time (one per controlled variable "
                f"{list(cfg.controlled)}); as an array it must have shape (N,) or (N, {n_v}); "
                f"got {val.size} value(s) at t = {t:g} s"
            )
        if not np.all(np.isfinite(val)):
            raise ConfigurationError(f"setpoint is not finite at t = {t:g} s")
        return val

    def setpoint_horizon(self, t: float) -> np.ndarray:
        """``v_set`` at ``t + i dt``, i = 1..p, shape (p, n_v)."""
        dt = self.config.dt
        return np.array([self.setpoint_at(t + i * dt) for i in range(1, self.config.p + 1)])
