"""``lionmpc simulate``: run one P2D protocol and write a CSV, a JSON sidecar and a PNG.

The run is one of (mutually exclusive):

* ``--protocol cc|cv|cccv`` (the default: cccv) with ``--current``, ``--v-max``, ...;
* ``--experiment STEP [STEP ...]``: steps as PyBaMM users write them, e.g.
  ``--experiment "Charge at 3C until 4.2 V" "Hold at 4.2 V until C/50" "Rest for 10
  minutes" "Discharge at 1C until 2.8 V"`` (grammar and semantics:
  :mod:`lionmpc.models.p2d.simulate.experiment` and
  :mod:`~lionmpc.models.p2d.simulate.experiment_runner`); a current in A needs the
  cell's electrode area;
* ``--profile FILE``: a CSV with a header row, then rows ``time [s], current density
  [A/m^2]``; each current holds until the next row's time, the last row's time ends
  the profile (:mod:`lionmpc.models.p2d.simulate.profile_csv`).

The steps set the currents, voltages and durations, so ``--current``, ``--v-max``,
``--v-min``, ``--voltage``, ``--i-cut`` and ``--t-max`` apply to ``--protocol`` only.
Experiments and profiles write ``p2d_experiment.csv`` / ``p2d_profile.csv`` with the
protocols' columns plus ``Step index`` (0-based position of the step in the list, or
the profile's interval; -1 marks the initial state when no step ran), at ``--dt-out``
within each step plus every step's first and last point (two rows at one time at each
step boundary). A malformed step is a usage error naming the word, e.g. ``at word 4
'untill'``; a malformed profile names the file, the line and the column.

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
leaving the model's domain, which is reported as such; an experiment also when it stopped
early because a step reached its default duration or could not start, which the
terminal line and the JSON sidecar's ``experiment.stopped_at_step`` say); 1 the run did not complete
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
#: Defaults from the cell [decision]: the current is 3C of the --params cell (62.3
#: A/m^2 for Table AIII, whose studies use 63), the CC-CV voltage and the CC cut-offs are
#: the cell's own cut-offs (P2DParameters.v_max / v_min), the CV end current C/20.
DEFAULT_C_RATE = 3.0
DEFAULT_I_CUT_C_RATE = 1.0 / 20.0
DEFAULT_T_MAX = 7200.0  # s
#: options of the protocols only (the steps of an experiment or profile set these)
PROTOCOL_ONLY = ("current", "v_max", "v_min", "voltage", "i_cut", "t_max")


def run_mode(args: argparse.Namespace) -> str:
    """``"experiment"``, ``"profile"`` or the protocol's name (default ``"cccv"``)."""
    if getattr(args, "experiment", None) is not None:
        return "experiment"
    if getattr(args, "profile", None) is not None:
        return "profile"
    return str(args.protocol or "cccv")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``simulate`` subcommand on an ``argparse`` subparsers object."""
    from lionmpc.cli._output import add_verbosity
    from lionmpc.models.p2d.simulate import DT_OUT_MIN, MAX_POINTS, T_MAX_LIMIT

    p = subparsers.add_parser(
        "simulate", help="simulate the P2D cell (CC, CV or CC-CV)",
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--protocol", choices=PROTOCOLS, default="cccv",
                      help="a fixed protocol (unless --experiment or --profile is given)")
    mode.add_argument("--experiment", nargs="+", metavar="STEP", default=None,
                      help="experiment steps in PyBaMM's grammar, e.g. 'Charge at 3C until "
                           "4.2 V' 'Hold at 4.2 V until C/50' 'Rest for 10 minutes'")
    mode.add_argument("--profile", type=str, metavar="FILE", default=None,
                      help="current profile CSV: header row, then 'time [s], current "
                           "density [A/m^2]' rows (positive charges)")
    p.add_argument("--current", type=float, default=None,
                   help=f"applied current density [A/m^2], positive charges, |I| <= 100C "
                        f"(cc, cccv; default {DEFAULT_C_RATE:g}C of the cell)")
    p.add_argument("--soc0", type=float, default=0.0,
                   help="initial SOC of a rested cell [%%], 0..100")
    p.add_argument("--v-max", type=float, default=None,
                   help="upper voltage cut-off [V] (cc; cccv: CV voltage, default "
                        "the cell's upper cut-off)")
    p.add_argument("--v-min", type=float, default=None, help="lower voltage cut-off [V] (cc)")
    p.add_argument("--i-cut", type=float, default=None,
                   help="end of CV when |I_app| falls below this [A/m^2] (cv, cccv; "
                        "cccv default C/20 of the cell)")
    p.add_argument("--voltage", type=float, default=None, help="CV voltage [V] (cv)")
    p.add_argument("--t-max", type=float, default=None,
                   help=f"time limit [s], at most {T_MAX_LIMIT:g} (protocols; default "
                        f"{DEFAULT_T_MAX:g})")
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
    add_verbosity(p)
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
        T_MAX_LIMIT,
    )

    mode = run_mode(args)
    if mode in ("experiment", "profile"):
        return _check_step_args(args, mode, params)
    proto = mode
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
    t_max = DEFAULT_T_MAX if args.t_max is None else args.t_max
    kw["t_max"] = check_range("--t-max", t_max, 0.0, T_MAX_LIMIT, lo_open=True, unit="s")
    kw.update(_check_output_args(args))
    points = math.ceil(kw["t_max"] / kw["dt_out"] - 1e-9) + 3
    if points > args.max_points:
        raise ValueError(
            f"--t-max / --dt-out = {kw['t_max']:g} s / {kw['dt_out']:g} s would write "
            f"{points:.3g} output points, more than --max-points {args.max_points}: raise "
            "--dt-out or --max-points, or shorten --t-max")
    v_max = volt("--v-max", args.v_max)
    v_min = volt("--v-min", args.v_min)
    if v_max is not None and v_min is not None and not v_min < v_max:
        raise ValueError(f"--v-min ({v_min:g} V) must be below --v-max ({v_max:g} V)")
    i_cut = None if args.i_cut is None else check_range(
        "--i-cut", args.i_cut, 0.0, i_max, lo_open=True, unit="A.m-2")
    if proto in ("cc", "cccv"):
        cur = DEFAULT_C_RATE * params.one_c_current if args.current is None else args.current
        kw["I_app"] = check_range("--current", cur, -i_max, i_max,
                                  unit=f"A.m-2 (|I| <= {C_RATE_LIMIT:g}C)")
    if proto == "cc":  # the cell's cut-offs unless given
        kw.update(v_max=params.v_max if v_max is None else v_max,
                  v_min=params.v_min if v_min is None else v_min)
        if not kw["v_min"] < kw["v_max"]:  # one given, the other the cell's cut-off
            given, other = (("--v-max", "--v-min") if v_min is None else
                            ("--v-min", "--v-max"))
            raise ValueError(
                f"--v-min ({kw['v_min']:g} V) must be below --v-max ({kw['v_max']:g} V): "
                f"{given} is outside the window the cell's cut-off leaves ({other} "
                "defaults to the cell's own; give both)")
    elif proto == "cv":
        kw.update(V=volt("--voltage", args.voltage), i_cut=i_cut)
    else:
        if not kw["I_app"] > 0:
            raise ValueError(f"--current must be > 0 A.m-2 for cccv (a charge), got "
                             f"{kw['I_app']:g}")
        kw["v_max"] = params.v_max if v_max is None else v_max
        kw["i_cut"] = DEFAULT_I_CUT_C_RATE * params.one_c_current if i_cut is None else i_cut
        if not kw["i_cut"] < kw["I_app"]:
            raise ValueError(f"--i-cut ({kw['i_cut']:g} A.m-2) must be below --current "
                             f"({kw['I_app']:g} A.m-2)")
    return kw


def _check_output_args(args: argparse.Namespace) -> dict[str, Any]:
    """``--dt-out``, ``--max-points`` and ``--n-points`` (every mode)."""
    from lionmpc.models.p2d.simulate import DT_OUT_MIN, T_MAX_LIMIT
    from lionmpc.models.p2d.simulate.protocols import MAX_POINTS_RANGE

    kw: dict[str, Any] = {}
    kw["dt_out"] = check_range("--dt-out", args.dt_out, DT_OUT_MIN, T_MAX_LIMIT, unit="s")
    mp_lo, mp_hi = MAX_POINTS_RANGE
    if not mp_lo <= args.max_points <= mp_hi:
        raise ValueError(f"--max-points must be in [{mp_lo}, {mp_hi}], got {args.max_points}")
    kw["max_points"] = args.max_points
    if not 1 <= args.n_points <= 12:
        raise ValueError(f"--n-points must be in [1, 12], got {args.n_points}")
    return kw


def _check_step_args(args: argparse.Namespace, mode: str, params: Any) -> dict[str, Any]:
    """The keyword arguments of :func:`simulate_experiment` for ``--experiment`` /
    ``--profile``: every step parsed and range-checked before anything runs."""
    from lionmpc.models.p2d.simulate.experiment import parse_experiment
    from lionmpc.models.p2d.simulate.experiment_runner import check_steps, output_points
    from lionmpc.models.p2d.simulate.profile_csv import read_profile

    for key in PROTOCOL_ONLY:
        if getattr(args, key) is not None:
            opt = "--" + key.replace("_", "-")
            raise ValueError(f"{opt} applies to --protocol, not --{mode} (its steps set the "
                             f"currents, voltages and durations)")
    if params is None:
        params = load_cell_parameters(args.params)
    kw: dict[str, Any] = {}
    kw["soc0"] = check_range("--soc0", args.soc0, 0.0, 100.0, unit="%")
    kw.update(_check_output_args(args))
    if mode == "experiment":
        steps = parse_experiment(args.experiment)
    else:
        steps = read_profile(args.profile, params)
    _, limits = check_steps(params, steps)
    points = output_points(limits, kw["dt_out"])
    if points > args.max_points:
        raise ValueError(
            f"the {mode} would write up to {points} output points (its step durations / "
            f"--dt-out {kw['dt_out']:g} s), more than --max-points {args.max_points}: raise "
            f"--dt-out or --max-points, or give the steps durations ('for ...')")
    kw["steps"] = steps
    kw["protocol"] = mode
    return kw


def run(args: argparse.Namespace) -> int:
    """Run the protocol described by ``args``; prints the files written."""
    from lionmpc.cli._output import check_output_dir
    from lionmpc.runtime import InterruptGuard, RunInterrupted, capture_diagnostics

    params = load_cell_parameters(args.params)
    kw = check_args(args, params)
    out = check_output_dir(args.out)
    mode = run_mode(args)
    stem = f"p2d_{mode}"
    with InterruptGuard() as guard:
        interrupted: RunInterrupted | None = None
        with capture_diagnostics(out / "log.txt", echo=args.verbose) as diag:
            from lionmpc.models.p2d import (
                P2DCell,
                P2DDiscretization,
                simulate_cc,
                simulate_cccv,
                simulate_cv,
            )
            from lionmpc.models.p2d.simulate import simulate_experiment

            protocol = {"cc": simulate_cc, "cv": simulate_cv, "cccv": simulate_cccv,
                        "experiment": simulate_experiment,
                        "profile": simulate_experiment}[mode]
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
        if mode in ("experiment", "profile"):
            options["protocol"] = None  # the default of --protocol did not apply
        extra = {"command": "lionmpc simulate", "options": options, "exit_code": code,
                 "diagnostics_lines": diag.count, "log": "log.txt",
                 "parameter_set": _parameter_set_record(args.params)}
        if mode == "profile":
            extra["profile_file"] = _file_record(Path(args.profile))
        csv = sol.to_csv(out / f"{stem}.csv", extra=extra)
        png = _plot(sol, mode, out / f"{stem}.png")
    state = "" if sol.complete else " (INCOMPLETE)"
    if not args.quiet:
        print(f"{mode}: {sol.reason} at t = {sol.t[-1]:.1f} s{state}, SOC "
              f"{sol.SOC[-1]:.2f} %, V {sol.V[-1]:.4f} V")
        if mode in ("experiment", "profile"):
            print(_steps_summary(sol))
        print(f"wrote {csv}\nwrote {csv.with_suffix('.json')}\nwrote {png}")
        if diag.count:
            print(f"simulate: {diag.summary()}", file=sys.stderr)
    if interrupted is not None:
        print(f"simulate: {sol.reason} at t = {sol.t[-1]:.1f} s; partial results written "
              f"to {out}", file=sys.stderr)
    return code


def _steps_summary(sol: Any) -> str:
    """One line: how many steps ran, were skipped, and where the run stopped."""
    outcomes = [r["outcome"] for r in sol.steps]
    ran = sum(1 for o in outcomes if o != "not run" and not o.startswith(("skipped",
                                                                          "could not")))
    skipped = [r["index"] for r in sol.steps if r["outcome"].startswith("skipped")]
    line = f"steps: {ran} of {len(outcomes)} ran"
    if skipped:
        line += f", skipped (termination met at the start): {skipped}"
    if sol.stopped_at_step is not None:
        r = sol.steps[sol.stopped_at_step]
        line += f"; STOPPED in step {r['index']} {r['text']!r}: {r['outcome']}"
    return line


def _file_record(path: Path) -> dict[str, str]:
    import hashlib

    return {"file": str(path.resolve()), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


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
