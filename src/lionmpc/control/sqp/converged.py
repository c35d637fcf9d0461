"""The converged SQP of :class:`~lionmpc.control.sqp.SQPTranscription`: the intervals
chained from the measured state, Gauss-Newton QP steps, line search on the L1 merit
function, and its globalization (restoration of a warm start without interval solutions,
second-order correction of a rejected full step).

Measured on the stress study's points (``benchmarks/bench_sqp.py --stress``; 168 A/m^2,
Formulation V, nominal plant; before: the same process with the three switches of
:class:`ConvergedSQP` off):

* a shifted warm start holds its last move one interval longer; at (p, m, dt) = (8, 1, 60
  s), (2, 1, 60 s), (4, 2, 30 s) that held current drives the LAST interval past the
  negative particle surface's saturation on 7 / 5 / 7 steps of the charge, where its
  collocation equations have no real solution (Newton's residual stalls at O(1), also
  damped: theta_n_surf 1.045, eta_plating -1 V at the stalled iterate; IDAS on the same
  plan fails with a vanishing step), so every one of those steps fell back to IPOPT.
  Restored (the plan scaled toward the safe input, 0.9 on 18 of 19 steps, 0.75 on one)
  they converge by SQP to IPOPT's current (the closed loops within 3.2e-6 A/m^2 of the
  old ones, whose failed steps were IPOPT's);
* where the plating bound is active and curved, the full Gauss-Newton step overshoots it
  and the merit rejects it: the restored steps took 8-10 iterations with 5-7 halvings;
  with the second-order correction 4-6 (SQP iterations over the three charges 166 / 108
  / 165 -> 140 / 84 / 139).

CPU time of the NMPC solves over the charge against "before" (IPOPT's fallback steps
included; process time, two rounds, variant order alternating, heavily loaded 2-core
machine), with the NumPy buffers and ``linearize``'s Newton correction as well:
(8, 1, 60 s) 0.59 / 0.58, (2, 1, 60 s) 0.70 / 0.73, (4, 2, 30 s) 0.17 / 0.60 (the 0.17:
one IPOPT fallback step of the old SQP took 22 s), (8, 8, 10 s; no fallbacks before
either) 0.77 / 0.71 (buffers alone 0.80 / 0.80). IPOPT collocation on the same points:
1.6-2.2x "before" at p = 8, 1.1-1.3x at p = 2 and 4.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from lionmpc.control.sqp.iterate import Evaluation, IntervalFailure, Iterate, evaluation

#: Armijo constant and the smallest step of the line search
ARMIJO, ALPHA_MIN = 1e-4, 1e-3

#: restoration of a warm start without Newton solutions: the scalings of the moves toward
#: the safe input tried in turn (see :meth:`ConvergedSQP._restored`)
RESTORE_SCALES = (0.9, 0.75, 0.5, 0.25, 0.0)


class ConvergedSQP:
    """The converged SQP's methods (a base of ``SQPTranscription``, which provides
    ``config``, ``problem``, ``lay``, ``num``, ``fns``, ``_solve_qp`` and the buffered
    ``_linearize_b`` / ``_simulate``)."""

    #: the warm-start restoration's scalings toward the safe input (``()``: none, a warm
    #: start without interval solutions falls back to IPOPT), the second-order
    #: correction, NumPy-buffered evaluation, the last Newton step of ``linearize`` on the
    #: sensitivities' factorization (read when the Functions are built): on by default;
    #: ``benchmarks/bench_sqp.py --stress`` turns them off on the class to measure
    #: without them in one process
    restore_scales: tuple[float, ...] = RESTORE_SCALES
    second_order: bool = True
    buffered: bool = True
    newton_correction: bool = True
    #: with ``jit``: ``linearize``/``simulate`` by the simplified Newton iteration of
    #: Radau IIA, the exact path per interval where it does not converge
    #: (:mod:`lionmpc.control.sqp.simplified`; needs ``DAEModel.operating_point`` and
    #: one collocation element per interval)
    simplified_newton: bool = True
    #: stop after a full step whose contraction bound puts the solution within the
    #: tolerance (:meth:`_sqp`), instead of linearizing once more to see a step below it
    contraction_test: bool = True

    config: Any
    problem: Any
    lay: Any
    num: Any
    fns: Any
    _linearize_b: Any
    _simulate: Any
    _solve_qp: Any

    def _linearize(self, Kg: np.ndarray, x0: np.ndarray, Us: np.ndarray, values_only: bool
                   = False) -> tuple[Iterate, dict[str, np.ndarray], Evaluation]:
        """The chained intervals from ``x0`` under ``Us`` and their linearization (not
        with ``values_only``)."""
        prep = self._chain(Kg, x0, Us, values_only)
        it = Iterate(np.asarray(Us, dtype=float).copy(), prep["S"], prep["K"])
        return it, prep, evaluation(prep, it)

    def _chain(self, Kg: np.ndarray, x0: np.ndarray, Us: np.ndarray, values_only: bool,
               ) -> dict[str, np.ndarray]:
        """The outputs of ``simulate`` (``values_only``) or ``linearize`` as arrays
        (unchecked: a failed Newton solve shows in ``res``)."""
        if self.buffered:
            return (self._simulate if values_only else self._linearize_b).named(Kg, x0, Us)
        fn = self.fns.simulate if values_only else self.fns.linearize
        return {k: np.asarray(v) for k, v in zip(fn.name_out(), fn(Kg, x0, Us), strict=True)}

    def _restored(self, it: Iterate, x0: np.ndarray,
                  ) -> tuple[tuple[Iterate, dict[str, np.ndarray], Evaluation], float] | None:
        """Restoration of a warm start whose chained intervals have no Newton solution:
        the moves scaled toward the safe input (``u_safe + theta (U - u_safe)``, theta in
        :data:`RESTORE_SCALES`) until every interval solves; the intervals that solved in
        a trial give the next trial's guesses. None if none does.

        Why: a shifted plan holds its last move one interval longer; at the stress limit
        (168 A/m^2, dt 60 s, p 8) that held current drives the last interval's negative
        particle surface past saturation, where the collocation equations have no real
        solution (Newton's residual stalls at O(1) also with a line search), so no
        rootfinder setting or guess can linearize there; a lower current can."""
        us_safe = (self.problem.u_safe / self.problem.u_scale)[:, None]
        Kg = it.K.copy()
        for theta in self.restore_scales:
            Us = us_safe + theta * (it.Us - us_safe)
            try:
                out = self._chain(Kg, x0, Us, False)
            except RuntimeError:  # unbuffered evaluation: a CasADi error, try the next
                continue
            trial = Iterate(np.asarray(Us, dtype=float).copy(), out["S"], out["K"])
            try:
                return (trial, out, evaluation(out, trial)), theta
            except IntervalFailure as exc:
                Kg[:, :exc.interval] = out["K"][:, :exc.interval]
        return None

    def _sqp(self, it: Iterate, x0: np.ndarray, u_prev: np.ndarray, v_set: np.ndarray,
             bias: np.ndarray, backoff: np.ndarray, t_start: float,
             ) -> tuple[Iterate, Evaluation | None, str, int, bool, float, int]:
        """Gauss-Newton SQP with line search from the moves of ``it`` (its collocation
        unknowns as Newton guesses), the nodes chained from ``x0``.

        Returns (iterate, its evaluation, status, iterations, converged, QP time,
        backtracking steps)."""
        cfg, num = self.config, self.num
        nu_pen, t_qp, n_ls = 0.0, 0.0, 0
        tol = 100.0 * cfg.tol
        nU = self.lay.nu * self.lay.m
        note = ""
        try:
            it, prep, ev = self._linearize(it.K, x0, it.Us)
        except (IntervalFailure, RuntimeError) as exc:
            restored = self._restored(it, x0)
            if restored is None:
                return it, None, f"sqp: {exc} at the warm start, also with the plan scaled " \
                    f"toward the safe input by {self.restore_scales}", 0, False, t_qp, n_ls
            (it, prep, ev), theta = restored
            note = f" (from the plan scaled toward the safe input by {theta:g}: {exc} at " \
                "the warm start)"
        last_full = 0.0  # |dU| of the previous iteration when it was a full step
        known: tuple[float, float] | None = None  # (merit, its nu_pen) at the iterate
        for k in range(1, cfg.max_iter + 1):
            qp, status, tq = self._solve_qp(prep, it, x0, u_prev, v_set, bias, backoff)
            t_qp += tq
            if qp is None:
                return it, ev, f"sqp: {status} at iteration {k}", k, False, t_qp, n_ls
            dUs = qp["x"][:nU]
            if not np.any(dUs):
                # a zero step (the moves at their bounds, e.g. a constant-current phase):
                # the point is the linearization's own, evaluated already
                return it, ev, f"sqp: converged in {k} iteration(s){note}", k, True, t_qp, \
                    n_ls
            rho_new = qp["rho"] + prep["Ju"] @ dUs
            if not num.soft:  # hard rows: the merit's weight above their multipliers
                nu_pen = max(nu_pen, 1.1 * float(np.max(np.abs(qp["lam_a"]), initial=0.0)))
            if known is not None and known[1] == nu_pen:  # the accepted trial's merit
                phi0 = known[0]
            else:
                phi0, _ = num.merit(ev, it, u_prev, v_set, bias, backoff, nu_pen)
            decrease = max(phi0 - self._model_value(qp, rho_new), 0.0)
            step = float(np.max(np.abs(dUs), initial=0.0))
            small = step <= tol
            # contraction test: after two full steps, the distance left after this one is
            # at most theta / (1 - theta) |dU| (theta = |dU_k| / |dU_k-1|, the observed
            # contraction; a Newton-type iteration's a-posteriori bound); within the
            # tolerance, this step is the last and needs no derivatives
            theta = step / last_full if last_full else np.inf
            settles = (self.contraction_test and not small and theta < 0.5
                       and theta / (1.0 - theta) * step <= tol)
            alpha, second = 1.0, False
            while True:
                Us = it.Us + alpha * dUs.reshape(self.lay.nu, self.lay.m, order="F")
                # Newton guesses predicted to first order (one iteration or two each)
                Kg = it.K + alpha * np.einsum("kij,j->ki", prep["dK"].reshape(
                    self.lay.nk, self.lay.p, nU), dUs)
                last = small or (settles and alpha == 1.0)
                try:
                    # the last step (below the tolerance) needs no derivatives
                    trial, prep_t, ev_t = self._linearize(Kg, x0, Us, values_only=last)
                    phi, _ = num.merit(ev_t, trial, u_prev, v_set, bias, backoff, nu_pen)
                    # a step below the tolerance is taken whole: its merit change is
                    # rounding (the Newton solves' 1e-10)
                    ok = small or phi <= phi0 - ARMIJO * alpha * decrease + 1e-10 * abs(phi0)
                except (IntervalFailure, RuntimeError):
                    ok, trial = False, None
                if last and not small and not ok:
                    # the settling step was rejected: an ordinary iteration from here;
                    # the full step again with derivatives only for the second-order
                    # correction (it needs the bound rows' values), else halve now
                    settles = False
                    if trial is not None and self.second_order and self.lay.n_rows:
                        continue
                if not ok and alpha == 1.0 and trial is not None and self.second_order \
                        and self.lay.n_rows:
                    soc, tq = self._second_order(prep, prep_t, it, dUs, x0, u_prev, v_set,
                                                 bias, backoff, nu_pen, phi0 - ARMIJO
                                                 * decrease + 1e-10 * abs(phi0))
                    t_qp += tq
                    if soc is not None:
                        (trial, prep_t, ev_t), ok, second = soc, True, True
                if ok or alpha <= ALPHA_MIN:
                    break
                alpha *= 0.5
                n_ls += 1
            if trial is None:
                return it, ev, f"sqp: Newton failed along the step at iteration {k}", k, \
                    False, t_qp, n_ls
            it, prep, ev = trial, prep_t, ev_t
            known = None if second else (phi, nu_pen)
            if small or (settles and alpha == 1.0):
                return it, ev, f"sqp: converged in {k} iteration(s){note}", k, True, t_qp, \
                    n_ls
            last_full = step if alpha == 1.0 and not second else 0.0
            if time.perf_counter() - t_start > cfg.deadline:
                return it, ev, f"sqp: deadline reached after {k} iteration(s)", k, False, \
                    t_qp, n_ls
        return it, ev, f"sqp: not converged in max_iter = {cfg.max_iter} iteration(s)", \
            cfg.max_iter, False, t_qp, n_ls

    def _second_order(self, prep: dict, prep_t: dict, it: Iterate, dUs: np.ndarray,
                      x0: np.ndarray, u_prev: np.ndarray, v_set: np.ndarray,
                      bias: np.ndarray, backoff: np.ndarray, nu_pen: float, phi_max: float,
                      ) -> tuple[tuple[Iterate, dict, Evaluation] | None, float]:
        """Second-order correction of a rejected full step (Nocedal & Wright, 18.3): the
        QP again with each bound row's linearization shifted by its nonlinear error at
        the full step (``y(U + dU) - y(U) - Y_u dU``), its step taken if the merit
        decreases below ``phi_max`` (the full step's Armijo level). (corrected point or
        None, QP time.)

        Why: where a bound is active and curved (eta_plating at the stress limit), the
        full Gauss-Newton step overshoots it by the curvature, the L1 merit rejects it
        and halving steps creep back (5-7 backtracks per step, measured); the corrected
        step lands on the bound. The optimum is unchanged: only which trial points are
        taken (the convergence test is the QP step at the linearization)."""
        lay = self.lay
        nU = lay.nu * lay.m
        e = prep_t["yb0"] - prep["yb0"] - prep["Yu"] @ dUs.reshape(-1, 1)
        qp, _, tq = self._solve_qp({**prep, "yb0": prep["yb0"] + e}, it, x0, u_prev, v_set,
                                   bias, backoff)
        if qp is None:
            return None, tq
        d2 = qp["x"][:nU]
        Kg = it.K + np.einsum("kij,j->ki", prep["dK"].reshape(lay.nk, lay.p, nU), d2)
        try:
            trial = self._linearize(Kg, x0, it.Us + d2.reshape(lay.nu, lay.m, order="F"))
        except (IntervalFailure, RuntimeError):
            return None, tq
        phi, _ = self.num.merit(trial[2], trial[0], u_prev, v_set, bias, backoff, nu_pen)
        return (trial if phi <= phi_max else None), tq

    def _model_value(self, qp: dict, rho_new: np.ndarray) -> float:
        """The QP model of the merit function at the step (the linearized defects and,
        hard, bound rows are met by the QP's step)."""
        cfg = self.config
        val = cfg.cost_scale * float(rho_new @ rho_new)
        if self.num.soft:
            nU = self.lay.nu * self.lay.m
            val += cfg.cost_scale * cfg.soft_penalty * float(np.sum(qp["x"][nU:]))
        return val
