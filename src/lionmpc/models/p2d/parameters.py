"""Parameters of the isothermal P2D cell (paper Table AIII), in SI units.

Regions: ``p`` positive electrode (x = 0 at its current collector), ``s`` separator,
``n`` negative electrode. The Table AIII solid concentrations describe a *charged*
cell; they fix the cyclable lithium inventory from which the SOC window is derived
(SPEC section 3, [choice]): SOC 100 % is the Table AIII state
(``theta_n = cs0_n / cs_max_n``), SOC 0 % the state of the same inventory whose
open-circuit voltage is :attr:`P2DParameters.ocv_min` (2.8 V).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

from scipy.optimize import brentq

from lionmpc._validation import check_range, replace_fields
from lionmpc.params.functions import P2DFunctions, paper_functions

#: Allowed range of each parameter: ``name -> (lo, hi, lo_open, hi_open, unit)``.
#: Decisions: wide physical ranges of lithium-ion cells, which hold Table AIII and
#: +-30 % around it for the cell parameters. Lengths 0.1 um..1 mm (electrodes and
#: separators are 10-200 um, particles 0.01-100 um); maximum solid concentrations
#: 1e3..5e5 mol/m^3 (graphite 3.1e4, LiCoO2 5.2e4, silicon 2.8e5); electrolyte
#: 100..4000 mol/m^3 (0.1-4 mol/L, the span of the Valoen-Reimers fits used for its
#: properties; c0 = 1e-6 gave a 980 V "i_cut reached"); solid diffusivities
#: 1e-18..1e-10 m^2/s; rate constants 1e-14..1e-6 m^2.5/(mol^0.5 s); solid
#: conductivities 1e-3..1e8 S/m; Bruggeman exponents 1..5; temperatures -40..80 degC
#: (233.15..353.15 K, the operating range of a lithium-ion cell); the Faraday and gas
#: constants within 0.5 % of CODATA (the paper uses F = 96487); ``ocv_min`` 1.5..4 V;
#: electrode Bruggeman exponents 0..5 (PyBaMM sets use 0 to 1.5); voltage cut-offs
#: 1..5 V (sodium-ion and LTO cells go below 1.5 V); electrode areas 1 mm^2..100 m^2
#: (coin cells to large-format stacks); 1..10000 electrode pairs; capacities
#: 1 uAh..100 kAh.
PARAMETER_RANGES: dict[str, tuple[float, float, bool, bool, str]] = {
    **{f"l_{r}": (1e-7, 1e-3, False, False, "m") for r in "psn"},
    **{f"eps_{r}": (0.0, 1.0, True, True, "") for r in "psn"},
    **{f"epsf_{r}": (0.0, 1.0, False, True, "") for r in "pn"},
    **{f"brugg_{r}": (1.0, 5.0, False, False, "") for r in "psn"},
    **{f"cs_max_{r}": (1e3, 5e5, False, False, "mol.m-3") for r in "pn"},
    **{f"cs0_{r}": (0.0, 5e5, True, True, "mol.m-3") for r in "pn"},
    "c0": (100.0, 4000.0, False, False, "mol.m-3"),
    **{f"Ds_{r}": (1e-18, 1e-10, False, False, "m2.s-1") for r in "pn"},
    **{f"k_{r}": (1e-14, 1e-6, False, False, "m2.5.mol-0.5.s-1") for r in "pn"},
    **{f"Rp_{r}": (1e-8, 1e-4, False, False, "m") for r in "pn"},
    **{f"sigma_{r}": (1e-3, 1e8, False, False, "S.m-1") for r in "pn"},
    "F": (96000.0, 97000.0, False, False, "C.mol-1"),
    "R": (8.27, 8.36, False, False, "J.mol-1.K-1"),
    "T": (233.15, 353.15, False, False, "K"),
    "t_plus": (0.0, 1.0, False, True, ""),
    "ocv_min": (1.5, 4.0, False, False, "V"),
    **{f"brugg_solid_{r}": (0.0, 5.0, False, False, "") for r in "pn"},
    "v_min": (1.0, 5.0, False, False, "V"),
    "v_max": (1.0, 5.0, False, False, "V"),
    "electrode_area": (1e-6, 100.0, False, False, "m2"),
    "n_electrode_pairs": (1, 10_000, False, False, ""),
    "nominal_capacity": (1e-6, 1e5, False, False, "A.h"),
}
#: Fields that may be ``None`` (not given): the cell is described per m^2 of electrode.
OPTIONAL_FIELDS = ("electrode_area", "nominal_capacity")
#: Fields that must be integers.
INTEGER_FIELDS = ("n_electrode_pairs",)


@dataclass(frozen=True)
class P2DParameters:
    """Isothermal P2D parameters (defaults: paper Table AIII, SI units).

    Every number is checked against :data:`PARAMETER_RANGES` (NaN and inf rejected),
    with ``eps + epsf < 1`` per electrode and ``0 < cs0 < cs_max``. The functions (OCPs
    and electrolyte properties) are part of the set: :attr:`functions`, by default the
    paper's Table AII expressions read from the shipped set ``paper``
    (:mod:`lionmpc.params`; a file's functions are checked when it is loaded, or by
    :func:`lionmpc.params.check_p2d_functions`).

    Attributes:
        l_p: Positive electrode thickness [m].
        l_s: Separator thickness [m].
        l_n: Negative electrode thickness [m].
        eps_p: Positive electrode porosity (electrolyte volume fraction) [-].
        eps_s: Separator porosity [-].
        eps_n: Negative electrode porosity [-].
        epsf_p: Positive electrode filler (inactive) volume fraction [-].
        epsf_n: Negative electrode filler (inactive) volume fraction [-].
        brugg_p: Positive electrode Bruggeman exponent [-].
        brugg_s: Separator Bruggeman exponent [-].
        brugg_n: Negative electrode Bruggeman exponent [-].
        cs_max_p: Maximum concentration in positive electrode particles [mol.m-3].
        cs_max_n: Maximum concentration in negative electrode particles [mol.m-3].
        cs0_p: Positive particle concentration of the charged reference state [mol.m-3].
        cs0_n: Negative particle concentration of the charged reference state [mol.m-3].
        c0: Initial (and reference) electrolyte concentration [mol.m-3].
        Ds_p: Positive particle diffusivity [m2.s-1].
        Ds_n: Negative particle diffusivity [m2.s-1].
        k_p: Positive electrode reaction rate constant [m2.5.mol-0.5.s-1].
        k_n: Negative electrode reaction rate constant [m2.5.mol-0.5.s-1].
        Rp_p: Positive particle radius [m].
        Rp_n: Negative particle radius [m].
        sigma_p: Positive electrode solid conductivity [S.m-1].
        sigma_n: Negative electrode solid conductivity [S.m-1].
        F: Faraday constant [C.mol-1].
        R: Ideal gas constant [J.mol-1.K-1].
        T: Temperature [K].
        t_plus: Cation transference number [-].
        ocv_min: Open-circuit voltage that defines SOC 0 % [V] (SPEC [choice]: 2.8 V).
            A cell given by a stoichiometry window (BPX) gets the OCV at the window's
            lower end here, so that :attr:`theta_min` is the window's value.
        brugg_solid_p: Positive electrode Bruggeman exponent of the solid conductivity
            [-]: ``sigma_eff = sigma (1 - eps - eps_f)^b`` (PyBaMM's "Bruggeman
            coefficient (electrode)"); 1 is the paper's ``sigma (1 - eps - eps_f)``.
        brugg_solid_n: Negative electrode Bruggeman exponent of the solid conductivity [-].
        v_min: Lower voltage cut-off of the cell [V] (the paper's cell: 2.8).
        v_max: Upper voltage cut-off of the cell [V] (the paper's cell: 4.2); the
            voltage window of the studies and of ``lionmpc simulate``.
        electrode_area: Electrode area of one electrode pair [m2]; ``None``: the cell is
            described per m^2 (as the paper's), and currents in A are not defined.
        n_electrode_pairs: Number of electrode pairs connected in parallel [-]
            (PyBaMM's "Number of electrodes connected in parallel to make a cell").
        nominal_capacity: Nominal cell capacity [A.h] as the data source states it
            (reference only; the model's capacity is :attr:`capacity_Ah_per_m2` times
            the total electrode area); ``None``: not given.
        functions: the cell's functions U_p, U_n, D_e, kappa_e, tdf (P2DFunctions).
    """

    l_p: float = 41.6e-6
    l_s: float = 25e-6
    l_n: float = 48e-6
    eps_p: float = 0.3
    eps_s: float = 0.4
    eps_n: float = 0.3
    epsf_p: float = 0.12
    epsf_n: float = 0.038
    brugg_p: float = 1.5
    brugg_s: float = 1.5
    brugg_n: float = 1.5
    cs_max_p: float = 51830.0
    cs_max_n: float = 31080.0
    cs0_p: float = 18646.0
    cs0_n: float = 24578.0
    c0: float = 1200.0
    Ds_p: float = 2e-14
    Ds_n: float = 1.5e-14
    k_p: float = 6.3066e-10
    k_n: float = 6.3466e-10
    Rp_p: float = 7.5e-6
    Rp_n: float = 10e-6
    sigma_p: float = 100.0
    sigma_n: float = 100.0
    F: float = 96487.0
    R: float = 8.314
    T: float = 298.15
    t_plus: float = 0.38
    ocv_min: float = 2.8
    brugg_solid_p: float = 1.0
    brugg_solid_n: float = 1.0
    v_min: float = 2.8
    v_max: float = 4.2
    electrode_area: float | None = None
    n_electrode_pairs: int = 1
    nominal_capacity: float | None = None
    functions: P2DFunctions = field(default_factory=paper_functions)

    def __post_init__(self) -> None:
        if not isinstance(self.functions, P2DFunctions):
            raise TypeError(f"P2DParameters.functions must be P2DFunctions, got "
                            f"{type(self.functions).__name__}")
        for f in dataclasses.fields(self):
            if f.name == "functions":
                continue
            value = getattr(self, f.name)
            if value is None and f.name in OPTIONAL_FIELDS:
                continue
            if f.name in INTEGER_FIELDS:
                if isinstance(value, bool) or not isinstance(value, int):
                    raise TypeError(f"P2DParameters.{f.name} must be an integer, got "
                                    f"{value!r}")
            elif isinstance(value, bool) or not isinstance(value, int | float):
                raise TypeError(f"P2DParameters.{f.name} must be a real number, got {value!r}")
            lo, hi, lo_open, hi_open, unit = PARAMETER_RANGES[f.name]
            check_range(f"P2DParameters.{f.name}", value, lo, hi, lo_open=lo_open,
                        hi_open=hi_open, unit=unit)
        for r in ("p", "n"):
            tot = getattr(self, f"eps_{r}") + getattr(self, f"epsf_{r}")
            if not tot < 1:
                raise ValueError(
                    f"P2DParameters: eps_{r} + epsf_{r} must be < 1 (no room left for "
                    f"active material), got {tot:g}"
                )
            cs0, csmax = getattr(self, f"cs0_{r}"), getattr(self, f"cs_max_{r}")
            check_range(f"P2DParameters.cs0_{r}", cs0, 0, csmax, lo_open=True,
                        hi_open=True,
                        unit=f"mol.m-3 (0 < cs0_{r} < cs_max_{r} = {csmax:g})")
        if not self.v_min < self.v_max:
            raise ValueError(f"P2DParameters: v_min must be < v_max, got v_min = "
                             f"{self.v_min:g} V, v_max = {self.v_max:g} V")

    # ----- construction ------------------------------------------------------------------
    def replace(self, **changes: Any) -> P2DParameters:
        """A copy with the named fields replaced (unknown names raise ``KeyError``)."""
        return replace_fields(self, "P2D", changes)

    @classmethod
    def from_file(cls, source: str | Path) -> P2DParameters:
        """Load a P2D parameter file (a path, or a shipped set's name such as
        ``"paper"``), validated: see :func:`lionmpc.params.load_p2d`."""
        from lionmpc.params.io import load_p2d

        return load_p2d(source)

    def save(self, path: str | Path, **header: str) -> Path:
        """Write this set as a parameter file (``title=``, ``description=``,
        ``references=`` go to its header); returns the path."""
        from lionmpc.params.io import save_parameter_set

        return save_parameter_set(self, path, **header)

    @classmethod
    def table_aiii(cls) -> P2DParameters:
        """The paper's Table AIII parameters (the *plant* of the P2D control studies);
        equal to the shipped set ``"paper"`` (tested)."""
        return cls()

    @classmethod
    def table_aiv_plant(cls) -> P2DParameters:
        """Plant of the model-plant mismatch studies (Table AIV): Table AIII itself."""
        return cls()

    @classmethod
    def table_aiv_model(cls) -> P2DParameters:
        """Controller model of Table AIV: ``Ds_p = 2.4e-14`` m2/s, ``k_p = 7.567e-10``;
        equal to the shipped set ``"paper-controller"`` (tested)."""
        return cls(Ds_p=2.4e-14, k_p=7.567e-10)

    def as_dict(self) -> dict[str, float | int | None]:
        """All numbers as a name -> value dict (the functions are :attr:`functions`)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name != "functions"}

    # ----- the cell's functions ------------------------------------------------------------
    def U_p(self, theta: Any) -> Any:
        """Positive electrode OCP at this set's temperature [V] (CasADi or NumPy)."""
        return self.functions.U_p(theta, self.T)

    def U_n(self, theta: Any) -> Any:
        """Negative electrode OCP at this set's temperature [V] (CasADi or NumPy)."""
        return self.functions.U_n(theta, self.T)

    # ----- derived quantities --------------------------------------------------------------
    def solid_fraction(self, region: str) -> float:
        """Active-material volume fraction ``1 - eps - eps_f`` of ``"p"`` or ``"n"`` [-]."""
        return 1.0 - getattr(self, f"eps_{region}") - getattr(self, f"epsf_{region}")

    def specific_area(self, region: str) -> float:
        """Specific interfacial area ``a = 3 (1 - eps - eps_f) / Rp`` [m-1]."""
        return 3.0 * self.solid_fraction(region) / getattr(self, f"Rp_{region}")

    def sigma_eff(self, region: str) -> float:
        """Effective solid conductivity ``sigma (1 - eps - eps_f)^b`` [S.m-1]
        (``b = brugg_solid``; 1 for the paper's cells, and then exactly the product)."""
        b = getattr(self, f"brugg_solid_{region}")
        frac = self.solid_fraction(region)
        return getattr(self, f"sigma_{region}") * (frac if b == 1.0 else frac**b)

    # ----- cell level ----------------------------------------------------------------------
    @property
    def total_electrode_area(self) -> float | None:
        """``electrode_area * n_electrode_pairs`` [m2] (``None`` for a per-m^2 cell)."""
        if self.electrode_area is None:
            return None
        return self.electrode_area * self.n_electrode_pairs

    def current_density(self, current_A: float) -> float:
        """Current density [A.m-2] of a cell current [A] (``ValueError`` for a cell
        without an :attr:`electrode_area`)."""
        area = self.total_electrode_area
        if area is None:
            raise ValueError("this cell has no electrode area (it is described per m^2): "
                             "give currents as a density [A/m2] or a C-rate")
        return float(current_A) / area

    @property
    def L(self) -> float:
        """Cell thickness ``l_p + l_s + l_n`` [m]."""
        return self.l_p + self.l_s + self.l_n

    def _solid_capacity(self, region: str) -> float:
        """Moles of sites per m^2 of cell, ``(1 - eps - eps_f) l cs_max`` [mol.m-2]."""
        return self.solid_fraction(region) * getattr(self, f"l_{region}") * getattr(
            self, f"cs_max_{region}")

    @property
    def lithium_inventory(self) -> float:
        """Cyclable lithium in both electrodes' solids [mol.m-2] (Table AIII state)."""
        return (self._solid_capacity("p") * self.cs0_p / self.cs_max_p
                + self._solid_capacity("n") * self.cs0_n / self.cs_max_n)

    def theta_p_of_theta_n(self, theta_n: float) -> float:
        """Positive stoichiometry that keeps :attr:`lithium_inventory` at ``theta_n`` [-]."""
        return (self.lithium_inventory - self._solid_capacity("n") * theta_n) / (
            self._solid_capacity("p"))

    @property
    def theta_max(self) -> float:
        """Negative-electrode stoichiometry at SOC 100 %: ``cs0_n / cs_max_n`` [-]."""
        return self.cs0_n / self.cs_max_n

    @cached_property
    def theta_min(self) -> float:
        """Negative-electrode stoichiometry at SOC 0 % [-].

        Root of ``U_p(theta_p(theta_n)) - U_n(theta_n) = ocv_min`` along the constant
        lithium inventory (about 0.0062 for Table AIII, with ``theta_p`` about 0.980).
        """
        def f(th: float) -> float:
            return float(self.U_p(self.theta_p_of_theta_n(th)) - self.U_n(th)) - self.ocv_min

        lo = 1e-9
        # theta_p must stay <= 1 along the search interval
        th_p1 = (self.lithium_inventory - self._solid_capacity("p")) / self._solid_capacity("n")
        lo = max(lo, th_p1 + 1e-12)
        hi = self.theta_max
        if not f(lo) < 0 < f(hi):
            raise ValueError(
                f"P2DParameters: the open-circuit voltage of this lithium inventory does not "
                f"cross ocv_min = {self.ocv_min} V between theta_n = {lo:.3g} and "
                f"{hi:.4g} (OCV {f(lo) + self.ocv_min:.3f}..{f(hi) + self.ocv_min:.3f} V)"
            )
        return float(brentq(f, lo, hi, xtol=1e-14, rtol=1e-14))

    @property
    def capacity_Ah_per_m2(self) -> float:
        """Capacity between SOC 0 % and 100 % [A.h.m-2] (about 20.8 for Table AIII)."""
        return self.capacity_C_per_m2 / 3600.0

    @property
    def capacity_C_per_m2(self) -> float:
        """Capacity between SOC 0 % and 100 % [C.m-2]."""
        return self._solid_capacity("n") * (self.theta_max - self.theta_min) * self.F

    @property
    def one_c_current(self) -> float:
        """Current density that passes the capacity in one hour [A.m-2] (about 20.8)."""
        return self.capacity_Ah_per_m2

    def stoichiometries(self, soc: float) -> tuple[float, float]:
        """``(theta_p, theta_n)`` of a rested cell at ``soc`` [%] (inventory preserved)."""
        check_range("soc", soc, 0.0, 100.0, unit="%")
        th_n = self.theta_min + soc / 100.0 * (self.theta_max - self.theta_min)
        return self.theta_p_of_theta_n(th_n), th_n

    def ocv_at_soc(self, soc: float) -> float:
        """Open-circuit voltage of a rested cell at ``soc`` [%] [V]."""
        th_p, th_n = self.stoichiometries(soc)
        return float(self.U_p(th_p) - self.U_n(th_n))

    @cached_property
    def ocv_limits(self) -> tuple[float, float]:
        """Range of the open-circuit voltage of this lithium inventory [V].

        Over all stoichiometries in ``[1e-4, 1 - 1e-4]`` (both electrodes) that keep
        :attr:`lithium_inventory`; cut-off voltages must lie inside it.
        """
        import numpy as np

        cn, cp = self._solid_capacity("n"), self._solid_capacity("p")
        d = 1e-4
        lo = max(d, (self.lithium_inventory - cp * (1 - d)) / cn)
        hi = min(1 - d, (self.lithium_inventory - cp * d) / cn)
        th_n = np.linspace(lo, hi, 4001)
        v = self.U_p(self.theta_p_of_theta_n(th_n)) - self.U_n(th_n)
        return float(np.min(v)), float(np.max(v))

    def parameter_units(self) -> dict[str, str]:
        """Field name -> unit string (from the class docstring)."""
        out: dict[str, str] = {}
        for line in (type(self).__doc__ or "").splitlines():
            line = line.strip()
            if ":" in line and line.endswith("]") and "[" in line:
                name = line.split(":", 1)[0]
                out[name] = line[line.rindex("[") + 1:-1]
        return out


def _as_params(p: Any) -> P2DParameters:
    if not isinstance(p, P2DParameters):
        raise TypeError(f"expected P2DParameters, got {type(p).__name__}")
    return p
