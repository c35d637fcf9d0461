"""P2D NMPC (Formulations IV-VI) closed loop against the mismatched plant."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig
from lionmpc.studies.p2d_nmpc import P2DStudy, run_cccv, run_nmpc

STUDY = P2DStudy()
STRESS = dataclasses.replace(STUDY, I_max=168.0, output_correction="prediction")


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
    res = form_iv.closed_loop
    assert s["final_SOC"] >= 99.0
    # plant voltage, dense between samples: at most 5 mV over 4.2 V (issue tolerance; the
    # model-plant mismatch is what can push the plant past the model's bound)
    assert res.violation("V", upper=4.2)["max_above"] <= 5e-3
    assert not res.fallback.any()
    # the current stays in [0, 63] A/m2 at every step, starts at the bound, tapers (CC-CV-like)
    assert res.u.min() >= 0.0 and res.u.max() <= 63.0
    assert res.u[0, 0] == pytest.approx(63.0, abs=1e-3)
    assert res.u[-1, 0] < 15.0
    # charge passed equals the SOC gained times the capacity (20.77 Ah/m2), to 0.5 %
    cap = STUDY.cells()[0].params.capacity_Ah_per_m2
    assert s["charge_Ah_m2"] == pytest.approx((s["final_SOC"] - 0.0) / 100 * cap, rel=5e-3)


def test_stress_plating_constraint(stress):
    cccv, iv, v = stress["cccv"].summary(), stress["IV-m4"].summary(), stress["V-m4"].summary()
    # CC-CV at 8C plates; the unconstrained NMPC (m = p = 4) too
    assert cccv["eta_min_V"] < 0.0
    assert iv["eta_min_V"] < 0.0
    # Formulation V keeps the plant's plating overpotential >= -2 mV throughout (dense)
    assert stress["V-m4"].closed_loop.violation("eta_plating", lower=0.0)["max_below"] <= 2e-3
    assert stress["V"].closed_loop.violation("eta_plating", lower=0.0)["max_below"] <= 2e-3
    # ... at the price of charge: it lags IV (time to 99 % SOC interpolated between the
    # 10 s dense points; the lag is small since the taper is voltage-limited in both)
    assert v["t99_s"] > iv["t99_s"]
    for run in stress.values():
        if run.closed_loop is not None:
            u = run.closed_loop.u
            assert u.min() >= 0.0 and u.max() <= 168.0
            # with the prediction-error correction the plant respects 4.2 V to 5 mV even
            # at 8C with m = p = 4 (without it: +41 mV, see the study summary)
            assert run.closed_loop.violation("V", upper=4.2)["max_above"] <= 5e-3


def test_formulation_vi_tracks_voltage(cells):
    run = run_nmpc(STUDY, "VI", cells=cells, n_steps=60)
    res = run.closed_loop
    err = res.output("V") - res.setpoint[:, 0]
    rms = float(np.sqrt(np.mean(err[10:] ** 2)))
    # 0-30 min: 3.70 V, ramp to 3.90 V, hold, all reachable; the plant follows to ~10 mV
    # (mismatch and the 30 s sampling of a ramp); 20 mV leaves room for the solver
    assert rms < 0.02
    assert res.violation("eta_plating", lower=0.0)["max_below"] <= 2e-3
    assert res.u.min() >= 0.0 and res.u.max() <= 63.0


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
    # one degree-2 Radau element per 30 s against IDAS (reltol 1e-8): the predicted
    # voltage differs by ~0.1 mV, which moves the bound-limited current by ~0.05 A/m2
    assert a == pytest.approx(b, abs=0.1)
    iV = model.dae.output_index("V")
    dV = np.abs(sols["collocation"].y_pred[:, iV] - sols["shooting"].y_pred[:, iV])
    # the first 30 s after the current step from rest is the stiff transient: 5 mV there,
    # 0.5 mV at the later sample points (where the bound is active)
    assert dV[0] < 5e-3
    assert np.all(dV[1:] < 5e-4)


@pytest.mark.parametrize("soft", [True, False])
def test_infeasible_step_is_handled(cells, soft):
    # a bound the current state already violates: a rested cell at SOC 100 % has
    # V = 4.17 V > 4.1 V. Soft constraints give a solution with a logged slack; hard
    # constraints fail, and the controller falls back without raising.
    _, model = cells
    x0, z0 = model.initial_state(100.0)
    cfg = NMPCConfig(p=4, m=1, dt=30.0, controlled="SOC", setpoint=100.0, u_bounds=(0, 63),
                     output_bounds={"V": (2.8, 4.1)}, transcription="collocation",
                     solver="ipopt", u_scale=63.0, soft_constraints=soft,
                     collocation_elements=1, collocation_degree=2)
    move = NMPC(model.dae, cfg).step(0.0, x0, z0, np.array([0.0]))
    assert 0.0 <= move.u[0] <= 63.0
    if soft:
        assert move.solution.success
        assert move.solution.max_slack == pytest.approx(0.07, abs=0.01)
        assert move.u[0] == pytest.approx(0.0, abs=1e-3)
    else:
        assert move.fallback and not move.solution.success


@pytest.mark.slow
def test_output_feedback_with_ekf(cells):
    from lionmpc.studies.p2d_nmpc import run_nmpc_output_feedback

    run, soc_hat = run_nmpc_output_feedback(STUDY, soc_guess=20.0, cells=cells)
    res = run.closed_loop
    err = soc_hat - res.output("SOC")
    # from a 20 % initial error the voltage-only EKF gets within 5 % after a third of the
    # charge; model-plant mismatch leaves a bias of a few % (reported, not hidden)
    assert abs(err[0]) == pytest.approx(20.0, abs=0.5)
    assert np.max(np.abs(err[len(err) // 3:])) < 5.0
    assert run.SOC[-1] > 90.0
    assert res.violation("V", upper=4.2)["max_above"] <= 5e-3
