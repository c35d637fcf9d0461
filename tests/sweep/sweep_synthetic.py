"""A synthetic sweep dataset whose answer is known by construction (shared by the sweep
report and CLI tests; no closed loop runs)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pandas as pd

from lionmpc.sweep.safety import ETA, STATUS_OK, T95, VMAX

P, M, DT = "tuning.p", "tuning.m", "tuning.dt [s]"
DS, KP = "mismatch.Ds_p [%]", "mismatch.k_p [%]"
TUNINGS = [(p, m, dt) for p in (2, 4) for m in (1, 2) for dt in (10.0, 30.0)]
PLANTS = list(itertools.product((-30.0, 0.0, 30.0), (-30.0, 30.0)))

# The known answer [construction]: each tuning's plating margin (V) on its nominal plant,
# lowered by up to 0.4 mV by the mismatch (worst at Ds_p = -30 %, k_p = -30 %).
MARGIN = {(2, 1, 10.0): 0.0050, (2, 1, 30.0): 0.0040, (2, 2, 10.0): 0.00055,
          (2, 2, 30.0): -0.0030, (4, 1, 10.0): 0.0020, (4, 1, 30.0): 0.0010,
          (4, 2, 10.0): 0.0030, (4, 2, 30.0): 0.0025}
# (2, 2, 10): worst margin 0.55 - 0.4 - 0.2 = -0.05 mV (eta()), inside the 0.1 mV tolerance
FAILS = {(4, 1, 10.0): (30.0, 30.0)}           # one failed plant: not safe
OVERVOLT = {(4, 2, 10.0): 4.2005}                # V 0.5 mV above 4.2 V: not safe


def eta(t: tuple, ds: float, kp: float) -> float:
    return MARGIN[t] - 0.0004 * ((30.0 - ds) / 60.0 + (30.0 - kp) / 60.0) / 2.0 - (
        0.0002 if t == (2, 2, 10.0) and ds == -30.0 and kp == -30.0 else 0.0)


def t95(t: tuple, ds: float, kp: float) -> float:
    """Faster with p and m, slower with dt; the slowest plant is Ds_p = -30 %."""
    p, m, dt = t
    return 1800.0 - 60.0 * p - 30.0 * m + 5.0 * dt - 2.0 * ds + 0.5 * kp


def synthetic_frame() -> pd.DataFrame:
    rows = []
    for i, (t, (ds, kp)) in enumerate(itertools.product(TUNINGS, PLANTS)):
        failed = FAILS.get(t) == (ds, kp)
        rows.append({
            "id": f"run-{i:04d}", "point": i, "status": "failed" if failed else STATUS_OK,
            "reason": "plant: IDAS failed at t = 120 s" if failed else "",
            P: t[0], M: t[1], DT: t[2], DS: ds, KP: kp,
            "Time to 80 % SOC [s]": np.nan if failed else 0.8 * t95(t, ds, kp),
            T95: np.nan if failed else t95(t, ds, kp),
            "Time to 99 % SOC [s]": np.nan,
            ETA: np.nan if failed else eta(t, ds, kp),
            VMAX: np.nan if failed else OVERVOLT.get(t, 4.19) - 0.001 * (ds == 0.0),
            "Bound violations": 0, "Failed steps": 0, "Step time median [s]": 0.2,
            "Wall time [s]": 30.0, "worker": "local"})
    return pd.DataFrame(rows)



def write_dataset(folder: Path, frame: pd.DataFrame) -> None:
    """``folder/results/part-<id>.parquet``, one row per file as the sweep writes them."""
    (folder / "results").mkdir(parents=True, exist_ok=True)
    for i in range(len(frame)):
        frame.iloc[[i]].to_parquet(folder / "results" / f"part-{frame['id'].iloc[i]}.parquet",
                                   index=False)
