"""The SQP's condensed QP: the ``feedback`` Function and the ``ca.conic`` solver fused
into one buffered call, each solution certified by its KKT error.

Why fused (measured on Formulation IV's closed loop, jit): a QP call through
``conic(h=..., g=..., ...)`` with NumPy arguments converts each argument to a ``DM``,
reads ``stats()`` and converts the solution back: 0.59 ms per QP in all (median), of
which qpOASES itself is 0.07-0.12 ms (16 x 16, 15 rows; ``benchmarks/bench_sqp.py``). The fused
Function ``(feedback inputs) -> (x, lam_a, rho, kkt)`` is evaluated into preallocated
arrays (:class:`~lionmpc.numerics.buffered.Buffered`) in one call.

A buffered call returns no solver status, so a solution is accepted when its KKT
error (:func:`kkt_error`, also the generated RTI's test) is at most :data:`KKT_TOL`;
otherwise the QP is solved again by the ordinary call, whose own status decides and is
recorded (qpOASES on the P2D study's QPs: KKT error at most 1.1e-16, none rejected).
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.codegen.nan_safe import all_finite
from lionmpc.numerics.buffered import Buffered

#: the QP solver (``ca.conic`` plugin) and its options: qpOASES on the dense QP
QP_OPTIONS: dict[str, dict[str, Any]] = {
    "qpoases": {"printLevel": "none", "error_on_fail": False},
    "hpipm": {"error_on_fail": False, "hpipm.iter_max": 100},
}

#: a KKT error up to this accepts a QP solution
KKT_TOL = 1e-8


def kkt_error(h: Any, g: Any, a: Any, lba: Any, uba: Any, lbx: Any, ubx: Any, x: Any,
              lam_x: Any, lam_a: Any) -> Any:
    """KKT error of ``min 1/2 x'hx + g'x, lba <= ax <= uba, lbx <= x <= ubx`` at ``(x,
    lam_x, lam_a)`` (CasADi's sign convention: positive multipliers on upper bounds), the
    largest of

    * primal infeasibility (absolute: the QP's own units),
    * stationarity per component, ``|r_i| / (sum_j |h_ij| + |g_i| + |(hx)_i| +
      |(a'lam_a)_i| + |lam_x,i|)`` with ``r = hx + g + a'lam_a + lam_x``: each
      variable's residual relative to the terms of its own row (``sum_j |h_ij|``: the
      gradient change of a unit step, in place of an absolute 1 that would not scale
      with the cost), so that the penalty in the slacks' rows (``c = 1e4`` by default)
      does not loosen the moves' rows (a row of zeros has ``r_i = 0``: error 0),
    * complementarity per constraint, ``|lam_j| min(gap_j, 1) / (1 + |lam_j|)`` (for the
      wrong-signed part of each multiplier the gap is the other bound's, i.e. a
      multiplier of the wrong sign counts in full),

    ``inf`` if any value (point, multipliers or data) is NaN or the point or multipliers
    are infinite (``fmax``/``mmax`` would drop a NaN)."""
    hx, ax, atl = ca.mtimes(h, x), ca.mtimes(a, x), ca.mtimes(a.T, lam_a)
    v, lb, ub = ca.vertcat(x, ax), ca.vertcat(lbx, lba), ca.vertcat(ubx, uba)
    lam = ca.vertcat(lam_x, lam_a)
    pr = ca.mmax(ca.fmax(ca.fmax(lb - v, v - ub), 0))
    r = hx + g + atl + lam_x
    h_row = ca.mtimes(ca.fabs(h), ca.DM.ones(h.size2(), 1))
    st_scale = h_row + ca.fabs(g) + ca.fabs(hx) + ca.fabs(atl) + ca.fabs(lam_x)
    st = ca.mmax(ca.fabs(r) / ca.fmax(st_scale, np.finfo(float).tiny))
    comp = ca.mmax((ca.fmax(lam, 0) * ca.fmin(ub - v, 1) + ca.fmax(-lam, 0)
                    * ca.fmin(v - lb, 1)) / (1 + ca.fabs(lam)))
    err = ca.fmax(pr, ca.fmax(st, comp))
    finite = all_finite(v, lam)
    # NaN anywhere in the data (x <= inf is false only for NaN; comparisons give 0/1)
    data = ca.vertcat(ca.vec(h.nz[:]) if h.nnz() else ca.DM(0, 1), g,
                      ca.vec(a.nz[:]) if a.nnz() else ca.DM(0, 1), lb, ub, r)
    no_nan = ca.mmin(ca.vertcat(ca.le(data, np.inf), 1))
    return ca.if_else(ca.logic_and(finite, no_nan), err, np.inf)


class CondensedQP:
    """The QP of ``feedback``'s outputs solved by the ``ca.conic`` plugin ``solver``
    (:data:`QP_OPTIONS`): :meth:`solve` takes ``feedback``'s inputs (NumPy arrays).

    qpOASES hot-starts from its previous solution, and after a QP with NaN data its
    later solutions carry NaN multipliers (measured: ``lam_x`` NaN on every later call
    of the same instance). So the solver (and the fused Function calling it) is built
    again before the second opinion on an uncertified solution (NaN data give a NaN KKT
    error), non-finite inputs never reach the ordinary call (the feedback's outputs are
    its affine functions), and the next QP after a failed one starts cold as well."""

    def __init__(self, feedback: ca.Function, solver: str = "qpoases") -> None:
        if solver not in QP_OPTIONS:
            raise ValueError(f"qp_solver must be one of {sorted(QP_OPTIONS)}, got {solver!r}")
        self._fb_fn, self._plugin = feedback, solver
        self._feedback = Buffered(feedback)
        #: QP solutions not certified by the fused call (solved again by the ordinary
        #: call; its status decides)
        self.uncertified = 0
        self._stale = False  # rebuild before the next QP (after a failed one)
        self._build()

    def _build(self) -> None:
        feedback = self._fb_fn
        self.solver = ca.conic("sqp_qp", self._plugin, {"h": feedback.sparsity_out("h"),
                                                        "a": feedback.sparsity_out("a")},
                               QP_OPTIONS[self._plugin])
        ins = [ca.MX.sym(feedback.name_in(i), feedback.sparsity_in(i))
               for i in range(feedback.n_in())]
        q = dict(zip(feedback.name_out(), feedback(*ins), strict=True))
        sol = self.solver(h=q["h"], g=q["g"], a=q["a"], lba=q["lba"], uba=q["uba"],
                          lbx=q["lbx"], ubx=q["ubx"])
        kkt = kkt_error(q["h"], q["g"], q["a"], q["lba"], q["uba"], q["lbx"], q["ubx"],
                        sol["x"], sol["lam_x"], sol["lam_a"])
        self._fused = Buffered(ca.Function(
            "sqp_feedback_qp", ins, [sol["x"], sol["lam_a"], q["rho"], kkt],
            feedback.name_in(), ["x", "lam_a", "rho", "kkt"]))

    def solve(self, args: list[Any], fused: bool = True,
              ) -> tuple[dict[str, np.ndarray] | None, str, float]:
        """``(solution, status, wall time [s])``: ``solution`` has ``x`` (moves, then
        slacks), ``lam_a`` and ``rho`` (the residuals at the linearization), or is None
        with the failure in ``status``. The time includes the feedback's evaluation
        (5 us). ``fused`` False: the ordinary calls only (``ConvergedSQP.buffered`` off,
        to measure without: the feedback an ordinary call too)."""
        t0 = time.perf_counter()
        if self._stale:  # after a failure: a cold start
            self._build()
            self._stale = False
        if fused:
            # NaN data give a NaN KKT error: not certified (the data are checked below;
            # testing them first would cost 85 us per QP, four times the call)
            try:
                x, lam_a, rho, kkt = self._fused(*args)
                certified = float(kkt[0, 0]) <= KKT_TOL  # NaN compares False
            except RuntimeError:  # a solver error inside the call: not certified
                certified = False
            if certified:
                return ({"x": x.ravel(), "lam_a": lam_a.ravel(), "rho": rho.ravel()}, "ok",
                        time.perf_counter() - t0)
            self.uncertified += 1
            self._build()  # cold start for the second opinion (and after NaN data)
        if not all(np.all(np.isfinite(a)) for a in args):
            return None, "QP failed: non-finite QP data", time.perf_counter() - t0
        if fused:
            fb = self._feedback
            q: dict[str, Any] = fb.named(*args)
            q["h"], q["a"] = fb.dm("h"), fb.dm("a")
        else:
            q = dict(zip(self._fb_fn.name_out(), self._fb_fn(*args), strict=True))
        try:
            sol = self.solver(h=q["h"], g=q["g"], a=q["a"], lba=q["lba"], uba=q["uba"],
                              lbx=q["lbx"], ubx=q["ubx"])
            stats = self.solver.stats()
        except RuntimeError as exc:
            self._stale = True
            return None, f"QP failed: {str(exc).strip().splitlines()[-1][:120]}", \
                time.perf_counter() - t0
        elapsed = time.perf_counter() - t0
        res = {k: np.asarray(v).ravel() for k, v in sol.items()}
        res["rho"] = np.asarray(q["rho"]).ravel()
        if not stats.get("success", False):
            self._stale = True
            return None, f"QP failed: {stats.get('return_status', 'unknown')}", elapsed
        if not all(np.all(np.isfinite(res[k])) for k in ("x", "lam_a", "lam_x")):
            self._stale = True
            return None, "QP failed: non-finite solution", elapsed
        return res, "ok", elapsed
