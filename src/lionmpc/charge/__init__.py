"""``lionmpc charge``: NMPC charging of a cell with the user's formulation, limits and
tuning, from the command line or a TOML config file, into a reproducible run folder.

See :mod:`lionmpc.charge.config` (the options and the decisions behind their defaults)
and :mod:`lionmpc.charge.run` (what a run folder holds).
"""

from lionmpc.charge.config import (
    OPTIONS,
    ChargeConfig,
    Option,
    apply_mismatch,
    config_from_sources,
    dumps_config,
    load_config,
    parse_mismatch,
    reference_markdown,
)
from lionmpc.charge.run import ChargeResult, format_summary, run_charge

__all__ = [
    "OPTIONS",
    "ChargeConfig",
    "ChargeResult",
    "Option",
    "apply_mismatch",
    "config_from_sources",
    "dumps_config",
    "format_summary",
    "load_config",
    "parse_mismatch",
    "reference_markdown",
    "run_charge",
]
