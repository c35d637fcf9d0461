"""P2D cells with some parameters symbolic: multiplicative factors as extra states.

For joint state and parameter estimation, :func:`p2d_parameter_factor_model` builds the
current-controlled P2D DAE of a :class:`~lionmpc.models.p2d.P2DCell` with chosen
parameters multiplied by factors ``exp(phi_i)`` and appends the log factors ``phi`` to
the differential states with zero dynamics (``dphi/dt = 0``)::

    x_aug = [x; phi],   Ds_p -> Ds_p exp(phi_1),   k_p -> k_p exp(phi_2), ...

The log scale keeps a factor positive whatever an estimator does to ``phi`` and makes
a random walk on ``phi`` a *relative* one (a step of 0.01 is 1 % of the parameter).
With ``phi = 0`` the equations are the cell's own (same graph, the factor 1.0 folded
in), so outputs agree with :attr:`P2DCell.dae` to round-off.

Exposable parameters (:data:`EXPOSABLE`) are those the equations use only directly,
never through a derived property: the particle diffusivities and reaction rate
constants (Table AIV's model-plant mismatch changes ``Ds_p`` and ``k_p``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.models.dae import DAEModel
from lionmpc.models.p2d.model import P2DCell

#: Field names of :class:`~lionmpc.models.p2d.P2DParameters` that may become factors.
EXPOSABLE: tuple[str, ...] = ("Ds_p", "Ds_n", "k_p", "k_n")


class _ScaledParameters:
    """``params`` with some fields multiplied by CasADi expressions (read-only view)."""

    def __init__(self, params: Any, factors: dict[str, ca.SX]) -> None:
        self._params = params
        self._factors = factors

    def __getattr__(self, name: str) -> Any:
        value = getattr(self._params, name)
        if name in self._factors:
            return value * self._factors[name]
        return value


def parameter_label(params: Any, name: str) -> str:
    """PyBaMM-style name with units of a parameter field, e.g. ``"Ds_p"`` ->
    ``"Positive particle diffusivity [m2.s-1]"``."""
    from lionmpc.params.schema import P2D_NUMBERS

    label, unit = P2D_NUMBERS[name]
    return f"{label} [{unit}]"


@dataclass(frozen=True, eq=False)
class ParameterFactorModel:
    """A P2D DAE with log parameter factors as extra differential states.

    Attributes:
        dae: the augmented DAE, ``x = [x_cell; phi]`` (``phi`` the log factors, zero
            dynamics), the cell's ``z``, ``u`` and outputs.
        names: the parameter field names, in the order of ``phi``.
        labels: their names with units (:func:`parameter_label`).
        nominal: the cell's values of the parameters (physical units).
        nx_cell: number of the cell's own differential states.
    """

    dae: DAEModel
    names: tuple[str, ...]
    labels: tuple[str, ...]
    nominal: np.ndarray
    nx_cell: int

    def values(self, phi: Any) -> np.ndarray:
        """Parameter values [physical units] of log factors ``phi``."""
        return self.nominal * np.exp(np.ravel(np.asarray(phi, dtype=float)))


def p2d_parameter_factor_model(cell: P2DCell, names: Sequence[str]) -> ParameterFactorModel:
    """The current-controlled DAE of ``cell`` with the parameters ``names`` (from
    :data:`EXPOSABLE`, no repeats, at least one) as log factors appended to ``x``."""
    if not isinstance(cell, P2DCell):
        raise TypeError(f"cell must be a P2DCell, got {type(cell).__name__}")
    names = tuple(names)
    bad = [n for n in names if n not in EXPOSABLE]
    if not names or bad or len(set(names)) != len(names):
        raise ValueError(f"names must be distinct parameters among {', '.join(EXPOSABLE)} "
                         f"(at least one), got {names!r}")
    base = cell.dae
    nf = len(names)

    def scaled(phi: ca.SX) -> _ScaledParameters:
        return _ScaledParameters(cell.params, {n: ca.exp(phi[i]) for i, n in enumerate(names)})

    dae = cell._build(voltage_controlled=False, params=scaled, n_factors=nf)
    aug = replace(dae, x_names=[*base.x_names, *(f"ln({n}/{n}_model)" for n in names)],
                  name=f"{cell.name}_factors")
    return ParameterFactorModel(
        dae=aug, names=names, labels=tuple(parameter_label(cell.params, n) for n in names),
        nominal=np.array([float(getattr(cell.params, n)) for n in names]),
        nx_cell=base.nx)
