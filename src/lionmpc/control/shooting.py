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
    """Single shooting over an inner DAE solve (paper Formulation II)."""

    def __init__(self, model: DAEModel, problem: ResolvedProblem) -> None:
        super().__init__(model, problem)
        cfg = self.config
        nx, nz, nu, p, m = model.nx, model.nz, model.nu, cfg.p, cfg.m
        ns = cfg.constraint_substeps
        grid = cfg.dt * np.arange(1, ns + 1) / ns
        F = make_integrator(model, grid if ns > 1 else cfg.dt, cfg.integrator,
                            name=f"{model.name}_pred")
        h = model.output_function

        Us = ca.MX.sym("U", nu, m)  # scaled moves
        scale = ca.DM(problem.u_scale)
        U = ca.diag(scale) @ Us
        s, penalty = self._slack_terms(len(problem.bounded_outputs))
        x = ca.MX.sym("x0", nx)
        z = ca.MX.sym("z0", nz)
        u_prev = ca.MX.sym("u_prev", nu)
        v_set = ca.MX.sym("v_set", cfg.n_v, p)
        bias = ca.MX.sym("y_bias", len(problem.bounded_outputs))

        J = penalty + self._move_cost(U, u_prev)
        g, lbg, ubg, y_pred = [], [], [], []
        xk, zk = x, z
        for i in range(p):
            ui = U[:, min(i, m - 1)]
            res = F(x0=xk, z0=zk, p=ui)
            X, Z = res["xf"], res["zf"]
            for j in range(ns):
                yj = h(X[:, j], Z[:, j], ui)
                rows, lo, hi = self._bound_rows(yj, s, bias)
                g += rows
                lbg += lo
                ubg += hi
            xk, zk = X[:, -1], Z[:, -1]
            y = h(xk, zk, ui)
            y_pred.append(y.T)
            J += self._tracking_cost(y, v_set[:, i])

        w = ca.vertcat(ca.vec(Us), s)
        par = ca.vertcat(x, z, u_prev, ca.vec(v_set), bias)
        g_all = ca.vertcat(*g) if g else ca.MX(0, 1)
        nlp = {"x": w, "p": par, "f": cfg.cost_scale * J, "g": g_all}
        self._solver = ca.nlpsol(f"{model.name}_shooting", cfg.solver, nlp, self._nlp_options())
        self._predict = ca.Function("predict", [w, par], [ca.vertcat(*y_pred)])
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._u_slice = slice(0, nu * m)
        self._slack_slice = slice(nu * m, nu * m + s.numel())
        us = problem.u_scale
        self._lbx = np.concatenate([np.tile(problem.u_lb / us, m), np.zeros(s.numel())])
        self._ubx = np.concatenate([np.tile(problem.u_ub / us, m), np.full(s.numel(), np.inf)])
        self._n_slack = s.numel()

    def _default_solver_options(self) -> dict[str, Any]:
        if self.config.solver == "ipopt":
            return {"ipopt.hessian_approximation": "limited-memory"}
        return {"hessian_approximation": "limited-memory"}

    def initial_guess(self, u_prev: np.ndarray, warm: StepSolution | None) -> np.ndarray:
        """Shifted previous plan (or ``u_prev`` held), clipped to the input bounds."""
        cfg, prob = self.config, self.problem
        if warm is not None and warm.U is not None:
            U = np.vstack([warm.U[1:cfg.m + 1], warm.U[-1:]])[: cfg.m]
        else:
            U = np.tile(np.ravel(u_prev), (cfg.m, 1))
        U = np.clip(U, prob.u_lb, prob.u_ub)
        return np.concatenate([(U / prob.u_scale).ravel(), np.zeros(self._n_slack)])

    def solve(
        self, x0: np.ndarray, z0: np.ndarray, u_prev: np.ndarray, v_set: np.ndarray,
        warm: StepSolution | None = None, y_bias: np.ndarray | None = None,
    ) -> StepSolution:
        cfg, nu = self.config, self.model.nu
        u_prev = np.ravel(np.asarray(u_prev, dtype=float))
        par = np.concatenate([np.ravel(x0), np.ravel(z0), u_prev, np.asarray(v_set).T.ravel(),
                              self._bias(y_bias)])
        w0 = self.initial_guess(u_prev, warm)
        args: dict[str, Any] = {"x0": w0, "p": par, "lbx": self._lbx, "ubx": self._ubx,
                                "lbg": self._lbg, "ubg": self._ubg}
        sol, stats, elapsed, err = self._run_solver(self._solver, args)
        if sol is None:
            U = expand_plan(w0[self._u_slice].reshape(cfg.m, nu) * self.problem.u_scale, cfg.p)
            return StepSolution(U=U, y_pred=np.full((cfg.p, len(self.model.outputs)), np.nan),
                                success=False, status=f"exception: {err}",
                                iterations=int(stats.get("iter_count", 0)),
                                solve_time=elapsed, objective=np.nan, max_slack=np.nan)
        w = np.asarray(sol["x"]).ravel()
        U = expand_plan(w[self._u_slice].reshape(cfg.m, nu) * self.problem.u_scale, cfg.p)
        try:
            y_pred = np.asarray(self._predict(w, par))
        except RuntimeError:
            y_pred = np.full((cfg.p, len(self.model.outputs)), np.nan)
        slack = w[self._slack_slice]
        return StepSolution(
            U=U, y_pred=y_pred, success=bool(stats.get("success", False)),
            status=str(stats.get("return_status", "unknown")),
            iterations=int(stats.get("iter_count", 0)), solve_time=elapsed,
            objective=float(sol["f"]) / cfg.cost_scale,
            max_slack=float(slack.max()) if slack.size else 0.0,
            w=w, lam_x=np.asarray(sol["lam_x"]).ravel(), lam_g=np.asarray(sol["lam_g"]).ravel(),
        )
