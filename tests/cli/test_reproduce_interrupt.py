"""A real SIGINT / SIGTERM to ``lionmpc reproduce p2d`` in a subprocess: the run stops
with exit code 130 / 143, never prints "done", keeps the completed runs and marks the
summary interrupted (issue 8 item 1: it used to print "done" and exit 0)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from lionmpc.studies.p2d import INTERRUPTED_MARK, P2DStudy

CMD = "import sys; from lionmpc.cli import main; sys.exit(main(sys.argv[1:]))"


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_stops_reproduce_and_marks_the_summary(tmp_path, sig, code):
    out = tmp_path / "res"
    proc = subprocess.Popen([sys.executable, "-c", CMD, "reproduce", "p2d", "--quick",
                             "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = out / "p2d" / "formulation-IV-dense.csv"
    deadline = time.monotonic() + 300
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the study ended before the signal could be sent"
    proc.send_signal(sig)  # lands in a later run: the first run's files are complete
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == code, (stdout, stderr)
    assert "done" not in stdout and "interrupted" in stdout
    assert "Traceback" not in stderr
    md = (out / "p2d" / "p2d-summary.md").read_text()
    assert INTERRUPTED_MARK in md.splitlines()[0]
    assert "NMPC against CC-CV" not in md  # the comparison never ran
    summary = json.loads((out / "p2d" / "p2d-summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["signal"] == sig.name
    runs = summary["runs"]
    # the first run finished before the signal: all its steps are on disk
    assert runs["formulation-IV"]["health"]["outcome"] == "completed"
    steps = pd.read_csv(out / "p2d" / "formulation-IV.csv")
    assert len(steps) == round(P2DStudy.quick().t_max / P2DStudy.quick().dt)
    # only the run in progress at the signal may be marked interrupted, and it is last
    outcomes = [r["health"]["outcome"] for r in runs.values() if r["health"]]
    assert "interrupted" not in outcomes[:-1]
    for r in runs.values():  # whatever was written is readable
        assert len(pd.read_csv(out / "p2d" / r["dense_csv"])) > 0
