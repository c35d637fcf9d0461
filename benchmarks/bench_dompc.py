"""do-mpc against lionmpc in one process: the same model, NLP, plant and closed loop.

The controller model of the P2D study (``P2DStudy().cells()[1]``, Table AIV, n_r = 4)
is put as it is (the same CasADi expressions of ``x``, ``z``, ``u``) into a
``do_mpc.model.Model`` (differential states ``x``, algebraic states ``z``, input ``u``)
and controlled by ``do_mpc.controller.MPC`` with the problem of lionmpc's
``P2DStudy(m_charge=4).config("IV")`` (Formulation IV, m = p = 4, dt = 30 s):

* discretization: do-mpc's orthogonal collocation, Radau, ``collocation_deg`` =
  ``NMPCConfig.collocation_degree`` (4) and ``collocation_ni`` =
  ``collocation_elements`` (1): lionmpc's direct-collocation defaults; ``n_horizon = p``,
  ``t_step = dt``; ``m < p`` holds the moves after m with equality rows (do-mpc has no
  control horizon); the input scaled by ``u_scale`` (``mpc.scaling``);
* cost: ``cost_scale * (SOC - 100)^2`` as do-mpc's ``lterm`` (at the interval starts
  x_0..x_{p-1}) and ``mterm`` (at x_p): lionmpc's sum over the ends x_1..x_p plus the
  constant term at the fixed x_0 (SOC depends on x only; checked), so the same optimum;
  R = 0 (``set_rterm``, scaled as do-mpc scales it);
* bounds: ``0 <= I_app <= I_max``; ``V_min <= V <= V_max`` at lionmpc's constraint
  points of :meth:`~lionmpc.control.problem.ResolvedProblem.constraint_points`
  (``constraint_substeps = 1``): the right limit just after each input change, which
  is exactly the point where do-mpc's ``set_nl_cons`` evaluates (interval start
  ``x_k``, do-mpc's algebraic unknowns at tau = 0, ``g(x_k, z, u_k) = 0``), and the end
  of each interval (``x_{k+1}`` with the algebraic unknowns at the last Radau point,
  tau = 1), which do-mpc does not constrain: those rows are added through do-mpc's
  ``prepare_nlp``/``nlp_cons``/``create_nlp``. Soft as lionmpc's (one slack per row,
  exact L1 penalty ``cost_scale * soft_penalty * s`` per V): do-mpc's own soft
  ``set_nl_cons`` for the start points; for the end points a soft ``set_nl_cons``
  with no bound provides the slack. ``constraint_points="do-mpc"`` leaves the end
  points out (do-mpc's own constraint set) to show what that changes; do-mpc's
  ``nl_cons_check_colloc_points=True`` is not used: it pairs x at Radau point j + 1
  with z at point j (do-mpc 5.1.2, ``MPC._prepare_nlp``), a point that is on no
  trajectory except at tau = 1;
* IPOPT with MUMPS and lionmpc's options (tol 1e-8, acceptable_tol 1e-6, adaptive
  barrier, mu_init 1e-6, warm-start pushes 1e-8, MUMPS AMD ordering with 5 % extra
  workspace, max_iter, max_wall_time = dt): :func:`lionmpc_ipopt_options`;
  ``ipopt="do-mpc"`` runs do-mpc's defaults instead (IPOPT's default options, MUMPS).
  Warm start: do-mpc's own (the previous solution and multipliers, unshifted).

Variants: ``do-mpc`` (the same problem, do-mpc as it is), ``do-mpc-own-points`` (do-mpc's
constraint points only: another problem), ``do-mpc-ipopt-defaults`` (the same problem,
do-mpc's IPOPT settings), ``do-mpc-fixed-unused`` (the same problem with do-mpc's unused
initial-interval variables fixed, ``fix_unused=True``: what IPOPT's Hessian
regularization, which they cause, costs).

Both controllers run the same closed loop (:func:`lionmpc.control.run_closed_loop`:
the study's plant, Table AIII with n_r = 10, the same start state, the state map
:class:`~lionmpc.estimation.state_map.P2DStateMap`; 3C charge from SOC 0 % to 99.5 %).
Per controller the script prints the median, p95 and max step (solve) time, the ratios
to lionmpc IPOPT collocation and to lionmpc SQP in the same process, IPOPT iterations,
do-mpc's overhead (``make_step`` wall time against its solver's ``t_wall_total``; for
lionmpc collocation: ``solve`` against IPOPT's ``t_wall_total``; the function evaluations
in it), and max |dU| per step against lionmpc collocation [A/m^2]. Section 1 runs each
controller's own closed loop (inputs, plant); section 2 times all of them in lockstep,
each solving at every sample of lionmpc collocation's loop (same estimate, own warm
start, rotating order), so a changing machine load hits all alike. The machine may be
loaded: read the ratios.

    python benchmarks/bench_dompc.py [--steps N] [--m M] [--hard] [--skip-variants]

Needs the optional extra ``baselines`` (``pip install -e '.[baselines]'``: do-mpc).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import time
import warnings
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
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


class _IpoptClock:
    """Wraps a lionmpc collocation transcription's ``solve`` to record IPOPT's own
    ``t_wall_total`` beside the transcription's solve time (``self.t``)."""

    def __init__(self, ctrl: NMPC) -> None:
        self.t: list[tuple[float, float, float]] = []
        tr = ctrl.transcription
        solve = tr.solve

        def timed(*a: Any, **k: Any) -> StepSolution:
            sol = solve(*a, **k)
            self.t.append((sol.solve_time, *_solver_times(tr._solver.stats())))
            return sol

        tr.solve = timed  # type: ignore[method-assign]


def stats(t: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(t)), "p95": float(np.percentile(t, 95)),
            "max": float(np.max(t))}


def _plant(study: Any, cells: tuple) -> tuple[Any, np.ndarray, np.ndarray, Any]:
    """The study's plant, its start state and the state map to the controller model."""
    from lionmpc.estimation.state_map import P2DStateMap
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
    from lionmpc.models.simulator import Simulator

    plant_cell, model_cell = cells
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    x0, z0 = plant_cell.initial_state(study.soc0)
    return plant, x0, z0, P2DStateMap(plant_cell, model_cell)


def charge_loop(ctrl: Any, study: Any, cells: tuple, n_steps: int) -> Any:
    """The study's closed loop (plant, start state, state map, SOC stop) for ``ctrl``."""
    plant, x0, z0, state_map = _plant(study, cells)

    def stop(y: dict[str, float]) -> bool:
        return y["SOC"] >= study.soc_stop

    return run_closed_loop(ctrl, plant, x0, z0, n_steps, u0=0.0, stop=stop,
                           estimator=state_map)


def lockstep(ctrls: dict[str, Any], ref: str, study: Any, cells: tuple,
             n_steps: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Every controller solves at every sample of the ``ref`` controller's closed loop
    from the same estimate (each with its own warm start; the order rotates per step),
    so the machine's load changes hit all alike. Returns per controller the solve times
    [s] and the inputs it would apply, shape (n, nu)."""
    plant, x, z, state_map = _plant(study, cells)
    model = plant.model
    names = list(ctrls)
    for c in ctrls.values():
        c.reset()
    u_prev = np.zeros(model.nu)
    z = model.consistent_algebraic(x, u_prev, z)
    times: dict[str, list[float]] = {n: [] for n in names}
    inputs: dict[str, list[np.ndarray]] = {n: [] for n in names}
    soc = model.output_index("SOC")
    for k in range(n_steps):
        xh, zh = state_map(x, z)
        u_apply = None
        for j in range(len(names)):
            name = names[(k + j) % len(names)]
            mv = ctrls[name].step(k * study.dt, xh, zh, u_prev)
            times[name].append(mv.solution.solve_time)
            inputs[name].append(np.ravel(mv.u))
            if name == ref:
                u_apply = mv.u
        x, z = plant.step(x, z, u_apply)
        u_prev = np.ravel(u_apply)
        if float(np.asarray(model.output_function(x, z, u_prev))[soc, 0]) >= study.soc_stop:
            break
    return ({n: np.array(v) for n, v in times.items()},
            {n: np.array(v) for n, v in inputs.items()})


def main() -> None:
    from lionmpc.studies.p2d_nmpc import P2DStudy

    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=None,
                    help="closed-loop steps (default: the study's t_max / dt, a full charge)")
    ap.add_argument("--m", type=int, default=4,
                    help="control horizon (default 4 = p, as issue 12; the study's is 1)")
    ap.add_argument("--hard", action="store_true",
                    help="hard output bounds in both (default: soft, the study's)")
    ap.add_argument("--skip-variants", action="store_true",
                    help="only the do-mpc controller of the same problem (no do-mpc "
                         "constraint points / IPOPT defaults variants)")
    args = ap.parse_args()
    with _quiet_dompc():
        import do_mpc

    study = P2DStudy(m_charge=args.m)
    cells = study.cells()
    model = cells[1].dae
    # record_time: IPOPT's own t_wall_total in stats() (CasADi >= 3.6 records it on request)
    cfg = dataclasses.replace(study.config("IV"), prediction_check="off",
                              solver_options={"record_time": True},
                              soft_constraints=not args.hard)
    n = args.steps or round(study.t_max / study.dt)
    print(f"do-mpc {do_mpc.__version__} against lionmpc, casadi {ca.__version__}; P2D "
          f"Formulation IV, p = {cfg.p}, m = {cfg.m}, dt = {cfg.dt:g} s, Radau degree "
          f"{cfg.collocation_degree} x {cfg.collocation_elements} element(s), "
          + (f"soft V bounds (penalty {cfg.soft_penalty:g} per V)" if cfg.soft_constraints
             else "hard V bounds") + f", model nx = {model.nx}, nz = {model.nz}; "
          "prediction_check off (the machine may be loaded: read the ratios)", flush=True)
    variants: dict[str, Any] = {}

    def add(name: str, make: Any) -> None:
        t0 = time.perf_counter()
        variants[name] = make()
        print(f"  built {name} in {time.perf_counter() - t0:.1f} s", flush=True)

    add("lionmpc-coll", lambda: NMPC(model, cfg))
    add("lionmpc-sqp", lambda: NMPC(model, dataclasses.replace(cfg, transcription="sqp")))
    add("do-mpc", lambda: DoMPCController(model, cfg))
    if not args.skip_variants:
        add("do-mpc-own-points", lambda: DoMPCController(model, cfg, constraint_points="do-mpc"))
        add("do-mpc-ipopt-defaults", lambda: DoMPCController(model, cfg, ipopt="do-mpc"))
        add("do-mpc-fixed-unused", lambda: DoMPCController(model, cfg, fix_unused=True))
    print("NLP sizes (unknowns, constraint rows):")
    for name, ctrl in variants.items():
        S = ctrl.mpc.S if isinstance(ctrl, DoMPCController) else getattr(
            ctrl.transcription, "_solver", None)
        if S is not None:
            print(f"  {name:22s} {S.size1_in('x0'):6d} {S.size1_in('lbg'):6d}")

    # 1. each controller's own closed loop: the applied inputs and the plant
    runs = {}
    for name, ctrl in variants.items():
        t0 = time.perf_counter()
        runs[name] = res = charge_loop(ctrl, study, cells, n)
        print(f"  ran {name}: {res.n_steps} steps, {res.outcome}, "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
    ref = runs["lionmpc-coll"]
    print("\n1. closed loops (each controller its own; inputs against lionmpc-coll [A/m^2])")
    print(f"{'controller':22s} {'steps':>5s} {'max|dU|':>9s} {'n>1e-3':>6s} {'iter med':>8s} "
          f"{'iter max':>8s} {'fallbk':>6s} {'pred Vmax':>9s} {'plant Vmax':>10s} "
          f"{'t95 [s]':>8s} {'median ms':>9s}")
    for name, res in runs.items():
        k = min(res.n_steps, ref.n_steps)
        d = np.max(np.abs(res.u[:k] - ref.u[:k]), axis=1)
        iv = res.output_names.index("V")
        vmax = float(res.y_dense[:, iv].max())
        pmax = float(np.nanmax(res.y_pred[:, :, iv]))  # the plans' V at the interval ends
        soc = res.output("SOC")
        t95 = float(res.t[np.argmax(soc >= 95.0)]) if np.any(soc >= 95.0) else np.nan
        print(f"{name:22s} {res.n_steps:5d} {d.max():9.2e} {int(np.sum(d > 1e-3)):6d} "
              f"{np.median(res.iterations):8.0f} {np.max(res.iterations):8d} "
              f"{int(res.fallback.sum()):6d} {pmax:9.5f} {vmax:10.5f} {t95:8.0f} "
              f"{1e3 * np.median(res.solve_time):9.2f}")
        big = np.nonzero(d > 1e-3)[0]
        if big.size and name != "lionmpc-coll":
            print(f"{'':22s} first at t = {ref.t[big[0]]:g} s: lionmpc-coll "
                  f"{ref.u[big[0], 0]:.4f}, {name} {res.u[big[0], 0]:.4f} A/m^2")

    # 2. timing in lockstep on lionmpc-coll's loop
    clock = _IpoptClock(variants["lionmpc-coll"])
    for ctrl in variants.values():
        if isinstance(ctrl, DoMPCController):
            ctrl.reset()
    t0 = time.perf_counter()
    times, inputs = lockstep(variants, "lionmpc-coll", study, cells, n)
    print(f"\n2. step (solve) time [ms], all controllers at every sample of lionmpc-coll's "
          f"loop ({len(times['lionmpc-coll'])} samples, order rotating; "
          f"{time.perf_counter() - t0:.0f} s); ratios: of the medians / median of the "
          "per-step ratios; max |dU| of the inputs each would apply against lionmpc-coll "
          "and lionmpc-sqp [A/m^2]")
    print(f"{'controller':22s} {'median':>8s} {'p95':>8s} {'max':>8s} {'/coll':>6s} "
          f"{'/coll ps':>8s} {'/sqp':>6s} {'/sqp ps':>8s} {'max|dU|':>9s} {'vs sqp':>9s}")
    tc, tq = times["lionmpc-coll"], times["lionmpc-sqp"]
    for name, t in times.items():
        s = stats(t)
        du = float(np.max(np.abs(inputs[name] - inputs["lionmpc-coll"])))
        du_sqp = float(np.max(np.abs(inputs[name] - inputs["lionmpc-sqp"])))
        print(f"{name:22s} {1e3 * s['median']:8.2f} {1e3 * s['p95']:8.2f} "
              f"{1e3 * s['max']:8.2f} {s['median'] / np.median(tc):6.2f} "
              f"{np.median(t / tc):8.2f} {s['median'] / np.median(tq):6.2f} "
              f"{np.median(t / tq):8.2f} {du:9.2e} {du_sqp:9.2e}")
    print("\nwhere the time goes in the lockstep run (median per step [ms]): the step call, "
          "IPOPT's t_wall_total, of it the function evaluations and the rest (IPOPT's own "
          "linear algebra), and the call's overhead outside IPOPT")
    rows = {"lionmpc-coll": np.array(clock.t)}
    rows.update({n: np.array(c.timing) for n, c in variants.items()
                 if isinstance(c, DoMPCController)})
    for name, a in rows.items():
        wall, ipopt, ev = a[:, 0], a[:, 1], a[:, 2]
        print(f"  {name:22s} step {1e3 * np.median(wall):7.2f}, IPOPT {1e3 * np.median(ipopt):7.2f}"
              f" = evaluations {1e3 * np.median(ev):6.2f} + rest {1e3 * np.median(ipopt - ev):6.2f}"
              f"; overhead {1e3 * np.median(wall - ipopt):5.2f} "
              f"({100 * np.median((wall - ipopt) / wall):.0f} %)")


if __name__ == "__main__":
    main()
