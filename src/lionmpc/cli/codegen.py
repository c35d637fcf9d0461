"""``lionmpc codegen``: export a step function as C code for an embedded target.

``--what plant`` (the default) exports the P2D plant step of the ``--params`` cell: the
Radau IIA stepper :func:`lionmpc.codegen.radau_step` over ``--dt`` seconds
(``--elements`` finite elements of ``--degree`` stages), inputs ``x0`` (differential
state), ``z0`` (algebraic guess), ``u`` (current density [A/m^2], > 0 charges),
outputs ``xf``, ``zf`` and ``residual`` (the largest collocation residual: the step is
valid when it is below 1e-8). ``--what nmpc`` exports the whole real-time-iteration
NMPC step of the paper study's ``--formulation`` (``transcription="sqp"``, ``rti=True``,
on the study's controller model; :mod:`lionmpc.codegen.rti`): the feedback (the
bound-exact QP, then elastic QPs, then the slack QP, each certified by its KKT error) and the
preparation of the next sample (Newton solves, sensitivities, condensing), behind the
controller API ``NAME_rti.h`` (``lionmpc_NAME_init(state)``, ``lionmpc_NAME_feedback(x0,
u_prev, v_set, y_bias, backoff, u)``, ``lionmpc_NAME_prepare()``; static memory).

Writes into ``--out``: ``NAME_casadi.c/.h`` (CasADi's code), ``NAME.h`` / ``NAME.c``
(the API of each function: ``lionmpc_<f>_init``, ``lionmpc_<f>(in, out)`` returning the
status, ``lionmpc_<f>_free``; static work memory, no allocation in the step), for
``plant`` ``main.c`` (a harness reading the inputs from stdin or a file and printing the
outputs), for ``nmpc`` ``NAME_rti.h/.c``, and ``export.json`` (functions, work sizes, and
with ``--build`` the code and data bytes). ``--build`` compiles (``plant``: the harness;
``nmpc``: the shared library ``libNAME.so`` and the C timing harness
``NAME_rti_harness``, :mod:`lionmpc.codegen.rti_harness`) with ``--compiler`` and
measures the sizes.

Exit codes: 0 written; 1 the export or its compilation failed; 2 bad usage.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from lionmpc._validation import check_range


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``lionmpc codegen``."""
    p = subparsers.add_parser("codegen", help="export a plant or NMPC step as C code",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--what", choices=("plant", "nmpc"), default="plant",
                   help="the P2D plant step (Radau IIA) or the NMPC RTI step (sqp)")
    p.add_argument("--formulation", choices=("IV", "V", "VI"), default="V",
                   help="--what nmpc: the paper study's formulation")
    p.add_argument("--params", type=str, default="paper",
                   help="parameter set: a lionmpc JSON file or a shipped set's name")
    p.add_argument("--dt", type=float, default=30.0, help="plant step length [s] (0.01..3600)")
    p.add_argument("--elements", type=int, default=2,
                   help="Radau finite elements per step (1..100)")
    p.add_argument("--degree", type=int, default=3, help="Radau stages (1..9)")
    p.add_argument("--n-points", type=int, default=3,
                   help="interior collocation points per region (1..12)")
    p.add_argument("--name", type=str, default="lionmpc_step", help="base name of the files")
    p.add_argument("--out", type=str, default="out/codegen", help="output folder")
    p.add_argument("--build", action="store_true",
                   help="compile the harness and report code/data sizes")
    p.add_argument("--compiler", type=str, default="gcc", help="C compiler of --build")
    p.set_defaults(func=run)
    return p


def _functions(args: argparse.Namespace) -> list:
    from lionmpc.cli.simulate import load_cell_parameters
    from lionmpc.codegen.radau import radau_step
    from lionmpc.models.p2d import P2DCell, P2DDiscretization

    check_range("--dt", args.dt, 0.01, 3600.0, unit="s")
    for opt, v, hi in (("--elements", args.elements, 100), ("--degree", args.degree, 9),
                       ("--n-points", args.n_points, 12)):
        if not 1 <= v <= hi:
            raise ValueError(f"{opt} must be an integer in [1, {hi}], got {v}")
    n = args.n_points
    cell = P2DCell(load_cell_parameters(args.params),
                   P2DDiscretization(n_p=n, n_s=n, n_n=n, solid="full"))
    return [radau_step(cell.dae, args.dt, args.elements, args.degree,
                       name=f"{args.name}_plant")]


def _nmpc_transcription(args: argparse.Namespace) -> Any:
    """The RTI ``SQPTranscription`` of the paper study's Formulation ``--formulation`` on
    its controller model."""
    import dataclasses

    from lionmpc.control import NMPC
    from lionmpc.studies.p2d import P2DStudy

    study = P2DStudy()
    _, model_cell = study.cells()
    cfg = dataclasses.replace(study.config(args.formulation), transcription="sqp", rti=True)
    return NMPC(model_cell.dae, cfg).transcription


def run(args: argparse.Namespace) -> int:
    """Run ``lionmpc codegen``; returns the exit code."""
    from lionmpc.codegen.export import ExportError, compile_harness, export_c, object_size

    out = Path(args.out)
    try:
        if args.what == "nmpc":
            from lionmpc.codegen.rti import build_library, export_rti

            exp = export_rti(_nmpc_transcription(args), out, name=args.name)
            res = exp.export
            files = [p.name for p in (*exp.sources, res.header, exp.header)]
        else:
            res = export_c(_functions(args), out, name=args.name)
            files = [p.name for p in (*res.sources, res.header)]
        info: dict[str, Any] = {"what": args.what, "functions": list(res.functions),
                                "work": res.work, "files": files}
        if args.what == "nmpc":
            info["state_size"] = exp.state_size
        if args.build and args.what == "nmpc":
            from lionmpc.codegen.rti import library_size
            from lionmpc.codegen.rti_harness import compile_rti_harness

            lib = build_library(exp, args.compiler)
            exe = compile_rti_harness(exp, lib, args.compiler)
            info["built"] = [lib.name, exe.name]
            info["size_bytes"] = library_size(exp)
        elif args.build:
            info["built"] = [compile_harness(res, args.compiler).name]
            info["size_bytes"] = object_size(res, args.compiler)
    except ExportError as err:
        print(f"lionmpc codegen: error: {err}", file=sys.stderr)
        return 1
    (out / "export.json").write_text(json.dumps(info, indent=1))
    print(f"lionmpc codegen: wrote {', '.join(info['files'])} to {out}")
    for fn, w in res.work.items():
        print(f"  {fn}: static work {w['sz_w']} doubles, {w['sz_iw']} integers")
    if "size_bytes" in info:
        s = info["size_bytes"]
        print(f"  code {s['text']} B, data {s['data']} B, static work (bss) {s['bss']} B")
    return 0
