"""Thin-film NMPC timing (paper Table III, Formulation III) on this machine.

Every case runs the same 50-step closed loop (the study's plant, W + 10 %, state
feedback) in this process, one after the other:

* ``shooting``: ``ThinFilmStudy(jit=False)``, the paper's method (the study's default
  until the compiled step became it), single shooting over IDAS with CasADi's sqpmethod;
* ``jit``: the study's default, the compiled step (collocation, the whole sqpmethod/qrqp
  solver compiled, one call per step, a failed compiled solve redone uncompiled);
* ``jit, no compiler``: the same Function run in CasADi's virtual machine (what a
  machine without gcc gets);
* ``jit, check off``: ``jit`` without the controller's prediction check (an IDAS
  simulation of the first interval after every solve: most of ``NMPC.step`` here);
* ``ipopt``: ``shooting`` with IPOPT instead of sqpmethod (the earlier baseline).

Then the named case ``soft z bound`` (:data:`SOFT`): I_max 2 with a soft ``z <= 0.46`` V
bound, 40 steps, prediction check off, for ``shooting``, ``jit`` and ``jit=False`` (the
same collocation/sqpmethod uncompiled): per case the failed solves (steps and status),
the NMPC fallback steps, the compiled solves redone uncompiled and |dU| against the
shooting and between jit and jit=False (which must be equal: ``NMPCConfig.jit`` changes
only the speed). Measured: one qrqp failure (step 36, KKT stationarity 0.0226) in both
collocation loops, redone uncompiled in the jit loop, failing there too, so the NMPC
fallback at step 36 in both; shooting failed at step 24; jit vs jit=False 0.0, vs
shooting 3.5e-7.

Printed per case: the NLP solve time per step (``StepSolution.solve_time``, the study's
"NMPC step") as median, p95 and max, the whole ``NMPC.step`` (solve + prediction check
with IDAS) median, the ratios of the medians against shooting, the largest |dU| of
the applied current against shooting's divided by I_max, the largest |dy| of the
plant's trajectory and the fallback count. With ``--accuracy``, the plans of shooting
and of the jit step at every state of shooting's loop are compared with two tight
references, both sqpmethod at tol 1e-12: single shooting over IDAS at 1e-12, and
collocation of degree 9 x 2 elements (IPOPT at 1e-12 was not one: its barrier leaves a move
at the zero bound 4e-8 inside and shifts the others by 1.4e-6 x I_max). Their "Search
direction too small" stops (they cannot go below round-off) are counted, not rejected.
Also with ``--accuracy``: shooting at tightened tolerances (sqpmethod tol 1e-10 and
1e-12, and 1e-10 with IDAS at 1e-10) at the same states, with their time against
shooting's and their failures (the numbers of the study's default decision,
:mod:`lionmpc.studies.thinfilm`).

    python benchmarks/bench_thinfilm.py [--accuracy]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from lionmpc.codegen import FunctionCache
from lionmpc.control import NMPC, run_closed_loop
from lionmpc.control.compiled import CompiledCollocation
from lionmpc.models.simulator import IntegratorOptions, Simulator
from lionmpc.models.thinfilm import ThinFilmParameters, thin_film_initial_state, thin_film_model
from lionmpc.studies._report import fmt_time, median_time
from lionmpc.studies.thinfilm import PAPER_OPTIMIZATION_S, PAPER_SIMULATION_S, ThinFilmStudy

STUDY = ThinFilmStudy()  # the default: jit
SHOOTING = ThinFilmStudy(jit=False)
PARAMS = ThinFilmParameters()
MODEL = thin_film_model(PARAMS, name="thinfilm_model")
PLANT = thin_film_model(PARAMS.replace(W=PARAMS.W * STUDY.W_mismatch), name="thinfilm_plant")


def controller(case: str, I_max: float) -> NMPC:
    cfg = SHOOTING.config(I_max)
    if case == "ipopt":
        return NMPC(MODEL, dataclasses.replace(cfg, solver="ipopt"))
    if case == "shooting":
        return NMPC(MODEL, cfg)
    fast = STUDY.config(I_max)
    if case == "jit, check off":
        fast = dataclasses.replace(fast, prediction_check="off")
    ctrl = NMPC(MODEL, fast)
    if case == "jit, no compiler":
        ctrl.transcription = CompiledCollocation(
            MODEL, ctrl.problem, cache=FunctionCache(compiler="lionmpc-no-such-compiler"))
    return ctrl


def closed_loop(case: str, I_max: float) -> dict:
    ctrl = controller(case, I_max)
    step, step_times = ctrl.step, []

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        out = step(*args, **kwargs)
        step_times.append(time.perf_counter() - t0)
        return out

    ctrl.step = timed
    x0, z0 = thin_film_initial_state(PLANT, STUDY.y0)
    plant = Simulator(PLANT, STUDY.dt, substeps=STUDY.substeps)
    res = run_closed_loop(ctrl, plant, x0, z0, STUDY.n_steps, u0=0.0)
    st = res.solve_time
    return {"res": res, "median": float(np.median(st)), "p95": float(np.percentile(st, 95)),
            "max": float(st.max()), "step": float(np.median(step_times)),
            "fallbacks": int(res.fallback.sum())}


#: the named soft-bound case: (I_max, output bounds, closed-loop steps)
SOFT = (2.0, {"z": (-np.inf, 0.46)}, 40)


def soft_bound_case() -> None:
    """The ``soft z bound`` loops (module docstring): failures, fallbacks, redone solves."""
    I_max, bounds, n = SOFT
    base = dataclasses.replace(SHOOTING.config(I_max), output_bounds=bounds,
                               prediction_check="off")
    fast = dataclasses.replace(STUDY.config(I_max), output_bounds=bounds,
                               prediction_check="off")
    x0, z0 = thin_film_initial_state(PLANT, STUDY.y0)
    runs = {}
    print(f"soft z bound: I_max {I_max:g}, z <= {bounds['z'][1]:g} V, {n} steps, "
          "prediction check off")
    for case, cfg in (("shooting", base), ("jit", fast),
                      ("jit=False", dataclasses.replace(fast, jit=False))):
        ctrl = NMPC(MODEL, cfg)
        res = run_closed_loop(ctrl, Simulator(PLANT, STUDY.dt), x0, z0, n, u0=0.0)
        runs[case] = res
        failed = [k for k in range(n) if not res.success[k]]
        redone = getattr(ctrl.transcription, "redone", 0)
        why = sorted({res.status[k].rsplit(": ", 1)[-1] for k in failed})
        print(f"  {case:10s} failed solves at {failed} ({why}), NMPC fallback at "
              f"{np.flatnonzero(res.fallback).tolist()}, redone uncompiled {redone}, "
              f"median solve {fmt_time(float(np.median(res.solve_time)))}")
    ref = runs["shooting"].u
    print(f"  max |dU|: jit vs shooting {np.abs(runs['jit'].u - ref).max():.1e}, jit=False "
          f"vs shooting {np.abs(runs['jit=False'].u - ref).max():.1e}, jit vs jit=False "
          f"{np.abs(runs['jit'].u - runs['jit=False'].u).max():.1e} (plans "
          f"{np.abs(runs['jit'].plan - runs['jit=False'].plan).max():.1e})")


def accuracy(I_max: float, shooting_run) -> None:
    """Plans at every state of shooting's loop against two tight references; also
    shooting with tightened tolerances (the alternative to the compiled step as the
    study's accurate default, ``lionmpc.studies.thinfilm``): their |dU|, median solve
    time against shooting's re-solve at tol 1e-8, and unsuccessful solves."""
    base = dataclasses.replace(SHOOTING.config(I_max), prediction_check="off")
    tight = IntegratorOptions(abstol=1e-12, reltol=1e-12)
    solvers = {
        "ref shooting": NMPC(MODEL, dataclasses.replace(base, integrator=tight, tol=1e-12,
                                                        max_iter=500)),
        "ref collocation": NMPC(MODEL, dataclasses.replace(
            base, transcription="collocation", collocation_degree=9, collocation_elements=2,
            tol=1e-12)),
        "jit": NMPC(MODEL, dataclasses.replace(STUDY.config(I_max), prediction_check="off")),
        "shooting tol 1e-8": NMPC(MODEL, base),
        "shooting tol 1e-10": NMPC(MODEL, dataclasses.replace(base, tol=1e-10)),
        "shooting tol 1e-12": NMPC(MODEL, dataclasses.replace(base, tol=1e-12)),
        "shooting tol 1e-10, IDAS 1e-10": NMPC(MODEL, dataclasses.replace(
            base, tol=1e-10, integrator=IntegratorOptions(abstol=1e-10, reltol=1e-10))),
    }
    plans = {k: [] for k in solvers}
    times = {k: [] for k in solvers}
    warm = dict.fromkeys(solvers)
    stops = dict.fromkeys(solvers, 0)
    res = shooting_run
    for k in range(res.n_steps):
        u_prev = np.zeros(1) if k == 0 else res.u[k - 1]
        v_set = solvers["jit"].problem.setpoint_horizon(res.t[k])
        for name, ctrl in solvers.items():
            sol = ctrl.transcription.solve(res.x[k], res.z[k], u_prev, v_set, warm=warm[name])
            warm[name] = sol
            stops[name] += not sol.success
            plans[name].append(sol.U[:, 0])
            times[name].append(sol.solve_time)
    P = {k: np.array(v) for k, v in plans.items()}
    P["shooting"] = res.plan[:, :, 0]
    r1, r2 = P["ref shooting"], P["ref collocation"]
    print(f"  plans at shooting's states, max |dU| / I_max: references against each "
          f"other {np.abs(r1 - r2).max() / I_max:.1e} (unsuccessful stops: shooting "
          f"{stops['ref shooting']}, collocation {stops['ref collocation']}; jit "
          f"{stops['jit']})")
    t_ref = float(np.median(times["shooting tol 1e-8"]))
    for name in ("shooting", "jit", *(n for n in solvers if n.startswith("shooting "))):
        extra = "" if name == "shooting" else (
            f"; median solve {float(np.median(times[name])) / t_ref:.3f} x shooting's, "
            f"unsuccessful {stops[name]}")
        print(f"    {name:30s} vs ref shooting {np.abs(P[name] - r1).max() / I_max:.1e}, "
              f"vs ref collocation {np.abs(P[name] - r2).max() / I_max:.1e}{extra}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--accuracy", action="store_true", help="compare plans with tight "
                    "references at every state of shooting's loop (slower)")
    args = ap.parse_args()
    sim = Simulator(PLANT, STUDY.dt)
    x0, z0 = thin_film_initial_state(PLANT, STUDY.y0)
    t_sim = median_time(lambda: sim.step(x0, z0, [2.0]), repeats=200)
    print("Thin-film NMPC (Formulation III, p = m = 3, dt = 100 s), 50 closed-loop steps, "
          "solve time per step")
    print(f"{'case':26s} {'median':>9s} {'p95':>9s} {'max':>9s} {'step':>9s} "
          f"{'vs shoot':>10s} {'vs paper':>9s} {'|dU|/Imax':>9s} {'|dy|':>8s} {'fb':>3s}")
    for I_max in STUDY.I_max:
        runs = {case: closed_loop(case, I_max)
                for case in ("shooting", "jit", "jit, no compiler", "jit, check off", "ipopt")}
        ref = runs["shooting"]
        for case, r in runs.items():
            du = np.abs(r["res"].u - ref["res"].u).max() / I_max
            dy = np.abs(r["res"].output("y") - ref["res"].output("y")).max()
            print(f"I_max={I_max:g} {case:18s} {fmt_time(r['median']):>9s} "
                  f"{fmt_time(r['p95']):>9s} {fmt_time(r['max']):>9s} "
                  f"{fmt_time(r['step']):>9s} {r['median'] / ref['median']:>10.4f} "
                  f"{PAPER_OPTIMIZATION_S / r['median']:>8.0f}x {du:>9.1e} {dy:>8.1e} "
                  f"{r['fallbacks']:>3d}")
        if args.accuracy:
            accuracy(I_max, ref["res"])
    soft_bound_case()
    print("step: the whole NMPC.step (solve + the prediction check, IDAS at 1e-8), median")
    print(f"one simulation call (100 s, IDAS): {fmt_time(t_sim)}  "
          f"(paper {PAPER_SIMULATION_S * 1e3:.1f} ms: {PAPER_SIMULATION_S / t_sim:.0f}x faster)")


if __name__ == "__main__":
    main()
