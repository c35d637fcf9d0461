"""``transcription="sqp"``: multiple shooting with Newton-eliminated collocation and a
condensed Gauss-Newton SQP (dense QP by qpOASES), with real-time iterations.

The problem is the one of the other transcriptions (same Radau discretization as
:mod:`lionmpc.control.collocation`, same constraint points, same exact L1 soft bounds);
only the solver differs:

* per interval the collocation unknowns are solved by Newton's method for the interval's
  start state and input (:mod:`lionmpc.control.sqp.functions`), the sensitivities by the
  implicit function theorem (one sparse QR of dR/dK per interval and linearization);
* Gauss-Newton Hessian (every cost here is least squares: tracking ``Q``, moves ``R``; the
  L1 penalty is linear in the slacks: no exact or BFGS Hessian is needed), one slack per
  bound row, condensed onto the m free moves (+ slacks): a dense QP, qpOASES
  (``ca.conic``; HPIPM measured in ``benchmarks/bench_sqp.py``: it failed on these
  QPs with their one slack per row; DAQP, proxQP as well, qrqp was 2-4x slower), called
  fused with the Function that forms it and certified by its KKT error
  (:mod:`lionmpc.control.sqp.qp`);
* the converged SQP chains the intervals from the measured state (each node the previous
  interval's end: the continuity defects are zero at every iterate, and the sensitivities
  are taken along the ``nu m`` move directions only); line search (Armijo, backtracking)
  on the L1 merit function, cost + ``soft_penalty`` * violations (hard bounds: a weight
  above the QP's row multipliers), with the QP's predicted decrease;
* converged when the QP step moves no scaled input by more than ``100 tol``
  (``NMPCConfig.tol`` 1e-8: 1e-6, i.e. 6e-5 A/m^2 at ``u_scale`` 63 A/m^2), when the
  step is exactly zero (the moves at their bounds: the linearized point is the
  solution, not evaluated again), or after a full step whose contraction bound puts the
  solution within that tolerance (``theta / (1 - theta) |dU|``, ``theta`` the ratio of
  two successive full steps: Deuflhard's a-posteriori estimate for Newton-type
  iterations; that step evaluated without derivatives); otherwise
  (``max_iter``, the deadline, a failed QP or Newton solve) the IPOPT collocation solve of
  the same problem is the fallback, and ``StepSolution.status`` says why
  (``"sqp: not converged in max_iter = 1 iteration(s); fallback ipopt: Solve_Succeeded"``);
* a warm start whose intervals have no Newton solution (a failed interval solve is an
  ``IntervalFailure`` naming the first failed interval and its residual, never a CasADi
  error) is first restored by scaling the moves toward the safe input, and a full step
  the merit rejects gets a second-order correction before the backtracking
  (:mod:`lionmpc.control.sqp.converged`, with the stress study's numbers).

Measured (``benchmarks/bench_sqp.py``, P2D study, whole charges / the servo run): the
same closed loop as IPOPT collocation within max |dU| 1.2e-4 A/m^2 (IV), 1.6e-4 (V); on
VI within 7e-8 A/m^2 of IPOPT with hard bounds (IPOPT's soft problem stops up to 0.0095
A/m^2 from VI's flat optimum: its convergence test is relative to the 1e6 slack
multipliers).

Step times (same process, loaded machine: ratios only): the converged SQP's median step
0.50 / 0.53 / 0.57 of IPOPT collocation's on IV / V / VI (whole loop 0.57 / 0.55 / 0.62);
against the horizon the fitted exponent is 0.6-0.7 (collocation 1.5-1.7). Not the default
[decision]: on the thin film it is as fast as collocation, not faster (ratio 0.8-1.07
over runs), and the study keeps IPOPT collocation until the quiet re-run confirms the P2D
ratios. Rechecked for ``lionmpc charge`` and the study (which offer ``"sqp"``): still
not the default, because on VI it is barely faster (0.89x lightly loaded; one loaded
run 1.50x, earlier runs 0.57x) and its plan is 9.5e-3 A/m^2 from IPOPT's soft-bound
one (the stated IPOPT inexactness: 5.2e-7 from IPOPT's hard-bound solve), above the
1e-3 A/m^2 that "the same optimum" allows against the default; IV and V meet both
(0.50-0.64x, 1.2e-4 / 1.6e-4).

Where the time goes (P2D Formulation IV, p = 4, m = 1; ``cProfile`` and the Functions
timed one by one): Python between the calls is under 5 % of a step; the converged
step is 1.8 ``linearize`` calls on average (37 ms median each on the loaded machine),
one QP (0.2 ms) and one ``simulate`` (1.6 ms). Inside ``linearize`` each interval's
Newton solve takes 2-5 iterations from the shifted guess, each a Jacobian evaluation
(0.64 ms in CasADi's virtual machine, 21849 instructions) and the sparse QR of the
297-unknown dR/dK (1.4-1.7 ms; AMD ordering: 2377 nonzeros, R 10078), plus one more of
each for the sensitivities. Tried and not faster there: ``newton`` with ``csparse``
(sparse LU) or ``qr``, KINSOL (modified Newton, factorization reuse), SciPy's SuperLU
(2.1-2.4 ms per factorization), dense LU; guesses shifted by the node change; a looser
Newton tolerance (1e-8) saves 0-1 iteration of 2-5 (now taken: ``linearize`` stops its
Newton solves at 1e-8 and takes their last step on the sensitivities' factorization,
:data:`~lionmpc.control.sqp.functions.NEWTON_LIN_ABSTOL`: the residual after it ~1e-12,
the outputs within 1e-9 of the 1e-10 solve). The QR factorizations bound the converged
SQP. On the stress study's (8, 8, 10 s) point (``benchmarks/bench_sqp.py --stress``):
467 calls per charge, 86 % of the solve time in ``linearize``; from the warm guesses
3 Newton iterations per interval make 2/3 of a call (101.7 ms against 34.1 ms from the
solution, loaded machine); the conversion of its outputs (``np.asarray(DM)``, 1.1 ms for
``dK`` alone) and of the QP's data are avoided by evaluating into NumPy buffers
(:class:`~lionmpc.numerics.buffered.Buffered`; feedback + QP call 0.32 ms against
1.79 ms).

Compiled Functions (``NMPCConfig.jit``): ``linearize``, ``simulate``, ``feedback`` (and,
with ``rti``, ``prepare`` and ``evaluate``) compiled by :class:`lionmpc.codegen.
FunctionCache` (gcc -O2, no derivatives). Where the model has an ``operating_point``
(``DAEModel``; the P2D cells) and an interval is one collocation element (the
default), ``linearize`` and ``simulate`` are the simplified-Newton hybrids of
:mod:`lionmpc.control.sqp.simplified` instead (gcc -O1): each interval by Radau IIA's
simplified Newton iteration (one Jacobian per interval, the stage system decoupled into
two complex 66 x 66 systems on the paper's cell, static-pivot LUs chosen at the
operating point) and its sensitivities by iterative refinement, the exact path above
for an interval where that did not converge (residual above 1e-10 or sensitivities
not settled to 1e-6). Accepted results are the exact path's to 1e-9 in values and
1e-6 relative in the Jacobians (tests/control/sqp/test_sqp_simplified.py).

Measured on 2026-12-18, quiet machine, one process:

* ``benchmarks/bench_sqp_simplified.py`` (IV, p = 4, the inputs of the first
  ``linearize`` of a step): ``linearize`` 1.19 ms against 6.17 ms compiled exact (5.2x)
  from the shifted warm start, 0.85 against 2.17 ms at the solution; ``simulate`` 0.79
  against 4.29 ms, 0.26 against 0.20 ms at the solution (a converged guess goes to the
  exact path directly);
* ``benchmarks/bench_sqp.py`` closed loops (full charges, the servo run), median / p99
  step: IV 4.21 / 16.1 ms, V 4.30 / 16.6 ms, VI 5.22 / 9.1 ms, 0.14 / 0.15 / 0.23 of
  IPOPT collocation's median (before, with the exact Functions compiled: 13.6 / 13.1 /
  12.0 ms median); whole loops 0.6 / 0.6 / 1.3 s, 0.5 / 0.5 / 1.1 s with the plant's
  IDAS compiled too (collocation 2.4 / 2.3 / 3.9 s); the same closed loops as without
  jit (max |dU| against collocation 1.17e-4 / 1.61e-4 A/m^2, VI 5.2e-7 against IPOPT
  with hard bounds, all as uncompiled). The p99 are the first steps (no warm start).
  Against the horizon (IV, m = 1, a warm step at 50 % SOC): 6.1 / 7.7 / 12.1 / 15.4 /
  15.2 ms at p = 2 / 4 / 8 / 12 / 16, t ~ p^0.48 (collocation p^1.07, 2.7-10x slower).

What was left of a step (IV) then: 2.1 ``linearize`` calls (2.5 ms), one ``simulate``
(0.26 ms), two QPs (0.45 ms) and the Python around them (about 1 ms). Since (sixth run,
docs/codegen.md): the contraction test and zero steps (IV 1.8 QPs and 0.5 ``simulate``
calls per step), the fused QP (0.30 ms per step for the QP path against 1.26), up to 20
simplified iterations: median steps 3.08 / 3.01 / 3.54 ms (0.091 / 0.105 / 0.149 of
IPOPT collocation in the same run, the machine a little slower than before; 2.5-3.2 ms
in its compiled-plant loops), the applied currents within 4.1e-5 A/m^2 of
IPOPT with hard bounds on VI (the contraction test stops inside the tolerance, 6.3e-5
A/m^2; 5.2e-7 over the servo run before). Cost: the first build
compiles the hybrids in 25-45 s per formulation (-O1; -O2 took 91 s for 3-5 % more
speed) besides the other Functions (15-30 s); later builds load them from the cache.
Without a compiler, or when their compilation fails, the exact Functions are used
(uncompiled, the hybrids would be slower than they are), and ``jit_messages`` says so.
With ``rti`` the preparation's evaluation of the new plan is the hybrid too: the
preparation takes 10.5 / 10.5 / 8.1 ms on IV / V / VI with jit against 19.3 / 18.9 /
14.4 ms uncompiled (same run; RTI whole loops 1.0 / 1.1 / 1.9 s).
Off by default [decision]: a first run compiles for about a minute per configuration
and needs gcc; the RTI feedback (the QP) is 0.51-0.64 ms median with or without it.

Real-time iterations (``NMPCConfig.rti``): one SQP iteration per sample, no line search.
The *preparation* (evaluation of the new plan, shift, linearization and condensing at the
shifted guess, whose first node is the model's prediction of the next state) runs right
after the feedback, i.e. after the input is known, inside the same ``solve`` call; the
*feedback* at the next sample is the QP with the measured state entering linearly
(initial-value embedding: ``dx0 = x0 - s_0``); this linearization is the genuine
multiple-shooting one: the intervals at the shifted nodes are independent (mapped), the
defects ``x_end_i - s_{i+1}`` and ``dx0`` enter the condensed QP linearly. Measured
deviation from the converged SQP's closed loop (P2D IV and V charges): max |dI| 0.91
A/m^2, SOC within 0.093 %, plant
V_max within 0.03 mV. ``StepSolution.solve_time`` is the
feedback delay only; ``SQPStepSolution.preparation_time`` the preparation. The first
sample, and any whose warm start is not the solution prepared last (after a fallback,
a reset or a resume), is a converged SQP solve.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.control.problem import NMPCConfig, ResolvedProblem
from lionmpc.control.sqp.compile import compile_functions
from lionmpc.control.sqp.converged import ConvergedSQP
from lionmpc.control.sqp.functions import SQPFunctions, build_functions
from lionmpc.control.sqp.iterate import (
    Evaluation,
    IntervalFailure,
    Iterate,
    Numerics,
    evaluation,
    x_end_of,
)
from lionmpc.control.sqp.qp import CondensedQP
from lionmpc.control.transcription import StepSolution, Transcription, expand_plan
from lionmpc.models.dae import DAEModel
from lionmpc.models.simulator import make_integrator
from lionmpc.numerics.buffered import Buffered


@dataclass
class SQPStepSolution(StepSolution):
    """:class:`StepSolution` with the SQP's timings.

    Attributes:
        preparation_time: real-time iterations: wall time of the preparation for the next
            sample done after this one's feedback [s] (0 for converged solves).
        qp_time: wall time inside the QP solver over the step [s].
        line_search: backtracking steps taken over the step.
    """

    preparation_time: float = 0.0
    qp_time: float = 0.0
    line_search: int = 0


@dataclass
class _Prepared:
    """A linearization made by the preparation phase, for the feedback of the next
    sample (``source`` is the solution it belongs to: the warm start it expects)."""

    it: Iterate
    prep: dict[str, np.ndarray]
    source: StepSolution | None = None


class SQPTranscription(ConvergedSQP, Transcription):
    """Structure-exploiting Gauss-Newton SQP over multiple shooting (see the module)."""

    def __init__(self, model: DAEModel, problem: ResolvedProblem, qp_solver: str = "qpoases",
                 newton: str = "fast_newton") -> None:
        super().__init__(model, problem)
        cfg = self.config
        self.fns: SQPFunctions = build_functions(model, problem, newton,
                                                 newton_correction=self.newton_correction)
        #: what the compilation (``NMPCConfig.jit``) reported (no compiler, failures)
        self.jit_messages: list[str] = []
        #: whether ``linearize``/``simulate`` are the compiled simplified-Newton hybrids
        self.simplified = False
        if cfg.jit:
            self.fns, self.jit_messages, self.simplified = compile_functions(
                model, problem, self.fns, newton, self.newton_correction,
                self.simplified_newton)
        self.lay = self.fns.layout
        # the converged SQP's chained intervals, evaluated into NumPy arrays
        self._linearize_b = Buffered(self.fns.linearize)
        self._simulate = Buffered(self.fns.simulate)
        self.num = Numerics(self.fns, problem)
        self._qp_solver = qp_solver
        self._qp = CondensedQP(self.fns.feedback, qp_solver)
        self._prep_names = self.fns.prepare.name_out()
        self._t_con = problem.constraint_times()
        self._con_cols = np.array([i * (self.lay.n + 1) + j for i, j in
                                   problem.constraint_points()], dtype=int)
        # the fallback: the IPOPT collocation solve of the same problem
        from lionmpc.control.collocation import DirectCollocation

        fcfg = dataclasses.replace(cfg, transcription="collocation", rti=False, jit=False,
                                   solver="ipopt",
                                   max_iter=max(cfg.max_iter, NMPCConfig.max_iter))
        self._fallback = DirectCollocation(model, fcfg.resolve(model))
        d_ne = cfg.collocation_degree * cfg.collocation_elements
        self._d_ne = d_ne
        tau = np.asarray(ca.collocation_points(cfg.collocation_degree, "radau"))
        h = cfg.dt / cfg.collocation_elements
        grid = np.concatenate([e * h + h * tau for e in range(cfg.collocation_elements)])
        # the cold start's simulation of the held input: with ``jit`` its IDAS functions
        # compiled too (P2D, IV: 4.8 ms uncompiled for the p intervals, measured)
        guess_opts = dataclasses.replace(cfg.integrator, jit=cfg.integrator.jit or cfg.jit)
        self._guess_F = make_integrator(model, grid, guess_opts,
                                        name=f"{model.name}_sqp_guess")
        self._prepared: _Prepared | None = None
        # the QP's bound rows, in the base class's terms (for the back-off interface)
        lay = self.lay
        keys = [(i, j, b, "ub" if sgn > 0 else "lb") for i, j, b, sgn in lay.rows]
        lo = [problem.y_lb[b] if sgn < 0 else -np.inf for _i, _j, b, sgn in lay.rows]
        hi = [problem.y_ub[b] if sgn > 0 else np.inf for _i, _j, b, sgn in lay.rows]
        self._set_constraints(lo, hi, 0, keys)
        self._u_slice = slice(0, self.lay.nu * self.lay.m)
        self._slack_slice = slice(0, 0)

    # -- exported Functions ---------------------------------------------------------------
    def functions(self) -> dict[str, ca.Function]:
        """The step as CasADi Functions (MX/SX only; ``rootfinder`` is ``fast_newton``,
        code-generable): ``prepare`` (Newton solves, linearization and condensing of all
        intervals), ``feedback`` (the QP's data, affine in the sample's state, setpoint,
        bias and back-off), ``qp`` (the ``ca.conic``), ``evaluate`` (nonlinear values
        only) and ``rootfinder`` (one interval's Newton solve)."""
        return {**self.fns.as_dict(), "qp": self._qp.solver}

    # -- pieces ---------------------------------------------------------------------------
    def _prepare(self, it: Iterate) -> tuple[dict[str, np.ndarray], Evaluation]:
        out = self.fns.prepare(it.K, it.S, it.Us)
        prep = {k: np.asarray(v) for k, v in zip(self._prep_names, out, strict=True)}
        return prep, evaluation(prep, it)

    def _solve_qp(self, prep: dict, it: Iterate, x0: np.ndarray, u_prev: np.ndarray,
                  v_set: np.ndarray, bias: np.ndarray, backoff: np.ndarray,
                  ) -> tuple[dict[str, np.ndarray] | None, str, float]:
        """The condensed QP at the sample's data: (solution or None, status, wall time)."""
        args = [prep[k] for k in ("rho0", "Jx", "Ju", "yb0", "Yx", "Yu")]
        args += [it.S[:, 0], it.Us, x0, u_prev, np.asarray(v_set).T, bias, backoff]
        return self._qp.solve(args, fused=self.buffered)

    def _expand(self, prep: dict, it: Iterate, dUs: np.ndarray, x0: np.ndarray,
                alpha: float) -> Iterate:
        """The iterate after a step ``alpha`` (dUs and the condensed node steps)."""
        lay = self.lay
        dx0 = np.ravel(x0) - it.S[:, 0]
        new = it.copy()
        new.Us = it.Us + alpha * dUs.reshape(lay.nu, lay.m, order="F")
        new.S[:, 0] = np.ravel(x0) if alpha == 1.0 else it.S[:, 0] + alpha * dx0
        if lay.p > 1:
            dS = prep["Tx"] @ dx0 + prep["Tu"] @ dUs + prep["t"].ravel()
            new.S[:, 1:] = it.S[:, 1:] + alpha * dS.reshape(lay.nx, lay.p - 1, order="F")
        return new

    def _initial(self, x0: np.ndarray, z0: np.ndarray, u_prev: np.ndarray,
                 warm: StepSolution | None) -> Iterate:
        """Warm start: the previous iterate shifted; cold: a simulation of the held input."""
        lay = self.lay
        if warm is not None and warm.w is not None and warm.w.size == Iterate.size(lay):
            return self.num.shifted(Iterate.unpack(np.asarray(warm.w), lay), x0)
        if warm is not None and warm.U is not None:
            U = np.vstack([warm.U[1:], warm.U[-1:]])
        else:
            U = np.tile(np.ravel(u_prev), (lay.p, 1))
        U = np.clip(U, self.problem.u_lb, self.problem.u_ub)
        return self._simulated(x0, z0, U)

    def _simulated(self, x0: np.ndarray, z0: np.ndarray, U: np.ndarray) -> Iterate:
        """Iterate from an IDAS simulation of the plan ``U`` (p, nu) on the collocation
        grid (constant states if that simulation fails)."""
        lay, d_ne = self.lay, self._d_ne
        nx, nz = lay.nx, lay.nz
        Us = (U[: lay.m] / self.problem.u_scale).T
        S = np.zeros((nx, lay.p))
        K = np.zeros((lay.nk, lay.p))
        x, z = np.ravel(x0), np.ravel(z0)
        for i in range(lay.p):
            S[:, i] = x
            try:
                res = self._guess_F(x0=x, z0=z, p=U[i])
                Xi = np.asarray(res["xf"]).reshape(nx, d_ne, order="F")
                Zi = np.asarray(res["zf"]).reshape(nz, d_ne, order="F")
            except RuntimeError:
                Xi, Zi = np.tile(x[:, None], d_ne), np.tile(z[:, None], d_ne)
            K[:, i] = np.concatenate([Xi.ravel(order="F"), Zi.ravel(order="F"), Zi[:, 0]])
            x, z = Xi[:, -1], Zi[:, -1]
        return Iterate(Us, S, K)

    def _solution(self, it: Iterate, ev: Evaluation, u_prev: np.ndarray, v_set: np.ndarray,
                  bias: np.ndarray, backoff: np.ndarray, **kw: Any) -> SQPStepSolution:
        """A StepSolution at an evaluated iterate (predictions from the Newton solves)."""
        lay = self.lay
        it = Iterate(it.Us, it.S, ev.K)
        _, obj = self.num.merit(ev, it, u_prev, v_set, bias, backoff, 0.0)
        viol = self.num.violations(ev, bias, backoff)
        cols = np.arange(lay.p) * (lay.n + 1) + lay.n
        return SQPStepSolution(
            U=expand_plan(self.num.plan(it.Us)[: lay.m], lay.p), y_pred=ev.Y[:, cols].T,
            t_con=self._t_con, y_con=ev.Y[:, self._con_cols].T, objective=obj,
            max_slack=float(viol.max()) if viol.size else 0.0, w=it.pack(), **kw)

    # -- the interface --------------------------------------------------------------------
    def solve(
        self, x0: np.ndarray, z0: np.ndarray, u_prev: np.ndarray, v_set: np.ndarray,
        warm: StepSolution | None = None, y_bias: np.ndarray | None = None,
        backoff: np.ndarray | None = None,
    ) -> StepSolution:
        """Solve the NMPC problem (see :meth:`Transcription.solve`).

        ``backoff`` (shape (n_bounded,), >= 0, output units) tightens the bounds of every
        QP row to ``[y_LB + b, y_UB - b]`` (a parameter of ``feedback``: no rebuild; the
        IPOPT fallback gets the same back-off).
        """
        t0 = time.perf_counter()
        x0 = np.ravel(np.asarray(x0, dtype=float))
        u_prev = np.ravel(np.asarray(u_prev, dtype=float))
        v_set = np.asarray(v_set, dtype=float)
        bias = self._bias(y_bias)
        bo = self.check_backoff(backoff)
        prepared = self._prepared
        self._prepared = None
        if self.config.rti and prepared is not None and warm is not None \
                and prepared.source is warm:
            sol = self._rti_feedback(prepared, x0, z0, u_prev, v_set, bias, bo, t0)
        else:
            sol = self._converged(x0, z0, u_prev, v_set, warm, bias, bo, t0)
        if self.config.rti and sol.success:
            t1 = time.perf_counter()
            self._prepare_next(sol, x0, u_prev, v_set, bias, bo)
            sol.preparation_time = time.perf_counter() - t1
        return sol

    def _converged(self, x0: np.ndarray, z0: np.ndarray, u_prev: np.ndarray,
                   v_set: np.ndarray, warm: StepSolution | None, bias: np.ndarray,
                   bo: np.ndarray, t0: float) -> SQPStepSolution:
        it = self._initial(x0, z0, u_prev, warm)
        it, ev, status, k, conv, t_qp, n_ls = self._sqp(it, x0, u_prev, v_set, bias, bo, t0)
        if conv and ev is not None:
            return self._solution(it, ev, u_prev, v_set, bias, bo, success=True,
                                  status=status, iterations=k,
                                  solve_time=time.perf_counter() - t0, qp_time=t_qp,
                                  line_search=n_ls)
        return self._fall_back(status, k, x0, z0, u_prev, v_set, warm, bias, bo, t0, t_qp,
                               n_ls)

    def _fall_back(self, status: str, k: int, x0: np.ndarray, z0: np.ndarray,
                   u_prev: np.ndarray, v_set: np.ndarray, warm: StepSolution | None,
                   bias: np.ndarray, bo: np.ndarray, t0: float, t_qp: float,
                   n_ls: int) -> SQPStepSolution:
        """The IPOPT collocation solve of the same problem, its solution in SQP form."""
        cfg = self.config
        ny = self.lay.ny
        if time.perf_counter() - t0 > cfg.deadline:
            return SQPStepSolution(
                U=np.full((cfg.p, self.lay.nu), np.nan), y_pred=np.full((cfg.p, ny), np.nan),
                success=False, status=f"{status}; no time left for the fallback",
                iterations=k, solve_time=time.perf_counter() - t0, objective=np.nan,
                max_slack=np.nan, qp_time=t_qp, line_search=n_ls)
        hint = None if warm is None else StepSolution(
            U=warm.U, y_pred=warm.y_pred, success=True, status="", iterations=0,
            solve_time=0.0, objective=np.nan, max_slack=0.0)
        fsol = self._fallback.solve(x0, z0, u_prev, v_set, warm=hint, y_bias=bias,
                                    backoff=bo)
        it = self.num.from_collocation(fsol, self._d_ne) if fsol.success else None
        sol = SQPStepSolution(
            U=fsol.U, y_pred=fsol.y_pred, t_con=fsol.t_con, y_con=fsol.y_con,
            success=fsol.success, status=f"{status}; fallback ipopt: {fsol.status}",
            iterations=k + fsol.iterations, solve_time=time.perf_counter() - t0,
            objective=fsol.objective, max_slack=fsol.max_slack, qp_time=t_qp,
            line_search=n_ls)
        if it is not None:
            it.S[:, 0] = x0
            sol.w = it.pack()
        return sol

    # -- real-time iterations -------------------------------------------------------------
    def _rti_feedback(self, prepared: _Prepared, x0: np.ndarray, z0: np.ndarray,
                      u_prev: np.ndarray, v_set: np.ndarray, bias: np.ndarray, bo: np.ndarray,
                      t0: float) -> SQPStepSolution:
        """The feedback: the QP of the prepared linearization at the measured state."""
        it, prep = prepared.it, prepared.prep
        qp, status, tq = self._solve_qp(prep, it, x0, u_prev, v_set, bias, bo)
        lay = self.lay
        if qp is None:
            return self._fall_back(f"rti: {status}", 1, x0, z0, u_prev, v_set,
                                   prepared.source, bias, bo, t0, tq, 0)
        dUs = qp["x"][: lay.nu * lay.m]
        new = self._expand(prep, it, dUs, x0, 1.0)
        t_fb = time.perf_counter() - t0
        U = expand_plan(self.num.plan(new.Us)[: lay.m], lay.p)
        sol = SQPStepSolution(U=U, y_pred=np.full((lay.p, lay.ny), np.nan), success=True,
                              status="rti: one iteration", iterations=1, solve_time=t_fb,
                              objective=np.nan, max_slack=np.nan, w=new.pack(), qp_time=tq)
        return sol

    def _prepare_next(self, sol: SQPStepSolution, x0: np.ndarray, u_prev: np.ndarray,
                      v_set: np.ndarray, bias: np.ndarray, bo: np.ndarray) -> None:
        """Preparation (after the feedback): the nonlinear predictions of the new plan
        (for ``y_pred``/``y_con``), then the linearization at the shifted iterate."""
        lay = self.lay
        it = Iterate.unpack(np.asarray(sol.w), lay)
        try:
            if sol.status.startswith("rti"):
                ev = self.num.evaluate(it)
                it.K = ev.K
                full = self._solution(it, ev, u_prev, v_set, bias, bo, success=True,
                                      status=sol.status, iterations=1,
                                      solve_time=sol.solve_time)
                sol.y_pred, sol.y_con, sol.t_con = full.y_pred, full.y_con, full.t_con
                sol.objective, sol.max_slack, sol.w = full.objective, full.max_slack, full.w
            nxt = self.num.shifted(it, x0)
            # the first node is the model's prediction of the next state
            nxt.S[:, 0] = self._predicted_state(it)
            prep, ev_n = self._prepare(nxt)
            nxt.K = ev_n.K
            self._prepared = _Prepared(nxt, prep, sol)
        except (IntervalFailure, RuntimeError):
            self._prepared = None

    def _predicted_state(self, it: Iterate) -> np.ndarray:
        return x_end_of(it.K[:, :1], self.lay).ravel()
