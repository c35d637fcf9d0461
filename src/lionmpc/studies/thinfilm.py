"""Thin-film NMPC study (paper Formulation III, Fig. 3; SPEC.md section 2).

Formulation III: ``min sum_{k=1..p} (y_k - y_set)^2`` subject to the thin-film DAE
and ``0 <= I_app(k) <= I_app_max``, with Q = 1, R = 0, y_set = 0.9, p = m = 3,
dt = 100 s, for I_app_max in {2, 3}. The plant has W increased by 10 %.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from lionmpc._validation import frame_to_csv
from lionmpc.control import NMPC, ClosedLoopResult, NMPCConfig, run_closed_loop
from lionmpc.models.simulator import Simulator
from lionmpc.models.thinfilm import ThinFilmParameters, thin_film_initial_state, thin_film_model
from lionmpc.runtime import RunInterrupted
from lionmpc.studies._health import closed_loop_health
from lionmpc.studies._report import (
    closed_loop_dense_frame,
    fmt_time,
    markdown_table,
    median_time,
    write_text,
)

#: The paper's Table III timings for the thin film (MATLAB, fmincon SQP + ode15s) [s]
PAPER_OPTIMIZATION_S = 1.0
PAPER_SIMULATION_S = 0.0088


@dataclass(frozen=True)
class ThinFilmStudy:
    """Settings of the thin-film study (defaults: the paper's Formulation III).

    Attributes:
        I_max: the current bounds studied (scaled current density, 1 = 1e-5 A/cm^2).
        y_set: mole-fraction setpoint [-].
        p, m, dt: horizons [intervals] and sampling time [s].
        Q, R: weights.
        W_mismatch: plant W / model W.
        y0: initial mole fraction [-].
        n_steps: closed-loop steps (n_steps * dt seconds).
        substeps: plant output points per interval.
        jit: the NLP solve (default True [decision, below]): the same problem by direct
            collocation (Radau, degree 4), the whole ``sqpmethod``/``qrqp`` solver
            compiled and called once per step, warm-started from the shifted previous
            solution; a compiled solve that fails is redone uncompiled
            (``NMPCConfig.jit``, :mod:`lionmpc.control.compiled`). ``False``: the paper's
            method, single shooting over IDAS with CasADi's (BFGS) ``sqpmethod`` at
            tol 1e-8.

    Default [decision, measured; ``benchmarks/bench_thinfilm.py --accuracy``: plans at
    every state of shooting's 50-step loops, I_max 2 and 3, against sqpmethod at tol 1e-12
    on shooting over IDAS at 1e-12 (and degree-9 collocation, the same to 1e-8); two runs,
    loaded machine, so time ratios]: "defaults are the accurate settings", and the
    compiled collocation is both the accurate and the fast one:

    ==============================  ==================  ==================  ===========
    solve                           max abs(dU)/I_max   median solve time   failed
                                    vs the reference    / shooting tol 1e-8 solves
    ==============================  ==================  ==================  ===========
    shooting, tol 1e-8 (was)        4.0-5.2e-6          1                   0
    shooting, tol 1e-10             6.1-6.5e-7          1.2-6.2             0
    shooting, tol 1e-12             6.1-6.5e-7          1.7-12              2-8 of 50
    shooting, tol 1e-10, IDAS 1e-10 4.7-7.0e-8          1.6-9.2             0
    jit collocation (default)       0.95-0.99e-8        0.005-0.025         0
    ==============================  ==================  ==================  ===========

    Tightening the shooting tolerance stops at IDAS's accuracy (6e-7 x I_max at its
    default tolerances), costs 1.2-12x and fails more often (BFGS "search direction too
    small" at tol 1e-12); the collocation plans are within 1e-8 x I_max at 0.005-0.025 of
    the time (no compiler: the same Function uncompiled, 0.010-0.026 of it). The switch
    changed the study's (``reproduce thinfilm``) applied current by up to
    5.3e-6 x I_max and the plant's y by up to 3.1e-7, toward the optimum. The first run
    compiles the step for 3-7 s (gcc -O2; later runs load the cached library, 0.2 s);
    without a C compiler it runs uncompiled (tested). The paper's Table III timing is
    for its method (fmincon SQP + ode15s, single shooting): ``jit=False`` is the
    like-for-like comparison.
    """

    I_max: tuple[float, ...] = (2.0, 3.0)
    y_set: float = 0.9
    p: int = 3
    m: int = 3
    dt: float = 100.0
    Q: float = 1.0
    R: float = 0.0
    W_mismatch: float = 1.10
    y0: float = 0.05
    n_steps: int = 50
    substeps: int = 5
    jit: bool = True

    def config(self, I_max: float) -> NMPCConfig:
        """The NMPC configuration of Formulation III for one current bound (``jit``, the
        default: the compiled collocation step; ``jit=False``: single shooting; see the
        class docstring)."""
        cfg = NMPCConfig(p=self.p, m=self.m, dt=self.dt, controlled="y", setpoint=self.y_set,
                         Q=self.Q, R=self.R, u_bounds=(0.0, I_max), solver="sqpmethod")
        if self.jit:
            return replace(cfg, transcription="collocation", jit=True, warm_start="shift")
        return cfg


def run_thinfilm(
    study: ThinFilmStudy | None = None, params: ThinFilmParameters | None = None,
    progress: bool = False,
) -> dict[float, ClosedLoopResult]:
    """Run the closed loop for every ``I_max``; returns I_max -> result."""
    study = study or ThinFilmStudy()
    params = params or ThinFilmParameters()
    model = thin_film_model(params, name="thinfilm_model")
    plant_model = thin_film_model(params.replace(W=params.W * study.W_mismatch),
                                  name="thinfilm_plant")
    x0, z0 = thin_film_initial_state(plant_model, study.y0)
    plant = Simulator(plant_model, study.dt, substeps=study.substeps)
    results = {}
    for I_max in study.I_max:
        ctrl = NMPC(model, study.config(I_max))
        results[I_max] = run_closed_loop(ctrl, plant, x0, z0, study.n_steps, u0=0.0,
                                         progress=progress, desc=f"thin film I_max={I_max:g}")
    return results


def time_to_setpoint(result: ClosedLoopResult, y_set: float, tol: float = 0.01) -> float:
    """First sample time [s] from which the plant's y stays within ``tol`` of ``y_set``."""
    y = result.output("y")
    inside = np.abs(y - y_set) <= tol
    for k in range(len(y)):
        if inside[k:].all():
            return float(result.t[k])
    return float("nan")


def reproduce_thinfilm(out: Path, progress: bool = True) -> dict:
    """Write Fig. 3, per run a per-step CSV and its dense plant trajectory
    (``-dense.csv``), and the timing table into ``out``; returns a summary (with the runs'
    :class:`~lionmpc.studies._health.RunHealth` under ``"health"``)."""
    from lionmpc.plotting import plot_closed_loop

    out = Path(out)
    study = ThinFilmStudy()
    results = run_thinfilm(study, progress=progress)
    for I_max, res in results.items():
        res.to_csv(out / f"thinfilm-Imax{I_max:g}.csv")
        frame_to_csv(closed_loop_dense_frame(res), out / f"thinfilm-Imax{I_max:g}-dense.csv")
    plot_closed_loop({f"I_max = {k:g}": r for k, r in results.items()}, ["y", "z"],
                     title="Thin-film NMPC (Formulation III), plant W + 10 %",
                     path=out / "fig3-thinfilm.png")
    # one simulation call: one plant interval of dt from the initial state
    params = ThinFilmParameters()
    sim = Simulator(thin_film_model(params.replace(W=params.W * study.W_mismatch)), study.dt)
    x0, z0 = thin_film_initial_state(sim.model, study.y0)
    t_sim = median_time(lambda: sim.step(x0, z0, [2.0]), repeats=50)
    rows, summary = [], {"simulation_call_s": t_sim, "runs": {}, "health": []}
    for I_max, res in results.items():
        tm = res.timing()
        t_set = time_to_setpoint(res, study.y_set)
        health = closed_loop_health(f"thinfilm-Imax{I_max:g}", res, study.dt)
        rows.append([f"III, I_max = {I_max:g}", fmt_time(tm["median"]), fmt_time(tm["max"]),
                     f"{PAPER_OPTIMIZATION_S / tm['median']:.0f}x",
                     f"{t_set:.0f}", f"{health.failed_steps}", f"{health.fallback_steps}",
                     f"{health.fallback_time_s:.0f}", f"{health.outcome}: {health.detail}"])
        summary["runs"][I_max] = {**tm, "time_to_setpoint_s": t_set,
                                  "fallbacks": health.fallback_steps}
        summary["health"].append(health)
    interrupted = [h.signal_name for h in summary["health"] if h.signal_name]
    text = "# Thin-film NMPC: computation time per step (this machine)\n\n"
    if interrupted:
        text = ("# Thin-film NMPC - INTERRUPTED (incomplete)\n\n"
                f"Stopped by {interrupted[0]}: the runs below did not all finish.\n\n")
    text += markdown_table(
        ["formulation", "median NMPC step", "max NMPC step", "speed-up vs paper ~1 s",
         "time to within 0.01 of y_set [s]", "failed NMPC steps", "fallback steps",
         "fallback time [s]", "outcome"], rows)
    text += (f"\nOne simulation call (one 100 s plant interval, IDAS): {fmt_time(t_sim)} "
             f"(paper ~0.0088 s; speed-up {PAPER_SIMULATION_S / t_sim:.0f}x).\n")
    write_text(out / "thinfilm-timing.md", text)
    if interrupted:
        raise RunInterrupted(interrupted[0], f"thin-film study interrupted by {interrupted[0]}",
                             partial=summary)
    return summary
