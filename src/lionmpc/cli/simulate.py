"""``lionmpc simulate``: run one P2D protocol and write a CSV, a JSON sidecar and a PNG.

Sign convention: ``--current`` > 0 charges, < 0 discharges [A/m^2].

The cell is ``--params``: a lionmpc parameter file (JSON, :mod:`lionmpc.params`) or a
shipped set's name (``paper``, the default: Table AIII; ``paper-controller``: Table
AIV's controller model). A file that does not load (syntax, unit, range, a
non-monotone OCP, ...) is a usage error: one line naming the file and the key, exit 2.
The voltage options are checked against that cell's open-circuit range, the currents
against its 1C rate. ``--solid full`` (radial collocation, the default) is the accurate
model; ``--solid fast`` is 27 mV off at t = 56 s of the default CC-CV (see
:class:`~lionmpc.models.p2d.P2DDiscretization`).

Every option is checked before the run (NaN, inf and out-of-range values exit 2 with
one line naming the option, its value and the allowed range), the output folder too.
The run is protected by an interrupt guard: SIGINT / SIGTERM stop it at the next
integrator call, the partial result is written and marked (``"complete": false`` and
the reason in the JSON sidecar, the PNG title), and the exit code is 130 / 143.
CasADi/IDAS diagnostics go to ``OUT/log.txt`` (a one-line count on the terminal).

Exit codes: 0 the protocol ended by one of its own stops (a cut-off, ``--t-max``, or
leaving the model's domain, which is reported as such); 1 the run did not complete
(integrator failure inside the domain, work limit); 2 bad usage; 130 / 143 interrupted.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from lionmpc._validation import check_range

PROTOCOLS = ("cc", "cv", "cccv")
#: which options apply to which protocols (an option given for another protocol is a
#: usage error rather than silently ignored)
APPLIES: dict[str, tuple[str, ...]] = {
    "current": ("cc", "cccv"),
    "v_min": ("cc",),
    "voltage": ("cv",),
    "i_cut": ("cv", "cccv"),
}
DEFAULT_CURRENT = 63.0  # A/m^2, 3C of the Table AIII cell
DEFAULT_V_MAX_CCCV = 4.2  # V
DEFAULT_I_CUT_CCCV = 1.0  # A/m^2


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``simulate`` subcommand on an ``argparse`` subparsers object."""
    from lionmpc.models.p2d.simulate import DT_OUT_MIN, MAX_POINTS, T_MAX_LIMIT

    p = subparsers.add_parser(
        "simulate", help="simulate the P2D cell (CC, CV or CC-CV)",
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--protocol", choices=PROTOCOLS, default="cccv")
    p.add_argument("--current", type=float, default=None,
                   help=f"applied current density [A/m^2], positive charges, |I| <= 100C "
                        f"(cc, cccv; default {DEFAULT_CURRENT:g})")
    p.add_argument("--soc0", type=float, default=0.0,
                   help="initial SOC of a rested cell [%%], 0..100")
    p.add_argument("--v-max", type=float, default=None,
                   help="upper voltage cut-off [V] (cc; cccv: CV voltage, default "
                        f"{DEFAULT_V_MAX_CCCV:g})")
    p.add_argument("--v-min", type=float, default=None, help="lower voltage cut-off [V] (cc)")
    p.add_argument("--i-cut", type=float, default=None,
                   help="end of CV when |I_app| falls below this [A/m^2] (cv, cccv; "
                        f"cccv default {DEFAULT_I_CUT_CCCV:g})")
    p.add_argument("--voltage", type=float, default=None, help="CV voltage [V] (cv)")
    p.add_argument("--t-max", type=float, default=7200.0,
                   help=f"time limit [s], at most {T_MAX_LIMIT:g}")
    p.add_argument("--dt-out", type=float, default=10.0,
                   help=f"output interval [s], at least {DT_OUT_MIN:g}")
    p.add_argument("--max-points", type=int, default=MAX_POINTS,
                   help="cap on the output points (t-max / dt-out), checked before the run")
    p.add_argument("--n-points", type=int, default=3,
                   help="interior collocation points per region (1..12)")
    p.add_argument("--solid", choices=("full", "fast"), default="full",
                   help="solid diffusion model: full radial collocation (accurate) or the "
                        "fast two-parameter approximation (27 mV off early in a 3C charge)")
    p.add_argument("--params", type=str, default="paper",
                   help="parameter set: a lionmpc JSON file or a shipped set's name "
                        "(paper, paper-controller)")
    p.add_argument("--out", type=str, default="out/simulate", help="output folder")
    p.set_defaults(func=run)
    return p


def load_cell_parameters(source: str) -> Any:
    """The :class:`P2DParameters` of ``--params`` (file or shipped name); ``ValueError``
    of one line naming the option, the file and the key."""
    from lionmpc.params import ParameterFileError, load_p2d

    if not isinstance(source, str) or not source.strip():
        raise ValueError("--params must name a parameter file or a shipped set")
    try:
        return load_p2d(source)
    except ParameterFileError as err:
        raise ValueError(f"--params: {err}") from None


def check_args(args: argparse.Namespace, params: Any = None) -> dict[str, Any]:
    """Check every option (with the option's name in the message) and return the
    protocol's keyword arguments; ``ValueError`` on the first bad one. Nothing is
    computed before (the cell's OCV range and 1C current are cheap). ``params``: the
    loaded ``--params`` set (loaded here if not given)."""
    from lionmpc.models.p2d.simulate import (
        C_RATE_LIMIT,
        DT_OUT_MIN,
        T_MAX_LIMIT,
    )
    from lionmpc.models.p2d.simulate.protocols import MAX_POINTS_RANGE

    proto = args.protocol
    for key, protos in APPLIES.items():
        if getattr(args, key) is not None and proto not in protos:
            opt = "--" + key.replace("_", "-")
            raise ValueError(f"{opt} applies to --protocol {' or '.join(protos)}, not {proto}")
    if proto == "cv" and args.voltage is None:
        raise ValueError("--protocol cv needs --voltage V")
    if params is None:
        params = load_cell_parameters(args.params)
    lo, hi = params.ocv_limits
    i_max = C_RATE_LIMIT * params.one_c_current
    ocv = "V (open-circuit voltage range of the cell)"

    def volt(opt: str, v: float | None) -> float | None:
        return None if v is None else check_range(opt, v, lo, hi, lo_open=True,
                                                  hi_open=True, unit=ocv)

    kw: dict[str, Any] = {}
    kw["soc0"] = check_range("--soc0", args.soc0, 0.0, 100.0, unit="%")
    kw["t_max"] = check_range("--t-max", args.t_max, 0.0, T_MAX_LIMIT, lo_open=True, unit="s")
    kw["dt_out"] = check_range("--dt-out", args.dt_out, DT_OUT_MIN, T_MAX_LIMIT, unit="s")
    mp_lo, mp_hi = MAX_POINTS_RANGE
    if not mp_lo <= args.max_points <= mp_hi:
        raise ValueError(f"--max-points must be in [{mp_lo}, {mp_hi}], got {args.max_points}")
    kw["max_points"] = args.max_points
    points = math.ceil(kw["t_max"] / kw["dt_out"] - 1e-9) + 3
    if points > args.max_points:
        raise ValueError(
            f"--t-max / --dt-out = {kw['t_max']:g} s / {kw['dt_out']:g} s would write "
            f"{points:.3g} output points, more than --max-points {args.max_points}: raise "
            "--dt-out or --max-points, or shorten --t-max")
    if not 1 <= args.n_points <= 12:
        raise ValueError(f"--n-points must be in [1, 12], got {args.n_points}")
    v_max = volt("--v-max", args.v_max)
    v_min = volt("--v-min", args.v_min)
    if v_max is not None and v_min is not None and not v_min < v_max:
        raise ValueError(f"--v-min ({v_min:g} V) must be below --v-max ({v_max:g} V)")
    i_cut = None if args.i_cut is None else check_range(
        "--i-cut", args.i_cut, 0.0, i_max, lo_open=True, unit="A.m-2")
    if proto in ("cc", "cccv"):
        cur = DEFAULT_CURRENT if args.current is None else args.current
        kw["I_app"] = check_range("--current", cur, -i_max, i_max,
                                  unit=f"A.m-2 (|I| <= {C_RATE_LIMIT:g}C)")
    if proto == "cc":
        kw.update(v_max=v_max, v_min=v_min)
    elif proto == "cv":
        kw.update(V=volt("--voltage", args.voltage), i_cut=i_cut)
    else:
        if not kw["I_app"] > 0:
            raise ValueError(f"--current must be > 0 A.m-2 for cccv (a charge), got "
                             f"{kw['I_app']:g}")
        kw["v_max"] = DEFAULT_V_MAX_CCCV if v_max is None else v_max
        kw["i_cut"] = DEFAULT_I_CUT_CCCV if i_cut is None else i_cut
        if not kw["i_cut"] < kw["I_app"]:
            raise ValueError(f"--i-cut ({kw['i_cut']:g} A.m-2) must be below --current "
                             f"({kw['I_app']:g} A.m-2)")
    return kw


def run(args: argparse.Namespace) -> int:
    """Run the protocol described by ``args``; prints the files written."""
    from lionmpc.cli._output import check_output_dir
    from lionmpc.runtime import InterruptGuard, RunInterrupted, capture_diagnostics

    params = load_cell_parameters(args.params)
    kw = check_args(args, params)
    out = check_output_dir(args.out)
    stem = f"p2d_{args.protocol}"
    with InterruptGuard() as guard:
        interrupted: RunInterrupted | None = None
        with capture_diagnostics(out / "log.txt") as diag:
            from lionmpc.models.p2d import (
                P2DCell,
                P2DDiscretization,
                simulate_cc,
                simulate_cccv,
                simulate_cv,
            )

            protocol = {"cc": simulate_cc, "cv": simulate_cv, "cccv": simulate_cccv}[
                args.protocol]
            try:
                cell = P2DCell(params, P2DDiscretization.uniform(
                    args.n_points, solid=args.solid))
                sol = protocol(cell, guard=guard, **kw)
            except RunInterrupted as err:
                if err.partial is None:
                    raise
                interrupted, sol = err, err.partial
        code = 0 if sol.complete else 1
        if interrupted is not None:
            code = interrupted.exit_code
        options = {k: v for k, v in vars(args).items() if k != "func"}
        extra = {"command": "lionmpc simulate", "options": options, "exit_code": code,
                 "diagnostics_lines": diag.count, "log": "log.txt",
                 "parameter_set": _parameter_set_record(args.params)}
        csv = sol.to_csv(out / f"{stem}.csv", extra=extra)
        png = _plot(sol, args.protocol, out / f"{stem}.png")
    state = "" if sol.complete else " (INCOMPLETE)"
    print(f"{args.protocol}: {sol.reason} at t = {sol.t[-1]:.1f} s{state}, SOC "
          f"{sol.SOC[-1]:.2f} %, V {sol.V[-1]:.4f} V")
    print(f"wrote {csv}\nwrote {csv.with_suffix('.json')}\nwrote {png}")
    if diag.count:
        print(f"simulate: {diag.summary()}", file=sys.stderr)
    if interrupted is not None:
        print(f"simulate: {sol.reason} at t = {sol.t[-1]:.1f} s; partial results written "
              f"to {out}", file=sys.stderr)
    return code


def _parameter_set_record(source: str) -> dict[str, str]:
    """Which cell was simulated: the ``--params`` value, the file and its SHA-256."""
    import hashlib

    from lionmpc.params import resolve

    path = resolve(source)
    return {"source": source, "file": str(path.resolve()),
            "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def _plot(sol: Any, protocol: str, png: Path) -> Path:
    from lionmpc.plotting import pyplot

    plt = pyplot()
    fig = sol.plot()
    mark = "" if sol.complete else "PARTIAL RUN - "
    fig.suptitle(f"P2D {protocol.upper()}: {mark}{sol.reason} at t = {sol.t[-1]:.0f} s",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png
