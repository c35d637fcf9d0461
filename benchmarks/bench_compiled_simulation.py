"""Compiled against uncompiled P2D simulation, with the accuracy of each variant.

Run: ``python benchmarks/bench_compiled_simulation.py [--repeats N] [--pybamm]``.

Variants (N = 3 per region, full radial solid model, n_r = 10, Table AIII cell):

* ``idas``: the protocols' default (IDAS, tolerance 1e-5), CasADi's virtual machine;
* ``idas+jit``: the same IDAS with its residual and Jacobian functions compiled
  (``IntegratorOptions(jit=True)``, through the disk cache of ``lionmpc.codegen``;
  compilation happens in the warm-up, which is not timed);
* ``jit,no calc_ic``: (30 s plant step only) ``idas+jit`` without IDAS's own
  consistent initialization (``extra={"calc_ic": False}``; the Simulator makes z
  consistent before every step anyway);
* ``radau E``: (30 s plant step only) the code-generated full-Newton Radau IIA stepper,
  degree 3, ``E`` finite elements per 30 s, compiled (``lionmpc.codegen.radau_step``);
* ``sradau``: the compiled simplified-Newton Radau IIA method (one Jacobian and one
  real + one complex static-pivot sparse LU per step, 4 unrolled iterations, RADAU5
  step-size control at tolerance 1e-5): ``lionmpc.codegen.protocol.compiled_cc`` for the 3C
  charge, ``lionmpc.codegen.CompiledSimulator`` for the 30 s plant step (no CC-CV).

Workloads: full 63 A/m^2 (3C) charge SOC 0 % -> 4.2 V (``simulate_cc``, output every
10 s), CC-CV to C/20, one 30 s plant step from a mid-charge state (at the same input,
and after an input change 63 -> 60 A/m^2 as in a closed loop). ``sradau 1e-4`` is the
compiled Radau at tolerance 1e-4 (its errors are printed). Printed: median, p95
and max [ms] and the ratio of medians against ``idas``; the accuracy of every variant
against IDAS at tolerance 1e-10 on the same model (max |dV|) and against the converged
PyBaMM DFN reference of tests/data (V RMS / max from t = 30 s). ``--pybamm`` also times
PyBaMM's DFN (IDAKLU, default mesh, solve only, in this process) and prints the ratios.
``--factorizations`` first times, in isolation, the factorization of the Newton matrices
(102 unknowns ``gamma / h M - J`` of one stage or BDF step, and the 306 of the full
3-stage Radau system) with CasADi's CSparse LU, sparse QR and LAPACK LU, SciPy's splu
and dense LU, and the static-pivot SX LU of ``lionmpc.codegen.sparse_lu`` compiled
(the real block and the complex one of the simplified Newton): the floor.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lionmpc.codegen.cache import FunctionCache
from lionmpc.codegen.plant import CompiledSimulator, RadauSettings, p2d_pivot_point
from lionmpc.codegen.protocol import compiled_cc
from lionmpc.codegen.radau import radau_step
from lionmpc.models.p2d import P2DCell, P2DDiscretization, simulate_cc, simulate_cccv
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.studies._report import median_time

REF = IntegratorOptions(abstol=1e-10, reltol=1e-10, max_num_steps=200000)
DATA = Path(__file__).resolve().parents[1] / "tests" / "data"


def _interleaved(funs: dict[str, Callable[[], object]], repeats: int
                 ) -> dict[str, dict[str, float]]:
    """Median, p95, max [s] of each function; the functions are called in turn in every
    repeat, so that the load of the machine affects all alike (fair ratios)."""
    for fun in funs.values():
        fun()  # warm-up: builds (and compiles) the integrators
    ts: dict[str, list[float]] = {k: [] for k in funs}
    for _ in range(repeats):
        for k, fun in funs.items():
            t0 = time.perf_counter()
            fun()
            ts[k].append(time.perf_counter() - t0)
    return {k: {"median": statistics.median(v), "p95": float(np.percentile(v, 95)),
                "max": max(v)} for k, v in ts.items()}


def _pybamm_error(sol) -> tuple[float, float]:
    import pandas as pd

    ref = pd.read_csv(DATA / "pybamm_charge_63.csv")
    t_ref = ref["Time [s]"].to_numpy()
    t = t_ref[(t_ref >= 30.0) & (t_ref <= min(t_ref[-1], sol.t[-1]))]
    dv = np.interp(t, sol.t, sol.V) - np.interp(t, t_ref, ref["Cell voltage [V]"])
    return 1e3 * float(np.sqrt(np.mean(dv ** 2))), 1e3 * float(np.max(np.abs(dv)))


def factorization_floor(cell: P2DCell, x: np.ndarray, z: np.ndarray, n: int = 200) -> None:
    """Print the factorization times of the Newton matrices at a mid-charge state."""
    import casadi as ca
    import scipy.linalg as sl
    import scipy.sparse as sp
    import scipy.sparse.linalg as spl

    from lionmpc.codegen.sparse_lu import factorize, pivot_order
    from lionmpc.codegen.stepper import radau_iia_tableau

    dae = cell.dae
    tab = radau_iia_tableau()
    w = ca.vertcat(dae.x, dae.z)
    Jf = ca.Function("J", [dae.x, dae.z, dae.u],
                     [ca.jacobian(ca.vertcat(dae.ode, dae.alg), w)])
    J = Jf(x, z, 63.0)
    Jd = np.asarray(ca.DM(J).full())
    nx, nn = dae.nx, dae.nx + dae.nz
    h = 30.0
    Msel = np.r_[np.ones(nx), np.zeros(dae.nz)]
    pattern = J.sparsity() + ca.Sparsity.diag(nn)
    E1 = ca.DM(pattern, 0) + ca.DM(np.diag(tab["gamma"] / h * Msel)) - ca.DM(J)
    E1 = ca.project(E1, pattern)
    B = ca.DM(np.kron(np.eye(3), np.diag(Msel)) - h * np.kron(tab["A"], Jd))
    B = ca.sparsify(B)
    rows = []
    for label, M in (("102 (gamma/h M - J)", E1), ("306 (full Radau system)", B)):
        for plugin in ("csparse", "qr", "lapacklu"):
            ls = ca.Linsol("ls", plugin, M.sparsity())
            ls.sfact(M)
            rows.append((label, f"CasADi Linsol {plugin} nfact",
                         median_time(lambda ls=ls, M=M: ls.nfact(M), repeats=n)))
        Ms = sp.csc_matrix(np.asarray(M.full()))
        rows.append((label, "SciPy splu", median_time(lambda Ms=Ms: spl.splu(Ms), repeats=n)))
        Md = np.asarray(M.full())
        rows.append((label, "SciPy dense lu_factor",
                     median_time(lambda Md=Md: sl.lu_factor(Md), repeats=n)))
    Js = ca.SX.sym("J", J.sparsity())
    Mdg = ca.diag(ca.SX(ca.DM(Msel)))
    negJ = ca.project(-Js, pattern)
    r_, c_ = pivot_order(np.asarray(E1.full()))
    lu1 = factorize(ca.project(tab["gamma"] / h * Mdg, pattern) + negJ, None, r_, c_)
    lu2 = factorize(ca.project(tab["alpha"] / h * Mdg, pattern) + negJ,
                    -tab["beta"] / h * Mdg, r_, c_)
    outs = []  # every factor entry (real and imaginary parts): nothing is pruned
    for lu in (lu1, lu2):
        entries = [e for row in lu.lower for _, e in row] + [
            e for row in lu.upper for _, e in row] + list(lu.inv_pivot)
        outs += [part for e in entries for part in e if part is not None]
    f = ca.Function("static_lu_pair", [Js], [ca.vertcat(*outs)])
    fc = FunctionCache().compile(f, ())
    rows.append(("102 real + 102 complex", "static-pivot SX LU, compiled "
                 f"({f.n_instructions()} instructions, nnz(L+U) {lu1.nnz})",
                 median_time(lambda: fc(J), repeats=n)))
    print(f"\nfactorization floor (median of {n}, machine loaded: compare within the table)")
    for label, what, tm in rows:
        print(f"  {label:24s} {what:62s} {1e6 * tm:9.1f} us")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--pybamm", action="store_true", help="also time PyBaMM's DFN")
    ap.add_argument("--factorizations", action="store_true",
                    help="time the Newton-matrix factorizations in isolation first")
    ap.add_argument("--elements", type=int, nargs="*", default=[1],
                    help="Radau finite elements per 30 s step to time")
    args = ap.parse_args(argv)
    cell = P2DCell(discretization=P2DDiscretization(n_p=3, n_s=3, n_n=3, solid="full",
                                                    n_r=10))
    dae = cell.dae
    variants = {"idas": DEFAULT_OPTIONS,
                "idas+jit": dataclasses.replace(DEFAULT_OPTIONS, jit=True)}
    if not FunctionCache().available:
        print("no working C compiler: the compiled variants run uncompiled")
    ref_cc = simulate_cc(cell, 63.0, 0.0, v_max=4.2, dt_out=1.0, options=REF)
    x, z = simulate_cc(cell, 63.0, 0.0, t_max=300.0).final_state
    z = dae.consistent_algebraic(x, [63.0], z)
    if args.factorizations:
        factorization_floor(cell, x, z)
    x_ref, z_ref = Simulator(dae, 30.0, REF).step(x, z, [63.0])
    v_ref = dae.evaluate_outputs(x_ref, z_ref, [63.0])["V"]
    # a closed loop's step: the input changes at the interval start (63 -> 60 A/m^2)
    x_ch, z_ch = Simulator(dae, 30.0, REF).step(x, z, [60.0])
    v_ch = dae.evaluate_outputs(x_ch, z_ch, [60.0])["V"]
    i_cut = cell.params.one_c_current / 20.0
    charge, cccv, steps, changes = {}, {}, {}, {}
    for name, opts in variants.items():
        charge[name] = lambda o=opts: simulate_cc(cell, 63.0, 0.0, v_max=4.2, options=o)
        cccv[name] = lambda o=opts: simulate_cccv(cell, 63.0, 4.2, 0.0, i_cut=i_cut,
                                                  options=o)
        sim = Simulator(dae, 30.0, opts)
        steps[name] = lambda s=sim: s.step(x, z, [63.0])
        changes[name] = lambda s=sim: s.step(x, z, [60.0])
        xc, zc = sim.step(x, z, [60.0])
        dv_ch = 1e3 * abs(dae.evaluate_outputs(xc, zc, [60.0])["V"] - v_ch)
        sol = simulate_cc(cell, 63.0, 0.0, v_max=4.2, dt_out=1.0, options=opts)
        t = ref_cc.t[ref_cc.t <= sol.t[-1]]
        dv_idas = 1e3 * float(np.max(np.abs(np.interp(t, sol.t, sol.V)
                                            - np.interp(t, ref_cc.t, ref_cc.V))))
        rms, mx = _pybamm_error(sol)
        xs, zs = sim.step(x, z, [63.0])
        dv_step = 1e3 * abs(dae.evaluate_outputs(xs, zs, [63.0])["V"] - v_ref)
        print(f"[{name}] accuracy: 3C charge max |dV| vs IDAS 1e-10 {dv_idas:.4f} mV, "
              f"cut-off at {sol.t[-1]:.4f} s, "
              f"vs PyBaMM reference RMS {rms:.3f} / max {mx:.3f} mV; 30 s step |dV| vs "
              f"IDAS 1e-10 {dv_step:.5f} mV, after 63 -> 60 A/m^2 {dv_ch:.5f} mV")
    no_ic = dataclasses.replace(variants["idas+jit"], extra={**DEFAULT_OPTIONS.extra,
                                                              "calc_ic": False})
    sim = Simulator(dae, 30.0, no_ic)
    steps["jit,no calc_ic"] = lambda s=sim: s.step(x, z, [63.0])
    xs, zs = sim.step(x, z, [63.0])
    print(f"[jit,no calc_ic] accuracy: 30 s step |dV| vs IDAS 1e-10 "
          f"{1e3 * abs(dae.evaluate_outputs(xs, zs, [63.0])['V'] - v_ref):.5f} mV")
    for label, tol in (("sradau", 1e-5), ("sradau 1e-4", 1e-4)):
        settings = RadauSettings(abstol=tol, reltol=tol)
        charge[label] = lambda s=settings: compiled_cc(cell, 63.0, 0.0, v_max=4.2, settings=s)
        sol = compiled_cc(cell, 63.0, 0.0, v_max=4.2, dt_out=1.0, settings=settings)
        t = ref_cc.t[ref_cc.t <= sol.t[-1]]
        dv_idas = 1e3 * float(np.max(np.abs(np.interp(t, sol.t, sol.V)
                                            - np.interp(t, ref_cc.t, ref_cc.V))))
        rms, mx = _pybamm_error(sol)
        csim = CompiledSimulator(dae, 30.0, p2d_pivot_point(cell), settings)
        steps[label] = lambda s=csim: s.step(x, z, [63.0])
        changes[label] = lambda s=csim: s.step(x, z, [60.0])
        c0 = csim.stats.calls
        xs, zs = csim.step(x, z, [63.0])
        c1 = csim.stats.calls
        xc, zc = csim.step(x, z, [60.0])
        c2 = csim.stats.calls
        dv_step = 1e3 * abs(dae.evaluate_outputs(xs, zs, [63.0])["V"] - v_ref)
        dv_ch = 1e3 * abs(dae.evaluate_outputs(xc, zc, [60.0])["V"] - v_ch)
        print(f"[{label}] accuracy: 3C charge max |dV| vs IDAS 1e-10 {dv_idas:.4f} mV, "
              f"vs PyBaMM reference RMS {rms:.4f} / max {mx:.3f} mV, cut-off at "
              f"{sol.t[-1]:.4f} s (IDAS 1e-10: {ref_cc.t[-1]:.4f} s), {sol.stats}; 30 s "
              f"step |dV| vs IDAS 1e-10 {dv_step:.5f} mV ({c1 - c0} compiled calls), after "
              f"63 -> 60 A/m^2 {dv_ch:.5f} mV ({c2 - c1} calls)")
    cache = FunctionCache()
    for e in args.elements:
        step = cache.compile(radau_step(dae, 30.0, e, 3, name=f"bench_radau{e}"), ())
        xs, zs, res = step(x, z, 63.0)
        dv = 1e3 * abs(dae.evaluate_outputs(np.asarray(xs).ravel(), np.asarray(zs).ravel(),
                                            [63.0])["V"] - v_ref)
        steps[f"radau {e}"] = lambda s=step: s(x, z, 63.0)
        print(f"[radau {e}] accuracy: 30 s step |dV| vs IDAS 1e-10 {dv:.5f} mV "
              f"(collocation residual {float(res):.1e})")
    rows: dict[str, dict[str, dict[str, float]]] = {k: {} for k in {**steps, **charge}}
    for wl, funs, n in (("3C charge", charge, args.repeats),
                        ("CC-CV to C/20", cccv, max(3, args.repeats // 4)),
                        ("30 s step", steps, 5 * args.repeats),
                        ("30 s, 63->60", changes, 5 * args.repeats)):
        for k, st in _interleaved(funs, n).items():
            rows[k][wl] = st
    base = rows["idas"]
    jit = rows["idas+jit"]
    print(f"\n{'variant':15s} {'workload':15s} {'median':>9s} {'p95':>9s} {'max':>9s} "
          f"{'idas/this':>10s} {'jit/this':>9s}   [ms; machine loaded by other jobs: "
          "compare ratios]")
    for name, r in rows.items():
        for wl, s in r.items():
            print(f"{name:15s} {wl:15s} {1e3 * s['median']:9.3f} {1e3 * s['p95']:9.3f} "
                  f"{1e3 * s['max']:9.3f} {base[wl]['median'] / s['median']:10.2f} "
                  f"{jit[wl]['median'] / s['median']:9.2f}")
    if args.pybamm:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import pybamm_reference as pr

        full = pr.time_full_charge(None, max(3, args.repeats // 4))
        stepping = pr.time_stepping(None)
        for wl, p in (("3C charge", full), ("30 s step", stepping),
                      ("30 s, 63->60", stepping)):
            for name, r in rows.items():
                if wl in r:
                    print(f"PyBaMM DFN (IDAKLU, default mesh, CasADi functions not JIT) "
                          f"{wl}: {1e3 * p['median_s']:.2f} ms; "
                          f"PyBaMM/{name} {p['median_s'] / r[wl]['median']:.2f}")


if __name__ == "__main__":
    main()
