"""A simplified-Newton Radau IIA step (3 stages, order 5) as one code-generable Function.

``simplified_radau_step(model, iterations)`` builds ``(x0, z0, u, h) -> (xf, zf,
residual, error, contraction)``: one step of length ``h`` [s] of the 3-stage Radau IIA
method (stiffly accurate, L-stable) for the semi-explicit index-1 DAE
``M w' = F(w, u)``, ``w = (x, z)``, ``M = diag(I, 0)``, solved by the *simplified*
Newton iteration of Hairer & Wanner's RADAU5: the Jacobian ``J = dF/dw`` is evaluated
once (at ``w_jac``, normally ``(x0, z0)``), and the stage system is decoupled by the eigenvectors of
``A^{-1}`` into one real and one complex ``n x n`` system

    (gamma / h M - J) and ((alpha + i beta) / h M - J),     n = nx + nz,

each factorized ONCE per step (sparse LU with a static pivot order,
:mod:`lionmpc.codegen.sparse_lu`) and reused by all ``iterations`` Newton iterations.
The iterations are a fixed count, without branches: one SX Function of one iteration,
called ``iterations`` times from the step's MX Function (its C code generated once: the
P2D library 1.5 MB, 2.7 MB when the iterations were unrolled into one SX Function, and
about 1.5x shorter to compile: 40 against 61 s measured, at the same step time); the
step is arithmetic that ``CodeGenerator`` writes as C without allocation.

Outputs besides the state:

* ``residual``: infinity norm of the collocation equations after the last iteration,
  the x rows times ``h`` (model units, like the z rows' ``g``), infinite when any of it
  or of the stages is not finite; a step is valid when it is small (the caller's
  tolerance);
* ``error``: RADAU5's embedded error estimate, refined (``err = E1^{-1} (F(w0 + e0) +
  f2)``, ``e0 = E1^{-1} (F(w0) + f2)``, ``f2 = M sum_i e_i Z_i / h``), RMS of the x
  components scaled by ``abstol + reltol |x0|`` (inputs): 1 or below when the local
  error is within the tolerances;
* ``contraction``: ratio of the last two Newton increments (infinity norm): near 1
  or above, the iteration does not converge (a new Jacobian, or a shorter step).

``z0`` enters only as the initial guess of the stages (and, through ``w_jac``, the
Jacobian), so it need not be consistent with ``u``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from lionmpc.codegen.nan_safe import finite_norm_inf
from lionmpc.codegen.sparse_lu import entries, factorize, pivot_order, with_entries
from lionmpc.models.dae import DAEModel

#: Allowed Newton iterations per step (a fixed count in the generated code).
ITERATIONS_RANGE = (1, 30)
SQ6 = float(np.sqrt(6.0))
#: RADAU5's error-estimate weights (Hairer & Wanner, ``ESTRAD``: DD1, DD2, DD3).
ERROR_WEIGHTS = (-(13.0 + 7.0 * SQ6) / 3.0, (-13.0 + 7.0 * SQ6) / 3.0, -1.0 / 3.0)


def radau_iia_tableau() -> dict[str, np.ndarray | float]:
    """The 3-stage Radau IIA coefficients and the real block diagonalization of
    ``A^{-1} = T diag(gamma, [[alpha, beta], [-beta, alpha]]) T^{-1}``."""
    c = np.array([(4.0 - SQ6) / 10.0, (4.0 + SQ6) / 10.0, 1.0])
    A = np.array([[(88.0 - 7.0 * SQ6) / 360.0, (296.0 - 169.0 * SQ6) / 1800.0,
                   (-2.0 + 3.0 * SQ6) / 225.0],
                  [(296.0 + 169.0 * SQ6) / 1800.0, (88.0 + 7.0 * SQ6) / 360.0,
                   (-2.0 - 3.0 * SQ6) / 225.0],
                  [(16.0 - SQ6) / 36.0, (16.0 + SQ6) / 36.0, 1.0 / 9.0]])
    Ai = np.linalg.inv(A)
    ev, V = np.linalg.eig(Ai)
    ir = int(np.argmin(np.abs(ev.imag)))
    ic = next(i for i in range(3) if i != ir and ev[i].imag > 0)
    T = np.column_stack([V[:, ir].real, V[:, ic].real, V[:, ic].imag])
    Lam = np.linalg.solve(T, Ai @ T)
    return {"c": c, "A": A, "Ainv": Ai, "T": T, "Tinv": np.linalg.inv(T),
            "gamma": float(Lam[0, 0]), "alpha": float(Lam[1, 1]), "beta": float(Lam[1, 2])}


def _pivots(J: ca.Function, w: np.ndarray, u: np.ndarray, h: float, shift: float,
            Msel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Static pivot order of ``shift / h M - J(w, u)`` on the pattern of the symbolic
    Jacobian plus the diagonal (SuperLU with partial pivoting at this point)."""
    Jn = J(w, u)
    Jd = np.asarray(ca.DM(Jn).full())
    pat = np.asarray(ca.DM(Jn.sparsity(), 1).full()) != 0
    pat |= np.eye(len(w), dtype=bool)
    E = np.where(pat, -Jd, 0.0) + np.diag(shift / h * Msel)
    E[pat & (E == 0)] = 1e-300  # keep structural entries SuperLU would drop
    return pivot_order(E)


def simplified_radau_step(model: DAEModel, pivot_point: tuple, iterations: int = 4,
                          pivot_h: float = 10.0, name: str | None = None) -> ca.Function:
    """``(x0, z0, u, h, Z_guess, w_jac, abstol, reltol) -> (xf, zf, residual, error,
    contraction, Z)``
    (module docstring); ``Z_guess`` / ``Z``: the stage increments ``W_i - w0`` stacked
    (``3 (nx + nz)``; zeros: the constant guess); ``w_jac``: the point ``(x, z)`` of the
    Jacobian (``(x0, z0)`` normally; a retry passes the last iterate's end state, a
    new Jacobian like RADAU5's after a slow contraction).

    Args:
        model: the DAE (index 1, semi-explicit).
        pivot_point: ``(x, z, u)``, a representative state and input at which the static
            pivot order is chosen (SuperLU, partial pivoting).
        iterations: simplified Newton iterations (a fixed count), in [1, 30].
        pivot_h: step length [s] at which the pivot order is chosen.
        name: function name (default ``<model>_sradau<iterations>``).
    """
    if not isinstance(model, DAEModel):
        raise TypeError(f"model must be a DAEModel, got {type(model).__name__}")
    lo, hi = ITERATIONS_RANGE
    if isinstance(iterations, bool) or not isinstance(iterations, int) or not (
            lo <= iterations <= hi):
        raise ValueError(f"iterations must be an integer in [{lo}, {hi}], got {iterations!r}")
    if not (isinstance(pivot_h, int | float) and np.isfinite(pivot_h) and pivot_h > 0):
        raise ValueError(f"pivot_h must be a finite number > 0 [s], got {pivot_h!r}")
    tab = radau_iia_tableau()
    Ai, T, Ti = tab["Ainv"], tab["T"], tab["Tinv"]
    gam, al, be = tab["gamma"], tab["alpha"], tab["beta"]
    nx, nz, nu = model.nx, model.nz, model.nu
    n = nx + nz
    Msel = np.r_[np.ones(nx), np.zeros(nz)]
    w = ca.SX.sym("w", n)
    us = ca.SX.sym("u", nu)
    ode, alg = model.dae_function(w[:nx], w[nx:], us)
    Fexpr = ca.vertcat(ode, alg)
    Fw = ca.Function("F", [w, us], [Fexpr])
    Jexpr = ca.jacobian(Fexpr, w)
    Jw = ca.Function("J", [w, us], [Jexpr])
    xp, zp, up = (np.ravel(np.asarray(v, dtype=float)) for v in pivot_point)
    rows, cols = _pivots(Jw, np.r_[xp, zp], up, float(pivot_h), gam, Msel)

    # three SX Functions, called from an MX one: the Jacobian and the two factorizations
    # (the factors as data), one simplified Newton iteration (called ``iterations``
    # times: its code is generated once) and the residual with the error estimate
    u, h = ca.SX.sym("u", nu), ca.SX.sym("h")
    w_jac = ca.SX.sym("w_jac", n)
    J = Jw(w_jac, u)
    Mh = ca.SX(ca.Sparsity.diag(n), 0)  # pattern holder for the diagonal
    Md = ca.diag(ca.SX(ca.DM(Msel)))
    pattern = J.sparsity() + Mh.sparsity()
    negJ = ca.project(-J, pattern)
    E1 = ca.project(gam / h * Md, pattern) + negJ
    E2r = ca.project(al / h * Md, pattern) + negJ
    E2i = -be / h * Md  # Lambda = [[alpha, beta], [-beta, alpha]]: (E2r - i beta/h M)
    lus = [factorize(E1, None, rows, cols), factorize(E2r, E2i, rows, cols)]
    factors = entries(lus)
    factor_fn = ca.Function("sradau_factor", [w_jac, u, h], [ca.vertcat(*factors)])
    Lsym = ca.SX.sym("LU", len(factors))
    lu1, lu2 = with_entries(lus, Lsym)
    Mv = ca.DM(Msel)
    w0 = ca.SX.sym("w0", n)
    Zs = ca.SX.sym("Z", 3 * n)
    Z = [Zs[i * n:(i + 1) * n] for i in range(3)]
    r = [Fw(w0 + Z[i], u) - (1.0 / h) * sum(Ai[i, j] * (Mv * Z[j]) for j in range(3)
                                             if Ai[i, j]) for i in range(3)]
    rt = [sum(Ti[i, j] * r[j] for j in range(3)) for i in range(3)]
    d1 = lu1.solve(rt[0])
    d2, d3 = lu2.solve((rt[1], rt[2]))
    dZ = [sum(T[i, j] * [d1, d2, d3][j] for j in range(3)) for i in range(3)]
    iteration = ca.Function("sradau_iteration", [Zs, w0, u, h, Lsym],
                            [ca.vertcat(*[Z[i] + dZ[i] for i in range(3)]),
                             ca.norm_inf(ca.vertcat(*dZ))])
    # x rows times h: state units, like the z rows' g; infinite also when a stage is not
    # finite (a z entry may enter F only through fmax/fmin, which drop a NaN)
    residual = finite_norm_inf(ca.vertcat(*[ca.vertcat(h * ri[:nx], ri[nx:]) for ri in r]),
                               Zs)
    abstol, reltol = ca.SX.sym("abstol"), ca.SX.sym("reltol")
    e = ERROR_WEIGHTS
    f2 = (1.0 / h) * (Mv * (e[0] * Z[0] + e[1] * Z[1] + e[2] * Z[2]))
    cont = lu1.solve(Fw(w0, u) + f2)
    cont = lu1.solve(Fw(w0 + cont, u) + f2)  # RADAU5's refined estimate (stiff-proof)
    scale = abstol + reltol * ca.fabs(w0[:nx])
    error = ca.sqrt(ca.sumsqr(cont[:nx] / scale) / nx)
    final = ca.Function("sradau_final", [Zs, w0, u, h, Lsym, abstol, reltol],
                        [residual, error])

    x0, z0 = ca.MX.sym("x0", nx), ca.MX.sym("z0", nz)
    uM, hM = ca.MX.sym("u", nu), ca.MX.sym("h")
    Zg, wj = ca.MX.sym("Z_guess", 3 * n), ca.MX.sym("w_jac", n)
    at, rt_ = ca.MX.sym("abstol"), ca.MX.sym("reltol")
    w0M = ca.vertcat(x0, z0)
    L = factor_fn(wj, uM, hM)
    Zk, incr = Zg, []
    for _ in range(iterations):
        Zk, dn = iteration(Zk, w0M, uM, hM, L)
        incr.append(dn)
    res, err = final(Zk, w0M, uM, hM, L, at, rt_)
    contraction = incr[-1] / ca.fmax(incr[-2], 1e-300) if len(incr) > 1 else ca.MX(0)
    wf = w0M + Zk[2 * n:]
    nm = name or f"{model.name}_sradau{iterations}"
    return ca.Function(nm, [x0, z0, uM, hM, Zg, wj, at, rt_],
                       [wf[:nx], wf[nx:], res, err, contraction, Zk],
                       ["x0", "z0", "u", "h", "Z_guess", "w_jac", "abstol", "reltol"],
                       ["xf", "zf", "residual", "error", "contraction", "Z"])

