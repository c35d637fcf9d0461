"""The cells of a P2D study: parameter sets with where they came from, and the limits
that follow from a cell.

A study runs on any P2D parameter set (:func:`lionmpc.params.load_p2d`: a shipped
name such as ``"paper"`` or a file), for the plant and for the controller's model.
:class:`CellSet` keeps the set with its source, title and a content digest, so that a
summary can say which cell it is about and a resumed study can refuse another cell.

Limits from the cell [decisions]:

* **Voltage window**: the plant set's cut-offs ``v_min``, ``v_max`` (the paper's cell:
  2.8-4.2 V).
* **SOC window**: the sets' own (``cs0`` = SOC 100 %, ``ocv_min`` = SOC 0 %); plant and
  controller model each compute their SOC from their own set.
* **Currents** are C-rates of the *plant's* 1C current density
  (:attr:`~lionmpc.models.p2d.P2DParameters.one_c_current`, the capacity between SOC 0
  and 100 % passed in one hour): current limit 3C, stress limit 8C, CC-CV cut-off
  C/20, CC-CV search tolerance C/40 (:data:`C_RATES`). The exception is the paper's
  cell (the plant set equal to Table AIII, by content): it keeps the paper's numbers,
  63, 168, 1 and 0.5 A/m^2 (3.03C, 8.09C, C/20.8 and C/41.5 of its 20.77 A/m^2), so
  that the paper's study is reproduced to the last digit (:data:`PAPER_CURRENTS`).
  A C-rate given for the limit or the stress limit applies to any cell, the paper's
  included; a current given explicitly (in A/m^2) wins.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from lionmpc.models.p2d import P2DParameters

#: Where a cell may come from: a loaded set, a shipped set's name or a file path.
CellSource = P2DParameters | str | Path

#: C-rates of the plant's 1C current density [1/h] of the study's current settings
#: for a cell that is not the paper's (see the module docstring).
C_RATES: dict[str, float] = {"I_max": 3.0, "stress_I_max": 8.0, "i_cut": 1.0 / 20.0,
                             "cccv_search_tol": 1.0 / 40.0}
#: The paper's current settings [A/m^2] (its cell only).
PAPER_CURRENTS: dict[str, float] = {"I_max": 63.0, "stress_I_max": 168.0, "i_cut": 1.0,
                                    "cccv_search_tol": 0.5}
#: Name of the controller model of the paper's cell (Table AIV).
PAPER_CONTROLLER = "paper-controller"


def content_digest(params: P2DParameters) -> str:
    """SHA-256 of a set's ``Parameters`` (every number and function, in the file form;
    the header texts are not part of it): equal digests, equal cells."""
    from lionmpc.params.io import ParameterSet, to_document

    doc = to_document(ParameterSet(kind="P2D", params=params))["Parameters"]
    text = json.dumps(doc, sort_keys=True, ensure_ascii=True, allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@lru_cache(maxsize=1)
def paper_digest() -> str:
    """:func:`content_digest` of the paper's cell (Table AIII)."""
    return content_digest(P2DParameters.table_aiii())


@dataclass(frozen=True)
class CellSet:
    """A P2D parameter set used by a study, and where it came from.

    Attributes:
        params: the parameters.
        source: the shipped set's name or the file path as given, or
            ``"P2DParameters object"`` for a set passed as an object.
        title: the file header's title ("" when there is none).
        file: the resolved file path ("" for an object).
        file_sha256: SHA-256 of the file's bytes ("" for an object).
        digest: :func:`content_digest` of the parameters.
    """

    params: P2DParameters
    source: str
    title: str = ""
    file: str = ""
    file_sha256: str = ""
    digest: str = ""

    @classmethod
    def load(cls, source: CellSource, what: str = "parameter set") -> CellSet:
        """The :class:`CellSet` of a :data:`CellSource`; a set that cannot be loaded is a
        ``ValueError`` of one line naming ``what`` (e.g. ``"--params"``) and the file."""
        if isinstance(source, CellSet):
            return source
        if isinstance(source, P2DParameters):
            return cls(params=source, source="P2DParameters object",
                       digest=content_digest(source))
        if isinstance(source, Path):
            source = str(source)
        if not isinstance(source, str) or not source.strip():
            raise ValueError(f"{what} must be a P2DParameters, a shipped set's name or a "
                             f"parameter file, got {source!r}")
        from lionmpc.params import ParameterFileError, resolve

        path = resolve(source)
        try:
            stat = path.stat()
        except OSError:
            stat = None
        try:
            params, title, sha = _load(str(path), source,
                                       stat.st_mtime_ns if stat else 0,
                                       stat.st_size if stat else -1)
        except ParameterFileError as err:
            raise ValueError(f"{what}: {err}") from None
        return cls(params=params, source=source, title=title, file=str(path.resolve()),
                   file_sha256=sha, digest=content_digest(params))

    @property
    def is_paper(self) -> bool:
        """True for the paper's cell (Table AIII), by content."""
        return self.digest == paper_digest()

    @property
    def label(self) -> str:
        """Short name: the shipped set's name, the file name, or ``"object"``."""
        from lionmpc.params import SHIPPED

        if self.source in SHIPPED:
            return self.source
        return Path(self.file).name if self.file else "object"

    def describe(self) -> str:
        """One line for a summary header: label, title, 1C current, window, digest."""
        p = self.params
        title = f" ({self.title})" if self.title else ""
        where = f"{self.file}, " if self.file and self.source != self.label else ""
        return (f"{self.label}{title}: {where}1C = {p.one_c_current:.4g} A/m2, "
                f"cut-offs {p.v_min:g}-{p.v_max:g} V, SOC 0 % at OCV {p.ocv_min:g} V; "
                f"content SHA-256 {self.digest[:12]}")

    def record(self) -> dict[str, Any]:
        """JSON-ready identity of the cell (for study.json and the summary JSON)."""
        p = self.params
        return {"source": self.source, "title": self.title, "file": self.file,
                "file_sha256": self.file_sha256, "content_sha256": self.digest,
                "one_c_current_A_m2": p.one_c_current, "v_min_V": p.v_min,
                "v_max_V": p.v_max, "ocv_min_V": p.ocv_min}


@lru_cache(maxsize=16)
def _load(path: str, source: str, mtime_ns: int, size: int) -> tuple[P2DParameters, str, str]:
    """(params, title, SHA-256 of the bytes) of a parameter file, cached by path, time
    and size (a study builds itself again on every ``dataclasses.replace``)."""
    from lionmpc.params import load_p2d

    params = load_p2d(source)
    raw = Path(path).read_bytes()
    title = ""
    try:
        header = json.loads(raw).get("Header", {})
        title = str(header.get("Title", "")) if isinstance(header, dict) else ""
    except (ValueError, AttributeError):
        pass
    return params, title, hashlib.sha256(raw).hexdigest()


class FromCell(float):
    """A study setting derived from a cell (not given by the user): a ``float`` that
    remembers what it was derived from (``basis``: the cell's digest and the C-rate
    asked for) and as which setting (``key``), so that a study rebuilt for another cell
    or C-rate (``dataclasses.replace(study, plant_params=...)``) derives it again
    instead of keeping the old value."""

    basis: tuple[str, float | None]
    key: str

    def __new__(cls, value: float, basis: tuple[str, float | None], key: str) -> FromCell:
        obj = super().__new__(cls, value)
        obj.basis, obj.key = basis, key
        return obj

    def __reduce__(self) -> tuple[Any, ...]:
        return (FromCell, (float(self), self.basis, self.key))

    def __repr__(self) -> str:
        return float.__repr__(self)


def derived_setting(cell: CellSet, key: str, c_rate: float | None = None) -> FromCell:
    """The setting ``key`` of a study on ``cell``: the voltage window ``"V_min"`` /
    ``"V_max"`` (the cell's cut-offs [V]) or a current (a key of :data:`C_RATES`)
    [A/m^2]: ``c_rate`` times the cell's 1C current when a C-rate is given, else the
    paper's number for the paper's cell and the :data:`C_RATES` default for any other."""
    p = cell.params
    basis = (cell.digest, c_rate)
    if key == "V_min":
        return FromCell(p.v_min, basis, key)
    if key == "V_max":
        return FromCell(p.v_max, basis, key)
    if c_rate is None and cell.is_paper:
        return FromCell(PAPER_CURRENTS[key], basis, key)
    rate = C_RATES[key] if c_rate is None else float(c_rate)
    return FromCell(rate * p.one_c_current, basis, key)
