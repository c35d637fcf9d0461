"""Moving horizon estimation (MHE) on a sampled DAE: the EKF's problem solved as an NLP.

Same model, noise and timing as :class:`~lionmpc.estimation.ekf.ExtendedKalmanFilter`::

    x_{j+1} = F(x_j, u_{j+1}) + w_{j+1},        w ~ N(0, Q_w)   (one interval dt)
    y_j     = h(x_j, z_j, u_j) + v_j,           v ~ N(0, R_v),   g(x_j, z_j, u_j) = 0

where ``u_j`` is the input applied over the interval that *ends* at sample j (the
``u_prev`` of :meth:`MovingHorizonEstimator.observe`): the measurement of sample j is
taken under it, as in the EKF. At sample k the window holds the last ``n = min(k + 1,
N)`` samples ``j = k - n + 1 .. k`` (``N`` measurements, ``N - 1`` intervals) and the
estimator solves::

    min  ||x_0 - x_bar||^2_{P^-1} + sum_{i=1}^{n-1} ||w_i||^2_{Q_w^-1}
         + sum_{j=0}^{n-1} ||y_j - h(x_j, z_j, u_j)||^2_{R_v^-1}
    s.t. the DAE over every interval, x_lb <= x <= x_ub at every collocation node.

Decisions [decision]:

* **Transcription**: Radau collocation of the DAE, one element of degree 4 per interval
  (the controller's default, :class:`~lionmpc.control.problem.NMPCConfig`, the scheme
  of :mod:`lionmpc.control.collocation`), all CasADi SX with the exact Hessian, IPOPT.
  On the P2D (paper-controller cell, 3 points per region, n_r = 4, dt = 30 s) one
  degree-4 element predicts the voltage one interval after a step from rest within
  0.016 / 0.053 / 0.18 mV of IDAS at 1e-10 at 1C / 3C / 8C (max state error 2e-3,
  scaled; ``tests/estimation/test_mhe.py``), far below a 2 mV voltage noise. IDAS at the
  plant's 1e-5 is more accurate (4e-4 mV) but multiple shooting with it inside the NLP
  needs, per IPOPT iteration, forward sensitivities of every interval (each as costly
  as the EKF's one prediction per sample) plus second-order ones for the Hessian: with
  N = 10 and 3-5 iterations that is > 30 EKF predictions per sample (an estimate, not
  built), against a measured MHE/EKF update-time ratio near 1 for the collocation NLP
  (``benchmarks/bench_estimators.py``).
* **Process noise** enters each interval as a constant rate ``w_i / dt`` added to
  ``dx/dt``: to first order the EKF's additive ``w`` at the interval end (same ``Q_w``
  per interval), and the state at the sample is the last Radau node, whose algebraic
  state is consistent with ``u_j`` (the measurement's ``z``). The window start has its
  own algebraic unknowns ``z_0`` with ``g(x_0, z_0, u_0) = 0``.
* **Growing window**: the NLP is built once for ``N`` samples. While fewer than ``N``
  samples were seen, the ``n`` samples sit at the window's start and the unused stages
  are masked by a 0/1 parameter: their measurement weight is 0, their dynamics become
  ``dx/dt = w / dt`` (so ``w = 0``, the state is held) and their algebraic equations
  ``z = z_ref`` (the predicted algebraic state), which keeps them feasible and
  well-conditioned.
* **Arrival cost** (the "EKF arrival-cost update"): ``x_bar, P`` start as ``x0, P0``.
  When sample ``j0`` leaves the window, one EKF step -- update with ``y_{j0}``, predict
  over the first interval -- linearized along the window solved at the previous sample
  (the collocation Jacobians below) gives the new ``P``, and that solution's estimate
  of the new start sample is the new ``x_bar`` (bounded to the domain). After a
  fallback sample (no solution to linearize at) the step is the
  :class:`ExtendedKalmanFilter`'s own (IDAS sensitivities) from the leaving sample's
  estimate. The smoothed ``x_bar`` already holds the window's later measurements, the
  usual double counting of MHE arrival costs: the prior is slightly over-confident in
  its mean (``P`` itself only holds the samples that left).
* **Covariance** (:attr:`covariance`): the arrival covariance propagated through the
  window by the EKF's Riccati recursion, linearized along the MHE solution (interval
  Jacobians ``A_i`` by implicit differentiation of the collocation equations, output
  Jacobians ``C_j = h_x - h_z g_z^-1 g_x``).
* **Innovation** (:attr:`innovations`, :meth:`diagnostics`): as the EKF's, the measured
  minus the predicted output; the prediction is the previous estimate propagated over
  the interval by the collocation equations (Newton's method; IDAS if Newton fails),
  which is also the new interval's initial guess. ``S = C P_pred C' + R_v`` from the
  window's recursion, ``NIS = nu' S^-1 nu``.
* **Warm start**: the previous primal-dual solution shifted by one sample (when the
  window slides; unshifted while it grows), the new interval from the prediction;
  IPOPT starts at that point with a small barrier (``warm_start_init_point``,
  ``mu_init = 1e-6``): 3-5 iterations per sample on the P2D against 5-10 with IPOPT's
  default start. The first solve, and the first after a fallback, get no multipliers.
  One ``nlpsol`` only: building it is the MHE's set-up cost (the exact Hessian of the
  SX NLP; seconds for the P2D with N = 10).
* **Failures**: a solve that does not converge (IPOPT status other than solved /
  solved to acceptable level, an exception, non-finite values) is not used: the sample
  falls back to an EKF predict + update from the previous estimate and covariance; the
  reason is kept in :attr:`statuses`, the count in :attr:`failed_solves`; a fallback
  EKF step that cannot be applied (its update left the model's domain, or it raised)
  keeps the previous estimate (``P + Q_w`` if the step raised), its reason appended to
  the status and counted in :attr:`skipped_updates`. Any other
  error inside a sample is handled alike (the sample's data stay in the window, the
  next arrival update starts from the prior). :meth:`observe` never raises once the
  estimator is built, except for measurements or inputs of the wrong size.
"""

from __future__ import annotations

import numbers
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from lionmpc.estimation import _mhe_state
from lionmpc.estimation._mhe_nlp import WindowNLP, kalman_update, riccati
from lionmpc.estimation._mhe_state import _int_in, _pd, _text, _vector
from lionmpc.estimation.ekf import ExtendedKalmanFilter
from lionmpc.models.dae import DAEModel
from lionmpc.models.simulator import IntegratorOptions

#: allowed window length [samples], collocation degree and elements per interval
N_RANGE = (1, 1000)
DEGREE_RANGE = (1, 9)
ELEMENTS_RANGE = (1, 100)
#: IPOPT return statuses accepted as a solution
_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


class MovingHorizonEstimator:
    """MHE for a DAE model sampled every ``dt`` seconds (see the module docstring).

    Args:
        model, dt, measured, Q_w, R_v, x0, z0, P0, options, x_lb, x_ub: as for
            :class:`~lionmpc.estimation.ekf.ExtendedKalmanFilter` (``Q_w``, ``R_v`` and
            ``P0`` must be positive definite here). ``options`` are the integrator
            options of the EKF steps after a failed solve (the fallback and the next
            arrival update) and of the IDAS prediction used when Newton's method on the
            collocation equations fails; ``x_lb``/``x_ub`` are bounds of the NLP on the
            differential states at every collocation node (``x0`` must lie within).
        N: window length [samples] (measurements; ``N - 1`` intervals), 1..1000.
            ``N = 1`` is an iterated EKF update (a nonlinear MAP update at each sample).
        collocation_degree: Radau degree per element (1..9); default the controller's.
        collocation_elements: elements per interval (1..100); default the controller's.
        max_iter: IPOPT iteration limit per sample (>= 1).
        tol: IPOPT convergence tolerance (> 0).
        solver_options: further ``nlpsol`` options (``"ipopt.*"``), over the defaults.
    """

    def __init__(
        self, model: DAEModel, dt: float, measured: Sequence[str], Q_w: Any, R_v: Any,
        x0: Any, z0: Any, P0: Any, options: IntegratorOptions | None = None,
        x_lb: Any = -np.inf, x_ub: Any = np.inf, N: int = 10, *,
        collocation_degree: int = 4, collocation_elements: int = 1, max_iter: int = 100,
        tol: float = 1e-8, solver_options: dict[str, Any] | None = None,
    ) -> None:
        # ----- arguments, all checked before any computation ---------------------------
        if not isinstance(model, DAEModel):
            raise ValueError(f"model must be a DAEModel, got {type(model).__name__}")
        if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not (
                np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite sampling time > 0 s, got {dt!r}")
        self.N = _int_in("N", N, *N_RANGE)
        self.degree = _int_in("collocation_degree", collocation_degree, *DEGREE_RANGE)
        self.elements = _int_in("collocation_elements", collocation_elements,
                                *ELEMENTS_RANGE)
        self.max_iter = _int_in("max_iter", max_iter, 1, 100_000)
        if isinstance(tol, bool) or not isinstance(tol, numbers.Real) or not (
                np.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a finite tolerance > 0, got {tol!r}")
        self.tol = float(tol)
        if solver_options is not None and not isinstance(solver_options, dict):
            raise ValueError(f"solver_options must be a dict of IPOPT/nlpsol options or None,"
                             f" got {type(solver_options).__name__}")
        self.solver_options = dict(solver_options or {})
        if options is not None and not isinstance(options, IntegratorOptions):
            raise ValueError(f"options must be IntegratorOptions or None, got "
                             f"{type(options).__name__}")
        if isinstance(measured, str):
            measured = (measured,)
        self.measured = tuple(measured)
        if not self.measured:
            raise ValueError("measured must name at least one output")
        unknown = [n for n in self.measured if n not in model.outputs]
        if unknown:
            raise ValueError(f"measured: unknown output(s) {unknown} of model {model.name!r};"
                             f" known outputs: {', '.join(model.output_names)}")
        nx, nz, nu, ny = model.nx, model.nz, model.nu, len(self.measured)
        self.model, self.dt = model, float(dt)
        self.Q_w = _pd("Q_w", Q_w, nx)
        self.R_v = _pd("R_v", R_v, ny)
        P0 = _pd("P0", P0, nx)
        x0 = _vector("x0", x0, nx)
        z0 = _vector("z0", z0, nz)
        try:
            lb = np.broadcast_to(np.asarray(x_lb, dtype=float), (nx,)).copy()
            ub = np.broadcast_to(np.asarray(x_ub, dtype=float), (nx,)).copy()
        except ValueError:
            raise ValueError(f"x_lb and x_ub must be scalars or {nx} values") from None
        if np.any(np.isnan(lb)) or np.any(np.isnan(ub)) or np.any(lb >= ub):
            raise ValueError("x_lb must be below x_ub (no NaN)")
        if np.any(x0 < lb) or np.any(x0 > ub):
            raise ValueError("x0 must lie within [x_lb, x_ub]")
        self.x_lb, self.x_ub = lb, ub
        self.options = options or IntegratorOptions()
        self._idx = [model.output_index(n) for n in self.measured]
        self.nx, self.nz, self.nu, self.ny = nx, nz, nu, ny

        # ----- the pieces: arrival/fallback EKF, guess integrator, NLP ------------------
        self._ekf = ExtendedKalmanFilter(model, dt, self.measured, self.Q_w, self.R_v, x0,
                                         z0, P0, self.options, lb, ub)
        self._nlp = WindowNLP(self)
        self._x0, self._z0, self._P0 = x0, z0, P0
        self.reset()

    def reset(self) -> None:
        """Back to the state right after construction (no sample seen)."""
        self._ekf.x, self._ekf.z, self._ekf.P = self._x0.copy(), self._z0.copy(), \
            self._P0.copy()
        self.x_bar, self.P_bar = self._x0.copy(), self._P0.copy()
        self.x, self.z, self.P = self._x0.copy(), self._z0.copy(), self._P0.copy()
        self._Y = np.zeros((0, self.ny))
        self._U = np.zeros((0, self.nu))
        self._w: np.ndarray | None = None  # last solution (or guess after a fallback)
        #: (A_i, C_j) along the last solution; None after a fallback
        self._lin: tuple[list[np.ndarray], list[np.ndarray]] | None = None
        #: multipliers (lam_x, lam_g) of the last solution; None after a fallback
        self._lam: tuple[np.ndarray, np.ndarray] | None = None
        self._started = False
        self.innovations: list[np.ndarray] = []
        #: per sample: the IPOPT status, or "fallback (EKF): <reason>"
        self.statuses: list[str] = []
        self.iterations: list[int] = []
        self.solve_times: list[float] = []
        #: samples whose NLP solve was not used (EKF fallback instead)
        self.failed_solves = 0
        #: fallback samples whose EKF update was not applied (reason in :attr:`statuses`)
        self.skipped_updates = 0
        self._last: dict[str, Any] = {}
        #: ``A`` (end interval) and ``C`` (end sample) of the last sample
        self._lin_end: dict[str, np.ndarray] = {}

    # ----- helpers ----------------------------------------------------------------------
    def _arrival_update(self) -> str:
        """Move ``x_bar, P_bar`` from the leaving sample to the next one: an EKF step
        (update with the leaving sample, predict over the first interval) linearized at
        the previous window's solution, whose estimate of the new start sample is the
        new ``x_bar``; after a fallback sample (no solution), an IDAS EKF step from the
        leaving sample's estimate (from ``x_bar`` itself if there is no trajectory, after
        an unforeseen error). Returns "" or a failure note."""
        if self._w is not None:
            Xs, Zs = (np.asarray(m) for m in self._nlp.traj_fn(self._w))
            if self._lin is not None:
                A, Cs = self._lin
                P = kalman_update(self.P_bar, Cs[0], self.R_v)[0]
                P = A[0] @ P @ A[0].T + self.Q_w
                self.x_bar = np.clip(Xs[:, 1], self.x_lb, self.x_ub)
                self.P_bar = 0.5 * (P + P.T)
                return ""
            x_start, z_start, x_next = Xs[:, 0], Zs[:, 0], Xs[:, 1]
        else:
            x_start, z_start, x_next = self.x_bar, self.z, self.x
        ekf = self._ekf
        ekf.x, ekf.z, ekf.P = x_start.copy(), z_start.copy(), self.P_bar.copy()
        try:
            ekf.update(self._Y[0], self._U[0])
            ekf.predict(self._U[1])
            if not (np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))):
                raise RuntimeError("non-finite EKF step")
            self.x_bar, self.P_bar = ekf.x.copy(), 0.5 * (ekf.P + ekf.P.T)
            note = ""
        except Exception as err:  # keep the previous solution's estimate
            self.x_bar = np.clip(x_next, self.x_lb, self.x_ub)
            self.P_bar = self.P_bar + self.Q_w
            note = f"arrival update failed ({' '.join(str(err).split())[:120]})"
        ekf.innovations.clear()
        return note

    # ----- the estimator interface -------------------------------------------------------
    def observe(self, y_outputs: Any, u_prev: Any) -> tuple[np.ndarray, np.ndarray]:
        """One sample (the EKF's timing): ``y_outputs`` holds *all* model outputs in the
        model's order, measured after ``u_prev`` was applied over the interval that just
        ended (from the second sample on; at the first, the input before t = 0).
        Returns the estimate ``(x, z)`` at this sample; never raises on a failed solve
        (EKF fallback, reason in :attr:`statuses`)."""
        y_all = np.ravel(np.asarray(y_outputs, dtype=float))
        u = np.ravel(np.asarray(u_prev, dtype=float))
        if y_all.size != len(self.model.output_names):
            raise ValueError(f"y_outputs must hold all {len(self.model.output_names)} model "
                             f"outputs, got {y_all.size}")
        if u.size != self.nu:
            raise ValueError(f"u_prev must hold {self.nu} value(s), got {u.size}")
        y = y_all[self._idx]
        Y0, U0, n_innov = self._Y, self._U, len(self.innovations)
        try:
            return self._observe(y, u)
        except Exception as exc:  # anything unforeseen: recorded, EKF step, data kept
            self._Y = np.vstack([Y0, y])[-self.N:]
            self._U = np.vstack([U0, u])[-self.N:]
            del self.innovations[n_innov:]
            self.innovations.append(np.full(self.ny, np.nan))
            self.failed_solves += 1
            S, note = self._fallback(y, u)
            self._w, self._lin, self._lam = None, None, None
            status = f"fallback (EKF): {type(exc).__name__}: {' '.join(str(exc).split())[:160]}"
            if note:
                status = f"{status}; {note}"
            self.statuses.append(status)
            self.iterations.append(0)
            self.solve_times.append(float("nan"))
            self._last = {"innovation": self.innovations[-1], "S": S, "iterations": 0,
                          "solve_time": float("nan"), "status": status,
                          "objective": float("nan"), "window": self._Y.shape[0]}
            self._started = True
            return self.x.copy(), self.z.copy()

    def _observe(self, y: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        notes = []
        # the prediction of this sample from the previous estimate (= the new interval's
        # initial guess); the first sample has no interval
        if self._started:
            Xc_new, Zc_new = self._nlp.simulate(self.x, self.z, u)
            x_pred, z_pred = Xc_new[:, -1], Zc_new[:, -1]
        else:
            x_pred = self.x_bar.copy()
            try:
                z_pred = self.model.consistent_algebraic(x_pred, u, self.z)
            except Exception as exc:
                z_pred = self.z.copy()
                notes.append(f"no consistent algebraic state at the prior ({_text(exc)}); "
                             "the given z0 used")
        y_pred = np.asarray(self._nlp.meas_fn(x_pred, z_pred, u)[0]).ravel()
        innov = y - y_pred
        self.innovations.append(innov)
        # the window: slide (arrival update, shift) or grow
        slide = self._Y.shape[0] == self.N
        if slide and self.N > 1:
            note = self._arrival_update()
            if note:
                notes.append(note)
        self._Y = np.vstack([self._Y, y])[-self.N:]
        self._U = np.vstack([self._U, u])[-self.N:]
        n = self._Y.shape[0]
        if slide and self.N == 1:  # the window is the current sample: prior = prediction
            self.x_bar = np.clip(x_pred, self.x_lb, self.x_ub)
            self.P_bar, note = self._prior_n1(u, Xc_new, Zc_new)
            if note:
                notes.append(note)
        w0 = self._nlp.initial_guess(self._w, slide, n, x_pred, z_pred,
                                     Xc_new if self._started else None,
                                     Zc_new if self._started else None)
        par = self._nlp.parameters(self.x_bar, self.P_bar, self._Y, self._U, z_pred)
        t0 = time.perf_counter()
        sol, stats, err = None, {}, ""
        try:
            args = {"x0": w0, "p": par, "lbx": self._nlp.lbx, "ubx": self._nlp.ubx,
                    "lbg": self._nlp.lbg, "ubg": self._nlp.ubg}
            nlp = self._nlp
            if self._lam is not None:  # warm start: the shifted multipliers, barrier small
                args["lam_x0"] = nlp.shift(self._lam[0], self.nx + self.nz, nlp.nb, slide)
                args["lam_g0"] = nlp.shift(self._lam[1], self.nz, nlp.ng_blk, slide)
            sol = self._nlp.solver(**args)
        except Exception as exc:  # recorded, EKF fallback
            err = " ".join(str(exc).split())[:200]
        elapsed = time.perf_counter() - t0
        try:
            stats = dict(self._nlp.solver.stats())
        except Exception:
            stats = {}
        status = str(stats.get("return_status", "exception: " + err if err else "unknown"))
        iters = int(stats.get("iter_count", 0))
        ok = sol is not None and status in _SOLVED
        P_pred_S = None
        if ok:
            try:
                w = np.asarray(sol["x"]).ravel()
                Xs, Zs = (np.asarray(m) for m in self._nlp.traj_fn(w))
                if not (np.all(np.isfinite(w)) and np.all(np.isfinite(Xs))):
                    raise RuntimeError("non-finite solution")
                A, Cs = self._nlp.linearize(w, self._U, n, Xs, Zs)
                P, S = riccati(self.P_bar, A, Cs, self.Q_w, self.R_v)
                if not np.all(np.isfinite(P)):
                    raise RuntimeError("non-finite covariance")
                self._w, self._lin = w, (A, Cs)
                self._lam = (np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
                self.x, self.z, self.P = Xs[:, n - 1].copy(), Zs[:, n - 1].copy(), P
                P_pred_S = S
                self._lin_end = {"C": Cs[n - 1]} | ({"A": A[-1]} if A else {})
            except Exception as exc:
                ok = False
                status = f"{status}; post-processing failed: {' '.join(str(exc).split())[:120]}"
        if not ok:
            self.failed_solves += 1
            P_pred_S, note = self._fallback(y, u)
            self._w, self._lin, self._lam = w0, None, None
            status = f"fallback (EKF): {status}"
            if note:
                notes.append(note)
        if notes:
            status = f"{status}; {'; '.join(notes)}"
        self.statuses.append(status)
        self.iterations.append(iters)
        self.solve_times.append(elapsed)
        self._last = {"innovation": innov, "S": P_pred_S, "iterations": iters,
                      "solve_time": elapsed, "status": status, "objective":
                      float(sol["f"]) if sol is not None else float("nan"), "window": n}
        self._started = True
        return self.x.copy(), self.z.copy()

    def _prior_n1(self, u: np.ndarray, Xc: np.ndarray, Zc: np.ndarray
                  ) -> tuple[np.ndarray, str]:
        """``N = 1``: the prior covariance is the last one predicted over the interval,
        ``A P A' + Q_w``, ``A`` from the collocation equations at the prediction ``Xc,
        Zc`` (the IDAS EKF prediction if that fails; ``P + Q_w`` if both fail). Returns
        it and "" or a note of what failed."""
        try:
            A = np.asarray(self._nlp.interval_A(self.x, Xc, Zc, u))
            if not np.all(np.isfinite(A)):
                raise RuntimeError("non-finite interval Jacobian")
            P = A @ self.P @ A.T + self.Q_w
            return 0.5 * (P + P.T), ""
        except Exception as exc:
            note = f"prior: collocation Jacobian failed ({_text(exc)})"
        ekf = self._ekf
        ekf.x, ekf.z, ekf.P = self.x.copy(), self.z.copy(), self.P.copy()
        try:
            ekf.predict(u)
            self.x_bar = np.clip(ekf.x, self.x_lb, self.x_ub)
            return 0.5 * (ekf.P + ekf.P.T), f"{note}, IDAS EKF prediction used"
        except Exception as exc:
            return self.P + self.Q_w, (f"{note}, IDAS EKF prediction failed too "
                                       f"({_text(exc)}): P + Q_w used")

    def _fallback(self, y: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, str]:
        """EKF predict (from the previous estimate) + update; returns ``S`` and "" or a
        note why the update was not applied (counted in :attr:`skipped_updates`)."""
        ekf = self._ekf
        ekf.x, ekf.z, ekf.P = self.x.copy(), self.z.copy(), self.P.copy()
        S = np.full((self.ny, self.ny), np.nan)
        note = ""
        try:
            if self._started:
                ekf.predict(u)
            _, hx, hz, gx, gz = (np.asarray(m) for m in self._nlp.meas_fn(
                ekf.x, self.model.consistent_algebraic(ekf.x, u, ekf.z), u))
            C = hx - hz @ np.linalg.solve(gz, gx) if self.nz else hx
            S = C @ ekf.P @ C.T + self.R_v
            skipped = ekf.skipped_updates
            ekf.update(y, u)
            if ekf.skipped_updates > skipped:
                note = ("EKF update skipped: the corrected state had no consistent "
                        "algebraic state (prediction kept)")
            if np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P)):
                self.x, self.z, self.P = ekf.x.copy(), ekf.z.copy(), ekf.P.copy()
                self._lin_end = ekf.linearization()
            else:
                note = "EKF step non-finite: previous estimate kept"
        except Exception as exc:  # keep the previous estimate, grow P
            self.P = self.P + self.Q_w
            note = (f"EKF step failed ({type(exc).__name__}: {_text(exc)}): previous "
                    "estimate kept, P + Q_w")
        if note:
            self.skipped_updates += 1
        ekf.innovations.clear()
        return S, note

    # ----- diagnostics --------------------------------------------------------------------
    @property
    def covariance(self) -> np.ndarray:
        """Covariance of the last estimate (nx x nx, model units squared): the arrival
        covariance propagated to the window end along the MHE solution."""
        return self.P.copy()

    def diagnostics(self) -> dict[str, float | str]:
        """The last sample: ``"innovation <name>"`` per measured output (measured minus
        predicted, output units), ``"NIS"``, ``"innovation std <name>"``, and the MHE's
        ``"iterations"``, ``"solve time [s]"``, ``"status"``, ``"objective"``,
        ``"window"`` (samples), ``"failed solves"`` and ``"skipped updates"`` (fallback
        EKF steps whose update was not applied, reason in :attr:`statuses`); NaN before
        the first sample."""
        return _mhe_state.diagnostics(self)

    @property
    def innovation_covariance(self) -> np.ndarray | None:
        """``S`` of the last sample's innovation (a copy, n_y x n_y; NaN after a failed
        step, None before the first sample)."""
        S = self._last.get("S")
        return None if S is None else np.array(S, dtype=float)

    def linearization(self) -> dict[str, np.ndarray]:
        """The last sample's ``A`` (the window's end interval, from the collocation
        equations; absent with a one-sample window) and ``C`` (the output Jacobian at the
        estimate), copies, the keys of
        :meth:`~lionmpc.estimation.ekf.ExtendedKalmanFilter.linearization`; after an EKF
        fallback the EKF's own. Empty before the first sample."""
        return {k: v.copy() for k, v in self._lin_end.items()}

    # ----- checkpoints --------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """Everything :meth:`observe` depends on besides the model (copies): estimate,
        covariance, arrival prior, the window's data, the warm start, histories."""
        return _mhe_state.get_state(self)

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` snapshot (shapes and finiteness checked first)."""
        _mhe_state.set_state(self, state)
