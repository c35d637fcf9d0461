"""``lionmpc reproduce``: the paper's studies as figures, CSV files and tables."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

STUDIES = ("thinfilm", "p2d-model", "p2d")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="run the paper's studies and write figures and tables")
    p.add_argument("study", nargs="?", default="all", choices=("all", *STUDIES),
                   help="which study (default: all)")
    p.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    studies = STUDIES if args.study == "all" else (args.study,)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    for name in studies:
        t0 = time.perf_counter()
        if name == "thinfilm":
            from lionmpc.studies.thinfilm import reproduce_thinfilm

            reproduce_thinfilm(out / "thinfilm", progress=not args.no_progress)
        elif name == "p2d-model":
            from lionmpc.studies.p2d_model import reproduce_p2d_model

            reproduce_p2d_model(out / "p2d-model")
        elif name == "p2d":
            from lionmpc.studies.p2d_nmpc import reproduce_p2d

            reproduce_p2d(out / "p2d", progress=not args.no_progress)
        print(f"{name}: done in {time.perf_counter() - t0:.1f} s -> {out / name}")
    return 0
