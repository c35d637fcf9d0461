"""lionmpc: real-time nonlinear model predictive control of lithium-ion batteries.

Sign convention: a positive applied current density ``I_app`` [A/m^2] *charges*
the cell (the paper's convention; PyBaMM's is the opposite).
"""

from lionmpc.models.dae import DAEModel
from lionmpc.models.simulator import IntegratorOptions, Simulator

__all__ = ["DAEModel", "IntegratorOptions", "Simulator"]
__version__ = "0.1.0"
