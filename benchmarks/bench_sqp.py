"""The SQP transcription against IPOPT collocation, in one process, on the same loops.

For P2D Formulations IV, V (charges to 99.5 % SOC) and VI (the servo run) the same closed
loop (study plant, controller model, state map) is run with

* ``collocation``: direct Radau collocation + IPOPT (the study's default),
* ``sqp``: the converged Gauss-Newton SQP (``transcription="sqp"``),
* (VI only) ``coll-hard``: IPOPT collocation with hard output bounds (inactive there):
  IPOPT's soft problem stops up to 1e-2 A/m^2 from VI's flat optimum (its convergence
  test is relative to the 1e6 slack multipliers), the hard one does not;
* ``rti``: real-time iterations (``rti=True``; the step time is the feedback delay, the
  preparation done after the feedback is reported beside it);
* ``sqp-jit``, ``rti-jit``: the same with ``jit=True`` (the SQP's Functions compiled
  through the disk cache ``$LIONMPC_CACHE_DIR``; the build/compile time of each
  controller is printed: cold the first time, a cache load later; ``--cold`` compiles
  into a fresh temporary cache);
* ``sqp-jit+plant``: ``sqp-jit`` with the plant's IDAS compiled as well (the same
  settings, so the same plant to round-off): the whole loop's time with both halves
  compiled;

and prints per variant the median, p95, p99 and max step (solve) time, the whole loop's
wall time, the ratios against collocation, max |dU| against collocation per step
[A/m^2] and, for RTI, its deviation from the converged closed loop (current [A/m^2],
SOC [%], plant V_max [V]). Then: the SQP step time against p = 2..16 (Formulation IV,
m = 1, a warm-started step at 50 % SOC) with the fitted exponent t ~ p^k, for SQP (also
``jit=True``: each p compiles once, ~30-40 s) and collocation; the QP solvers (qpOASES
against HPIPM) on the same QPs; a thin-film step.

The machine may be loaded: compare the ratios (all variants run in this process).

    python benchmarks/bench_sqp.py [--quick] [--skip-loops] [--cold] [--forms IV,V,VI]
    python benchmarks/bench_sqp.py --stress [SPEC] [--points "8,8,10;2,1,60"] [--rounds 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time

import numpy as np

from lionmpc.codegen import CACHE_ENV
from lionmpc.control import NMPC, NMPCConfig, run_closed_loop
from lionmpc.control.sqp import SQPTranscription
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.models.thinfilm import ThinFilmParameters, thin_film_initial_state, thin_film_model
from lionmpc.studies.p2d_nmpc import VI_DURATION_S, P2DStudy

VARIANTS = {"collocation": {"transcription": "collocation"},
            "sqp": {"transcription": "sqp"},
            "sqp-jit": {"transcription": "sqp", "jit": True},
            "rti": {"transcription": "sqp", "rti": True},
            "rti-jit": {"transcription": "sqp", "rti": True, "jit": True},
            # the same converged SQP, the plant's IDAS compiled too (same settings and
            # accuracy, IntegratorOptions(jit=True)): the whole loop's other half
            "sqp-jit+plant": {"transcription": "sqp", "jit": True, "plant_jit": True},
            # the plant on the compiled Radau IIA stepper (lionmpc.codegen.CompiledSimulator,
            # RadauSettings(): tolerance 1e-5, as accurate as the IDAS default; opt-in)
            "sqp-jit+radau": {"transcription": "sqp", "jit": True, "plant_radau": True}}


def loop(study: P2DStudy, cells: tuple, form: str, n_steps: int, **changes: object):
    plant_cell, model_cell = cells
    changes = dict(changes)
    plant_jit = bool(changes.pop("plant_jit", False))
    plant_radau = bool(changes.pop("plant_radau", False))
    cfg = dataclasses.replace(study.config(form), **changes)
    t_build = time.perf_counter()
    ctrl = NMPC(model_cell.dae, cfg)
    if plant_radau:
        from lionmpc.codegen.plant import CompiledSimulator, RadauSettings

        plant = CompiledSimulator(plant_cell.dae, study.dt, plant_cell.dae.operating_point,
                                  RadauSettings(), substeps=study.substeps)
    else:
        plant = Simulator(plant_cell.dae, study.dt, dataclasses.replace(DEFAULT_OPTIONS,
                                                                        jit=plant_jit),
                          substeps=study.substeps)
    x0, z0 = plant_cell.initial_state(study.soc0)
    stop = None
    if form in ("IV", "V"):
        def stop(y: dict[str, float]) -> bool:
            return y["SOC"] >= study.soc_stop
    prep: list[float] = []
    if changes.get("jit"):
        print(f"    {form} {changes}: controller built (compiled/loaded) in "
              f"{time.perf_counter() - t_build:.1f} s", flush=True)
    if changes.get("rti"):
        tr = ctrl.transcription
        solve = tr.solve

        def timed(*a, **k):
            sol = solve(*a, **k)
            prep.append(getattr(sol, "preparation_time", np.nan))
            return sol
        tr.solve = timed  # type: ignore[method-assign]
    t0 = time.perf_counter()
    res = run_closed_loop(ctrl, plant, x0, z0, n_steps, u0=0.0, stop=stop,
                          estimator=P2DStateMap(plant_cell, model_cell))
    return res, time.perf_counter() - t0, np.array(prep)


def stats(t: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(t)), "p95": float(np.percentile(t, 95)),
            "p99": float(np.percentile(t, 99)), "max": float(np.max(t))}


def closed_loops(study: P2DStudy, cells: tuple, quick: bool,
                 forms: tuple[str, ...] = ("IV", "V", "VI")) -> None:
    print("closed loops (step = NMPC solve time; RTI: feedback delay) [ms]")
    print("(p99w: p99 of the steps after the first, which starts cold; loop: the whole "
          "loop step, estimate + NMPC solve + prediction check + plant, median)")
    print(f"{'form':4s} {'variant':13s} {'steps':>5s} {'median':>8s} {'p95':>8s} {'p99':>8s} "
          f"{'p99w':>8s} {'max':>8s} {'loop':>7s} {'loop s':>7s} {'med/coll':>8s} "
          f"{'loop/coll':>9s} {'max|dU|':>9s} {'fallbk':>6s}")
    for form in forms:
        n = round((300.0 if quick else VI_DURATION_S) / study.dt) if form == "VI" else (
            10 if quick else round(study.t_max / study.dt))
        variants = dict(VARIANTS)
        if form == "VI":  # the flat servo optimum: IPOPT's hard-bound solve as well
            variants["coll-hard"] = {"transcription": "collocation", "soft_constraints": False}
        runs = {name: loop(study, cells, form, n, **ch) for name, ch in variants.items()}
        ref, t_ref, _ = runs["collocation"]
        s_ref = stats(ref.solve_time)
        for name, (res, wall, prep) in runs.items():
            s = stats(res.solve_time)
            k = min(res.n_steps, ref.n_steps)
            du = float(np.max(np.abs(res.u[:k] - ref.u[:k])))
            p99w = float(np.percentile(res.solve_time[1:], 99))
            print(f"{form:4s} {name:13s} {res.n_steps:5d} {1e3 * s['median']:8.2f} "
                  f"{1e3 * s['p95']:8.2f} {1e3 * s['p99']:8.2f} {1e3 * p99w:8.2f} "
                  f"{1e3 * s['max']:8.2f} {1e3 * np.median(res.step_time):7.2f} "
                  f"{wall:7.2f} {s['median'] / s_ref['median']:8.3f} {wall / t_ref:9.3f} "
                  f"{du:9.2e} {int(res.fallback.sum()):6d}")
            if name.startswith("rti") and prep.size:
                print(f"{'':16s} RTI preparation (after the feedback): median "
                      f"{1e3 * np.nanmedian(prep):.2f} ms, max {1e3 * np.nanmax(prep):.2f} ms")
        if "coll-hard" in runs:
            hard = runs["coll-hard"][0]
            k = min(hard.n_steps, runs["sqp"][0].n_steps)
            print(f"{'':16s} max |dU| sqp vs IPOPT collocation with hard bounds: "
                  f"{np.max(np.abs(runs['sqp'][0].u[:k] - hard.u[:k])):.2e} A/m^2")
        conv, rti = runs["sqp"][0], runs["rti"][0]
        k = min(conv.n_steps, rti.n_steps)
        soc_c, soc_r = conv.output("SOC")[:k], rti.output("SOC")[:k]
        vd_c, vd_r = conv.y_dense[:, conv.output_names.index("V")], rti.y_dense[
            :, rti.output_names.index("V")]
        print(f"{'':16s} RTI vs converged SQP: max |dI| "
              f"{np.max(np.abs(conv.u[:k] - rti.u[:k])):.3g} A/m^2, max |dSOC| "
              f"{np.max(np.abs(soc_c - soc_r)):.3g} %, plant V_max "
              f"{vd_c.max():.5f} / {vd_r.max():.5f} V (diff {1e3 * (vd_r.max() - vd_c.max()):+.3f}"
              f" mV), steps {conv.n_steps} / {rti.n_steps}")


def _step_time(model, cfg: NMPCConfig, x0, z0, reps: int) -> float:
    ctrl = NMPC(model, cfg)
    u = np.array([cfg.u_bounds[1]])
    ctrl.step(0.0, x0, z0, u)
    ts = []
    for k in range(reps):
        mv = ctrl.step(cfg.dt * (k + 1), x0, z0, u)
        ts.append(mv.solution.solve_time)
    return float(np.median(ts))


def p_scaling(study: P2DStudy, cells: tuple, quick: bool) -> None:
    model_cell = cells[1]
    x0, z0 = model_cell.initial_state(50.0)
    ps = [2, 4, 8] if quick else [2, 4, 8, 12, 16]
    print("step time against p (Formulation IV, m = 1, SOC 50 %, warm) [ms]")
    out = {}
    for name, changes in (("sqp", {"transcription": "sqp"}),
                          ("sqp-jit", {"transcription": "sqp", "jit": True}),
                          ("collocation", {"transcription": "collocation"})):
        ts = []
        for p in ps:
            cfg = dataclasses.replace(study.config("IV"), p=p, prediction_check="off",
                                      **changes)
            ts.append(_step_time(model_cell.dae, cfg, x0, z0, 3 if quick else 5))
        k = np.polyfit(np.log(ps), np.log(ts), 1)[0]
        out[name] = ts
        print(f"  {name:11s} " + " ".join(f"p={p}: {1e3 * t:7.2f}" for p, t in zip(ps, ts,
                                                                            strict=True))
              + f"   exponent {k:.2f}", flush=True)
    for name in ("sqp", "sqp-jit"):
        print(f"  ratio coll/{name} " + " ".join(f"{c / s:6.2f}" for c, s in zip(
            out["collocation"], out[name], strict=True)))


def qp_solvers(study: P2DStudy, cells: tuple) -> None:
    _, model_cell = cells
    x0, z0 = model_cell.initial_state(60.0)
    cfg = dataclasses.replace(study.config("V"), transcription="sqp")
    res = {}
    for qp in ("qpoases", "hpipm"):
        try:
            tr = SQPTranscription(model_cell.dae, cfg.resolve(model_cell.dae), qp_solver=qp)
        except RuntimeError as exc:
            print(f"  {qp}: not available ({str(exc).splitlines()[-1][:80]})")
            continue
        v = cfg.resolve(model_cell.dae).setpoint_horizon(0.0)
        sol = tr.solve(x0, z0, np.zeros(1), v)
        ts = []
        for _ in range(5):
            s2 = tr.solve(x0, z0, np.zeros(1), v, warm=sol)
            ts.append(s2.qp_time / max(s2.iterations, 1))
        res[qp] = (float(np.median(ts)), sol.U[0, 0], sol.status)
        print(f"  {qp:8s} QP time per iteration {1e6 * res[qp][0]:8.1f} us, U_0 = "
              f"{res[qp][1]:.6f} A/m^2 ({res[qp][2]})")


def thin_film() -> None:
    prm = ThinFilmParameters()
    model = thin_film_model(prm, name="model")
    x0, z0 = thin_film_initial_state(model, 0.05)
    base = NMPCConfig(p=3, m=2, dt=100.0, controlled="y", setpoint=0.2, u_bounds=(0, 3))
    out = {}
    for tr in ("collocation", "sqp"):
        out[tr] = _step_time(model, dataclasses.replace(base, transcription=tr), x0, z0, 10)
    print(f"thin film step (p = 3, m = 2): collocation {1e3 * out['collocation']:.2f} ms, sqp "
          f"{1e3 * out['sqp']:.2f} ms, ratio {out['collocation'] / out['sqp']:.2f}")


#: the stress study's points (p, m, dt [s]) measured by ``--stress`` (nominal plant)
STRESS_POINTS = ((8, 1, 60.0), (2, 1, 60.0), (4, 2, 30.0), (8, 8, 10.0))
#: SQPTranscription class switches per variant; "sqp-before": without the warm-start
#: restoration, the second-order correction, the NumPy buffers and linearize's Newton
#: correction (the SQP before them: a warm start without interval solutions falls back
#: to IPOPT); "sqp-no-nc": all but the Newton correction
STRESS_VARIANTS: dict[str, dict[str, object] | None] = {
    "sqp-before": {"restore_scales": (), "second_order": False, "buffered": False,
                   "newton_correction": False},
    "sqp-no-nc": {"newton_correction": False}, "sqp": {}, "collocation": None}


def stress(spec_file: str, points: tuple = STRESS_POINTS, rounds: int = 1) -> None:
    """The stress study's points (``examples/sweeps/stress-tuning.toml``, nominal plant)
    with the SQP with and without its globalization/evaluation changes and with IPOPT
    collocation, as the sweep worker runs them: steps that fell back to IPOPT, SQP
    iterations of the converged steps, ``linearize`` calls, solve (wall) time over the
    loop, median / p95 / max step, CPU time of the solves (process time: robust to other
    load) and its ratio against "sqp-before", max |dU| against collocation.
    ``rounds`` > 1: the variants again in reverse order, alternating (load drifts)."""
    import re

    import lionmpc.control
    from lionmpc.sweep import worker
    from lionmpc.sweep.spec import load_spec

    spec = load_spec(spec_file)
    run_loop = lionmpc.control.run_closed_loop
    got: dict[str, object] = {}

    def spy(*a: object, **k: object):
        got["res"] = run_loop(*a, **k)
        return got["res"]

    calls = {"linearize": 0}
    lin = SQPTranscription._linearize

    def counted(self, *a: object, **k: object):
        if not k.get("values_only", False):
            calls["linearize"] += 1
        return lin(self, *a, **k)

    # CPU time of the NMPC solves (process time: robust to the other load on the machine;
    # the outermost solve only, the IPOPT fallback is inside the SQP's)
    from lionmpc.control.collocation import DirectCollocation

    cpu = {"s": 0.0, "depth": 0}
    solves = {cls: cls.solve for cls in (SQPTranscription, DirectCollocation)}

    def timed(cls):
        def solve(self, *a: object, **k: object):
            cpu["depth"] += 1
            t0 = time.process_time()
            try:
                return solves[cls](self, *a, **k)
            finally:
                cpu["depth"] -= 1
                if cpu["depth"] == 0:
                    cpu["s"] += time.process_time() - t0
        return solve

    lionmpc.control.run_closed_loop = spy  # type: ignore[assignment]
    SQPTranscription._linearize = counted  # type: ignore[method-assign]
    for cls in solves:
        cls.solve = timed(cls)  # type: ignore[method-assign]
    print("stress study points, nominal plant (steps; fallbk: steps that fell back to IPOPT; "
          "iter: SQP iterations of the converged steps; lin: linearize calls) [ms]")
    print(f"{'point':13s} {'variant':11s} {'steps':>5s} {'fallbk':>6s} {'iter':>5s} "
          f"{'lin':>5s} {'solve s':>7s} {'median':>8s} {'p95':>8s} {'max':>8s} "
          f"{'cpu s':>7s} {'cpu/bef':>8s} {'max|dU|':>9s}")
    try:
        for pt, rnd in ((q, r) for q in points for r in range(rounds)):
            point = next(q for q in spec.points().points for ax in [dict(q.axes)]
                         if (ax["tuning.p"], ax["tuning.m"], ax["tuning.dt [s]"]) == pt
                         and ax["mismatch.Ds_p [%]"] == 0.0 and ax["mismatch.k_p [%]"] == 0.0)
            runs = {}
            order = list(STRESS_VARIANTS.items())
            for name, switches in (order if rnd % 2 == 0 else order[::-1]):
                task = point.task()
                if switches is None:
                    task["config"] = {**task["config"], "transcription": "collocation"}
                saved = {k: getattr(SQPTranscription, k) for k in (switches or {})}
                for k, v in (switches or {}).items():
                    setattr(SQPTranscription, k, v)
                calls["linearize"] = 0
                cpu["s"] = 0.0
                try:
                    worker.run_point(task, worker.WorkerCache())
                finally:
                    for k, v in saved.items():
                        setattr(SQPTranscription, k, v)
                runs[name] = (got["res"], calls["linearize"], cpu["s"])
            runs = {k: runs[k] for k in STRESS_VARIANTS}
            ref = runs["collocation"][0]
            before = runs["sqp-before"][2]
            for name, (res, n_lin, cpu_s) in runs.items():
                st = res.status
                its = [int(m.group(1)) for x in st
                       for m in [re.search(r"converged in (\d+) it", x)] if m]
                fb = sum(1 for x in st if "fallback" in x or "converged in" not in x) \
                    if name != "collocation" else 0
                t = stats(res.solve_time)
                k = min(res.n_steps, ref.n_steps)
                print(f"{pt!s:13s} {name:11s} {res.n_steps:5d} {fb:6d} {sum(its):5d} "
                      f"{n_lin:5d} {np.sum(res.solve_time):7.2f} {1e3 * t['median']:8.2f} "
                      f"{1e3 * t['p95']:8.2f} {1e3 * t['max']:8.2f} "
                      f"{cpu_s:7.2f} {cpu_s / before:8.3f} "
                      f"{np.max(np.abs(res.u[:k] - ref.u[:k])):9.2e}", flush=True)
    finally:
        lionmpc.control.run_closed_loop = run_loop  # type: ignore[assignment]
        SQPTranscription._linearize = lin  # type: ignore[method-assign]
        for cls, fn in solves.items():
            cls.solve = fn  # type: ignore[method-assign]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="10-step loops, p up to 8")
    ap.add_argument("--skip-loops", action="store_true")
    ap.add_argument("--cold", action="store_true",
                    help="jit variants compile into a fresh temporary cache")
    ap.add_argument("--forms", default="IV,V,VI", help="formulations of the closed loops")
    ap.add_argument("--stress", nargs="?", const="examples/sweeps/stress-tuning.toml",
                    default=None, metavar="SPEC",
                    help="only the stress study's points (SQP with/without restoration, "
                         "second-order correction and buffers; collocation)")
    ap.add_argument("--points", default=None, help='with --stress: "p,m,dt;p,m,dt"')
    ap.add_argument("--rounds", type=int, default=1,
                    help="with --stress: repeat each point, variant order alternating")
    args = ap.parse_args()
    if args.stress:
        print("SQP benchmark, stress points (the machine may be loaded: read the ratios)")
        pts = tuple(tuple(float(v) if i == 2 else int(v) for i, v in enumerate(q.split(",")))
                    for q in args.points.split(";")) if args.points else STRESS_POINTS
        stress(args.stress, pts, args.rounds)
        return
    if args.cold:
        os.environ[CACHE_ENV] = tempfile.mkdtemp(prefix="lionmpc-bench-sqp-")
    study = P2DStudy()
    cells = study.cells()
    print("SQP benchmark (the machine may be loaded: read the ratios)")
    if not args.skip_loops:
        closed_loops(study, cells, args.quick, tuple(args.forms.split(",")))
    p_scaling(study, cells, args.quick)
    print("QP solvers on the Formulation V QP (SOC 60 %)")
    qp_solvers(study, cells)
    thin_film()


if __name__ == "__main__":
    main()
