"""``lionmpc reproduce``: the paper's studies as figures, CSV files and tables.

Exit codes and diagnostics: see :data:`DESCRIPTION` (the command's ``--help``);
3 is :data:`~lionmpc.studies._health.EXIT_CONTROLLER_FAILED` with the threshold
:data:`~lionmpc.studies._health.MAX_FAILED_SHARE`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from lionmpc.cli._output import check_output_dir
from lionmpc.runtime import InterruptGuard, RunInterrupted, capture_diagnostics, exit_code_for
from lionmpc.studies._health import EXIT_CONTROLLER_FAILED, MAX_FAILED_SHARE

DESCRIPTION = f"""\
Run the paper's studies and write figures, CSV files and summaries into --out.

Exit codes: 0 all studies done; 2 usage error (e.g. a bad --out, checked before any
study runs); exit code {EXIT_CONTROLLER_FAILED} when a study's controller failed on more
than {MAX_FAILED_SHARE:.0%} of a run's steps or a run ended by a failure (the run is named
on stderr; the other studies still run); 130 / 143 interrupted by SIGINT / SIGTERM
(completed runs are kept on disk, the interrupted study's summary is headed
"INTERRUPTED (incomplete)", "done" is never printed).

Solver and integrator diagnostics go to <out>/log.txt; one line at the end says how
many there were. Progress bars stay on the terminal.

Nothing lost: p2d and cccv stream every completed NMPC step of every closed-loop run
into <out>/<study>/records/<run>/ (steps.csv, dense.csv, checkpoint.jsonl, run.json),
so even a SIGKILL keeps every completed step. --resume continues from there: finished
runs are loaded (not recomputed), the killed or interrupted run continues from its
last completed step, the remaining runs (and the cheap CC-CV runs) run normally.
"""

#: the studies of ``reproduce all`` (``cccv`` is part of ``p2d``; alone it is extra)
STUDIES = ("thinfilm", "p2d-model", "p2d")
EXTRA = ("cccv",)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce", help="run the paper's studies and write figures and tables",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", nargs="?", default="all", choices=("all", *STUDIES, *EXTRA),
                   help="which study (default: all = thinfilm, p2d-model, p2d; 'cccv' runs "
                        "only the NMPC-against-CC-CV comparison, which p2d includes)")
    # str, not Path: Path("") is ".", which would hide an empty --out from the check
    p.add_argument("--out", default="results", help="output folder (created if needed)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument("--quick", action="store_true",
                   help="short settings for smoke tests: p2d and cccv charge for 5 min "
                        "(10 NMPC steps) instead of to 99.5 %% SOC; the numbers are not the "
                        "paper's (thinfilm and p2d-model are unchanged)")
    p.add_argument("--resume", action="store_true",
                   help="continue the p2d/cccv run records in --out (after a kill or an "
                        "interrupt) with the same options; finished runs are loaded, not "
                        "recomputed (thinfilm and p2d-model have no records and run "
                        "again). Without --resume, an --out that already holds run "
                        "records is refused (exit 2) before anything runs: nothing is "
                        "overwritten or mixed; resume it or choose another --out")
    p.set_defaults(func=run)


def _p2d_study(quick: bool) -> Any:
    from lionmpc.studies.p2d import P2DStudy

    return P2DStudy.quick() if quick else P2DStudy()


def _check_records(studies: tuple[str, ...], out: Path, quick: bool, resume: bool) -> None:
    """Refuse (ValueError, exit 2) existing records without --resume, or records of other
    settings with it, for every recording study, before any study runs."""
    from lionmpc.studies.p2d import check_records

    for name in studies:
        if name in ("p2d", "cccv"):
            try:
                check_records(out / name, _p2d_study(quick), resume)
            except FileExistsError as err:
                raise ValueError(str(err)) from None


def _run_study(name: str, out: Path, progress: Any, quick: bool,
               resume: bool = False) -> dict:
    """Run one study into ``out / name``; returns its summary dict (with ``"health"``)."""
    if name == "thinfilm":
        from lionmpc.studies.thinfilm import reproduce_thinfilm

        return reproduce_thinfilm(out / name, progress=False)
    if name == "p2d-model":
        from lionmpc.studies.p2d_model import reproduce_p2d_model

        return reproduce_p2d_model(out / name)
    from lionmpc.studies.p2d import reproduce_cccv_comparison, reproduce_p2d

    fn = reproduce_p2d if name == "p2d" else reproduce_cccv_comparison
    return fn(out / name, progress=progress, study=_p2d_study(quick), resume=resume)


def run(args: argparse.Namespace) -> int:
    """Run the chosen studies; returns the exit code (see the module doc)."""
    out = check_output_dir(args.out)
    studies = STUDIES if args.study == "all" else (args.study,)
    _check_records(studies, out, args.quick, args.resume)
    stdout, code = sys.stdout, 0
    with InterruptGuard() as guard, capture_diagnostics(out / "log.txt") as log:
        terminal = log.terminal
        # P2D studies draw their bars on the terminal; the thin film (2-3 s) has none:
        # its loop's bar would write into the captured stderr, i.e. the log
        progress: Any = False if args.no_progress else terminal
        for name in studies:
            t0 = time.perf_counter()
            try:
                guard.check()
                result = _run_study(name, out, progress, args.quick, args.resume)
            except RunInterrupted as err:
                print(f"{name}: interrupted by {err.signal_name} after "
                      f"{time.perf_counter() - t0:.1f} s; completed runs kept in "
                      f"{out / name} (not all results were produced; continue with "
                      "--resume)", file=stdout, flush=True)
                code = err.exit_code
                break
            if guard.requested:  # the signal came after the study's last check
                print(f"{name}: interrupted by {guard.requested} after "
                      f"{time.perf_counter() - t0:.1f} s, as its results were complete "
                      f"({out / name}); no further study run", file=stdout, flush=True)
                code = exit_code_for(guard.requested)
                break
            problems = [p for h in result.get("health", []) if (p := h.problem())]
            took = time.perf_counter() - t0
            if problems:
                code = code or EXIT_CONTROLLER_FAILED
                print(f"{name}: FAILED (controller failures) in {took:.1f} s -> {out / name}",
                      file=stdout, flush=True)
                for p in problems:
                    print(f"lionmpc reproduce: {name}: {p} (limit: {MAX_FAILED_SHARE:.0%} "
                          "of the steps)", file=terminal, flush=True)
            else:
                print(f"{name}: done in {took:.1f} s -> {out / name}", file=stdout, flush=True)
    if log.count:
        print(log.summary(), file=sys.stderr)
    return code
