"""The generated C RTI controller (lionmpc.codegen.rti) on the P2D study, in one process.

Per formulation (IV, V from 60 % SOC into the 4.2 V bound; VI the servo run from 0 %):
export, compile (gcc, --opt), code and data sizes (``size`` of the object files, the
static work of each function, the controller state), then a closed loop of the P2D
plant driven by the C controller with the Python RTI controller (qpOASES) computing its
input at every sample: max relative input difference, the C feedback and preparation
times (ctypes wall time of the call) against the Python ones (median, p95, max) and
their ratios; then the C step repeated ``--repeat`` times at one fixed state (init,
feedback, prepare) for a cleaner distribution, through ctypes and in the C harness
(:mod:`lionmpc.codegen.rti_harness`: ``clock_gettime`` around the calls, no Python).

The machine may be loaded: compare the ratios (all variants run in this process).

    python benchmarks/bench_codegen_rti.py [--forms IV,V,VI] [--steps 30] [--opt -O2]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time

import numpy as np

from lionmpc.codegen.rti import (
    CRTIController,
    build_library,
    c_closed_loop,
    export_rti,
    library_size,
)
from lionmpc.codegen.rti_harness import compile_rti_harness, run_rti_harness
from lionmpc.control import NMPC
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.studies.p2d_nmpc import P2DStudy


def _stats(a: np.ndarray, unit: float = 1e3) -> str:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)] * unit
    return (f"median {np.median(a):8.3f}  p95 {np.percentile(a, 95):8.3f}  "
            f"max {np.max(a):8.3f}")


def run(form: str, steps: int, opt: str, repeat: int) -> None:
    study = P2DStudy(soc0=0.0 if form == "VI" else 60.0)
    plant_cell, model_cell = study.cells()
    cfg = dataclasses.replace(study.config(form), transcription="sqp", rti=True,
                              prediction_check="off")
    ctrl = NMPC(model_cell.dae, cfg)
    folder = tempfile.mkdtemp(prefix=f"lionmpc_rti_{form}_")
    t0 = time.perf_counter()
    exp = export_rti(ctrl.transcription, folder, name="p2d")
    t1 = time.perf_counter()
    lib = build_library(exp, flags=(opt,))
    t2 = time.perf_counter()
    size = library_size(exp)
    src_bytes = sum(p.stat().st_size for p in exp.sources)
    print(f"\n== Formulation {form}: {exp.sizes}")
    print(f"export {t1 - t0:.2f} s, gcc {opt} {t2 - t1:.1f} s; sources {src_bytes} B, "
          f"library {lib.stat().st_size} B")
    print(f"object files: text {size['text']} B, data {size['data']} B, bss {size['bss']} B;"
          f" controller state {exp.state_size} doubles")
    for fn, w in exp.export.work.items():
        print(f"  {fn}: sz_w {w['sz_w']} doubles, sz_iw {w['sz_iw']} ints")
    c = CRTIController(lib, exp)
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    x0, z0 = plant_cell.initial_state(study.soc0)
    res = c_closed_loop(ctrl, c, plant, x0, z0, steps, u0=0.0,
                        estimator=P2DStateMap(plant_cell, model_cell))
    u_c, u_py = res.u_c[1:, :], res.u_py[1:, :]
    rel = np.abs(u_c - u_py) / np.maximum(np.abs(u_py), 1e-3)
    i_v = model_cell.dae.output_index("V")
    active = int(np.sum(np.abs(res.y_con_max[1:, i_v] - cfg.output_bounds["V"][1]) <= 2e-3))
    print(f"closed loop {steps} samples: max rel |du| {np.max(rel):.2e}; C statuses "
          f"{sorted(set(res.status_feedback[1:]))}/{sorted(set(res.status_prepare[1:]))}, "
          f"QP phases {sorted(set(res.phase[1:]))}, QPs per feedback max "
          f"{int(np.max(res.n_qp[1:]))}; V bound active in {active} plans")
    print(f"  C feedback      [ms] {_stats(res.t_feedback[1:])}")
    print(f"  Python feedback [ms] {_stats(res.t_py_feedback[1:])}")
    print(f"  C prepare       [ms] {_stats(res.t_prepare[1:])}")
    print(f"  Python prepare  [ms] {_stats(res.t_py_prepare[1:])}")
    print(f"  ratio Python / C (medians): feedback "
          f"{np.nanmedian(res.t_py_feedback[1:]) / np.nanmedian(res.t_feedback[1:]):.1f}, "
          f"prepare {np.nanmedian(res.t_py_prepare[1:]) / np.nanmedian(res.t_prepare[1:]):.2f}")
    # the C step repeated at one state (the last sample's prepared state)
    state = c.state()
    xh = state[exp.offsets["S"][0]:exp.offsets["S"][0] + exp.sizes.nx]
    v_set = np.asarray(ctrl.problem.setpoint_horizon(0.0), dtype=float).T
    zb = np.zeros(exp.sizes.nb)
    tf, tp = [], []
    for _ in range(repeat):
        c.init(state)
        _, sf = c.feedback(xh, res.u_c[-1], v_set, zb, zb)
        tf.append(c.t_feedback)
        tp.append(c.t_prepare if sf == 0 and c.prepare() == 0 else np.nan)
    print(f"  repeated x{repeat}: C feedback [ms] {_stats(tf)}")
    print(f"  repeated x{repeat}: C prepare  [ms] {_stats(tp)}")
    run_h = run_rti_harness(compile_rti_harness(exp, lib, flags=(opt,)), state, xh,
                            res.u_c[-1], v_set, zb, zb, repeats=repeat)
    print(f"  C harness x{repeat} (clock_gettime, no Python): feedback median "
          f"{run_h.feedback_us[0]:.1f} us, max {run_h.feedback_us[1]:.1f} us; prepare median "
          f"{run_h.prepare_us[0] / 1e3:.2f} ms, max {run_h.prepare_us[1] / 1e3:.2f} ms "
          f"(statuses {run_h.status_feedback}/{run_h.status_prepare})")
    c.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--forms", default="IV,V,VI")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--opt", default="-O2")
    ap.add_argument("--repeat", type=int, default=50)
    a = ap.parse_args()
    for form in a.forms.split(","):
        run(form.strip(), a.steps, a.opt, a.repeat)


if __name__ == "__main__":
    main()
