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


def test_rti_and_jit_need_the_sqp_transcription(capsys) -> None:
    for flag in ("--rti", "--jit"):
        with pytest.raises(ValueError, match=f"{flag}.*sqp"):
            ChargeConfig(**{flag[2:]: True})
        code = main(["charge", "--out", "unused-out", flag])
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert code == 2 and flag in err and "sqp" in err
    assert ChargeConfig(transcription="sqp", rti=True).rti
    # the TOML spelling of a bool option
    assert ChargeConfig(transcription="sqp", jit=False, rti=True) != ChargeConfig(
        transcription="sqp")


def test_charge_with_real_time_iterations_keeps_the_bound(tmp_path, capsys) -> None:
    """``--transcription sqp --rti``: one SQP iteration per sample. The same active
    voltage bound as the test below (active from the first sample: ~20 A/m^2 of 80);
    the RTI currents follow the converged SQP's (measured max |dI| 5e-3 A/m^2 here;
    0.91 A/m^2 over the study's whole charges, bench_sqp.py; 0.1 A/m^2 allowed), the
    steps after the first are real-time iterations (their status), and the bound holds
    in the plant's dense trajectory (1 mV: the margin of tests/cli/test_charge.py)."""
    v_max = round(P2DParameters().ocv_at_soc(50.0) + 0.06, 3)
    runs = {}
    for extra in ((), ("--rti",)):
        out = tmp_path / ("rti" if extra else "sqp")
        code = main(["charge", "--out", str(out), "--soc0", "50", "--objective", "min-time",
                     "--i-max", "80", "--v-max", str(v_max), "--t-max", "150",
                     "--n-points", "2", "--no-progress", "--transcription", "sqp", *extra])
        capsys.readouterr()
        assert code == 0
        runs[bool(extra)] = (pd.read_csv(out / "charge.csv"),
                             pd.read_csv(out / "charge-dense.csv"))
        assert "rti = " + ("true" if extra else "false") in (out / "config.toml").read_text()
    i_s, i_r = runs[False][0][I_COL].to_numpy(), runs[True][0][I_COL].to_numpy()
    assert len(i_s) == len(i_r) and i_s[-1] < 79.0  # the bound cut the current back
    assert abs(i_s - i_r).max() <= 0.1
    assert (runs[True][0]["NMPC status"].iloc[1:] == "rti: one iteration").all()
    v = runs[True][1]["Plant Cell voltage [V]"].to_numpy()
    assert v.max() <= v_max + 1e-3
