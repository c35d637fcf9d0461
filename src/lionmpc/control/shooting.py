"""Sequential (single-shooting) transcription: the paper's method.

The decision variables are the m free moves only (plus slacks of soft output
bounds). Every evaluation of the objective and constraints integrates the DAE over
the horizon with a CasADi integrator (IDAS by default), and CasADi supplies exact
first derivatives through the integrator's forward/adjoint sensitivities. The
Hessian of the Lagrangian is approximated by BFGS (limited memory), which avoids
second-order sensitivities of IDAS.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from lionmpc.control.problem import ResolvedProblem
from lionmpc.control.transcription import StepSolution, Transcription, expand_plan
from lionmpc.models.dae import DAEModel
from lionmpc.models.simulator import make_integrator


class SingleShooting(Transcription):
    """Single shooting over an inner DAE solve (paper Formulation II).

    The output bounds hold at the constraint points of
    :meth:`~lionmpc.control.problem.ResolvedProblem.constraint_points`: the integrator
    reports the state at ``j dt / n`` (j = 1..n) of each interval, and the right limit
    after each input change (interval start, i < m) comes from a Newton solve of
    ``g(x, z, U_i) = 0`` inside the NLP (CasADi ``rootfinder``, derivatives by the
    implicit function theorem); every other output point (interior and interval end)
    takes its algebraic state from the same Newton solve, started from the integrator's.
    """

    def __init__(self, model: DAEModel, problem: ResolvedProblem) -> None:
        super().__init__(model, problem)
        cfg = self.config
        nx, nz, nu, p, m = model.nx, model.nz, model.nu, cfg.p, cfg.m
        ns = cfg.constraint_substeps
        grid = cfg.dt * np.arange(1, ns + 1) / ns
        F = make_integrator(model, grid if ns > 1 else cfg.dt, cfg.integrator,
                            name=f"{model.name}_pred")
        h = model.output_function
        zsolve = None
        # The algebraic states at every output time come from a Newton solve of
        # g(X_j, z, u) = 0 (z is a function of (x, u): index 1), never from the
        # integrator's zf: CasADi's IDAS adjoint fails (IDA_ERR_FAIL in the backward
        # problem) for seeds on zf at interior grid points, and in CasADi 3.8.1 (the
        # version PyBaMM pins) the reverse-mode derivative of zf with respect to p is
        # silently zero at the final time too (measured: d zf/d p = 1 forward, 1.4e-19
        # reverse, on z = x + u), which made IPOPT stop at a wrong optimum.
        if nz:
            G = ca.Function("g", [model.z, ca.vertcat(model.x, model.u)], [model.alg])
            # error_on_fail: a right-limit z that did not converge must fail the NLP
            # evaluation (a failed step with its reason), not enter the constraints
            zsolve = ca.rootfinder(f"{model.name}_zstart", "newton", G,
                                   {"abstol": 1e-10, "max_iter": 30, "error_on_fail": True})

        Us = ca.MX.sym("U", nu, m)  # scaled moves
        scale = ca.DM(problem.u_scale)
        U = ca.diag(scale) @ Us
        x = ca.MX.sym("x0", nx)
        z = ca.MX.sym("z0", nz)
        u_prev = ca.MX.sym("u_prev", nu)
        v_set = ca.MX.sym("v_set", cfg.n_v, p)
        bias = ca.MX.sym("y_bias", len(problem.bounded_outputs))

        J = self._move_cost(U, u_prev)
        items, y_pred, y_con = [], [], []
        xk, zk = x, z
        for i in range(p):
            ui = U[:, min(i, m - 1)]
            if i < m:  # right limit just after the input change
                z_start = zsolve(zk, ca.vertcat(xk, ui)) if zsolve is not None else zk
                y0 = h(xk, z_start, ui)
                items += self._bound_items(y0, bias, (i, 0))
                y_con.append(y0.T)
                zk = z_start
            res = F(x0=xk, z0=zk, p=ui)
            X, Z = res["xf"], res["zf"]
            Zs = [zsolve(Z[:, j], ca.vertcat(X[:, j], ui)) if zsolve is not None else Z[:, j]
                  for j in range(ns)]
            for j in range(ns):
                yj = h(X[:, j], Zs[j], ui)
                items += self._bound_items(yj, bias, (i, j + 1))
                y_con.append(yj.T)
            xk, zk = X[:, -1], Zs[-1]
            y = h(xk, zk, ui)
            y_pred.append(y.T)
            J += self._tracking_cost(y, v_set[:, i])

        s, penalty, g, lbg, ubg, gkeys = self._soft_rows(items, ca.MX)
        J += penalty
        w = ca.vertcat(ca.vec(Us), s)
        par = ca.vertcat(x, z, u_prev, ca.vec(v_set), bias)
        g_all = ca.vertcat(*g) if g else ca.MX(0, 1)
        nlp = {"x": w, "p": par, "f": cfg.cost_scale * J, "g": g_all}
        self._solver = ca.nlpsol(f"{model.name}_shooting", cfg.solver, nlp, self._nlp_options())
        self._predict = ca.Function("predict", [w, par],
                                    [ca.vertcat(*y_pred), ca.vertcat(*y_con)])
        self._set_constraints(lbg, ubg, 0, gkeys)  # every row is an output bound
        self._u_slice = slice(0, nu * m)
        self._slack_slice = slice(nu * m, nu * m + s.numel())
        us = problem.u_scale
        self._lbx = np.concatenate([np.tile(problem.u_lb / us, m), np.zeros(s.numel())])
        self._ubx = np.concatenate([np.tile(problem.u_ub / us, m), np.full(s.numel(), np.inf)])
        self._n_slack = s.numel()
        # one slack per bound row when soft (keys as their rows'); none when hard
        xkeys = [(i, "u", e) for i in range(m) for e in range(nu)] + (gkeys if s.numel() else [])
        self._x_shift = self._shift_map(xkeys)
        self._g_keys = gkeys
        self._g_shift = self._shift_map(gkeys)
        self._t_con = problem.constraint_times()

    def _default_solver_options(self) -> dict[str, Any]:
        if self.config.solver == "ipopt":
            # bound_relax_factor 0: IPOPT otherwise returns plans up to 1e-8 (scaled)
            # outside the input bounds
            return {"ipopt.hessian_approximation": "limited-memory",
                    "ipopt.bound_relax_factor": 0.0, "ipopt.honor_original_bounds": "yes"}
        # qpOASES, not qrqp, for the SQP's subproblems: with one slack per constraint row
        # the QPs are degenerate (every slack at its bound with its multiplier equal to
        # the penalty); qrqp then stalls on zero-length steps and returns steps outside
        # the input bounds (64.5 A/m^2 for a 63 A/m^2 bound on the P2D, every step
        # failing from SOC 0), and once reported a false success 6 A/m^2 below the
        # optimum. qpOASES solved all 24 P2D test problems (IV/V, m = 1/4, 3C/8C,
        # SOC 0/50/99 %) with the plan inside the bounds.
        return {"hessian_approximation": "limited-memory", "qpsol": "qpoases",
                "qpsol_options": {"printLevel": "none", "error_on_fail": False}}

    def initial_guess(self, u_prev: np.ndarray, warm: StepSolution | None) -> np.ndarray:
        """Shifted previous plan (or ``u_prev`` held), clipped to the input bounds; the
        slacks shifted with it."""
        cfg, prob = self.config, self.problem
        if warm is not None and warm.U is not None:
            U = np.vstack([warm.U[1:cfg.m + 1], warm.U[-1:]])[: cfg.m]
        else:
            U = np.tile(np.ravel(u_prev), (cfg.m, 1))
        U = np.clip(U, prob.u_lb, prob.u_ub)
        s0 = np.zeros(self._n_slack)
        if warm is not None and warm.w is not None and warm.w.size == self._lbx.size:
            shifted = self._apply_shift(warm.w, self._x_shift)
            s0 = np.maximum(shifted[self._slack_slice], 0.0)
        return np.concatenate([(U / prob.u_scale).ravel(), s0])

    def solve(
        self, x0: np.ndarray, z0: np.ndarray, u_prev: np.ndarray, v_set: np.ndarray,
        warm: StepSolution | None = None, y_bias: np.ndarray | None = None,
        backoff: np.ndarray | None = None,
    ) -> StepSolution:
        cfg, nu = self.config, self.model.nu
        lbg, ubg = self.constraint_bounds(backoff)
        ny = len(self.model.outputs)
        u_prev = np.ravel(np.asarray(u_prev, dtype=float))
        # v_set (p, n_v) row by row: the NLP's ca.vec of its (n_v, p) setpoint symbol
        par = np.concatenate([np.ravel(x0), np.ravel(z0), u_prev,
                              np.asarray(v_set, dtype=float).ravel(), self._bias(y_bias)])
        w0 = self.initial_guess(u_prev, warm)
        args: dict[str, Any] = {"x0": w0, "p": par, "lbx": self._lbx, "ubx": self._ubx,
                                "lbg": lbg, "ubg": ubg}
        self._dual_guess(warm, args)
        sol, stats, elapsed, err = self._run_solver(self._solver, args)
        if sol is None and warm is not None:
            # The warm start's plan made the model fail (IDAS, e.g. at 8C a held plan
            # leaves the domain): retry once from the safe input, without multipliers.
            w0 = np.concatenate([np.tile(self.problem.u_safe / self.problem.u_scale, cfg.m),
                                 np.zeros(self._n_slack)])
            retry = {k: v for k, v in args.items() if k not in ("lam_x0", "lam_g0")}
            retry["x0"] = w0
            sol, stats, extra, err2 = self._run_solver(self._solver, retry)
            elapsed += extra
            err = f"{err}; retry from the safe input: {err2}" if sol is None else None
        if sol is None:
            U = expand_plan(w0[self._u_slice].reshape(cfg.m, nu) * self.problem.u_scale, cfg.p)
            return StepSolution(U=U, y_pred=np.full((cfg.p, ny), np.nan),
                                success=False, status=f"exception: {err}",
                                iterations=int(stats.get("iter_count", 0)),
                                solve_time=elapsed, objective=np.nan, max_slack=np.nan)
        w = np.asarray(sol["x"]).ravel()
        U = expand_plan(w[self._u_slice].reshape(cfg.m, nu) * self.problem.u_scale, cfg.p)
        try:
            y_pred, y_con = (np.asarray(a) for a in self._predict(w, par))
        except RuntimeError:
            y_pred = np.full((cfg.p, ny), np.nan)
            y_con = np.full((self._t_con.size, ny), np.nan)
        slack = w[self._slack_slice]
        return StepSolution(
            U=U, y_pred=y_pred, success=bool(stats.get("success", False)),
            status=str(stats.get("return_status", "unknown")),
            iterations=int(stats.get("iter_count", 0)), solve_time=elapsed,
            objective=float(sol["f"]) / cfg.cost_scale,
            max_slack=max(float(slack.max()), 0.0) if slack.size else 0.0,
            w=w, lam_x=np.asarray(sol["lam_x"]).ravel(), lam_g=np.asarray(sol["lam_g"]).ravel(),
            t_con=self._t_con, y_con=y_con,
        )
