"""The SQP iterate (moves, shooting nodes, collocation guesses) and its numeric pieces:
evaluation, merit function, condensed-QP multipliers, shift, layout of ``StepSolution.w``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lionmpc.control.problem import ResolvedProblem
from lionmpc.control.sqp.functions import NEWTON_FAIL, Layout, SQPFunctions, factor
from lionmpc.control.transcription import StepSolution


class IntervalFailure(RuntimeError):
    """The Newton solve of an interval did not converge (or gave non-finite values).

    ``args``: (message, index of the first failed interval)."""

    @property
    def interval(self) -> int:
        return int(self.args[1]) if len(self.args) > 1 else 0

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class Iterate:
    """One SQP iterate.

    Attributes:
        Us: scaled free moves ``U / u_scale``, (nu, m).
        S: shooting nodes (nx, p): ``S[:, 0]`` the state the first interval starts from
            (the measured state in the converged SQP; the predicted one in a prepared
            real-time iteration), ``S[:, i]`` the start of interval i.
        K: collocation unknowns of each interval (guesses or solutions), (nk, p).
    """

    Us: np.ndarray
    S: np.ndarray
    K: np.ndarray

    def pack(self) -> np.ndarray:
        """``StepSolution.w``: ``[vec(Us), vec(S), vec(K)]`` (column-major)."""
        return np.concatenate([self.Us.ravel(order="F"), self.S.ravel(order="F"),
                               self.K.ravel(order="F")])

    @classmethod
    def unpack(cls, w: np.ndarray, lay: Layout) -> Iterate:
        a = lay.nu * lay.m
        b = a + lay.nx * lay.p
        return cls(w[:a].reshape(lay.nu, lay.m, order="F").copy(),
                   w[a:b].reshape(lay.nx, lay.p, order="F").copy(),
                   w[b:].reshape(lay.nk, lay.p, order="F").copy())

    @staticmethod
    def size(lay: Layout) -> int:
        return lay.nu * lay.m + (lay.nx + lay.nk) * lay.p

    def copy(self) -> Iterate:
        return Iterate(self.Us.copy(), self.S.copy(), self.K.copy())


@dataclass
class Evaluation:
    """Nonlinear values at an iterate: collocation solutions ``K`` (nk, p), interval ends
    ``X_end`` (nx, p), outputs ``Y`` (ny, (n+1) p) and defects ``c`` (nx, p-1)."""

    K: np.ndarray
    X_end: np.ndarray
    Y: np.ndarray
    c: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)


def x_end_of(K: np.ndarray, lay: Layout) -> np.ndarray:
    """The interval-end states from the collocation unknowns (Radau: the last point is
    the element end), (nx, p)."""
    dne = (lay.nk - lay.nz) // (lay.nx + lay.nz)
    return K[lay.nx * (dne - 1):lay.nx * dne, :]


def evaluation(out: dict, it: Iterate) -> Evaluation:
    """An :class:`Evaluation` from the outputs of ``evaluate``/``prepare`` (checked)."""
    res = np.asarray(out["res"]).ravel()
    K, Xe, Y = (np.asarray(out[k]) for k in ("K", "X_end", "Y"))
    bad = ~(res <= NEWTON_FAIL) | ~np.all(np.isfinite(K), axis=0)
    if np.any(bad) or not np.all(np.isfinite(Y)):
        # the first failed interval is the cause (chained intervals start from its end)
        first = int(np.argmax(bad)) if np.any(bad) else int(np.argmax(
            ~np.all(np.isfinite(Y), axis=0))) // (Y.shape[1] // res.size)
        raise IntervalFailure(f"Newton solve of interval {first} did not converge "
                              f"(residual {res[first]:.3g} > {NEWTON_FAIL:g})", first)
    c = Xe[:, :-1] - it.S[:, 1:]
    return Evaluation(K, Xe, Y, c, {k: np.asarray(v) for k, v in out.items()
                                    if k not in ("K", "X_end", "Y", "res")})


class Numerics:
    """Cost, merit, multipliers and shift of the SQP on one problem."""

    def __init__(self, fns: SQPFunctions, problem: ResolvedProblem) -> None:
        self.fns, self.lay, self.prob = fns, fns.layout, problem
        cfg = problem.config
        self.cfg = cfg
        lay = self.lay
        self.soft = cfg.soft_constraints and lay.n_rows > 0
        self.row_b = np.array([r[2] for r in lay.rows], dtype=int)
        self.row_side = np.array([r[3] for r in lay.rows], dtype=float)
        nb = len(problem.bounded_index)
        self.row_col = np.array([r[0] * (lay.n + 1) + r[1] for r in lay.rows], dtype=int)
        self.row_jb = np.array([r[1] * nb + r[2] for r in lay.rows], dtype=int)
        self.row_int = np.array([r[0] for r in lay.rows], dtype=int)
        self.nq = factor(problem.Q).shape[0]  # tracking residuals per interval
        # the controlled outputs at the interval ends, as index arrays into Y
        self._end_cols = (np.arange(lay.p) * (lay.n + 1) + lay.n)[None, :]
        self._ctrl_rows = np.asarray(problem.controlled_index, dtype=int)[:, None]

    # -- values ---------------------------------------------------------------------------
    def evaluate(self, it: Iterate) -> Evaluation:
        Ui = self.plan(it.Us)
        out = self.fns.evaluate(it.K, it.S, Ui.T)
        return evaluation(dict(zip(("K", "X_end", "Y", "res"), out, strict=True)), it)

    def plan(self, Us: np.ndarray) -> np.ndarray:
        """(p, nu) plan in input units from the scaled moves (moves after m held)."""
        U = (Us * self.prob.u_scale[:, None]).T
        return U[np.minimum(np.arange(self.lay.p), self.lay.m - 1)]

    def violations(self, ev: Evaluation, bias: np.ndarray, backoff: np.ndarray) -> np.ndarray:
        """Bound violation of each row (>= 0) [output units]."""
        if not self.lay.n_rows:
            return np.zeros(0)
        prob = self.prob
        y = ev.Y[prob.bounded_index[self.row_b], self.row_col] + bias[self.row_b]
        ub = prob.y_ub[self.row_b] - backoff[self.row_b]
        lb = prob.y_lb[self.row_b] + backoff[self.row_b]
        v = np.where(self.row_side > 0, y - ub, lb - y)
        return np.maximum(v, 0.0)

    def costs(self, ev: Evaluation, it: Iterate, u_prev: np.ndarray,
              v_set: np.ndarray) -> tuple[float, float]:
        """(tracking, move) costs (unscaled) at an evaluated iterate."""
        prob = self.prob
        e = ev.Y[self._ctrl_rows, self._end_cols] - np.asarray(v_set).T
        J_t = float(np.sum(e * (prob.Q @ e)))
        # moves in input units (nu, m), each minus the one before (u_prev first)
        U = it.Us * prob.u_scale[:, None]
        dU = U - np.hstack([np.reshape(u_prev, (-1, 1)), U[:, :-1]])
        J_m = float(np.sum(dU * (prob.R @ dU)))
        return J_t, J_m

    def merit(self, ev: Evaluation, it: Iterate, u_prev: np.ndarray, v_set: np.ndarray,
              bias: np.ndarray, backoff: np.ndarray, nu: float) -> tuple[float, float]:
        """(L1 merit (scaled), objective (unscaled: tracking + move + penalty))."""
        cfg = self.cfg
        J_t, J_m = self.costs(ev, it, u_prev, v_set)
        viol = self.violations(ev, bias, backoff)
        defects = float(np.abs(ev.c).sum())
        if self.soft:
            obj = J_t + J_m + cfg.soft_penalty * float(viol.sum())
            return cfg.cost_scale * obj + nu * defects, obj
        obj = J_t + J_m
        return cfg.cost_scale * obj + nu * (defects + float(viol.sum())), obj

    # -- warm start -----------------------------------------------------------------------
    def shifted(self, it: Iterate, x0: np.ndarray) -> Iterate:
        """The iterate shifted by one interval, starting at ``x0``; the last interval
        repeats the old last one, its collocation states translated by that interval's
        state change (the same increments from its new start: measured 0.38 -> 2e-8
        after 8 simplified Newton iterations, against 1.6e-4 untranslated)."""
        lay = self.lay
        Us = np.hstack([it.Us[:, 1:], it.Us[:, -1:]])
        x_last = x_end_of(it.K[:, -1:], lay)
        S = np.hstack([it.S[:, 1:], x_last])
        S[:, 0] = np.ravel(x0)
        K = np.hstack([it.K[:, 1:], it.K[:, -1:]])
        dne = (lay.nk - lay.nz) // (lay.nx + lay.nz)
        K[:lay.nx * dne, -1] += np.tile(x_last[:, 0] - it.S[:, -1], dne)
        lb, ub = self.prob.u_lb / self.prob.u_scale, self.prob.u_ub / self.prob.u_scale
        return Iterate(np.clip(Us, lb[:, None], ub[:, None]), S, K)

    def from_collocation(self, sol: StepSolution, d_ne: int) -> Iterate | None:
        """The SQP iterate of a :class:`~lionmpc.control.collocation.DirectCollocation`
        solution (same discretization: its states at the collocation points are the
        intervals' unknowns, its last point of each interval the next node)."""
        lay = self.lay
        if sol.w is None:
            return None
        w = np.asarray(sol.w)
        nx, nz, p, m = lay.nx, lay.nz, lay.p, lay.m
        n_u, n_pts = lay.nu * m, p * d_ne
        n_s = w.size - n_u - (nx + nz) * n_pts - nz * m
        if n_s < 0:
            return None
        o = n_u + n_s
        Xc = w[o:o + nx * n_pts].reshape(nx, n_pts, order="F")
        o += nx * n_pts
        Zc = w[o:o + nz * n_pts].reshape(nz, n_pts, order="F")
        o += nz * n_pts
        Z0 = w[o:o + nz * m].reshape(nz, m, order="F")
        K = np.zeros((lay.nk, p))
        S = np.zeros((nx, p))
        for i in range(p):
            cols = slice(i * d_ne, (i + 1) * d_ne)
            z0 = Z0[:, i] if i < m else Zc[:, i * d_ne]
            K[:, i] = np.concatenate([Xc[:, cols].ravel(order="F"),
                                      Zc[:, cols].ravel(order="F"), z0])
            if i > 0:
                S[:, i] = Xc[:, i * d_ne - 1]
        Us = w[:n_u].reshape(lay.nu, m, order="F")
        return Iterate(Us.copy(), S, K)
