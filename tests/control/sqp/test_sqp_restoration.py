"""Failed interval Newton solves: an ``IntervalFailure`` with its reason (no CasADi error,
no dump of the inputs), and the restoration of a warm start whose intervals have no
solution (the stress study's p = 8, m = 1, dt = 60 s point), which used to fall back to
IPOPT at its first linearization."""

from __future__ import annotations

import numpy as np
import pytest

from lionmpc.charge import ChargeConfig
from lionmpc.charge.run import run_charge
from lionmpc.control import NMPC, NMPCConfig
from lionmpc.control.sqp.iterate import IntervalFailure, Iterate

BASE = NMPCConfig(p=3, m=2, dt=100.0, controlled="y", setpoint=0.2, u_bounds=(0, 3),
                  transcription="sqp")


def test_failed_newton_solve_is_an_interval_failure_without_dump(tf_model, tf_x0z0, capfd):
    tr = NMPC(tf_model, BASE).transcription
    lay = tr.lay
    sol = tr.solve(*tf_x0z0, np.array([0.0]), np.full((BASE.p, 1), 0.2))
    assert sol.status.startswith("sqp: converged"), sol.status
    w = Iterate.unpack(np.asarray(sol.w), lay)
    x0 = np.ravel(tf_x0z0[0])
    Kg = w.K.copy()
    tr._linearize(Kg, x0, w.Us)  # the solution's own guesses: every interval solves
    Kg[:, 1] = np.nan  # no Newton iteration converges from a NaN guess
    capfd.readouterr()
    for values_only in (False, True):
        with pytest.raises(IntervalFailure, match="interval 1 did not converge") as err:
            tr._linearize(Kg, x0, w.Us, values_only=values_only)
        assert err.value.interval == 1
    out = capfd.readouterr()
    # CasADi's failure text and its input dump (kilobytes per step in a sweep's log)
    assert "Input 0" not in out.out + out.err and "rootfinder" not in out.out + out.err


def test_unrestorable_warm_start_falls_back_with_its_reason(tf_model, tf_x0z0):
    """A warm start whose interval 1 cannot be solved at any scaling (a NaN guess): the
    status names the interval and the scalings tried, and IPOPT collocation's solution is
    the step (the same problem: the cold SQP's optimum to 1e-5, as in test_sqp_thinfilm)."""
    tr = NMPC(tf_model, BASE).transcription
    v = np.full((BASE.p, 1), 0.2)
    sol = tr.solve(*tf_x0z0, np.array([0.0]), v)
    w = Iterate.unpack(np.asarray(sol.w), tr.lay)
    w.K[:, :] = np.nan  # every interval's guess (the shift moves interval 2's to 1)
    sol.w = w.pack()
    bad = tr.solve(*tf_x0z0, np.array([0.0]), v, warm=sol)
    assert bad.success
    assert "interval 0 did not converge" in bad.status, bad.status
    assert "also with the plan scaled toward the safe input by (0.9" in bad.status
    assert "fallback ipopt: Solve_Succeeded" in bad.status
    np.testing.assert_allclose(bad.U, sol.U, atol=1e-5)


STRESS = ChargeConfig(params="paper-controller", plant="paper", v_min=2.8, v_max=4.2,
                      i_max=168.0, eta_min=0.0, p=8, m=1, dt=60.0, transcription="sqp",
                      soc0=0.0, t_max=120.0)


#: IPOPT collocation's current at step 1 of STRESS [A/m^2] (two runs of the collocation
#: transcription, and the old SQP's IPOPT fallback there: 97.70088062 / 97.70088061;
#: IPOPT needs 59-166 iterations on this step, so the test does not rerun it under load)
I_STEP1_IPOPT = 97.70088061


@pytest.mark.slow
def test_stress_point_restored_same_optimum_as_collocation(tmp_path, capfd):
    """Step 1 of the stress study's (p, m, dt) = (8, 1, 60 s) charge: the shifted plan (its
    one move held 8 minutes) has no solution in its last interval (the negative particle
    surface saturates); the old SQP fell back to IPOPT there. Restored (plan scaled toward
    the safe input) it converges by SQP to IPOPT collocation's current (measured
    difference 4e-9 A/m^2; 1e-3 allowed: the study's "same optimum") with the plating
    bound active at the horizon's end (IPOPT: 6e-12 V)."""
    sqp = run_charge(STRESS, tmp_path / "sqp").result
    assert len(sqp.status) == 2 and not np.any(sqp.fallback)
    assert all(s.startswith("sqp: converged") for s in sqp.status), sqp.status
    assert "scaled toward the safe input" in sqp.status[1]
    assert "fallback" not in " ".join(sqp.status)
    assert abs(sqp.u[1, 0] - I_STEP1_IPOPT) <= 1e-3
    eta = sqp.y_pred[1][:, list(sqp.output_names).index("eta_plating")]
    assert abs(eta[-1]) <= 1e-6 and eta.min() >= -1e-6  # on the bound, not past it
    assert "Input 0" not in capfd.readouterr().out
