"""The P2D study on a cell that is not the paper's: the cell's windows and current limits
reach the controller's bounds (its ResolvedProblem) and hold in the plant's dense
trajectory, Formulations IV and V run end to end, and no paper constant leaks through.

The cell is the paper's cell perturbed so that every leak of a paper constant shows:
upper cut-off 4.1 V (paper 4.2), lower cut-off and SOC-0 % OCV 3.0 V (paper 2.8),
thicker electrodes (l_p 52 um, l_n 60 um: 1C = 25.75 A/m2 instead of 20.77, so 3C =
77.3 and 8C = 206.0 A/m2 instead of 63 and 168). Expected values are read from the
file written here (the cut-offs) or measured on the plant (its capacity from the
charge passed), not taken from the study's settings.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from lionmpc.control import NMPC
from lionmpc.models.p2d import P2DParameters
from lionmpc.params import resolve
from lionmpc.studies.p2d import (
    C_RATES,
    P2DStudy,
    ScaledSetpoint,
    run_cccv,
    run_nmpc,
    voltage_setpoint,
)

PERTURBED = {"v_max": 4.1, "v_min": 3.0, "ocv_min": 3.0, "l_p": 52e-6, "l_n": 60e-6}


@pytest.fixture(scope="module")
def cell_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cell") / "perturbed.json"
    P2DParameters().replace(**PERTURBED).save(path, title="perturbed paper cell")
    return path


@pytest.fixture(scope="module")
def file_keys(cell_file):
    return json.loads(cell_file.read_text())["Parameters"]


@pytest.fixture(scope="module")
def stress_runs(cell_file):
    # 8C with m = p = 4 from SOC 0 %, 10 min: the voltage bound is reached within
    # ~5 min and the plating bound binds (Formulation IV plates, V does not)
    study = dataclasses.replace(P2DStudy.quick(plant_params=str(cell_file), t_max=600.0),
                                m_charge=4).stress()
    return study, {f: run_nmpc(study, f, time_sim_call=False) for f in ("IV", "V")}


def test_paper_defaults_are_unchanged():
    # the paper's study: Table AIII plant, Table AIV model, the paper's numbers
    s = P2DStudy()
    assert (s.I_max, s.stress_I_max, s.V_min, s.V_max, s.i_cut, s.cccv_search_tol) == (
        63.0, 168.0, 2.8, 4.2, 1.0, 0.5)
    plant, model = s.cells()
    assert plant.params == P2DParameters.table_aiii()
    assert model.params == P2DParameters.table_aiv_model()
    assert s.plant.is_paper and not s.model.is_paper
    assert s.config("VI").setpoint is voltage_setpoint


def test_cell_settings_follow_the_set_and_a_new_cell(cell_file, file_keys):
    s = P2DStudy(plant_params=str(cell_file))
    one_c = s.plant.params.one_c_current
    assert one_c == pytest.approx(25.75, abs=0.01)  # not the paper's 20.77
    assert (s.V_min, s.V_max) == (file_keys["Lower voltage cut-off [V]"],
                                  file_keys["Upper voltage cut-off [V]"])
    assert s.I_max == pytest.approx(3 * one_c) and s.stress_I_max == pytest.approx(8 * one_c)
    assert s.i_cut == pytest.approx(one_c / 20) and s.cccv_search_tol == pytest.approx(
        one_c / 40)
    assert s.model.digest == s.plant.digest  # no paper controller model for another cell
    # replace with another cell derives the cell's settings again, keeps explicit ones
    back = dataclasses.replace(s, plant_params="paper")
    assert (back.I_max, back.V_max, back.model.source) == (63.0, 4.2, "paper-controller")
    kept = dataclasses.replace(P2DStudy(I_max=50.0), plant_params=str(cell_file))
    assert kept.I_max == 50.0 and kept.V_max == 4.1
    stress = dataclasses.replace(P2DStudy().stress(), plant_params=str(cell_file))
    assert stress.I_max == pytest.approx(C_RATES["stress_I_max"] * one_c)


def test_bounds_reach_the_controller(cell_file, file_keys):
    s = P2DStudy(plant_params=str(cell_file))
    _, model = s.cells()
    for form in ("IV", "V", "VI"):
        prob = NMPC(model.dae, s.config(form)).problem
        iv = prob.bounded_outputs.index("V")
        assert prob.y_lb[iv] == file_keys["Lower voltage cut-off [V]"]
        assert prob.y_ub[iv] == file_keys["Upper voltage cut-off [V]"]
        assert prob.u_ub[0] == pytest.approx(3 * s.plant.params.one_c_current)
        assert ("eta_plating" in prob.bounded_outputs) == (form != "IV")
    # Formulation VI: the paper's schedule mapped onto 3.0-4.1 V (a line through the
    # window ends, computed here), every value inside the window
    prob = NMPC(model.dae, s.config("VI")).problem
    t = np.arange(0.0, 3600.0, 30.0)
    sp = np.array([prob.setpoint_at(ti)[0] for ti in t])
    ref = 3.0 + (np.array([voltage_setpoint(ti) for ti in t]) - 2.8) * 1.1 / 1.4
    np.testing.assert_allclose(sp, ref, rtol=0, atol=1e-12)
    assert sp.min() > 3.0 and sp.max() < 4.1
    assert isinstance(s.config("VI").setpoint, ScaledSetpoint)


def test_soc_window_of_the_set(cell_file):
    # SOC 0 % of the perturbed cell is its OCV 3.0 V (the paper's window would give 2.8)
    plant, model = P2DStudy(plant_params=str(cell_file)).cells()
    for cell in (plant, model):
        x0, z0 = cell.initial_state(0.0)
        y = cell.dae.evaluate_outputs(x0, cell.dae.consistent_algebraic(x0, [0.0], z0), [0.0])
        assert y["V"] == pytest.approx(3.0, abs=1e-9) and y["SOC"] == pytest.approx(0.0,
                                                                                  abs=1e-9)


def test_formulations_iv_and_v_on_another_cell(stress_runs, file_keys):
    study, runs = stress_runs
    v_max = file_keys["Upper voltage cut-off [V]"]
    iv, v = runs["IV"], runs["V"]
    for run in (iv, v):
        assert run.health.outcome == "completed" and run.health.failed_steps == 0
        # the first moves apply the 8C bound: 8 x this cell's capacity per hour, from the
        # plant's own trajectory (charge passed / SOC gained; measured 0.2 % apart)
        s = run.summary()
        cap = s["charge_Ah_m2"] / ((s["final_SOC"] - study.soc0) / 100.0)
        assert run.I_app[1] == pytest.approx(8 * cap, rel=5e-3)
        assert run.I_app.max() <= 8 * cap * (1 + 5e-3)
        # the voltage bound is the file's 4.1 V, reached and kept in the plant's dense
        # trajectory (measured: 4.10004 V for V, 4.10015 V for IV; 0.5 mV allowed as in
        # the paper's stress test, model-plant mismatch of n_r = 4 against 10). A paper
        # 4.2 V would let the plant pass 4.1 V by tens of mV.
        assert v_max - 1e-3 <= run.V.max() <= v_max + 5e-4
    # the plating bound binds: IV plates (measured -8.8 mV), V keeps eta_plating >= 0
    # in the plant within the mismatch (measured -0.12 mV; 0.5 mV allowed)
    assert iv.eta_plating.min() < -3e-3
    assert v.eta_plating.min() >= -5e-4


@pytest.fixture(scope="module")
def chen_runs():
    # Chen2020 (LG M50, shipped from PyBaMM) at 2C (3C depletes its electrolyte, see
    # test_a_plant_outside_the_domain_fails_the_run), 15 min from SOC 0 %
    study = P2DStudy.quick(plant_params="chen2020", c_rate=2.0, t_max=900.0)
    return study, {f: run_nmpc(study, f, time_sim_call=False) for f in ("IV", "V")}


def test_formulations_iv_and_v_on_chen2020(chen_runs):
    study, runs = chen_runs
    keys = json.loads(resolve("chen2020").read_text())["Parameters"]
    v_min, v_max = keys["Lower voltage cut-off [V]"], keys["Upper voltage cut-off [V]"]
    assert (v_min, v_max) == (2.5, 4.2)
    _, model = study.cells()
    assert study.model.source == "chen2020"  # its own set, not the paper's Table AIV
    for form, run in runs.items():
        prob = NMPC(model.dae, study.config(form)).problem
        iv = prob.bounded_outputs.index("V")
        assert (prob.y_lb[iv], prob.y_ub[iv]) == (v_min, v_max)
        assert run.health.outcome == "completed" and run.health.failed_steps == 0
        # the current bound is 2C of this cell's capacity measured on the plant's
        # trajectory (charge passed / SOC gained: 50.2 A/m2 per C; measured 0.1 % apart)
        s = run.summary()
        cap = s["charge_Ah_m2"] / ((s["final_SOC"] - study.soc0) / 100.0)
        assert prob.u_ub[0] == pytest.approx(2 * cap, rel=5e-3)
        assert run.I_app[1] == pytest.approx(prob.u_ub[0], rel=1e-6)
        assert run.I_app.max() <= prob.u_ub[0] * (1 + 1e-9)
        # plant voltage inside the window on the dense trajectory (measured max 4.170 V
        # for IV, 3.976 V for V; 0.1 mV allowed above the bound)
        assert v_min <= run.V.min() and run.V.max() <= v_max + 1e-4
        # the electrolyte stays in the model's domain (measured min 63 mol/m3)
        assert run.frame["Plant Minimum electrolyte concentration [mol.m-3]"].min() > 1.0
    # the plating bound of Formulation V binds: IV plates at 2C (measured -78.5 mV), V
    # keeps the plant's eta_plating >= 0 (measured +2.7 mV; 0.1 mV allowed below)
    assert runs["IV"].eta_plating.min() < -0.02
    assert runs["V"].eta_plating.min() >= -1e-4
    assert runs["V"].summary()["final_SOC"] < runs["IV"].summary()["final_SOC"] - 5.0


def test_a_plant_outside_the_domain_fails_the_run():
    # Chen2020 at the default 3C: its electrolyte is depleted within ~40 s (CC-CV stops
    # there on the domain event); the closed loop's plant goes on to c < 0, and the
    # study must say so instead of reporting a completed charge
    #
    # The premise needs the controller to charge at 3C. Its first (cold-start) IPOPT solve
    # is hard here: the horizon's prediction crosses c = 0. With SciPy's barycentric
    # state map (random node order: the mapped state differed in the last bit between
    # calls) 40 repeats took 39-100+ iterations: 2/40 hit the default max_iter = 100 and
    # 1/40 still failed at 1000; the first step then applied the safe input (0 A/m2) and
    # CI once saw two such steps in a row (c 61 mol/m3 after 90 s). The map is now
    # deterministic (84 iterations every time, close to 100), so max_iter = 3000 (IPOPT's
    # own default) and 150 s (5 steps): the plant leaves the domain ~50 s into its first
    # 3C step, even after 2 failed steps.
    study = P2DStudy.quick(plant_params="chen2020", t_max=150.0, max_iter=3000)
    assert study.I_max == pytest.approx(3 * study.plant.params.one_c_current)
    run = run_nmpc(study, "IV", time_sim_call=False)
    c = run.frame["Plant Minimum electrolyte concentration [mol.m-3]"].to_numpy()
    steps = [r for r in run.closed_loop.reason if r]
    assert c.min() < 1.0, f"premise (measured -5 mol/m3) not met; fallbacks: {steps}"
    assert run.health.outcome == "failed"
    assert "left the model's domain" in run.health.detail
    assert "electrolyte" in run.health.detail
    assert run.health.problem() is not None  # the study's exit code 3
    cccv = run_cccv(study)
    assert cccv.cccv.reason.startswith("domain: electrolyte")
    assert cccv.health.outcome == "failed"


def test_cccv_baseline_on_another_cell(cell_file, file_keys):
    # CC at 3C to the file's 4.1 V, CV there until C/20 of this cell
    study = P2DStudy(plant_params=str(cell_file), soc0=60.0, t_max=3000.0)
    run = run_cccv(study)
    assert run.cccv.reason == "i_cut reached"
    cv = run.t >= next(t for t, r in run.cccv.events if r.startswith("v_max"))
    np.testing.assert_allclose(run.V[cv], file_keys["Upper voltage cut-off [V]"], atol=1e-6)
    assert run.I_app[-1] == pytest.approx(study.plant.params.one_c_current / 20, rel=1e-3)
    assert run.I_app[0] == pytest.approx(3 * study.plant.params.one_c_current)


@pytest.mark.parametrize(("kw", "match"), [
    ({"V_max": 4.2}, "v_max = 4.1 V"),
    ({"V_min": 2.9}, "v_min = 3 V"),
    ({"i_cut": 100.0}, "i_cut"),
])
def test_a_window_outside_the_cell_is_refused(cell_file, kw, match):
    with pytest.raises(ValueError, match=match):
        P2DStudy(plant_params=str(cell_file), **kw)


def test_a_bad_set_is_named(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"P2DStudy\.model_params: .*bad\.json"):
        P2DStudy(model_params=str(bad))
    with pytest.raises(ValueError, match="holds a 'thin film' set"):
        P2DStudy(plant_params="thinfilm")


def test_resume_refuses_another_cell(cell_file, tmp_path):
    # the records of a study on the perturbed cell; resuming them as the paper's study
    # (or with a controller model from another file) is refused, naming the cell
    from lionmpc.control.recording import write_json_atomic
    from lionmpc.studies.p2d import check_records
    from lionmpc.studies.p2d.reproduce import RECORDS, STUDY_JSON

    on_cell = P2DStudy(plant_params=str(cell_file))
    records = tmp_path / RECORDS
    records.mkdir()
    write_json_atomic(records / STUDY_JSON, on_cell.settings())
    assert check_records(tmp_path, on_cell, resume=True) == records
    # the same cell from a copy of the file is the same cell
    copy = tmp_path / "copy.json"
    copy.write_bytes(cell_file.read_bytes())
    check_records(tmp_path, P2DStudy(plant_params=str(copy)), resume=True)
    with pytest.raises(ValueError, match=r"other study settings \(.*plant"):
        check_records(tmp_path, P2DStudy(), resume=True)
    with pytest.raises(ValueError, match=r"other study settings \(model;"):
        check_records(tmp_path, dataclasses.replace(on_cell, model_params="paper"),
                      resume=True)


def test_the_cccv_search_rejects_a_charge_outside_the_domain():
    # Chen2020's 3C CC-CV stops on electrolyte depletion at 43 s with a positive plating
    # margin up to there (measured +54 mV): not a safe charge, so the search must not
    # take it (nor the 8C one) as "plating-free"
    from lionmpc.studies.p2d import fastest_plating_free_cccv
    from lionmpc.studies.p2d.comparison import SEARCH_LOWER_PLATES

    study = P2DStudy.quick(plant_params="chen2020")
    search = fastest_plating_free_cccv(study)
    low = search.plating
    assert low.cccv.reason.startswith("domain: electrolyte")
    assert search.status == SEARCH_LOWER_PLATES and np.isnan(search.current)
    assert search.iterations == 1


def test_c_rates(cell_file):
    cell = P2DStudy(plant_params=str(cell_file), c_rate=1.5, stress_c_rate=4.0)
    one_c = cell.plant.params.one_c_current
    assert cell.I_max == pytest.approx(1.5 * one_c)
    assert cell.stress().I_max == pytest.approx(4.0 * one_c)
    # a C-rate given for the paper's cell applies to it too (its 1C: 20.77 A/m2)
    assert P2DStudy(c_rate=2.0).I_max == pytest.approx(2.0 * 20.767, rel=1e-4)
    assert dataclasses.replace(cell, c_rate=None).I_max == pytest.approx(3 * one_c)
    with pytest.raises(ValueError, match=r"give I_max .* or c_rate"):
        P2DStudy(I_max=50.0, c_rate=2.0)
    with pytest.raises(ValueError, match="stress_c_rate must be a finite C-rate"):
        P2DStudy(stress_c_rate=float("nan"))
