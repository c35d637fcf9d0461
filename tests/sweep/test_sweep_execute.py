"""A dozen-point sweep on a Dask LocalCluster: rows, an interrupted sweep resumed to the
same rows as an uninterrupted one, a failing point recorded with its reason, the
worker's cache reused."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

pytest.importorskip("dask")
pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

from lionmpc.charge import ChargeConfig
from lionmpc.sweep.execute import finished_ids, run_sweep
from lionmpc.sweep.schema import VOLATILE, columns, part_files, read_results
from lionmpc.sweep.spec import SweepSpec
from lionmpc.sweep.worker import WorkerCache, run_point

#: a cheap charge: the paper cell on the coarsest mesh, 5 samples of 120 s at 3C
CHEAP = dict(params="paper", n_points=1, plant_n_r=3, model_n_r=2, dt=120.0, t_max=600.0,
             substeps=2, i_max=63.0, p=2)


def _spec(**kw) -> SweepSpec:
    # 3 x 4 = 12 points; p = 1 with m = 2 would be invalid: (1, 2) is skipped
    return SweepSpec(base=ChargeConfig(**CHEAP),
                     grid=(("tuning.p", (1, 2, 3)), ("tuning.m", (1, 2))),
                     mismatch=(("Ds_p", (-30.0, 30.0)),), **kw)


def _stable(frame):
    return frame.drop(columns=list(VOLATILE)).sort_values("id").reset_index(drop=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted sweep (threads: the cheap start-up for a small sweep)."""
    out = tmp_path_factory.mktemp("ref")
    res = run_sweep(_spec(), out, n_workers=2, processes=False, log=None)
    return res


def test_uninterrupted_sweep_rows(reference):
    res = reference
    # 3 * 2 * 2 = 12 combinations, (p=1, m=2) x 2 mismatches skipped
    assert (res.n_points, res.n_skipped, res.n_run, res.n_resumed) == (10, 2, 10, 0)
    rows = res.rows
    assert list(rows.columns) == list(columns(("tuning.p", "tuning.m", "mismatch.Ds_p [%]")))
    assert len(part_files(res.out)) == 10 and list(rows["point"]) == list(range(10))
    assert (rows["status"] == "completed").all(), rows[["status", "reason"]]
    assert (rows["reason"] == "all 5 steps").all()
    # 5 samples of 120 s at the 63 A/m2 limit (the SOC target is far): 63 * 600 / 3600
    assert rows["Charge passed [A.h.m-2]"].to_numpy() == pytest.approx(10.5, rel=1e-9)
    assert (rows["Steps"] == 5).all() and (rows["Failed steps"] == 0).all()
    assert rows["Time to 80 % SOC [s]"].isna().all()  # ~50 % after 600 s
    # a slower plant (Ds_p -30 %) has the higher surface concentration, higher voltage
    v = rows.groupby("mismatch.Ds_p [%]")["Max cell voltage [V]"].mean()
    assert v[-30.0] > v[30.0]
    assert rows["worker"].str.startswith(("tcp://", "inproc://")).all()


def test_interrupted_sweep_resumes_to_the_same_rows(reference, tmp_path):
    class Stop(Exception):
        pass

    def stop_after_4(ev):
        if ev.done >= 4:
            raise Stop

    with pytest.raises(Stop):
        run_sweep(_spec(), tmp_path, n_workers=2, processes=False, progress=stop_after_4,
                  log=None)
    first = finished_ids(tmp_path)
    assert len(first) == 4
    seen = []
    res = run_sweep(_spec(), tmp_path, n_workers=2, processes=False, log=None,
                    progress=seen.append)
    assert (res.n_resumed, res.n_run) == (4, 6)
    assert seen[0].row is None and seen[0].total == 6 and seen[-1].done == 6
    assert not {ev.row["id"] for ev in seen[1:]} & first  # finished points not rerun
    a, b = _stable(res.rows), _stable(reference.rows)
    # the same NLPs from the same states: identical numbers (IPOPT and IDAS are
    # deterministic in one build; a cached controller starts cold, as a new one)
    assert a.equals(b), (a.compare(b) if a.shape == b.shape else (a.shape, b.shape))
    # a third call has nothing to do
    again = run_sweep(_spec(), tmp_path, n_workers=1, processes=False, log=None)
    assert (again.n_run, again.n_resumed) == (0, 10)
    with pytest.raises(ValueError, match="already holds sweep rows"):
        run_sweep(_spec(), tmp_path, resume=False, log=None)


def test_failing_point_is_a_row_with_its_reason(tmp_path):
    # Ds_p -99 %: the plant's particles cannot take 3C, their surface saturates and the
    # plant leaves the model's domain; the +0 % point runs normally beside it
    spec = SweepSpec(base=ChargeConfig(**CHEAP), mismatch=(("Ds_p", (-99.0, 0.0)),),
                     trajectories=True)
    res = run_sweep(spec, tmp_path, n_workers=1, processes=False, log=None)
    rows = res.rows.set_index("mismatch.Ds_p [%]")
    assert rows.loc[0.0, "status"] == "completed"
    assert rows.loc[-99.0, "status"] == "failed"
    assert "left the model's domain" in rows.loc[-99.0, "reason"]
    assert res.n_failed == 1
    traj = sorted(p.name for p in (tmp_path / "trajectories").iterdir())
    assert traj == sorted(f"{i}.parquet" for i in res.rows["id"])  # data kept
    # an exception on the worker: a row too (a bad option reaching a worker)
    task = spec.points().points[0].task()
    task["config"]["p"] = 0
    row = run_point(task, WorkerCache())
    assert row["status"] == "failed"
    assert row["reason"].startswith("ValueError: --p (tuning.p) must be in [1, 100]")
    assert math.isnan(row["Max cell voltage [V]"]) and row["Steps"] == 0


def test_worker_cache_builds_each_nlp_once():
    spec = SweepSpec(base=ChargeConfig(**CHEAP), grid=(("tuning.p", (1, 2)),),
                     mismatch=(("Ds_p", (-30.0, 0.0, 30.0)),))
    cache = WorkerCache()
    rows = [run_point(p.task(), cache) for p in spec.points().points]
    assert all(r["status"] == "completed" for r in rows)
    # 2 NLPs (p = 1, 2) for 6 points; 3 plants (a mismatch changes only the plant)
    assert cache.builds["controller"] == 2 and cache.hits["controller"] == 4
    assert cache.builds["plant"] == 3 and cache.hits["plant"] == 3
    assert cache.builds["model"] == 1
    # a fresh build gives the same row as the cached one
    again = run_point(spec.points().points[-1].task(), WorkerCache())
    keep = [k for k in rows[-1] if k not in VOLATILE]
    assert pd.Series({k: again[k] for k in keep}).equals(pd.Series({k: rows[-1][k]
                                                                     for k in keep}))


SCRIPT = """
import sys
from lionmpc.charge import ChargeConfig
from lionmpc.sweep.execute import run_sweep
from lionmpc.sweep.spec import SweepSpec
CHEAP = {cheap!r}
if __name__ == "__main__":
    spec = SweepSpec(base=ChargeConfig(**CHEAP),
                     grid=(("tuning.p", (1, 2, 3)), ("tuning.m", (1, 2))),
                     mismatch=(("Ds_p", (-30.0, 30.0)),))
    run_sweep(spec, sys.argv[1], n_workers=2, processes=True, log=None)
"""


@pytest.mark.slow
def test_killed_sweep_on_worker_processes_resumes(reference, tmp_path):
    """SIGKILL of the whole sweep (client, scheduler, worker processes) after 3 rows,
    then the same sweep again: finished rows are kept whole and not rerun."""
    script = tmp_path / "sweep_run.py"
    script.write_text(SCRIPT.format(cheap=CHEAP))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, str(script), str(out)], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120.0
        while len(part_files(out)) < 3 and time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the session this test started
        proc.wait()
    n_before = len(part_files(out))
    assert 3 <= n_before < 10, n_before
    read_results(out)  # every file there is complete
    # (resumed in threads: the cheaper start; what matters is the folder the kill left)
    res = run_sweep(_spec(), out, n_workers=1, processes=False, log=None)
    assert res.n_resumed == n_before and res.n_run == 10 - n_before
    assert _stable(res.rows).equals(_stable(reference.rows))


def _exit_worker() -> None:
    os._exit(1)


@pytest.mark.slow
def test_lost_worker_point_is_a_failed_row_and_the_sweep_goes_on(tmp_path):
    """Dask's tools: the worker process is killed (``client.run(os._exit)``) while it
    holds points; with no retries allowed, those points become ``"failed"`` rows naming
    the lost worker, the nanny restarts the worker and the other points run."""
    import dask
    from distributed import Client, LocalCluster

    killed = []
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), \
            LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                         dashboard_address=":0", silence_logs=50) as cluster, \
            Client(cluster) as client:
        def kill_once(ev):
            if ev.row is not None and not killed:
                killed.append(ev.row["id"])
                # (the worker's connection closes under the call)
                with contextlib.suppress(Exception):
                    client.run(_exit_worker)

        res = run_sweep(_spec(), tmp_path, scheduler=client, progress=kill_once, log=None)
    rows = res.rows
    assert len(rows) == 10  # every point has its row
    lost = rows[rows["reason"].str.startswith("worker lost")]
    assert len(lost) >= 1 and (lost["status"] == "failed").all()
    assert (rows.loc[~rows.index.isin(lost.index), "status"] == "completed").all()
    assert res.n_failed == len(lost)
