"""The loop records what the estimator says: its diagnostics, the back-off it causes and
the controller model's outputs at the estimate; records keep them and resume with them.

Thin film (fast): the EKF measures the interface potential ``z``; the bounded output is
the mole fraction ``y``, the state itself (so ``sigma_y = sqrt(P)`` exactly).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from loop_cases import TF_DT, FaultyPlant, thinfilm_config, thinfilm_ekf, thinfilm_models

from lionmpc.control import NMPC, ClosedLoopResult, run_closed_loop
from lionmpc.control.recording import CHECKPOINT, read_checkpoints, read_table
from lionmpc.models.simulator import Simulator
from lionmpc.models.thinfilm import thin_film_initial_state

N = 20
K_INT = 12
Y_MAX = 0.85  # below the setpoint 0.9: the bound is active from about step 8 on
Q95 = 1.645
LABEL = "Mole fraction of Ni(OH)2 [-]"


class DiagEKF:
    """The thin-film EKF with ``diagnostics()`` (a number and a text entry), as an
    estimator of another branch may have them."""

    def __init__(self, model):
        # the textbook update (iterations=1): with the default iterated one the run
        # reaches y = 0.8504 at step 13, above the tightened bound 0.85 - b (b = 0.0068),
        # where the plan is degenerate and the resumed (fresh) SQP solver returns u = 0
        # against the uninterrupted run's 0.0047 from the same estimate and back-off
        # (measured; x_hat and b equal to the last bit at that step): a resume test
        # needs a run whose plan is unique, which this one is (resume within 2e-6)
        self.ekf = thinfilm_ekf(model, iterations=1)

    def observe(self, y, u):
        return self.ekf.observe(y, u)

    @property
    def covariance(self):
        return self.ekf.P.copy()

    def diagnostics(self):
        inn = self.ekf.innovations
        return {"innovation z": float(inn[-1][0]) if inn else float("nan"),
                "phase": "update" if inn else "none"}

    def get_state(self):
        return self.ekf.get_state()

    def set_state(self, state):
        self.ekf.set_state(state)


@pytest.fixture(scope="module")
def tf():
    model, plant_model = thinfilm_models()
    return model, plant_model, thin_film_initial_state(plant_model, 0.05)


def _run(tf, plant=None, estimator="diag", q=Q95, **kw):
    model, plant_model, (x0, z0) = tf
    cfg = thinfilm_config(output_bounds={"y": (-np.inf, Y_MAX)}, backoff_quantile=q)
    extra = {}
    if estimator == "diag":
        extra = {"estimator": DiagEKF(model), "measurement_noise": {"z": 1e-3}, "seed": 7}
    return run_closed_loop(NMPC(model, cfg), plant or Simulator(plant_model, TF_DT, substeps=3),
                           x0, z0, N, u0=0.0, **extra, **kw)


@pytest.fixture(scope="module")
def of_run(tf, tmp_path_factory):
    folder = tmp_path_factory.mktemp("of")
    return _run(tf, record=folder), folder


def test_output_feedback_records_backoff_estimate_and_diagnostics(of_run):
    res, folder = of_run
    f = res.to_frame()
    for col in (f"Plant {LABEL}", f"Estimated {LABEL}", f"Back-off {LABEL}",
                "Estimator innovation z", "Estimator phase"):
        assert col in f.columns, col
    # back-off = q sqrt(P) with P the EKF's covariance after that step's update, read
    # independently from the checkpointed estimator state of each step
    _, steps = read_checkpoints(folder)
    P = np.array([s["state"]["estimator"]["P"][0, 0] for s in steps])
    np.testing.assert_allclose(f[f"Back-off {LABEL}"], Q95 * np.sqrt(P), rtol=1e-12)
    assert f[f"Back-off {LABEL}"].min() > 0
    inn = steps[-1]["state"]["estimator"]["innovations"][:, 0]
    np.testing.assert_array_equal(f["Estimator innovation z"], inn)
    assert set(f["Estimator phase"]) == {"update"}
    np.testing.assert_array_equal(f[f"Estimated {LABEL}"], res.x_hat[:, 0])  # y is the state


def test_the_plant_keeps_the_tightened_bound(tf, of_run):
    # measured: without back-off the plant's dense y reaches 0.8576 (7.6e-3 above
    # Y_MAX: the EKF's estimate lags the plant with W + 10 %); with it 0.8504 (4e-4 above,
    # the plant-model mismatch the back-off does not cover). Thresholds between the two.
    with_b = of_run[0].output("y", dense=True).max()
    off = _run(tf, q=None)
    assert with_b <= Y_MAX + 1.5e-3
    assert off.output("y", dense=True).max() >= Y_MAX + 5e-3
    assert np.all(off.backoff["y"] == 0.0)


def test_state_feedback_is_unchanged_bit_for_bit(tf):
    # no covariance: the default quantile does nothing; same numbers as switched off
    a, b = _run(tf, estimator=None), _run(tf, estimator=None, q=None)
    for name in ("u", "y", "y_dense", "x", "plan", "iterations"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert np.all(a.backoff["y"] == 0.0)
    f = a.to_frame()
    # the estimate is the plant state: estimated y is the plant's y at each sample
    np.testing.assert_array_equal(f[f"Estimated {LABEL}"], f[f"Plant {LABEL}"])
    assert not any(c.startswith("Estimator ") for c in f.columns)


def test_load_and_csv_round_trip_the_new_columns(of_run):
    res, folder = of_run
    mem = res.to_frame()
    back = ClosedLoopResult.load(folder).to_frame()
    new = [c for c in mem.columns if c.startswith(("Estimated ", "Back-off ", "Estimator "))]
    assert len(new) == 7  # 4 estimated outputs (I_app is the input), 1 back-off, 2 diag
    for c in new:
        assert back[c].tolist() == mem[c].tolist(), c
    csv = read_table(folder / "steps.csv")
    for c in new:
        if not pd.api.types.is_numeric_dtype(mem[c]):
            assert csv[c].tolist() == mem[c].tolist(), c
        else:  # pandas' CSV float repr round-trips to the last bit or one ulp
            np.testing.assert_allclose(csv[c], mem[c], rtol=1e-15, err_msg=c)


def test_resume_of_an_output_feedback_run_with_backoff(tf, of_run, tmp_path):
    full = of_run[0]
    plant_model = tf[1]
    part = _run(tf, plant=FaultyPlant(plant_model, TF_DT, substeps=3, fail_at=K_INT,
                                      exc=KeyboardInterrupt()), record=tmp_path)
    assert part.outcome == "interrupted" and part.n_steps == K_INT
    res = _run(tf, record=tmp_path, resume=True)
    assert res.outcome == "completed" and res.n_steps == N
    # tolerances as the EKF resume test of test_recording.py (a fresh SQP solver after
    # the resume: multipliers differ at 1e-10, amplified by the flat objective)
    np.testing.assert_allclose(res.u, full.u, rtol=0, atol=2e-6)
    np.testing.assert_allclose(res.backoff["y"], full.backoff["y"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.estimator["innovation z"], full.estimator["innovation z"],
                               rtol=0, atol=1e-7)
    back = ClosedLoopResult.load(tmp_path).to_frame()
    assert list(back.columns) == list(full.to_frame().columns)
    assert len(read_table(tmp_path / "steps.csv")) == N


def test_a_format_1_record_still_loads(of_run, tmp_path):
    res, folder = of_run
    lines = (folder / CHECKPOINT).read_text().splitlines()
    old = []
    for i, line in enumerate(lines):
        d = json.loads(line)
        if i == 0:
            d["format"] = 1
            for key in ("estimate_names", "estimate_labels", "bounded_outputs",
                        "estimator_keys"):
                del d["info"][key]
        else:
            for key in ("y_hat", "backoff", "estimator"):
                del d["step"][key]
        old.append(json.dumps(d))
    (tmp_path / CHECKPOINT).write_text("\n".join(old) + "\n")
    (tmp_path / "run.json").write_text((folder / "run.json").read_text())
    back = ClosedLoopResult.load(tmp_path)
    np.testing.assert_array_equal(back.u, res.u)
    f = back.to_frame()
    assert not any(c.startswith(("Estimated ", "Back-off ", "Estimator ")) for c in f.columns)
    assert back.y_hat.shape == (N, 0)
