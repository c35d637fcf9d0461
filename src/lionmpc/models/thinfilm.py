"""Thin-film nickel hydroxide electrode (paper Eqs. 11-16, Table II; SPEC.md section 2).

States: ``y`` mole fraction of nickel hydroxide (differential) and ``z`` potential
difference at the solid-liquid interface [V] (algebraic)::

    (rho V / W) dy/dt = j1 / F                                   (thin-film mass balance)
    j1 + j2 - I1 * I_app = 0                                     (thin-film charge balance)
    j1 = i01 [2 (1 - y) exp(F (z - phi1) / (2 R T)) - 2 y exp(-F (z - phi1) / (2 R T))]
    j2 = i02 [exp(F (z - phi2) / (R T)) - exp(-F (z - phi2) / (R T))]

``I_app`` is the scaled applied current density (1 = ``I1`` A/cm^2 = 1e-5 A/cm^2).
Reading of ``V`` ([choice] of SPEC.md): 1e-5 cm^3 per cm^2 of electrode (a 0.1 um
film), so ``rho V / W = 3.668e-7 mol/cm^2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from lionmpc._validation import check_positive, check_range, replace_fields
from lionmpc.models.dae import DAEModel


@dataclass(frozen=True)
class ThinFilmParameters:
    """Parameters of the thin-film electrode (paper Table II).

    Attributes:
        F: Faraday constant [C/mol].
        R: gas constant [J/(mol K)].
        T: temperature [K].
        phi1: equilibrium potential of the nickel reaction [V].
        phi2: equilibrium potential of the oxygen side reaction [V].
        W: molar mass of Ni(OH)2 [g/mol].
        V: film volume per electrode area [cm^3/cm^2] (= film thickness [cm]).
        rho: film density [g/cm^3].
        i01: exchange current density of the nickel reaction [A/cm^2].
        i02: exchange current density of the oxygen reaction [A/cm^2].
        I1: scaling of the applied current [A/cm^2 per unit I_app].
    """

    F: float = 96487.0
    R: float = 8.314
    T: float = 303.15
    phi1: float = 0.420
    phi2: float = 0.303
    W: float = 92.7
    V: float = 1e-5
    rho: float = 3.4
    i01: float = 1e-4
    i02: float = 1e-10
    I1: float = 1e-5

    def __post_init__(self) -> None:
        units = {"F": "C/mol", "R": "J/(mol K)", "T": "K", "W": "g/mol", "V": "cm^3/cm^2",
                 "rho": "g/cm^3", "i01": "A/cm^2", "i02": "A/cm^2", "I1": "A/cm^2"}
        for name, unit in units.items():
            check_positive(f"ThinFilmParameters.{name}", getattr(self, name), unit)
        for name in ("phi1", "phi2"):
            check_range(f"ThinFilmParameters.{name}", getattr(self, name), -5.0, 5.0, unit="V")

    @property
    def film_capacity(self) -> float:
        """``rho V / W``: moles of nickel sites per electrode area [mol/cm^2]."""
        return self.rho * self.V / self.W

    def replace(self, **changes: float) -> ThinFilmParameters:
        """A copy with some parameters changed (validated); unknown names raise."""
        return replace_fields(self, "thin-film", changes)

    def equilibrium_potential(self, y: float) -> float:
        """Interface potential z [V] at zero applied current for mole fraction ``y``.

        Solves ``j1(y, z) + j2(z) = 0`` by bisection on [phi2 - 1, phi1 + 1] V (both
        currents are increasing in z, so the root is unique). Used as an independent
        check of the DAE's consistent initialization.
        """
        f = self.F / (self.R * self.T)

        def total(z: float) -> float:
            j1 = self.i01 * (2 * (1 - y) * np.exp(0.5 * f * (z - self.phi1))
                             - 2 * y * np.exp(-0.5 * f * (z - self.phi1)))
            j2 = self.i02 * (np.exp(f * (z - self.phi2)) - np.exp(-f * (z - self.phi2)))
            return j1 + j2

        lo, hi = min(self.phi1, self.phi2) - 1.0, max(self.phi1, self.phi2) + 1.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if total(mid) > 0:
                hi = mid
            else:
                lo = mid
        return 0.5 * (lo + hi)


def thin_film_model(params: ThinFilmParameters | None = None, name: str = "thinfilm") -> DAEModel:
    """Build the thin-film DAE.

    States ``x = [y]`` (mole fraction, -), ``z = [z]`` (interface potential, V),
    input ``u = [I_app]`` (scaled current density, 1 = ``I1`` A/cm^2).
    The charge balance is divided by ``I1`` so that its residual is O(1).
    Outputs: ``y``, ``z``, ``j1`` and ``j2`` [A/cm^2], ``I_app``.
    """
    par = params or ThinFilmParameters()
    y = ca.SX.sym("y")
    z = ca.SX.sym("z")
    I_app = ca.SX.sym("I_app")
    f = par.F / (par.R * par.T)
    j1 = par.i01 * (2 * (1 - y) * ca.exp(0.5 * f * (z - par.phi1))
                    - 2 * y * ca.exp(-0.5 * f * (z - par.phi1)))
    j2 = par.i02 * (ca.exp(f * (z - par.phi2)) - ca.exp(-f * (z - par.phi2)))
    ode = j1 / (par.F * par.film_capacity)
    alg = (j1 + j2) / par.I1 - I_app
    return DAEModel(
        x=y, z=z, u=I_app, ode=ode, alg=alg,
        outputs={"y": y, "z": z, "j1": j1, "j2": j2, "I_app": I_app},
        output_labels={
            "y": "Mole fraction of Ni(OH)2 [-]",
            "z": "Interface potential [V]",
            "j1": "Nickel reaction current density [A.cm-2]",
            "j2": "Oxygen side reaction current density [A.cm-2]",
            "I_app": "Applied current density [1e-5 A.cm-2]",
        },
        x_names=("y",), z_names=("z",), u_names=("I_app",),
        name=name, parameters=par,
    )


def thin_film_initial_state(
    model: DAEModel, y0: float = 0.05, I_app0: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Initial state ``y(0) = y0`` with ``z(0)`` consistent with ``I_app0`` (SPEC [choice])."""
    check_range("y0", y0, 0.0, 1.0, lo_open=True, hi_open=True)
    par: ThinFilmParameters = model.parameters
    x0 = np.array([y0])
    z_guess = np.array([par.equilibrium_potential(y0)])
    return x0, model.consistent_algebraic(x0, [I_app0], z_guess)
