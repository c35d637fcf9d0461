"""Independent reference: the paper's Table AII functions as hand-written Python.

This is the former ``lionmpc.models.p2d.properties`` (before the functions became part
of the parameter set), kept verbatim as the reference that the shipped ``paper`` set's
expressions must reproduce bit for bit.

Material properties of the P2D cell (paper Table AII), CasADi- and NumPy-compatible.

Every function accepts a Python float, a NumPy array or a CasADi ``SX``/``MX``/``DM``
expression and returns the same kind. Concentrations ``c`` are in mol/m^3,
temperatures ``T`` in K, stoichiometries ``theta`` are dimensionless.

The electrolyte fits are the Valoen-Reimers (2005) fits for LiPF6 in carbonate as
printed in the paper (constants ``0.000221 c`` in ``D`` and ``(2.5236 - 0.0052 T)`` in
the thermodynamic factor, see SPEC section 3).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


def _is_casadi(*args: Any) -> bool:
    return any(isinstance(a, _CASADI_TYPES) for a in args)


def _exp(v: Any) -> Any:
    return ca.exp(v) if _is_casadi(v) else np.exp(v)


def _sqrt(v: Any) -> Any:
    return ca.sqrt(v) if _is_casadi(v) else np.sqrt(v)


def _atan(v: Any) -> Any:
    return ca.atan(v) if _is_casadi(v) else np.arctan(v)


def electrolyte_diffusivity(c: Any, T: Any) -> Any:
    """Salt diffusivity ``D(c, T)`` [m^2/s] (Valoen-Reimers, paper Table AII).

    ``D = 1e-4 * 10^(-4.43 - 54 / (T - 229 - 0.005 c) - 0.000221 c)``.
    """
    expo = -4.43 - 54.0 / (T - 229.0 - 0.005 * c) - 0.000221 * c
    return 1e-4 * _exp(np.log(10.0) * expo)


def electrolyte_conductivity(c: Any, T: Any) -> Any:
    """Ionic conductivity ``kappa(c, T)`` [S/m] (Valoen-Reimers, paper Table AII).

    ``kappa = 1e-4 c (-10.5 + 0.0740 T - 6.96e-5 T^2 + 1e-3 c (0.668 - 0.0178 T
    + 2.8e-5 T^2) + 1e-6 c^2 (0.494 - 8.86e-4 T))^2``.
    """
    poly = (
        -10.5 + 0.0740 * T - 6.96e-5 * T**2
        + 1e-3 * c * (0.668 - 0.0178 * T + 2.8e-5 * T**2)
        + 1e-6 * c**2 * (0.494 - 8.86e-4 * T)
    )
    return 1e-4 * c * poly**2


def thermodynamic_factor(c: Any, T: Any) -> Any:
    """The product ``(1 - t+)(1 + dln f/dln c)`` [-] (paper Table AII, its constants).

    ``0.601 - 7.5894e-3 c^0.5 + 3.1053e-5 (2.5236 - 0.0052 T) c^1.5``.
    """
    sc = _sqrt(c)
    return 0.601 - 7.5894e-3 * sc + 3.1053e-5 * (2.5236 - 0.0052 * T) * c * sc


def U_p(theta: Any) -> Any:
    """Open-circuit potential of the positive electrode [V] vs Li/Li+ (paper Table AII).

    ``U_p = -10.72 th^4 + 23.88 th^3 - 16.77 th^2 + 2.595 th + 4.563``.
    """
    th = theta
    return -10.72 * th**4 + 23.88 * th**3 - 16.77 * th**2 + 2.595 * th + 4.563


def U_n(theta: Any) -> Any:
    """Open-circuit potential of the negative electrode (graphite) [V] vs Li/Li+.

    ``U_n = 0.1493 + 0.8493 exp(-61.79 th) + 0.3824 exp(-665.8 th)
    - exp(39.42 th - 41.92) - 0.03131 atan(25.59 th - 4.099)
    - 0.009434 atan(32.49 th - 15.74)`` (paper Table AII).
    """
    th = theta
    return (
        0.1493 + 0.8493 * _exp(-61.79 * th) + 0.3824 * _exp(-665.8 * th)
        - _exp(39.42 * th - 41.92)
        - 0.03131 * _atan(25.59 * th - 4.099)
        - 0.009434 * _atan(32.49 * th - 15.74)
    )


def ocv(theta_p: Any, theta_n: Any) -> Any:
    """Open-circuit voltage ``U_p(theta_p) - U_n(theta_n)`` [V]."""
    return U_p(theta_p) - U_n(theta_n)


__all__ = [
    "U_n",
    "U_p",
    "electrolyte_conductivity",
    "electrolyte_diffusivity",
    "ocv",
    "thermodynamic_factor",
]
