"""The isothermal P2D cell as a CasADi :class:`~lionmpc.models.dae.DAEModel`.

Equations: SPEC section 3 (paper Tables AI-AII), discretized as described in
:mod:`lionmpc.models.p2d.discretization`. Sign convention: ``I_app > 0`` [A/m^2]
**charges** the cell; the pore-wall flux ``j`` is positive when lithium leaves the
solid.

Scaled unknowns (all O(1)):

* differential ``x``: electrolyte ``c / c0`` at the interior nodes of p, s, n; per
  particle (interior electrode nodes, p then n) either ``cs_avg / cs_max`` and
  ``q_avg Rp / cs_max`` (``solid="fast"``) or ``cs / cs_max`` at the interior radial
  nodes (``solid="full"``).
* algebraic ``z``: ``c / c0`` at the four region boundaries (x = 0, lp, lp + ls, L);
  ``Phi2`` [V] at all nodes; the solid potential at the electrode nodes as
  ``[V, (Phi1 - V) / s_p ...]`` in p and ``Phi1 / s_n`` in n (``s = I_ref l /
  sigma_eff``, so all entries are O(1)); the scaled flux
  ``j / j_ref`` at the interior electrode nodes, ``j_ref = I_ref / (a F l)`` with
  ``I_ref`` the 1C current density, so that the electrode-averaged scaled flux
  equals the C-rate; with a particle diffusivity factor (``solid="full"``), last, the
  surface stoichiometry ``cs_surf / cs_max`` of each particle of that electrode (p then
  n; see below). The voltage-controlled variant appends ``I_app / I_ref``.

The electrolyte balance is written semi-explicitly, ``dc/dt = (...) / eps``.

Every property comes from the parameter set: the numbers from :class:`P2DParameters`,
the OCPs ``U_p``, ``U_n`` and the electrolyte ``D(c, T)``, ``kappa(c, T)`` and
thermodynamic factor from :attr:`P2DParameters.functions` (expressions or B-spline
tables, :mod:`lionmpc.params`), evaluated on the CasADi symbols. For the paper set the
graph is the former hand-written one, and simulations are bit-identical to it.

Stoichiometry-dependent particle properties (optional factors of
:class:`~lionmpc.params.P2DFunctions`, ``None`` = constant, the graph unchanged):

* ``k_r_factor`` ``g``: ``i0 = F k_r g(theta_surf, T) sqrt(c cs_surf (cs_max - cs_surf))``.
* ``Ds_r_factor`` ``f`` (``solid="full"`` only; the two-parameter fast model assumes a
  constant diffusivity and refuses a factor): ``Ds = Ds_r f(theta, T)`` and the radial
  equation in conservative form, ``u = (r/Rp)^2``,
  ``dtheta/dt = Ds_r/Rp^2 (6 N + 4 u dN/du)``, ``N = f(theta) dtheta/du``, with ``N``
  the Lagrange interpolant of its nodal values on ``[interior..., surface]``
  (:meth:`~lionmpc.models.p2d.discretization.RadialGrid.variable_divergence`). The flux
  condition ``f(theta_s) dtheta/dr(Rp) = -j Rp / (Ds_r cs_max)`` is no longer linear in
  the interior values, so the surface stoichiometry is an algebraic unknown of its own
  per particle with that condition as its equation. The Gauss-Jacobi average of
  ``6 N + 4 u N'`` is exactly ``6 N(1)`` (degree m), so the solid lithium balance stays
  exact (round-off) as in the constant case. ``theta`` is clipped to [0, 1] where a factor
  is evaluated (outside, the model is not valid; the factor is checked there).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from lionmpc._validation import check_range
from lionmpc.models.dae import DAEModel
from lionmpc.models.p2d.discretization import P2DDiscretization, RegionGrid
from lionmpc.models.p2d.parameters import P2DParameters
from lionmpc.numerics.buffered import PerThread

#: Guards that keep the equations evaluable just outside the physical domain (below
#: these values the model is not valid; the simulate module stops before, on events).
C_GUARD = 1e-3  # mol/m^3
THETA_GUARD = 1e-12  # product c/c0 * theta * (1 - theta)

OUTPUT_LABELS: dict[str, str] = {
    "V": "Cell voltage [V]",
    "SOC": "State of charge [%]",
    "eta_plating": "Lithium plating overpotential [V]",
    "I_app": "Applied current density [A.m-2]",
    "theta_p_surf": "Positive particle surface stoichiometry (electrode average) [-]",
    "theta_n_surf": "Negative particle surface stoichiometry (electrode average) [-]",
    "theta_surf_min": "Minimum particle surface stoichiometry [-]",
    "theta_surf_max": "Maximum particle surface stoichiometry [-]",
    "c_min": "Minimum electrolyte concentration [mol.m-3]",
    "n_Li_solid": "Lithium in the solid phases [mol.m-2]",
    "n_salt": "Salt in the electrolyte [mol.m-2]",
}


@dataclass(frozen=True)
class _Layout:
    """Index bookkeeping of the state vectors (x, z)."""

    nc: tuple[int, int, int]  # interior electrolyte nodes per region
    nsol: int  # states per particle
    np_: int
    nn: int
    ns_p: int = 0  # surface-stoichiometry unknowns in p (np_ with a Ds factor, else 0)
    ns_n: int = 0  # the same in n

    @property
    def nx(self) -> int:
        return sum(self.nc) + self.nsol * (self.np_ + self.nn)

    @property
    def n_phi2(self) -> int:
        return sum(self.nc) + 4

    @property
    def nz(self) -> int:
        return (4 + self.n_phi2 + (self.np_ + 2) + (self.nn + 2) + self.np_ + self.nn
                + self.ns_p + self.ns_n)

    def z_slices(self) -> dict[str, slice]:
        out: dict[str, slice] = {}
        i = 0
        for name, n in (("c_bnd", 4), ("phi2", self.n_phi2), ("phi1_p", self.np_ + 2),
                        ("phi1_n", self.nn + 2), ("j_p", self.np_), ("j_n", self.nn),
                        ("ths_p", self.ns_p), ("ths_n", self.ns_n)):
            out[name] = slice(i, i + n)
            i += n
        return out

    def x_slices(self) -> dict[str, slice]:
        a, b, c = self.nc
        i = a + b + c
        return {"c_p": slice(0, a), "c_s": slice(a, a + b), "c_n": slice(a + b, i),
                "sol_p": slice(i, i + self.nsol * self.np_),
                "sol_n": slice(i + self.nsol * self.np_, self.nx)}


def _clip01(v: ca.SX) -> ca.SX:
    """``v`` clipped to [0, 1] (where a stoichiometry factor is evaluated)."""
    return ca.fmin(ca.fmax(v, 0.0), 1.0)


class P2DCell:
    """An isothermal P2D cell: parameters + discretization -> DAE models.

    Args:
        params: cell parameters, numbers and functions (default: Table AIII with the
            Table AII functions); every property the equations use comes from here.
        discretization: spatial discretization (default: 3 points per region, full
            radial solid model with 10 radial points).
        name: model name, a Python identifier.

    Attributes:
        params, discretization: as given.
        dae: current-controlled :class:`DAEModel`, ``u = [I_app]`` [A/m^2], positive
            charges. Outputs: see :data:`OUTPUT_LABELS`.
        I_ref: scaling current density (the 1C rate) [A/m^2].
    """

    def __init__(
        self, params: P2DParameters | None = None,
        discretization: P2DDiscretization | None = None, name: str = "p2d",
    ) -> None:
        self.params = params if params is not None else P2DParameters()
        self.discretization = discretization if discretization is not None else (
            P2DDiscretization())
        if not isinstance(self.params, P2DParameters):
            raise TypeError(f"params must be P2DParameters, got {type(self.params).__name__}")
        if not isinstance(self.discretization, P2DDiscretization):
            raise TypeError("discretization must be P2DDiscretization, got "
                            f"{type(self.discretization).__name__}")
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"name must be an identifier (letters, digits, _; CasADi "
                             f"function names derive from it), got {name!r}")
        self.name = name
        d = self.discretization
        fn = self.params.functions
        if fn.factors:
            fn.check_factors(self.params.T)
        if d.solid == "fast":
            for f in ("Ds_p_factor", "Ds_n_factor"):
                if getattr(fn, f) is not None:
                    raise ValueError(
                        f"the parameter set has a particle diffusivity factor ({f}): the "
                        "two-parameter solid model (solid='fast') assumes a constant "
                        "diffusivity and cannot represent it; use solid='full'")
        self.grids: dict[str, RegionGrid] = {r: d.region(r) for r in ("p", "s", "n")}
        self.radial = d.radial() if d.solid == "full" else None
        nsol = 2 if d.solid == "fast" else d.n_r
        self.layout = _Layout(
            nc=(d.n_p, d.n_s, d.n_n), nsol=nsol, np_=d.n_p, nn=d.n_n,
            ns_p=d.n_p if fn.Ds_p_factor is not None else 0,
            ns_n=d.n_n if fn.Ds_n_factor is not None else 0)
        self.I_ref = self.params.one_c_current
        self._cache: dict[Any, Any] = {}  # integrators built by the simulate module
        self.dae = self._build(voltage_controlled=False)

    # ----- construction of the equations ---------------------------------------------------
    @cached_property
    def dae_cv(self) -> DAEModel:
        """Voltage-controlled variant: ``u = [V]`` [V]; ``I_app / I_ref`` is algebraic."""
        return self._build(voltage_controlled=True)

    def _build(self, voltage_controlled: bool, params: Any = None,
               n_factors: int = 0) -> DAEModel:
        # hook of lionmpc.models.p2d.symbolic: ``n_factors`` extra differential states
        # (zero dynamics) and ``params(x_extra)``, a stand-in for self.params whose
        # fields may be expressions of them (parameter factors for joint estimation)
        x = ca.SX.sym("x", self.layout.nx + n_factors)
        p = self.params if params is None else params(x[self.layout.nx:])
        fn = p.functions  # OCPs and electrolyte properties: part of the parameter set
        g = self.grids
        lay = self.layout
        F, R, T = p.F, p.R, p.T
        c0 = p.c0
        Iref = self.I_ref
        l = {"p": p.l_p, "s": p.l_s, "n": p.l_n}
        eps = {"p": p.eps_p, "s": p.eps_s, "n": p.eps_n}
        brugg = {"p": p.brugg_p, "s": p.brugg_s, "n": p.brugg_n}
        a = {r: p.specific_area(r) for r in ("p", "n")}
        jref = {r: Iref / (a[r] * F * l[r]) for r in ("p", "n")}

        z = ca.SX.sym("z", lay.nz + (1 if voltage_controlled else 0))
        u = ca.SX.sym("V" if voltage_controlled else "I_app", 1)
        xs, zs = lay.x_slices(), lay.z_slices()
        I_app = z[lay.nz] * Iref if voltage_controlled else u[0]

        cb = z[zs["c_bnd"]]
        chat = {
            "p": ca.vertcat(cb[0], x[xs["c_p"]], cb[1]),
            "s": ca.vertcat(cb[1], x[xs["c_s"]], cb[2]),
            "n": ca.vertcat(cb[2], x[xs["c_n"]], cb[3]),
        }
        ph2 = z[zs["phi2"]]
        a_, b_, c_ = lay.nc
        phi2 = {"p": ph2[0:a_ + 2], "s": ph2[a_ + 1:a_ + b_ + 3],
                "n": ph2[a_ + b_ + 2:a_ + b_ + c_ + 4]}
        # Phi1 = V + s_p * phi1_hat (p) and s_n * phi1_hat (n), s = I_ref l / sigma_eff:
        # the solid potential drop is O(1e-5) V, so it is carried as an O(1) unknown of
        # its own (and d/dx of Phi1 never subtracts two O(1) V numbers).
        s1 = {r: Iref * l[r] / p.sigma_eff(r) for r in ("p", "n")}
        zp1, zn1 = z[zs["phi1_p"]], z[zs["phi1_n"]]
        dphi1 = {"p": ca.vertcat(0.0, zp1[1:]), "n": zn1}  # (Phi1 - Phi1_ref) / s
        phi1 = {"p": zp1[0] + s1["p"] * dphi1["p"], "n": s1["n"] * zn1}
        jt = {"p": z[zs["j_p"]], "n": z[zs["j_n"]]}

        # ---- solid diffusion in spherical particles (dcs/dt = 1/r^2 d/dr(r^2 Ds dcs/dr),
        #      dcs/dr(Rp) = -j/Ds): surface and average stoichiometries at interior nodes
        th_surf: dict[str, ca.SX] = {}
        th_avg: dict[str, ca.SX] = {}
        sol_rhs: dict[str, ca.SX] = {}
        surf_alg: dict[str, ca.SX] = {}  # flux conditions of variable-diffusivity particles
        for r, n in (("p", lay.np_), ("n", lay.nn)):
            Ds, Rp, csmax = getattr(p, f"Ds_{r}"), getattr(p, f"Rp_{r}"), getattr(
                p, f"cs_max_{r}")
            s = x[xs[f"sol_{r}"]]
            j = jt[r] * jref[r]  # mol/m^2/s
            fD = getattr(fn, f"Ds_{r}_factor")
            if fD is not None:
                # variable diffusivity Ds * f(theta, T): conservative form, the surface
                # stoichiometry an algebraic unknown with the flux condition as equation
                rg = self.radial
                m = rg.m
                th = ca.reshape(s, m, n)
                ths = z[zs[f"ths_{r}"]]
                th_all = ca.vertcat(th, ths.T)  # (m + 1) x n: interior nodes, surface
                fac = fD(_clip01(th_all), T) * ca.DM.ones(m + 1, n)
                div = rg.variable_divergence(th_all, fac)
                sol_rhs[r] = ca.reshape(Ds / Rp**2 * div, m * n, 1)
                grad = -j * Rp / (Ds * csmax)  # f * d theta / d(r/Rp) at the surface
                # flux condition, scaled by 1 / grad_surf[-1] so that the surface value's
                # coefficient is f (O(1)); with f = 1 it reads ths = a @ th + b * grad,
                # the constant model's elimination (surface_elimination)
                b_s = rg.surface_elimination[1]
                surf_alg[r] = b_s * ((fac[m, :] * ca.mtimes(ca.DM(rg.grad_surf).T, th_all)).T
                                     - grad)
                th_surf[r] = ths
                th_avg[r] = (ca.mtimes(ca.DM(rg.w_avg).T, th)).T
            elif self.radial is None:
                tav, qt = s[0::2], s[1::2]
                th_avg[r] = tav
                th_surf[r] = tav + 8.0 / 35.0 * qt - Rp * j / (35.0 * Ds * csmax)
                rhs = ca.SX(2 * n, 1)
                rhs[0::2] = -3.0 * j / (Rp * csmax)
                rhs[1::2] = -30.0 * Ds / Rp**2 * qt - 45.0 * j / (2.0 * Rp * csmax)
                sol_rhs[r] = rhs
            else:
                rg = self.radial
                m = rg.m
                ae, be = rg.surface_elimination
                th = ca.reshape(s, m, n)  # column k: particle at node k
                grad = -j * Rp / (Ds * csmax)  # d theta / d(r/Rp) at the surface
                ths = (ca.mtimes(ca.DM(ae).T, th)).T + be * grad
                th_surf[r] = ths
                th_avg[r] = (ca.mtimes(ca.DM(rg.w_avg).T, th)).T
                lap_i = ca.DM(rg.lap[:m, :m])
                lap_s = ca.DM(rg.lap[:m, m])
                rhs = Ds / Rp**2 * (ca.mtimes(lap_i, th) + ca.mtimes(lap_s, ths.T))
                sol_rhs[r] = ca.reshape(rhs, m * n, 1)

        # ---- electrolyte mass balance (eps dc/dt = d/dx(D_eff dc/dx) + a (1 - t+) j) and
        #      electrolyte current / charge balance (i2 = -kappa_eff dPhi2/dx + ...,
        #      di2/dx = a F j): transport at all nodes of each region
        alg: list[ca.SX] = []
        c_rhs: dict[str, ca.SX] = {}
        i2: dict[str, ca.SX] = {}
        dc: dict[str, ca.SX] = {}
        for r in ("p", "s", "n"):
            G = g[r]
            D1 = ca.DM(G.D1)
            ch = chat[r]
            dcdxi = ca.mtimes(D1, ch)
            # guard against c <= 0 just outside the domain (simulate stops there on an
            # event; the guard keeps the integrator from failing before it sees it)
            ch = ca.fmax(ch, C_GUARD / c0)
            cc = ch * c0
            dc[r] = dcdxi
            Deff = fn.D_e(cc, T) * eps[r] ** brugg[r]
            keff = fn.kappa_e(cc, T) * eps[r] ** brugg[r]
            tdf = fn.tdf(cc, T)
            flux = Deff * dcdxi / l[r]  # (c0 mol/m^3) * m/s
            div = ca.mtimes(D1, flux)[1:-1] / l[r]
            src = 0.0
            if r in a:
                src = a[r] * (1.0 - p.t_plus) * jt[r] * jref[r] / c0
            c_rhs[r] = (div + src) / eps[r]
            dphi = ca.mtimes(ca.DM(G.D1), phi2[r])
            i2[r] = keff * (-dphi + 2.0 * R * T / F * tdf * dcdxi / ch) / l[r]  # A/m^2
            di2 = ca.mtimes(D1, i2[r])[1:-1] / Iref
            alg.append(di2 - jt[r] if r in a else di2)
        # electrolyte boundary/interface conditions (D(c), kappa(c) cancel at shared nodes)
        e = {r: eps[r] ** brugg[r] / l[r] * p.L for r in eps}
        alg.append(ca.vertcat(
            dc["p"][0],
            e["p"] * dc["p"][-1] - e["s"] * dc["s"][0],
            e["s"] * dc["s"][-1] - e["n"] * dc["n"][0],
            dc["n"][-1],
        ))
        alg.append(ca.vertcat(
            i2["p"][0], i2["p"][-1] - i2["s"][0], i2["s"][-1] - i2["n"][0], i2["n"][-1],
        ) / Iref)

        # ---- solid potential: Ohm's law in the solid (sigma_eff d2Phi1/dx2 = a F j),
        #      sigma_eff dPhi1/dx = -I_app at the collectors, 0 at the separator
        for r in ("p", "n"):
            G = g[r]
            # sigma_eff dPhi1/dx / I_ref and sigma_eff d2Phi1/dx2 l / I_ref
            d1 = ca.mtimes(ca.DM(G.D1), dphi1[r])
            d2 = ca.mtimes(ca.DM(G.D2), dphi1[r])[1:-1]
            alg.append(d2 - jt[r])
            if r == "p":
                alg.append(ca.vertcat(d1[0] + I_app / Iref, d1[-1]))
            else:
                alg.append(ca.vertcat(d1[0], zn1[-1]))

        # ---- kinetics (Butler-Volmer, written as eta = 2RT/F asinh(j / (2 i0')))
        for r in ("p", "n"):
            k, csmax = getattr(p, f"k_{r}"), getattr(p, f"cs_max_{r}")
            Ufun = p.U_p if r == "p" else p.U_n
            ths = th_surf[r]
            cint = chat[r][1:-1]
            i0 = 2.0 * k * np.sqrt(c0) * csmax * ca.sqrt(
                ca.fmax(ca.fmax(cint, C_GUARD / c0) * ths * (1.0 - ths), THETA_GUARD))
            gk = getattr(fn, f"k_{r}_factor")
            if gk is not None:  # stoichiometry-dependent rate constant k g(theta_surf, T)
                i0 = i0 * gk(_clip01(ths), T)
            eta = phi1[r][1:-1] - phi2[r][1:-1] - Ufun(ths)
            alg.append(eta * F / (R * T) - 2.0 * ca.asinh(jt[r] * jref[r] / i0))

        alg += [surf_alg[r] for r in ("p", "n") if r in surf_alg]
        V = phi1["p"][0] - phi1["n"][-1]
        if voltage_controlled:
            alg.append(V - u[0])
        ode = ca.vertcat(c_rhs["p"], c_rhs["s"], c_rhs["n"], sol_rhs["p"], sol_rhs["n"],
                         ca.SX(n_factors, 1))
        alg_v = ca.vertcat(*alg)

        # ---- outputs: cell voltage V = Phi1(0) - Phi1(L); state of charge (paper Eq. 17,
        #      anode-limited); lithium plating overpotential (paper Eq. 18)
        #      eta_plating = Phi1 - Phi2 at x = lp + ls
        wn = ca.DM(g["n"].w)
        wp = ca.DM(g["p"].w)
        theta_n_avg = ca.dot(wn, th_avg["n"])
        soc = 100.0 * (theta_n_avg - p.theta_min) / (p.theta_max - p.theta_min)
        all_c = ca.vertcat(chat["p"], chat["s"][1:], chat["n"][1:]) * c0
        all_ths = ca.vertcat(th_surf["p"], th_surf["n"])
        n_li = sum(p.solid_fraction(r) * l[r] * getattr(p, f"cs_max_{r}")
                   * ca.dot(ca.DM(g[r].w), th_avg[r]) for r in ("p", "n"))
        n_salt = sum(eps[r] * l[r] * c0 * ca.dot(ca.DM(g[r].w), chat[r][1:-1])
                     for r in ("p", "s", "n"))
        outputs = {
            "V": V,
            "SOC": soc,
            "eta_plating": phi1["n"][0] - phi2["n"][0],
            "I_app": I_app if isinstance(I_app, ca.SX) else ca.SX(I_app),
            "theta_p_surf": ca.dot(wp, th_surf["p"]),
            "theta_n_surf": ca.dot(wn, th_surf["n"]),
            "theta_surf_min": ca.mmin(all_ths),
            "theta_surf_max": ca.mmax(all_ths),
            "c_min": ca.mmin(all_c),
            "n_Li_solid": n_li,
            "n_salt": n_salt,
        }
        if not voltage_controlled and params is None:
            # profile expressions, kept for :meth:`profiles`
            self._profile_exprs = {
                "c": all_c,
                "Phi2": ph2,
                "Phi1": ca.vertcat(phi1["p"], phi1["n"]),
                "j": ca.vertcat(jt["p"] * jref["p"], jt["n"] * jref["n"]),
                "cs_surf": ca.vertcat(th_surf["p"] * p.cs_max_p, th_surf["n"] * p.cs_max_n),
                "cs_avg": ca.vertcat(th_avg["p"] * p.cs_max_p, th_avg["n"] * p.cs_max_n),
            }
            self._profile_args = (x, z, u)
        z_names = self._z_names() + (["I_app_scaled"] if voltage_controlled else [])
        return DAEModel(
            x=x, z=z, u=u, ode=ode, alg=alg_v, outputs=outputs,
            output_labels=dict(OUTPUT_LABELS), z_names=z_names,
            x_names=self._x_names() + [f"factor[{i}]" for i in range(n_factors)],
            u_names=["V"] if voltage_controlled else ["I_app"],
            name=f"{self.name}_cv" if voltage_controlled else self.name,
            parameters=self.params,
            operating_point=(None if voltage_controlled or n_factors or params is not None
                             else self._operating_point()),
        )

    def _operating_point(self) -> tuple[Any, Any, Any] | None:
        """The model's ``DAEModel.operating_point``: rested at 50 % SOC with a 1C charge
        current; None when the rest state cannot be computed (the point only serves
        optional compiled solvers: building the model must not fail for it)."""
        try:
            x, z = self.initial_state(50.0)
            point = (x, z, [float(self.params.one_c_current)])
        except (ValueError, RuntimeError, ArithmeticError):
            return None
        finite = all(np.all(np.isfinite(np.asarray(v, dtype=float))) for v in point)
        return point if finite else None

    def _x_names(self) -> list[str]:
        lay = self.layout
        names = [f"c_{r}[{k}]/c0" for r, n in zip("psn", lay.nc, strict=True)
                 for k in range(n)]
        for r, n in (("p", lay.np_), ("n", lay.nn)):
            for k in range(n):
                if self.radial is None:
                    names += [f"theta_avg_{r}[{k}]", f"q_{r}[{k}]*Rp/cs_max"]
                else:
                    names += [f"theta_{r}[{k}](r{i})" for i in range(self.radial.m)]
        return names

    def _z_names(self) -> list[str]:
        lay = self.layout
        names = [f"c_bnd[{i}]/c0" for i in range(4)]
        names += [f"Phi2[{i}]" for i in range(lay.n_phi2)]
        names += ["V"] + [f"(Phi1_p[{i}]-V)/s_p" for i in range(1, lay.np_ + 2)]
        names += [f"Phi1_n[{i}]/s_n" for i in range(lay.nn + 2)]
        names += [f"j_p[{i}]/j_ref" for i in range(lay.np_)]
        names += [f"j_n[{i}]/j_ref" for i in range(lay.nn)]
        names += [f"theta_surf_p[{i}]" for i in range(lay.ns_p)]
        names += [f"theta_surf_n[{i}]" for i in range(lay.ns_n)]
        return names

    # ----- states ------------------------------------------------------------------------
    def rest_state(self, theta_p: float, theta_n: float) -> tuple[np.ndarray, np.ndarray]:
        """``(x0, z0)`` of a rested cell with uniform stoichiometries (each in (0, 1))
        and ``c = c0``."""
        for name, th in (("theta_p", theta_p), ("theta_n", theta_n)):
            check_range(name, th, 0.0, 1.0, lo_open=True, hi_open=True)
        lay = self.layout
        xs, zs = lay.x_slices(), lay.z_slices()
        x0 = np.ones(lay.nx)
        for r, th in (("p", theta_p), ("n", theta_n)):
            sol = np.full(lay.nsol * (lay.np_ if r == "p" else lay.nn), float(th))
            if self.radial is None:
                sol[1::2] = 0.0
            x0[xs[f"sol_{r}"]] = sol
        z0 = np.zeros(lay.nz)
        z0[zs["c_bnd"]] = 1.0
        Up, Un = float(self.params.U_p(theta_p)), float(self.params.U_n(theta_n))
        z0[zs["phi2"]] = -Un
        z0[zs["phi1_p"]] = 0.0
        z0[zs["phi1_p"].start] = Up - Un
        z0[zs["phi1_n"]] = 0.0
        z0[zs["ths_p"]] = float(theta_p)
        z0[zs["ths_n"]] = float(theta_n)
        return x0, z0

    def initial_state(self, soc: float) -> tuple[np.ndarray, np.ndarray]:
        """Consistent ``(x0, z0)`` of a rested cell at ``soc`` [%] (I_app = 0).

        Uniform concentrations, ``c = c0``, stoichiometries from
        :meth:`P2DParameters.stoichiometries` (lithium inventory preserved).
        """
        th_p, th_n = self.params.stoichiometries(soc)
        return self.rest_state(th_p, th_n)

    def z_for_cv(self, z: Any, I_app: float) -> np.ndarray:
        """Extend a current-controlled ``z`` with the scaled current for :attr:`dae_cv`."""
        return np.concatenate([np.ravel(z)[: self.layout.nz], [float(I_app) / self.I_ref]])

    # ----- post-processing -------------------------------------------------------------------
    @cached_property
    def node_positions(self) -> dict[str, np.ndarray]:
        """Node positions [m]: ``"x"`` (electrolyte, all nodes), ``"x_solid"`` (Phi1 nodes
        of p then n), ``"x_reaction"`` (interior electrode nodes, where j and cs live)."""
        p = self.params
        g = self.grids
        xp = g["p"].xi * p.l_p
        xsr = p.l_p + g["s"].xi * p.l_s
        xn = p.l_p + p.l_s + g["n"].xi * p.l_n
        return {
            "x": np.concatenate([xp, xsr[1:], xn[1:]]),
            "x_solid": np.concatenate([xp, xn]),
            "x_reaction": np.concatenate([xp[1:-1], xn[1:-1]]),
        }

    @cached_property
    def _profile_function(self) -> ca.Function:
        names = list(self._profile_exprs)
        return ca.Function("p2d_profiles", list(self._profile_args),
                           [self._profile_exprs[k] for k in names], ["x", "z", "u"], names)

    @cached_property
    def _profile_fast(self) -> PerThread:
        """:attr:`_profile_function` evaluated into NumPy buffers (per thread)."""
        return PerThread(self._profile_function)

    def profiles(self, x: Any, z: Any, u: float = 0.0) -> dict[str, np.ndarray]:
        """Spatial profiles of one state (``z`` of the current-controlled model).

        Returns a dict with ``"x"`` [m] and on it ``"c"`` [mol/m^3], ``"Phi2"`` [V];
        ``"x_solid"`` [m] with ``"Phi1"`` [V]; ``"x_reaction"`` [m] with ``"j"``
        [mol/(m^2 s)], ``"cs_surf"`` and ``"cs_avg"`` [mol/m^3].
        """
        xx = np.ravel(np.asarray(x, dtype=float))
        zz = np.ravel(np.asarray(z, dtype=float))[: self.layout.nz]
        if xx.size != self.layout.nx or zz.size != self.layout.nz:
            raise ValueError(f"x and z must have nx = {self.layout.nx} and at least "
                             f"nz = {self.layout.nz} entries, got {xx.size} and {zz.size}")
        if not (np.all(np.isfinite(xx)) and np.all(np.isfinite(zz)) and np.isfinite(u)):
            raise ValueError("x, z and u must be finite")
        x = xx
        res = self._profile_fast.named(x, zz, float(u))
        out = {k: v.ravel() for k, v in res.items()}
        out.update(self.node_positions)
        return out

    def __repr__(self) -> str:
        d = self.discretization
        return (f"P2DCell(n_p={d.n_p}, n_s={d.n_s}, n_n={d.n_n}, solid={d.solid!r}, "
                f"nx={self.dae.nx}, nz={self.dae.nz})")
