"""P2D NMPC (Formulations IV-VI) closed loop against the mismatched plant.

Assertions are on the plant's dense trajectory (``ChargeRun`` = the exported dense
data) and on the optimizer's prediction, not on the applied input (which the
controller clips to its bounds, so a bound check on it cannot fail).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig
from lionmpc.studies.p2d import P2DStudy, run_cccv, run_nmpc, taper_onset
from lionmpc.studies.p2d.comparison import cv_switch_time

STUDY = P2DStudy()
STRESS = STUDY.stress()


@pytest.fixture(scope="module")
def cells():
    return STUDY.cells()


@pytest.fixture(scope="module")
def form_iv(cells):
    return run_nmpc(STUDY, "IV", cells=cells)


@pytest.fixture(scope="module")
def stress(cells):
    m4 = dataclasses.replace(STRESS, m_charge=4)
    return {"cccv": run_cccv(STRESS, plant_cell=cells[0]),
            "IV-m4": run_nmpc(m4, "IV", cells=cells),
            "V-m4": run_nmpc(m4, "V", cells=cells),
            "V": run_nmpc(STRESS, "V", cells=cells)}


def test_formulation_iv_charges_within_voltage_bound(form_iv):
    s = form_iv.summary()
    assert s["final_SOC"] >= 99.0
    assert form_iv.health.outcome == "stop condition" and form_iv.health.failed_steps == 0
    # plant voltage on the dense trajectory: measured max 4.19684 V (3 mV below the bound);
    # 0.1 mV above the bound is the limit for a plant violation
    assert form_iv.V.max() <= STUDY.V_max + 1e-4
    # it starts at the current bound and tapers, CC-CV-like (dense applied current)
    assert form_iv.I_app[1] == pytest.approx(STUDY.I_max, rel=1e-3)
    assert form_iv.I_app[-1] < 15.0
    # charge passed equals the SOC gained times the capacity (20.77 Ah/m2): an independent
    # check of the dense current and SOC columns; measured 0.3 %, 0.5 % allowed
    cap = STUDY.cells()[0].params.capacity_Ah_per_m2
    assert s["charge_Ah_m2"] == pytest.approx((s["final_SOC"] - STUDY.soc0) / 100 * cap,
                                              rel=5e-3)


def test_nmpc_tapers_before_the_voltage_bound(form_iv, cells):
    # why Formulation IV (p = 4, m = 1) reaches 99 % SOC later than CC-CV: at the first
    # move below I_max the *optimizer's prediction* sits on the 4.2 V bound at the end of
    # the 120 s horizon while the plant is still far below it. Measured: predicted
    # 4.20000 V (within 3e-8 V), plant 4.0877 V (112 mV below), at t = 870 s; CC-CV
    # switches to CV at 965 s.
    onset = taper_onset(form_iv, STUDY.I_max)
    assert onset is not None and onset.horizon_s == 4 * STUDY.dt
    # bound active in the plan (0.1 mV: IPOPT tolerance and soft-constraint slack; an
    # inactive bound would leave it tens of mV below)
    assert onset.V_pred_end == pytest.approx(STUDY.V_max, abs=1e-4)
    assert onset.V_pred_max <= STUDY.V_max + 1e-4
    # the plant is well below the bound (50 mV: half the measured gap, room for a
    # more accurate transcription to move the onset by a step)
    assert onset.V_before < STUDY.V_max - 0.05
    cccv = run_cccv(STUDY, plant_cell=cells[0])
    assert onset.t_s < cv_switch_time(cccv)
    # CC-CV still applies I_max at that time
    assert np.interp(onset.t_s, cccv.t, cccv.I_app) == pytest.approx(STUDY.I_max)


def test_stress_plating_constraint(stress):
    cccv, iv, v = stress["cccv"].summary(), stress["IV-m4"].summary(), stress["V-m4"].summary()
    # CC-CV at 8C plates (measured -17.0 mV); the unconstrained NMPC (m = p = 4) too
    # (measured -11.2 mV): 5 mV leaves room for transcription changes, not for "no plating"
    assert cccv["eta_min_V"] < -5e-3
    assert iv["eta_min_V"] < -5e-3
    # Formulation V keeps the plant's plating overpotential (dense) at most 0.1 mV below
    # zero (the limit; measured -0.02 mV with m = p = 4 and +35 mV with m = 1)
    assert v["eta_min_V"] >= -1e-4
    assert stress["V"].summary()["eta_min_V"] >= -1e-4
    for run in stress.values():
        if run.closed_loop is not None:
            assert run.health.failed_steps == 0
            # with the prediction-error correction the plant stays within 0.5 mV of
            # 4.2 V even at 8C with m = p = 4 against the mismatched plant (measured
            # +0.24 mV with Radau degree 2, +0.29 mV with degree 4; without the
            # correction +41 mV)
            assert run.V.max() <= STRESS.V_max + 5e-4


def test_formulation_vi_tracks_voltage(cells):
    run = run_nmpc(STUDY, "VI", cells=cells, n_steps=60)
    res = run.closed_loop
    err = res.output("V") - res.setpoint[:, 0]
    rms = float(np.sqrt(np.mean(err[10:] ** 2)))
    # 0-30 min: 3.70 V, ramp to 3.90 V, hold, all reachable; the plant follows to ~10 mV
    # (mismatch and the 30 s sampling of a ramp); 20 mV leaves room for the solver
    assert rms < 0.02
    assert run.eta_plating.min() >= -1e-4


def test_transcriptions_agree_on_a_fixed_step_problem(cells):
    # rested cell at SOC 80 %: the 4.2 V bound limits the current (interior optimum)
    _, model = cells
    x0, z0 = model.initial_state(80.0)
    base = STUDY.config("IV")
    sols = {}
    for tr, solver in (("collocation", "ipopt"), ("shooting", "sqpmethod")):
        cfg = dataclasses.replace(base, transcription=tr, solver=solver)
        sols[tr] = NMPC(model.dae, cfg).step(0.0, x0, z0, np.array([63.0])).solution
        assert sols[tr].success, sols[tr].status
    a, b = sols["collocation"].U[0, 0], sols["shooting"].U[0, 0]
    assert 10.0 < a < 62.0
    # the collocated prediction against IDAS (reltol 1e-8): the predicted voltage differs
    # by ~0.1 mV, which moves the bound-limited current by ~0.05 A/m2
    assert a == pytest.approx(b, abs=0.1)
    iV = model.dae.output_index("V")
    dV = np.abs(sols["collocation"].y_pred[:, iV] - sols["shooting"].y_pred[:, iV])
    # the first 30 s after the current step from rest is the stiff transient: 5 mV there,
    # 0.5 mV at the later sample points (where the bound is active)
    assert dV[0] < 5e-3
    assert np.all(dV[1:] < 5e-4)


@pytest.mark.parametrize("soft", [True, False])
def test_infeasible_step_is_handled(cells, soft):
    # a bound the current state already violates: a rested cell at SOC 100 % is above
    # 4.1 V. Soft constraints give a solution whose slack is the excess of the rest
    # voltage over 4.1 V (computed here from the model); hard constraints fail, and the
    # controller falls back without raising.
    _, model = cells
    x0, z0 = model.initial_state(100.0)
    v_rest = model.dae.evaluate_outputs(x0, model.dae.consistent_algebraic(x0, [0.0], z0),
                                        [0.0])["V"]
    assert v_rest > 4.1
    cfg = NMPCConfig(p=4, m=1, dt=30.0, controlled="SOC", setpoint=100.0, u_bounds=(0, 63),
                     output_bounds={"V": (2.8, 4.1)}, transcription="collocation",
                     solver="ipopt", u_scale=63.0, soft_constraints=soft,
                     collocation_elements=STUDY.collocation_elements,
                     collocation_degree=STUDY.collocation_degree)
    move = NMPC(model.dae, cfg).step(0.0, x0, z0, np.array([0.0]))
    if soft:
        assert move.solution.success
        # at rest the voltage relaxes slowly: the slack is the rest-voltage excess to
        # 2 mV (measured 0.07 V against 0.0703 V)
        assert move.solution.max_slack == pytest.approx(v_rest - 4.1, abs=2e-3)
        assert move.solution.U[0, 0] == pytest.approx(0.0, abs=1e-3)  # the plan: no charge
    else:
        assert move.fallback and not move.solution.success


@pytest.mark.slow
def test_output_feedback_with_ekf(cells):
    from lionmpc.studies.p2d import run_nmpc_output_feedback

    run, soc_hat = run_nmpc_output_feedback(STUDY, soc_guess=20.0, cells=cells)
    res = run.closed_loop
    err = soc_hat - res.output("SOC")
    # from a 20 % initial error the voltage-only EKF gets within 5 % after a third of the
    # charge (measured 2.4 %); model-plant mismatch leaves a bias of a few % (reported)
    assert abs(err[0]) == pytest.approx(20.0, abs=0.5)
    assert np.max(np.abs(err[len(err) // 3:])) < 5.0
    assert run.SOC[-1] > 90.0
    assert run.V.max() <= STUDY.V_max + 1e-4
