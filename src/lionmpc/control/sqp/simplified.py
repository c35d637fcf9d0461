"""The SQP interval solved by the simplified Newton iteration of Radau IIA (one Jacobian,
the stage system decoupled by the eigenvectors of ``A^{-1}``), as code-generable
CasADi Functions, and the hybrid that falls back to the exact Newton path per interval.

An interval of the SQP (one Radau IIA element of degree ``d``, see
:func:`lionmpc.control.sqp.functions.interval_residual`) has the collocation unknowns
``K = (X_1..X_d, Z_1..Z_d, Z_0)``. Written for the stage increments ``W_j - (s, .)``
the stage equations are RADAU5's

    G_j(W) = (1/h) sum_r Ainv[j, r] M (W_r - w_0) - F(W_j, u) = 0,   M = diag(I_nx, 0)

(``Ainv = A^{-1}`` of the Radau IIA tableau: the transpose of the collocation
derivative matrix), and the right limit ``g(s, Z_0, u) = 0`` is decoupled from them.
With ONE Jacobian ``J = dF/dw`` for all stages, ``dG/dW = (1/h) Ainv (x) M - I (x) J``,
and ``Ainv = T Lambda T^{-1}`` (``d`` even: ``d/2`` complex pairs; odd: one real root
more) turns its solve into ``ceil(d/2)`` systems of size ``nx + nz``,

    (lambda_k / h) M - J      (lambda_k = alpha_k - i beta_k, or real gamma),

each factorized once (static pivot order, :mod:`lionmpc.codegen.sparse_lu`) and used by
all iterations: ``iterations`` simplified Newton steps on ``K``, then ``refinements``
steps of iterative refinement of the sensitivities ``dK = -R_K^{-1} R_q D`` (the exact
``R_K`` times the iterate, the simplified matrix as the preconditioner: the implicit
function theorem's derivatives at the root, converging at the rate of the Newton
iteration). The right limit's ``g_z`` (nz x nz) the same way. Three SX Functions, the
factorization, one iteration and one preconditioner application, are called from an
MX Function at most ``iterations`` / ``refinements`` times, in blocks of
:data:`BLOCK` that stop early once converged (conditional calls), so the generated
code holds each once (for the P2D controller, 66 states: 42 k / 31 k / 21 k
instructions).

Why (measured, ``benchmarks/bench_sqp_simplified.py``, docs/codegen.md): the exact
path takes 3-5 sparse QR factorizations of the 297-unknown dR/dK per interval; this one
factorization of two 66 x 66 complex systems: ``linearize`` 5.2x, the converged SQP step
about 3x faster, compiled both.

Which Jacobian: the stages' mean state of the guess (``K`` in), so the iteration's
contraction is the variation of ``J`` over the interval, not its change over a step.
The result is valid when the returned residual (``res``, max |R| as the exact path's)
is small: :func:`hybrid` checks it (and the sensitivities' last step) and takes the
exact Newton path for that interval otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.codegen.nan_safe import all_finite, finite_norm_inf
from lionmpc.codegen.sparse_lu import StaticLU, entries, factorize, pivot_order, with_entries
from lionmpc.control.problem import ResolvedProblem
from lionmpc.control.sqp.functions import interval_jacobian
from lionmpc.models.dae import DAEModel

#: compiler flags of the simplified Functions: -O1 (measured on the P2D controller,
#: Formulation IV: linearize + simulate compile in 38 s at -O1, 91 s at -O2, which
#: runs them 3-5 % faster)
SIMPLIFIED_FLAGS = ("-O1",)

#: the iterations and the refinement steps run in blocks of this many; a block after
#: the first runs only while the residual after the last one is above NEWTON_EXIT
#: (max |R|: one decade below the acceptance RES_TOL) / the last refinement step above
#: REFINE_EXIT relative (three decades below the acceptance SENS_TOL), so a good guess
#: (a trial point's, predicted by the sensitivities) takes one block
BLOCK = 4
NEWTON_EXIT = 1e-11
REFINE_EXIT = 1e-9

#: a simplified interval solve is accepted when its residual (max |R|) is at most the
#: exact path's rootfinder tolerance (``functions.NEWTON_OPTIONS``, 1e-10) ...
RES_TOL = 1e-10
#: ... and its sensitivities' last refinement step at most this fraction of them (the
#: remaining error is about ``rho / (1 - rho)`` times the last step, rho the contraction,
#: 0.1-0.3 measured: at most ~4e-7 relative in the QP's Jacobians)
SENS_TOL = 1e-6


@dataclass(frozen=True)
class SimplifiedNewton:
    """Settings of the simplified-Newton SQP intervals.

    Attributes:
        pivot_point: ``(x, z, u)`` of the static pivot orders (:func:`pivot_orders`;
            ``DAEModel.operating_point``).
        iterations: most simplified Newton iterations (in blocks of :data:`BLOCK`, a
            block only while not converged), 1..30. 20: on Formulation V's closed loop,
            6 of the 9 first-call intervals that did not converge within 12 (the exact
            path then, 4-6 ms) converge within 20 (measured).
        refinements: most refinement steps of the sensitivities (in blocks of
            :data:`BLOCK` likewise), 1..30.
    """

    pivot_point: tuple
    iterations: int = 20
    refinements: int = 8

    def __post_init__(self) -> None:
        for nm in ("iterations", "refinements"):
            v = getattr(self, nm)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 30:
                raise ValueError(f"SimplifiedNewton.{nm} must be an integer in [1, 30], "
                                 f"got {v!r}")


def radau_decomposition(d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                         list[tuple[str, float, float]]]:
    """``(Ainv, T, Tinv, blocks)`` of the degree-``d`` Radau IIA collocation:
    ``Ainv`` (d, d) with ``G_j = (1/h) sum_r Ainv[j, r] (x_r - x_0) - f_j`` (CasADi's
    Radau points and ``collocation_coeff``), ``T^{-1} Ainv T`` block diagonal with
    ``blocks`` ``("real", gamma, 0)`` (1 x 1) or ``("pair", alpha, beta)``
    (``[[alpha, beta], [-beta, alpha]]``), in the column order of ``T``."""
    tau = ca.collocation_points(d, "radau")
    C = np.asarray(ca.collocation_coeff(tau)[0])  # (d + 1, d): sum_r C[r, j] x_r = h f_j
    Ainv = C[1:, :].T
    ev, V = np.linalg.eig(Ainv)
    cols, blocks = [], []
    for i in np.argsort(-ev.imag):  # positive imaginary parts first, then real
        lam = ev[i]
        if abs(lam.imag) <= 1e-12 * abs(lam):
            cols.append(V[:, i].real)
            blocks.append(("real", float(lam.real), 0.0))
        elif lam.imag > 0:
            cols += [V[:, i].real, V[:, i].imag]
            blocks.append(("pair", 0.0, 0.0))
    T = np.column_stack(cols)
    Tinv = np.linalg.inv(T)
    Lam = Tinv @ Ainv @ T
    k = 0
    for b, kind in enumerate(blocks):
        if kind[0] == "real":
            k += 1
            continue
        blocks[b] = ("pair", float(Lam[k, k]), float(Lam[k, k + 1]))
        k += 2
    off = Lam.copy()
    k = 0
    for kind in blocks:
        w = 1 if kind[0] == "real" else 2
        off[k:k + w, k:k + w] = 0.0
        k += w
    if np.max(np.abs(off)) > 1e-9 * np.max(np.abs(Lam)):
        raise ValueError(f"Radau IIA degree {d}: A^-1 is not block diagonalized")
    return Ainv, T, Tinv, blocks


def pivot_orders(model: DAEModel, pivot_point: tuple, h: float, shift: float,
                 ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Static pivot orders (SuperLU, COLAMD, partial pivoting) of the stage matrix
    ``shift / h M - J`` and of the right limit's ``g_z`` at the numeric point
    ``pivot_point = (x, z, u)``, on their symbolic patterns plus the diagonal.

    Why numeric: a P2D cell's ``J`` has entries over five orders of magnitude and
    structurally zero diagonal entries in ``g_z`` (14 of 33 on the paper's cell), so
    neither diagonal pivoting nor pivots chosen on random values of the pattern work
    (measured: the iteration diverges from a guess 1.6e-2 off, residual 5e-2)."""
    x, z, u = (np.ravel(np.asarray(v, dtype=float)) for v in pivot_point)
    nx, nz = model.nx, model.nz
    w = ca.SX.sym("w", nx + nz)
    us = ca.SX.sym("u", model.nu)
    ode, alg = model.dae_function(w[:nx], w[nx:], us)
    Jsx = ca.jacobian(ca.vertcat(ode, alg), w)
    Jn = ca.Function("J", [w, us], [Jsx])(np.r_[x, z], u)
    pat = Jsx.sparsity() + ca.Sparsity.diag(nx + nz)
    E = -np.asarray(ca.DM(ca.project(Jn, pat)).full()) + np.diag(
        np.r_[np.full(nx, shift / h), np.zeros(nz)])
    mask = np.asarray(ca.DM(pat, 1).full()) != 0
    E[mask & (E == 0)] = 1e-300  # keep the structural entries SuperLU would drop
    G = E[nx:, nx:] * -1.0
    G[mask[nx:, nx:] & (G == 0)] = 1e-300
    return pivot_order(E), pivot_order(G)


def simplified_interval(model: DAEModel, problem: ResolvedProblem, eq: ca.Function,
                        nd: int, pivot_point: tuple, iterations: int = 20,
                        refinements: int = 8, jac: ca.Function | None = None,
                        ) -> tuple[ca.Function, ca.Function]:
    """``(lin_dir, one)``: the SQP interval by the simplified Newton iteration (module
    docstring), with the inputs and outputs of the exact path's
    ``interval_lin_dir(Kg, s, u, D) -> (K, x_end, Y, res, J D, dK)`` (``nd`` seed
    columns) and ``interval(Kg, s, u) -> (K, x_end, Y, res)``; SX throughout.

    ``eq``: :func:`~lionmpc.control.sqp.functions.interval_residual` of the problem
    (one element only); ``pivot_point``: ``(x, z, u)``, a representative state and
    input for the static pivot orders (:func:`pivot_orders`); ``jac``: the exact path's
    :func:`~lionmpc.control.sqp.functions.interval_jacobian` of ``eq`` (built when
    None)."""
    cfg = problem.config
    if cfg.collocation_elements != 1:
        raise ValueError("the simplified interval needs collocation_elements = 1, got "
                         f"{cfg.collocation_elements}")
    if model.nz < 1:
        raise ValueError("the simplified interval needs algebraic states (nz >= 1)")
    d, h = cfg.collocation_degree, float(cfg.dt)
    nx, nz, nu = model.nx, model.nz, model.nu
    n = nx + nz
    nk = n * d + nz
    Ainv, T, Ti, blocks = radau_decomposition(d)
    w = ca.SX.sym("w", n)
    usym = ca.SX.sym("u", nu)
    ode, alg = model.dae_function(w[:nx], w[nx:], usym)
    Fw = ca.Function("F", [w, usym], [ca.vertcat(ode, alg)])
    Jw = ca.Function("J", [w, usym], [ca.jacobian(ca.vertcat(ode, alg), w)])
    gz_f = ca.Function("gz", [w, usym], [ca.jacobian(alg, w[nx:])])

    Kg, s, u = ca.SX.sym("Kg", nk), ca.SX.sym("s", nx), ca.SX.sym("u", nu)

    def stages(K: Any) -> list[Any]:
        X = ca.reshape(K[:nx * d], nx, d)
        Z = ca.reshape(K[nx * d:n * d], nz, d)
        return [ca.vertcat(X[:, j], Z[:, j]) for j in range(d)]

    def pack(W: list[Any], z0: Any) -> Any:
        return ca.vertcat(*[Wj[:nx] for Wj in W], *[Wj[nx:] for Wj in W], z0)

    # one Jacobian at the guess's mean stage state; the right limit's g_z at its guess
    Wg = stages(Kg)
    w_mean = sum(Wg) / d
    J = Jw(w_mean, u)
    pattern = J.sparsity() + ca.Sparsity.diag(n)
    Md = ca.diag(ca.SX(ca.DM(np.r_[np.ones(nx), np.zeros(nz)])))
    negJ = ca.project(-J, pattern)
    first = next(b for b in blocks)
    (rows, cols), (r0, c0) = pivot_orders(model, pivot_point, h, first[1])
    lus: list[StaticLU] = []
    for kind, a, b in blocks:
        Er = ca.project((a / h) * Md, pattern) + negJ
        Ei = (-b / h) * Md if kind == "pair" else None
        lus.append(factorize(Er, Ei, rows, cols))
    z0g = Kg[n * d:]
    G0 = ca.project(gz_f(ca.vertcat(s, z0g), u),
                    ca.Sparsity.diag(nz) + gz_f.sparsity_out(0))
    lus.append(factorize(G0, None, r0, c0))
    # the factors are data: computed once (``factor``), passed to the iteration and the
    # preconditioner Functions, which the MX graph calls repeatedly (their code is
    # generated once: compile time and code size do not grow with the counts)
    entries_ = entries(lus)
    factor_fn = ca.Function("simplified_factor", [Kg, s, u], [ca.vertcat(*entries_)])
    Lsym = ca.SX.sym("LU", len(entries_))
    lus_s = with_entries(lus, Lsym)
    lu_stage, lu0 = lus_s[:-1], lus_s[-1]
    mvec = ca.DM(np.r_[np.ones(nx), np.zeros(nz)])

    def apply_inv(Rst: list[Any], r_lim: Any) -> tuple[list[Any], Any]:
        """``(dW, dz0)`` = simplified ``G_W^{-1}`` / ``g_z^{-1}`` on the G-form right-hand
        sides (stage list, right limit)."""
        rt = [sum(Ti[i, j] * Rst[j] for j in range(d) if Ti[i, j] != 0) for i in range(d)]
        out: list[Any] = []
        k = 0
        for lu, (kind, _a, _b) in zip(lu_stage, blocks, strict=True):
            if kind == "real":
                out.append(lu.solve(rt[k]))
                k += 1
            else:
                re, im = lu.solve((rt[k], rt[k + 1]))
                out += [re, im]
                k += 2
        dW = [sum(T[i, j] * out[j] for j in range(d) if T[i, j] != 0) for i in range(d)]
        return dW, lu0.solve(r_lim)

    w0 = ca.vertcat(s, ca.SX.zeros(nz))
    Kin = ca.SX.sym("K", nk)
    W = stages(Kin)
    z0 = Kin[n * d:]
    Gs = []
    for j in range(d):  # G_j (module docstring) and the right limit's g
        acc = sum(Ainv[j, r] * (mvec * (W[r] - w0)) for r in range(d) if Ainv[j, r])
        Gs.append(acc / h - Fw(W[j], u))
    dW, dz0 = apply_inv(Gs, model.dae_function(s, z0, u)[1])
    step_fn = ca.Function("simplified_iteration", [Kin, s, u, Lsym],
                          [pack([W[j] - dW[j] for j in range(d)], z0 - dz0)])
    # R's rows to the G-form: stage x rows / h, stage z rows * -1, right limit as is;
    # G = S R, so R_K^{-1} v = G_W^{-1} (S v)
    scale_st = ca.DM(np.r_[np.full(nx, 1.0 / h), -np.ones(nz)])
    v = ca.SX.sym("v", nk)  # residual layout: stage j's x rows, then its z rows
    dWv, dz0v = apply_inv([scale_st * v[j * n:(j + 1) * n] for j in range(d)], v[n * d:])
    precond_fn = ca.Function("simplified_precond", [v, Lsym], [pack(dWv, dz0v)])

    KgM, sM, uM = ca.MX.sym("Kg", nk), ca.MX.sym("s", nx), ca.MX.sym("u", nu)
    DM_ = ca.MX.sym("D", nx + nu, nd)
    L = factor_fn(KgM, sM, uM)
    K = _blocks(step_fn, eq, iterations, nk, nx, nu, Lsym.numel())(KgM, sM, uM, L)
    R, x_end, Y = eq(K, sM, uM)
    res = finite_norm_inf(R)
    one = ca.Function("interval_simplified", [KgM, sM, uM], [K, x_end, Y, res],
                      ["Kg", "s", "u"], ["K", "x_end", "Y", "res"])

    # sensitivities: R_K dK = -R_q D by refinement, the simplified matrix preconditioning
    jac = jac if jac is not None else interval_jacobian(eq, problem)
    RK, Rq, oK, oq, _ = jac(K, sM, uM)

    def precond(V: Any) -> Any:
        return ca.horzcat(*[precond_fn(V[:, c], L) for c in range(nd)])

    # refinement steps in blocks of BLOCK, each after the first only while the last
    # step is above REFINE_EXIT relative to the sensitivities
    dKs, RKs = ca.MX.sym("dK", nk, nd), ca.MX.sym("RK", RK.sparsity())
    Bs, Ls = ca.MX.sym("B", nk, nd), ca.MX.sym("L", Lsym.numel())
    d_k, step = dKs, ca.MX.zeros(nk, nd)
    for _ in range(BLOCK):
        step = ca.horzcat(*[precond_fn((RKs @ d_k + Bs)[:, c], Ls) for c in range(nd)])
        d_k = d_k - step
    rel = ca.mmax(ca.fabs(step)) / ca.fmax(ca.mmax(ca.fabs(d_k)), 1e-300)
    # NaN or inf anywhere: not converged (mmax drops a NaN)
    rel = ca.if_else(all_finite(step, d_k), rel, np.inf)
    rs = ca.MX.sym("r")
    refine = ca.Function("simplified_refine", [dKs, RKs, Bs, Ls, rs], [d_k, rel])
    keep = ca.Function("simplified_refine_done", [dKs, RKs, Bs, Ls, rs], [dKs, rs])
    cond = ca.Function.if_else("simplified_refine_if_needed", keep, refine)
    B = Rq @ DM_
    dK = -precond(B)
    sens: Any = ca.MX(np.inf)
    for b in range(-(-refinements // BLOCK)):
        dK, sens = (refine if b == 0 else cond)(*([] if b == 0 else [sens <= REFINE_EXIT]),
                                                dK, RK, B, L, sens)
    lin_dir = ca.Function("interval_lin_dir_simplified", [KgM, sM, uM, DM_],
                          [K, x_end, Y, res, oq @ DM_ + oK @ dK, dK, sens],
                          ["Kg", "s", "u", "D"], ["K", "x_end", "Y", "res", "J", "dK", "sens"])
    return lin_dir, one


def _blocks(step_fn: ca.Function, eq: ca.Function, iterations: int, nk: int, nx: int,
            nu: int, nl: int) -> ca.Function:
    """``(K, s, u, L) -> K``: ``iterations`` simplified Newton steps in blocks of
    :data:`BLOCK`, each block after the first only while the residual after the last
    one is above :data:`NEWTON_EXIT` (a conditional call)."""
    K, s, u, L = (ca.MX.sym("K", nk), ca.MX.sym("s", nx), ca.MX.sym("u", nu),
                  ca.MX.sym("L", nl))
    sizes = [BLOCK] * (iterations // BLOCK) + ([iterations % BLOCK] if iterations % BLOCK
                                               else [])
    fns = []
    for i, n in enumerate(sizes):
        k: Any = K
        for _ in range(n):
            k = step_fn(k, s, u, L)
        r = finite_norm_inf(eq(k, s, u)[0])
        fns.append(ca.Function(f"simplified_block{i}", [K, s, u, L], [k, r]))
    out, res = K, None
    for i, f in enumerate(fns):
        if i == 0:
            out, res = f(out, s, u, L)
            continue
        done = ca.Function(f"simplified_block{i}_done", [K, s, u, L], [K, ca.MX(0)])
        nxt = ca.Function.if_else(f"simplified_block{i}_if_needed", done, f)
        out2, res2 = nxt(res <= NEWTON_EXIT, out, s, u, L)
        res = ca.if_else(res <= NEWTON_EXIT, res, res2)
        out = out2
    return ca.Function("simplified_newton", [K, s, u, L], [out])


def hybrid(simplified: ca.Function, exact: ca.Function, name: str,
           residual: ca.Function | None = None) -> ca.Function:
    """``exact``'s signature and outputs, computed by ``simplified`` where it converged
    (``res`` <= :data:`RES_TOL` and, with sensitivities, ``sens`` <=
    :data:`SENS_TOL`) and otherwise by ``exact`` (a conditional call: evaluated only
    then), from the simplified iterate when its residual is below 1e-2 (closer than
    the guess), else from the guess.

    ``residual(Kg, s, u) -> max |R|`` given: a guess already within :data:`RES_TOL`
    goes to ``exact`` directly (its Newton solve then stops at once; for the values-only
    interval that is cheaper than the fixed iterations: 0.2 against 0.64 ms for p = 4,
    measured)."""
    n_out = exact.n_out()
    args = [ca.MX.sym(exact.name_in(i), exact.sparsity_in(i)) for i in range(exact.n_in())]

    def skip_of(f: ca.Function, nm: str) -> ca.Function:
        return ca.Function(nm, args, [ca.MX.zeros(f.sparsity_out(i))
                                      for i in range(f.n_out())])

    direct: Any = ca.MX(0)
    if residual is not None:
        direct = residual(*args[:3]) <= RES_TOL
        outs = ca.Function.if_else(f"{name}_simplified_if_needed",
                                   skip_of(simplified, "skip_s"), simplified)(direct, *args)
    else:
        outs = simplified(*args)
    ok = ca.logic_and(ca.logic_not(direct), outs[3] <= RES_TOL)
    if simplified.n_out() > n_out:
        ok = ca.logic_and(ok, outs[n_out] <= SENS_TOL)
    exact_if = ca.Function.if_else(f"{name}_exact_if_needed", skip_of(exact, "skip"), exact)
    guess = ca.if_else(ca.logic_and(ca.logic_not(direct), outs[3] < 1e-2), outs[0], args[0])
    ex = exact_if(ok, guess, *args[1:])
    final = [ca.if_else(ok, outs[i], ex[i]) for i in range(n_out)]
    return ca.Function(name, args, final, exact.name_in(), exact.name_out())
