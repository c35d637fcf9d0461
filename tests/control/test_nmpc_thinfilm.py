"""The NMPC engine on the thin-film model (paper Formulation III and variations)."""

from __future__ import annotations

import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.models.simulator import SimulationError, Simulator
from lionmpc.studies.thinfilm import ThinFilmStudy, run_thinfilm, time_to_setpoint


@pytest.fixture(scope="module")
def formulation_iii():
    return run_thinfilm(ThinFilmStudy(n_steps=40))


def test_reaches_and_holds_setpoint(formulation_iii):
    for I_max, res in formulation_iii.items():
        t_set = time_to_setpoint(res, 0.9, tol=0.01)
        # reached well before the end of the 4000 s run, and held from then on
        assert np.isfinite(t_set) and t_set < 2500.0, I_max
        assert not res.fallback.any()


def test_larger_current_bound_reaches_setpoint_sooner(formulation_iii):
    t2 = time_to_setpoint(formulation_iii[2.0], 0.9)
    t3 = time_to_setpoint(formulation_iii[3.0], 0.9)
    # charge needed is fixed, so time scales ~1/I_max: 3 A reaches it >= 300 s earlier
    assert t3 < t2 - 300.0


def test_applied_current_within_bounds(formulation_iii):
    for I_max, res in formulation_iii.items():
        assert res.u.min() >= 0.0
        assert res.u.max() <= I_max
        # the bound is active at the start (the controller charges flat out)
        assert res.u[0, 0] == pytest.approx(I_max, abs=1e-6)


def _grid_cost(model, x0, z0, I, p, dt, y_set):
    _, X, _ = Simulator(model, dt).simulate(x0, z0, [I] * p)
    return float(np.sum((X[1:, 0] - y_set) ** 2))


def test_m1_move_matches_dense_grid_search(tf_model, tf_x0z0):
    # y_set = 0.2 from y = 0.05 with p = 3 needs I ~ 1.7 < I_max: an interior optimum
    p, dt, y_set = 3, 100.0, 0.2
    cfg = NMPCConfig(p=p, m=1, dt=dt, controlled="y", setpoint=y_set, u_bounds=(0, 3))
    move = NMPC(tf_model, cfg).step(0.0, *tf_x0z0, np.array([0.0]))
    grid = np.linspace(0, 3, 601)
    costs = [_grid_cost(tf_model, *tf_x0z0, I, p, dt, y_set) for I in grid]
    I_grid = grid[int(np.argmin(costs))]
    # grid spacing 0.005: the optimizer's move lies within one spacing of the best point
    assert move.u[0] == pytest.approx(I_grid, abs=0.005)
    assert move.solution.objective <= min(costs) + 1e-9


def test_moves_beyond_m_are_held(tf_model, tf_x0z0):
    cfg = NMPCConfig(p=5, m=2, dt=100.0, controlled="y", setpoint=0.5, u_bounds=(0, 3))
    move = NMPC(tf_model, cfg).step(0.0, *tf_x0z0, np.array([0.0]))
    U = move.solution.U
    assert U.shape == (5, 1)
    np.testing.assert_array_equal(U[2:], np.repeat(U[1:2], 3, axis=0))
    # the predicted outputs are those of the model under that plan (same integrator)
    y_pred = NMPC(tf_model, cfg).transcription.predict(*tf_x0z0, U)
    np.testing.assert_allclose(move.solution.y_pred, y_pred, rtol=1e-9, atol=1e-12)


def _total_variation(res):
    return float(np.sum(np.abs(np.diff(np.concatenate([[0.0], res.u[:, 0]])))))


def test_move_suppression_smooths_the_input(tf_model, tf_plant_model, tf_x0z0):
    plant = Simulator(tf_plant_model, 100.0)
    tv = {}
    for R in (0.0, 1e-2):
        cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, R=R,
                         u_bounds=(0, 3))
        tv[R] = _total_variation(run_closed_loop(NMPC(tf_model, cfg), plant, *tf_x0z0, 30))
    # R = 0 jumps 0 -> 3 -> 0 (TV ~ 6); penalizing moves must cut that clearly
    assert tv[1e-2] < 0.8 * tv[0.0]


def test_time_varying_setpoint_is_tracked(tf_model, tf_plant_model, tf_x0z0):
    def y_set(t: float) -> float:
        return 0.5 if t < 2000.0 else 0.8

    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=y_set, u_bounds=(0, 3))
    res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, 100.0), *tf_x0z0, 40)
    y = res.output("y")
    # settled on the first plateau (0.01: the mismatch is absorbed by feedback); checked
    # at t = 1600 s, before the horizon (3 x 100 s) sees the step and the controller
    # starts charging ahead of it
    assert abs(y[16] - 0.5) < 0.01
    assert y[19] > y[16] + 0.02  # preview: it anticipates the step
    assert abs(y[-1] - 0.8) < 0.01
    np.testing.assert_array_equal(res.setpoint[:20, 0], 0.5)
    np.testing.assert_array_equal(res.setpoint[20:, 0], 0.8)


def test_setpoint_array_on_sample_grid(tf_model, tf_plant_model, tf_x0z0):
    sp = np.concatenate([np.full(15, 0.4), np.full(15, 0.6)])
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=sp, u_bounds=(0, 3))
    res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, 100.0), *tf_x0z0, 30)
    # t = 1100 s: the horizon does not yet see the step at 1500 s
    assert abs(res.output("y")[11] - 0.4) < 0.01
    assert abs(res.output("y")[-1] - 0.6) < 0.01


def test_output_bound_on_potential_holds_in_plant(tf_model, tf_plant_model, tf_x0z0):
    # a bound on z (the paper's remark) makes the controller charge more gently
    z_max = 0.44
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 3),
                     output_bounds={"z": (-np.inf, z_max)}, constraint_substeps=2)
    res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, 100.0, substeps=4),
                          *tf_x0z0, 30)
    viol = res.violation("z", upper=z_max)
    # mismatch can push the plant a little past the model's bound: allow 3 mV
    assert viol["max_above"] < 3e-3
    # the bound throttles the current (a CV-like phase) long before y reaches 0.9
    y = res.output("y")
    assert np.any((res.u[:, 0] < 2.5) & (y < 0.8))


def test_output_correction_reduces_plant_violation(tf_model, tf_plant_model, tf_x0z0):
    # W + 10 % makes the plant's potential run ahead of the model's; correcting the
    # bounded output by the one-step prediction error keeps the plant at the bound
    viol = {}
    for mode in ("off", "prediction"):
        cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 3),
                         output_bounds={"z": (-np.inf, 0.44)}, output_correction=mode)
        res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, 100.0), *tf_x0z0,
                              30)
        viol[mode] = res.violation("z", upper=0.44)["max_above"]
    assert viol["prediction"] <= viol["off"]
    assert viol["prediction"] < 5e-4  # 0.5 mV: the correction lags one sample


def test_failed_solve_uses_fallback_and_is_recorded(tf_model, tf_plant_model, tf_x0z0):
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 2),
                     max_iter=1)
    res = run_closed_loop(NMPC(tf_model, cfg), Simulator(tf_plant_model, 100.0), *tf_x0z0, 5)
    assert res.n_steps == 5
    assert res.fallback.any()
    assert not res.success[res.fallback].any()
    assert all(isinstance(s, str) and s for s in res.status)
    assert np.all((res.u >= 0) & (res.u <= 2))


class _FailingPlant(Simulator):
    def __init__(self, *args, fail_at: int, **kw):
        super().__init__(*args, **kw)
        self.calls, self.fail_at = 0, fail_at

    def step_dense(self, x, z, u):
        self.calls += 1
        if self.calls > self.fail_at:
            raise SimulationError("left the domain (test)")
        return super().step_dense(x, z, u)


def test_plant_failure_keeps_the_data(tf_model, tf_plant_model, tf_x0z0):
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 2))
    plant = _FailingPlant(tf_plant_model, 100.0, fail_at=4)
    res = run_closed_loop(NMPC(tf_model, cfg), plant, *tf_x0z0, 10)
    assert res.n_steps == 4
    assert "left the domain" in res.stop_reason
    assert res.x.shape == (5, 1)


def test_result_table_and_csv(formulation_iii, tmp_path):
    res = formulation_iii[2.0]
    df = res.to_frame()
    assert len(df) == res.n_steps
    for col in ("Time [s]", "Plant Mole fraction of Ni(OH)2 [-]", "Plant Interface potential [V]",
                "NMPC solve time [s]", "NMPC status"):
        assert col in df.columns
    assert any(c.startswith("Applied current density") for c in df.columns)
    path = res.to_csv(tmp_path / "run.csv")
    assert path.read_text().count("\n") == res.n_steps + 1
