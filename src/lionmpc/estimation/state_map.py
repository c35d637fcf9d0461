"""Map a full-order P2D plant state onto a reduced-order controller model.

The plant resolves the particles radially (``solid="full"``); a controller may use
the fast two-parameter solid model (``solid="fast"``: volume-averaged stoichiometry
and volume-averaged flux per particle) to keep each NMPC step in milliseconds. With
the same through-plane discretization the electrolyte states and all algebraic
states coincide; per particle the map is

    theta_avg = volume average of the radial profile          (exact quadrature)
    q_avg     = (35/8) (theta_surf - theta_avg) + Rp j / (8 Ds cs_max)   [scaled]

The second line inverts the two-parameter surface relation
``theta_surf = theta_avg + (8/35) q_avg - Rp j / (35 Ds cs_max)``, so the reduced model
starts from the plant's *surface* stoichiometry (which sets voltage and plating
overpotential) and its lithium inventory. ``Ds`` is the controller model's own.
"""

from __future__ import annotations

import numpy as np

from lionmpc.models.p2d import P2DCell


class FullToFastStateMap:
    """Callable ``(x_full, z) -> (x_fast, z)`` between two P2D cells.

    Args:
        plant: the cell whose state is measured (any solid model).
        model: the controller's cell, ``solid="fast"``, same ``n_p, n_s, n_n``.
    """

    def __init__(self, plant: P2DCell, model: P2DCell) -> None:
        dp, dm = plant.discretization, model.discretization
        if (dp.n_p, dp.n_s, dp.n_n) != (dm.n_p, dm.n_s, dm.n_n):
            raise ValueError("plant and model need the same through-plane points (n_p, n_s, "
                             f"n_n): got {(dp.n_p, dp.n_s, dp.n_n)} and "
                             f"{(dm.n_p, dm.n_s, dm.n_n)}")
        if dm.solid != "fast":
            raise ValueError(f"the model must use solid='fast', got {dm.solid!r}")
        self.plant, self.model = plant, model
        self._identity = dp.solid == "fast"

    def __call__(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._identity:
            return np.asarray(x), np.asarray(z)
        plant, model = self.plant, self.model
        xs_p, xs_m = plant.layout.x_slices(), model.layout.x_slices()
        prof = plant.profiles(x, z)
        x_new = np.zeros(model.dae.nx)
        for key in ("c_p", "c_s", "c_n"):
            x_new[xs_m[key]] = np.asarray(x)[xs_p[key]]
        n_p = plant.layout.np_
        par = model.params
        for r, sl in (("p", slice(0, n_p)), ("n", slice(n_p, None))):
            cs_max = getattr(par, f"cs_max_{r}")
            Ds, Rp = getattr(par, f"Ds_{r}"), getattr(par, f"Rp_{r}")
            th_avg = prof["cs_avg"][sl] / cs_max
            th_surf = prof["cs_surf"][sl] / cs_max
            j = prof["j"][sl]
            q = 35.0 / 8.0 * (th_surf - th_avg) + Rp * j / (8.0 * Ds * cs_max)
            block = np.empty(2 * th_avg.size)
            block[0::2], block[1::2] = th_avg, q
            x_new[xs_m[f"sol_{r}"]] = block
        return x_new, np.asarray(z)
