"""Back-off of the output bounds from the estimator's covariance
(``NMPCConfig.backoff_quantile``, ``Transcription.constraint_bounds``).

The fast tests use small DAEs whose tightened optimum is known in closed form; the
slow one is the P2D output-feedback closed loop (EKF) with and without back-off.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from lionmpc.control import NMPC, NMPCConfig
from lionmpc.control.problem import ConfigurationError
from lionmpc.models.dae import DAEModel

# deadline: these toy problems use dt = 1 s, shorter than a loaded CI machine may take
# for a solve; the deadline is not what they test
TRANSCRIPTIONS = [
    {"transcription": "shooting", "deadline": 60.0},
    {"transcription": "collocation", "collocation_degree": 3, "collocation_elements": 4,
     "deadline": 60.0},
]
Q95 = 1.645  # the default quantile


def _jump_model() -> DAEModel:
    """x' = -x, 0 = z - x - u, y = z: y jumps with u; dy/dx (z eliminated) = 1."""
    x, z, u = ca.SX.sym("x"), ca.SX.sym("z"), ca.SX.sym("u")
    return DAEModel(x=x, z=z, u=u, ode=-x, alg=z - x - u, outputs={"y": z, "x": x},
                    name="jump")


def _jump_step(kw: dict, bounds: tuple[float, float], setpoint: float, P: float | None,
               **cfg_kw) -> object:
    cfg = NMPCConfig(p=2, m=1, dt=1.0, controlled="y", setpoint=setpoint, u_bounds=(-5, 5),
                     output_bounds={"y": bounds}, **kw, **cfg_kw)
    ctrl = NMPC(_jump_model(), cfg)
    cov = None if P is None else np.array([[P]])
    return ctrl.step(0.0, np.array([1.0]), np.array([1.0]), np.array([0.0]), covariance=cov)


@pytest.mark.parametrize("kw", TRANSCRIPTIONS)
def test_the_plan_respects_the_tightened_upper_bound(kw):
    # From x = 1, y <= 1.2 allows u <= 0.2 at the right limit; tracking y -> 3 pushes u
    # to that limit. With P = 1e-4 the back-off is b = 1.645 * sqrt(1e-4) * |dy/dx| =
    # 0.01645 (dy/dx = 1 in closed form), so the plan must stop at 0.2 - b.
    move = _jump_step(kw, (-np.inf, 1.2), 3.0, 1e-4)
    sol = move.solution
    b = Q95 * 1e-2
    assert sol.success
    assert sol.backoff == pytest.approx([b], rel=1e-12)
    # the optimizer's predicted outputs at the constraint points (not the clipped input):
    # within the solver tolerance (1e-8) plus a margin, at or below V_max - b
    y_con = np.asarray(sol.y_con)[:, 0]
    assert y_con.max() <= 1.2 - b + 1e-6
    assert y_con[0] == pytest.approx(1.2 - b, abs=1e-5)  # active: the bound is binding
    assert sol.U[0, 0] == pytest.approx(0.2 - b, abs=1e-5)
    assert sol.max_slack <= 1e-6  # feasible without relaxing


@pytest.mark.parametrize("kw", TRANSCRIPTIONS)
def test_the_plan_respects_the_tightened_lower_bound(kw):
    # y >= 0.8 with tracking y -> -3: y = e^-t + u decays, so the binding point is the
    # horizon's end (t = 2 s, u held): u = 0.8 + b - e^-2, b = 1.645 * sqrt(4e-4)
    move = _jump_step(kw, (0.8, np.inf), -3.0, 4e-4)
    sol = move.solution
    b = Q95 * 2e-2
    assert sol.success
    y_con = np.asarray(sol.y_con)[:, 0]
    assert y_con.min() >= 0.8 + b - 1e-6
    assert y_con[-1] == pytest.approx(0.8 + b, abs=1e-5)
    assert sol.U[0, 0] == pytest.approx(0.8 + b - np.exp(-2.0), abs=1e-5)


def test_backoff_scales_with_the_square_root_of_the_covariance():
    kw = TRANSCRIPTIONS[0]
    b1 = _jump_step(kw, (-np.inf, 1.2), 3.0, 1e-4).solution.backoff
    b4 = _jump_step(kw, (-np.inf, 1.2), 3.0, 4e-4).solution.backoff
    assert b4 == pytest.approx(2.0 * b1, rel=1e-12)
    bq = _jump_step(kw, (-np.inf, 1.2), 3.0, 1e-4, backoff_quantile=2.326).solution.backoff
    assert bq == pytest.approx(2.326 * 1e-2, rel=1e-12)


def test_sigma_eliminates_the_algebraic_states():
    # x in R^2, 0 = z - x1 - 2 x2 - u, y = z^2 + x1: c = (2z + 1, 4z), checked against
    # central differences of y(x) with z solved from g (independent of the Jacobian code)
    x, z, u = ca.SX.sym("x", 2), ca.SX.sym("z"), ca.SX.sym("u")
    model = DAEModel(x=x, z=z, u=u, ode=-x, alg=z - x[0] - 2 * x[1] - u,
                     outputs={"y": z ** 2 + x[0]}, name="elim")
    cfg = NMPCConfig(p=1, m=1, dt=1.0, controlled="y", setpoint=0.0,
                     output_bounds={"y": (-np.inf, 10.0)}, deadline=60.0)
    ctrl = NMPC(model, cfg)
    x0, u0 = np.array([0.3, -0.2]), np.array([0.5])
    z0 = model.consistent_algebraic(x0, u0, np.zeros(1))

    def y_of(xx: np.ndarray) -> float:
        return float(xx[0] + (xx[0] + 2 * xx[1] + u0[0]) ** 2)

    c = np.array([(y_of(x0 + e) - y_of(x0 - e)) / 2e-6 for e in 1e-6 * np.eye(2)])
    P = np.array([[2e-3, 5e-4], [5e-4, 1e-3]])
    sigma = ctrl.output_sigma(x0, z0, u0, P)
    assert sigma == pytest.approx([np.sqrt(c @ P @ c)], rel=1e-7)


@pytest.mark.parametrize("kw", TRANSCRIPTIONS)
def test_no_covariance_or_no_quantile_leaves_the_solve_bit_identical(kw):
    base = _jump_step(kw, (-np.inf, 1.2), 3.0, None).solution
    off = _jump_step(kw, (-np.inf, 1.2), 3.0, 1e-4, backoff_quantile=None).solution
    zero = _jump_step(kw, (-np.inf, 1.2), 3.0, 1e-4, backoff_quantile=0.0).solution
    for sol in (off, zero):
        assert np.array_equal(sol.w, base.w)
        assert np.array_equal(sol.U, base.U)
        assert np.array_equal(sol.backoff, np.zeros(1))
    assert np.array_equal(base.backoff, np.zeros(1))


def test_soft_bounds_stay_soft_when_the_backoff_is_past_the_state():
    # x = 1.19 already sits within b = 0.0329 of y <= 1.2 at u = 0: the tightened bound
    # cannot hold at the right limit of u >= 0; soft constraints relax it (success, slack
    # = what is missing), hard ones fail loudly and say the bounds were tightened
    cfg = NMPCConfig(p=2, m=1, dt=1.0, controlled="y", setpoint=3.0, u_bounds=(0, 5),
                     output_bounds={"y": (-np.inf, 1.2)}, deadline=60.0)
    args = (0.0, np.array([1.19]), np.array([1.19]), np.array([0.0]))
    cov = np.array([[4e-4]])
    soft = NMPC(_jump_model(), cfg).step(*args, covariance=cov)
    b = Q95 * 2e-2
    assert soft.solution.success and not soft.fallback
    assert soft.solution.max_slack == pytest.approx(1.19 - (1.2 - b), abs=1e-5)
    hard = NMPC(_jump_model(), dataclasses.replace(cfg, soft_constraints=False)).step(
        *args, covariance=cov)
    assert hard.fallback
    assert "tightened by the back-off y 0.0329" in hard.reason


def test_backoff_is_capped_at_half_a_two_sided_window():
    move = _jump_step(TRANSCRIPTIONS[0], (1.0, 1.2), 3.0, 1.0)
    assert move.solution.backoff == pytest.approx([0.1], rel=1e-12)


def test_refusals_name_the_argument():
    with pytest.raises(ConfigurationError, match="backoff_quantile"):
        NMPCConfig(p=1, m=1, dt=1.0, controlled="y", setpoint=0.0, backoff_quantile=-1.0)
    cfg = NMPCConfig(p=2, m=1, dt=1.0, controlled="y", setpoint=3.0,
                     output_bounds={"y": (0.0, 1.2)}, deadline=60.0)
    ctrl = NMPC(_jump_model(), cfg)
    with pytest.raises(ValueError, match="covariance must be a finite 1x1"):
        ctrl.step(0.0, np.ones(1), np.ones(1), np.zeros(1), covariance=np.eye(2))
    tr = ctrl.transcription
    with pytest.raises(ValueError, match="one entry per bounded output"):
        tr.constraint_bounds(np.zeros(2))
    with pytest.raises(ValueError, match="backoff of 'y' must be finite and >= 0"):
        tr.constraint_bounds(np.array([-1e-3]))
    with pytest.raises(ValueError, match="exceeds half its window"):
        tr.constraint_bounds(np.array([0.7]))


@pytest.mark.parametrize("kw", TRANSCRIPTIONS)
def test_bound_rows_name_the_output_bound_rows(kw):
    # two bounded outputs, y two-sided and x upper only: the row metadata must point at
    # rows whose stored bounds are those outputs' bounds (and nothing else is tightened)
    cfg = NMPCConfig(p=2, m=2, dt=1.0, controlled="y", setpoint=1.0,
                     output_bounds={"y": (0.5, 1.5), "x": (-np.inf, 2.0)},
                     constraint_substeps=2, **kw)
    tr = NMPC(_jump_model(), cfg).transcription
    rows = tr.bound_rows
    n_points = len(tr.problem.constraint_points())
    assert rows.index.size == n_points * 3  # y: two sides, x: one
    lbg, ubg = tr.constraint_bounds(None)
    upper = rows.side > 0
    assert np.array_equal(ubg[rows.index[upper]],
                          np.where(rows.output[upper] == 0, 1.5, 2.0))
    assert np.all(lbg[rows.index[~upper]] == 0.5)
    assert set(rows.point) == set(tr.problem.constraint_points())
    lb2, ub2 = tr.constraint_bounds(np.array([0.1, 0.2]))
    changed = np.nonzero((lb2 != lbg) | (ub2 != ubg))[0]
    assert np.array_equal(np.sort(changed), np.sort(rows.index))
    assert np.allclose(ub2[rows.index[upper]] - ubg[rows.index[upper]],
                       np.where(rows.output[upper] == 0, -0.1, -0.2))
    assert np.allclose(lb2[rows.index[~upper]] - lbg[rows.index[~upper]], 0.1)


# ----- the P2D closed loop with output feedback -------------------------------------------
V_MAX, V_NOISE = 4.2, 2e-3


def _p2d_output_feedback(q: float | None, n_steps: int) -> object:
    """Formulation V (V <= 4.2 V, eta_plating >= 0) at 3C with m = p = 4, plant "paper",
    model "paper-controller", an EKF on the model measuring V with 2 mV noise, from a
    plant at SOC 60 % and an estimate at 70 %."""
    from lionmpc.control import run_closed_loop
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
    from lionmpc.models.simulator import Simulator
    from lionmpc.studies.p2d.runs import voltage_ekf
    from lionmpc.studies.p2d_nmpc import P2DStudy

    study = P2DStudy(m_charge=4, soc0=60.0)
    plant_cell, model_cell = study.cells()
    ekf = voltage_ekf(model_cell, study.dt, 70.0, R_v=V_NOISE ** 2)
    cfg = dataclasses.replace(study.config("V"), backoff_quantile=q)
    x0, z0 = plant_cell.initial_state(study.soc0)
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    res = run_closed_loop(NMPC(model_cell.dae, cfg), plant, x0, z0, n_steps, u0=0.0,
                          estimator=ekf, measurement_noise={"V": V_NOISE}, seed=0)
    return res, ekf


@pytest.mark.slow
def test_p2d_output_feedback_keeps_the_plant_inside_the_tightened_bounds():
    """With back-off (default q = 1.645) the plan's predicted V stays at or below
    4.2 V - b (b = 2.4-5.6 mV here) and the plant's dense trajectory within V <= 4.2 V +
    5 mV and eta_plating >= -2 mV.

    Measured (this set-up, 20 steps; and a full 3C charge from SOC 0 with the same
    m = p = 4, EKF guess 20 %): without back-off the plant's V peaks at 4.19790 V
    (full charge: 4.19700 V), with it at 4.19544 V (4.19469 V): the back-off takes its
    2.3-2.5 mV of headroom; eta_plating's minimum 59.8 vs 60.5 mV (52.1 vs 52.5 mV), far
    from its bound at 3C. Neither run leaves the bounds: late in the charge the EKF's V
    estimate runs 0.5-3 mV above the plant's (model-plant mismatch), on the safe side.
    Time to 95 % SOC (full charge, dense plant SOC): 1307.3 s without, 1313.1 s with
    (+0.44 %). The EKF's SOC error stays about 10 points over these 20 steps (the frame's
    ``Estimated State of charge [%]``), so the charge ends at a plant SOC of 93.4 %.
    """
    n = 14  # up to 420 s: V reaches its bound at about 270 s
    res, ekf = _p2d_output_feedback(Q95, n)
    assert res.completed and res.success.all()
    v = res.output("V", dense=True)
    eta = res.output("eta_plating", dense=True)
    assert v.max() <= V_MAX + 5e-3
    assert eta.min() >= -2e-3
    # the optimizer's plan respects the tightened bound: the predicted V at the p sample
    # points (constraint points, constraint_substeps = 1) within IPOPT's tolerance (1e-8)
    # plus margin of 1e-6 V, without slack; and the tightened bound is binding somewhere
    b = res.backoff["V"]
    assert np.all(b > 0) and np.all(res.backoff["eta_plating"] > 0)
    iv = res.output_names.index("V")
    v_plan = res.y_pred[:, :, iv]
    assert np.all(res.max_slack <= 1e-6)
    assert np.all(v_plan <= V_MAX - b[:, None] + 1e-6)
    assert np.max(v_plan - (V_MAX - b[:, None])) >= -1e-4
    f = res.to_frame()
    assert f["Plant State of charge [%]"].iloc[0] == pytest.approx(60.0, abs=1e-6)
    # one update from the 70 % guess moves the estimate little (measured 69.94 %)
    assert f["Estimated State of charge [%]"].iloc[0] == pytest.approx(70.0, abs=0.5)
    assert {"Back-off Cell voltage [V]",
            "Back-off Lithium plating overpotential [V]"} <= set(f.columns)
    has_diag = any(c.startswith("Estimator ") for c in f.columns)
    assert has_diag == callable(getattr(ekf, "diagnostics", None))


def test_backoff_re_solves_z_on_the_controller_model():
    # y = z^2 with 0 = z - x - u: c = dy/dx (z eliminated) = 2 z = 2 (x + u), which
    # depends on z; an estimator on another model may return a z that satisfies its own
    # algebraic equations, not these. From x = 1, u = 0.5 the consistent z is 1.5, so
    # b = q sqrt(P) * 2 * 1.5 in closed form, whatever z is given
    x, z, u = ca.SX.sym("x"), ca.SX.sym("z"), ca.SX.sym("u")
    model = DAEModel(x=x, z=z, u=u, ode=-x, alg=z - x - u, outputs={"y": z**2}, name="sq")
    cfg = NMPCConfig(p=2, m=1, dt=1.0, controlled="y", setpoint=1.0, u_bounds=(-5, 5),
                     output_bounds={"y": (-np.inf, 10.0)}, deadline=60.0)
    ctrl = NMPC(model, cfg)
    P = np.array([[1e-4]])
    b_consistent = ctrl.backoff(np.array([1.0]), np.array([1.5]), np.array([0.5]), P)
    b_other = ctrl.backoff(np.array([1.0]), np.array([0.7]), np.array([0.5]), P)
    assert b_consistent == pytest.approx([Q95 * 1e-2 * 3.0], rel=1e-10)
    np.testing.assert_allclose(b_other, b_consistent, rtol=1e-10)
