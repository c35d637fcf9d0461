"""``DoMPCController``: a ``do_mpc.controller.MPC`` built from an :class:`NMPCConfig`, with
:class:`~lionmpc.control.NMPC`'s interface (the do-mpc baseline of
``benchmarks/bench_dompc.py``; the problem it builds and why is described there and in
docs/dompc.md). Loaded by file path by ``bench_dompc.py`` and by
tests/control/test_dompc_baseline.py.

Written against do-mpc 5.1.2 (the only version run), whose internals it uses
(``MPC._prepare_nlp``, ``prepare_nlp``/``nlp_cons``/``create_nlp``, ``opt_x_num``,
``solver_stats``): hence ``do-mpc>=5.1`` in the ``baselines`` extra.
"""

from __future__ import annotations

import contextlib
import time
import warnings
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.control import NMPCConfig
from lionmpc.control.collocation import DirectCollocation
from lionmpc.control.controller import ControlMove
from lionmpc.control.transcription import StepSolution, Transcription
from lionmpc.models.dae import DAEModel

#: the only values of these NMPCConfig fields ``DoMPCController`` supports (checked first)
_ONLY = {"constraint_substeps": 1, "output_correction": "off", "rti": False,
                "jit": False, "solver": "ipopt"}


@contextlib.contextmanager
def _quiet_dompc() -> Any:
    """do-mpc 5.1 calls numpy functions on CasADi values (CasADi 3.8's FutureWarning, in
    do-mpc's own code) and warns at import about features it was installed without;
    silenced here only, so lionmpc's warnings-as-errors tests still see everything else."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=FutureWarning, module="casadi")
        warnings.filterwarnings("ignore", category=UserWarning, module="do_mpc")
        yield


def lionmpc_ipopt_options(config: NMPCConfig) -> dict[str, Any]:
    """The IPOPT options lionmpc's collocation transcription passes for ``config``
    (``Transcription._nlp_options`` with ``DirectCollocation``'s defaults), without
    building its NLP."""
    ns = SimpleNamespace(config=config)
    ns._default_solver_options = lambda: DirectCollocation._default_solver_options(ns)
    return Transcription._nlp_options(ns)  # type: ignore[arg-type]


#: CasADi's per-callback timers of an nlpsol (``record_time``): the function evaluations
_EVAL_KEYS = ("t_wall_nlp_f", "t_wall_nlp_g", "t_wall_nlp_grad", "t_wall_nlp_grad_f",
              "t_wall_nlp_jac_g", "t_wall_nlp_hess_l")


def _solver_times(st: dict[str, Any]) -> tuple[float, float]:
    """(IPOPT's ``t_wall_total``, of it the function evaluations) [s] from ``stats()``."""
    return (float(st.get("t_wall_total", np.nan)),
            float(sum(st.get(k, 0.0) for k in _EVAL_KEYS)))


class DoMPCController:
    """A ``do_mpc.controller.MPC`` for an :class:`NMPCConfig` on a :class:`DAEModel`,
    with :class:`~lionmpc.control.NMPC`'s interface (``config``, ``problem``, ``model``,
    ``reset``, ``step``), so :func:`~lionmpc.control.run_closed_loop` runs it.

    Args:
        model: the controller's model.
        config: the problem; ``constraint_substeps = 1``, no output correction, IPOPT;
            controlled outputs must depend on ``x`` only (do-mpc's ``mterm`` sees only
            ``x``); a diagonal R.
        constraint_points: ``"lionmpc"`` (default: the right limit after each input
            change and each interval end, as lionmpc) or ``"do-mpc"`` (only do-mpc's
            ``set_nl_cons`` points, the right limits).
        ipopt: ``"lionmpc"`` (default: :func:`lionmpc_ipopt_options`) or ``"do-mpc"``
            (IPOPT's defaults with ``max_iter``, output suppressed).
        fix_unused: fix do-mpc's unused decision variables (the (deg + 1) nx "collocation
            points" of the initial state, which enter no constraint and no cost) at 0 by
            their bounds, so IPOPT removes them. Off by default (do-mpc as it is): left
            free they make the KKT matrix singular and IPOPT regularizes the Hessian at
            every iteration (``stats()["iterations"]["regularization_size"]`` 1e-4, 3e-5,
            ... against 0 for lionmpc's NLP). A diagnostic of the time difference.

    With m < p, do-mpc's start-of-interval rows also stand at the intervals i >= m, where
    the input does not change: they repeat the previous interval's end row (same x, u and
    algebraic equation), so the feasible set is lionmpc's; only a violated soft bound
    there would be penalized twice.

    Per step, ``self.timing`` gets ``(make_step wall, IPOPT t_wall_total, of it the
    function evaluations)`` [s] (the last two NaN/0 without ``record_time``).
    """

    def __init__(self, model: DAEModel, config: NMPCConfig, constraint_points: str = "lionmpc",
                 ipopt: str = "lionmpc", fix_unused: bool = False) -> None:
        with _quiet_dompc():
            self._build(model, config, constraint_points, ipopt, fix_unused)

    def _build(self, model: DAEModel, config: NMPCConfig, constraint_points: str,
               ipopt: str, fix_unused: bool) -> None:
        for name, allowed in _ONLY.items():
            if getattr(config, name) != allowed:
                raise ValueError(f"DoMPCController supports {name}={allowed!r} only, got "
                                 f"{getattr(config, name)!r}")
        if constraint_points not in ("lionmpc", "do-mpc"):
            raise ValueError(f"constraint_points must be 'lionmpc' or 'do-mpc', got "
                             f"{constraint_points!r}")
        if ipopt not in ("lionmpc", "do-mpc"):
            raise ValueError(f"ipopt must be 'lionmpc' or 'do-mpc', got {ipopt!r}")
        import do_mpc

        self.model, self.config = model, config
        self.problem = prob = config.resolve(model)
        if np.count_nonzero(prob.R - np.diag(np.diag(prob.R))):
            raise ValueError("DoMPCController needs a diagonal R (do-mpc's set_rterm)")
        nx, nz, nu, p, m = model.nx, model.nz, model.nu, config.p, config.m
        cs = config.cost_scale

        dm = do_mpc.model.Model("continuous", "SX")
        x = dm.set_variable("_x", "x", shape=(nx, 1))
        z = dm.set_variable("_z", "z", shape=(nz, 1))
        u = dm.set_variable("_u", "u", shape=(nu, 1))
        v_set = dm.set_variable("_tvp", "v_set", shape=(config.n_v, 1))
        ode, alg = model.dae_function(x, z, u)
        dm.set_rhs("x", ode)
        dm.set_alg("g", alg)
        dm.setup()
        # the cost and constraints in the set-up model's own symbols
        x, z, u, v_set = dm.x["x"], dm.z["z"], dm.u["u"], dm.tvp["v_set"]
        y = model.output_function(x, z, u)
        v = y[[int(i) for i in prob.controlled_index]]
        if ca.depends_on(v, ca.vertcat(z, u)):
            raise ValueError(f"controlled outputs {list(config.controlled)} depend on z or u:"
                             " do-mpc's terminal cost sees x only")

        mpc = do_mpc.controller.MPC(dm)
        mpc.settings.n_horizon = p
        mpc.settings.t_step = config.dt
        mpc.settings.n_robust = 0
        mpc.settings.state_discretization = "collocation"
        mpc.settings.collocation_type = "radau"
        mpc.settings.collocation_deg = config.collocation_degree
        mpc.settings.collocation_ni = config.collocation_elements
        mpc.settings.store_full_solution = False
        if ipopt == "lionmpc":
            mpc.settings.nlpsol_opts.update(lionmpc_ipopt_options(config))
        else:
            mpc.settings.nlpsol_opts.update({"ipopt.max_iter": config.max_iter,
                                             "ipopt.linear_solver": "mumps",
                                             **config.solver_options})
            mpc.settings.supress_ipopt_output()
        e = v - v_set
        track = cs * ca.mtimes([e.T, ca.DM(prob.Q), e])
        mpc.set_objective(lterm=track, mterm=track)
        # do-mpc's rterm weighs the *scaled* move (u / u_scale)
        mpc.set_rterm(u=cs * np.diag(prob.R) * prob.u_scale ** 2)
        mpc.scaling["_u", "u"] = prob.u_scale
        mpc.bounds["lower", "_u", "u"] = prob.u_lb
        mpc.bounds["upper", "_u", "u"] = prob.u_ub
        soft = config.soft_constraints
        penalty = cs * config.soft_penalty
        rows = []  # (name, index into y, sign, bound): sign * y <= sign * bound
        for j, idx in enumerate(prob.bounded_index):
            for side, bound in ((1.0, prob.y_ub[j]), (-1.0, prob.y_lb[j])):
                if np.isfinite(bound):
                    name = f"{prob.bounded_outputs[j]}_{'ub' if side > 0 else 'lb'}"
                    rows.append((name, int(idx), side, float(bound)))
        for name, idx, side, bound in rows:  # the right limits (do-mpc's own points)
            mpc.set_nl_cons(f"{name}_start", side * y[idx], ub=side * bound,
                            soft_constraint=soft, penalty_term_cons=penalty)
            if soft and constraint_points == "lionmpc":  # the end points' slacks
                mpc.set_nl_cons(f"{name}_end", ca.SX(0), ub=np.inf, soft_constraint=True,
                                penalty_term_cons=penalty)
        tvp = mpc.get_tvp_template()

        def tvp_fun(t_now: float) -> Any:
            for k in range(p + 1):
                tvp["_tvp", k, "v_set"] = prob.setpoint_at(t_now + k * config.dt)
            return tvp

        mpc.set_tvp_fun(tvp_fun)
        mpc.prepare_nlp()
        ox, oxu = mpc.opt_x, mpc.opt_x_unscaled
        h = model.output_function
        for k in range(p):
            if k >= m:  # moves after m are held
                mpc.nlp_cons.append(ox["_u", k, 0] - ox["_u", m - 1, 0])
                mpc.nlp_cons_lb.append(np.zeros(nu))
                mpc.nlp_cons_ub.append(np.zeros(nu))
            if constraint_points != "lionmpc":
                continue
            y_end = h(oxu["_x", k + 1, 0, -1], oxu["_z", k, 0, -1], oxu["_u", k, 0])
            for name, idx, side, bound in rows:
                expr = side * y_end[idx]
                if soft:
                    expr = expr - oxu["_eps", k, 0, f"{name}_end"]
                mpc.nlp_cons.append(expr)
                mpc.nlp_cons_lb.append(np.array([-np.inf]))
                mpc.nlp_cons_ub.append(np.array([side * bound]))
        mpc.create_nlp()
        if fix_unused:  # opt_x["_x", 0, 0, j], j < last: in no constraint, no cost
            used = ca.vertcat(mpc.nlp_obj, mpc.nlp_cons)
            for j in range(len(ox["_x", 0, 0]) - 1):
                if ca.depends_on(used, ox["_x", 0, 0, j]):
                    raise RuntimeError(f"do-mpc uses opt_x['_x', 0, 0, {j}]: not fixing it")
                mpc._lb_opt_x["_x", 0, 0, j] = 0.0
                mpc._ub_opt_x["_x", 0, 0, j] = 0.0
        self.mpc = mpc
        # the plan's outputs at the sample points and the slacks, from opt_x (unscaled)
        wx = ca.vertcat(mpc.opt_x)
        y_pred = ca.horzcat(*[h(oxu["_x", k + 1, 0, -1], oxu["_z", k, 0, -1],
                                oxu["_u", k, 0]) for k in range(p)]).T
        U = ca.horzcat(*[oxu["_u", k, 0] for k in range(p)]).T
        eps = ca.vertcat(*[oxu["_eps", k, 0] for k in range(p)]) if mpc.n_eps else ca.SX(0, 1)
        self._unpack = ca.Function("unpack", [wx], [U, y_pred, eps])
        self.timing: list[tuple[float, float, float]] = []
        self._fresh = True
        self._last_good: StepSolution | None = None
        self._since_good = 0

    def reset(self) -> None:
        """Forget the warm start: the next step starts from constant states."""
        self._fresh = True
        self._last_good = None
        self._since_good = 0
        self.mpc.reset_history()
        self.timing = []

    def step(self, t: float, x: np.ndarray, z: np.ndarray, u_prev: np.ndarray,
             y_meas: np.ndarray | None = None, covariance: np.ndarray | None = None,
             ) -> ControlMove:
        """One ``make_step`` from the estimate ``(x, z)`` at time ``t`` [s] (``z`` and
        ``u_prev`` are only the first step's initial guess and the move cost's
        reference); the same fallback rules as :class:`~lionmpc.control.NMPC`."""
        mpc, cfg, prob = self.mpc, self.config, self.problem
        mpc.t0 = t
        mpc.u0 = np.ravel(u_prev)
        if self._fresh:
            mpc.x0 = np.ravel(x)
            mpc.z0 = self.model.consistent_algebraic(x, u_prev, z)
            mpc.set_initial_guess()
            mpc.flags["initial_run"] = False
            self._fresh = False
        with _quiet_dompc():
            t0 = time.perf_counter()
            mpc.make_step(np.ravel(x))
            wall = time.perf_counter() - t0
        stats = mpc.solver_stats
        self.timing.append((wall, *_solver_times(stats)))
        U, y_pred, eps = (np.asarray(a) for a in self._unpack(mpc.opt_x_num.cat))
        vs = prob.setpoint_horizon(t)
        e = y_pred[:, prob.controlled_index] - vs
        slack = np.ravel(eps)
        obj = float(np.einsum("ij,jk,ik->", e, prob.Q, e)
                    + cfg.soft_penalty * slack.sum())
        sol = StepSolution(U=U, y_pred=y_pred, success=bool(stats.get("success", False)),
                           status=str(stats.get("return_status", "unknown")),
                           iterations=int(stats.get("iter_count", 0)), solve_time=wall,
                           objective=obj, max_slack=max(float(slack.max(initial=0.0)), 0.0))
        sol.plan_violation = float(max(np.max(prob.u_lb - U), np.max(U - prob.u_ub), 0.0))
        sol.deadline_missed = wall > cfg.deadline
        reason = ""
        if sol.deadline_missed or not sol.success:
            self._since_good += 1
            k = self._since_good
            reason = ("deadline missed" if sol.deadline_missed
                      else f"solver failed: {sol.status}")
            plan_left = self._last_good is not None and k < cfg.p
            u_c = self._last_good.U[k] if plan_left else prob.u_safe
        else:
            self._last_good, self._since_good = sol, 0
            u_c = U[0]
        u_out = np.clip(np.asarray(u_c, dtype=float), prob.u_lb, prob.u_ub)
        return ControlMove(u=u_out, solution=sol, fallback=bool(reason), reason=reason,
                           clipped=bool(np.any(np.abs(u_out - u_c) > 1e-6 * prob.u_scale)))
