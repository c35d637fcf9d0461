"""A fixed-step implicit Radau IIA stepper of a DAE model as one code-generable Function.

``radau_step(model, dt, elements, degree)`` builds ``(x0, z0, u) -> (xf, zf, status)``:
the interval ``dt`` [s] divided into ``elements`` equal finite elements, each solved by
Radau IIA collocation of ``degree`` stages (order ``2 degree - 1`` in x, stiffly
accurate: the end of an element is its last collocation point, so ``zf`` satisfies
``g(xf, zf, u) = 0`` to the Newton tolerance). The collocation equations of one
element are solved by CasADi's ``fast_newton`` rootfinder (no line search; it generates
C code), from the element's initial state repeated as the guess. Everything (the DAE,
its Jacobian, the sparse QR of Newton's matrix) is SX/MX that ``CodeGenerator`` turns
into plain C, without any allocation at run time.

``status`` is the largest collocation residual (infinity norm) over the elements,
re-evaluated after Newton: a step is valid when it is at most the tolerance (the
caller checks). Full Newton (a new Jacobian and sparse QR per iteration) makes it
exact but slow; the simplified-Newton variant for simulation is
:mod:`lionmpc.codegen.stepper` (:class:`~lionmpc.codegen.plant.CompiledSimulator`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from lionmpc.codegen.nan_safe import finite_norm_inf
from lionmpc.models.dae import DAEModel

#: Allowed finite elements per step and collocation degrees.
ELEMENTS_RANGE = (1, 1000)
DEGREE_RANGE = (1, 9)


def _collocation_matrices(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Radau IIA points ``tau`` (with 0 prepended) and ``C[r, j]`` = derivative of the
    r-th Lagrange polynomial at point j (j = 1..degree)."""
    tau = np.append(0.0, ca.collocation_points(degree, "radau"))
    C = np.zeros((degree + 1, degree + 1))
    for r in range(degree + 1):
        p = np.poly1d([1.0])
        for s in range(degree + 1):
            if s != r:
                p *= np.poly1d([1.0, -tau[s]]) / (tau[r] - tau[s])
        dp = np.polyder(p)
        for j in range(degree + 1):
            C[r, j] = dp(tau[j])
    return tau, C


def radau_step(model: DAEModel, dt: float, elements: int = 3, degree: int = 3,
               abstol: float = 1e-10, max_iter: int = 20, name: str | None = None
               ) -> ca.Function:
    """``(x0, z0, u) -> (xf, zf, residual)`` over ``dt`` [s] (see the module docstring).

    ``abstol``: Newton tolerance on the collocation residual (model scaling);
    ``max_iter``: Newton iterations per element.
    """
    if not isinstance(model, DAEModel):
        raise TypeError(f"model must be a DAEModel, got {type(model).__name__}")
    if not (isinstance(dt, int | float) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0 [s], got {dt!r}")
    for arg, v, (lo, hi) in (("elements", elements, ELEMENTS_RANGE),
                             ("degree", degree, DEGREE_RANGE)):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ValueError(f"{arg} must be an integer in [{lo}, {hi}], got {v!r}")
    nx, nz, nu, d = model.nx, model.nz, model.nu, degree
    _, C = _collocation_matrices(d)
    h = float(dt) / elements
    f = model.dae_function
    # one element: unknowns V = [X_1..X_d, Z_1..Z_d], parameters [x0, u]
    V = ca.SX.sym("V", d * (nx + nz))
    P = ca.SX.sym("P", nx + nu)
    x0, u = P[:nx], P[nx:]
    X = [V[j * nx:(j + 1) * nx] for j in range(d)]
    Z = [V[d * nx + j * nz:d * nx + (j + 1) * nz] for j in range(d)]
    eqs = []
    for j in range(1, d + 1):
        xp = C[0, j] * x0
        for r in range(1, d + 1):
            xp = xp + C[r, j] * X[r - 1]
        ode, alg = f(X[j - 1], Z[j - 1], u)
        eqs += [h * ode - xp, alg]
    res = ca.vertcat(*eqs)
    G = ca.Function("G", [V, P], [res])
    nm = name or f"{model.name}_radau"
    rf = ca.rootfinder(f"{nm}_newton", "fast_newton", G,
                       {"abstol": abstol, "max_iter": max_iter, "error_on_fail": False})
    xs, zs, us = ca.MX.sym("x0", nx), ca.MX.sym("z0", nz), ca.MX.sym("u", nu)
    x, z = xs, zs
    worst = ca.MX(0)
    for _ in range(elements):
        guess = ca.vertcat(ca.repmat(x, d, 1), ca.repmat(z, d, 1))
        p = ca.vertcat(x, us)
        v = rf(guess, p)
        worst = ca.fmax(worst, finite_norm_inf(G(v, p), v))
        x, z = v[(d - 1) * nx:d * nx], v[d * nx + (d - 1) * nz:]
    return ca.Function(nm, [xs, zs, us], [x, z, worst], ["x0", "z0", "u"],
                       ["xf", "zf", "residual"])
