"""The NLP of :class:`~lionmpc.estimation.mhe.MovingHorizonEstimator` (see its module
docstring): Radau collocation of the DAE over the window, the masked growing window,
the interval map solved by Newton's method (the prediction) and its Jacobians."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from lionmpc.models.simulator import make_integrator

if TYPE_CHECKING:
    from lionmpc.estimation.mhe import MovingHorizonEstimator


def inv_factor(P: np.ndarray) -> np.ndarray:
    """``L`` with ``L' L = P^-1`` (symmetrized; eigenvalues floored at 1e-14 max)."""
    P = 0.5 * (P + P.T)
    try:
        Lc = np.linalg.cholesky(P)
        return np.linalg.solve(Lc, np.eye(P.shape[0]))
    except np.linalg.LinAlgError:
        ev, V = np.linalg.eigh(P)
        ev = np.maximum(ev, 1e-14 * max(float(ev.max()), 1e-300))
        return (V / np.sqrt(ev)).T



def kalman_update(P: np.ndarray, C: np.ndarray, R: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The EKF's covariance update (Joseph form) with output Jacobian ``C``: returns
    the updated ``P`` and the innovation covariance ``S = C P C' + R``."""
    S = C @ P @ C.T + R
    K = np.linalg.solve(S, C @ P).T
    IKC = np.eye(P.shape[0]) - K @ C
    return IKC @ P @ IKC.T + K @ R @ K.T, S


def riccati(P0: np.ndarray, A: list[np.ndarray], Cs: list[np.ndarray], Q: np.ndarray,
            R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The EKF recursion from ``P0`` (prior at the window start) through the window:
    update with ``C_0``, then predict with ``A_j`` and update with ``C_j``. Returns the
    covariance at the window end and the innovation covariance of its last sample."""
    P, S = P0.copy(), None
    for j, Cj in enumerate(Cs):
        if j > 0:
            P = A[j - 1] @ P @ A[j - 1].T + Q
        P, S = kalman_update(P, Cj, R)
    return 0.5 * (P + P.T), S


class WindowNLP:
    """The window NLP of an estimator (built once for its ``N``), with the helpers that
    work on its decision vector ``w``: ``[x_0, z_0, block_1, ..., block_{N-1}]``, block
    ``i`` holding interval i's collocation states (``nx x K``, ``nz x K``, K nodes, column
    by column) and its process noise ``w_i``. Parameters: ``[x_bar, vec(L_P), vec(Y),
    vec(U), mask, z_ref]`` with ``L_P' L_P = P^-1``."""

    def __init__(self, est: MovingHorizonEstimator) -> None:
        self.model, self.N, self.dt = est.model, est.N, est.dt
        self.nx, self.nz, self.nu, self.ny = est.nx, est.nz, est.nu, est.ny
        self.degree, self.elements = est.degree, est.elements
        self.measured, self.Q_w, self.R_v = est.measured, est.Q_w, est.R_v
        self.x_lb, self.x_ub = est.x_lb, est.x_ub
        self.max_iter, self.tol, self.solver_options = est.max_iter, est.tol, \
            est.solver_options
        self.options = est.options
        self._build()
        tau = np.asarray(ca.collocation_points(self.degree, "radau"))
        h = self.dt / self.elements
        grid = np.concatenate([e * h + h * tau for e in range(self.elements)])
        self._guess_F = make_integrator(self.model, grid, self.options,
                                        name=f"{self.model.name}_mhe_g")

    def _build(self) -> None:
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
        Lq = ca.DM(inv_factor(self.Q_w))
        Lr = ca.DM(inv_factor(self.R_v))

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
        self.interval_A = ca.Function("mhe_interval_A", [xm, Xm, Zm, um],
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
        self.nb = (nx + nz) * K + nx  # entries per interval block
        self.K = K
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": self.max_iter, "ipopt.tol": self.tol,
                "ipopt.acceptable_tol": 1e-6, "error_on_fail": False,
                "ipopt.mu_strategy": "adaptive", "ipopt.mu_init": 1e-6,
                "ipopt.warm_start_init_point": "yes",
                "ipopt.warm_start_bound_push": 1e-8, "ipopt.warm_start_mult_bound_push": 1e-8,
                "ipopt.mumps_pivot_order": 0, "ipopt.mumps_mem_percent": 5}
        opts.update(self.solver_options)
        nlp = {"x": w, "p": par, "f": J, "g": ca.vertcat(*g)}
        # one solver, always started from the given point with a small barrier: from the
        # shifted primal-dual solution 3-5 iterations per P2D sample (5-10 with IPOPT's
        # default start), and fewer from the first guess too (6 against 10 on the P2D,
        # 4-5 against 9-12 on the thin film)
        self.solver = ca.nlpsol(f"{model.name}_mhe", "ipopt", nlp, opts)
        self.ng_blk = (nx + nz) * K
        self.traj_fn = ca.Function("mhe_traj", [w], [ca.horzcat(*xs_fn_out),
                                                      ca.horzcat(*zs_fn_out)])
        self.meas_fn = ca.Function(
            "mhe_meas", [model.x, model.z, model.u],
            [y_all, ca.jacobian(y_all, model.x), ca.jacobian(y_all, model.z),
             ca.jacobian(model.alg, model.x), ca.jacobian(model.alg, model.z)])
        ng = int(ca.vertcat(*g).numel())
        self.lbg = self.ubg = np.zeros(ng)
        inf = np.inf
        lbx = [self.x_lb, np.full(nz, -inf)]
        ubx = [self.x_ub, np.full(nz, inf)]
        for _ in range(1, N):
            lbx += [np.tile(self.x_lb, K), np.full(nz * K + nx, -inf)]
            ubx += [np.tile(self.x_ub, K), np.full(nz * K + nx, inf)]
        self.lbx, self.ubx = np.concatenate(lbx), np.concatenate(ubx)
        self.nw = int(w.numel())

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

    def block(self, i: int) -> slice:
        """Slice of interval ``i`` (1..N-1) in the decision vector."""
        s = self.nx + self.nz + (i - 1) * self.nb
        return slice(s, s + self.nb)

    def simulate(self, x: np.ndarray, z: np.ndarray, u: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Nodes ``(Xc, Zc)`` (nx x K, nz x K) of one interval from ``x`` under ``u``:
        the collocation equations solved by Newton's method (the NLP's own
        discretization); an IDAS simulation if Newton fails; the held state if both
        fail."""
        nx, nz, K = self.nx, self.nz, self.K
        held = (np.tile(x[:, None], (1, K)), np.tile(z[:, None], (1, K)))
        try:
            zc = self.model.consistent_algebraic(x, u, z)
        except Exception:  # a failed guess only costs iterations
            return held
        xu = np.concatenate([x, u])
        V0 = np.concatenate([np.tile(x, K), np.tile(zc, K)])
        try:
            V = np.asarray(self._interval_solve(V0, xu)).ravel()
            r = np.asarray(self._interval_res(V, xu)).ravel()
        except Exception:  # try IDAS below
            V = r = np.full(1, np.nan)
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

    def shift(self, v: np.ndarray, head: int, blk: int, slide: bool) -> np.ndarray:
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

    def linearize(self, w: np.ndarray, U: np.ndarray, n: int, Xs: np.ndarray,
                  Zs: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Interval Jacobians ``A_i`` (i = 1..n-1) and output Jacobians ``C_j``
        (j = 0..n-1) along the trajectory in ``w``."""
        nx, nz, K = self.nx, self.nz, self.K
        A, Cs = [], []
        for j in range(n):
            u = U[j]
            if j > 0:
                blk = w[self.block(j)]
                Xc = blk[:nx * K].reshape(nx, K, order="F")
                Zc = blk[nx * K:(nx + nz) * K].reshape(nz, K, order="F")
                A.append(np.asarray(self.interval_A(Xs[:, j - 1], Xc, Zc, u)))
            _, hx, hz, gx, gz = (np.asarray(m) for m in self.meas_fn(Xs[:, j], Zs[:, j], u))
            Cs.append(hx - hz @ np.linalg.solve(gz, gx) if nz else hx)
        return A, Cs

    def initial_guess(self, w_prev: np.ndarray | None, slide: bool, n: int,
                      x_pred: np.ndarray, z_pred: np.ndarray, Xc_new: np.ndarray | None,
                      Zc_new: np.ndarray | None) -> np.ndarray:
        """The decision vector to start from: ``w_prev`` (the last solution) shifted by
        one sample if the window slid, interval ``n - 1`` (the newest) from the
        prediction ``Xc_new, Zc_new``, masked intervals held at the prediction."""
        nx, nz, K, N = self.nx, self.nz, self.K, self.N
        held = np.concatenate([np.tile(np.clip(x_pred, self.x_lb, self.x_ub), K),
                               np.tile(z_pred, K), np.zeros(nx)])
        if w_prev is None:  # first sample (or no usable previous solution)
            w = np.concatenate([np.clip(x_pred, self.x_lb, self.x_ub), z_pred,
                                np.tile(held, N - 1)])
        else:
            w = w_prev.copy()
            if slide and N > 1:  # drop the oldest sample
                Xs, Zs = (np.asarray(m) for m in self.traj_fn(w))
                w[:nx], w[nx:nx + nz] = Xs[:, 1], Zs[:, 1]
                for i in range(1, N - 1):
                    w[self.block(i)] = w_prev[self.block(i + 1)]
            elif N == 1:
                w[:nx], w[nx:nx + nz] = np.clip(x_pred, self.x_lb, self.x_ub), z_pred
        if N > 1 and n > 1 and Xc_new is not None:
            blk = np.concatenate([np.clip(Xc_new, self.x_lb[:, None], self.x_ub[:, None]
                                          ).ravel(order="F"), Zc_new.ravel(order="F"),
                                  np.zeros(nx)])
            w[self.block(n - 1)] = blk
        for i in range(n, N):  # masked intervals: held at the newest state
            w[self.block(i)] = held
        return w

    def parameters(self, x_bar: np.ndarray, P_bar: np.ndarray, Y_win: np.ndarray,
                   U_win: np.ndarray, z_ref: np.ndarray) -> np.ndarray:
        """The parameter vector for the window's ``n`` samples ``Y_win`` (n x ny) and
        inputs ``U_win`` (n x nu); the stages after them masked."""
        N, n = self.N, Y_win.shape[0]
        Y = np.zeros((N, self.ny))
        U = np.tile(U_win[-1], (N, 1))
        Y[:n], U[:n] = Y_win, U_win
        mask = (np.arange(N) < n).astype(float)
        Lp = inv_factor(P_bar)
        return np.concatenate([x_bar, Lp.ravel(order="F"), Y.ravel(), U.ravel(), mask, z_ref])
