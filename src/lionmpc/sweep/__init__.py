"""``lionmpc.sweep``: many NMPC charges from one description, run on Dask, into Parquet.

* :mod:`lionmpc.sweep.spec`: the sweep description (a base charge configuration and
  its axes), TOML or Python, validated before anything runs; stable point ids;
* :mod:`lionmpc.sweep.schema`: the result table (one row per point) and its files;
* :mod:`lionmpc.sweep.worker`: one point on a worker (cached controllers);
* :mod:`lionmpc.sweep.execute`: :func:`run_sweep` (Dask distributed, resume).
"""
