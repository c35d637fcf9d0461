"""``lionmpc report DIR [--out FILE]``: the self-contained HTML report of a run or a
results folder.

What DIR is decides the report [decision]:

* a run record folder (``run.json`` + ``steps.csv``, from ``record=DIR``), a folder
  holding exactly one run, or a run's ``<run>.csv`` file: the run report;
* the output folder of ``lionmpc reproduce all`` (sub-folders ``thinfilm``,
  ``p2d-model``, ``p2d`` or ``cccv``): the index report, every paper figure and table
  beside the paper's values;
* the output folder of ``lionmpc sweep`` (a ``results/`` Parquet dataset): the sweep
  report (:mod:`lionmpc.sweep.report`: heatmaps, safe region, worst and failed runs);
* any other folder with several runs (a study's ``--out``, e.g. ``results/p2d``): the
  study report, its runs side by side.

``--out`` defaults to ``DIR/report.html`` (for a CSV file: ``<run>-report.html`` beside
it). The file is written whole or not at all (through a temporary file). Exit codes: 0
written; 2 DIR is not a run or results folder, or --out is not writable (one line).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

STUDY_FOLDERS = ("thinfilm", "p2d-model", "p2d", "cccv")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register the ``report`` subcommand."""
    p = sub.add_parser("report", help="write the HTML report of a run or results folder",
                       description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", help="run record folder, run CSV, study --out or reproduce --out")
    p.add_argument("--out", default=None,
                   help="HTML file to write (default: DIR/report.html)")
    p.set_defaults(func=run)


def kind_of(path: Path) -> str:
    """``"run"``, ``"study"``, ``"index"`` or ``"sweep"`` for ``path`` (ValueError naming
    it else)."""
    from lionmpc.report.data import find_runs, is_record_folder
    from lionmpc.sweep.report import is_sweep_folder

    if path.is_file():
        return "run"
    if not path.is_dir():
        raise ValueError(f"DIR {str(path)!r} does not exist")
    if is_record_folder(path):
        return "run"
    if any((path / n).is_dir() for n in STUDY_FOLDERS):
        return "index"
    if is_sweep_folder(path):
        return "sweep"
    n = len(find_runs(path))
    if n == 0:
        raise ValueError(f"DIR {str(path)!r} holds no run (no run record, no <run>.csv "
                         "with its -dense.csv, no study folders)")
    return "run" if n == 1 else "study"


def _out_path(src: Path, out: str | None) -> Path:
    if out is not None and str(out).strip() == "":
        raise ValueError("--out must name a file, got an empty path")
    if out is None:
        path = src.with_name(f"{src.stem}-report.html") if src.is_file() else src / "report.html"
    else:
        path = Path(out).expanduser()
    if path.is_dir():
        raise ValueError(f"--out {str(path)!r} is a folder; give a file name, e.g. "
                         f"{str(path / 'report.html')!r}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out {str(path)!r}: its folder cannot be created "
                         f"({err.strerror or err})") from None
    return path


def run(args: argparse.Namespace) -> int:
    """Write the report; returns the exit code."""
    from lionmpc.report import write_index_report, write_run_report, write_study_report
    from lionmpc.sweep.report import write_sweep_report

    src = Path(args.dir).expanduser()
    kind = kind_of(src)
    path = _out_path(src, args.out)
    writer = {"run": write_run_report, "study": write_study_report,
              "index": write_index_report, "sweep": write_sweep_report}[kind]
    try:
        written = writer(src, path)
    except FileNotFoundError as err:  # a file the folder should hold: a bad DIR
        raise ValueError(str(err)) from None
    print(f"{kind} report: {written}", file=sys.stdout)
    return 0
