"""``lionmpc charge``: an NMPC charge of a cell into a run folder.

Every option is also a config-file key (``--config FILE``, TOML; the command line
overrides the file): see ``docs/charge-config.md`` (generated from
:data:`lionmpc.charge.OPTIONS`) or ``lionmpc charge --help``. A run folder's
``config.toml`` holds every value the run used: ``lionmpc charge --config
RUN/config.toml --out NEW`` repeats it.

Exit codes: 0 the charge ended by its own stop (SOC reached, ``--t-max``); 1 the run
failed (plant or controller failure: completed steps kept, reason in ``summary.json``);
2 bad usage (one line naming the option); 3 the controller failed on more than 5 % of
the steps; 130 / 143 interrupted (completed steps kept and marked).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``charge`` on an ``argparse`` subparsers object (options from
    :data:`lionmpc.charge.OPTIONS`)."""
    from lionmpc.charge import OPTIONS
    from lionmpc.cli._output import add_verbosity

    p = subparsers.add_parser("charge", help="NMPC charge of a cell into a run folder",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=str, default=None,
                   help="TOML config file (sections and keys as the options below)")
    p.add_argument("--out", type=str, default="out/charge", help="run folder (new or empty)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verbosity(p)
    groups: dict[str, Any] = {}
    for opt in OPTIONS:
        g = groups.get(opt.section)
        if g is None:
            g = groups[opt.section] = p.add_argument_group(f"[{opt.section}]")
        unit = f" [{opt.unit}]" if opt.unit else ""
        default = "derived / off" if opt.default is None else repr(opt.default)
        kw: dict[str, Any] = {"dest": opt.key, "default": None,
                              "help": f"{opt.help}{unit} (default {default})".replace("%", "%%")}
        if opt.choices:
            kw["choices"] = opt.choices
        if opt.kind is bool:  # --flag / --no-flag
            g.add_argument(opt.flag, action=argparse.BooleanOptionalAction, **kw)
        else:
            g.add_argument(opt.flag, type=opt.kind, **kw)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Check everything, run the charge, write the folder, print the summary."""
    from lionmpc.charge import OPTIONS, config_from_sources, load_config, run_charge
    from lionmpc.charge.run import print_summary
    from lionmpc.cli._output import check_output_dir
    from lionmpc.runtime import InterruptGuard, capture_diagnostics, exit_code_for
    from lionmpc.studies._health import EXIT_CONTROLLER_FAILED

    file_values = load_config(args.config) if args.config else {}
    cli_values = {o.key: getattr(args, o.key) for o in OPTIONS}
    cfg = config_from_sources(file_values, cli_values)
    out = check_output_dir(args.out)
    with InterruptGuard() as guard, capture_diagnostics(out / "log.txt",
                                                        echo=args.verbose) as log:
        progress: Any = False if (args.no_progress or args.quiet) else log.terminal
        result = run_charge(cfg, out, progress=progress, guard=guard)
    if not args.quiet:
        print_summary(result, sys.stdout)
        if log.count:
            print(log.summary(), file=sys.stderr)
    health = result.health
    if health.signal_name:
        print(f"lionmpc charge: interrupted by {health.signal_name}; completed steps kept "
              f"in {out}", file=sys.stderr)
        return exit_code_for(health.signal_name)
    if health.outcome == "failed":
        print(f"lionmpc charge: the run failed: {health.detail}", file=sys.stderr)
        return 1
    problem = health.problem()
    if problem:
        print(f"lionmpc charge: {problem}", file=sys.stderr)
        return EXIT_CONTROLLER_FAILED
    return 0
