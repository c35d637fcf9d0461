"""PyBaMM's DFN as the plant of a lionmpc closed loop: :class:`PyBaMMPlant`.

A controller designed on lionmpc's collocation P2D model is tested against an
independent, finer model: PyBaMM's Doyle-Fuller-Newman model (finite volumes in x and
r), built from a ``pybamm.ParameterValues`` and stepped by PyBaMM's IDAKLU solver by one
sampling interval per call with the applied current held constant. PyBaMM is imported
only when a plant is built (``pip install 'lionmpc[pybamm]'``).

Decisions:

* **Model**: ``pybamm.lithium_ion.DFN(options={"thermal": "isothermal"})`` unless a
  model is given (e.g. one built with other constants). Its termination events
  (PyBaMM's voltage cut-offs) are removed from a copy: the plant is the cell, a voltage
  limit is the controller's job, and the loop records how far the plant goes (a study
  measures the maximum voltage the plant reaches). A failed PyBaMM step is a
  :class:`~lionmpc.models.simulator.SimulationError` (the loop records "plant failed").
* **Current**: ``"Current function [A]"`` is an input parameter, set every step to
  ``-I_app * area``: PyBaMM's positive current discharges, lionmpc's charges; PyBaMM's
  current is the whole cell's [A], ours a density per electrode area [A/m^2], with
  ``area = "Electrode height [m]" * "Electrode width [m]" * "Number of electrodes
  connected in parallel to make a cell"`` [m^2].
* **State**: the plant state is PyBaMM's own state vector ``y``, split as the loop
  wants it into ``x = y[:len_rhs]`` (differential: particle and electrolyte
  concentrations, discharge and throughput capacity) and ``z = y[len_rhs:]``
  (potentials). Each step starts from the given ``(x, z)`` (a one-point
  ``pybamm.Solution`` passed to ``solver.step``), so a step is a pure function of
  ``(x, z, u)``: the loop's checkpoints hold everything and a recorded run resumes to
  the same end state.
* **Time**: every step is solved on ``[0, dt]`` (the DFN is autonomous; the input is
  the only time dependence), output at ``substeps`` evenly spaced times (IDAKLU's
  ``t_interp``, so only those columns are returned).
* **Outputs** are lionmpc's P2D outputs, same names, order and units
  (:data:`lionmpc.models.p2d.model.OUTPUT_LABELS`), from PyBaMM's variables (see
  :data:`OUTPUT_SOURCES`); ``SOC`` from PyBaMM's ``"Average negative particle
  stoichiometry"`` over the window ``soc_window`` (the negative stoichiometry at 0 %
  and 100 %, from the lionmpc set of the same cell, so a SOC setpoint means the same
  in the plant and the controller). ``eta_plating`` is PyBaMM's ``"Negative electrode
  surface potential difference at separator interface [V]"``.
* **Mesh** (:data:`DEFAULT_VAR_PTS`): 30 / 15 / 30 finite volumes through the
  negative electrode / separator / positive electrode, 30 radial volumes per particle
  clustered toward the surface (``Exponential1DSubMesh``, stretch 2), IDAKLU rtol =
  atol = 1e-8. Measured on Chen2020, a 2C charge from SOC 0 % for 300 s, against a
  mesh twice as fine in every direction (60 / 30 / 60, 60 radial): voltage 0.77 mV max
  (in the stiff first 30 s; 0.42 mV after), plating overpotential 0.20 mV max (0.10 mV
  after 30 s); one 30 s step with 3 dense points 0.37 s against 0.87 s (loaded 2-core
  machine). That is below the controller model's own error on this cell (1.4 mV in V,
  0.75 mV in eta_plating after a 2C pulse, ``tests/plants/test_pybamm_state_map.py``);
  a finer plant is ``PyBaMMPlantOptions(var_pts=...)``.
* **Model**: the outputs and the state map read DFN variables (particle
  concentrations in x and r, electrolyte concentration and potential); the plant is
  built and tested for PyBaMM's DFN only (other models: untested).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.models.dae import ConsistencyError
from lionmpc.models.p2d.model import OUTPUT_LABELS
from lionmpc.models.simulator import TOLERANCE_RANGE, SimulationError, check_sampling

#: the PyBaMM input parameter set every step [A]
CURRENT_INPUT = "Current function [A]"
#: PyBaMM parameters whose product is the electrode area [m^2]
AREA_KEYS = ("Electrode height [m]", "Electrode width [m]",
             "Number of electrodes connected in parallel to make a cell")

#: default mesh (PyBaMM ``var_pts``): converged (module docstring)
DEFAULT_VAR_PTS: tuple[tuple[str, int], ...] = (
    ("x_n", 30), ("x_s", 15), ("x_p", 30), ("r_n", 30), ("r_p", 30))

#: which PyBaMM variables each lionmpc output comes from
OUTPUT_SOURCES: dict[str, str] = {
    "V": "Voltage [V]",
    "SOC": "Average negative particle stoichiometry (over soc_window)",
    "eta_plating": "Negative electrode surface potential difference at separator "
                   "interface [V]",
    "I_app": "-Current [A] / area",
    "theta_p_surf": "X-averaged positive particle surface stoichiometry",
    "theta_n_surf": "X-averaged negative particle surface stoichiometry",
    "theta_surf_min": "min of Minimum negative/positive particle surface stoichiometry",
    "theta_surf_max": "max of Maximum negative/positive particle surface stoichiometry",
    "c_min": "min of Electrolyte concentration [mol.m-3] (cell centres)",
    "n_Li_solid": "Total lithium in particles [mol] / area",
    "n_salt": "Total lithium in electrolyte [mol] / area",
}


def import_pybamm() -> Any:
    """``import pybamm``, or an ImportError naming the ``lionmpc[pybamm]`` extra."""
    try:
        import pybamm
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("PyBaMM is not installed: the PyBaMM plant needs the optional "
                          "extra, pip install 'lionmpc[pybamm]'") from err
    return pybamm


@dataclass(frozen=True)
class PyBaMMPlantOptions:
    """Numerical settings of :class:`PyBaMMPlant`.

    Attributes:
        var_pts: PyBaMM mesh points per domain (``x_n, x_s, x_p, r_n, r_p``, each an
            integer in [3, 500]); missing ones keep PyBaMM's defaults.
        radial_stretch: clustering of the radial mesh toward the particle surface
            (``Exponential1DSubMesh`` stretch, in (0, 10]); None: uniform.
        rtol, atol: IDAKLU tolerances, in [1e-14, 0.1].
        algebraic_tol: residual (infinity norm, PyBaMM's units) below which a
            consistent initialization is accepted, in [1e-14, 1e-2].
    """

    var_pts: tuple[tuple[str, int], ...] = DEFAULT_VAR_PTS
    radial_stretch: float | None = 2.0
    rtol: float = 1e-8
    atol: float = 1e-8
    algebraic_tol: float = 1e-8

    def __post_init__(self) -> None:
        pts = self.var_pts.items() if isinstance(self.var_pts, Mapping) else self.var_pts
        try:
            pairs = tuple((str(k), v) for k, v in pts)
        except (TypeError, ValueError):
            raise ValueError(f"PyBaMMPlantOptions.var_pts must be (name, points) pairs, "
                             f"got {self.var_pts!r}") from None
        for k, v in pairs:
            if k not in ("x_n", "x_s", "x_p", "r_n", "r_p"):
                raise ValueError(f"PyBaMMPlantOptions.var_pts: unknown domain {k!r} "
                                 "(allowed: x_n, x_s, x_p, r_n, r_p)")
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not 3 <= v <= 500:
                raise ValueError(f"PyBaMMPlantOptions.var_pts[{k!r}] must be an integer in "
                                 f"[3, 500], got {v!r}")
        object.__setattr__(self, "var_pts", tuple((k, int(v)) for k, v in pairs))
        s = self.radial_stretch
        if s is not None and (isinstance(s, bool) or not isinstance(s, numbers.Real)
                              or not (0 < s <= 10)):
            raise ValueError(f"PyBaMMPlantOptions.radial_stretch must be None or in (0, 10],"
                             f" got {s!r}")
        for name, hi in (("rtol", TOLERANCE_RANGE[1]), ("atol", TOLERANCE_RANGE[1]),
                         ("algebraic_tol", 1e-2)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (
                    TOLERANCE_RANGE[0] <= v <= hi):
                raise ValueError(f"PyBaMMPlantOptions.{name} must be in "
                                 f"[{TOLERANCE_RANGE[0]:g}, {hi:g}], got {v!r}")


class PyBaMMPlantModel:
    """The :class:`~lionmpc.plants.base.PlantModel` of a :class:`PyBaMMPlant`: sizes,
    outputs ``h(x, z, u)`` and consistent initialization on PyBaMM's discretized DFN
    (CasADi functions of PyBaMM's own expression tree)."""

    def __init__(self, name: str, nx: int, nz: int, outputs: ca.Function,
                 rootfinder: ca.Function, residual: ca.Function, tol: float) -> None:
        self.name = name
        self.nx, self.nz, self.nu = int(nx), int(nz), 1
        self.u_names = ["I_app"]
        self.output_names = tuple(OUTPUT_LABELS)
        self.output_labels = dict(OUTPUT_LABELS)
        self.output_function = outputs
        self._rootfinder, self._residual, self._tol = rootfinder, residual, float(tol)

    def output_index(self, output: str) -> int:
        """Position of ``output`` (KeyError naming the known outputs)."""
        try:
            return self.output_names.index(output)
        except ValueError:
            raise KeyError(f"unknown output {output!r}; known: "
                           f"{', '.join(self.output_names)}") from None

    def evaluate_outputs(self, x: Any, z: Any, u: Any) -> dict[str, float]:
        """Outputs as ``{name: value}``."""
        y = np.asarray(self.output_function(np.ravel(x), np.ravel(z), np.ravel(u))).ravel()
        return dict(zip(self.output_names, y.tolist(), strict=True))

    def residual(self, x: Any, z: Any, u: Any) -> np.ndarray:
        """PyBaMM's algebraic residual at ``(x, z, u)`` (PyBaMM's units)."""
        return np.asarray(self._residual(np.ravel(x), np.ravel(z), np.ravel(u))).ravel()

    def consistent_algebraic(self, x: Any, u: Any, z_guess: Any) -> np.ndarray:
        """Solve PyBaMM's algebraic equations for ``z`` (Newton from ``z_guess``);
        :class:`ConsistencyError` when the residual stays above ``algebraic_tol``."""
        xu = np.concatenate([np.ravel(x), np.ravel(u)]).astype(float)
        z = np.asarray(self._rootfinder(np.ravel(z_guess), xu)).ravel()
        res = float(np.max(np.abs(self.residual(x, z, u)), initial=0.0))
        if not np.isfinite(res) or res > self._tol:
            raise ConsistencyError(f"{self.name}: consistent initialization failed "
                                   f"(|g|_inf = {res:.3g} > {self._tol:g})")
        return z


class PyBaMMPlant:
    """PyBaMM's DFN stepped by the sampling time: a :class:`~lionmpc.plants.base.Plant`.

    Args:
        parameter_values: the cell, a ``pybamm.ParameterValues`` (e.g.
            ``pybamm.ParameterValues("Chen2020")``); copied, its ``"Current function
            [A]"`` becomes an input parameter.
        dt: sampling interval [s], in [1e-6, 1e7].
        soc_window: ``(theta_n at SOC 0 %, theta_n at SOC 100 %)``, the negative
            electrode stoichiometry window of the SOC output, each in (0, 1) and
            different; use the lionmpc set of the same cell:
            ``(params.theta_min, params.theta_max)``.
        substeps: dense output points per interval, 1..10000.
        options: :class:`PyBaMMPlantOptions` (mesh, tolerances).
        model: a PyBaMM lithium-ion model (default: the isothermal DFN); a copy
            without events is used.
        name: plant model name (set-up summaries).

    Attributes:
        area: electrode area [m^2] (``AREA_KEYS`` product).
        simulation: the built ``pybamm.Simulation``.
        not_resumable: "" (the state is checkpointable; see the module docstring).
    """

    not_resumable = ""

    def __init__(self, parameter_values: Any, dt: float, soc_window: tuple[float, float],
                 substeps: int = 1, options: PyBaMMPlantOptions | None = None,
                 model: Any = None, name: str = "pybamm_dfn") -> None:
        pybamm = import_pybamm()
        if not isinstance(parameter_values, pybamm.ParameterValues):
            raise TypeError("parameter_values must be a pybamm.ParameterValues, got "
                            f"{type(parameter_values).__name__}")
        check_sampling(dt, substeps)
        try:
            th0, th1 = (float(v) for v in soc_window)
        except (TypeError, ValueError):
            raise ValueError(f"soc_window must be (theta_n at 0 %, theta_n at 100 %), got "
                             f"{soc_window!r}") from None
        if not (0 < th0 < 1 and 0 < th1 < 1 and th0 != th1):
            raise ValueError(f"soc_window stoichiometries must be in (0, 1) and differ, got "
                             f"{soc_window!r}")
        if options is not None and not isinstance(options, PyBaMMPlantOptions):
            raise TypeError(f"options must be PyBaMMPlantOptions, got {type(options).__name__}")
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"name must be an identifier, got {name!r}")
        self.options = options or PyBaMMPlantOptions()
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.t_sub = self.dt * np.arange(1, self.substeps + 1) / self.substeps
        self.soc_window = (th0, th1)
        pv = parameter_values.copy()
        area = 1.0
        for key in AREA_KEYS:
            try:
                v = float(pv[key])
            except KeyError:
                raise ValueError(f"parameter_values lacks {key!r} (the electrode area is "
                                 f"the product of {', '.join(AREA_KEYS)})") from None
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"parameter_values[{key!r}] must be finite and > 0, got {v!r}")
            area *= v
        self.area = area
        self.cs_max = {r: float(pv[f"Maximum concentration in {w} electrode [mol.m-3]"])
                       for r, w in (("n", "negative"), ("p", "positive"))}
        pv.update({CURRENT_INPUT: "[input]"})
        self._parameter_values = pv
        if model is None:
            model = pybamm.lithium_ion.DFN(options={"thermal": "isothermal"})
        model = model.new_copy()
        model.events = []  # no cut-off inside the plant (module docstring)
        var_pts = dict(model.default_var_pts)
        var_pts.update(dict(self.options.var_pts))
        submesh = dict(model.default_submesh_types)
        if self.options.radial_stretch is not None:
            clustered = pybamm.MeshGenerator(
                pybamm.Exponential1DSubMesh,
                submesh_params={"side": "right", "stretch": self.options.radial_stretch})
            submesh["negative particle"] = submesh["positive particle"] = clustered
        self._pybamm = pybamm
        self.solver = pybamm.IDAKLUSolver(rtol=self.options.rtol, atol=self.options.atol)
        self.simulation = pybamm.Simulation(model, parameter_values=pv, var_pts=var_pts,
                                            submesh_types=submesh, solver=self.solver)
        self.simulation.build()
        self._built = bm = self.simulation.built_model
        # where each PyBaMM state variable sits in y (the discretisation's map; PyBaMM
        # keeps it on the simulation's private _disc)
        self._slices = {k.name: sl for k, sl in self.simulation._disc.y_slices.items()}
        self.model = self._plant_model(name, bm)

    # ----- CasADi functions of PyBaMM's discretized expressions ---------------------------
    def _casadi(self, names: list[str], t: ca.MX, y: ca.MX, current: ca.MX) -> list[ca.MX]:
        bm = self._built
        return [bm.get_processed_variable(n).to_casadi(t, y, inputs={CURRENT_INPUT: current})
                for n in names]

    def _plant_model(self, name: str, bm: Any) -> PyBaMMPlantModel:
        nx, nz = int(bm.len_rhs), int(bm.len_alg)
        x, z, u = ca.MX.sym("x", nx), ca.MX.sym("z", nz), ca.MX.sym("I_app", 1)
        y, t = ca.vertcat(x, z), ca.MX(0.0)
        current = -u * self.area
        th0, th1 = self.soc_window
        (V, th_n_avg, eta, I_cell, thps, thns, mn_n, mn_p, mx_n, mx_p, ce, nli, nsalt) = \
            self._casadi([
                "Voltage [V]", "Average negative particle stoichiometry",
                "Negative electrode surface potential difference at separator interface [V]",
                "Current [A]", "X-averaged positive particle surface stoichiometry",
                "X-averaged negative particle surface stoichiometry",
                "Minimum negative particle surface stoichiometry",
                "Minimum positive particle surface stoichiometry",
                "Maximum negative particle surface stoichiometry",
                "Maximum positive particle surface stoichiometry",
                "Electrolyte concentration [mol.m-3]", "Total lithium in particles [mol]",
                "Total lithium in electrolyte [mol]"], t, y, current)
        out = {
            "V": V, "SOC": 100.0 * (th_n_avg - th0) / (th1 - th0), "eta_plating": eta,
            "I_app": -I_cell / self.area, "theta_p_surf": thps, "theta_n_surf": thns,
            "theta_surf_min": ca.fmin(mn_n, mn_p), "theta_surf_max": ca.fmax(mx_n, mx_p),
            "c_min": ca.mmin(ce), "n_Li_solid": nli / self.area, "n_salt": nsalt / self.area,
        }
        h = ca.Function(f"{name}_outputs", [x, z, u], [ca.vertcat(*[out[k] for k in
                                                                    OUTPUT_LABELS])],
                        ["x", "z", "u"], ["y"])
        alg = bm.concatenated_algebraic.to_casadi(t, y, inputs={CURRENT_INPUT: current})
        xu = ca.MX.sym("xu", nx + 1)
        alg_z = ca.substitute([alg], [x, u], [xu[:nx], xu[nx:]])[0]
        g = ca.Function("g", [z, xu], [alg_z])
        root = ca.rootfinder(f"{name}_ic", "newton", g,
                             {"abstol": 0.1 * self.options.algebraic_tol, "max_iter": 100,
                              "error_on_fail": False})
        residual = ca.Function(f"{name}_residual", [x, z, u], [alg])
        # profiles for the state map: concentrations, potentials, reaction current
        prof_names = ["Electrolyte concentration [mol.m-3]",
                      "Negative particle concentration [mol.m-3]",
                      "Positive particle concentration [mol.m-3]",
                      "Electrolyte potential [V]",
                      "Sum of negative electrode volumetric interfacial current densities "
                      "[A.m-3]"]
        prof = self._casadi(prof_names, t, y, current)
        self._profiles = ca.Function(f"{name}_profiles", [x, z, u],
                                     [ca.densify(p) for p in prof], ["x", "z", "u"],
                                     ["c_e", "c_s_n", "c_s_p", "phi_e", "aj_n"])
        return PyBaMMPlantModel(name, nx, nz, h, root, residual, self.options.algebraic_tol)

    # ----- states ---------------------------------------------------------------------------
    def mesh_nodes(self) -> dict[str, np.ndarray]:
        """Finite-volume centres [m] in PyBaMM's frame (x from the negative collector):
        ``"x_n", "x_s", "x_p", "r_n", "r_p"``, and the cell widths ``"dx_n"`` [m]."""
        mesh = self.simulation.mesh
        out = {f"x_{r}": np.asarray(mesh[f"{w} electrode" if r != "s" else "separator"]
                                    .nodes, dtype=float)
               for r, w in (("n", "negative"), ("s", "separator"), ("p", "positive"))}
        for r, w in (("n", "negative"), ("p", "positive")):
            out[f"r_{r}"] = np.asarray(mesh[f"{w} particle"].nodes, dtype=float)
            out[f"R_{r}"] = float(mesh[f"{w} particle"].edges[-1])
        out["dx_n"] = np.asarray(mesh["negative electrode"].d_edges, dtype=float)
        out["edges"] = np.array([float(mesh["negative electrode"].edges[0]),
                                 float(mesh["negative electrode"].edges[-1]),
                                 float(mesh["separator"].edges[-1]),
                                 float(mesh["positive electrode"].edges[-1])])
        return out

    def profiles(self, x: Any, z: Any) -> dict[str, np.ndarray]:
        """The state as profiles on PyBaMM's mesh (:meth:`mesh_nodes`): ``"c_e"``
        [mol/m^3] at all x centres; ``"c_s_n"``, ``"c_s_p"`` [mol/m^3] of shape
        (x centres, r centres); ``"phi_e"`` [V]; ``"I_app"`` [A/m^2], the current the
        state carries (minus the negative electrode's integrated reaction current per
        electrode area: charge conservation makes it the applied current)."""
        nodes = self.mesh_nodes()
        # these variables are functions of the state alone; u is a placeholder
        res = self._profiles(x=np.ravel(x), z=np.ravel(z), u=0.0)
        out = {k: np.asarray(v, dtype=float).ravel() for k, v in res.items()}
        out["c_s_n"] = out["c_s_n"].reshape(nodes["x_n"].size, nodes["r_n"].size)
        out["c_s_p"] = out["c_s_p"].reshape(nodes["x_p"].size, nodes["r_p"].size)
        out["I_app"] = -float(np.dot(out.pop("aj_n"), nodes["dx_n"]))
        return out

    def rest_state(self, theta_p: float, theta_n: float) -> tuple[np.ndarray, np.ndarray]:
        """``(x, z)`` of a rested cell: uniform particle stoichiometries ``theta_p``,
        ``theta_n`` (each in (0, 1)), the set's initial electrolyte, zero discharge
        capacity, algebraic states consistent at zero current."""
        for nm, th in (("theta_p", theta_p), ("theta_n", theta_n)):
            if not (0 < float(th) < 1):
                raise ValueError(f"{nm} must be in (0, 1), got {th!r}")
        bm = self._built
        y0 = np.asarray(bm.concatenated_initial_conditions.evaluate(
            0, inputs={CURRENT_INPUT: 0.0}), dtype=float).ravel()
        # PyBaMM scales its states (y = (c - reference) / scale): the concentration is
        # affine in its own entries, c = a y + b; solve for y at the uniform target
        nx = self.model.nx
        prof0 = self.profiles(y0[:nx], y0[nx:])
        zero = np.zeros_like(y0)
        prof_b = self.profiles(zero[:nx], zero[nx:])
        for r, w, th in (("n", "Negative", theta_n), ("p", "Positive", theta_p)):
            idx = np.concatenate([np.arange(nx)[sl] for sl in
                                  self._slices[f"{w} particle concentration [mol.m-3]"]])
            b = prof_b[f"c_s_{r}"].ravel()
            a = (prof0[f"c_s_{r}"].ravel() - b) / y0[idx]
            y0[idx] = (float(th) * self.cs_max[r] - b) / a
        for key in ("Discharge capacity [A.h]", "Throughput capacity [A.h]"):
            for sl in self._slices.get(key, []):
                y0[sl] = 0.0
        x = y0[:nx]
        return x, self.model.consistent_algebraic(x, [0.0], y0[nx:])

    # ----- stepping -------------------------------------------------------------------------
    def step_dense(self, x: Any, z: Any, u: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance one interval from ``(x, z)`` under the constant current ``u`` =
        ``[I_app]`` [A/m^2, positive charges]; see :meth:`Plant.step_dense
        <lionmpc.plants.base.Plant.step_dense>`. Raises :class:`SimulationError` when
        the consistent initialization or PyBaMM's solver fails."""
        pybamm = self._pybamm
        nx, nz = self.model.nx, self.model.nz
        x = np.ravel(np.asarray(x, dtype=float))
        uu = np.ravel(np.asarray(u, dtype=float))
        if x.size != nx or uu.size != 1 or not (np.all(np.isfinite(x)) and np.isfinite(uu[0])):
            raise SimulationError(f"{self.model.name}: x must hold {nx} finite values and u "
                                  f"one finite current, got {x.size} and {uu.tolist()}")
        try:
            z0 = self.model.consistent_algebraic(x, uu, z)
        except ConsistencyError as err:
            raise SimulationError(str(err)) from err
        inputs = {CURRENT_INPUT: -float(uu[0]) * self.area}
        start = pybamm.Solution([np.array([0.0])], [np.concatenate([x, z0])[:, None]],
                                self._built, [inputs])
        t_eval = np.concatenate([[0.0], self.t_sub])
        try:
            sol = self.solver.step(start, self._built, self.dt, t_eval=t_eval,
                                   t_interp=t_eval, inputs=inputs, save=False)
        except pybamm.SolverError as err:
            raise SimulationError(f"{self.model.name}: PyBaMM step at I_app = {uu[0]:g} "
                                  f"A/m^2 failed: {err}") from err
        t = np.asarray(sol.t, dtype=float)
        Y = np.asarray(sol.y, dtype=float)
        if sol.termination != "final time" or t.size != t_eval.size or abs(
                t[-1] - self.dt) > 1e-9 * self.dt:
            raise SimulationError(f"{self.model.name}: PyBaMM step at I_app = {uu[0]:g} "
                                  f"A/m^2 ended at t = {t[-1]:g} s of {self.dt:g} s "
                                  f"({sol.termination})")
        if Y.shape != (nx + nz, t_eval.size) or not np.all(np.isfinite(Y)):
            raise SimulationError(f"{self.model.name}: PyBaMM returned non-finite states")
        return Y[:nx, 1:].T.copy(), Y[nx:, 1:].T.copy(), z0

    def step(self, x: Any, z: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(x, z)`` at the end of one interval (see :meth:`step_dense`)."""
        X, Z, _ = self.step_dense(x, z, u)
        return X[-1], Z[-1]

    def describe(self) -> dict[str, Any]:
        """The plant's set-up (part of a closed loop's set-up summary, compared on
        resume): model name, mesh, tolerances, area, SOC window, PyBaMM version and the
        set's numeric parameters (functions are not comparable and left out)."""
        numbers_only = {str(k): float(v) for k, v in self._parameter_values.items()
                        if isinstance(v, numbers.Real) and not isinstance(v, bool)}
        return {"model": self.model.name, "options": dataclasses.asdict(self.options),
                "area_m2": self.area, "soc_window": list(self.soc_window),
                "pybamm": self._pybamm.__version__, "parameters": numbers_only}
