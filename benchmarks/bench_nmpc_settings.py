"""What the trustworthy-control settings cost: P2D NMPC step time and iterations.

One process, the same closed loop (Formulation IV or V from SOC 0 to 99.5 %, plant
Table AIII, controller Table AIV, full state feedback) for each variant of the default:

* ``default``: one degree-4 Radau element per 30 s, primal-dual warm start, prediction
  check of the first interval against IDAS (1e-8);
* ``degree 2``: the previous default (one degree-2 element; 11 mV prediction error
  after an 8C step);
* ``no duals``: primal warm start only;
* ``no check``: ``prediction_check="off"``.

Prints, per variant, median / p95 / max of the step time (solve and check) and of the
solver iterations, the largest prediction error of V and eta_plating the check saw
(not for ``no check``), and the step-time ratio to ``default``.

    python benchmarks/bench_nmpc_settings.py [--formulation V] [--I-max 63] [--m 1]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from lionmpc.studies.p2d import P2DStudy, run_nmpc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--formulation", default="V")
    ap.add_argument("--I-max", type=float, default=63.0)
    ap.add_argument("--m", type=int, default=1)
    args = ap.parse_args()
    base = dataclasses.replace(P2DStudy(), I_max=args.I_max, m_charge=args.m)
    cells = base.cells()
    variants = {
        "default": ({}, {}),
        "degree 2": ({"collocation_degree": 2}, {}),
        "no duals": ({}, {"warm_start_duals": False}),
        "no check": ({}, {"prediction_check": "off"}),
    }
    rows = {}
    for name, (study_kw, cfg_kw) in variants.items():
        study = dataclasses.replace(base, **study_kw)
        if cfg_kw:  # NMPCConfig fields that P2DStudy does not carry
            cfg = dataclasses.replace(study.config(args.formulation), **cfg_kw)
            study = _with_config(study, args.formulation, cfg)
        run = run_nmpc(study, args.formulation, cells=cells, time_sim_call=False)
        res = run.closed_loop
        st = res.step_time[np.isfinite(res.step_time)]
        pe = {k: float(np.nanmax(v)) if np.isfinite(v).any() else float("nan")
              for k, v in res.prediction_error.items()}
        rows[name] = (st, res.iterations, pe, run.summary()["t99_s"], int(res.fallback.sum()))
    t_ref = float(np.median(rows["default"][0]))
    print(f"P2D Formulation {args.formulation}, I_max = {args.I_max:g} A/m2, p = 4, "
          f"m = {args.m}, dt = 30 s; step = solve + prediction check")
    print(f"{'variant':10s} {'steps':>5s} {'median':>9s} {'p95':>9s} {'max':>9s} "
          f"{'iter med/max':>12s} {'pred err V/eta [mV]':>20s} {'t99 [s]':>8s} "
          f"{'fallb':>5s} {'vs default':>10s}")
    for name, (st, it, pe, t99, fb) in rows.items():
        pv = (f"{pe.get('V', np.nan) * 1e3:.3f}/{pe.get('eta_plating', np.nan) * 1e3:.3f}"
              if pe else "-")
        print(f"{name:10s} {st.size:5d} {np.median(st) * 1e3:7.1f}ms "
              f"{np.percentile(st, 95) * 1e3:7.1f}ms {st.max() * 1e3:7.1f}ms "
              f"{int(np.median(it)):>6d}/{int(it.max()):<5d} {pv:>20s} {t99:8.1f} {fb:5d} "
              f"{np.median(st) / t_ref:9.2f}x")


def _with_config(study: P2DStudy, formulation: str, cfg):
    """A P2DStudy whose ``config(formulation)`` returns ``cfg``."""

    class _Study(type(study)):
        def config(self, form: str):
            return cfg if form == formulation else super().config(form)

    return _Study(**{f.name: getattr(study, f.name) for f in dataclasses.fields(study)})


if __name__ == "__main__":
    main()
