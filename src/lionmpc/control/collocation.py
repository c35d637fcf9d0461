"""Simultaneous transcription: direct collocation (the paper's future work).

The states are decision variables too. Each sampling interval is split into
``collocation_elements`` finite elements; on each, the differential states are a
Lagrange polynomial through the element's start and ``collocation_degree`` Radau
points, and the DAE holds at the Radau points::

    sum_r C[r, j] X_r = h f(X_j, Z_j, u),    0 = g(X_j, Z_j, u),    j = 1..d
    X_start(next element) = X_end(this element)   (continuity; Radau: X_end = X_d)

The initial state is fixed to the measured one. The whole NLP is CasADi SX with
exact Hessians; IPOPT solves it.

Output bounds hold at the constraint points of
:meth:`~lionmpc.control.problem.ResolvedProblem.constraint_points`: the interval's
``n = constraint_substeps`` evenly spaced points are element ends (so
``collocation_elements`` is a multiple of n), where Radau's last node gives both x and
z; the right limit just after each input change (interval start, i < m) has its own
algebraic unknowns ``Z0_i`` with ``g(X_start, Z0_i, U_i) = 0``.

The initial guess at every sample is one simulation of the shifted previous plan
from the current state (IDAS on the collocation grid), or the previous solution
shifted by one interval (``warm_start="shift"``); the multipliers are shifted the same
way (``warm_start_duals``). The guess simulation's time is included in the reported
solve time.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.control.problem import ResolvedProblem
from lionmpc.control.transcription import StepSolution, Transcription, expand_plan
from lionmpc.models.dae import DAEModel
from lionmpc.models.simulator import make_integrator


class DirectCollocation(Transcription):
    """Direct Radau collocation over the horizon (simultaneous approach)."""

    def __init__(self, model: DAEModel, problem: ResolvedProblem) -> None:
        super().__init__(model, problem)
        cfg = self.config
        nx, nz, nu, p, m = model.nx, model.nz, model.nu, cfg.p, cfg.m
        d, ne = cfg.collocation_degree, cfg.collocation_elements
        h = cfg.dt / ne
        tau = ca.collocation_points(d, "radau")
        C, D, _ = ca.collocation_coeff(tau)
        C, D = np.asarray(C), np.asarray(D).ravel()
        f = model.dae_function
        out = model.output_function

        x0 = ca.SX.sym("x0", nx)
        u_prev = ca.SX.sym("u_prev", nu)
        v_set = ca.SX.sym("v_set", cfg.n_v, p)
        bias = ca.SX.sym("y_bias", len(problem.bounded_outputs))
        Us = ca.SX.sym("U", nu, m)
        U = ca.diag(ca.DM(problem.u_scale)) @ Us
        J = self._move_cost(U, u_prev)
        nsub = cfg.constraint_substeps
        el_per_point = ne // nsub

        g, lbg, ubg, gkeys = [], [], [], []
        items, y_pred, y_con = [], [], []
        Xk = x0
        n_points = p * ne * d
        Xc_all = ca.SX.sym("Xc", nx, n_points)
        Zc_all = ca.SX.sym("Zc", nz, n_points)
        Z0_all = ca.SX.sym("Z0", nz, m)  # algebraic states just after each input change
        col = 0
        for i in range(p):
            ui = U[:, min(i, m - 1)]
            if i < m:
                g.append(f(Xk, Z0_all[:, i], ui)[1])
                lbg += [0.0] * nz
                ubg += [0.0] * nz
                gkeys += [(i, "z0", r) for r in range(nz)]
                y0 = out(Xk, Z0_all[:, i], ui)
                items += self._bound_items(y0, bias, (i, 0))
                y_con.append(y0.T)
            for e in range(ne):
                Xc = Xc_all[:, col:col + d]
                Zc = Zc_all[:, col:col + d]
                Xs = ca.horzcat(Xk, Xc)
                for j in range(d):
                    ode, alg = f(Xc[:, j], Zc[:, j], ui)
                    g += [Xs @ C[:, j] - h * ode, alg]
                    lbg += [0.0] * (nx + nz)
                    ubg += [0.0] * (nx + nz)
                    gkeys += [(i, "col", e, j, r) for r in range(nx + nz)]
                Xk = Xs @ D
                col += d
                if (e + 1) % el_per_point == 0:  # a constraint point (element end)
                    ye = out(Xk, Zc[:, d - 1], ui)
                    items += self._bound_items(ye, bias, (i, (e + 1) // el_per_point))
                    y_con.append(ye.T)
            y = out(Xk, Zc_all[:, col - 1], ui)
            y_pred.append(y.T)
            J += self._tracking_cost(y, v_set[:, i])

        s, penalty, rows, lo, hi, bkeys = self._soft_rows(items, ca.SX)
        J += penalty
        first_bound_row = len(lbg)  # the bound rows follow the collocation equations
        g += rows
        lbg += lo
        ubg += hi
        gkeys += bkeys
        w = [ca.vec(Us), s, ca.vec(Xc_all), ca.vec(Zc_all), ca.vec(Z0_all)]
        wv = ca.vertcat(*w)
        par = ca.vertcat(x0, u_prev, ca.vec(v_set), bias)
        nlp = {"x": wv, "p": par, "f": cfg.cost_scale * J, "g": ca.vertcat(*g)}
        self._nlp = nlp  # kept for the KKT check of the compiled solver (control.compiled)
        self._solver = ca.nlpsol(f"{model.name}_collocation", cfg.solver, nlp,
                                 self._nlp_options())
        self._predict = ca.Function("predict", [wv, par],
                                    [ca.vertcat(*y_pred), ca.vertcat(*y_con)])
        self._set_constraints(lbg, ubg, first_bound_row, bkeys)
        n_u, n_s = nu * m, s.numel()
        self._u_slice = slice(0, n_u)
        self._slack_slice = slice(n_u, n_u + n_s)
        self._x_slice = slice(n_u + n_s, n_u + n_s + nx * n_points)
        self._z_slice = slice(self._x_slice.stop, self._x_slice.stop + nz * n_points)
        self._z0_slice = slice(self._z_slice.stop, self._z_slice.stop + nz * m)
        us = problem.u_scale
        inf = np.full(nx * n_points + nz * n_points + nz * m, np.inf)
        self._lbx = np.concatenate([np.tile(problem.u_lb / us, m), np.zeros(n_s), -inf])
        self._ubx = np.concatenate([np.tile(problem.u_ub / us, m), np.full(n_s, np.inf), inf])
        self._n_slack, self._n_points = n_s, n_points
        # shift maps: the states shift by one interval (ne * d columns); keys per entry
        k_int = ne * d
        xkeys: list = [(i, "u", r) for i in range(m) for r in range(nu)]
        xkeys += bkeys if n_s else []  # one slack per bound row when soft
        xkeys += [(c // k_int, "x", c % k_int, r) for c in range(n_points) for r in range(nx)]
        xkeys += [(c // k_int, "z", c % k_int, r) for c in range(n_points) for r in range(nz)]
        xkeys += [(i, "z0", r) for i in range(m) for r in range(nz)]
        self._x_shift = self._shift_map(xkeys)
        self._g_keys = gkeys
        self._g_shift = self._shift_map(gkeys)
        self._t_con = problem.constraint_times()
        # collocation times inside the horizon, for the initial-guess simulation
        t_el = np.concatenate([e * h + h * np.asarray(tau) for e in range(ne)])
        self._t_grid = np.concatenate([i * cfg.dt + t_el for i in range(p)])
        self._guess_F = make_integrator(model, self._t_grid[:ne * d], cfg.integrator,
                                        name=f"{model.name}_guess")

    def _default_solver_options(self) -> dict[str, Any]:
        if self.config.solver == "ipopt":
            # AMD ordering and a small MUMPS workspace: on these banded KKT systems the
            # default ordering and 1000 % workspace cost ~5x more per iteration.
            # The primal guess is a simulation, so start close to the barrier's end.
            # The adaptive barrier update: with the monotone one, the first sample at
            # which an output bound enters the horizon took > 100 iterations from the
            # warm start (8C, m = p = 4), against 8 with the adaptive one.
            return {"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6,
                    "ipopt.mu_strategy": "adaptive",
                    "ipopt.mumps_pivot_order": 0, "ipopt.mumps_mem_percent": 5}
        return {}

    def _guess(self, x0: np.ndarray, z0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Decision vector from a simulation of the plan ``U`` (p, nu) from ``x0``."""
        cfg, nx, nz = self.config, self.model.nx, self.model.nz
        ne, d = cfg.collocation_elements, cfg.collocation_degree
        X, Z = [], []
        x, z = np.ravel(x0), np.ravel(z0)
        for i in range(cfg.p):
            res = self._guess_F(x0=x, z0=z, p=U[i])
            Xi = np.asarray(res["xf"]).reshape(nx, ne * d, order="F")
            Zi = np.asarray(res["zf"]).reshape(nz, ne * d, order="F")
            X.append(Xi)
            Z.append(Zi)
            x, z = Xi[:, -1], Zi[:, -1]
        Xa, Za = np.hstack(X), np.hstack(Z)
        # right limits after each input change: the first collocation point's z is close
        Z0 = np.column_stack([Za[:, i * ne * d] for i in range(cfg.m)]) if nz else np.zeros(
            (0, cfg.m))
        us = self.problem.u_scale
        return np.concatenate([(U[: cfg.m] / us).ravel(), np.zeros(self._n_slack),
                               Xa.ravel(order="F"), Za.ravel(order="F"), Z0.ravel(order="F")])

    def _shifted(self, w_prev: np.ndarray, U0: np.ndarray) -> np.ndarray:
        """The previous solution shifted by one interval (last interval repeated)."""
        w = self._apply_shift(w_prev, self._x_shift)
        w[self._u_slice] = (U0[: self.config.m] / self.problem.u_scale).ravel()
        w[self._slack_slice] = np.maximum(w[self._slack_slice], 0.0)
        return w

    def solve(
        self, x0: np.ndarray, z0: np.ndarray, u_prev: np.ndarray, v_set: np.ndarray,
        warm: StepSolution | None = None, y_bias: np.ndarray | None = None,
        backoff: np.ndarray | None = None,
    ) -> StepSolution:
        cfg, prob, nu = self.config, self.problem, self.model.nu
        lbg, ubg = self.constraint_bounds(backoff)
        u_prev = np.ravel(np.asarray(u_prev, dtype=float))
        if warm is not None:
            U0 = np.vstack([warm.U[1:], warm.U[-1:]])
        else:
            U0 = np.tile(u_prev, (cfg.p, 1))
        U0 = np.clip(U0, prob.u_lb, prob.u_ub)
        # v_set (p, n_v) row by row: the NLP's ca.vec of its (n_v, p) setpoint symbol
        par = np.concatenate([np.ravel(x0), u_prev, np.asarray(v_set, dtype=float).ravel(),
                              self._bias(y_bias)])
        t0 = time.perf_counter()
        if warm is not None and warm.w is not None and self.config.warm_start == "shift":
            w0 = self._shifted(warm.w, U0)
        else:
            try:
                w0 = self._guess(x0, z0, U0)
            except RuntimeError:  # the guess simulation failed: start from constant states
                w0 = np.concatenate([(U0[: cfg.m] / prob.u_scale).ravel(),
                                     np.zeros(self._n_slack),
                                     np.tile(np.ravel(x0), self._n_points),
                                     np.tile(np.ravel(z0), self._n_points),
                                     np.tile(np.ravel(z0), cfg.m)])
        args = {"x0": w0, "p": par, "lbx": self._lbx, "ubx": self._ubx,
                "lbg": lbg, "ubg": ubg}
        self._dual_guess(warm, args)
        sol, stats, elapsed, err = self._run_solver(self._solver, args)
        elapsed = time.perf_counter() - t0  # the guess simulation counts too
        if sol is None:
            return StepSolution(U=U0, y_pred=np.full((cfg.p, len(self.model.outputs)), np.nan),
                                success=False, status=f"exception: {err}",
                                iterations=int(stats.get("iter_count", 0)), solve_time=elapsed,
                                objective=np.nan, max_slack=np.nan)
        w = np.asarray(sol["x"]).ravel()
        U = expand_plan(w[self._u_slice].reshape(cfg.m, nu) * prob.u_scale, cfg.p)
        slack = w[self._slack_slice]
        y_pred, y_con = (np.asarray(a) for a in self._predict(w, par))
        return StepSolution(
            U=U, y_pred=y_pred, t_con=self._t_con, y_con=y_con,
            success=bool(stats.get("success", False)),
            status=str(stats.get("return_status", "unknown")),
            iterations=int(stats.get("iter_count", 0)), solve_time=elapsed,
            objective=float(sol["f"]) / cfg.cost_scale,
            max_slack=max(float(slack.max()), 0.0) if slack.size else 0.0,
            w=w, lam_x=np.asarray(sol["lam_x"]).ravel(), lam_g=np.asarray(sol["lam_g"]).ravel(),
        )
