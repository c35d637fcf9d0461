"""``lionmpc reproduce p2d --resume`` (issue 8, "Nothing lost"): a SIGKILL in the middle
of the study leaves every completed step in ``<out>/p2d/records/<run>/``; ``--resume``
completes the study to the CSVs and summary of an uninterrupted run; ``--resume`` on a
finished folder recomputes no run; an existing record is never overwritten without it.

The uninterrupted ``--quick`` study takes ~25 s on 2 cores, the killed one ~10 s, its
resume ~20 s and a resume of a finished folder ~15 s (NMPC set-up, CC-CV runs, plots).
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lionmpc.cli import main
from lionmpc.control.recording import complete_lines
from lionmpc.studies.p2d import P2DStudy

CMD = "import sys; from lionmpc.cli import main; sys.exit(main(sys.argv[1:]))"
ARGS = ["reproduce", "p2d", "--quick", "--no-progress"]

#: per-step columns not compared: wall-clock measurements (never equal between two
#: runs; "Deadline missed" compares a solve time against dt) and IPOPT's iteration
#: count, which is not reproducible either (Formulation VI's first step, a fresh solve
#: in every run, never a resumed one, took 11, 14 and 15 iterations in three
#: uninterrupted runs): a solver diagnostic, not a result
TIMING_COLUMNS = ("NMPC solve time [s]", "Step time [s]", "Deadline missed",
                  "NMPC iterations [-]")

#: Tolerances of the resumed study against the uninterrupted one. Two *uninterrupted*
#: --quick studies already differ (IPOPT with MUMPS is not bit-reproducible from run to
#: run here): measured up to 1.9e-7 A/m^2 (3.1e-9 relative) in the applied current of
#: Formulation VI's first step, which sits at the bound 63 A/m^2 within the interior
#: point's tolerance (tol = 1e-8 on u / u_scale, u_scale = 63 A/m^2), and in the plans;
#: <= 1e-11 relative in the plant data; up to 2.4e-8 V in the "NMPC prediction error"
#: diagnostics (values of 1e-7..4e-5 V computed from the optimizer's prediction). A
#: resume restarts from the checkpointed state (shortest round-trip floats) and the
#: restored warm start, so it differs by the same solver-level noise at most
#: (measured: the killed-and-resumed run, Formulation V killed after 2 of 10 steps,
#: equal to the last bit; the largest differences per file are printed).
#: Tolerances: 1e-7 relative (30x the measured 3.1e-9; 6 uA/m^2 on 63 A/m^2) + 1e-9
#: absolute for every number, 2e-7 V absolute for the
#: prediction-error diagnostics (8x the measured noise). A resume that lost, repeated
#: or re-ran steps differs by far more (percent of SOC) or in the row count.
RTOL, ATOL = 1e-7, 1e-9
PRED_ATOL = 2e-7


def _cli(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", CMD, *ARGS, "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "res"
    done = _cli(out)
    assert done.returncode == 0, done.stderr
    return out


def _status(folder: Path) -> tuple[str, int]:
    """(outcome in run.json, complete checkpoint step lines) of a record folder."""
    try:
        outcome = json.loads((folder / "run.json").read_text())["outcome"]
    except (OSError, ValueError, KeyError):  # not yet written, or being replaced
        return "", 0
    return outcome, max(0, len(complete_lines(folder / "checkpoint.jsonl")) - 1)


def _digests(records: Path) -> dict[str, tuple[str, int]]:
    """(sha256, mtime_ns) of every file of every run record."""
    return {str(f.relative_to(records)): (hashlib.sha256(f.read_bytes()).hexdigest(),
                                          f.stat().st_mtime_ns)
            for f in sorted(records.glob("*/*"))}


def _same_json(a, b, where="summary"):
    """Recursive comparison with float tolerance; returns the largest difference."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), where
        return max([0.0] + [_same_json(a[k], b[k], f"{where}.{k}") for k in a])
    if isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        return max([0.0] + [_same_json(x, y, f"{where}[{i}]")
                            for i, (x, y) in enumerate(zip(a, b, strict=True))])
    if isinstance(a, float) and not isinstance(b, bool) and isinstance(b, int | float):
        assert math.isclose(a, b, rel_tol=RTOL, abs_tol=ATOL), (where, a, b)
        return abs(a - b)
    assert a == b, (where, a, b)
    return 0.0


def _same_csv(path_a: Path, path_b: Path) -> float:
    """Assert two CSVs equal (within the tolerances, timings skipped); returns the
    largest relative difference outside the prediction-error diagnostics."""
    a, b = pd.read_csv(path_a), pd.read_csv(path_b)
    assert list(a.columns) == list(b.columns) and len(a) == len(b), path_a.name
    worst = 0.0
    for col in a.columns:
        if col in TIMING_COLUMNS:
            continue
        if pd.api.types.is_numeric_dtype(a[col]) and a[col].dtype != bool:
            x, y = a[col].to_numpy(float), b[col].to_numpy(float)
            atol = PRED_ATOL if col.startswith("NMPC prediction error") else ATOL
            np.testing.assert_allclose(x, y, rtol=RTOL, atol=atol, equal_nan=True,
                                       err_msg=f"{path_a.name}: {col}")
            d = np.abs(x - y) / np.maximum(np.abs(y), 1e-300)
            if atol == ATOL and np.isfinite(d).any():
                worst = max(worst, float(np.nanmax(d)))
        else:
            assert a[col].astype(str).tolist() == b[col].astype(str).tolist(), \
                f"{path_a.name}: {col}"
    return worst


def _kill_mid_study(out: Path) -> tuple[str, int, dict[str, tuple[str, int]]]:
    """Start the study, SIGKILL it once a run has finished and a later one has recorded
    at least 2 steps; returns (killed run, its recorded steps, digests of the records of
    the runs finished by then)."""
    records = out / "p2d" / "records"
    proc = subprocess.Popen([sys.executable, "-c", CMD, *ARGS, "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    killed = None
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            status = {f.name: _status(f) for f in records.glob("*") if f.is_dir()}
            finished = [n for n, (o, _) in status.items() if o not in ("", "running")]
            running = [n for n, (o, k) in status.items() if o == "running" and k >= 2]
            if finished and running:
                proc.send_signal(signal.SIGKILL)
                killed = running[0]
                break
            time.sleep(0.02)
    finally:
        if proc.poll() is None and killed is None:
            proc.kill()
        _, err = proc.communicate(timeout=60)
    assert killed is not None, f"no run was caught in progress: {err}"
    assert proc.returncode == -signal.SIGKILL
    outcome, steps = _status(records / killed)
    assert outcome == "running" and steps >= 2  # what a kill leaves behind
    finished = {k: v for k, v in _digests(records).items()
                if _status(records / k.split("/")[0])[0] not in ("", "running")}
    return killed, steps, finished


def test_sigkill_then_resume_equals_the_uninterrupted_study(uninterrupted, tmp_path):
    out = tmp_path / "res"
    killed, steps, finished = _kill_mid_study(out)
    records = out / "p2d" / "records"
    # every completed step of the killed run is readable on disk
    assert len(pd.read_csv(records / killed / "steps.csv")) >= steps
    before = (records / killed / "checkpoint.jsonl").read_text().split("\n")[: steps + 1]

    # without --resume the folder is refused before anything runs, nothing touched
    refused = _cli(out)
    assert refused.returncode == 2 and "--resume" in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr
    assert _status(records / killed) == ("running", steps)

    done = _cli(out, "--resume")
    assert done.returncode == 0, done.stderr
    assert "p2d: done" in done.stdout and "Traceback" not in done.stderr
    # the runs finished before the kill were loaded: their record files untouched
    after = _digests(records)
    assert {k: after[k] for k in finished} == finished
    # the killed run continued from its last completed step (its steps kept, not redone)
    lines = (records / killed / "checkpoint.jsonl").read_text().split("\n")
    assert lines[: steps + 1] == before
    side = json.loads((records / killed / "run.json").read_text())
    assert side["outcome"] in ("completed", "stop condition")

    full = uninterrupted / "p2d"
    csvs = sorted(p.name for p in full.glob("*.csv"))
    assert csvs == sorted(p.name for p in (out / "p2d").glob("*.csv"))
    worst = {name: _same_csv(out / "p2d" / name, full / name) for name in csvs}
    a = json.loads((out / "p2d" / "p2d-summary.json").read_text())
    b = json.loads((full / "p2d-summary.json").read_text())
    assert a["status"] == "complete"
    worst["p2d-summary.json"] = _same_json(a, b)
    print(f"killed {killed} after {steps} steps; largest differences: {worst}")


def test_resume_of_a_finished_study_recomputes_nothing(uninterrupted, tmp_path):
    out = tmp_path / "res"
    shutil.copytree(uninterrupted, out)  # copy2: same contents and mtimes
    records = out / "p2d" / "records"
    before = _digests(records)
    summary = (out / "p2d" / "p2d-summary.json").read_text()
    done = _cli(out, "--resume")
    assert done.returncode == 0, done.stderr
    # every run was loaded: no record file was rewritten (contents and mtimes)
    assert _digests(records) == before
    # and the study's outputs, written again from the loaded runs, are the same
    assert (out / "p2d" / "p2d-summary.json").read_text() == summary
    for name in ("formulation-IV.csv", "formulation-IV-ekf-dense.csv"):
        assert _same_csv(out / "p2d" / name, uninterrupted / "p2d" / name) == 0.0


def test_existing_records_are_refused_without_resume(tmp_path, capsys):
    """Exit 2 before any computation, naming --resume; a folder recorded with other
    settings is refused by --resume too (the first differing setting named)."""
    rec = tmp_path / "p2d" / "records" / "formulation-IV"
    rec.mkdir(parents=True)
    (rec / "run.json").write_text('{"outcome": "running"}')
    full = P2DStudy().settings()  # recorded without --quick
    (tmp_path / "p2d" / "records" / "study.json").write_text(json.dumps(full))
    assert main([*ARGS, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "records" in err
    assert main([*ARGS, "--out", str(tmp_path), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "ekf_steps, t_max, vi_duration" in err and "recorded 90, now 6" in err
    # nothing ran: no summary, no other record
    assert not (tmp_path / "p2d" / "p2d-summary.json").exists()
    assert sorted(p.name for p in (tmp_path / "p2d" / "records").iterdir()) == [
        "formulation-IV", "study.json"]
