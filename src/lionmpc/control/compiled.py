"""``jit=True`` with ``transcription="collocation"``: the whole NLP solver compiled.

The collocation NLP of :class:`~lionmpc.control.collocation.DirectCollocation` (CasADi SX,
exact Hessian) solved by CasADi's ``sqpmethod`` with ``qrqp`` subproblems, both of which
CasADi can generate as C. One MX Function wraps, per step::

    (w0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0) -> (w, f, lam_x, lam_g, y_pred, y_con, kkt)

the solver call, the predictions at the sample and constraint points and the KKT
residuals of the returned point (the bounds are inputs: one library serves every input
bound); :class:`lionmpc.codegen.FunctionCache` compiles it (gcc -O2, disk cache keyed by
a hash: a second run loads the library). Python calls it
once per step through ``casadi.Function.buffer`` (arguments and results written in
place into NumPy arrays): converting NumPy arrays to ``casadi.DM`` and back costs about
15-25 us per argument (measured), more than the compiled solve of the thin film.

Acceptance [decision]: ``jit`` changes the speed, not the result. Generated code reports
no solver statistics (no success flag, no iteration count: ``error_on_fail`` is ignored by
the generated ``sqpmethod``, return code 0 either way, checked), so a compiled solution is
accepted only when it passes the uncompiled solver's own convergence test, recomputed:
the call's return code 0, every output finite (the decision vector, objective,
multipliers ``lam_x``/``lam_g``, predictions and residuals: CasADi's ``fmax``/``mmax``
drop NaN, so a NaN multiplier would not show in the residuals) and the KKT residuals
(stationarity ``|grad f + J_g^T lam_g + lam_x|_inf``, sqpmethod's ``du_inf`` against
``tol_du``; primal infeasibility of ``g`` and the bounds, its ``pr_inf`` against
``tol_pr``; complementarity ``|lam| min(distance to the bound, 1)``) each at most
:data:`KKT_FACTOR` ``* NMPCConfig.tol``. Otherwise the step is solved again by the
UNCOMPILED solver of the same NLP (:meth:`DirectCollocation.solve`: same problem, same
guess, same options), whose own success flag decides, exactly as with ``jit=False``;
``StepSolution.status`` says why (``"jit collocation: KKT stationarity 0.0226 > 1e-08;
solved uncompiled: Search_Direction_Becomes_Too_Small"``; also logged to
``lionmpc.control``). So both settings accept the same solutions, up to the round-off of
the recomputed residuals at the tolerance. A compiled solve that passes says
``"Solve_Succeeded (jit, compiled; KKT residual 2.8e-13)"`` (``uncompiled`` without a
compiler) and has ``StepSolution.iterations`` -1 (not reported; the closed loop's table
writes an empty cell).

Without a C compiler the same Function runs in CasADi's virtual machine (same results,
slower; the reason is in :attr:`CompiledCollocation.jit_messages` and the
``lionmpc.codegen`` log).

Measured on the thin film (paper Formulation III, ``ThinFilmStudy()``, whose default it is,
``benchmarks/bench_thinfilm.py``: 50-step closed loops, I_max 2 and 3, one process, a
machine loaded by other jobs (load 5-8 on 2 cores), so ratios; three runs): median solve
122-198 us against single shooting's 8.7-25 ms (``ThinFilmStudy(jit=False)``: IDAS, BFGS
sqpmethod), i.e. 0.006-0.019 of it; without a compiler 181-292 us (0.010-0.026). p95
0.26-8 ms: the first step (no warm start: an IDAS simulation as the guess, 4 ms) and the
machine's load. The whole ``NMPC.step`` is about 1 ms, most of it the controller's
prediction check (an IDAS simulation; 0.26-0.28 ms with ``prediction_check="off"``).
The Python around the call is about half of the compiled step (cProfile; in-place
arguments and precomputed shift maps took it from 190 to 159 us median), which is why
compiling gains only 1.4-1.7x over the virtual machine: the speed comes from the
transcription (exact Hessian SQP on an SX NLP: 2-4 iterations, no IDAS) and from one
buffered call per step.
Plans at every state of shooting's loop: within 1e-9 x I_max of sqpmethod collocation
(degree 9 x 2 elements, tol 1e-12) and 1e-8 x I_max of sqpmethod shooting over IDAS at
1e-12 (tol 1e-12); shooting's own plans are 4-5e-6 x I_max from both (its BFGS stops at
the stationarity tolerance 1e-8 on an objective of curvature ~1e-3), so against
shooting |dU| <= 5.3e-6 x I_max, the plant's y within 3.1e-7. No NMPC fallback in these
loops.
With a soft output bound active (the ``soft z bound`` case of
``benchmarks/bench_thinfilm.py``: I_max 2, ``z <= 0.46`` V, 40 steps, prediction check
off; tested in tests/control/test_compiled.py) qrqp failed at 1 of 40 steps (step 36,
KKT stationarity 0.0226: the degenerate QPs of one slack per row, see
:mod:`lionmpc.control.shooting`); the check caught it, the uncompiled solve of that step failed too
(``Search_Direction_Becomes_Too_Small``) and the NMPC's fallback input was applied, as in
the ``jit=False`` loop, whose applied currents and plans are the same (difference 0.0).
Single shooting also failed at 1 step (step 24, the same status); the
applied currents of the two differ by at most 3.5e-7 (1.7e-7 x I_max).
The first build compiles for 3-7 s (gcc -O2,
174 kB library, one for every input bound); later builds load it (0.2 s).
"""

from __future__ import annotations

import itertools
import logging
import time
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.control.collocation import DirectCollocation
from lionmpc.control.problem import ConfigurationError, ResolvedProblem
from lionmpc.control.transcription import StepSolution
from lionmpc.models.dae import DAEModel

LOG = logging.getLogger("lionmpc.control")

#: a compiled solution is accepted when each KKT residual is <= KKT_FACTOR * tol [decision:
#: 1, sqpmethod's own test (``du_inf < tol_du``, ``pr_inf < tol_pr``), so a compiled
#: solution is never accepted where the uncompiled solver would report a failure; the
#: residuals of accepted thin-film solves are 1e-16-1e-12, far from the threshold]
KKT_FACTOR = 1.0

_OUT = ("w", "f", "lam_x", "lam_g", "y_pred", "y_con", "kkt")


class CompiledCollocation(DirectCollocation):
    """Direct collocation solved by one compiled ``sqpmethod`` + ``qrqp`` call per step.

    Args:
        model, problem: as for every transcription (``problem.config.jit`` True,
            ``solver="sqpmethod"``).
        cache: the :class:`lionmpc.codegen.FunctionCache` that compiles the step (None:
            the default cache folder and gcc).

    Attributes:
        jit_messages: what the compilation reported (no compiler, a failed build).
        compiled: the step runs as machine code (False: in CasADi's virtual machine).
        redone: steps whose compiled solve failed the acceptance and were solved again
            uncompiled (a count).
    """

    def __init__(self, model: DAEModel, problem: ResolvedProblem, cache: Any = None) -> None:
        cfg = problem.config
        if cfg.solver != "sqpmethod":
            raise ConfigurationError("jit with transcription='collocation' compiles the whole "
                                     "solver and needs solver='sqpmethod' (IPOPT cannot be "
                                     f"generated as C), got solver={cfg.solver!r}")
        super().__init__(model, problem)
        from lionmpc.codegen.cache import CompileError, FunctionCache

        fc = cache if cache is not None else FunctionCache()
        step = self._step_function()
        notes = []
        try:
            fun = fc.compile(step, ())
        except (CompileError, RuntimeError) as err:  # recorded; the step runs uncompiled
            notes.append(f"{step.name()}: compilation failed ({str(err)[:300]}): runs "
                         "uncompiled")
            LOG.warning(notes[-1])
            fun = step
        self.jit_messages: list[str] = [*fc.messages, *notes]
        self.compiled = fun is not step
        self._step = fun
        self._args = [np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())]
        self._res = [np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())]
        self._buf, self._trigger = fun.buffer()
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buf.set_res(i, memoryview(r))
        self._args[2][:], self._args[3][:] = self._lbx, self._ubx
        self.redone = 0
        self._kkt_tol = KKT_FACTOR * cfg.tol
        self._mode = "jit, compiled" if self.compiled else "jit, uncompiled"
        # index maps of the per-step Python (about half of a compiled thin-film step)
        nx, nu, p, m = model.nx, model.nu, cfg.p, cfg.m
        ends = np.cumsum([0, nx, nu, cfg.n_v * p, len(problem.bounded_outputs)])
        self._par_parts = [slice(int(i), int(j)) for i, j in itertools.pairwise(ends)]
        self._x_take = np.maximum(self._x_shift, 0)
        self._x_zero = np.flatnonzero(self._x_shift < 0)
        self._g_take = np.maximum(self._g_shift, 0)
        self._g_zero = np.flatnonzero(self._g_shift < 0)
        self._shift_rows = np.minimum(np.arange(1, m + 1), p - 1)  # U0[:m] of the shift
        self._plan_rows = np.minimum(np.arange(p), m - 1)  # moves after m held

    # -- construction -----------------------------------------------------------------------
    def _kkt_function(self) -> ca.Function:
        """``(w, p, lam_x, lam_g, lbx, ubx, lbg, ubg) -> [stationarity, infeasibility,
        complementarity]`` (infinity norms) of the NLP at a point."""
        nlp = self._nlp
        w, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
        lam_x = ca.SX.sym("lam_x", w.numel())
        lam_g = ca.SX.sym("lam_g", g.numel())
        lbg = ca.SX.sym("lbg", g.numel())
        ubg = ca.SX.sym("ubg", g.numel())
        lbx = ca.SX.sym("lbx", w.numel())
        ubx = ca.SX.sym("ubx", w.numel())
        grad = ca.gradient(f, w) + ca.jtimes(g, w, lam_g, True) + lam_x
        viol = ca.vertcat(lbg - g, g - ubg, lbx - w, w - ubx)

        def compl(lam: Any, v: Any, lo: Any, hi: Any) -> Any:
            return ca.fabs(ca.fmax(lam, 0) * ca.fmin(hi - v, 1)
                           + ca.fmax(-lam, 0) * ca.fmin(v - lo, 1))

        comp = ca.vertcat(compl(lam_x, w, lbx, ubx), compl(lam_g, g, lbg, ubg))
        kkt = ca.vertcat(ca.mmax(ca.fabs(grad)), ca.mmax(ca.fmax(viol, 0)), ca.mmax(comp))
        return ca.Function("kkt", [w, p, lam_x, lam_g, lbx, ubx, lbg, ubg], [kkt])

    def _step_function(self) -> ca.Function:
        nw, ng, npar = self._lbx.size, self._lbg.size, self._nlp["p"].numel()
        w0, par = ca.MX.sym("w0", nw), ca.MX.sym("p", npar)
        lbx, ubx = ca.MX.sym("lbx", nw), ca.MX.sym("ubx", nw)
        lbg, ubg = ca.MX.sym("lbg", ng), ca.MX.sym("ubg", ng)
        lx0, lg0 = ca.MX.sym("lam_x0", nw), ca.MX.sym("lam_g0", ng)
        sol = self._solver(x0=w0, p=par, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, lam_x0=lx0,
                           lam_g0=lg0)
        w, lam_x, lam_g = sol["x"], sol["lam_x"], sol["lam_g"]
        y_pred, y_con = self._predict(w, par)
        kkt = self._kkt_function()(w, par, lam_x, lam_g, lbx, ubx, lbg, ubg)
        outs = [ca.densify(e) for e in (w, sol["f"], lam_x, lam_g, y_pred, y_con, kkt)]
        return ca.Function(f"{self.model.name}_collocation_step",
                           [w0, par, lbx, ubx, lbg, ubg, lx0, lg0], outs,
                           ["w0", "p", "lbx", "ubx", "lbg", "ubg", "lam_x0", "lam_g0"],
                           list(_OUT))

    # -- one step ---------------------------------------------------------------------------
    def solve(
        self, x0: np.ndarray, z0: np.ndarray, u_prev: np.ndarray, v_set: np.ndarray,
        warm: StepSolution | None = None, y_bias: np.ndarray | None = None,
        backoff: np.ndarray | None = None,
    ) -> StepSolution:
        t0 = time.perf_counter()
        cfg, prob = self.config, self.problem
        lbg, ubg = self.constraint_bounds(backoff)
        u_prev = np.ravel(np.asarray(u_prev, dtype=float))
        a = self._args
        w0, par = a[0], a[1]
        p_x, p_u, p_v, p_b = self._par_parts
        par[p_x] = np.ravel(x0)
        par[p_u] = u_prev
        par[p_v] = np.asarray(v_set, dtype=float).ravel()  # = ca.vec of (n_v, p)
        par[p_b] = 0.0 if y_bias is None else np.ravel(np.asarray(y_bias, dtype=float))
        a[4][:], a[5][:] = lbg, ubg
        nw = w0.size
        same = warm is not None and warm.w is not None and warm.w.size == nw
        if same and cfg.warm_start == "shift":  # DirectCollocation._shifted, in place
            np.take(warm.w, self._x_take, out=w0)
            w0[self._x_zero] = 0.0
            U0 = np.clip(warm.U[self._shift_rows], prob.u_lb, prob.u_ub)
            w0[self._u_slice] = (U0 / prob.u_scale).ravel()
            w0[self._slack_slice] = np.maximum(w0[self._slack_slice], 0.0)
        else:
            U0 = (np.vstack([warm.U[1:], warm.U[-1:]]) if warm is not None
                  else np.tile(u_prev, (cfg.p, 1)))
            U0 = np.clip(U0, prob.u_lb, prob.u_ub)
            try:
                w0[:] = self._guess(x0, z0, U0)
            except RuntimeError:  # the guess simulation failed: constant states
                w0[:] = np.concatenate([(U0[: cfg.m] / prob.u_scale).ravel(),
                                        np.zeros(self._n_slack),
                                        np.tile(np.ravel(x0), self._n_points),
                                        np.tile(np.ravel(z0), self._n_points),
                                        np.tile(np.ravel(z0), cfg.m)])
        lx0, lg0 = a[6], a[7]
        if (same and cfg.warm_start_duals and warm.lam_x is not None
                and warm.lam_g is not None and warm.lam_x.size == nw
                and warm.lam_g.size == lg0.size):
            np.take(warm.lam_x, self._x_take, out=lx0)
            lx0[self._x_zero] = 0.0
            np.take(warm.lam_g, self._g_take, out=lg0)
            lg0[self._g_zero] = 0.0
        else:
            lx0[:] = 0.0
            lg0[:] = 0.0
        self._trigger()
        ret = self._buf.ret()
        elapsed = time.perf_counter() - t0
        w, f, lam_x, lam_g, y_pred, y_con, kkt = self._res
        reason = ""
        if ret != 0:
            reason = f"the compiled step returned {ret}"
        elif not all(np.all(np.isfinite(r)) for r in self._res):
            bad = [n for n, r in zip(_OUT, self._res, strict=True)
                   if not np.all(np.isfinite(r))]
            reason = f"non-finite {', '.join(bad)}"
        elif kkt.max() > self._kkt_tol:
            names = ("stationarity", "infeasibility", "complementarity")
            k = int(np.argmax(kkt))
            reason = f"KKT {names[k]} {kkt[k]:.3g} > {self._kkt_tol:.3g}"
        if reason:
            return self._solve_uncompiled(reason, elapsed, x0, z0, u_prev, v_set, warm,
                                          y_bias, backoff)
        w = w.copy()
        ny = len(self.model.outputs)
        U = (w[self._u_slice].reshape(cfg.m, -1) * prob.u_scale)[self._plan_rows]
        slack = w[self._slack_slice]
        return StepSolution(
            U=U, y_pred=y_pred.reshape((cfg.p, ny), order="F"), t_con=self._t_con,
            y_con=y_con.reshape((self._t_con.size, ny), order="F"), success=True,
            status=f"Solve_Succeeded ({self._mode}; KKT residual {kkt.max():.1e})",
            iterations=-1, solve_time=elapsed, objective=float(f[0]) / cfg.cost_scale,
            max_slack=max(float(slack.max()), 0.0) if slack.size else 0.0,
            w=w, lam_x=lam_x.copy(), lam_g=lam_g.copy(),
        )

    def _solve_uncompiled(self, reason: str, elapsed: float, x0: np.ndarray, z0: np.ndarray,
                          u_prev: np.ndarray, v_set: np.ndarray, warm: StepSolution | None,
                          y_bias: np.ndarray | None, backoff: np.ndarray | None
                          ) -> StepSolution:
        """The step solved again by the uncompiled solver of the same NLP (what
        ``jit=False`` runs), whose success flag decides; the compiled attempt's time counts
        in its ``solve_time`` and its reason leads the status."""
        LOG.warning("jit collocation step failed (%s): solving it again uncompiled", reason)
        self.redone += 1
        sol = DirectCollocation.solve(self, x0, z0, u_prev, v_set, warm=warm, y_bias=y_bias,
                                      backoff=backoff)
        sol.solve_time += elapsed
        sol.status = f"jit collocation: {reason}; solved uncompiled: {sol.status}"
        return sol
