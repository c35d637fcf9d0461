"""Stoichiometry-dependent particle diffusivities and exchange current against PyBaMM's
DFN (optional extra ``pybamm``): the paper's cell (set up term by term as in
``tests/data/generate_pybamm_reference.py``) with

* ``"Negative/Positive particle diffusivity [m2.s-1]"`` = ``Ds * (exp(-3 sto) + 0.2)``
  (PyBaMM's finite volumes in r, D at the faces): our ``Ds_n_factor``/``Ds_p_factor``;
* the negative exchange-current density times ``0.5 + sto_surf``: our ``k_n_factor``;

3C (63 A/m^2) charge from SOC 0 % to 4.2 V on PyBaMM's fine reference mesh
(``FINE_VAR_PTS``: 80/40/80 through the cell, 120 radial, clustered to the surface).
Voltages compared for t >= 30 s (as the constant-cell validation) up to 10 s before the
earlier cut-off (dV/dt is large there: the cut-off time is compared instead).
"""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from lionmpc.models.p2d import P2DCell, P2DDiscretization, P2DParameters, simulate_cc
from lionmpc.params import Expression

DATA = Path(__file__).resolve().parents[1] / "data"
I_3C = 63.0
FACTOR = "exp(-3*theta) + 0.2"
K_FACTOR = "0.5 + theta"


def _generator():
    spec = importlib.util.spec_from_file_location(
        "generate_pybamm_reference", DATA / "generate_pybamm_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pybamm_charge() -> tuple[np.ndarray, np.ndarray, float]:
    pybamm = pytest.importorskip("pybamm")
    gen = _generator()
    model = gen.build_model()
    values = gen.parameter_values(0.0, I_3C)

    def d_n(sto, T):
        return gen.DS_N * (pybamm.exp(-3.0 * sto) + 0.2)

    def d_p(sto, T):
        return gen.DS_P * (pybamm.exp(-3.0 * sto) + 0.2)

    def j0_n(c_e, c_s_surf, c_s_max, T):
        return (gen.F * gen.K_N * c_e**0.5 * c_s_surf**0.5 * (c_s_max - c_s_surf) ** 0.5
                * (0.5 + c_s_surf / c_s_max))

    values.update({"Negative particle diffusivity [m2.s-1]": d_n,
                   "Positive particle diffusivity [m2.s-1]": d_p,
                   "Negative electrode exchange-current density [A.m-2]": j0_n})
    pts = dict(model.default_var_pts)
    pts.update(gen.FINE_VAR_PTS)
    sim = pybamm.Simulation(model, parameter_values=values, var_pts=pts,
                            submesh_types=gen.submesh_types(model),
                            solver=pybamm.IDAKLUSolver(rtol=1e-8, atol=1e-8))
    sol = sim.solve([0.0, 1500.0])
    t_end = float(sol.t[-1])
    t = np.arange(30.0, t_end, 1.0)
    return t, np.asarray(sol["Voltage [V]"](t)), t_end


@pytest.mark.pybamm
def test_variable_diffusivity_and_exchange_current_against_pybamm() -> None:
    t, v_ref, t_end_ref = _pybamm_charge()
    base = P2DParameters()
    fn = dataclasses.replace(base.functions, **{
        "Ds_p_factor": Expression(FACTOR, ("theta", "T")),
        "Ds_n_factor": Expression(FACTOR, ("theta", "T")),
        "k_n_factor": Expression(K_FACTOR, ("theta", "T"))})
    params = base.replace(functions=fn)
    # measured (PyBaMM 26.10, CasADi 3.8.1), RMS / max [mV], cut-off time difference:
    #   N = 3, n_r = 10 (the default): 0.357 / 0.767, 0.008 s (the constant cell: 0.20 /
    #     0.49; the extra is the through-plane collocation, it falls with N:)
    #   N = 6, n_r = 10: 0.048 / 0.146, 0.012 s
    # bounds 1.3x + 0.1 mV as the constant-cell validation (tests/models/test_p2d_pybamm.py);
    # the constant-diffusivity cell is 330 s (!) off in cut-off time, so the factors are
    # what is being compared
    bounds = {3: (0.57, 1.1), 6: (0.17, 0.3)}
    for n, (rms_tol, max_tol) in bounds.items():
        s = simulate_cc(P2DCell(params, P2DDiscretization.uniform(n, n_r=10)), I_3C, 0.0,
                        v_max=4.2, dt_out=1.0, t_max=1500.0)
        assert s.reason == "v_max reached"
        keep = t <= min(s.t[-1], t_end_ref) - 10.0
        dv = 1e3 * (np.interp(t[keep], s.t, s.outputs["V"]) - v_ref[keep])
        rms, mx = float(np.sqrt(np.mean(dv**2))), float(np.max(np.abs(dv)))
        assert rms < rms_tol and mx < max_tol, (n, rms, mx)
        assert abs(s.t[-1] - t_end_ref) < 0.5, (n, s.t[-1], t_end_ref)
