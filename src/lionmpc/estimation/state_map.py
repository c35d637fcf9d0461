"""Map a full-order P2D plant state onto a reduced-order controller model.

The plant resolves the particles radially (``solid="full"``, many radial points); a
controller may use fewer radial collocation points, or the fast two-parameter solid
model (``solid="fast"``: volume-averaged stoichiometry and volume-averaged flux per
particle), to keep each NMPC step in milliseconds. With the same through-plane
discretization the electrolyte states and all algebraic states coincide; per
particle the map is:

*radial collocation -> radial collocation* (any ``n_r``): the plant's radial
polynomial in ``u = (r/Rp)^2`` (through its interior nodes and the surface value) is
evaluated at the model's interior nodes;

*radial collocation -> fast model*:

    theta_avg = volume average of the radial profile          (exact quadrature)
    q_avg     = (35/8) (theta_surf - theta_avg) + Rp j / (8 Ds cs_max)   [scaled]

The second line inverts the two-parameter surface relation
``theta_surf = theta_avg + (8/35) q_avg - Rp j / (35 Ds cs_max)``, so the reduced model
starts from the plant's *surface* stoichiometry (which sets voltage and plating
overpotential) and its lithium inventory. ``Ds`` is the controller model's own.

The algebraic states are shared, except the surface stoichiometries that a cell with a
particle diffusivity factor carries as unknowns (last in ``z``): the model gets the
plant's surface stoichiometries there (a model without them drops them).
"""

from __future__ import annotations

import numpy as np

from lionmpc.models.p2d import P2DCell
from lionmpc.models.p2d.discretization import lagrange_interpolation_matrix


class P2DStateMap:
    """Callable ``(x_plant, z) -> (x_model, z)`` between two P2D discretizations.

    Args:
        plant: the cell whose state is measured.
        model: the controller's cell: same ``n_p, n_s, n_n``; ``solid="fast"``, or
            ``solid="full"`` with any ``n_r`` (then the plant must be ``"full"`` too).
    """

    def __init__(self, plant: P2DCell, model: P2DCell) -> None:
        dp, dm = plant.discretization, model.discretization
        if (dp.n_p, dp.n_s, dp.n_n) != (dm.n_p, dm.n_s, dm.n_n):
            raise ValueError("plant and model need the same through-plane points (n_p, n_s, "
                             f"n_n): got {(dp.n_p, dp.n_s, dp.n_n)} and "
                             f"{(dm.n_p, dm.n_s, dm.n_n)}")
        if dp.solid == "fast" and dm.solid != "fast":
            raise ValueError("a plant with solid='fast' can only feed a model with "
                             "solid='fast'")
        self.plant, self.model = plant, model
        self._identity = (dp.solid == dm.solid and (dp.solid == "fast" or dp.n_r == dm.n_r)
                          and plant.layout == model.layout)
        # radial collocation -> radial collocation: the plant's interior nodes and
        # surface to the model's interior nodes, one fixed matrix for every particle
        self._radial = (lagrange_interpolation_matrix(plant.radial.u, model.radial.u[:-1])
                        if model.radial is not None and not self._identity else None)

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
            if model.radial is None:
                j = prof["j"][sl]
                q = 35.0 / 8.0 * (th_surf - th_avg) + Rp * j / (8.0 * Ds * cs_max)
                block = np.empty(2 * th_avg.size)
                block[0::2], block[1::2] = th_avg, q
            else:
                m_p = plant.radial.m
                th = np.asarray(x)[xs_p[f"sol_{r}"]].reshape(-1, m_p)  # row: one particle
                block = (np.column_stack([th, th_surf]) @ self._radial.T).ravel()
            x_new[xs_m[f"sol_{r}"]] = block
        return x_new, self._map_z(prof, np.asarray(z))

    def _map_z(self, prof: dict[str, np.ndarray], z: np.ndarray) -> np.ndarray:
        """The model's ``z``: the shared part of the plant's, then the model's surface
        stoichiometry unknowns (if any) from the plant's surface profile."""
        lay_m = self.model.layout
        zs_m = lay_m.z_slices()
        z = np.ravel(z)
        z_new = np.empty(lay_m.nz)
        shared = zs_m["ths_p"].start  # the surface unknowns come last
        z_new[:shared] = z[:shared]
        n_p = lay_m.np_
        par = self.model.params
        for r, sl in (("p", slice(0, n_p)), ("n", slice(n_p, None))):
            if zs_m[f"ths_{r}"].stop > zs_m[f"ths_{r}"].start:
                z_new[zs_m[f"ths_{r}"]] = prof["cs_surf"][sl] / getattr(par, f"cs_max_{r}")
        return z_new
