"""Isothermal pseudo-two-dimensional (P2D, Doyle-Fuller-Newman) lithium-ion cell.

Stages, each usable alone:

* :class:`P2DParameters` -- a cell's numbers (SI units, validated) and its functions
  (OCPs, electrolyte properties: :attr:`P2DParameters.functions`), by default the
  paper's Table AIII / AII; :meth:`P2DParameters.table_aiv_model` gives the controller
  model of Table AIV. Any cell loads from a file: :func:`lionmpc.params.load_p2d`.
* :mod:`~lionmpc.models.p2d.properties` -- the paper set's functions as module
  functions, for callers outside the model (the model reads the parameter set).
* :class:`P2DDiscretization` -- orthogonal collocation per region (``n_p``, ``n_s``,
  ``n_n`` interior points) and the solid-diffusion model (``"full"`` radial
  collocation, the default, or the ``"fast"`` two-parameter polynomial approximation).
* :class:`P2DCell` -- builds the :class:`~lionmpc.models.dae.DAEModel` (current
  controlled, ``u = [I_app]``; and a voltage-controlled variant), consistent rest
  states and spatial profiles.
* :func:`simulate_cc`, :func:`simulate_cv`, :func:`simulate_cccv`,
  :func:`simulate_profile` -- operation with cut-off events, returning a
  :class:`P2DSolution`.

Sign convention: ``I_app > 0`` [A/m^2] **charges** the cell (the paper's
convention; PyBaMM's is the opposite).
"""

from lionmpc.models.p2d.discretization import P2DDiscretization
from lionmpc.models.p2d.model import P2DCell
from lionmpc.models.p2d.parameters import P2DParameters
from lionmpc.models.p2d.simulate import (
    P2DSolution,
    simulate_cc,
    simulate_cccv,
    simulate_cv,
    simulate_profile,
)

__all__ = [
    "P2DCell",
    "P2DDiscretization",
    "P2DParameters",
    "P2DSolution",
    "simulate_cc",
    "simulate_cccv",
    "simulate_cv",
    "simulate_profile",
]
