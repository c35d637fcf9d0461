"""Streaming a run to a record folder, reading it back, resuming it (in-process)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from loop_cases import TF_DT, FaultyPlant, thinfilm_config, thinfilm_ekf, thinfilm_models

from lionmpc.control import NMPC, ClosedLoopResult, run_closed_loop
from lionmpc.control.recording import decode, encode, read_checkpoints, read_table
from lionmpc.control.result import INCOMPLETE
from lionmpc.models.simulator import Simulator
from lionmpc.models.thinfilm import thin_film_initial_state

N = 20
K_INT = 12


@pytest.fixture(scope="module")
def tf():
    model, plant_model = thinfilm_models()
    return model, plant_model, thin_film_initial_state(plant_model, 0.05)


class _Peeking(Simulator):
    """Reads the record folder while the run is going."""

    def __init__(self, *a, folder, **kw):
        super().__init__(*a, **kw)
        self.folder, self.seen = folder, []

    def step_dense(self, x, z, u):
        if (self.folder / "run.json").exists():
            side = json.loads((self.folder / "run.json").read_text())
            self.seen.append((side["outcome"], len(read_table(self.folder / "steps.csv")),
                              len(read_checkpoints(self.folder)[1])))
        return super().step_dense(x, z, u)


def test_every_completed_step_is_on_disk_while_running(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    plant = _Peeking(plant_model, TF_DT, substeps=2, folder=tmp_path)
    res = run_closed_loop(NMPC(model, thinfilm_config()), plant, x0, z0, 6, record=tmp_path)
    # before step k's plant call, steps 0..k-1 are on disk and the run says "running"
    assert plant.seen == [("running", k, k) for k in range(6)]
    assert json.loads((tmp_path / "run.json").read_text())["outcome"] == "completed"
    streamed = read_table(tmp_path / "steps.csv")
    exported = res.to_frame()
    assert list(streamed.columns) == list(exported.columns)
    np.testing.assert_array_equal(streamed["Applied current density [1e-5 A.cm-2]"], res.u[:, 0])
    dense = read_table(tmp_path / "dense.csv")
    np.testing.assert_array_equal(dense["Plant Interface potential [V]"], res.output("z", True))


def test_torn_last_lines_are_dropped(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    res = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT),
                          x0, z0, 5, record=tmp_path)
    # a SIGKILL mid-write leaves an unterminated line in each file
    for name, junk in (("checkpoint.jsonl", '{"k": 5, "step": {"t": 5'),
                       ("steps.csv", "5,500.0,1.2"), ("dense.csv", "5,500.0")):
        with open(tmp_path / name, "a") as f:
            f.write(junk)
    back = ClosedLoopResult.load(tmp_path)
    assert back.n_steps == 5 and len(read_table(tmp_path / "steps.csv")) == 5
    np.testing.assert_array_equal(back.u, res.u)


def test_a_killed_run_never_looks_complete(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT), x0, z0, 4,
                    record=tmp_path)
    side = json.loads((tmp_path / "run.json").read_text())
    side["outcome"] = "running"  # what a SIGKILL leaves behind
    (tmp_path / "run.json").write_text(json.dumps(side))
    back = ClosedLoopResult.load(tmp_path)
    assert back.outcome == INCOMPLETE and not back.completed
    assert "did not finish" in back.stop_reason


def test_record_refuses_to_overwrite_a_run(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    ctrl, plant = NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT)
    run_closed_loop(ctrl, plant, x0, z0, 2, record=tmp_path)
    with pytest.raises(FileExistsError, match="already holds a recorded run"):
        run_closed_loop(ctrl, plant, x0, z0, 2, record=tmp_path)


def test_resume_of_a_finished_run_loads_it(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    first = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT),
                            x0, z0, 5, record=tmp_path)
    plant = FaultyPlant(plant_model, TF_DT)
    again = run_closed_loop(NMPC(model, thinfilm_config()), plant, x0, z0, 5,
                            record=tmp_path, resume=True)
    assert plant.inputs == []  # no recomputation
    assert again.outcome == "completed"
    np.testing.assert_array_equal(again.u, first.u)
    np.testing.assert_array_equal(again.y_dense, first.y_dense)


def test_resume_with_a_different_setup_is_refused(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    plant = FaultyPlant(plant_model, TF_DT, fail_at=2, exc=KeyboardInterrupt())
    run_closed_loop(NMPC(model, thinfilm_config()), plant, x0, z0, 5, record=tmp_path)
    for ctrl, n in ((NMPC(model, thinfilm_config(p=4)), 5), (NMPC(model, thinfilm_config()), 6)):
        with pytest.raises(ValueError, match="different set-up"):
            run_closed_loop(ctrl, Simulator(plant_model, TF_DT), x0, z0, n, record=tmp_path,
                            resume=True)


class _NoStateEstimator:
    def observe(self, y, u_prev):
        return np.array([0.5]), np.array([0.4])


def test_observe_estimator_without_state_cannot_be_resumed(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    plant = FaultyPlant(plant_model, TF_DT)
    with pytest.raises(ValueError, match="no get_state"):
        run_closed_loop(NMPC(model, thinfilm_config()), plant, x0, z0, 3,
                        estimator=_NoStateEstimator(), record=tmp_path, resume=True)
    assert plant.inputs == []


@pytest.mark.parametrize("ekf", [False, True])
def test_resume_after_interrupt_reaches_the_uninterrupted_end_state(tf, tmp_path, ekf):
    model, plant_model, (x0, z0) = tf

    def run(plant, **kw):
        extra = {"estimator": thinfilm_ekf(model), "measurement_noise": {"z": 1e-3},
                 "seed": 5} if ekf else {}
        return run_closed_loop(NMPC(model, thinfilm_config()), plant, x0, z0, N, u0=0.0,
                               **extra, **kw)

    full = run(Simulator(plant_model, TF_DT, substeps=2))
    # interrupted at step 12, where the current leaves its bound (u varies from step 11)
    part = run(FaultyPlant(plant_model, TF_DT, substeps=2, fail_at=K_INT,
                           exc=KeyboardInterrupt()), record=tmp_path)
    assert part.outcome == "interrupted" and part.n_steps == K_INT
    res = run(Simulator(plant_model, TF_DT, substeps=2), record=tmp_path, resume=True)
    assert res.outcome == "completed" and res.n_steps == N
    # the default solver (SQP, shooting) is fresh after the resume: identical arguments
    # give multipliers differing at 1e-10. Worst measured over resume points 2..26:
    # full state feedback 2.9e-11 in the input, 8.9e-13 in y; EKF + noise 2.1e-7 and
    # 6.5e-9 (the flat objective near the setpoint amplifies solver-tolerance noise).
    # Tolerances: about 10x those values.
    atol_u, atol_x = (2e-6, 1e-7) if ekf else (3e-10, 1e-11)
    # the restored warm start (plan and multipliers): the first resumed solve takes the
    # iterations of the uninterrupted one (a cold start there takes more)
    k = K_INT
    assert res.iterations[k] == full.iterations[k], (res.iterations, full.iterations)
    np.testing.assert_allclose(res.u, full.u, rtol=0, atol=atol_u)
    np.testing.assert_allclose(res.x, full.x, rtol=0, atol=atol_x)
    np.testing.assert_allclose(res.x_hat, full.x_hat, rtol=0, atol=atol_x)
    back = ClosedLoopResult.load(tmp_path)
    np.testing.assert_array_equal(back.u, res.u)
    assert len(read_table(tmp_path / "steps.csv")) == N


def test_ekf_state_round_trip(tf):
    model, _, _ = tf
    a, b = thinfilm_ekf(model), thinfilm_ekf(model)
    u = np.array([1.0])
    for y in (0.35, 0.37, 0.38):
        a.observe(np.array([0.1, y, 0, 0, 1.0]), u)
    b.set_state(decode(json.loads(json.dumps(encode(a.get_state())))))
    ya = a.observe(np.array([0.1, 0.39, 0, 0, 1.0]), u)
    yb = b.observe(np.array([0.1, 0.39, 0, 0, 1.0]), u)
    np.testing.assert_array_equal(ya[0], yb[0])
    np.testing.assert_array_equal(a.P, b.P)
    assert len(b.innovations) == 4
    with pytest.raises(ValueError, match="EKF state must have"):
        b.set_state({**a.get_state(), "P": np.eye(2)})


def test_resume_starts_a_new_run_in_an_empty_or_half_created_folder(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    full = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT),
                           x0, z0, 4)
    a = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT), x0, z0,
                        4, record=tmp_path / "new", resume=True)
    assert a.outcome == "completed" and ClosedLoopResult.load(tmp_path / "new").n_steps == 4
    # killed between writing run.json and the checkpoint header
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "run.json").write_text((tmp_path / "new" / "run.json").read_text())
    (tmp_path / "half" / "checkpoint.jsonl").write_text('{"k": -1, "form')
    b = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT), x0, z0,
                        4, record=tmp_path / "half", resume=True)
    np.testing.assert_array_equal(b.u, full.u)
    np.testing.assert_array_equal(ClosedLoopResult.load(tmp_path / "half").u, full.u)


def test_resume_of_a_run_killed_before_its_first_step(tf, tmp_path):
    model, plant_model, (x0, z0) = tf
    full = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT),
                           x0, z0, 4)
    plant = FaultyPlant(plant_model, TF_DT, fail_at=0, exc=KeyboardInterrupt())
    part = run_closed_loop(NMPC(model, thinfilm_config()), plant, x0, z0, 4, record=tmp_path)
    assert part.n_steps == 0 and part.outcome == "interrupted"
    res = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT), x0, z0,
                          4, record=tmp_path, resume=True)
    np.testing.assert_array_equal(res.u, full.u)  # resumed from the header: a fresh start


def test_recording_failure_keeps_the_steps_and_can_be_resumed(tf, tmp_path, monkeypatch):
    from lionmpc.control import recording

    model, plant_model, (x0, z0) = tf
    full = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT),
                           x0, z0, 6)
    append, calls = recording.Recorder.append, []

    def failing_append(self, *args):
        calls.append(1)
        if len(calls) == 4:
            raise OSError(28, "No space left on device")
        return append(self, *args)

    monkeypatch.setattr(recording.Recorder, "append", failing_append)
    part = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT), x0,
                           z0, 6, record=tmp_path)
    assert part.outcome == "recording failed" and "No space left" in part.stop_reason
    assert part.n_steps == 4  # in memory: the step whose write failed is kept too
    assert ClosedLoopResult.load(tmp_path).n_steps == 3
    monkeypatch.setattr(recording.Recorder, "append", append)
    res = run_closed_loop(NMPC(model, thinfilm_config()), Simulator(plant_model, TF_DT), x0, z0,
                          6, record=tmp_path, resume=True)
    assert res.outcome == "completed"
    np.testing.assert_allclose(res.u, full.u, rtol=0, atol=3e-10)  # as the resume test above
