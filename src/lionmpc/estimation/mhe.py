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
  degree-4 element predicts the voltage after a 0 -> 63 A/m^2 step within 0.1 mV of
  IDAS at 1e-10 (``tests/estimation/test_mhe.py``), far below the 2 mV voltage noise.
  Multiple shooting with IDAS inside the NLP was not used: every IPOPT iteration would
  need IDAS forward *and* second-order sensitivities per interval (the EKF's one
  forward-sensitivity IDAS call per sample already costs about as much as a whole MHE
  solve, see ``benchmarks/bench_estimators.py``).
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
  When sample ``j0`` leaves the window, an :class:`ExtendedKalmanFilter` step taken
  *from the MHE's estimate of x_{j0}* (from the window solved at the previous sample)
  with covariance ``P`` -- update with ``y_{j0}``, predict with ``u_{j0+1}`` -- gives the
  new ``x_bar, P`` at the new window start. (The smoothed estimate already holds the
  window's later measurements, a usual double counting of MHE arrival costs: it makes
  the prior slightly over-confident, never inconsistent with the data.)
* **Covariance** (:attr:`covariance`): the arrival covariance propagated through the
  window by the EKF's Riccati recursion, linearized along the MHE solution (interval
  Jacobians ``A_i`` by implicit differentiation of the collocation equations, output
  Jacobians ``C_j = h_x - h_z g_z^-1 g_x``).
* **Innovation** (:attr:`innovations`, :meth:`diagnostics`): as the EKF's, the measured
  minus the predicted output, the prediction being one IDAS simulation of the previous
  estimate over the interval (also the initial guess of the new interval); ``S = C
  P_pred C' + R_v`` from the window's recursion, ``NIS = nu' S^-1 nu``.
* **Warm start**: the previous solution shifted by one sample (when the window slides;
  as it is while the window grows) with the simulated new interval appended.
* **Failures**: a solve that does not converge (IPOPT status other than solved /
  solved to acceptable level, an exception, non-finite values) is not used: the sample
  falls back to an EKF predict + update from the previous estimate and covariance; the
  reason is kept in :attr:`statuses`, the count in :attr:`failed_solves`. :meth:`observe`
  never raises (arguments are checked when the estimator is built).
"""

from __future__ import annotations

import numbers
import time
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.estimation.ekf import ExtendedKalmanFilter, _cov
from lionmpc.models.dae import DAEModel
from lionmpc.models.simulator import IntegratorOptions, make_integrator

#: allowed window length [samples], collocation degree and elements per interval
N_RANGE = (1, 1000)
DEGREE_RANGE = (1, 9)
ELEMENTS_RANGE = (1, 100)
#: IPOPT return statuses accepted as a solution
_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _int_in(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not (
            lo <= value <= hi):
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def _pd(name: str, value: Any, n: int) -> np.ndarray:
    """A covariance that must be invertible (the MHE weighs with its inverse)."""
    a = _cov(name, value, n)
    if np.min(np.linalg.eigvalsh(a)) <= 1e-300:
        raise ValueError(f"{name} must be positive definite for the MHE (its inverse is a "
                         "weight of the cost)")
    return a


def _inv_factor(P: np.ndarray) -> np.ndarray:
    """``L`` with ``L' L = P^-1`` (symmetrized; eigenvalues floored at 1e-14 max)."""
    P = 0.5 * (P + P.T)
    try:
        Lc = np.linalg.cholesky(P)
        return np.linalg.solve(Lc, np.eye(P.shape[0]))
    except np.linalg.LinAlgError:
        ev, V = np.linalg.eigh(P)
        ev = np.maximum(ev, 1e-14 * max(float(ev.max()), 1e-300))
        return (V / np.sqrt(ev)).T


def _vector(name: str, value: Any, n: int) -> np.ndarray:
    a = np.ravel(np.asarray(value, dtype=float))
    if a.size != n or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must hold {n} finite values, got {a.size} value(s)")
    return a.copy()


class MovingHorizonEstimator:
    """MHE for a DAE model sampled every ``dt`` seconds (see the module docstring).

    Args:
        model, dt, measured, Q_w, R_v, x0, z0, P0, options, x_lb, x_ub: as for
            :class:`~lionmpc.estimation.ekf.ExtendedKalmanFilter` (``Q_w``, ``R_v`` and
            ``P0`` must be positive definite here). ``options`` are the integrator
            options of the arrival-cost EKF, of its fallback and of the prediction
            (initial guess) of each new interval; ``x_lb``/``x_ub`` are bounds of the NLP
            on the differential states at every collocation node.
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
        self._build_nlp()
        tau = np.asarray(ca.collocation_points(self.degree, "radau"))
        h = self.dt / self.elements
        grid = np.concatenate([e * h + h * tau for e in range(self.elements)])
        self._guess_F = make_integrator(model, grid, self.options, name=f"{model.name}_mhe_g")
        self._x0, self._z0, self._P0 = x0, z0, P0
        self.reset()

    # ----- construction ---------------------------------------------------------------
    def _build_nlp(self) -> None:
        model, N = self.model, self.N
        nx, nz, nu, ny = self.nx, self.nz, self.nu, self.ny
        d, ne = self.degree, self.elements
        K = d * ne
        h = self.dt / ne
        C, D, _ = ca.collocation_coeff(ca.collocation_points(d, "radau"))
        C, D = np.asarray(C), np.asarray(D).ravel()
        f = model.dae_function
        y_all = ca.vertcat(*[model.outputs[n] for n in self.measured])
        hfun = ca.Function("mhe_h", [model.x, model.z, model.u], [y_all])
        Lq = ca.DM(_inv_factor(self.Q_w))
        Lr = ca.DM(_inv_factor(self.R_v))

        x_bar = ca.SX.sym("x_bar", nx)
        Lp = ca.SX.sym("Lp", nx, nx)
        Y = ca.SX.sym("Y", ny, N)
        U = ca.SX.sym("U", nu, N)
        mask = ca.SX.sym("mask", N)
        z_ref = ca.SX.sym("z_ref", nz)
        X0, Z0 = ca.SX.sym("X0", nx), ca.SX.sym("Z0", nz)
        blocks, g = [X0, Z0], [f(X0, Z0, U[:, 0])[1]]
        r0 = Lr @ (Y[:, 0] - hfun(X0, Z0, U[:, 0]))
        J = ca.sumsqr(Lp @ (X0 - x_bar)) + mask[0] * ca.sumsqr(r0)
        xs_fn_out, zs_fn_out = [X0], [Z0]
        Xk = X0
        # one interval's collocation residual, for the interval Jacobians A_i
        xa, ua = ca.SX.sym("xa", nx), ca.SX.sym("ua", nu)
        Xca, Zca = ca.SX.sym("Xca", nx, K), ca.SX.sym("Zca", nz, K)
        res_a = self._interval_residual(f, C, D, h, xa, Xca, Zca, ua, ca.SX.zeros(nx), 1.0,
                                        ca.SX.zeros(nz))[0]
        Va = ca.vertcat(ca.vec(Xca), ca.vec(Zca))
        # A = d x_end / d x_start of one interval, by implicit differentiation of its
        # collocation equations (sparse LU inside CasADi)
        jac = ca.Function("mhe_interval_jacs", [xa, Xca, Zca, ua],
                          [ca.jacobian(res_a, Va), ca.jacobian(res_a, xa)])
        xm, um = ca.MX.sym("xm", nx), ca.MX.sym("um", nu)
        Xm, Zm = ca.MX.sym("Xm", nx, K), ca.MX.sym("Zm", nz, K)
        GV, Gx = jac(xm, Xm, Zm, um)
        dV = -ca.solve(GV, Gx, "csparse")
        self._interval_A = ca.Function("mhe_interval_A", [xm, Xm, Zm, um],
                                       [dV[(K - 1) * nx:K * nx, :]])
        # the same collocation equations solved for one interval: the prediction
        G = ca.Function("mhe_interval_res", [Va, ca.vertcat(xa, ua)], [res_a])
        self._interval_solve = ca.rootfinder(
            "mhe_interval", "newton", G, {"abstol": 1e-10, "max_iter": 30,
                                          "error_on_fail": False})
        self._interval_res = G
        for i in range(1, N):
            Xc, Zc, Wi = ca.SX.sym(f"Xc{i}", nx, K), ca.SX.sym(f"Zc{i}", nz, K), ca.SX.sym(
                f"W{i}", nx)
            res, Xk = self._interval_residual(f, C, D, h, Xk, Xc, Zc, U[:, i], Wi, mask[i],
                                              z_ref)
            g.append(res)
            blocks += [ca.vec(Xc), ca.vec(Zc), Wi]
            ri = Lr @ (Y[:, i] - hfun(Xk, Zc[:, K - 1], U[:, i]))
            J += ca.sumsqr(Lq @ Wi) + mask[i] * ca.sumsqr(ri)
            xs_fn_out.append(Xk)
            zs_fn_out.append(Zc[:, K - 1])
        w = ca.vertcat(*blocks)
        par = ca.vertcat(x_bar, ca.vec(Lp), ca.vec(Y), ca.vec(U), mask, z_ref)
        self._nb = (nx + nz) * K + nx  # entries per interval block
        self._K = K
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": self.max_iter, "ipopt.tol": self.tol,
                "ipopt.acceptable_tol": 1e-6, "error_on_fail": False,
                "ipopt.mu_strategy": "adaptive", "ipopt.mu_init": 1e-4,
                "ipopt.warm_start_bound_push": 1e-8, "ipopt.warm_start_mult_bound_push": 1e-8,
                "ipopt.mumps_pivot_order": 0, "ipopt.mumps_mem_percent": 5}
        opts.update(self.solver_options)
        nlp = {"x": w, "p": par, "f": J, "g": ca.vertcat(*g)}
        self._solver = ca.nlpsol(f"{model.name}_mhe", "ipopt", nlp, opts)
        # from the second solve on: the shifted primal-dual solution with a small barrier
        # (about half the iterations on the P2D: 4-5 against 5-10 per sample)
        warm = {**opts, "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6}
        warm.update(self.solver_options)
        self._solver_warm = ca.nlpsol(f"{model.name}_mhe_warm", "ipopt", nlp, warm)
        self._ng_blk = (nx + nz) * K
        self._traj_fn = ca.Function("mhe_traj", [w], [ca.horzcat(*xs_fn_out),
                                                      ca.horzcat(*zs_fn_out)])
        self._meas_fn = ca.Function(
            "mhe_meas", [model.x, model.z, model.u],
            [y_all, ca.jacobian(y_all, model.x), ca.jacobian(y_all, model.z),
             ca.jacobian(model.alg, model.x), ca.jacobian(model.alg, model.z)])
        ng = int(ca.vertcat(*g).numel())
        self._lbg = self._ubg = np.zeros(ng)
        inf = np.inf
        lbx = [self.x_lb, np.full(nz, -inf)]
        ubx = [self.x_ub, np.full(nz, inf)]
        for _ in range(1, N):
            lbx += [np.tile(self.x_lb, K), np.full(nz * K + nx, -inf)]
            ubx += [np.tile(self.x_ub, K), np.full(nz * K + nx, inf)]
        self._lbx, self._ubx = np.concatenate(lbx), np.concatenate(ubx)
        self._nw = int(w.numel())

    @staticmethod
    def _interval_residual(f: ca.Function, C: np.ndarray, D: np.ndarray, h: float,
                           x_start: Any, Xc: Any, Zc: Any, u: Any, w: Any, active: Any,
                           z_ref: Any) -> tuple[Any, Any]:
        """Radau collocation residuals of one interval (``ne`` elements of degree ``d``,
        ``Xc``/``Zc`` one column per node) with the noise rate ``w / dt`` added to the
        ODE; ``active = 0`` masks the interval (``dx/dt = w / dt``, ``z = z_ref``).
        Returns the residual and the state at the interval's end."""
        d = C.shape[1]
        ne = Xc.shape[1] // d
        dt = h * ne
        res = []
        Xk = x_start
        for e in range(ne):
            Xs = ca.horzcat(Xk, Xc[:, e * d:(e + 1) * d])
            for j in range(d):
                col = e * d + j
                ode, alg = f(Xc[:, col], Zc[:, col], u)
                res += [Xs @ C[:, j] - h * (active * ode + w / dt),
                        active * alg + (1 - active) * (Zc[:, col] - z_ref)]
            Xk = Xs @ D
        return ca.vertcat(*res), Xk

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
        self._last: dict[str, Any] = {}

    # ----- helpers ----------------------------------------------------------------------
    def _block(self, i: int) -> slice:
        """Slice of interval ``i`` (1..N-1) in the decision vector."""
        s = self.nx + self.nz + (i - 1) * self._nb
        return slice(s, s + self._nb)

    def _simulate(self, x: np.ndarray, z: np.ndarray, u: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Nodes ``(Xc, Zc)`` (nx x K, nz x K) of one interval from ``x`` under ``u``:
        the collocation equations solved by Newton's method (the NLP's own
        discretization); an IDAS simulation if Newton fails; the held state if both
        fail."""
        nx, nz, K = self.nx, self.nz, self._K
        held = (np.tile(x[:, None], (1, K)), np.tile(z[:, None], (1, K)))
        try:
            zc = self.model.consistent_algebraic(x, u, z)
        except Exception:  # a failed guess only costs iterations
            return held
        xu = np.concatenate([x, u])
        V0 = np.concatenate([np.tile(x, K), np.tile(zc, K)])
        V = np.asarray(self._interval_solve(V0, xu)).ravel()
        r = np.asarray(self._interval_res(V, xu)).ravel()
        if np.all(np.isfinite(V)) and np.max(np.abs(r)) < 1e-8:
            return (V[:nx * K].reshape(nx, K, order="F"),
                    V[nx * K:].reshape(nz, K, order="F"))
        try:
            res = self._guess_F(x0=x, z0=zc, p=u)
            Xc = np.asarray(res["xf"]).reshape(nx, K, order="F")
            Zc = np.asarray(res["zf"]).reshape(nz, K, order="F")
            if np.all(np.isfinite(Xc)) and np.all(np.isfinite(Zc)):
                return Xc, Zc
        except Exception:
            pass
        return held

    def _shift(self, v: np.ndarray, head: int, blk: int, slide: bool) -> np.ndarray:
        """Shift a per-stage vector (``head`` entries of the window start, then one
        block of ``blk`` per interval) by one sample when the window slides: the head
        takes the first interval's end values' place approximately (kept), blocks move
        one up, the newest block is zero."""
        if not slide or self.N == 1:
            return v.copy()
        out = v.copy()
        out[head:-blk] = v[head + blk:]
        out[-blk:] = 0.0
        return out

    def _linearize(self, w: np.ndarray, n: int, Xs: np.ndarray, Zs: np.ndarray
                   ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Interval Jacobians ``A_i`` (i = 1..n-1) and output Jacobians ``C_j``
        (j = 0..n-1) along the trajectory in ``w``."""
        nx, nz, K = self.nx, self.nz, self._K
        A, Cs = [], []
        for j in range(n):
            u = self._U[j]
            if j > 0:
                blk = w[self._block(j)]
                Xc = blk[:nx * K].reshape(nx, K, order="F")
                Zc = blk[nx * K:(nx + nz) * K].reshape(nz, K, order="F")
                A.append(np.asarray(self._interval_A(Xs[:, j - 1], Xc, Zc, u)))
            _, hx, hz, gx, gz = (np.asarray(m) for m in self._meas_fn(Xs[:, j], Zs[:, j], u))
            Cs.append(hx - hz @ np.linalg.solve(gz, gx) if nz else hx)
        return A, Cs

    def _riccati(self, A: list[np.ndarray], Cs: list[np.ndarray]
                 ) -> tuple[np.ndarray, np.ndarray]:
        """EKF recursion from ``P_bar`` through the window: (P at the window end, the
        innovation covariance S of the last sample)."""
        P, I = self.P_bar.copy(), np.eye(self.nx)
        S = Cs[0] @ P @ Cs[0].T + self.R_v
        for j, Cj in enumerate(Cs):
            if j > 0:
                P = A[j - 1] @ P @ A[j - 1].T + self.Q_w
            S = Cj @ P @ Cj.T + self.R_v
            Kg = np.linalg.solve(S, Cj @ P).T
            IKC = I - Kg @ Cj
            P = IKC @ P @ IKC.T + Kg @ self.R_v @ Kg.T
        return 0.5 * (P + P.T), S

    def _arrival_update(self) -> str:
        """Move ``x_bar, P_bar`` from the leaving sample to the next one: an EKF step
        (update with the leaving sample, predict over the first interval) linearized at
        the previous window's solution, whose estimate of the new start sample is the
        new ``x_bar``; after a fallback sample (no solution), an IDAS EKF step from the
        leaving sample's estimate. Returns "" or a failure note."""
        Xs, Zs = (np.asarray(m) for m in self._traj_fn(self._w))
        if self._lin is not None:
            A, Cs = self._lin
            P, C = self.P_bar, Cs[0]
            S = C @ P @ C.T + self.R_v
            Kg = np.linalg.solve(S, C @ P).T
            IKC = np.eye(self.nx) - Kg @ C
            P = IKC @ P @ IKC.T + Kg @ self.R_v @ Kg.T
            P = A[0] @ P @ A[0].T + self.Q_w
            self.x_bar, self.P_bar = np.clip(Xs[:, 1], self.x_lb, self.x_ub), 0.5 * (P + P.T)
            return ""
        ekf = self._ekf
        ekf.x, ekf.z, ekf.P = Xs[:, 0].copy(), Zs[:, 0].copy(), self.P_bar.copy()
        try:
            ekf.update(self._Y[0], self._U[0])
            ekf.predict(self._U[1])
            if not (np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))):
                raise RuntimeError("non-finite EKF step")
            self.x_bar, self.P_bar = ekf.x.copy(), 0.5 * (ekf.P + ekf.P.T)
            note = ""
        except Exception as err:  # keep the previous solution's estimate
            self.x_bar = np.clip(Xs[:, 1] if Xs.shape[1] > 1 else Xs[:, 0], self.x_lb,
                                 self.x_ub)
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
        notes = []
        # the prediction of this sample from the previous estimate (= the new interval's
        # initial guess); the first sample has no interval
        if self._started:
            Xc_new, Zc_new = self._simulate(self.x, self.z, u)
            x_pred, z_pred = Xc_new[:, -1], Zc_new[:, -1]
        else:
            x_pred = self.x_bar.copy()
            try:
                z_pred = self.model.consistent_algebraic(x_pred, u, self.z)
            except Exception:
                z_pred = self.z.copy()
        y_pred = np.asarray(self._meas_fn(x_pred, z_pred, u)[0]).ravel()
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
            self.x_bar = x_pred.copy()
            self.P_bar = self._prior_n1(u)
        w0 = self._initial_guess(slide, n, x_pred, z_pred, Xc_new if self._started else None,
                                 Zc_new if self._started else None)
        par = self._parameters(n, z_pred)
        t0 = time.perf_counter()
        sol, stats, err = None, {}, ""
        try:
            args = {"x0": w0, "p": par, "lbx": self._lbx, "ubx": self._ubx,
                    "lbg": self._lbg, "ubg": self._ubg}
            if self._lam is not None:  # warm start: the shifted multipliers, barrier small
                args["lam_x0"] = self._shift(self._lam[0], self.nx + self.nz, self._nb, slide)
                args["lam_g0"] = self._shift(self._lam[1], self.nz, self._ng_blk, slide)
                sol = self._solver_warm(**args)
            else:
                sol = self._solver(**args)
        except Exception as exc:  # recorded, EKF fallback
            err = " ".join(str(exc).split())[:200]
        elapsed = time.perf_counter() - t0
        try:
            stats = dict((self._solver if self._lam is None else self._solver_warm).stats())
        except Exception:
            stats = {}
        status = str(stats.get("return_status", "exception: " + err if err else "unknown"))
        iters = int(stats.get("iter_count", 0))
        ok = sol is not None and status in _SOLVED
        P_pred_S = None
        if ok:
            try:
                w = np.asarray(sol["x"]).ravel()
                Xs, Zs = (np.asarray(m) for m in self._traj_fn(w))
                if not (np.all(np.isfinite(w)) and np.all(np.isfinite(Xs))):
                    raise RuntimeError("non-finite solution")
                A, Cs = self._linearize(w, n, Xs, Zs)
                P, S = self._riccati(A, Cs)
                if not np.all(np.isfinite(P)):
                    raise RuntimeError("non-finite covariance")
                self._w, self._lin = w, (A, Cs)
                self._lam = (np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
                self.x, self.z, self.P = Xs[:, n - 1].copy(), Zs[:, n - 1].copy(), P
                P_pred_S = S
            except Exception as exc:
                ok = False
                status = f"{status}; post-processing failed: {' '.join(str(exc).split())[:120]}"
        if not ok:
            self.failed_solves += 1
            P_pred_S = self._fallback(y, u)
            self._w, self._lin, self._lam = w0, None, None
            status = f"fallback (EKF): {status}"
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

    def _prior_n1(self, u: np.ndarray) -> np.ndarray:
        """``N = 1``: the window-start prior is the EKF prediction of the last estimate."""
        ekf = self._ekf
        ekf.x, ekf.z, ekf.P = self.x.copy(), self.z.copy(), self.P.copy()
        try:
            ekf.predict(u)
            self.x_bar = ekf.x.copy()
            return 0.5 * (ekf.P + ekf.P.T)
        except Exception:
            return self.P + self.Q_w

    def _fallback(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """EKF predict (from the previous estimate) + update; returns S."""
        ekf = self._ekf
        ekf.x, ekf.z, ekf.P = self.x.copy(), self.z.copy(), self.P.copy()
        S = np.full((self.ny, self.ny), np.nan)
        try:
            if self._started:
                ekf.predict(u)
            _, hx, hz, gx, gz = (np.asarray(m) for m in self._meas_fn(
                ekf.x, self.model.consistent_algebraic(ekf.x, u, ekf.z), u))
            C = hx - hz @ np.linalg.solve(gz, gx) if self.nz else hx
            S = C @ ekf.P @ C.T + self.R_v
            ekf.update(y, u)
            if np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P)):
                self.x, self.z, self.P = ekf.x.copy(), ekf.z.copy(), ekf.P.copy()
        except Exception:  # keep the previous estimate, grow P
            self.P = self.P + self.Q_w
        ekf.innovations.clear()
        return S

    def _initial_guess(self, slide: bool, n: int, x_pred: np.ndarray, z_pred: np.ndarray,
                       Xc_new: np.ndarray | None, Zc_new: np.ndarray | None) -> np.ndarray:
        nx, nz, K, N = self.nx, self.nz, self._K, self.N
        if self._w is None:  # first sample
            w = np.empty(self._nw)
            w[:nx], w[nx:nx + nz] = np.clip(x_pred, self.x_lb, self.x_ub), z_pred
        else:
            w = self._w.copy()
            if slide and N > 1:  # drop the oldest sample
                Xs, Zs = (np.asarray(m) for m in self._traj_fn(w))
                w[:nx], w[nx:nx + nz] = Xs[:, 1], Zs[:, 1]
                for i in range(1, N - 1):
                    w[self._block(i)] = self._w[self._block(i + 1)]
            elif N == 1:
                w[:nx], w[nx:nx + nz] = np.clip(x_pred, self.x_lb, self.x_ub), z_pred
        if N > 1 and n > 1 and Xc_new is not None:
            blk = np.concatenate([np.clip(Xc_new, self.x_lb[:, None], self.x_ub[:, None]
                                          ).ravel(order="F"), Zc_new.ravel(order="F"),
                                  np.zeros(nx)])
            w[self._block(n - 1)] = blk
        held = np.concatenate([np.tile(np.clip(x_pred, self.x_lb, self.x_ub), K),
                               np.tile(z_pred, K), np.zeros(nx)])
        for i in range(n, N):  # masked intervals: held at the newest state
            w[self._block(i)] = held
        return w

    def _parameters(self, n: int, z_ref: np.ndarray) -> np.ndarray:
        N = self.N
        Y = np.zeros((N, self.ny))
        U = np.tile(self._U[-1], (N, 1))
        Y[:n], U[:n] = self._Y, self._U
        mask = (np.arange(N) < n).astype(float)
        Lp = _inv_factor(self.P_bar)
        return np.concatenate([self.x_bar, Lp.ravel(order="F"), Y.ravel(), U.ravel(), mask,
                               z_ref])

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
        ``"window"`` (samples) and ``"failed solves"``; NaN before the first sample."""
        last = self._last
        nu, S = last.get("innovation"), last.get("S")
        out: dict[str, float | str] = {}
        nan = float("nan")
        for i, name in enumerate(self.measured):
            out[f"innovation {name}"] = float(nu[i]) if nu is not None else nan
        ok = nu is not None and S is not None and np.all(np.isfinite(S))
        out["NIS"] = float(nu @ np.linalg.solve(S, nu)) if ok else nan
        for i, name in enumerate(self.measured):
            out[f"innovation std {name}"] = float(np.sqrt(S[i, i])) if ok else nan
        out["iterations"] = float(last.get("iterations", nan))
        out["solve time [s]"] = float(last.get("solve_time", nan))
        out["status"] = str(last.get("status", ""))
        out["objective"] = float(last.get("objective", nan))
        out["window"] = float(last.get("window", 0))
        out["failed solves"] = float(self.failed_solves)
        return out

    # ----- checkpoints --------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """Everything :meth:`observe` depends on besides the model (copies): estimate,
        covariance, arrival prior, the window's data, the warm start, histories."""
        return {"x": self.x.copy(), "z": self.z.copy(), "P": self.P.copy(),
                "x_bar": self.x_bar.copy(), "P_bar": self.P_bar.copy(),
                "Y": self._Y.copy(), "U": self._U.copy(),
                "w": None if self._w is None else self._w.copy(),
                "lam_x": None if self._lam is None else self._lam[0].copy(),
                "lam_g": None if self._lam is None else self._lam[1].copy(),
                "A": None if self._lin is None else np.array(self._lin[0]).reshape(
                    -1, self.nx, self.nx),
                "C": None if self._lin is None else np.array(self._lin[1]).reshape(
                    -1, self.ny, self.nx),
                "started": bool(self._started),
                "innovations": np.array(self.innovations, dtype=float).reshape(
                    len(self.innovations), self.ny),
                "statuses": list(self.statuses), "iterations": list(self.iterations),
                "solve_times": list(self.solve_times),
                "failed_solves": int(self.failed_solves)}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` snapshot (shapes and finiteness checked first)."""
        nx, nz = self.nx, self.nz
        x = np.ravel(np.asarray(state["x"], dtype=float))
        z = np.ravel(np.asarray(state["z"], dtype=float))
        xb = np.ravel(np.asarray(state["x_bar"], dtype=float))
        P = np.asarray(state["P"], dtype=float)
        Pb = np.asarray(state["P_bar"], dtype=float)
        Y = np.asarray(state["Y"], dtype=float).reshape(-1, self.ny)
        U = np.asarray(state["U"], dtype=float).reshape(-1, self.nu)
        w = None if state.get("w") is None else np.ravel(np.asarray(state["w"], dtype=float))
        if (x.size != nx or z.size != nz or xb.size != nx or P.shape != (nx, nx)
                or Pb.shape != (nx, nx) or Y.shape[0] != U.shape[0] or Y.shape[0] > self.N
                or (w is not None and w.size != self._nw)):
            raise ValueError(f"MHE state: x, x_bar need {nx}, z {nz} entries, P and P_bar "
                             f"{nx}x{nx}, Y and U at most N = {self.N} rows each, w "
                             f"{self._nw} entries")
        lin = None
        if state.get("A") is not None and state.get("C") is not None:
            A = np.asarray(state["A"], dtype=float).reshape(-1, nx, nx)
            Cs = np.asarray(state["C"], dtype=float).reshape(-1, self.ny, nx)
            if A.shape[0] != Cs.shape[0] - 1:
                raise ValueError("MHE state: A needs one matrix fewer than C")
            lin = ([a.copy() for a in A], [c.copy() for c in Cs])
        lam = None
        if state.get("lam_x") is not None and state.get("lam_g") is not None:
            lam = (np.ravel(np.asarray(state["lam_x"], dtype=float)),
                   np.ravel(np.asarray(state["lam_g"], dtype=float)))
            if lam[0].size != self._nw or lam[1].size != self._lbg.size:
                raise ValueError(f"MHE state: lam_x needs {self._nw}, lam_g "
                                 f"{self._lbg.size} entries")
        arrays = [x, z, xb, P, Pb, Y, U] + (list(lam) if lam is not None else []) + (
            [w] if w is not None else []) + ([*lin[0], *lin[1]] if lin is not None else [])
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise ValueError("MHE state must be finite")
        innov = np.asarray(state.get("innovations", np.zeros((0, self.ny))),
                           dtype=float).reshape(-1, self.ny)
        self.x, self.z, self.P, self.x_bar, self.P_bar = x.copy(), z.copy(), P.copy(), \
            xb.copy(), Pb.copy()
        self._Y, self._U, self._w = Y.copy(), U.copy(), None if w is None else w.copy()
        self._lin, self._lam = lin, lam
        self._started = bool(state["started"])
        self.innovations = [row.copy() for row in innov]
        self.statuses = [str(s) for s in state.get("statuses", [])]
        self.iterations = [int(i) for i in state.get("iterations", [])]
        self.solve_times = [float(t) for t in state.get("solve_times", [])]
        self.failed_solves = int(state.get("failed_solves", 0))
        self._last = {}
