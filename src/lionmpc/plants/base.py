"""The plant interface of :func:`~lionmpc.control.run_closed_loop`: :class:`Plant`.

A plant is the "real cell" of a closed loop: a model separate from the controller's,
advanced one sampling interval at a time with the input held constant. Two plants
satisfy the interface:

* :class:`~lionmpc.models.simulator.Simulator`: any lionmpc :class:`DAEModel`
  integrated with CasADi/IDAS;
* :class:`~lionmpc.plants.pybamm.PyBaMMPlant`: PyBaMM's DFN, an independent
  finite-volume discretization stepped by PyBaMM's IDAKLU solver.

The interface is what the loop uses and nothing more [decision]: a structural
:class:`typing.Protocol` (no base class to inherit), so an existing ``Simulator``
needs no change. The plant state is a pair of plain float vectors ``(x, z)``
(differential, algebraic) that the loop stores with every step and, with
``record=DIR``, checkpoints to disk; a resumed run continues from those vectors. So
``step_dense`` must be a pure function of ``(x, z, u)`` (no hidden state between
calls) for a run to be resumable; a plant whose state cannot be checkpointed says so
in ``not_resumable`` (a non-empty reason), and the loop then refuses ``resume=True``
with that reason before any computation.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class PlantModel(Protocol):
    """The plant's model as the loop sees it (a :class:`DAEModel` satisfies it).

    Attributes:
        name: model name (part of a run's set-up summary).
        nx, nz, nu: sizes of the differential state, algebraic state and input.
        u_names: input names (e.g. ``["I_app"]``).
        output_names: names of the plant outputs, in the order of ``output_function``
            (a controller's ``y_meas`` is in this order: it must match the controller
            model's outputs up to the bounded ones).
        output_labels: display name with units per output (``"Cell voltage [V]"``).
    """

    name: str
    nx: int
    nz: int
    nu: int
    u_names: Any
    output_names: Any
    output_labels: Any

    def output_index(self, output: str) -> int:
        """Position of ``output`` in ``output_names`` (KeyError naming the known ones)."""

    def output_function(self, x: Any, z: Any, u: Any) -> Any:
        """Outputs ``y = h(x, z, u)`` (a column, ``output_names`` order)."""

    def consistent_algebraic(self, x: Any, u: Any, z_guess: Any) -> np.ndarray:
        """The algebraic state consistent with ``x`` under input ``u`` (raises on
        failure)."""


@runtime_checkable
class Plant(Protocol):
    """What :func:`~lionmpc.control.run_closed_loop` needs of a plant.

    Attributes:
        model: the :class:`PlantModel` (sizes, outputs, consistent initialization).
        dt: sampling interval [s] (must equal the controller's).
        substeps: dense output points per interval.
        t_sub: the dense output times [s after the interval start], ``substeps``
            values in ``(0, dt]``, the last one ``dt``.
        options: the plant's numerical settings (a dataclass; part of a run's set-up
            summary, compared on resume).
    """

    model: PlantModel
    dt: float
    substeps: int
    t_sub: np.ndarray
    options: Any

    def step_dense(self, x: Any, z: Any, u: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance one interval from ``(x, z)`` under the constant input ``u``.

        Returns ``(X, Z, z_start)``: states at ``t_sub``, shapes (substeps, nx) and
        (substeps, nz), and the algebraic state made consistent with ``u`` at the
        interval start. Raises (any exception) when the step fails; the loop records
        it as "plant failed" and keeps the completed steps.
        """


def plant_not_resumable(plant: Any) -> str:
    """Why a run on ``plant`` cannot be resumed ("" when it can): the plant's own
    ``not_resumable`` reason, if it declares one."""
    reason = getattr(plant, "not_resumable", "")
    return str(reason) if reason else ""
