"""Full state feedback from a PyBaMM plant to a lionmpc P2D controller model.

:class:`PyBaMMStateMap` is the estimator callable ``(x_plant, z_plant) -> (x_hat,
z_hat)`` of :func:`~lionmpc.control.run_closed_loop` when the plant is a
:class:`~lionmpc.plants.pybamm.PyBaMMPlant` and the controller a
:class:`~lionmpc.models.p2d.P2DCell` model of the same cell:

1. PyBaMM's state becomes profiles on its finite-volume centres
   (:meth:`PyBaMMPlant.profiles`): electrolyte ``c_e(x)``, particle ``c_s(x, r)`` per
   electrode, electrolyte potential, and the current the state carries.
2. Each is interpolated onto the lionmpc cell's collocation nodes, region by region in
   the normalised coordinate of the region (PyBaMM's x runs from the negative collector,
   lionmpc's from the positive one: ``s_pybamm = 1 - xi``): ``c_e`` at the interior
   electrolyte nodes, ``c_s`` at the interior electrode nodes and the interior radial
   nodes ``r / Rp``. Interpolation [decision]: cubic splines (``scipy``
   ``CubicSpline``, not-a-knot, extrapolating beyond the outermost centres, which lie
   half a volume from the region ends), first along x per radial column, then along r;
   on the default plant mesh this is far below the model error.
3. The algebraic state is made consistent with the differential one under the current
   of the plant state (``P2DCell.dae.consistent_algebraic``), from a guess whose
   electrolyte potential and cell voltage are PyBaMM's.

The map is a pure function of the plant state, so a run with it is resumable.
The two models must describe the same cell (thicknesses, radii and maximum
concentrations are taken from the lionmpc set; SOC follows from the lionmpc set's
window): the map does not check physical agreement beyond the sizes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from lionmpc.models.p2d import P2DCell
from lionmpc.plants.pybamm import PyBaMMPlant


def _spline(s_from: np.ndarray, values: np.ndarray, s_to: np.ndarray) -> np.ndarray:
    """Cubic not-a-knot spline through (s_from, values) along axis 0, at s_to."""
    order = np.argsort(s_from)
    return CubicSpline(s_from[order], values[order], axis=0, extrapolate=True)(s_to)


class PyBaMMStateMap:
    """Callable ``(x_plant, z_plant) -> (x_model, z_model)`` from a
    :class:`PyBaMMPlant` to a lionmpc P2D model (``solid="full"``).

    Args:
        plant: the PyBaMM plant whose state is measured.
        model: the controller's cell (any collocation points, ``solid="full"``).
    """

    def __init__(self, plant: PyBaMMPlant, model: P2DCell) -> None:
        if not isinstance(plant, PyBaMMPlant):
            raise TypeError(f"plant must be a PyBaMMPlant, got {type(plant).__name__}")
        if not isinstance(model, P2DCell):
            raise TypeError(f"model must be a P2DCell, got {type(model).__name__}")
        if model.radial is None:
            raise ValueError("model must resolve the particles radially (solid='full'); "
                             "got solid='fast'")
        self.plant, self.model = plant, model
        nodes = plant.mesh_nodes()
        e = nodes["edges"]  # x of the negative collector, n/s, s/p, positive collector
        self._s_from = {"n": (nodes["x_n"] - e[0]) / (e[1] - e[0]),
                        "s": (nodes["x_s"] - e[1]) / (e[2] - e[1]),
                        "p": (nodes["x_p"] - e[2]) / (e[3] - e[2])}
        self._r_from = {r: nodes[f"r_{r}"] / nodes[f"R_{r}"] for r in ("n", "p")}
        self._n = {r: nodes[f"x_{r}"].size for r in ("n", "s", "p")}
        g = model.grids
        # lionmpc's region coordinate xi (from its positive-collector side) -> PyBaMM's
        self._s_to = {r: 1.0 - g[r].xi for r in ("p", "s", "n")}
        self._r_to = model.radial.r[:-1]  # interior radial nodes, r / Rp

    def profiles_on_model(self, x: Any, z: Any) -> dict[str, Any]:
        """The plant profiles interpolated onto the model's nodes: ``"c"`` per region
        (all nodes of the region, boundaries included) [mol/m^3], ``"cs"`` per electrode
        (interior electrode nodes x interior radial nodes) [mol/m^3], ``"phi_e"`` per
        region [V], ``"I_app"`` [A/m^2]."""
        prof = self.plant.profiles(x, z)
        n = self._n
        split = {"n": slice(0, n["n"]), "s": slice(n["n"], n["n"] + n["s"]),
                 "p": slice(n["n"] + n["s"], None)}
        c = {r: _spline(self._s_from[r], prof["c_e"][split[r]], self._s_to[r])
             for r in ("p", "s", "n")}
        phi = {r: _spline(self._s_from[r], prof["phi_e"][split[r]], self._s_to[r])
               for r in ("p", "s", "n")}
        cs = {}
        for r in ("p", "n"):
            along_x = _spline(self._s_from[r], prof[f"c_s_{r}"], self._s_to[r][1:-1])
            cs[r] = _spline(self._r_from[r], along_x.T, self._r_to).T  # (x nodes, r nodes)
        return {"c": c, "cs": cs, "phi_e": phi, "I_app": prof["I_app"]}

    def __call__(self, x: Any, z: Any) -> tuple[np.ndarray, np.ndarray]:
        cell, par = self.model, self.model.params
        lay = cell.layout
        xs, zs = lay.x_slices(), lay.z_slices()
        on = self.profiles_on_model(x, z)
        x_hat = np.empty(lay.nx)
        for r in ("p", "s", "n"):
            x_hat[xs[f"c_{r}"]] = on["c"][r][1:-1] / par.c0
        for r in ("p", "n"):
            theta = on["cs"][r] / getattr(par, f"cs_max_{r}")
            x_hat[xs[f"sol_{r}"]] = theta.ravel()  # particle by particle, inner r first
        # guess: a rest state at the mean stoichiometries, PyBaMM's potentials on top
        th = {r: float(np.mean(x_hat[xs[f"sol_{r}"]])) for r in ("p", "n")}
        _, z_guess = cell.rest_state(np.clip(th["p"], 1e-6, 1 - 1e-6),
                                     np.clip(th["n"], 1e-6, 1 - 1e-6))
        cb = [on["c"]["p"][0], on["c"]["p"][-1], on["c"]["s"][-1], on["c"]["n"][-1]]
        z_guess[zs["c_bnd"]] = np.asarray(cb) / par.c0
        z_guess[zs["phi2"]] = np.concatenate([on["phi_e"]["p"], on["phi_e"]["s"][1:],
                                              on["phi_e"]["n"][1:]])
        u = np.array([on["I_app"]])
        y_plant = self.plant.model.evaluate_outputs(x, z, u)
        z_guess[zs["phi1_p"].start] = y_plant["V"]
        z_hat = cell.dae.consistent_algebraic(x_hat, u, z_guess)
        return x_hat, z_hat
