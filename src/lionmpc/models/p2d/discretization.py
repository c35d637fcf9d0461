"""Orthogonal collocation of the P2D model in x (per region) and in the particle radius.

Through-plane (x): each region (p, s, n) is mapped to ``xi in [0, 1]`` and the unknowns
are represented by the Lagrange polynomial through ``[0, xi_1..xi_N, 1]``, where the
``N`` interior nodes are the Gauss-Legendre points (roots of the shifted Legendre
polynomial, ``scipy.special.roots_jacobi(N, 0, 0)``). The boundary values are unknowns
of their own, so interface conditions (and the plating overpotential at ``x = lp + ls``)
sit at exact nodes. The PDEs are collocated at the interior nodes; the boundary nodes
carry the boundary / interface conditions.

Because the N-point Gauss rule integrates polynomials of degree ``2N - 1`` exactly, the
interior-node quadrature integrates the collocated divergence terms exactly: the
discrete salt and solid-lithium balances close to round-off (see :class:`RegionGrid`).

Particles (r): with spherical symmetry the concentration is a polynomial in
``u = (r / Rp)^2`` (Villadsen-Michelsen). Interior nodes are the Gauss-Jacobi points of
weight ``u^(1/2)`` (``roots_jacobi(M, 0, 0.5)``), plus the surface ``u = 1``. The same
argument makes the quadrature of the volume average exact for the collocated equations.

With a stoichiometry-dependent diffusivity ``D = Ds f(c)`` the radial operator is taken
in conservative form, ``(1/r^2) d/dr(r^2 f dc/dr) = 6 N + 4 u dN/du`` with the flux
``N = f(c) dc/du`` at all nodes (:meth:`RadialGrid.variable_divergence`); the Gauss-Jacobi
average of it is exactly ``6 N(1)`` (the surface flux), so the lithium balance stays
exact.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np
from scipy.special import roots_jacobi

SOLID_MODELS = ("full", "fast")


def lagrange_differentiation_matrices(nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and second derivative matrices of the Lagrange interpolant through ``nodes``.

    ``(D1 @ f)[i]`` is the derivative at ``nodes[i]`` of the polynomial interpolating the
    values ``f`` (barycentric formula, stable for the node sets used here).
    """
    x = np.asarray(nodes, dtype=float)
    n = x.size
    diff = x[:, None] - x[None, :]
    np.fill_diagonal(diff, 1.0)
    w = 1.0 / np.prod(diff, axis=1)  # barycentric weights
    D1 = (w[None, :] / w[:, None]) / diff
    np.fill_diagonal(D1, 0.0)
    np.fill_diagonal(D1, -D1.sum(axis=1))
    D2 = D1 @ D1
    # keep exact row sums (derivatives of constants vanish)
    D2[np.diag_indices(n)] -= D2.sum(axis=1)
    return D1, D2


def lagrange_interpolation_matrix(nodes: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``M`` (len(points), len(nodes)) with ``M @ f(nodes) = p(points)`` for the
    polynomial ``p`` through ``(nodes, f(nodes))``: the Lagrange basis by its product
    formula (exact where a point is a node).

    Why not SciPy's ``BarycentricInterpolator``: it permutes the nodes at random for its
    weights, so two calls differ in the last bit; the NMPC's first IPOPT solve from such
    a state is chaotic in that bit on hard problems (Chen2020 at 3C: 39-100+ iterations
    over 40 repeats), which made identical runs differ."""
    nodes, points = np.asarray(nodes, dtype=float), np.asarray(points, dtype=float)
    M = np.ones((points.size, nodes.size))
    for k, xk in enumerate(nodes):
        for j, xj in enumerate(nodes):
            if j != k:
                M[:, k] *= (points - xj) / (xk - xj)
    return M


@dataclass(frozen=True)
class RegionGrid:
    """Collocation grid of one region mapped to ``xi in [0, 1]``.

    Attributes:
        n: number of interior nodes.
        xi: all nodes ``[0, interior..., 1]`` (length ``n + 2``).
        D1, D2: first and second derivative matrices with respect to ``xi``.
        w: Gauss-Legendre weights of the interior nodes on [0, 1] (sum 1); the integral
            over the region of a quantity ``f`` known at the interior nodes is
            ``l * w @ f``.
    """

    n: int
    xi: np.ndarray
    D1: np.ndarray
    D2: np.ndarray
    w: np.ndarray

    @classmethod
    def gauss(cls, n: int) -> RegionGrid:
        """Grid with ``n`` Gauss-Legendre interior points."""
        r, wr = roots_jacobi(n, 0.0, 0.0)
        xi = np.concatenate([[0.0], (r + 1.0) / 2.0, [1.0]])
        D1, D2 = lagrange_differentiation_matrices(xi)
        return cls(n=n, xi=xi, D1=D1, D2=D2, w=wr / 2.0)

    @property
    def interior(self) -> slice:
        """Slice of the interior nodes in the node vector."""
        return slice(1, self.n + 1)


@dataclass(frozen=True)
class RadialGrid:
    """Symmetric collocation in a sphere, in ``u = (r/Rp)^2`` (Villadsen-Michelsen).

    Attributes:
        m: number of interior nodes.
        u: nodes ``[interior..., 1]`` (length ``m + 1``).
        r: the same nodes as ``r / Rp``.
        lap: matrix of the dimensionless Laplacian ``(1/r^2) d/dr (r^2 d/dr)`` (r in
            units of Rp), i.e. ``6 d/du + 4 u d^2/du^2``.
        grad_surf: row vector: ``d/dr`` at the surface (in units of 1/Rp).
        w_avg: weights of the interior nodes for the volume average
            ``3 int_0^1 r^2 c dr`` (sum 1; exact for the collocated equations).
    """

    m: int
    u: np.ndarray
    r: np.ndarray
    lap: np.ndarray
    grad_surf: np.ndarray
    w_avg: np.ndarray

    @classmethod
    def gauss_jacobi(cls, m: int) -> RadialGrid:
        """Grid with ``m`` interior Gauss-Jacobi nodes of weight ``u^(1/2)``."""
        g, wg = roots_jacobi(m, 0.0, 0.5)
        u = np.concatenate([(g + 1.0) / 2.0, [1.0]])
        D1, D2 = lagrange_differentiation_matrices(u)
        lap = 6.0 * D1 + 4.0 * u[:, None] * D2
        # int_{-1}^{1} (1+x)^0.5 f dx = 2^1.5 int_0^1 u^0.5 f du; average = 3/2 int u^0.5 f du
        w_avg = wg / 2.0**1.5 * 1.5
        return cls(m=m, u=u, r=np.sqrt(u), lap=lap, grad_surf=2.0 * D1[-1], w_avg=w_avg)

    @cached_property
    def surface_elimination(self) -> tuple[np.ndarray, float]:
        """``(a, b)`` with ``c_surf = a @ c_interior + b * (dc/dr)_surf``.

        Solves the surface row ``grad_surf @ c = g`` for the surface value.
        """
        gs = self.grad_surf
        return -gs[:-1] / gs[-1], 1.0 / gs[-1]

    @cached_property
    def d_du(self) -> np.ndarray:
        """First-derivative matrix with respect to ``u`` on all nodes ``[interior...,
        1]`` (``grad_surf`` is ``2 * d_du[-1]``)."""
        return lagrange_differentiation_matrices(self.u)[0]

    def variable_divergence(self, c: Any, f: Any) -> Any:
        """Conservative radial operator ``(1/r^2) d/dr(r^2 f dc/dr)`` (r in units of Rp)
        at the interior nodes, for a diffusivity factor ``f`` known at the nodes.

        Args:
            c: values at all nodes, ``(m + 1) x n`` (one particle per column; CasADi or
                NumPy).
            f: the factor at the same nodes, same shape.

        Returns ``(6 N + 4 u dN/du)[:m]`` with ``N = f * (d_du @ c)`` interpolated by the
        Lagrange polynomial through the nodes. Its average with :attr:`w_avg` is exactly
        ``6 N(1) = 3 f(1) (dc/dr)(1)`` (degree ``m``: exact for the ``m``-point rule), the
        discrete counterpart of the divergence theorem. For ``f = 1`` it is :attr:`lap`
        up to round-off (``lap`` uses ``D2`` with exact row sums, this ``D1 D1``).
        """
        D1 = self.d_du
        if isinstance(c, ca.SX | ca.MX | ca.DM) or isinstance(f, ca.SX | ca.MX | ca.DM):
            D = ca.DM(D1)
            N = f * ca.mtimes(D, c)
            out = 6.0 * N + 4.0 * ca.repmat(ca.DM(self.u), 1, c.shape[1]) * ca.mtimes(D, N)
            return out[: self.m, :]
        c = np.asarray(c, dtype=float)
        N = np.asarray(f, dtype=float) * (D1 @ c)
        u = self.u.reshape((-1,) + (1,) * (c.ndim - 1))
        return (6.0 * N + 4.0 * u * (D1 @ N))[: self.m]


@dataclass(frozen=True)
class P2DDiscretization:
    """Spatial discretization of the P2D model.

    Attributes:
        n_p, n_s, n_n: interior collocation points in the positive electrode, separator
            and negative electrode (1 to 12; the paper uses 3).
        solid: ``"full"`` (the default: radial collocation with ``n_r`` interior points,
            the accurate model) or ``"fast"`` (two-parameter volume-averaged polynomial
            approximation of Subramanian et al. 2005: average concentration and average
            flux, two states per particle; opt-in, for speed). It assumes a constant
            particle diffusivity: a parameter set with a diffusivity factor
            (:class:`~lionmpc.params.P2DFunctions`) needs ``"full"``.
        n_r: interior radial points per particle for ``solid="full"`` (default 10).

    Default [decision, issue 9]: ``"full"``, because a new user's first run must be the
    accurate one. Accuracy (N = 3 per region, Table AIII, measured):

    * ``"full"`` against PyBaMM's DFN (fine mesh), 3C = 63 A/m^2 charge from SOC 0 % to
      4.2 V: 0.20 mV RMS, 0.49 mV max voltage difference from t = 30 s; ``n_r = 5``
      gives the same, ``n_r = 4`` is within 1.5 mV of ``n_r = 10`` even at 8C.
    * ``"fast"`` against ``"full"`` on the CC-CV charge of ``lionmpc simulate``'s
      defaults (63 A/m^2 from SOC 0 % to 4.2 V, CV to 1 A/m^2): 27.4 mV at t = 56 s,
      3.90 mV RMS from t = 30 s (5.4 mV RMS from t = 1 s; at t = 0 the fast model's
      instantaneous surface jump is 357 mV off), 7.6 mV max from t = 100 s, 1.6 mV
      from t = 200 s; the charge ends (1 A/m^2) 11.6 s earlier. The polynomial profile
      misses the steep surface layer after the current step from rest. Against PyBaMM
      on the CC charge: 5.2 mV RMS, 26.9 mV max (full: 0.20 / 0.49 mV). At 8C the fast
      model is 22 mV off (``n_r = 3``: 3.5 mV).
    """

    n_p: int = 3
    n_s: int = 3
    n_n: int = 3
    solid: str = "full"
    n_r: int = 10

    def __post_init__(self) -> None:
        for name in ("n_p", "n_s", "n_n"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 1 <= v <= 12:
                raise ValueError(f"P2DDiscretization.{name} must be an integer in [1, 12], "
                                 f"got {v!r}")
        if self.solid not in SOLID_MODELS:
            raise ValueError(f"P2DDiscretization.solid must be one of {SOLID_MODELS}, "
                             f"got {self.solid!r}")
        if isinstance(self.n_r, bool) or not isinstance(self.n_r, int | np.integer) or not (
                1 <= self.n_r <= 30):
            raise ValueError(f"P2DDiscretization.n_r must be an integer in [1, 30], "
                             f"got {self.n_r!r}")

    @classmethod
    def uniform(cls, n: int, solid: str = "full", n_r: int = 10) -> P2DDiscretization:
        """The same number ``n`` of interior points in every region."""
        return cls(n_p=n, n_s=n, n_n=n, solid=solid, n_r=n_r)

    def region(self, name: str) -> RegionGrid:
        """The :class:`RegionGrid` of ``"p"``, ``"s"`` or ``"n"``."""
        return RegionGrid.gauss(int(getattr(self, f"n_{name}")))

    def radial(self) -> RadialGrid:
        """The radial grid of the ``"full"`` solid model."""
        return RadialGrid.gauss_jacobi(int(self.n_r))
