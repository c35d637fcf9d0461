"""``lionmpc reproduce p2d|cccv|p2d-model --params FILE`` on a cell that is not the paper's:
end to end on short settings (exit 0, the summary names the cell and its limits are the
cell's), and bad ``--params`` / ``--model-params`` as one line with exit 2 before
anything runs."""

from __future__ import annotations

import hashlib
import json

import pandas as pd
import pytest

from lionmpc.cli import main
from lionmpc.models.p2d import P2DParameters
from lionmpc.studies.p2d import P2DStudy

#: the perturbed paper cell of tests/studies/test_p2d_cells.py (4.1 V, 3.0 V, thicker)
PERTURBED = {"v_max": 4.1, "v_min": 3.0, "ocv_min": 3.0, "l_p": 52e-6, "l_n": 60e-6}


@pytest.fixture(scope="module")
def cell_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cell") / "perturbed.json"
    P2DParameters().replace(**PERTURBED).save(path, title="perturbed paper cell")
    return path


@pytest.fixture(scope="module")
def p2d_on_cell(cell_file, tmp_path_factory):
    # --quick made shorter still (2 NMPC steps per run): the point is the cell's path
    # through the whole study, not the charge
    quick = P2DStudy.quick
    mp = pytest.MonkeyPatch()
    mp.setattr(P2DStudy, "quick", staticmethod(
        lambda **kw: quick(t_max=60.0, vi_duration=60.0, ekf_steps=2, **kw)))
    out = tmp_path_factory.mktemp("reproduce-cell")
    try:
        code = main(["reproduce", "p2d", "--quick", "--params", str(cell_file), "--out",
                     str(out), "--no-progress"])
    finally:
        mp.undo()
    return code, out / "p2d"


def test_p2d_runs_on_the_cell_and_says_which(p2d_on_cell, cell_file):
    code, out = p2d_on_cell
    assert code == 0
    md = (out / "p2d-summary.md").read_text()
    summary = json.loads((out / "p2d-summary.json").read_text())
    assert summary["status"] == "complete"
    plant = summary["study"]["plant"]
    # the cell is named by its file and the file's bytes (hashed here)
    assert plant["file_sha256"] == hashlib.sha256(cell_file.read_bytes()).hexdigest()
    assert plant["title"] == "perturbed paper cell"
    header = md.split("## ", 1)[0]
    assert "Plant cell: perturbed.json (perturbed paper cell)" in header
    assert plant["content_sha256"][:12] in header
    assert "Controller model: the plant's own set" in header
    assert "Voltage window 3-4.1 V (the plant set's cut-offs)" in header
    assert "Plant cell: perturbed.json" in (out / "p2d-timing.md").read_text()
    # the cell's limits: the file's cut-offs, 3C / 8C of its capacity
    keys = json.loads(cell_file.read_text())["Parameters"]
    study = summary["study"]
    assert (study["V_min"], study["V_max"]) == (keys["Lower voltage cut-off [V]"],
                                                keys["Upper voltage cut-off [V]"])
    one_c = plant["one_c_current_A_m2"]
    assert one_c == pytest.approx(25.75, abs=0.01)
    assert summary["cccv_search"]["bracket_A_m2"] == pytest.approx([3 * one_c, 8 * one_c])
    # the runs applied the cell's limit (first moves at the bound), not the paper's 63
    steps = pd.read_csv(out / summary["runs"]["formulation-IV"]["per_step_csv"])
    assert steps["Applied current density [A.m-2]"].iloc[0] == pytest.approx(3 * one_c)
    cccv = pd.read_csv(out / summary["runs"]["cccv"]["dense_csv"])
    assert cccv["Applied current density [A.m-2]"].iloc[0] == pytest.approx(3 * one_c)
    assert (out / f"stress-{8 * one_c:.0f}A.png").stat().st_size > 10_000
    # study.json of the records names the cell too (resume refuses another one)
    rec = json.loads((out / "records" / "study.json").read_text())
    assert rec["plant"]["content_sha256"] == plant["content_sha256"]


@pytest.mark.parametrize(("args", "match"), [
    (["p2d", "--params", "no-such-file.json"], "--params: no-such-file.json: cannot read"),
    (["cccv", "--model-params", "BAD"], "--model-params: BAD"),
    (["p2d", "--params", "thinfilm"], "holds a 'thin film' set"),
    (["thinfilm", "--params", "paper"], "--params: the thinfilm study"),
    (["all", "--params", "paper"], "'all' includes the thinfilm study"),
])
def test_bad_params_are_one_line_and_exit_2(tmp_path, capsys, args, match):
    out = tmp_path / "out"
    code = main(["reproduce", *args, "--quick", "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and match in err[0], err
    assert not out.exists()  # refused before any study (or the output folder) started


def test_bad_json_is_named(tmp_path, capsys):
    bad = tmp_path / "broken.json"
    bad.write_text('{"Header": {"lionmpc": 1, "Kind": "P2D"}, "Parameters": {')
    code = main(["reproduce", "p2d", "--params", str(bad), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith("lionmpc reproduce: error: --params: ") and "broken.json" in err[0]


@pytest.mark.parametrize(("args", "match"), [
    (["p2d", "--c-rate", "0"], "--c-rate must be a C-rate in (0, 100]"),
    (["cccv", "--stress-c-rate", "nan"], "--stress-c-rate must be a C-rate"),
    (["p2d-model", "--stress-c-rate", "4"], "p2d-model has no stress study"),
    (["thinfilm", "--c-rate", "1"], "the thinfilm study"),
])
def test_bad_c_rates_are_one_line_and_exit_2(tmp_path, capsys, args, match):
    out = tmp_path / "out"
    code = main(["reproduce", *args, "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and match in err[0], err
    assert not out.exists()


@pytest.mark.slow
def test_p2d_model_on_the_cell(cell_file, tmp_path):
    # Figs. A1/A2 on the perturbed cell against the paper's controller model: both
    # charged at 3C of the plant to the plant's 4.1 V cut-off (~40 s on 2 busy cores)
    code = main(["reproduce", "p2d-model", "--params", str(cell_file), "--model-params",
                 "paper-controller", "--out", str(tmp_path), "--no-progress"])
    assert code == 0
    out = tmp_path / "p2d-model"
    md = (out / "p2d-model-summary.md").read_text()
    assert "Plant cell: perturbed.json (perturbed paper cell)" in md
    assert "Controller model: paper-controller" in md and "Fig. A2: max" in md
    keys = json.loads(cell_file.read_text())["Parameters"]
    v_max = keys["Upper voltage cut-off [V]"]
    conv = pd.read_csv(out / "p2d_convergence.csv")
    for _, run in conv.groupby("N"):  # each N stops on the cell's cut-off (event, 1e-5 V)
        assert run["Cell voltage [V]"].iloc[-1] == pytest.approx(v_max, abs=1e-4)
    mp = pd.read_csv(out / "p2d_model_plant.csv")
    assert set(mp["Case"]) == {"plant (perturbed.json)", "model (paper-controller)"}
    one_c = P2DStudy(plant_params=str(cell_file)).plant.params.one_c_current
    for _, run in mp.groupby("Case"):
        assert run["Applied current density [A.m-2]"].iloc[-1] == pytest.approx(3 * one_c)
        assert run["Cell voltage [V]"].iloc[-1] == pytest.approx(v_max, abs=1e-4)
