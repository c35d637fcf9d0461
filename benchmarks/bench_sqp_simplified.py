"""The converged SQP's ``linearize`` with exact Newton (today's) against the simplified
Newton of Radau IIA (:mod:`lionmpc.control.sqp.simplified`), same inputs, same process.

Workload: the P2D study's controller (Formulation IV by default, p = 4, m = 1, 30 s,
degree 4) after ``--steps`` closed-loop steps of the converged SQP; the inputs of
``linearize`` are the shifted warm start of the next step (the guesses the SQP's first
``linearize`` of a step gets, its first node moved by ``--node-change`` relative, as a
measured state differs from the prediction) and, second case, the solution itself (the
guesses of a trial point near convergence).

Variants (``linearize(Kg, x0, Us)``, p intervals chained):

* ``exact VM`` / ``exact jit``: ``fast_newton`` rootfinders and one sparse QR of dR/dK
  per interval for the sensitivities (CasADi's virtual machine / compiled, gcc -O2);
* ``hybrid jit``: each interval by the simplified Newton iteration (one Jacobian,
  ``ceil(d/2)`` static-pivot LUs of size nx + nz, up to 20 iterations and 8 refinement steps
  of the sensitivities), the exact path for an interval where it did not
  converge (``SQPTranscription`` with ``jit``; gcc ``SIMPLIFIED_FLAGS``, ``--flags``);
  the compile times are printed.

``simulate`` (values only, the line search's last point) the same way.

Printed: median, p95, max [ms] of ``--repeats`` calls, the ratio of medians against
``exact jit``, the largest Newton residual of the chain and the largest difference of
each output group against ``exact jit`` (values ``Y``, residual Jacobian ``Ju``, bound
rows ``Yu``; relative to the group's largest entry).

    python benchmarks/bench_sqp_simplified.py [--form IV] [--steps 8] [--repeats 50]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time

import numpy as np

from lionmpc.codegen.cache import FunctionCache
from lionmpc.control import NMPC, run_closed_loop
from lionmpc.control.sqp.functions import build_functions
from lionmpc.control.sqp.iterate import Iterate
from lionmpc.control.sqp.simplified import SIMPLIFIED_FLAGS, SimplifiedNewton
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.studies._report import call_times
from lionmpc.studies.p2d_nmpc import P2DStudy


def stats(f, repeats: int) -> tuple[float, float, float]:
    """(median, p95, max) of ``repeats`` calls after one warm-up [ms]."""
    a = 1e3 * call_times(f, repeats)
    return float(np.median(a)), float(np.percentile(a, 95)), float(a.max())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--form", default="IV")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--node-change", type=float, default=1e-3)
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument("--refinements", type=int, default=8)
    ap.add_argument("--flags", default=" ".join(SIMPLIFIED_FLAGS),
                    help="compiler flags of the hybrid Functions")
    ap.add_argument("--cache-dir", default=None,
                    help="compile into this folder (kept; default: a temporary one)")
    args = ap.parse_args()
    study = P2DStudy()
    plant_cell, model_cell = study.cells()
    model = model_cell.dae
    cfg = dataclasses.replace(study.config(args.form), transcription="sqp")
    ctrl = NMPC(model, cfg)
    tr = ctrl.transcription
    prob, lay = tr.problem, tr.lay
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    x0, z0 = plant_cell.initial_state(study.soc0)
    res = run_closed_loop(ctrl, plant, x0, z0, args.steps, u0=0.0,
                          estimator=P2DStateMap(plant_cell, model_cell))
    print(f"Formulation {args.form}: p = {lay.p}, m = {lay.m}, nx + nz = {lay.nx + lay.nz}, "
          f"degree {cfg.collocation_degree}, nk = {lay.nk}; after {res.n_steps} steps "
          f"(last I {float(res.u[-1, 0]):.3f} A/m^2)")
    it = Iterate.unpack(np.asarray(ctrl._last_good.w), lay)

    t0 = time.perf_counter()
    hyb = build_functions(model, prob, simplified=SimplifiedNewton(
        model.operating_point, args.iterations, args.refinements))
    print(f"hybrid Functions built in {time.perf_counter() - t0:.1f} s")
    with tempfile.TemporaryDirectory() as tmp:
        d = args.cache_dir or tmp
        t0 = time.perf_counter()
        exact_jit = FunctionCache(cache_dir=d).compile(tr.fns.linearize, ())
        exact_sim = FunctionCache(cache_dir=d).compile(tr.fns.simulate, ())
        t_exact = time.perf_counter() - t0
        t0 = time.perf_counter()
        flags = tuple(args.flags.split())
        hyb_jit = FunctionCache(cache_dir=d, flags=flags).compile(hyb.linearize, ())
        hyb_sim = FunctionCache(cache_dir=d, flags=flags).compile(hyb.simulate, ())
        t_simpl = time.perf_counter() - t0
    print(f"compile (or cache load): exact -O2 {t_exact:.0f} s, hybrid {args.flags} "
          f"{t_simpl:.0f} s")
    variants = {"exact VM": tr.fns.linearize, "exact jit": exact_jit, "hybrid jit": hyb_jit}
    sims = {"exact VM": tr.fns.simulate, "exact jit": exact_sim, "hybrid jit": hyb_sim}
    names = tr.fns.linearize.name_out()
    cases = {}
    for label, change in (("shifted warm start", args.node_change), ("at the solution", 0.0)):
        if change:
            sh = tr.num.shifted(it, it.S[:, 1] * (1.0 + change))
            cases[label] = (sh.K, sh.S[:, 0], sh.Us)
        else:
            cases[label] = (it.K, it.S[:, 0], it.Us)
    for label, inputs in cases.items():
        print(f"\n{label}:")
        print(f"{'variant':15s} {'median':>8s} {'p95':>8s} {'max':>8s} {'ratio':>7s} "
              f"{'max res':>9s} {'dY':>9s} {'dJu':>9s} {'dYu':>9s}   [ms]")
        ref = {k: np.asarray(v) for k, v in zip(names, exact_jit(*inputs), strict=True)}
        t_ref = stats(lambda inputs=inputs: exact_jit(*inputs), args.repeats)[0]
        for name, fn in variants.items():
            out = {k: np.asarray(v) for k, v in zip(names, fn(*inputs), strict=True)}
            med, p95, mx = stats(lambda fn=fn, inputs=inputs: fn(*inputs),
                                 args.repeats if "VM" not in name else max(5, args.repeats
                                                                           // 5))
            rel = {k: float(np.max(np.abs(out[k] - ref[k])) / max(np.max(np.abs(ref[k])),
                                                                   1e-300))
                   for k in ("Y", "Ju", "Yu")}
            print(f"{name:15s} {med:8.3f} {p95:8.3f} {mx:8.3f} {med / t_ref:7.3f} "
                  f"{float(np.max(out['res'])):9.2e} {rel['Y']:9.2e} {rel['Ju']:9.2e} "
                  f"{rel['Yu']:9.2e}")
        s_ref = stats(lambda inputs=inputs: sims["exact jit"](*inputs), args.repeats)[0]
        for name, fn in sims.items():
            med, p95, mx = stats(lambda fn=fn, inputs=inputs: fn(*inputs),
                                 args.repeats if "VM" not in name else max(5, args.repeats
                                                                           // 5))
            y = np.asarray(fn(*inputs)[2])
            y_ref = np.asarray(sims["exact jit"](*inputs)[2])
            print(f"{'simulate ' + name:24s} {med:8.3f} {p95:8.3f} {mx:8.3f} "
                  f"{med / s_ref:7.3f}  max |dY| {np.max(np.abs(y - y_ref)):.2e}")


if __name__ == "__main__":
    main()
