"""The CasADi Functions of the structure-exploiting SQP (no Python inside any of them).

One *interval* (input held) is the default collocation transcription's discretization:
``collocation_elements`` Radau elements of degree ``collocation_degree``. Its
collocation unknowns ``K = (X_c, Z_c, Z_0)`` (differential and algebraic states at the
collocation points, and the algebraic states just after the input change) solve the
residual ``R(K; s, u) = 0`` of the same equations as
:mod:`lionmpc.control.collocation`::

    sum_r C[r, j] X_r = h f(X_j, Z_j, u),   0 = g(X_j, Z_j, u)   (each element, j = 1..d)
    0 = g(s, Z_0, u)                                              (right limit)

by Newton's method (``ca.rootfinder``, ``fast_newton``: code-generable), so an interval is
a function ``(s, u) -> (x_end, outputs at the constraint points)`` whose derivatives
CasADi takes by the implicit function theorem (one factorization of dR/dK at the root).

:func:`build_functions` returns

* ``evaluate(Kg, S, Ui) -> (K, X_end, Y, res)``: the p intervals (mapped) at nodes ``S``
  (nx, p) and per-interval inputs ``Ui`` (nu, p), from the guesses ``Kg`` (nk, p);
  ``Y`` (ny, (n+1) p) the outputs at the points j = 0..n of each interval, ``res`` the
  largest Newton residual per interval (a non-converged Newton solve is detected by it);
* ``prepare(Kg, S, Us) -> ...``: the same plus the linearization, condensed onto the
  scaled free moves ``Us`` (nu, m) with the initial-state deviation ``dx0`` kept as a
  parameter (initial-value embedding; see :func:`build_functions`);
* ``feedback(prep..., x0, u_prev, v_set, y_bias, backoff) -> QP data``: affine in the
  sample's data, the dense QP over (``dUs``, slacks) for ``ca.conic``;
* ``linearize(Kg, x0, Us)`` / ``simulate(Kg, x0, Us)``: the intervals chained from the
  state ``x0`` (no defects), linearized along the moves only / values only (the
  converged SQP's iterations).

The real-time iteration's step is ``prepare`` (after the previous feedback), then
``feedback`` and the QP; the converged SQP's is ``linearize``, ``feedback``, the QP and a
line search over ``linearize``/``simulate``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.codegen.nan_safe import finite_norm_inf
from lionmpc.control.problem import ResolvedProblem
from lionmpc.models.dae import DAEModel

#: Newton settings of the interval rootfinder: residuals (state units: the P2D states are
#: scaled O(1)) to 1e-10, below IPOPT's 1e-8 on the same equations in the collocation NLP.
#: ``error_on_fail`` False: a failed solve returns its last iterate (CasADi 3.8 otherwise
#: raises and prints every input vector of the enclosing Functions); the residual check
#: (:data:`NEWTON_FAIL`) turns it into an ``IntervalFailure`` with its reason
NEWTON_OPTIONS = {"abstol": 1e-10, "abstolStep": 1e-14, "max_iter": 30, "error_on_fail": False}

#: the Newton tolerance inside ``linearize``: the rootfinder stops at 1e-8, then one more
#: Newton step with the factorization of dR/dK that the sensitivities need anyway (one
#: QR, the residual as one more right-hand side) takes the residual to ~1e-16 (Newton's
#: quadratic rate; checked: ``res`` is the residual after that step, and a solve above
#: :data:`NEWTON_FAIL` fails). The iterate is the same as the rootfinder's at 1e-10
#: with its next iteration, one factorization fewer whenever the residual was between
#: 1e-10 and 1e-8 after the penultimate one; the sensitivities are taken 1e-8 (in K)
#: from the root instead of 1e-10 (relative effect on the QP's Jacobians ~1e-8)
NEWTON_LIN_ABSTOL = 1e-8

#: an interval whose Newton residual stays above this failed (the rootfinder returns its
#: last iterate without raising: ``error_on_fail`` False)
NEWTON_FAIL = 1e-7


def factor(W: np.ndarray) -> np.ndarray:
    """``L`` with ``L^T L = W`` for a symmetric PSD weight (zero rows dropped)."""
    lam, V = np.linalg.eigh(W)
    keep = lam > 1e-14 * max(float(np.max(np.abs(lam))), 1e-300)
    return (np.sqrt(lam[keep])[:, None] * V[:, keep].T) if np.any(keep) else np.zeros((0,
                                                                                         len(W)))


@dataclass(frozen=True)
class Layout:
    """Sizes and index sets of the SQP (shared by the Functions and the solver).

    Attributes:
        nx, nz, nu, ny, p, m: model and horizon sizes.
        n: constraint points per interval after the right limit (``constraint_substeps``).
        nk: collocation unknowns per interval.
        rows: the bound rows in the order of the other transcriptions: per constraint
            point ``(i, j)`` and bounded output, upper side (if finite) then lower:
            ``(i, j, b, +1 | -1)``.
        n_res: least-squares residuals (tracking p n_v' + moves m nu', Q and R factored).
    """

    nx: int
    nz: int
    nu: int
    ny: int
    p: int
    m: int
    n: int
    nk: int
    rows: tuple[tuple[int, int, int, int], ...]
    n_res: int

    @property
    def n_rows(self) -> int:
        return len(self.rows)


def make_layout(model: DAEModel, problem: ResolvedProblem) -> Layout:
    cfg = problem.config
    nx, nz, nu = model.nx, model.nz, model.nu
    nk = (nx + nz) * cfg.collocation_degree * cfg.collocation_elements + nz
    rows = []
    for i, j in problem.constraint_points():
        for b in range(len(problem.bounded_index)):
            if np.isfinite(problem.y_ub[b]):
                rows.append((i, j, b, 1))
            if np.isfinite(problem.y_lb[b]):
                rows.append((i, j, b, -1))
    n_res = cfg.p * factor(problem.Q).shape[0] + cfg.m * factor(problem.R).shape[0]
    return Layout(nx, nz, nu, len(model.outputs), cfg.p, cfg.m, cfg.constraint_substeps, nk,
                  tuple(rows), n_res)


def interval_residual(model: DAEModel, problem: ResolvedProblem) -> ca.Function:
    """``R(K, s, u)``, the collocation equations of one interval (SX), and the outputs
    ``(x_end, Y)`` at its points j = 0..n, as ``ca.Function("interval_eq", [K, s, u],
    [R, x_end, Y])``."""
    cfg = problem.config
    nx, nz, nu = model.nx, model.nz, model.nu
    d, ne, n = cfg.collocation_degree, cfg.collocation_elements, cfg.constraint_substeps
    h = cfg.dt / ne
    tau = ca.collocation_points(d, "radau")
    C, D, _ = ca.collocation_coeff(tau)
    C, D = np.asarray(C), np.asarray(D).ravel()
    f, out = model.dae_function, model.output_function
    K = ca.SX.sym("K", (nx + nz) * d * ne + nz)
    s, u = ca.SX.sym("s", nx), ca.SX.sym("u", nu)
    Xc = ca.reshape(K[: nx * d * ne], nx, d * ne)
    Zc = ca.reshape(K[nx * d * ne: (nx + nz) * d * ne], nz, d * ne)
    Z0 = K[(nx + nz) * d * ne:]
    res = []
    Y = [out(s, Z0, u)]
    Xk = s
    per_point = ne // n
    for e in range(ne):
        Xs = ca.horzcat(Xk, Xc[:, e * d:(e + 1) * d])
        for j in range(d):
            ode, alg = f(Xc[:, e * d + j], Zc[:, e * d + j], u)
            res += [Xs @ C[:, j] - h * ode, alg]
        Xk = Xs @ D
        if (e + 1) % per_point == 0:
            Y.append(out(Xk, Zc[:, (e + 1) * d - 1], u))
    res.append(f(s, Z0, u)[1])
    return ca.Function("interval_eq", [K, s, u], [ca.vertcat(*res), Xk, ca.horzcat(*Y)],
                       ["K", "s", "u"], ["R", "x_end", "Y"])


@dataclass(frozen=True)
class SQPFunctions:
    """The Functions of :func:`build_functions` and their layout."""

    layout: Layout
    rootfinder: ca.Function
    evaluate: ca.Function
    prepare: ca.Function
    feedback: ca.Function
    linearize: ca.Function
    simulate: ca.Function

    def as_dict(self) -> dict[str, ca.Function]:
        return {"rootfinder": self.rootfinder, "evaluate": self.evaluate,
                "prepare": self.prepare, "feedback": self.feedback,
                "linearize": self.linearize, "simulate": self.simulate}


#: the Functions a converged SQP calls, and those real-time iterations add
SOLVE_FUNCTIONS = ("linearize", "simulate", "feedback")
RTI_FUNCTIONS = ("prepare", "evaluate")


def interval_jacobian(eq: ca.Function, problem: ResolvedProblem) -> ca.Function:
    """``(K, s, u) -> (R_K, R_q, o_K, o_q, R)`` of the interval equations ``eq``
    (:func:`interval_residual`), ``q = (s, u)``, with the outputs ``o`` whose
    sensitivities the SQP needs: ``x_end``, the bounded outputs at the points j = 0..n
    (stacked by point), the controlled outputs at the interval end (SX)."""
    Ksx = ca.SX.sym("K", eq.size1_in(0))
    ssx, usx = ca.SX.sym("s", eq.size1_in(1)), ca.SX.sym("u", eq.size1_in(2))
    bidx = [int(i) for i in problem.bounded_index]
    cidx = [int(i) for i in problem.controlled_index]
    qsx = ca.vertcat(ssx, usx)
    R_sx, xe_sx, Y_sx = eq(Ksx, ssx, usx)
    o_sx = ca.vertcat(xe_sx, ca.vec(Y_sx[bidx, :]) if bidx else ca.SX(0, 1),
                      Y_sx[cidx, problem.config.constraint_substeps])
    return ca.Function("interval_jac", [Ksx, ssx, usx],
                       [ca.jacobian(R_sx, Ksx), ca.jacobian(R_sx, qsx),
                        ca.jacobian(o_sx, Ksx), ca.jacobian(o_sx, qsx), R_sx])


def build_functions(model: DAEModel, problem: ResolvedProblem,
                    newton: str = "fast_newton", newton_correction: bool = True,
                    simplified: Any = None) -> SQPFunctions:
    """Build the SQP's Functions for ``problem`` on ``model``.

    ``simplified``: a :class:`~lionmpc.control.sqp.simplified.SimplifiedNewton`, or
    None: ``linearize``, ``simulate`` and ``evaluate`` solve each interval by the
    simplified Newton iteration and fall back to the exact path per interval where it
    did not converge (:func:`~lionmpc.control.sqp.simplified.hybrid`); the other
    Functions are unchanged.

    ``newton_correction``: ``linearize``'s interval solves stop at
    :data:`NEWTON_LIN_ABSTOL` and take their last Newton step on the sensitivities'
    factorization (default); False: the rootfinder to 1e-10, then the sensitivities.

    Condensing: with ``ds_i = Tx_i dx0 + Tu_i dUs + t_i`` (``ds_0 = dx0 = x0 - s_0``,
    ``ds_{i+1} = A_i ds_i + B_i dU_i + c_i`` with the defects ``c_i = x_end_i - s_{i+1}``)
    the least-squares residuals are ``rho0 + Jx dx0 + Ju dUs`` (tracking
    ``L_Q (v_i - v_set,i)`` without ``v_set``, moves ``L_R (U_i - U_{i-1})`` without
    ``u_prev``: both enter in ``feedback``), the bounded outputs at the rows' points
    ``yb0 + Yx dx0 + Yu dUs``.

    ``prepare(Kg, S, Us)`` returns, in order: ``K, X_end, Y, res`` (as ``evaluate``),
    ``rho0, Jx, Ju, yb0, Yx, Yu`` (condensed model), ``Tx, Tu, t`` (node expansion,
    nodes 1..p-1 stacked), ``A, dVs, dYs`` (per-interval blocks for the multipliers:
    ``dx_end/ds`` (nx, nx p), residual and row Jacobians w.r.t. the interval's node).
    """
    cfg = problem.config
    lay = make_layout(model, problem)
    nx, nu, p, m, n, nk = lay.nx, lay.nu, lay.p, lay.m, lay.n, lay.nk
    eq = interval_residual(model, problem)
    Ksx, ssx, usx = ca.SX.sym("K", nk), ca.SX.sym("s", nx), ca.SX.sym("u", nu)
    R = eq(Ksx, ssx, usx)[0]
    rf = ca.rootfinder("interval_newton", newton,
                       {"x": Ksx, "p": ca.vertcat(ssx, usx), "g": R}, NEWTON_OPTIONS)

    bidx = [int(i) for i in problem.bounded_index]
    cidx = [int(i) for i in problem.controlled_index]
    Kg, s, u = ca.MX.sym("Kg", nk), ca.MX.sym("s", nx), ca.MX.sym("u", nu)
    K = rf(Kg, ca.vertcat(s, u))
    Rk, x_end, Y = eq(K, s, u)
    res = finite_norm_inf(Rk)
    one = ca.Function("interval", [Kg, s, u], [K, x_end, Y, res])
    evaluate = one.map("evaluate", "serial", p, [], [])

    # linearization of one interval: x_end and the bounded/controlled outputs
    # sensitivities by the implicit function theorem, written out (one sparse QR of
    # dR/dK at the root, nx + nu right-hand sides): d out/dq = out_q - out_K R_K^-1 R_q
    jac = interval_jacobian(eq, problem)
    RK, Rq, oK, oq, _ = jac(K, s, u)
    J_all = oq - oK @ ca.solve(RK, Rq, "qr")
    lin = ca.Function("interval_lin", [Kg, s, u], [K, x_end, Y, res, J_all])
    # directional version: sensitivities along the seeds D (nx + nu, nd) only, with the
    # last Newton step on the sensitivities' factorization (NEWTON_LIN_ABSTOL)
    nd = nu * m
    Dq = ca.MX.sym("D", nx + nu, nd)
    if newton_correction:
        rf_lin = ca.rootfinder("interval_newton_lin", newton,
                               {"x": Ksx, "p": ca.vertcat(ssx, usx), "g": R},
                               {**NEWTON_OPTIONS, "abstol": NEWTON_LIN_ABSTOL})
        K2 = rf_lin(Kg, ca.vertcat(s, u))
        RK2, Rq2, oK2, oq2, R2 = jac(K2, s, u)
        sol = ca.solve(RK2, ca.horzcat(R2, Rq2 @ Dq), "qr")
        K3 = K2 - sol[:, 0]
        dK = -sol[:, 1:]
        Rk3, x_end3, Y3 = eq(K3, s, u)
        lin_dir = ca.Function("interval_lin_dir", [Kg, s, u, Dq],
                              [K3, x_end3, Y3, finite_norm_inf(Rk3), oq2 @ Dq + oK2 @ dK, dK])
    else:
        dK = -ca.solve(RK, Rq @ Dq, "qr")
        lin_dir = ca.Function("interval_lin_dir", [Kg, s, u, Dq],
                              [K, x_end, Y, res, oq @ Dq + oK @ dK, dK])
    lin_map = lin.map("linearize", "serial", p, [], [])
    one_chain = one
    if simplified is not None:
        from lionmpc.control.sqp.simplified import hybrid, simplified_interval

        lin_s, one_s = simplified_interval(model, problem, eq, nd, simplified.pivot_point,
                                           simplified.iterations, simplified.refinements,
                                           jac=jac)
        lin_dir = hybrid(lin_s, lin_dir, "interval_lin_dir_hybrid")
        res_g = ca.Function("guess_residual", [Ksx, ssx, usx], [finite_norm_inf(R)])
        one_chain = hybrid(one_s, one, "interval_hybrid", res_g)
        evaluate = one_chain.map("evaluate", "serial", p, [], [])

    nb = len(bidx)
    nv = len(cidx)
    LQ, LR = factor(problem.Q), factor(problem.R)
    us = ca.DM(problem.u_scale)
    nU = nu * m

    KgM = ca.MX.sym("Kg", nk, p)
    S = ca.MX.sym("S", nx, p)
    Us = ca.MX.sym("Us", nu, m)
    U = ca.diag(us) @ Us
    Ui = ca.horzcat(*[U[:, min(i, m - 1)] for i in range(p)])
    Kout, Xend, Yout, resout, Jout = lin_map(KgM, S, Ui)
    ncols = nx + nu
    nrow_j = nx + nb * (n + 1) + nv
    Tx: Any = ca.MX.eye(nx)
    Tu: Any = ca.MX(nx, nU)
    t: Any = ca.MX(nx, 1)
    rho0, Jx, Ju = [], [], []
    ybr = {}   # (i, j, b) -> (value, x row, u row)
    Tx_l, Tu_l, t_l, A_l, dV_l, dY_l = [], [], [], [], [], []
    for i in range(p):
        k = min(i, m - 1)
        Ji = Jout[:, i * ncols:(i + 1) * ncols]
        A, B = Ji[:nx, :nx], Ji[:nx, nx:]
        dYs = Ji[nx:nx + nb * (n + 1), :nx]
        dYu = Ji[nx:nx + nb * (n + 1), nx:]
        dVs, dVu = Ji[nx + nb * (n + 1):nrow_j, :nx], Ji[nx + nb * (n + 1):nrow_j, nx:]
        Ek = ca.DM(nu, nU)
        for r in range(nu):
            Ek[r, k * nu + r] = float(problem.u_scale[r])
        A_l.append(A)
        dY_l.append(dYs)
        # tracking residual at the interval end
        if LQ.shape[0]:
            L = ca.DM(LQ)
            rho0.append(L @ (Yout[cidx, i * (n + 1) + n] + dVs @ t))
            Jx.append(L @ dVs @ Tx)
            Ju.append(L @ (dVs @ Tu + dVu @ Ek))
            dV_l.append(L @ dVs)
        yv = (ca.vec(Yout[bidx, i * (n + 1):(i + 1) * (n + 1)]) if nb else ca.MX(0, 1))
        ybr[i] = (yv + dYs @ t, dYs @ Tx, dYs @ Tu + dYu @ Ek)
        if i < p - 1:  # next node
            c = Xend[:, i] - S[:, i + 1]
            Tx = A @ Tx
            Tu = A @ Tu + B @ Ek
            t = A @ t + c
            Tx_l.append(Tx)
            Tu_l.append(Tu)
            t_l.append(t)
    if LR.shape[0]:
        L = ca.DM(LR)
        for i in range(m):
            du = U[:, i] - (U[:, i - 1] if i > 0 else 0)
            E = ca.DM(nu, nU)
            for r in range(nu):
                E[r, i * nu + r] = float(problem.u_scale[r])
                if i > 0:
                    E[r, (i - 1) * nu + r] = -float(problem.u_scale[r])
            rho0.append(L @ du)
            Jx.append(ca.MX(LR.shape[0], nx))
            Ju.append(L @ E)
    yb0, Yx, Yu = [], [], []
    for (i, j, b, _side) in lay.rows:
        r = j * nb + b
        v, rx, ru = ybr[i]
        yb0.append(v[r])
        Yx.append(rx[r, :])
        Yu.append(ru[r, :])

    def cat(rows: list, ncol: int) -> Any:
        return ca.vertcat(*rows) if rows else ca.MX(0, ncol)

    outs = [Kout, Xend, Yout, resout,
            cat(rho0, 1), cat(Jx, nx), cat(Ju, nU), cat(yb0, 1), cat(Yx, nx), cat(Yu, nU),
            cat(Tx_l, nx), cat(Tu_l, nU), cat(t_l, 1),
            ca.horzcat(*A_l), ca.horzcat(*dV_l) if dV_l else ca.MX(0, nx * p),
            ca.horzcat(*dY_l) if nb else ca.MX(0, nx * p)]
    onames = ["K", "X_end", "Y", "res", "rho0", "Jx", "Ju", "yb0", "Yx", "Yu", "Tx", "Tu",
              "t", "A", "dV", "dY"]
    prepare = ca.Function("sqp_prepare", [KgM, S, Us], outs, ["Kg", "S", "Us"], onames)

    # -- feedback: the QP at the sample's data (affine) -----------------------------------
    P = {nm: ca.MX.sym(nm, prepare.size_out(k)) for k, nm in enumerate(onames)
         if nm in ("rho0", "Jx", "Ju", "yb0", "Yx", "Yu")}
    x0, s0 = ca.MX.sym("x0", nx), ca.MX.sym("s0", nx)
    u_prev = ca.MX.sym("u_prev", nu)
    v_set = ca.MX.sym("v_set", nv, p)
    bias, backoff = ca.MX.sym("y_bias", nb), ca.MX.sym("backoff", nb)
    Us0 = ca.MX.sym("Us", nu, m)
    dx0 = x0 - s0
    # parameter part of the residuals: - L_Q v_set,i (tracking), - L_R u_prev (first move)
    par = []
    if LQ.shape[0]:
        par += [ca.DM(LQ) @ v_set[:, i] for i in range(p)]
    if LR.shape[0]:
        par += [ca.DM(LR) @ u_prev] + [ca.DM.zeros(LR.shape[0], 1)] * (m - 1)
    rho = P["rho0"] + P["Jx"] @ dx0 - (ca.vertcat(*par) if par else 0)
    cs = float(cfg.cost_scale)
    soft = cfg.soft_constraints and lay.n_rows > 0
    nsl = lay.n_rows if soft else 0
    H = 2 * cs * (P["Ju"].T @ P["Ju"])
    gU = 2 * cs * (P["Ju"].T @ rho)
    H_qp = ca.diagcat(H, ca.MX(nsl, nsl))
    g_qp = ca.vertcat(gU, ca.DM.ones(nsl, 1) * cs * cfg.soft_penalty)
    y_now = P["yb0"] + P["Yx"] @ dx0
    lba_l, uba_l = [], []
    for r, (_i, _j, b, sgn) in enumerate(lay.rows):
        yr = y_now[r] + bias[b]
        # upper rows: y + Yu dU - s <= y_UB - backoff; lower: y + Yu dU + s >= y_LB + backoff
        if sgn > 0:
            lba_l.append(ca.MX(-np.inf))
            uba_l.append(float(problem.y_ub[b]) - backoff[b] - yr)
        else:
            lba_l.append(float(problem.y_lb[b]) + backoff[b] - yr)
            uba_l.append(ca.MX(np.inf))
    lba, uba = cat(lba_l, 1), cat(uba_l, 1)
    side = ca.DM([float(r[3]) for r in lay.rows]) if lay.n_rows else ca.DM(0, 1)
    A_qp = ca.horzcat(P["Yu"], -ca.diag(side)) if soft else P["Yu"]
    ones_m = ca.DM.ones(1, m)
    lbx = ca.vertcat(ca.vec(ca.DM(problem.u_lb / problem.u_scale) @ ones_m) - ca.vec(Us0),
                     ca.DM.zeros(nsl, 1))
    ubx = ca.vertcat(ca.vec(ca.DM(problem.u_ub / problem.u_scale) @ ones_m) - ca.vec(Us0),
                     ca.DM.inf(nsl, 1))
    f_ins = [P[k] for k in ("rho0", "Jx", "Ju", "yb0", "Yx", "Yu")]
    feedback = ca.Function(
        "sqp_feedback", [*f_ins, s0, Us0, x0, u_prev, v_set, bias, backoff],
        [H_qp, g_qp, A_qp, lba, uba, lbx, ubx, rho],
        ["rho0", "Jx", "Ju", "yb0", "Yx", "Yu", "s0", "Us", "x0", "u_prev", "v_set",
         "y_bias", "backoff"],
        ["h", "g", "a", "lba", "uba", "lbx", "ubx", "rho"])
    linearize = _sequential(problem, lay, lin_dir, LQ, LR, bidx, cidx)
    # the chained intervals without derivatives (the converged SQP's last point)
    KgM2, x0c, Usc = ca.MX.sym("Kg", nk, p), ca.MX.sym("x0", nx), ca.MX.sym("Us", nu, m)
    Uc = ca.diag(us) @ Usc
    xc: Any = x0c
    outs_c: list[list] = [[], [], [], [], []]
    for i in range(p):
        Kc, xe_c, Yc, rc = one_chain(KgM2[:, i], xc, Uc[:, min(i, m - 1)])
        for lst, v in zip(outs_c, (Kc, xe_c, Yc, rc, xc), strict=True):
            lst.append(v)
        xc = xe_c
    simulate = ca.Function(
        "sqp_simulate", [KgM2, x0c, Usc],
        [ca.horzcat(*outs_c[0]), ca.horzcat(*outs_c[1]), ca.horzcat(*outs_c[2]),
         ca.vertcat(*outs_c[3]), ca.horzcat(*outs_c[4])],
        ["Kg", "x0", "Us"], ["K", "X_end", "Y", "res", "S"])
    return SQPFunctions(lay, rf, evaluate, prepare, feedback, linearize, simulate)


def _sequential(problem: ResolvedProblem, lay: Layout, lin_dir: ca.Function,
                LQ: np.ndarray, LR: np.ndarray, bidx: list[int], cidx: list[int],
                ) -> ca.Function:
    """``linearize(Kg, x0, Us)``: the intervals chained from ``x0`` (each node the previous
    interval's end: no defects) and the sensitivities of the residuals and bound rows with
    respect to the scaled moves only (forward, ``nu m`` directions per interval), in the
    output layout of ``prepare`` (``Jx``, ``Yx`` zero: the state is fixed), plus the nodes
    ``S`` and ``dK`` (nk, nu m p), the collocation unknowns' sensitivities (the Newton
    guesses of a trial point are predicted with them)."""
    nx, nu, p, m, n, nk = lay.nx, lay.nu, lay.p, lay.m, lay.n, lay.nk
    nb, nU = len(bidx), nu * m
    KgM, x0, Us = ca.MX.sym("Kg", nk, p), ca.MX.sym("x0", nx), ca.MX.sym("Us", nu, m)
    us = problem.u_scale
    U = ca.diag(ca.DM(us)) @ Us
    x: Any = x0
    Tu: Any = ca.MX(nx, nU)
    Ks, Xe, Ys, rs, S, dKs = [], [], [], [], [], []
    rho0, Ju, ybr = [], [], {}
    for i in range(p):
        k = min(i, m - 1)
        Ek = ca.DM(nu, nU)
        for r in range(nu):
            Ek[r, k * nu + r] = float(us[r])
        D = ca.vertcat(Tu, Ek)
        K, xe, Y, res, J, dK = lin_dir(KgM[:, i], x, U[:, k], D)
        dKs.append(dK)
        S.append(x)
        Ks.append(K)
        Xe.append(xe)
        Ys.append(Y)
        rs.append(res)
        dY = J[nx:nx + nb * (n + 1), :]
        dV = J[nx + nb * (n + 1):, :]
        if LQ.shape[0]:
            rho0.append(ca.DM(LQ) @ Y[cidx, n])
            Ju.append(ca.DM(LQ) @ dV)
        ybr[i] = (ca.vec(Y[bidx, :]) if nb else ca.MX(0, 1), dY)
        Tu = J[:nx, :]
        x = xe
    if LR.shape[0]:
        L = ca.DM(LR)
        for i in range(m):
            E = ca.DM(nu, nU)
            for r in range(nu):
                E[r, i * nu + r] = float(us[r])
                if i > 0:
                    E[r, (i - 1) * nu + r] = -float(us[r])
            rho0.append(L @ (U[:, i] - (U[:, i - 1] if i > 0 else 0)))
            Ju.append(L @ E)
    yb0 = [ybr[i][0][j * nb + b] for (i, j, b, _s) in lay.rows]
    Yu = [ybr[i][1][j * nb + b, :] for (i, j, b, _s) in lay.rows]

    def cat(rows: list, ncol: int) -> Any:
        return ca.vertcat(*rows) if rows else ca.MX(0, ncol)

    rho0v, yb0v = cat(rho0, 1), cat(yb0, 1)
    outs = [ca.horzcat(*Ks), ca.horzcat(*Xe), ca.horzcat(*Ys), ca.vertcat(*rs),
            rho0v, ca.MX(rho0v.numel(), nx), cat(Ju, nU), yb0v, ca.MX(yb0v.numel(), nx),
            cat(Yu, nU), ca.horzcat(*S), ca.horzcat(*dKs)]
    return ca.Function("sqp_linearize", [KgM, x0, Us], outs, ["Kg", "x0", "Us"],
                       ["K", "X_end", "Y", "res", "rho0", "Jx", "Ju", "yb0", "Yx", "Yu", "S",
                        "dK"])
