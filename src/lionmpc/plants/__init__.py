"""Plants of a closed loop: the interface (:mod:`lionmpc.plants.base`) and PyBaMM's DFN
as a plant (:mod:`lionmpc.plants.pybamm`, needs the ``lionmpc[pybamm]`` extra; imported
only when used)."""

from lionmpc.plants.base import Plant, PlantModel

__all__ = ["Plant", "PlantModel"]
