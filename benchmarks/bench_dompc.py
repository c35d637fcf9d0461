"""do-mpc against lionmpc in one process: the same model, NLP, plant and closed loop.

The controller model of the P2D study (``P2DStudy().cells()[1]``, Table AIV, n_r = 4)
is put as it is (the same CasADi expressions of ``x``, ``z``, ``u``) into a
``do_mpc.model.Model`` (differential states ``x``, algebraic states ``z``, input ``u``)
and controlled by ``do_mpc.controller.MPC`` with the problem of lionmpc's
``P2DStudy(m_charge=4).config("IV")`` (Formulation IV, m = p = 4, dt = 30 s):

* discretization: do-mpc's orthogonal collocation, Radau, ``collocation_deg`` =
  ``NMPCConfig.collocation_degree`` (4) and ``collocation_ni`` =
  ``collocation_elements`` (1): lionmpc's direct-collocation defaults; ``n_horizon = p``,
  ``t_step = dt``; ``m < p`` holds the moves after m with equality rows (do-mpc has no
  control horizon); the input scaled by ``u_scale`` (``mpc.scaling``);
* cost: ``cost_scale * (SOC - 100)^2`` as do-mpc's ``lterm`` (at the interval starts
  x_0..x_{p-1}) and ``mterm`` (at x_p): lionmpc's sum over the ends x_1..x_p plus the
  constant term at the fixed x_0 (SOC depends on x only; checked), so the same optimum;
  R = 0 (``set_rterm``, scaled as do-mpc scales it);
* bounds: ``0 <= I_app <= I_max``; ``V_min <= V <= V_max`` at lionmpc's constraint
  points of :meth:`~lionmpc.control.problem.ResolvedProblem.constraint_points`
  (``constraint_substeps = 1``): the right limit just after each input change, which
  is exactly the point where do-mpc's ``set_nl_cons`` evaluates (interval start
  ``x_k``, do-mpc's algebraic unknowns at tau = 0, ``g(x_k, z, u_k) = 0``), and the end
  of each interval (``x_{k+1}`` with the algebraic unknowns at the last Radau point,
  tau = 1), which do-mpc does not constrain: those rows are added through do-mpc's
  ``prepare_nlp``/``nlp_cons``/``create_nlp``. Soft as lionmpc's (one slack per row,
  exact L1 penalty ``cost_scale * soft_penalty * s`` per V): do-mpc's own soft
  ``set_nl_cons`` for the start points; for the end points a soft ``set_nl_cons``
  with no bound provides the slack. ``constraint_points="do-mpc"`` leaves the end
  points out (do-mpc's own constraint set) to show what that changes; do-mpc's
  ``nl_cons_check_colloc_points=True`` is not used: it pairs x at Radau point j + 1
  with z at point j (do-mpc 5.1.2, ``MPC._prepare_nlp``), a point that is on no
  trajectory except at tau = 1;
* IPOPT with MUMPS and lionmpc's options (tol 1e-8, acceptable_tol 1e-6, adaptive
  barrier, mu_init 1e-6, warm-start pushes 1e-8, MUMPS AMD ordering with 5 % extra
  workspace, max_iter, max_wall_time = dt): ``lionmpc_ipopt_options``;
  ``ipopt="do-mpc"`` runs do-mpc's defaults instead (IPOPT's default options, MUMPS).
  Warm start: do-mpc's own (the previous solution and multipliers, unshifted).

Variants: ``do-mpc`` (the same problem, do-mpc as it is), ``do-mpc-own-points`` (do-mpc's
constraint points only: another problem), ``do-mpc-ipopt-defaults`` (the same problem,
do-mpc's IPOPT settings), ``do-mpc-fixed-unused`` (the same problem with do-mpc's unused
initial-interval variables fixed, ``fix_unused=True``: what IPOPT's Hessian
regularization, which they cause, costs).

Both controllers run the same closed loop (:func:`lionmpc.control.run_closed_loop`:
the study's plant, Table AIII with n_r = 10, the same start state, the state map
:class:`~lionmpc.estimation.state_map.P2DStateMap`; 3C charge from SOC 0 % to 99.5 %).
Per controller the script prints the median, p95 and max step (solve) time, the ratios
to lionmpc IPOPT collocation and to lionmpc SQP in the same process, IPOPT iterations,
do-mpc's overhead (``make_step`` wall time against its solver's ``t_wall_total``; for
lionmpc collocation: ``solve`` against IPOPT's ``t_wall_total``; the function evaluations
in it), and max |dU| per step against lionmpc collocation [A/m^2]. Section 1 runs each
controller's own closed loop (inputs, plant); section 2 times all of them in lockstep,
each solving at every sample of lionmpc collocation's loop (same estimate, own warm
start, rotating order), so a changing machine load hits all alike. The machine may be
loaded: read the ratios.

    python benchmarks/bench_dompc.py [--steps N] [--m M] [--hard] [--skip-variants]

``DoMPCController`` (and ``lionmpc_ipopt_options``) live in
``benchmarks/_dompc_controller.py``, loaded by file path here and by the test.

Needs the optional extra ``baselines`` (``pip install -e '.[baselines]'``: do-mpc).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.control import NMPC, run_closed_loop
from lionmpc.control.transcription import StepSolution


def _load_controller_module() -> Any:
    """``benchmarks/_dompc_controller.py`` by file path (benchmarks/ is no package)."""
    path = Path(__file__).resolve().with_name("_dompc_controller.py")
    spec = importlib.util.spec_from_file_location("_dompc_controller", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_ctrl = _load_controller_module()
DoMPCController = _ctrl.DoMPCController
_quiet_dompc = _ctrl._quiet_dompc
_solver_times = _ctrl._solver_times


class _IpoptClock:
    """Wraps a lionmpc collocation transcription's ``solve`` to record IPOPT's own
    ``t_wall_total`` beside the transcription's solve time (``self.t``)."""

    def __init__(self, ctrl: NMPC) -> None:
        self.t: list[tuple[float, float, float]] = []
        tr = ctrl.transcription
        solve = tr.solve

        def timed(*a: Any, **k: Any) -> StepSolution:
            sol = solve(*a, **k)
            self.t.append((sol.solve_time, *_solver_times(tr._solver.stats())))
            return sol

        tr.solve = timed  # type: ignore[method-assign]


def stats(t: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(t)), "p95": float(np.percentile(t, 95)),
            "max": float(np.max(t))}


def _plant(study: Any, cells: tuple) -> tuple[Any, np.ndarray, np.ndarray, Any]:
    """The study's plant, its start state and the state map to the controller model."""
    from lionmpc.estimation.state_map import P2DStateMap
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
    from lionmpc.models.simulator import Simulator

    plant_cell, model_cell = cells
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    x0, z0 = plant_cell.initial_state(study.soc0)
    return plant, x0, z0, P2DStateMap(plant_cell, model_cell)


def charge_loop(ctrl: Any, study: Any, cells: tuple, n_steps: int) -> Any:
    """The study's closed loop (plant, start state, state map, SOC stop) for ``ctrl``."""
    plant, x0, z0, state_map = _plant(study, cells)

    def stop(y: dict[str, float]) -> bool:
        return y["SOC"] >= study.soc_stop

    return run_closed_loop(ctrl, plant, x0, z0, n_steps, u0=0.0, stop=stop,
                           estimator=state_map)


def lockstep(ctrls: dict[str, Any], ref: str, study: Any, cells: tuple,
             n_steps: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Every controller solves at every sample of the ``ref`` controller's closed loop
    from the same estimate (each with its own warm start; the order rotates per step),
    so the machine's load changes hit all alike. Returns per controller the solve times
    [s] and the inputs it would apply, shape (n, nu)."""
    plant, x, z, state_map = _plant(study, cells)
    model = plant.model
    names = list(ctrls)
    for c in ctrls.values():
        c.reset()
    u_prev = np.zeros(model.nu)
    z = model.consistent_algebraic(x, u_prev, z)
    times: dict[str, list[float]] = {n: [] for n in names}
    inputs: dict[str, list[np.ndarray]] = {n: [] for n in names}
    soc = model.output_index("SOC")
    for k in range(n_steps):
        xh, zh = state_map(x, z)
        u_apply = None
        for j in range(len(names)):
            name = names[(k + j) % len(names)]
            mv = ctrls[name].step(k * study.dt, xh, zh, u_prev)
            times[name].append(mv.solution.solve_time)
            inputs[name].append(np.ravel(mv.u))
            if name == ref:
                u_apply = mv.u
        x, z = plant.step(x, z, u_apply)
        u_prev = np.ravel(u_apply)
        if float(np.asarray(model.output_function(x, z, u_prev))[soc, 0]) >= study.soc_stop:
            break
    return ({n: np.array(v) for n, v in times.items()},
            {n: np.array(v) for n, v in inputs.items()})


def main() -> None:
    from lionmpc.studies.p2d_nmpc import P2DStudy

    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=None,
                    help="closed-loop steps (default: the study's t_max / dt, a full charge)")
    ap.add_argument("--m", type=int, default=4,
                    help="control horizon (default 4 = p, as issue 12; the study's is 1)")
    ap.add_argument("--hard", action="store_true",
                    help="hard output bounds in both (default: soft, the study's)")
    ap.add_argument("--skip-variants", action="store_true",
                    help="only the do-mpc controller of the same problem (no do-mpc "
                         "constraint points / IPOPT defaults variants)")
    args = ap.parse_args()
    with _quiet_dompc():
        import do_mpc

    study = P2DStudy(m_charge=args.m)
    cells = study.cells()
    model = cells[1].dae
    # record_time: IPOPT's own t_wall_total in stats() (CasADi >= 3.6 records it on request)
    cfg = dataclasses.replace(study.config("IV"), prediction_check="off",
                              solver_options={"record_time": True},
                              soft_constraints=not args.hard)
    n = args.steps or round(study.t_max / study.dt)
    print(f"do-mpc {do_mpc.__version__} against lionmpc, casadi {ca.__version__}; P2D "
          f"Formulation IV, p = {cfg.p}, m = {cfg.m}, dt = {cfg.dt:g} s, Radau degree "
          f"{cfg.collocation_degree} x {cfg.collocation_elements} element(s), "
          + (f"soft V bounds (penalty {cfg.soft_penalty:g} per V)" if cfg.soft_constraints
             else "hard V bounds") + f", model nx = {model.nx}, nz = {model.nz}; "
          "prediction_check off (the machine may be loaded: read the ratios)", flush=True)
    variants: dict[str, Any] = {}

    def add(name: str, make: Any) -> None:
        t0 = time.perf_counter()
        variants[name] = make()
        print(f"  built {name} in {time.perf_counter() - t0:.1f} s", flush=True)

    add("lionmpc-coll", lambda: NMPC(model, cfg))
    add("lionmpc-sqp", lambda: NMPC(model, dataclasses.replace(cfg, transcription="sqp")))
    add("do-mpc", lambda: DoMPCController(model, cfg))
    if not args.skip_variants:
        add("do-mpc-own-points", lambda: DoMPCController(model, cfg, constraint_points="do-mpc"))
        add("do-mpc-ipopt-defaults", lambda: DoMPCController(model, cfg, ipopt="do-mpc"))
        add("do-mpc-fixed-unused", lambda: DoMPCController(model, cfg, fix_unused=True))
    print("NLP sizes (unknowns, constraint rows):")
    for name, ctrl in variants.items():
        S = ctrl.mpc.S if isinstance(ctrl, DoMPCController) else getattr(
            ctrl.transcription, "_solver", None)
        if S is not None:
            print(f"  {name:22s} {S.size1_in('x0'):6d} {S.size1_in('lbg'):6d}")

    # 1. each controller's own closed loop: the applied inputs and the plant
    runs = {}
    for name, ctrl in variants.items():
        t0 = time.perf_counter()
        runs[name] = res = charge_loop(ctrl, study, cells, n)
        print(f"  ran {name}: {res.n_steps} steps, {res.outcome}, "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
    ref = runs["lionmpc-coll"]
    print("\n1. closed loops (each controller its own; inputs against lionmpc-coll [A/m^2])")
    print(f"{'controller':22s} {'steps':>5s} {'max|dU|':>9s} {'n>1e-3':>6s} {'iter med':>8s} "
          f"{'iter max':>8s} {'fallbk':>6s} {'pred Vmax':>9s} {'plant Vmax':>10s} "
          f"{'t95 [s]':>8s} {'median ms':>9s}")
    for name, res in runs.items():
        k = min(res.n_steps, ref.n_steps)
        d = np.max(np.abs(res.u[:k] - ref.u[:k]), axis=1)
        iv = res.output_names.index("V")
        vmax = float(res.y_dense[:, iv].max())
        pmax = float(np.nanmax(res.y_pred[:, :, iv]))  # the plans' V at the interval ends
        soc = res.output("SOC")
        t95 = float(res.t[np.argmax(soc >= 95.0)]) if np.any(soc >= 95.0) else np.nan
        print(f"{name:22s} {res.n_steps:5d} {d.max():9.2e} {int(np.sum(d > 1e-3)):6d} "
              f"{np.median(res.iterations):8.0f} {np.max(res.iterations):8d} "
              f"{int(res.fallback.sum()):6d} {pmax:9.5f} {vmax:10.5f} {t95:8.0f} "
              f"{1e3 * np.median(res.solve_time):9.2f}")
        big = np.nonzero(d > 1e-3)[0]
        if big.size and name != "lionmpc-coll":
            print(f"{'':22s} first at t = {ref.t[big[0]]:g} s: lionmpc-coll "
                  f"{ref.u[big[0], 0]:.4f}, {name} {res.u[big[0], 0]:.4f} A/m^2")

    # 2. timing in lockstep on lionmpc-coll's loop
    clock = _IpoptClock(variants["lionmpc-coll"])
    for ctrl in variants.values():
        if isinstance(ctrl, DoMPCController):
            ctrl.reset()
    t0 = time.perf_counter()
    times, inputs = lockstep(variants, "lionmpc-coll", study, cells, n)
    print(f"\n2. step (solve) time [ms], all controllers at every sample of lionmpc-coll's "
          f"loop ({len(times['lionmpc-coll'])} samples, order rotating; "
          f"{time.perf_counter() - t0:.0f} s); ratios: of the medians / median of the "
          "per-step ratios; max |dU| of the inputs each would apply against lionmpc-coll "
          "and lionmpc-sqp [A/m^2]")
    print(f"{'controller':22s} {'median':>8s} {'p95':>8s} {'max':>8s} {'/coll':>6s} "
          f"{'/coll ps':>8s} {'/sqp':>6s} {'/sqp ps':>8s} {'max|dU|':>9s} {'vs sqp':>9s}")
    tc, tq = times["lionmpc-coll"], times["lionmpc-sqp"]
    for name, t in times.items():
        s = stats(t)
        du = float(np.max(np.abs(inputs[name] - inputs["lionmpc-coll"])))
        du_sqp = float(np.max(np.abs(inputs[name] - inputs["lionmpc-sqp"])))
        print(f"{name:22s} {1e3 * s['median']:8.2f} {1e3 * s['p95']:8.2f} "
              f"{1e3 * s['max']:8.2f} {s['median'] / np.median(tc):6.2f} "
              f"{np.median(t / tc):8.2f} {s['median'] / np.median(tq):6.2f} "
              f"{np.median(t / tq):8.2f} {du:9.2e} {du_sqp:9.2e}")
    print("\nwhere the time goes in the lockstep run (median per step [ms]): the step call, "
          "IPOPT's t_wall_total, of it the function evaluations and the rest (IPOPT's own "
          "linear algebra), and the call's overhead outside IPOPT")
    rows = {"lionmpc-coll": np.array(clock.t)}
    rows.update({n: np.array(c.timing) for n, c in variants.items()
                 if isinstance(c, DoMPCController)})
    for name, a in rows.items():
        wall, ipopt, ev = a[:, 0], a[:, 1], a[:, 2]
        print(f"  {name:22s} step {1e3 * np.median(wall):7.2f}, IPOPT {1e3 * np.median(ipopt):7.2f}"
              f" = evaluations {1e3 * np.median(ev):6.2f} + rest {1e3 * np.median(ipopt - ev):6.2f}"
              f"; overhead {1e3 * np.median(wall - ipopt):5.2f} "
              f"({100 * np.median((wall - ipopt) / wall):.0f} %)")


if __name__ == "__main__":
    main()
