"""The paper cell's material properties (Table AII), for callers outside the model.

The P2D model does **not** use this module: it reads its functions from the parameter
set (:attr:`P2DParameters.functions <lionmpc.models.p2d.P2DParameters.functions>`).
These are conveniences that evaluate the shipped ``paper`` set's functions
(:func:`lionmpc.params.paper_functions`; expressions in
``lionmpc/params/data/paper.json``), kept so that code written against the former module
functions keeps working. Arguments: CasADi, float or NumPy; ``c`` in mol/m^3, ``T`` in
K, ``theta`` dimensionless. The paper's OCPs do not depend on temperature; they are
evaluated at Table AIII's 298.15 K.

The electrolyte fits are the Valoen-Reimers (2005) fits for LiPF6 in carbonate as
printed in the paper (constants ``0.000221 c`` in ``D`` and ``(2.5236 - 0.0052 T)`` in
the thermodynamic factor, see SPEC section 3).
"""

from __future__ import annotations

from typing import Any

from lionmpc.params.functions import paper_functions

_T_PAPER = 298.15  # K, Table AIII


def electrolyte_diffusivity(c: Any, T: Any) -> Any:
    """Salt diffusivity ``D(c, T)`` [m^2/s] of the paper set (Valoen-Reimers)."""
    return paper_functions().D_e(c, T)


def electrolyte_conductivity(c: Any, T: Any) -> Any:
    """Ionic conductivity ``kappa(c, T)`` [S/m] of the paper set (Valoen-Reimers)."""
    return paper_functions().kappa_e(c, T)


def thermodynamic_factor(c: Any, T: Any) -> Any:
    """``(1 - t+)(1 + dln f/dln c)`` [-] of the paper set."""
    return paper_functions().tdf(c, T)


def U_p(theta: Any) -> Any:
    """Positive electrode OCP of the paper set [V] vs Li/Li+."""
    return paper_functions().U_p(theta, _T_PAPER)


def U_n(theta: Any) -> Any:
    """Negative electrode (graphite) OCP of the paper set [V] vs Li/Li+."""
    return paper_functions().U_n(theta, _T_PAPER)


def ocv(theta_p: Any, theta_n: Any) -> Any:
    """Open-circuit voltage ``U_p(theta_p) - U_n(theta_n)`` of the paper set [V]."""
    return U_p(theta_p) - U_n(theta_n)


__all__ = [
    "U_n",
    "U_p",
    "electrolyte_conductivity",
    "electrolyte_diffusivity",
    "ocv",
    "thermodynamic_factor",
]
