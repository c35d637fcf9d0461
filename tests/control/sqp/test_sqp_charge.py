"""``lionmpc charge --transcription sqp``: the same run as the default IPOPT collocation
(the charge CLI builds its NMPCConfig with the transcription of the table)."""

from __future__ import annotations

import pandas as pd
import pytest

from lionmpc.charge import ChargeConfig
from lionmpc.cli import main
from lionmpc.models.p2d import P2DParameters

I_COL = "Applied current density [A.m-2]"


def test_sqp_is_a_charge_transcription() -> None:
    assert ChargeConfig(transcription="sqp").transcription == "sqp"
    with pytest.raises(ValueError, match="transcription"):
        ChargeConfig(transcription="rti")


@pytest.mark.slow
def test_charge_with_sqp_same_currents_as_collocation(tmp_path, capsys) -> None:
    """min-time with an active voltage bound (60 mV above the rested OCV at 50 % SOC):
    the SQP's currents are IPOPT collocation's (measured max |dI| below 1e-4 A/m^2 over
    the study's loops, benchmarks/bench_sqp.py; 1e-3 A/m^2 allowed) and the bound holds
    in the plant's dense trajectory as with collocation."""
    v_max = round(P2DParameters().ocv_at_soc(50.0) + 0.06, 3)
    runs = {}
    for tr in ("collocation", "sqp"):
        out = tmp_path / tr
        code = main(["charge", "--out", str(out), "--soc0", "50", "--objective", "min-time",
                     "--i-max", "80", "--v-max", str(v_max), "--t-max", "150",
                     "--no-progress", "--transcription", tr])
        capsys.readouterr()
        assert code == 0
        runs[tr] = (pd.read_csv(out / "charge.csv"), pd.read_csv(out / "charge-dense.csv"))
    i_c, i_s = runs["collocation"][0][I_COL].to_numpy(), runs["sqp"][0][I_COL].to_numpy()
    assert len(i_c) == len(i_s) and i_s[-1] < 79.0  # the bound cut the current back
    assert abs(i_c - i_s).max() <= 1e-3
    v = runs["sqp"][1]["Plant Cell voltage [V]"].to_numpy()
    assert v.max() <= v_max + 1e-3  # the margin of tests/cli/test_charge.py
