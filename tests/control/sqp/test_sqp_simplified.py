"""The SQP interval by Radau IIA's simplified Newton iteration
(:mod:`lionmpc.control.sqp.simplified`) against the exact Newton path on the P2D
controller, uncompiled (CasADi's virtual machine)."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
from sqp_cases import p2d_loop

from lionmpc.codegen.plant import p2d_pivot_point
from lionmpc.control.sqp.functions import NEWTON_FAIL, build_functions, interval_residual
from lionmpc.control.sqp.iterate import Iterate
from lionmpc.control.sqp.simplified import (
    RES_TOL,
    SimplifiedNewton,
    radau_decomposition,
    simplified_interval,
)
from lionmpc.models.dae import ModelError
from lionmpc.studies.p2d_nmpc import P2DStudy


def _radau_A(d: int) -> np.ndarray:
    """Radau IIA's Butcher matrix from its definition, independent of CasADi:
    ``A[i, j] = int_0^{c_i} l_j(t) dt`` with the Lagrange basis on the Radau IIA nodes
    (roots of ``P_d(2t-1) - P_{d-1}(2t-1)``)."""
    leg = np.polynomial.legendre
    cd = np.zeros(d + 1)
    cd[d], cd[d - 1] = 1.0, -1.0
    c = np.sort((np.real(leg.legroots(cd)) + 1.0) / 2.0)
    A = np.zeros((d, d))
    for j in range(d):
        others = np.delete(c, j)
        num = np.atleast_1d(np.poly(others))
        lj = np.polyint(num / np.prod(c[j] - others))
        A[:, j] = np.polyval(lj, c) - np.polyval(lj, 0.0)
    return A


@pytest.mark.parametrize("d", [1, 2, 3, 4, 5])
def test_radau_decomposition_block_diagonalizes_the_inverse_butcher_matrix(d):
    Ainv, T, Tinv, blocks = radau_decomposition(d)
    # the coefficient matrix is A^-1 of Radau IIA (built here from the nodes)
    np.testing.assert_allclose(Ainv @ _radau_A(d), np.eye(d), atol=1e-10)
    Lam = np.zeros((d, d))
    k = 0
    for kind, a, b in blocks:
        if kind == "real":
            Lam[k, k] = a
            k += 1
        else:
            Lam[k:k + 2, k:k + 2] = [[a, b], [-b, a]]
            k += 2
    assert k == d and len(blocks) == (d + 1) // 2
    np.testing.assert_allclose(T @ Lam @ Tinv, Ainv, atol=1e-9 * np.abs(Ainv).max())


@pytest.fixture(scope="module")
def p2d():
    """The IV controller after 8 converged-SQP steps of the study's charge (at 63 A/m^2
    by then) and the next step's shifted warm start, its first node moved by 1e-3
    relative (a measured state differs from the prediction)."""
    study = P2DStudy()
    cells = study.cells()
    _res, ctrl = p2d_loop(study, cells, "IV", 8, transcription="sqp")
    tr = ctrl.transcription
    it = Iterate.unpack(np.asarray(ctrl._last_good.w), tr.lay)
    warm = tr.num.shifted(it, it.S[:, 1] * (1.0 + 1e-3))
    cell = cells[1]
    return cell, tr, interval_residual(cell.dae, tr.problem), warm


def _exact_sensitivities(eq, K, s, u, D):
    Ks, ss, us = ca.SX.sym("K", K.size), ca.SX.sym("s", s.size), ca.SX.sym("u", u.size)
    R = eq(Ks, ss, us)[0]
    f = ca.Function("f", [Ks, ss, us], [ca.jacobian(R, Ks), ca.jacobian(R, ca.vertcat(ss, us))])
    RK, Rq = (np.asarray(ca.DM(v).full()) for v in f(K, s, u))
    return -np.linalg.solve(RK, Rq @ D)


def _output_jacobians(tr, eq, K, s, u):
    """``(o_K, o_q)`` of the interval's outputs in ``lin_dir``'s order (x_end, bound rows
    at the points, tracked output at the end)."""
    lay, prob = tr.lay, tr.problem
    bidx, cidx = list(prob.bounded_index), list(prob.controlled_index)
    Ks, ss, us = ca.SX.sym("K", lay.nk), ca.SX.sym("s", lay.nx), ca.SX.sym("u", lay.nu)
    _R, xe_s, Y_s = eq(Ks, ss, us)
    o = ca.vertcat(xe_s, ca.vec(Y_s[bidx, :]), Y_s[cidx, lay.n])
    fo = ca.Function("o", [Ks, ss, us], [ca.jacobian(o, Ks), ca.jacobian(o, ca.vertcat(ss, us))])
    return (np.asarray(ca.DM(v).full()) for v in fo(K, s, u))


def test_simplified_interval_reaches_the_exact_root_and_sensitivities(p2d):
    cell, tr, eq, warm = p2d
    lay = tr.lay
    lin, one = simplified_interval(cell.dae, tr.problem, eq, lay.nu * lay.m,
                                   p2d_pivot_point(cell))
    D = np.zeros((lay.nx + lay.nu, lay.nu * lay.m))
    D[lay.nx, 0] = 1.0  # the move direction
    plan = tr.num.plan(warm.Us)
    converged = []
    for i in range(lay.p):
        s, u, Kg = warm.S[:, i], plan[i], warm.K[:, i]
        K_root = np.asarray(tr.fns.rootfinder(Kg, np.r_[s, u])).ravel()
        assert float(np.max(np.abs(np.asarray(eq(K_root, s, u)[0])))) < 1e-10
        K, x_end, _Y, res, JD, dK, sens = lin(Kg, s, u, D)
        K = np.asarray(K).ravel()
        # the values-only variant is the same iteration
        K1, _xe, _Y1, res1 = one(Kg, s, u)
        np.testing.assert_array_equal(np.asarray(K1).ravel(), K)
        assert float(res1) == float(res)
        if float(res) > RES_TOL:  # not accepted: the hybrid takes the exact path
            continue
        # accepted: at the root (a residual within RES_TOL means the root here)
        converged.append(i)
        assert float(sens) < 1e-6
        assert np.max(np.abs(K - K_root)) < 1e-9
        np.testing.assert_allclose(np.asarray(x_end).ravel(),
                                   np.asarray(eq(K_root, s, u)[1]).ravel(), atol=1e-9)
        # sensitivities against the implicit function theorem with a dense LU at the
        # root; measured 1e-11 .. 3e-7 relative here with 6 refinements, bound 1e-6
        dK_ex = _exact_sensitivities(eq, K_root, s, u, D)
        assert np.max(np.abs(np.asarray(dK) - dK_ex)) < 1e-6 * np.max(np.abs(dK_ex))
        oK, oq = _output_jacobians(tr, eq, K_root, s, u)
        JD_ex = oq @ D + oK @ dK_ex
        assert np.max(np.abs(np.asarray(JD) - JD_ex)) < 1e-6 * np.max(np.abs(JD_ex))
    # the first p - 1 intervals' guesses are the last solution's (first moved by the
    # node change): residuals ~1e-12 after 8 iterations; the last interval's guess is
    # the old last one translated: 1.7e-8 after 8, 7.5e-12 after 12 (default 20)
    # (measured); all accepted
    assert converged == list(range(lay.p))


def test_too_few_iterations_show_in_the_residual(p2d):
    """One iteration from the shifted warm start's first interval (1.6e-2 off) does
    not converge: the returned residual says so (above the SQP's failure threshold)."""
    cell, tr, eq, warm = p2d
    lay = tr.lay
    _lin, one = simplified_interval(cell.dae, tr.problem, eq, lay.nu * lay.m,
                                    p2d_pivot_point(cell), iterations=1, refinements=1)
    _K, _xe, _Y, res = one(warm.K[:, 0], warm.S[:, 0], tr.num.plan(warm.Us)[0])
    assert float(res) > NEWTON_FAIL


@pytest.mark.parametrize("iterations", [8, 1])
def test_hybrid_linearize_and_simulate_equal_the_exact_functions(p2d, iterations):
    """The hybrid chain (simplified where converged, the exact path per interval
    elsewhere) gives the exact Functions' values and Jacobians, uncompiled: with 8
    iterations the last interval falls back (its guess 0.38 off), with 1 all do."""
    cell, tr, eq, warm = p2d
    hyb = build_functions(cell.dae, tr.problem, simplified=SimplifiedNewton(
        cell.dae.operating_point, iterations))
    args = (warm.K, warm.S[:, 0], warm.Us)
    names = tr.fns.linearize.name_out()
    ex = {k: np.asarray(v) for k, v in zip(names, tr.fns.linearize(*args), strict=True)}
    hy = {k: np.asarray(v) for k, v in zip(names, hyb.linearize(*args), strict=True)}
    assert float(np.max(hy["res"])) <= 1e-10
    # the same roots (both at most 1e-10 from them): values within 1e-9 (relative 1e-10
    # for the outputs in mol/m^3: measured 2e-12), Jacobians within 1e-6 relative (the
    # simplified sensitivities' acceptance: last refinement step 1e-6)
    for k in ("K", "X_end", "Y", "S", "rho0", "yb0"):
        np.testing.assert_allclose(hy[k], ex[k], rtol=1e-10, atol=1e-9, err_msg=k)
    for k in ("Ju", "Yu", "dK"):
        assert np.max(np.abs(hy[k] - ex[k])) <= 1e-6 * np.max(np.abs(ex[k])), k
    # which path each interval took: the first interval's unknowns are the simplified
    # iteration's to the bit when it converged (8 iterations), the exact path's else
    _lin, one = simplified_interval(cell.dae, tr.problem, eq, tr.lay.nu * tr.lay.m,
                                    cell.dae.operating_point, iterations)
    K_s, _xe, _Y, res_s = one(warm.K[:, 0], warm.S[:, 0], tr.num.plan(warm.Us)[0])
    took_simplified = np.array_equal(hy["K"][:, 0], np.asarray(K_s).ravel())
    assert took_simplified == (float(res_s) <= 1e-10) == (iterations == 8)
    # simulate from the warm start, and from the converged unknowns (the guess within
    # RES_TOL: the hybrid's direct exact branch)
    for Kg in (warm.K, ex["K"]):
        sim_ex = tr.fns.simulate(Kg, *args[1:])
        sim_hy = hyb.simulate(Kg, *args[1:])
        for a, b in zip(sim_ex, sim_hy, strict=True):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-10, atol=1e-9)


def test_a_simplified_iterate_with_nan_is_not_accepted(p2d):
    """From the cold start (held zero current), the guesses a trial step of 0.687 (scaled
    move) predicts by the sensitivities send the simplified iteration out of the model's
    domain: NaN in its stage unknowns. Its residual must say so (infinite), and the
    hybrid must take the exact path: equal to the exact Functions. (Before the fix the
    residual's NaN test ``total == total`` was folded to 1 by CasADi, norm_inf dropped
    the NaN, the iterate passed with a residual of 1.5e-12 and the SQP's first step of a
    charge took 114 iterations on NaN merits.)"""
    cell, tr, eq, _warm = p2d
    x0, z0 = cell.initial_state(P2DStudy().soc0)
    cold = tr._simulated(x0, z0, np.zeros((tr.lay.p, tr.lay.nu)))
    names = tr.fns.linearize.name_out()
    ex0 = dict(zip(names, (np.asarray(v) for v in tr.fns.linearize(cold.K, x0, cold.Us)),
                   strict=True))
    us = np.array([[0.687]])
    Kg = ex0["K"] + ex0["dK"] * (us[0, 0] - cold.Us[0, 0])
    _lin, one = simplified_interval(cell.dae, tr.problem, eq, tr.lay.nu * tr.lay.m,
                                    cell.dae.operating_point)
    K_s, _xe, _Y, res_s = one(Kg[:, 0], x0, tr.problem.u_scale * us[:, 0])
    assert np.isnan(np.asarray(K_s)).any()  # the case this test is about
    assert float(res_s) == np.inf
    hyb = build_functions(cell.dae, tr.problem,
                          simplified=SimplifiedNewton(cell.dae.operating_point))
    ex = dict(zip(names, (np.asarray(v) for v in tr.fns.linearize(Kg, x0, us)), strict=True))
    hy = dict(zip(names, (np.asarray(v) for v in hyb.linearize(Kg, x0, us)), strict=True))
    assert float(np.max(ex["res"])) <= 1e-10
    # the exact path from the same guess: the same roots, 1e-9 as above (measured
    # 5e-13 in Y, 2e-12 in Ju)
    for k in ("K", "X_end", "Y", "yb0", "rho0"):
        np.testing.assert_allclose(hy[k], ex[k], rtol=1e-10, atol=1e-9, err_msg=k)
    for k in ("Ju", "Yu"):
        assert np.max(np.abs(hy[k] - ex[k])) <= 1e-6 * np.max(np.abs(ex[k])), k


def test_operating_point_is_checked():
    study = P2DStudy()
    dae = study.cells()[1].dae
    x, z, u = dae.operating_point
    with pytest.raises(ModelError, match="operating_point z must be 33 finite numbers"):
        dataclasses.replace(dae, operating_point=(x, z[:-1], u))
    with pytest.raises(ModelError, match="operating_point x"):
        dataclasses.replace(dae, operating_point=(x * np.nan, z, u))


@pytest.mark.slow
def test_jit_closed_loop_uses_the_simplified_intervals_and_matches(tmp_path, monkeypatch):
    """``jit=True`` on the P2D controller compiles the hybrids (a fresh cache: gcc -O1,
    ~40 s) and gives the uncompiled exact SQP's closed loop: the applied currents within
    1e-6 A/m^2 (the Jacobians within 1e-6 relative move the converged moves by at most
    that; measured 1.2e-4 A/m^2 of both against IPOPT collocation, identical to the
    digits printed), and the raw plans within 1e-6 A/m^2."""
    monkeypatch.setenv("LIONMPC_CACHE_DIR", str(tmp_path))
    study = P2DStudy()
    cells = study.cells()
    ref, _ = p2d_loop(study, cells, "IV", 12, transcription="sqp")
    res, ctrl = p2d_loop(study, cells, "IV", 12, transcription="sqp", jit=True)
    tr = ctrl.transcription
    assert tr.simplified, tr.jit_messages
    assert res.n_steps == ref.n_steps == 12
    assert not np.any(res.fallback) and not np.any(ref.fallback)
    assert np.max(np.abs(res.u - ref.u)) < 1e-6
    assert np.max(np.abs(res.plan - ref.plan)) < 1e-6


def _thin_film_loops(tf_model, tf_plant_model, tf_x0z0, tmp_path, monkeypatch, n=6,
                     rti=False):
    from lionmpc.codegen import FunctionCache
    from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
    from lionmpc.models.simulator import Simulator

    if not FunctionCache(tmp_path / "probe").available:
        pytest.skip("no working C compiler")
    monkeypatch.setenv("LIONMPC_CACHE_DIR", str(tmp_path / "cache"))
    cfg = NMPCConfig(p=3, m=3, dt=100.0, controlled="y", setpoint=0.9, u_bounds=(0, 2),
                     output_bounds={"z": (-np.inf, 0.46)}, transcription="sqp", rti=rti)
    x0, z0 = tf_x0z0
    # the thin film with an operating point: the simplified path is taken for it too
    model = dataclasses.replace(tf_model, operating_point=(x0, z0, [1.0]))
    plant = Simulator(tf_plant_model, 100.0)
    ref = run_closed_loop(NMPC(tf_model, cfg), plant, x0, z0, n)
    ctrl = NMPC(model, dataclasses.replace(cfg, jit=True))
    return ref, ctrl, run_closed_loop(ctrl, plant, x0, z0, n)


def test_thin_film_with_an_operating_point_takes_the_compiled_hybrids(
        tf_model, tf_plant_model, tf_x0z0, tmp_path, monkeypatch):
    """A model with an operating point gets the compiled hybrids (the thin film: small,
    compiles in seconds), and its closed loop is the exact uncompiled SQP's (applied
    currents within 1e-9 A: the same roots to 1e-10)."""
    ref, ctrl, res = _thin_film_loops(tf_model, tf_plant_model, tf_x0z0, tmp_path,
                                      monkeypatch)
    tr = ctrl.transcription
    assert tr.simplified and tr.fns.linearize.class_name() == "External", tr.jit_messages
    assert not res.fallback.any() and not ref.fallback.any()
    np.testing.assert_allclose(res.u, ref.u, atol=1e-9, rtol=0)


def test_rti_with_jit_prepares_with_the_hybrid_evaluation(
        tf_model, tf_plant_model, tf_x0z0, tmp_path, monkeypatch):
    """With ``rti`` the preparation's evaluation of the new plan is the compiled hybrid
    too; the real-time iterations' closed loop is the uncompiled exact one's."""
    ref, ctrl, res = _thin_film_loops(tf_model, tf_plant_model, tf_x0z0, tmp_path,
                                      monkeypatch, n=8, rti=True)
    tr = ctrl.transcription
    assert tr.simplified, tr.jit_messages
    assert tr.fns.evaluate.class_name() == "External"
    assert not res.fallback.any() and not ref.fallback.any()
    assert sum(s.startswith("rti") for s in res.status) >= 6  # real-time iterations ran
    np.testing.assert_allclose(res.u, ref.u, atol=1e-9, rtol=0)


def test_a_failed_simplified_build_falls_back_to_the_exact_functions(
        tf_model, tf_plant_model, tf_x0z0, tmp_path, monkeypatch):
    """When the hybrids cannot be built (here: a structurally zero pivot, injected),
    the controller says so and compiles the exact Functions; same closed loop."""
    import lionmpc.control.sqp.compile as T

    real = T.build_functions

    def failing(*args, **kwargs):
        if kwargs.get("simplified") is not None:
            raise ValueError("structurally zero pivot at step 0: injected")
        return real(*args, **kwargs)

    monkeypatch.setattr(T, "build_functions", failing)
    ref, ctrl, res = _thin_film_loops(tf_model, tf_plant_model, tf_x0z0, tmp_path,
                                      monkeypatch)
    tr = ctrl.transcription
    assert not tr.simplified
    assert any("simplified Newton: not built (structurally zero pivot" in m
               for m in tr.jit_messages), tr.jit_messages
    assert tr.fns.linearize.class_name() == "External"
    np.testing.assert_allclose(res.u, ref.u, atol=1e-12, rtol=0)
