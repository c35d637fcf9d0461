"""File keys of a parameter set: PyBaMM-style names with units, mapped to our fields.

A key is ``"<name> [<unit>]"`` (dimensionless quantities have no bracket, as in PyBaMM);
the unit is part of the key and must be the one listed here (SI for the P2D cell, the
paper's cm-based units for the thin film): a file that writes another unit is rejected
with the expected one named, never converted silently. Where PyBaMM has the same quantity
the name is PyBaMM's; where our quantity differs from PyBaMM's, the name says so:

* ``Charged-state concentration in ... electrode``: the solid concentrations of Table
  AIII describe the *charged* cell (SOC 100 % of the negative electrode) and fix the
  lithium inventory; PyBaMM's "Initial concentration in ..." is the state a run starts
  from.
* ``... filler volume fraction``: inactive volume; PyBaMM gives the *active* material
  fraction ``1 - porosity - filler``.
* ``... reaction rate constant [m2.5.mol-0.5.s-1]``: ``k`` of ``i0 = F k c^0.5
  (cs_max - cs)^0.5 cs^0.5`` (times the optional ``... reaction rate constant factor``
  g(theta_surf, T)); PyBaMM gives the exchange-current density as a function.
* ``... particle diffusivity factor``, ``... reaction rate constant factor``: optional
  dimensionless functions of (theta, T) multiplying the numbers ``Ds`` and ``k`` (which
  stay the reference values); PyBaMM gives the diffusivity itself as a function.
* ``Electrolyte thermodynamic factor times (1 - t+)``: the product
  ``(1 - t+)(1 + dln f/dln c)`` of the paper; PyBaMM's "Thermodynamic factor" is the
  second factor alone.
"""

from __future__ import annotations

from lionmpc.models.p2d.parameters import PARAMETER_RANGES

_P2D_NAMES: dict[str, str] = {
    "l_p": "Positive electrode thickness",
    "l_s": "Separator thickness",
    "l_n": "Negative electrode thickness",
    "eps_p": "Positive electrode porosity",
    "eps_s": "Separator porosity",
    "eps_n": "Negative electrode porosity",
    "epsf_p": "Positive electrode filler volume fraction",
    "epsf_n": "Negative electrode filler volume fraction",
    "brugg_p": "Positive electrode Bruggeman coefficient (electrolyte)",
    "brugg_s": "Separator Bruggeman coefficient (electrolyte)",
    "brugg_n": "Negative electrode Bruggeman coefficient (electrolyte)",
    "cs_max_p": "Maximum concentration in positive electrode",
    "cs_max_n": "Maximum concentration in negative electrode",
    "cs0_p": "Charged-state concentration in positive electrode",
    "cs0_n": "Charged-state concentration in negative electrode",
    "c0": "Initial concentration in electrolyte",
    "Ds_p": "Positive particle diffusivity",
    "Ds_n": "Negative particle diffusivity",
    "k_p": "Positive electrode reaction rate constant",
    "k_n": "Negative electrode reaction rate constant",
    "Rp_p": "Positive particle radius",
    "Rp_n": "Negative particle radius",
    "sigma_p": "Positive electrode conductivity",
    "sigma_n": "Negative electrode conductivity",
    "F": "Faraday constant",
    "R": "Ideal gas constant",
    "T": "Temperature",
    "t_plus": "Cation transference number",
    "ocv_min": "Open-circuit voltage at SOC 0 %",
    "v_min": "Lower voltage cut-off",
    "v_max": "Upper voltage cut-off",
    "brugg_solid_p": "Positive electrode Bruggeman coefficient (electrode)",
    "brugg_solid_n": "Negative electrode Bruggeman coefficient (electrode)",
    "electrode_area": "Electrode area",
    "n_electrode_pairs": "Number of electrodes connected in parallel to make a cell",
    "nominal_capacity": "Nominal cell capacity",
}

#: P2D keys that a file may leave out, with the value they then take [decision]: the
#: solid-conductivity exponent of the paper (1), one electrode pair, and a cell described
#: per m^2 (no area, no nominal capacity). Every other key is required (the voltage
#: cut-offs too: a silently assumed 4.2 V is wrong for an LFP cell).
P2D_OPTIONAL: dict[str, float | int | None] = {
    "brugg_solid_p": 1.0,
    "brugg_solid_n": 1.0,
    "electrode_area": None,
    "n_electrode_pairs": 1,
    "nominal_capacity": None,
}

#: P2D number fields: field -> (file name, unit); units from ``PARAMETER_RANGES``.
P2D_NUMBERS: dict[str, tuple[str, str]] = {
    f: (name, PARAMETER_RANGES[f][4]) for f, name in _P2D_NAMES.items()
}

#: P2D function fields: field -> (file name, unit of the value).
P2D_FUNCTIONS: dict[str, tuple[str, str]] = {
    "U_p": ("Positive electrode OCP", "V"),
    "U_n": ("Negative electrode OCP", "V"),
    "D_e": ("Electrolyte diffusivity", "m2.s-1"),
    "kappa_e": ("Electrolyte conductivity", "S.m-1"),
    "tdf": ("Electrolyte thermodynamic factor times (1 - t+)", ""),
}

#: Optional P2D function fields (absent from a file: ``None``, a constant property;
#: saved only when set): field -> (file name, unit). Dimensionless factors on the
#: numbers ``Ds_p``, ``Ds_n``, ``k_p``, ``k_n`` (see :mod:`lionmpc.params.functions`).
P2D_OPTIONAL_FUNCTIONS: dict[str, tuple[str, str]] = {
    "Ds_p_factor": ("Positive particle diffusivity factor", ""),
    "Ds_n_factor": ("Negative particle diffusivity factor", ""),
    "k_p_factor": ("Positive electrode reaction rate constant factor", ""),
    "k_n_factor": ("Negative electrode reaction rate constant factor", ""),
}

#: Thin-film fields (paper Table II, its units): field -> (file name, unit).
THINFILM_NUMBERS: dict[str, tuple[str, str]] = {
    "F": ("Faraday constant", "C.mol-1"),
    "R": ("Ideal gas constant", "J.mol-1.K-1"),
    "T": ("Temperature", "K"),
    "phi1": ("Nickel reaction equilibrium potential", "V"),
    "phi2": ("Oxygen reaction equilibrium potential", "V"),
    "W": ("Nickel hydroxide molar mass", "g.mol-1"),
    "V": ("Film volume per electrode area", "cm3.cm-2"),
    "rho": ("Film density", "g.cm-3"),
    "i01": ("Nickel reaction exchange-current density", "A.cm-2"),
    "i02": ("Oxygen reaction exchange-current density", "A.cm-2"),
    "I1": ("Applied current scale", "A.cm-2"),
}


def key(name: str, unit: str) -> str:
    """The file key of a quantity: ``"name [unit]"``, or ``name`` if dimensionless."""
    return f"{name} [{unit}]" if unit else name


def split_key(k: str) -> tuple[str, str]:
    """``"Positive particle radius [m]"`` -> ``("Positive particle radius", "m")``;
    a key without a trailing bracket (or with ``[-]``) is dimensionless."""
    k = k.strip()
    if k.endswith("]") and "[" in k:
        i = k.rindex("[")
        unit = k[i + 1:-1].strip()
        return k[:i].strip(), "" if unit == "-" else unit
    return k, ""
