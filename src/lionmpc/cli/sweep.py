"""``lionmpc sweep FILE --out DIR``: many closed loops of one sweep file on Dask.

FILE is a TOML sweep description (``docs/sweep.md``): a ``lionmpc charge``
configuration as the base and the axes to vary (tuning grids, plant mismatch, random
draws; as a product or zipped). Every closed loop runs on a Dask distributed worker
(a local cluster of ``--workers`` processes, or the cluster at ``--scheduler``); each
finished one appends its summary row to the Parquet dataset ``DIR/results/``.

DIR then holds the resolved sweep file, ``results/`` (Parquet), ``summary.csv`` (the
same rows) and ``report.html`` (``lionmpc.sweep.report``: heatmaps, the safe region of
the tuning grid, the fastest safe tunings, worst and failed runs). A second run into
the same DIR resumes: the points already in ``results/`` are skipped
(``--no-resume`` refuses a DIR that holds results instead).

Exit codes: 0 every point ran (some may have failed: their reasons are in the report
and in ``summary.csv``); 1 the sweep could not complete (e.g. the cluster was lost);
2 bad usage (one line naming the option or the sweep file's key); 130 / 143
interrupted by SIGINT / SIGTERM: the finished points are kept, the sweep is NOT
reported done, and the same command resumes it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``sweep`` on an ``argparse`` subparsers object."""
    from lionmpc.cli._output import add_verbosity

    p = subparsers.add_parser("sweep", help="many closed loops of a sweep file on Dask, "
                              "into a Parquet dataset and report.html",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="TOML sweep file (docs/sweep.md)")
    p.add_argument("--out", required=True, help="output folder (new, or a sweep's to resume)")
    p.add_argument("--scheduler", default=None,
                   help="address of a running Dask scheduler, e.g. tcp://host:8786 "
                        "(default: a local cluster)")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="worker processes of the local cluster (default: the CPU count); "
                        "not with --scheduler")
    p.add_argument("--no-resume", action="store_true",
                   help="refuse an --out that already holds results (default: resume)")
    add_verbosity(p)
    p.set_defaults(func=run)
    return p


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {n}")
    return n


class _Progress:
    """The core's progress hook -> a tqdm bar (nothing with ``--quiet``)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.bar: Any = None

    def __call__(self, done: int, total: int, failed: int = 0) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="loop", desc="sweep", file=sys.stderr,
                            dynamic_ncols=True)
        self.bar.total = total
        self.bar.n = done
        self.bar.set_postfix(failed=failed, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(args: argparse.Namespace) -> int:
    """Check everything, run the sweep, write summary.csv and report.html."""
    from lionmpc.cli._output import check_output_dir
    from lionmpc.runtime import InterruptGuard, exit_code_for

    if args.scheduler is not None and args.workers is not None:
        raise ValueError("--workers sizes the local cluster; it cannot be given with "
                         "--scheduler (the cluster there has its own workers)")
    if args.scheduler is not None and not str(args.scheduler).strip():
        raise ValueError("--scheduler must be an address such as tcp://host:8786, got ''")
    path = Path(args.file).expanduser()
    if not path.is_file():
        raise ValueError(f"FILE {str(path)!r} is not a file")
    from lionmpc.sweep import load_spec, run_sweep
    from lionmpc.sweep.report import write_sweep_report

    spec = load_spec(path)  # the whole file checked before anything runs
    out = check_output_dir(args.out)
    progress = _Progress(not args.quiet)

    def dashboard(link: str) -> None:
        if not args.quiet:
            print(f"lionmpc sweep: Dask dashboard {link}", file=sys.stderr)

    try:
        with InterruptGuard() as guard:
            result = run_sweep(spec, out, scheduler=args.scheduler, n_workers=args.workers,
                               resume=not args.no_resume, progress=progress,
                               dashboard=dashboard, guard=guard)
    finally:
        progress.close()
    frame = result.frame()
    frame.to_csv(out / "summary.csv", index=False)
    report = write_sweep_report(out) if len(frame) else None
    if not args.quiet:
        print(f"lionmpc sweep: {result.describe()}", file=sys.stdout)
        if report is not None:
            print(f"sweep report: {report}", file=sys.stdout)
    if result.signal_name:
        print(f"lionmpc sweep: interrupted by {result.signal_name}; {result.n_done} of "
              f"{result.n_total} points kept in {out / 'results'}; the same command "
              "resumes", file=sys.stderr)
        return exit_code_for(result.signal_name)
    if result.error:
        print(f"lionmpc sweep: the sweep did not complete: {result.error}", file=sys.stderr)
        return 1
    return 0
