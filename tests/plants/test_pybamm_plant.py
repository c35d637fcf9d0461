"""PyBaMM's DFN as a plant (:class:`lionmpc.plants.pybamm.PyBaMMPlant`).

The references are independent of the plant's stepping path: a single
``pybamm.Simulation`` driven by a ``pybamm.Experiment`` of the same piecewise-constant
current (PyBaMM builds its own model, initial state from the parameter values, its own
step transitions), and the lithium balance computed from the parameter values by hand.
"""

from __future__ import annotations

import numpy as np
import pytest

pybamm = pytest.importorskip("pybamm")

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop  # noqa: E402
from lionmpc.models.p2d import P2DCell  # noqa: E402
from lionmpc.models.simulator import SimulationError  # noqa: E402
from lionmpc.params.io import load_p2d  # noqa: E402
from lionmpc.plants import Plant, PlantModel  # noqa: E402
from lionmpc.plants.pybamm import PyBaMMPlant, PyBaMMPlantOptions  # noqa: E402
from lionmpc.plants.state_map import PyBaMMStateMap  # noqa: E402

pytestmark = pytest.mark.pybamm

DT = 30.0
SUBSTEPS = 3
SOC0 = 10.0


@pytest.fixture(scope="module")
def chen():
    return load_p2d("chen2020")


def _pv_at(chen, soc):
    """Chen2020 with its initial concentrations at ``soc`` of the lionmpc window."""
    pv = pybamm.ParameterValues("Chen2020")
    th_p, th_n = chen.stoichiometries(soc)
    pv.update({
        "Initial concentration in negative electrode [mol.m-3]":
            th_n * pv["Maximum concentration in negative electrode [mol.m-3]"],
        "Initial concentration in positive electrode [mol.m-3]":
            th_p * pv["Maximum concentration in positive electrode [mol.m-3]"]})
    return pv


@pytest.fixture(scope="module")
def plant(chen):
    return PyBaMMPlant(_pv_at(chen, SOC0), DT, soc_window=(chen.theta_min, chen.theta_max),
                       substeps=SUBSTEPS)


def test_plant_satisfies_the_plant_protocol(plant):
    assert isinstance(plant, Plant) and isinstance(plant.model, PlantModel)
    np.testing.assert_allclose(plant.t_sub, [10.0, 20.0, 30.0])


def test_area_is_height_width_parallel(plant):
    pv = pybamm.ParameterValues("Chen2020")
    assert plant.area == pytest.approx(
        pv["Electrode height [m]"] * pv["Electrode width [m]"]
        * pv["Number of electrodes connected in parallel to make a cell"], rel=1e-15)


def test_rest_state_is_the_parameter_sets_initial_state(plant, chen):
    """rest_state at the set's own initial stoichiometries gives PyBaMM's y0."""
    x, z = plant.rest_state(*chen.stoichiometries(SOC0))
    y0 = np.asarray(plant.simulation.built_model.concatenated_initial_conditions.evaluate(
        0, inputs={"Current function [A]": 0.0})).ravel()
    np.testing.assert_allclose(x, y0[: plant.model.nx], rtol=1e-12, atol=1e-14)
    y = plant.model.evaluate_outputs(x, z, [0.0])
    assert y["SOC"] == pytest.approx(SOC0, abs=1e-9)
    assert y["I_app"] == 0.0


#: current sequence [C-rates of the lionmpc set], each held for DT
C_RATES = (1.0, 2.0, 0.0, -1.0, 0.5)


@pytest.fixture(scope="module")
def open_loop(plant, chen):
    """Plant stepped through C_RATES: (times, currents, outputs at the dense points)."""
    x, z = plant.rest_state(*chen.stoichiometries(SOC0))
    t, cur, ys = [], [], []
    for k, c in enumerate(C_RATES):
        u = np.array([c * chen.one_c_current])
        X, Z, z0 = plant.step_dense(x, z, u)
        for tt, xs, zs in zip([0.0, *plant.t_sub], [x, *X], [z0, *Z], strict=True):
            t.append(k * DT + tt)
            cur.append(u[0])
            ys.append(plant.model.evaluate_outputs(xs, zs, u))
        x, z = X[-1], Z[-1]
    return np.array(t), np.array(cur), ys


@pytest.fixture(scope="module")
def experiment(plant, chen):
    """The same current as a pybamm.Experiment on a fresh Simulation (same mesh)."""
    steps = []
    for c in C_RATES:
        amps = abs(c) * chen.one_c_current * plant.area
        if c > 0:
            steps.append(f"Charge at {amps!r} A for {DT:g} seconds (10 second period)")
        elif c < 0:
            steps.append(f"Discharge at {amps!r} A for {DT:g} seconds (10 second period)")
        else:
            steps.append(f"Rest for {DT:g} seconds (10 second period)")
    model = pybamm.lithium_ion.DFN(options={"thermal": "isothermal"})
    opts = plant.options
    pts = dict(model.default_var_pts)
    pts.update(dict(opts.var_pts))
    sub = dict(model.default_submesh_types)
    clustered = pybamm.MeshGenerator(pybamm.Exponential1DSubMesh,
                                     submesh_params={"side": "right",
                                                     "stretch": opts.radial_stretch})
    sub["negative particle"] = sub["positive particle"] = clustered
    sim = pybamm.Simulation(model, parameter_values=_pv_at(chen, SOC0),
                            experiment=pybamm.Experiment(steps), var_pts=pts,
                            submesh_types=sub,
                            solver=pybamm.IDAKLUSolver(rtol=opts.rtol, atol=opts.atol))
    sol = sim.solve()
    return [sol.cycles[k] for k in range(len(C_RATES))]


def test_open_loop_equals_one_pybamm_experiment(open_loop, experiment):
    """Voltage and plating overpotential at every dense point (start of each interval
    with its new current, then 10, 20, 30 s) equal the experiment's. Measured max
    difference 9e-8 V (V) and 6e-8 V (eta_plating): IDAKLU tolerances 1e-8 on two
    different step sequences; bound 1e-6 V (10x). A sign error, a wrong area or a
    state not carried over between steps moves V by > 10 mV."""
    t, _, ys = open_loop
    V = np.array([y["V"] for y in ys])
    eta = np.array([y["eta_plating"] for y in ys])
    n = SUBSTEPS + 1
    for k, step in enumerate(experiment):
        v_ref = np.asarray(step["Voltage [V]"].entries)
        e_ref = np.asarray(step[
            "Negative electrode surface potential difference at separator interface [V]"
        ].entries)
        t_ref = np.asarray(step["Time [s]"].entries)
        np.testing.assert_allclose(t_ref - t_ref[0], t[k * n:(k + 1) * n] - k * DT,
                                   atol=1e-9)
        np.testing.assert_allclose(V[k * n:(k + 1) * n], v_ref, rtol=0, atol=1e-6)
        np.testing.assert_allclose(eta[k * n:(k + 1) * n], e_ref, rtol=0, atol=1e-6)


def test_open_loop_sign_and_units(open_loop, chen):
    """Positive I_app charges: SOC rises by I t / capacity, computed from PyBaMM's
    parameter values by hand (capacity of the window per electrode area [A h/m^2]);
    I_app is reported as applied."""
    t, cur, ys = open_loop
    pv = pybamm.ParameterValues("Chen2020")
    F = 96485.33212
    cap = (F * pv["Negative electrode active material volume fraction"]
           * pv["Negative electrode thickness [m]"]
           * pv["Maximum concentration in negative electrode [mol.m-3]"]
           * (chen.theta_max - chen.theta_min) / 3600.0)
    soc = np.array([y["SOC"] for y in ys])
    np.testing.assert_allclose([y["I_app"] for y in ys], cur, rtol=1e-12, atol=1e-9)
    passed = np.concatenate([[0.0], np.cumsum(cur[1:] * np.diff(t))])  # held input
    expected = SOC0 + 100.0 * passed / 3600.0 / cap
    # measured 9e-11 % (round-off of the stoichiometry average); bound 1e-8 %
    np.testing.assert_allclose(soc, expected, rtol=0, atol=1e-8)
    v = np.array([y["V"] for y in ys])
    n = SUBSTEPS + 1
    assert v[2 * n - 1] > v[n - 1] > v[0]  # charging raises the voltage


def test_failed_step_raises_simulation_error(plant, chen):
    x, z = plant.rest_state(*chen.stoichiometries(SOC0))
    with pytest.raises(SimulationError, match="PyBaMM step at I_app"):
        plant.step_dense(x, z, [40.0 * chen.one_c_current])


def test_options_are_validated():
    with pytest.raises(ValueError, match=r"var_pts\['x_n'\] must be an integer"):
        PyBaMMPlantOptions(var_pts=(("x_n", 1),))
    with pytest.raises(ValueError, match="unknown domain 'y'"):
        PyBaMMPlantOptions(var_pts=(("y", 10),))
    with pytest.raises(ValueError, match="rtol must be in"):
        PyBaMMPlantOptions(rtol=1.0)


def test_constructor_arguments_are_validated(chen):
    pv = pybamm.ParameterValues("Chen2020")
    with pytest.raises(ValueError, match="soc_window"):
        PyBaMMPlant(pv, DT, soc_window=(0.5, 0.5))
    with pytest.raises(ValueError, match="dt must be in"):
        PyBaMMPlant(pv, -1.0, soc_window=(chen.theta_min, chen.theta_max))
    with pytest.raises(TypeError, match=r"pybamm\.ParameterValues"):
        PyBaMMPlant({"a": 1}, DT, soc_window=(chen.theta_min, chen.theta_max))


# ----- closed loop ------------------------------------------------------------------------
def _fixed_current_controller(cell, current):
    """An NMPC whose input bounds pin the current (the loop clips to them)."""
    cfg = NMPCConfig(p=1, m=1, dt=DT, controlled="SOC", setpoint=100.0, Q=1.0, R=0.0,
                     u_bounds=(current, current), u_scale=max(abs(current), 1.0),
                     cost_scale=1e-4)
    return NMPC(cell.dae, cfg)


def test_closed_loop_plant_failure_is_recorded_with_the_data_kept(plant, chen, tmp_path):
    """5C on Chen2020 depletes the electrolyte: the first 30 s complete, PyBaMM fails
    in the second interval (measured). The loop returns "plant failed" with the first
    step's record, its dense data and the record folder written; no exception."""
    cell = P2DCell(chen)
    current = 5.0 * chen.one_c_current
    x0, z0 = plant.rest_state(*chen.stoichiometries(SOC0))
    res = run_closed_loop(_fixed_current_controller(cell, current), plant, x0, z0, 4,
                          u0=current, estimator=PyBaMMStateMap(plant, cell),
                          record=tmp_path / "run")
    assert res.outcome == "plant failed", res.stop_reason
    assert "PyBaMM step" in res.stop_reason and "step 1" in res.stop_reason
    assert res.n_steps == 1
    np.testing.assert_allclose(res.t_dense, [0.0, 10.0, 20.0, 30.0])
    assert np.all(np.isfinite(res.y_dense))
    loaded = type(res).load(tmp_path / "run")
    assert loaded.outcome == "plant failed" and loaded.n_steps == 1
    np.testing.assert_array_equal(loaded.y_dense, res.y_dense)


class _InterruptAt:
    """The plant, raising KeyboardInterrupt at its ``k``-th step (a Ctrl-C mid-run)."""

    def __init__(self, plant, k):
        self._plant, self._k, self.calls = plant, k, 0

    def __getattr__(self, name):
        return getattr(self._plant, name)

    def step_dense(self, x, z, u):
        if self.calls == self._k:
            self.calls += 1
            raise KeyboardInterrupt
        self.calls += 1
        return self._plant.step_dense(x, z, u)


def test_closed_loop_on_pybamm_resumes_to_the_uninterrupted_end_state(plant, chen, tmp_path):
    """The PyBaMM plant's state is its (x, z) vectors, checkpointed with each step: a
    run interrupted at step 2 and resumed ends where the uninterrupted run ends
    (Formulation V-like controller, 0..3C, full state feedback through the map)."""
    cell = P2DCell(chen)
    cfg = NMPCConfig(p=2, m=1, dt=DT, controlled="SOC", setpoint=100.0, Q=1.0, R=0.0,
                     u_bounds=(0.0, 3.0 * chen.one_c_current),
                     u_scale=3.0 * chen.one_c_current, cost_scale=1e-4,
                     output_bounds={"V": (chen.v_min, chen.v_max),
                                    "eta_plating": (0.0, np.inf)})
    x0, z0 = plant.rest_state(*chen.stoichiometries(SOC0))
    smap = PyBaMMStateMap(plant, cell)

    def run(p, **kw):
        return run_closed_loop(NMPC(cell.dae, cfg), p, x0, z0, 4, u0=0.0, estimator=smap,
                               **kw)

    full = run(plant)
    part = run(_InterruptAt(plant, 2), record=tmp_path)
    assert part.outcome == "interrupted" and part.n_steps == 2
    res = run(plant, record=tmp_path, resume=True)
    assert full.outcome == res.outcome == "completed" and res.n_steps == 4
    assert np.all(full.u[:, 0] > 0)  # it charged
    # the NLP solver restarts after the resume: measured differences 0 (bit-identical)
    # in u and x on a quiet machine, 2.2e-8 in x on a loaded one (IPOPT's iterates vary
    # between identical runs at the 1e-9 level, see tests/cli/test_reproduce_resume.py);
    # tolerances 50x that (outputs relative: they are in physical units, up to 1e3)
    np.testing.assert_allclose(res.u, full.u, rtol=0, atol=1e-6)
    np.testing.assert_allclose(res.x, full.x, rtol=0, atol=1e-6)
    np.testing.assert_allclose(res.y_dense, full.y_dense, rtol=1e-6, atol=1e-9)
