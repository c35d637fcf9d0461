"""``lionmpc reproduce estimation``: its place among the targets and the options it
refuses (the end-to-end run is in tests/studies/test_estimation_study.py)."""

from __future__ import annotations

import pytest

from lionmpc.cli import main
from lionmpc.cli import reproduce as cli


def test_estimation_is_a_target_but_not_part_of_all():
    assert "estimation" in cli.EXTRA and "estimation" not in cli.STUDIES
    assert "estimation" in cli.REPORTED  # its folder gets a report.html


@pytest.mark.parametrize("opt", [["--params", "paper"], ["--model-params", "paper"],
                                 ["--c-rate", "2"]])
def test_cell_options_are_refused_before_anything_runs(tmp_path, capsys, opt):
    out = tmp_path / "out"
    code = main(["reproduce", "estimation", *opt, "--quick", "--no-progress",
                 "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert "the estimation study" in err[0] and "Tables AIII/AIV" in err[0]
    assert not out.exists()


def test_help_names_the_target(capsys):
    assert main(["reproduce", "--help"]) == 0
    assert "'estimation' the output-feedback study" in " ".join(capsys.readouterr().out.split())
