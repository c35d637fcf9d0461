"""Former module of the P2D NMPC studies, kept as an import path: everything moved to
the :mod:`lionmpc.studies.p2d` package (config, runs, comparison, report, reproduce)."""

from lionmpc.studies.p2d import *  # noqa: F403
from lionmpc.studies.p2d import __all__  # noqa: F401
