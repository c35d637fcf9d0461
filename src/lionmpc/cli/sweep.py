"""``lionmpc sweep FILE --out DIR``: many closed loops of one sweep file on Dask.

FILE is a TOML sweep description (``docs/sweep.md``): a ``lionmpc charge``
configuration as the base and the axes to vary (tuning grids, plant mismatch, random
draws; as a product or zipped). Every closed loop runs on a Dask distributed worker
(a local cluster of ``--workers`` processes, or the cluster at ``--scheduler``); each
finished one appends its summary row to the Parquet dataset ``DIR/results/``.

DIR then holds the resolved sweep file (``sweep.toml``; ``sweep.json``: every point's
charge configuration), ``results/`` (Parquet), ``summary.csv`` (the same rows),
``log.txt`` (the workers' solver and integrator messages) and ``report.html``
(``lionmpc.sweep.report``: heatmaps, the safe region of the tuning grid, the fastest
safe tunings, worst and failed runs). A second run into
the same DIR resumes: the points already in ``results/`` are skipped
(``--no-resume`` refuses a DIR that holds results instead).

Exit codes: 0 every point ran (some may have failed: their reasons are in the report
and in ``summary.csv``); 1 the sweep did not complete (points without a result, e.g.
the cluster was lost) or every point failed;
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
    p.add_argument("file", metavar="FILE", help="TOML sweep file (docs/sweep.md)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (new, or a sweep's to resume)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running Dask scheduler, e.g. tcp://host:8786 "
                        "(default: a local cluster)")
    p.add_argument("--workers", type=_positive_int, default=None, metavar="N",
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
    """The core's progress hook (:class:`lionmpc.sweep.execute.SweepProgress`) -> a tqdm
    bar on stderr (none with ``--quiet``); stops the sweep at the next finished point
    when a signal arrived (the interrupt handler also stops it at once)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.bar: Any = None
        self.failed = 0
        self.dashboard_said = False

    def __call__(self, state: Any) -> None:
        if not self.enabled:
            return
        if not self.dashboard_said:
            self.dashboard_said = True
            if state.dashboard is None and state.total:
                self.write("lionmpc sweep: no Dask dashboard (it needs bokeh: "
                           "pip install 'bokeh>=3.1')")
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=state.total, unit="loop", desc="sweep", file=sys.stderr,
                            dynamic_ncols=True, initial=0)
        if state.row is not None:
            self.failed += state.row.get("status") == "failed"
            self.bar.set_postfix(failed=self.failed, resumed=state.resumed, refresh=False)
        self.bar.n = state.done
        self.bar.refresh()

    def write(self, text: str) -> None:
        """A log line that does not break the bar."""
        if self.bar is not None:
            self.bar.write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _StderrToLog:
    """The OS-level stderr (fd 2) of this process AND of the Dask workers it starts
    (they inherit it) appended to ``path``: the solver and integrator messages of every
    closed loop go to ``DIR/log.txt``, the terminal keeps the progress bar and the
    command's own lines (:attr:`terminal`). ``echo`` (``--verbose``): the messages are
    copied to the terminal too (a thread reading a pipe)."""

    def __init__(self, path: Path, echo: bool) -> None:
        self.path = path
        self.echo = echo

    def __enter__(self) -> _StderrToLog:
        import os

        sys.stderr.flush()
        self._saved = os.dup(2)
        self.terminal = os.fdopen(os.dup(self._saved), "w", buffering=1, encoding="utf-8")
        self._log = open(self.path, "ab")
        self.start = self._log.tell()
        self._thread = None
        if self.echo:
            import threading

            r, w = os.pipe()
            os.dup2(w, 2)
            os.close(w)
            self._thread = threading.Thread(target=self._tee, args=(r,), daemon=True)
            self._thread.start()
        else:
            os.dup2(self._log.fileno(), 2)
        self._old_stderr = sys.stderr
        sys.stderr = self.terminal
        return self

    def _tee(self, fd: int) -> None:
        import os

        while chunk := os.read(fd, 65536):
            self._log.write(chunk)
            self._log.flush()
            os.write(self._saved, chunk)
        os.close(fd)

    def __exit__(self, *exc: object) -> None:
        import os

        sys.stderr = self._old_stderr
        os.dup2(self._saved, 2)  # closes the pipe's write end: the tee thread ends
        if self._thread is not None:
            self._thread.join(timeout=5)
        os.close(self._saved)
        self.terminal.close()
        self._log.close()

    def summary(self) -> str:
        """``"N solver/integrator diagnostic line(s) in DIR/log.txt"`` ("" for none)."""
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self.start)
                n = sum(1 for line in fh if line.strip())
        except OSError:
            return ""
        return f"{n} solver/integrator diagnostic line(s) in {self.path}" if n else ""


class _RaiseOnSignal:
    """SIGINT / SIGTERM raise :class:`RunInterrupted` in the main thread: the sweep's
    wait for the next finished point is left at once, the pending points are cancelled
    and the Dask cluster is closed (every finished row is already on disk)."""

    def __enter__(self) -> _RaiseOnSignal:
        import signal
        import threading

        self.previous: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, self._handler)
        return self

    @staticmethod
    def _handler(signum: int, frame: Any) -> None:
        import signal

        from lionmpc.runtime import RunInterrupted

        name = signal.Signals(signum).name
        # a second signal while the cluster closes is ignored: the first one decides
        signal.signal(signum, signal.SIG_IGN)
        raise RunInterrupted(name)

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, prev in self.previous.items():
            signal.signal(sig, prev if prev is not None else signal.SIG_DFL)


def run(args: argparse.Namespace) -> int:
    """Check everything, run the sweep, write summary.csv and report.html."""
    from lionmpc.cli._output import check_output_dir
    from lionmpc.runtime import RunInterrupted

    if args.scheduler is not None and args.workers is not None:
        raise ValueError("--workers sizes the local cluster; it cannot be given with "
                         "--scheduler (the cluster there has its own workers)")
    if args.scheduler is not None and not str(args.scheduler).strip():
        raise ValueError("--scheduler must be an address such as tcp://host:8786, got ''")
    path = Path(args.file).expanduser()
    if not path.is_file():
        raise ValueError(f"FILE {str(path)!r} is not a file")
    _check_extra()
    from lionmpc.sweep.execute import describe, run_sweep
    from lionmpc.sweep.schema import part_files
    from lionmpc.sweep.spec import load_spec

    spec = load_spec(path)  # the whole file checked before anything runs
    n_points = len(spec.points().points)
    out = check_output_dir(args.out)
    if args.no_resume and part_files(out):
        raise ValueError(f"--no-resume: --out {str(out)!r} already holds sweep rows "
                         "(leave --no-resume out to continue that sweep, or choose "
                         "another folder)")
    progress = _Progress(not args.quiet)
    signal_name = None
    result = None
    try:
        diag = _StderrToLog(out / "log.txt", echo=args.verbose)
        with diag, _RaiseOnSignal():
            try:
                result = run_sweep(spec, out, scheduler=args.scheduler,
                                   n_workers=args.workers, resume=not args.no_resume,
                                   progress=progress,
                                   log=None if args.quiet else progress.write)
            finally:
                progress.close()  # on the terminal stream, before it is closed
    except RunInterrupted as err:
        signal_name = err.signal_name
    except KeyboardInterrupt:  # raised before the handler was installed
        signal_name = "SIGINT"
    if not args.quiet and diag.summary():
        print(f"lionmpc sweep: {diag.summary()}", file=sys.stderr)
    return _finish(out, result, signal_name, n_points, args.quiet, describe)


def _check_extra() -> None:
    missing = []
    for mod, pkg in (("distributed", "dask[distributed]"), ("pyarrow", "pyarrow")):
        try:
            __import__(mod)
        except ImportError:
            missing.append(pkg)
    if missing:
        raise ValueError(f"lionmpc sweep needs {' and '.join(missing)}: pip install "
                         "'lionmpc[sweep]'")


def _finish(out: Path, result: Any, signal_name: str | None, n_points: int, quiet: bool,
            describe: Any) -> int:
    """summary.csv and report.html of what is on disk; the exit code."""
    from lionmpc.runtime import exit_code_for
    from lionmpc.sweep.report import write_sweep_report
    from lionmpc.sweep.schema import FINAL_STATUSES, read_results

    frame = read_results(out)
    frame.to_csv(out / "summary.csv", index=False)
    report = write_sweep_report(out) if len(frame) else None
    final = int(frame["status"].isin(FINAL_STATUSES).sum()) if len(frame) else 0
    if not quiet:
        if result is not None:
            print(f"lionmpc sweep: {describe(result)}", file=sys.stdout)
        print(f"summary: {out / 'summary.csv'}", file=sys.stdout)
        if report is not None:
            print(f"sweep report: {report}", file=sys.stdout)
    if signal_name:
        print(f"lionmpc sweep: interrupted by {signal_name}; {final} of {n_points} points "
              f"done and kept in {out / 'results'}; the same command resumes the sweep",
              file=sys.stderr)
        return exit_code_for(signal_name)
    if final < n_points:
        print(f"lionmpc sweep: the sweep did not complete: {n_points - final} of "
              f"{n_points} points have no result", file=sys.stderr)
        return 1
    n_failed = int((frame["status"] == "failed").sum())
    if n_failed == n_points:
        print(f"lionmpc sweep: every point failed (reasons in {out / 'summary.csv'})",
              file=sys.stderr)
        return 1
    return 0
