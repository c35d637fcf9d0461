"""``lionmpc reproduce``: the paper's studies as figures, CSV files and tables.

Exit codes and diagnostics: see :data:`DESCRIPTION` (the command's ``--help``);
3 is :data:`~lionmpc.studies._health.EXIT_CONTROLLER_FAILED` with the threshold
:data:`~lionmpc.studies._health.MAX_FAILED_SHARE`.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from lionmpc.cli._output import add_verbosity, check_output_dir
from lionmpc.runtime import InterruptGuard, RunInterrupted, capture_diagnostics, exit_code_for
from lionmpc.studies._health import EXIT_CONTROLLER_FAILED, MAX_FAILED_SHARE

DESCRIPTION = f"""\
Run the paper's studies and write figures, CSV files and summaries into --out.

The cell: the paper's by default. --params FILE|NAME runs p2d, cccv and p2d-model on
another P2D parameter set (a lionmpc JSON file or a shipped set's name), --model-params
gives the controller's model (default: Table AIV for the paper's cell, else the plant's
own set). The voltage window is the set's cut-offs, the SOC window the set's, the
current limit 3C of its 1C current (stress study 8C, CC-CV cut-off C/20; --c-rate and
--stress-c-rate choose others); the paper's cell keeps the paper's 63 / 168 / 1 A/m2.
A closed loop whose plant leaves the model's domain (e.g. the electrolyte depleted at
a current the cell cannot take) is reported as failed (exit code 3). Each summary's
header names the cells (source, title, content SHA-256). The thin-film study has its
own cell and refuses --params.

Exit codes: 0 all studies done; 2 usage error (e.g. a bad --out, checked before any
study runs); exit code {EXIT_CONTROLLER_FAILED} when a study's controller failed on more
than {MAX_FAILED_SHARE:.0%} of a run's steps or a run ended by a failure (the run is named
on stderr; the other studies still run); 130 / 143 interrupted by SIGINT / SIGTERM
(completed runs are kept on disk, the interrupted study's summary is headed
"INTERRUPTED (incomplete)", "done" is never printed).

estimation (not part of all): output feedback on the paper's cells, EKF and MHE with
and without bias removal, open loop and Formulation V charges beside state feedback
(docs/estimation.md); it keeps no run records (--resume runs it again).

Solver and integrator diagnostics go to <out>/log.txt; one line at the end says how
many there were. Progress bars stay on the terminal.

Nothing lost: p2d and cccv stream every completed NMPC step of every closed-loop run
into <out>/<study>/records/<run>/ (steps.csv, dense.csv, checkpoint.jsonl, run.json),
so even a SIGKILL keeps every completed step. --resume continues from there: finished
runs are loaded (not recomputed), the killed or interrupted run continues from its
last completed step, the remaining runs (and the cheap CC-CV runs) run normally.
"""

#: the studies of ``reproduce all`` (``cccv`` is part of ``p2d``; alone it is extra;
#: ``estimation`` takes ~6 min, too long for ``all``)
STUDIES = ("thinfilm", "p2d-model", "p2d")
EXTRA = ("cccv", "estimation")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce", help="run the paper's studies and write figures and tables",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", nargs="?", default="all", choices=("all", *STUDIES, *EXTRA),
                   help="which study (default: all = thinfilm, p2d-model, p2d; 'cccv' runs "
                        "only the NMPC-against-CC-CV comparison, which p2d includes; "
                        "'estimation' the output-feedback study (EKF/MHE, not in all))")
    # str, not Path: Path("") is ".", which would hide an empty --out from the check
    p.add_argument("--out", default="results", help="output folder (created if needed)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    add_verbosity(p)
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
    p.add_argument("--params", default=None, metavar="FILE|NAME",
                   help="the plant's P2D parameter set: a parameter file or a shipped set's "
                        "name (default: paper, Table AIII) for p2d, cccv and p2d-model; "
                        "voltage window, SOC window and current limits follow the set "
                        "(3C limit, 8C stress, C/20 CC-CV cut-off; the paper's cell keeps "
                        "the paper's 63/168/1 A/m2)")
    p.add_argument("--model-params", default=None, metavar="FILE|NAME",
                   help="the controller model's parameter set (p2d, cccv; p2d-model: the "
                        "model of Fig. A2); default Table AIV (paper-controller) for the "
                        "paper's cell, else the plant's own set")
    p.add_argument("--c-rate", type=float, default=None, metavar="C",
                   help="current limit as a C-rate of the plant's 1C current [1/h] (p2d, "
                        "cccv; p2d-model: its charge current); default 3, the paper's "
                        "cell 63 A/m2")
    p.add_argument("--stress-c-rate", type=float, default=None, metavar="C",
                   help="stress-study current limit as a C-rate [1/h] (p2d, cccv); "
                        "default 8, the paper's cell 168 A/m2")
    p.set_defaults(func=run)


#: the studies that take --params / --model-params / --c-rate
CELL_STUDIES = ("p2d", "cccv", "p2d-model")


def _cells(args: argparse.Namespace, studies: tuple[str, ...]) -> dict[str, Any]:
    """The loaded ``--params``/``--model-params`` sets as P2DStudy keywords ({} when
    neither is given); ValueError (exit 2, one line) for a set that does not load or a
    study that has no use for it, before any study runs."""
    opts = (("--params", args.params), ("--model-params", args.model_params),
            ("--c-rate", args.c_rate), ("--stress-c-rate", args.stress_c_rate))
    given = [o for o, v in opts if v is not None]
    if not given:
        return {}
    other = [s for s in studies if s not in CELL_STUDIES]
    if other:
        which = "'all' includes " if args.study == "all" else ""
        own = ("the paper's cells, Tables AIII/AIV" if other[0] == "estimation" else
               "the paper's thin film, Table II")
        raise ValueError(f"{given[0]}: {which}the {other[0]} study, which runs its own cell "
                         f"({own}) and takes no P2D parameter set; "
                         f"{given[0]} applies to {', '.join(CELL_STUDIES)} (run them one "
                         "by one)")
    from lionmpc.studies.p2d import CellSet

    cells: dict[str, Any] = {}
    if args.params is not None:
        cells["plant_params"] = CellSet.load(args.params, "--params")
    if args.model_params is not None:
        cells["model_params"] = CellSet.load(args.model_params, "--model-params")
    from lionmpc.models.p2d.simulate import C_RATE_LIMIT

    for opt, key, v in (("--c-rate", "c_rate", args.c_rate),
                        ("--stress-c-rate", "stress_c_rate", args.stress_c_rate)):
        if v is not None:
            if not (math.isfinite(v) and 0 < v <= C_RATE_LIMIT):
                raise ValueError(f"{opt} must be a C-rate in (0, {C_RATE_LIMIT:g}] [1/h], "
                                 f"got {v:g}")
            if args.study == "p2d-model" and key == "stress_c_rate":
                raise ValueError(f"{opt} applies to p2d and cccv (p2d-model has no "
                                 "stress study)")
            cells[key] = v
    return cells


def _p2d_study(quick: bool, cells: dict[str, Any] | None = None) -> Any:
    from lionmpc.studies.p2d import P2DStudy

    cells = cells or {}
    return P2DStudy.quick(**cells) if quick else P2DStudy(**cells)


def _check_records(studies: tuple[str, ...], out: Path, quick: bool, resume: bool,
                   cells: dict[str, Any] | None = None) -> None:
    """Refuse (ValueError, exit 2) existing records without --resume, or records of other
    settings (or another cell) with it, for every recording study, before any study
    runs."""
    from lionmpc.studies.p2d import check_records

    for name in studies:
        if name in ("p2d", "cccv"):
            try:
                check_records(out / name, _p2d_study(quick, cells), resume)
            except FileExistsError as err:
                raise ValueError(str(err)) from None


def _run_study(name: str, out: Path, progress: Any, quick: bool,
               resume: bool = False, cells: dict[str, Any] | None = None) -> dict:
    """Run one study into ``out / name``; returns its summary dict (with ``"health"``)."""
    if name == "thinfilm":
        from lionmpc.studies.thinfilm import reproduce_thinfilm

        return reproduce_thinfilm(out / name, progress=False)
    cells = cells or {}
    if name == "estimation":
        from lionmpc.studies.estimation import EstimationStudy, reproduce_estimation

        study = EstimationStudy.quick() if quick else EstimationStudy()
        return reproduce_estimation(out / name, progress=progress, study=study)
    if name == "p2d-model":
        from lionmpc.studies.p2d_model import reproduce_p2d_model

        return reproduce_p2d_model(out / name, plant=cells.get("plant_params", "paper"),
                                   model=cells.get("model_params"),
                                   c_rate=cells.get("c_rate"))
    from lionmpc.studies.p2d import reproduce_cccv_comparison, reproduce_p2d

    fn = reproduce_p2d if name == "p2d" else reproduce_cccv_comparison
    return fn(out / name, progress=progress, study=_p2d_study(quick, cells), resume=resume)


def run(args: argparse.Namespace) -> int:
    """Run the chosen studies; returns the exit code (see the module doc). Each of
    thinfilm, p2d and cccv gets ``report.html`` in its folder, ``reproduce all`` one index
    ``report.html`` in ``--out`` (paper values beside ours)."""
    from lionmpc.report import write_index_report, write_study_report

    studies = STUDIES if args.study == "all" else (args.study,)
    cells = _cells(args, studies)
    out = check_output_dir(args.out)
    _check_records(studies, out, args.quick, args.resume, cells)
    stdout, code = sys.stdout, 0
    with InterruptGuard() as guard, capture_diagnostics(out / "log.txt",
                                                        echo=args.verbose) as log:
        terminal = log.terminal
        # P2D studies draw their bars on the terminal; the thin film (2-3 s) has none:
        # its loop's bar would write into the captured stderr, i.e. the log
        progress: Any = False if (args.no_progress or args.quiet) else terminal
        if args.quiet:  # errors and failures only: the informative lines go nowhere
            stdout = open(os.devnull, "w")  # noqa: SIM115 - closed with the process
        for name in studies:
            t0 = time.perf_counter()
            try:
                guard.check()
                result = _run_study(name, out, progress, args.quick, args.resume, cells)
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
                print(f"{name}: FAILED (run failures) in {took:.1f} s -> {out / name}",
                      file=stdout, flush=True)
                for p in problems:
                    # the share limit applies to failed controller steps; a run that
                    # ended by a failure (plant, domain) fails whatever the share
                    limit = (f" (limit: {MAX_FAILED_SHARE:.0%} of the steps)"
                             if "the controller failed on" in p else "")
                    print(f"lionmpc reproduce: {name}: {p}{limit}", file=terminal,
                          flush=True)
            else:
                print(f"{name}: done in {took:.1f} s -> {out / name}", file=stdout, flush=True)
            if name in REPORTED:
                code = _report(write_study_report, out / name, code, stdout, terminal)
        else:  # every study ran (no interrupt): the index of reproduce all
            if args.study == "all":
                code = _report(write_index_report, out, code, stdout, terminal)
    if log.count and not args.quiet:
        print(log.summary(), file=sys.stderr)
    return code


#: studies whose folder gets its own report.html (p2d-model has no runs: it is in the
#: index of ``reproduce all``)
REPORTED = ("thinfilm", "p2d", "cccv", "estimation")


def _report(writer: Any, folder: Path, code: int, stdout: Any, terminal: Any) -> int:
    """Write ``folder/report.html``; a report that cannot be written is said on the
    terminal and makes the exit code 1 (the study's results are kept). ``stdout``,
    ``terminal``: the real streams (sys.stdout/stderr go to the log meanwhile)."""
    try:
        path = writer(folder, folder / "report.html")
    except Exception as err:  # the results are on disk: say why, exit 1
        print(f"lionmpc reproduce: report of {folder} not written: "
              f"{type(err).__name__}: {err}", file=terminal, flush=True)
        return code or 1
    print(f"report: {path}", file=stdout, flush=True)
    return code
