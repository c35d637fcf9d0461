"""The command line, end to end on the thin-film study."""

from __future__ import annotations

import pandas as pd

from lionmpc.cli import main


def test_reproduce_thinfilm_writes_figure_csv_and_table(tmp_path):
    assert main(["reproduce", "thinfilm", "--out", str(tmp_path), "--no-progress"]) == 0
    out = tmp_path / "thinfilm"
    assert (out / "fig3-thinfilm.png").stat().st_size > 10_000
    for I_max in (2, 3):
        df = pd.read_csv(out / f"thinfilm-Imax{I_max}.csv")
        assert {"Time [s]", "Plant Mole fraction of Ni(OH)2 [-]", "Plant Interface potential [V]",
                "Setpoint Mole fraction of Ni(OH)2 [-]", "NMPC solve time [s]",
                "NMPC status"} <= set(df.columns)
        # the run ends at the setpoint (0.01: the study's tracking tolerance)
        assert abs(df["Plant Mole fraction of Ni(OH)2 [-]"].iloc[-1] - 0.9) < 0.01
    table = (out / "thinfilm-timing.md").read_text()
    assert "median NMPC step" in table and "0.0088" in table
