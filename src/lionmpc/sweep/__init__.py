"""``lionmpc.sweep``: many NMPC charges from one description, run on Dask, into Parquet.

* :mod:`lionmpc.sweep.spec` (its TOML side: ``spec_file``): the sweep description (a
  base charge configuration and its axes), TOML or Python, validated before anything
  runs; stable point ids;
* :mod:`lionmpc.sweep.schema`: the result table (one row per point) and its files;
* :mod:`lionmpc.sweep.worker`: one point on a worker (cached controllers);
* :mod:`lionmpc.sweep.execute`: :func:`run_sweep` (Dask distributed, resume).
"""

from lionmpc.sweep.execute import SweepProgress, SweepResult, run_sweep
from lionmpc.sweep.schema import METRIC_NAMES, STATUSES, read_results
from lionmpc.sweep.spec import (
    Point,
    RandomParameter,
    SweepPoints,
    SweepSpec,
    dumps_spec,
    load_spec,
    loads_spec,
    point_id,
)

__all__ = [
    "METRIC_NAMES",
    "STATUSES",
    "Point",
    "RandomParameter",
    "SweepPoints",
    "SweepProgress",
    "SweepResult",
    "SweepSpec",
    "dumps_spec",
    "load_spec",
    "loads_spec",
    "point_id",
    "read_results",
    "run_sweep",
]
