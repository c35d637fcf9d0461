"""Parameter sets as data files, functions included.

Decisions:

* **File format: JSON** (:mod:`lionmpc.params.io`), the format of BPX. A file has a
  ``Header`` (``"lionmpc": 1`` = format version, ``Kind`` = ``"P2D"`` or
  ``"thin film"``, free texts) and ``Parameters``.
* **Keys carry their units**, PyBaMM style: ``"Positive particle radius [m]"``
  (:mod:`lionmpc.params.schema` lists every key, its unit and our field). Units are SI
  for the P2D cell (as :class:`~lionmpc.models.p2d.P2DParameters`) and the paper's
  cm-based units for the thin film. A different unit is an error naming the expected
  one; nothing is converted.
* **Functions** (OCPs, electrolyte diffusivity, conductivity, thermodynamic factor) are
  either expression strings in a small whitelisted grammar evaluated by our own tree
  walker into CasADi/NumPy (:mod:`lionmpc.params.expressions`), or 1-D tables
  interpolated by a cubic B-spline with linear extrapolation
  (:mod:`lionmpc.params.tables`).
* **Validation on loading**: type, unit and range of every number (the table
  :data:`~lionmpc.models.p2d.parameters.PARAMETER_RANGES`), the grammar of every
  expression, OCPs strictly decreasing over the stoichiometry window, electrolyte
  properties positive; one-line :class:`ParameterFileError` naming the file and key.
* **Shipped sets** (package data in ``lionmpc/params/data``): ``paper`` (Table AIII with
  the Table AII functions), ``paper-controller`` (Table AIV's controller model) and
  ``thinfilm`` (Table II).

BPX (:mod:`lionmpc.params.bpx`, optional extra ``lionmpc[bpx]``): a BPX file is
recognised by its ``Header.BPX`` and loaded as it is (``load_p2d``, ``--params``):
validated by the ``bpx`` package and mapped onto a P2D set (the module documents every
field's mapping; ``docs/bpx.md``); :func:`to_bpx` / :func:`save_bpx` export a P2D set.
PyBaMM (a later session): a ``pybamm.ParameterValues`` converts similarly: its numbers
by name, its functions evaluated on CasADi symbols where PyBaMM's expression tree
allows (``pybamm.CasadiConverter``) and else tabulated into :class:`Table1D`.
"""

from __future__ import annotations

from typing import Any

from lionmpc.params.expressions import Expression, ExpressionError
from lionmpc.params.functions import FUNCTION_VARIABLES, P2DFunctions, paper_functions
from lionmpc.params.tables import Table1D, TableError

_IO_NAMES = (
    "SHIPPED",
    "ParameterFileError",
    "ParameterSet",
    "check_p2d_functions",
    "dumps_parameter_set",
    "load_p2d",
    "load_parameter_set",
    "parse_parameter_set",
    "resolve",
    "save_parameter_set",
)


_BPX_NAMES = ("from_bpx", "save_bpx", "to_bpx")


def __getattr__(name: str) -> Any:
    # the loaders import the cell models, which import this package: loaded on first use
    if name in _BPX_NAMES:
        from lionmpc.params import bpx

        return getattr(bpx, name)
    if name in _IO_NAMES:
        from lionmpc.params import io

        return getattr(io, name)
    raise AttributeError(f"module 'lionmpc.params' has no attribute {name!r}")


__all__ = [
    "FUNCTION_VARIABLES",
    "Expression",
    "ExpressionError",
    "P2DFunctions",
    "Table1D",
    "TableError",
    "paper_functions",
    *_IO_NAMES,
    *_BPX_NAMES,
]
