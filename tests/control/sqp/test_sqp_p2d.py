"""The SQP transcription on the P2D studies: the prediction accuracy of the default
collocation (0.5 mV of IDAS at the constraint points), the same closed loop as IPOPT
collocation (Formulations IV, V, VI) and the real-time iterations' deviation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from sqp_cases import CASES, TARGET, TIGHT, _state, p2d_loop

from lionmpc.control import NMPC
from lionmpc.models.simulator import Simulator
from lionmpc.studies.p2d_nmpc import P2DStudy


@pytest.fixture(scope="module")
def study():
    return P2DStudy()


@pytest.fixture(scope="module")
def cells(study):
    return study.cells()


def _marks(name):
    return () if name == "rest to 8C" else (pytest.mark.slow,)


@pytest.mark.parametrize(("name", "soc0", "I_pre", "t_pre", "I_plan"),
                         [pytest.param(*c, marks=_marks(c[0]), id=c[0]) for c in CASES])
def test_sqp_predicts_within_half_a_millivolt(study, cells, name, soc0, I_pre, t_pre, I_plan):
    # the cases and the target of the default transcription's test (same discretization)
    model_cell = cells[1]
    cfg = dataclasses.replace(study.config("V"), u_bounds=(I_plan, I_plan),
                              output_bounds={"V": (0.0, 10.0), "eta_plating": (-1.0, 1.0)},
                              prediction_check="off", transcription="sqp")
    x0, z0 = _state(model_cell, soc0, I_pre, t_pre)
    sol = NMPC(model_cell.dae, cfg).step(0.0, x0, z0, np.array([I_pre])).solution
    assert sol.success and sol.status.startswith("sqp: converged"), sol.status
    np.testing.assert_allclose(sol.U, I_plan)
    dae = model_cell.dae
    sim = Simulator(dae, cfg.dt, TIGHT, substeps=cfg.constraint_substeps)
    ref, x, z = [], x0, z0
    for i in range(cfg.p):
        u = np.array([I_plan])
        if i < cfg.m:
            z = dae.consistent_algebraic(x, u, z)
            ref.append(np.asarray(dae.output_function(x, z, u)).ravel())
        X, Z, _ = sim.step_dense(x, z, u)
        ref += [np.asarray(dae.output_function(xs, zs, u)).ravel()
                for xs, zs in zip(X, Z, strict=True)]
        x, z = X[-1], Z[-1]
    ref = np.array(ref)
    for out in ("V", "eta_plating"):
        j = dae.output_index(out)
        err = np.max(np.abs(sol.y_con[:, j] - ref[:, j]))
        assert err <= TARGET, f"{name}: {out} predicted {err * 1e3:.3f} mV off"


def _soc60(study):
    # from 60 % SOC the voltage bound becomes active within the first samples
    return dataclasses.replace(study, soc0=60.0)


@pytest.mark.slow
@pytest.mark.parametrize("form", ["IV", "V"])
def test_same_closed_loop_as_ipopt_and_rti_deviation(study, cells, form):
    st = _soc60(study)
    # 12 steps: the voltage bound becomes active at step 7 (the current leaves I_max)
    coll, _ = p2d_loop(st, cells, form, 12, transcription="collocation")
    sqp, _ = p2d_loop(st, cells, form, 12, transcription="sqp")
    rti, _ = p2d_loop(st, cells, form, 12, transcription="sqp", rti=True)
    for res in (coll, sqp, rti):
        assert not res.fallback.any()
    assert all(s.startswith("sqp: converged") for s in sqp.status)
    # measured max |dU| 5.4e-6 A/m^2 (IV and V) over 20 steps; the task's 1e-3
    assert np.max(np.abs(sqp.u - coll.u)) <= 1e-3
    # RTI: one Gauss-Newton iteration per sample; measured (IV and V alike) max |dI|
    # 0.26 A/m^2 (at step 7, the first sample with the voltage bound active) and SOC
    # within 0.021 % over 20 steps; the plant's V max over these 12 steps 0.41 mV higher
    # (V still rising; over a whole charge 0.027 mV, benchmarks/bench_sqp.py); bounds
    # about 2x the measured values
    assert np.max(np.abs(rti.u - sqp.u)) <= 0.5
    assert np.max(np.abs(rti.output("SOC") - sqp.output("SOC"))) <= 0.05
    iv = sqp.output_names.index("V")
    assert abs(rti.y_dense[:, iv].max() - sqp.y_dense[:, iv].max()) <= 1e-3


@pytest.mark.slow
def test_same_closed_loop_formulation_vi(study, cells):
    # VI's servo optimum is interior and flat; IPOPT's soft problem stops up to
    # 0.0095 A/m^2 from it (its scaled dual infeasibility is relative to the 1e6 slack
    # multipliers), so the reference is IPOPT collocation with hard bounds (inactive
    # here). The SQP stops within its tolerance, 100 tol in the scaled moves (6.3e-5
    # A/m^2 at u_scale 63): on this flat optimum Gauss-Newton converges linearly and
    # the contraction test stops inside that tolerance (measured 3.2e-5 A/m^2 over 20
    # steps; 7.3e-8 before the contraction test); bound twice the tolerance
    coll, _ = p2d_loop(study, cells, "VI", 20, transcription="collocation",
                       soft_constraints=False)
    sqp, ctrl = p2d_loop(study, cells, "VI", 20, transcription="sqp")
    assert not coll.fallback.any() and not sqp.fallback.any()
    cfg = ctrl.config
    # (1.26e-4 A/m^2 here, below the 1e-3 of "the same optimum"): a deliberate trade of
    # the contraction test, 1.3 QPs fewer per step on VI
    bound = 2 * 100 * cfg.tol * float(np.max(ctrl.problem.u_scale))
    assert np.max(np.abs(sqp.u - coll.u)) <= bound
