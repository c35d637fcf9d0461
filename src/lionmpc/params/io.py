"""Load, validate and save parameter-set files (JSON).

A file is a JSON object with two members::

    {
      "Header": {"lionmpc": 1, "Kind": "P2D", "Title": "...", "Description": "...",
                 "References": "..."},
      "Parameters": {"Positive electrode thickness [m]": 4.16e-05, ...,
                     "Positive electrode OCP [V]": "-10.72*theta**4 + ...",
                     "Electrolyte diffusivity [m2.s-1]": {"x": [...], "y": [...]}}
    }

``Header.lionmpc`` is the format version (1) and recognises our files; ``Kind`` is
``"P2D"`` or ``"thin film"``. ``Parameters`` must hold every key of the kind
(:mod:`lionmpc.params.schema`; the few listed in ``schema.P2D_OPTIONAL`` may be left out
and then take their documented default) and nothing else: numbers as JSON numbers, functions as
expression strings (:mod:`lionmpc.params.expressions`) or tables
(:mod:`lionmpc.params.tables`).

Validation on loading, in this order, every error a :class:`ParameterFileError` (a
``ValueError``) of one line naming the file and the key: JSON syntax (line and column),
duplicate keys, NaN/Infinity (not JSON), unknown and missing keys, a unit other than
the expected one, the type of each value, each number's range
(:data:`~lionmpc.models.p2d.parameters.PARAMETER_RANGES`; thin film: positive, the
potentials in [-5, 5] V), the cross-checks of :class:`P2DParameters` (``eps + epsf < 1``,
``0 < cs0 < cs_max``), the grammar of each expression and the shape of each table, and
finally the functions themselves (:func:`check_p2d_functions`).

Saving writes numbers with Python's shortest round-trip ``repr`` and expressions as
their source text, so ``load(save(s)) == s`` exactly and a second save gives the same
bytes.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.params import schema
from lionmpc.params.functions import P2DFunctions, make_function
from lionmpc.params.tables import Table1D

FORMAT_VERSION = 1
KINDS = ("P2D", "thin film")
#: Shipped sets: name -> file in ``lionmpc/params/data``.
SHIPPED: dict[str, str] = {
    "paper": "paper.json",
    "paper-controller": "paper-controller.json",
    "thinfilm": "thinfilm.json",
    "chen2020": "chen2020.json",
    "marquis2019": "marquis2019.json",
}
MAX_FILE_BYTES = 20_000_000
_HEADER_TEXT = ("Title", "Description", "References")

#: Electrolyte concentrations at which D, kappa and the thermodynamic factor must be
#: finite and positive [decision]: 10 % to 300 % of the initial concentration, the span
#: an electrolyte sees at the currents the model is used for (the model's own events stop
#: a run when the electrolyte is depleted).
ELECTROLYTE_CHECK_SPAN = (0.1, 3.0)
#: Points of the stoichiometry grid of the OCP monotonicity check.
OCP_CHECK_POINTS = 2001


class ParameterFileError(ValueError):
    """A parameter file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class ParameterSet:
    """A loaded parameter set: the parameters and the header's texts.

    Attributes:
        kind: ``"P2D"`` or ``"thin film"``.
        params: :class:`~lionmpc.models.p2d.P2DParameters` or
            :class:`~lionmpc.models.thinfilm.ThinFilmParameters`.
        title, description, references: free texts of the header.
    """

    kind: str
    params: Any
    title: str = ""
    description: str = ""
    references: str = ""


def resolve(source: str | Path) -> Path:
    """The file of a shipped set's name (:data:`SHIPPED`) or a path as given."""
    if isinstance(source, str) and source in SHIPPED:
        ref = resources.files("lionmpc.params") / "data" / SHIPPED[source]
        return Path(str(ref))
    return Path(source)


def load_parameter_set(source: str | Path, *, check: bool = True) -> ParameterSet:
    """Load and validate a parameter file (a path, or a shipped set's name).

    ``check=False`` skips only :func:`check_p2d_functions` (used for the cached default
    functions of the shipped paper set, which a test checks).
    """
    path = resolve(source)
    where = str(source) if isinstance(source, str) and source in SHIPPED else str(path)
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ParameterFileError(f"{where}: file is {size} bytes, more than "
                                     f"{MAX_FILE_BYTES}")
        raw = path.read_bytes()
    except ParameterFileError:
        raise
    except OSError as err:
        names = ", ".join(SHIPPED)
        raise ParameterFileError(f"{where}: cannot read ({err.strerror or err}); give a "
                                 f"parameter file or a shipped set ({names})") from None
    return parse_parameter_set(raw, where, check=check)


def _reject_constant(name: str) -> Any:
    raise ParameterFileError(f"{name} is not a JSON number (values must be finite)")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ParameterFileError(f"key {k!r} appears twice")
        out[k] = v
    return out


def parse_parameter_set(raw: bytes | str, where: str = "<string>", *,
                        check: bool = True) -> ParameterSet:
    """Parse and validate the text of a parameter file (``where`` names it in errors)."""
    try:
        text = raw.decode("utf-8") if isinstance(raw, bytes) else raw
        doc = json.loads(text, object_pairs_hook=_no_duplicates,
                         parse_constant=_reject_constant)
    except UnicodeDecodeError as err:
        raise ParameterFileError(f"{where}: not UTF-8 text ({err.reason} at byte "
                                 f"{err.start})") from None
    except json.JSONDecodeError as err:
        raise ParameterFileError(f"{where}: not valid JSON: {err.msg} at line {err.lineno}"
                                 f" column {err.colno}") from None
    except ParameterFileError as err:
        raise ParameterFileError(f"{where}: {err}") from None
    except RecursionError:
        raise ParameterFileError(f"{where}: JSON nested too deeply") from None
    try:
        return _from_document(doc, check)
    except ParameterFileError as err:
        raise ParameterFileError(f"{where}: {err}") from None


def _from_document(doc: Any, check: bool) -> ParameterSet:
    if not isinstance(doc, dict):
        raise ParameterFileError(f"the file must hold a JSON object, got "
                                 f"{type(doc).__name__}")
    if "Header" in doc and isinstance(doc["Header"], dict) and "BPX" in doc["Header"]:
        raise ParameterFileError("this is a BPX file; BPX import is not implemented yet "
                                 "(give a lionmpc parameter set)")
    extra = sorted(set(doc) - {"Header", "Parameters"})
    if extra or "Header" not in doc or "Parameters" not in doc:
        raise ParameterFileError(f"the file must have exactly the members Header and "
                                 f"Parameters, got {sorted(doc)}")
    header, params = doc["Header"], doc["Parameters"]
    if not isinstance(header, dict):
        raise ParameterFileError("Header must be an object")
    unknown = sorted(set(header) - {"lionmpc", "Kind", *_HEADER_TEXT})
    if unknown:
        raise ParameterFileError(f"unknown Header key(s) {unknown}; allowed: lionmpc, Kind, "
                                 f"{', '.join(_HEADER_TEXT)}")
    version = header.get("lionmpc")
    if isinstance(version, bool) or version != FORMAT_VERSION:
        raise ParameterFileError(f"Header.lionmpc must be the format version "
                                 f"{FORMAT_VERSION}, got {version!r}")
    kind = header.get("Kind")
    if kind not in KINDS:
        raise ParameterFileError(f"Header.Kind must be one of {list(KINDS)}, got {kind!r}")
    texts = {}
    for k in _HEADER_TEXT:
        v = header.get(k, "")
        if not isinstance(v, str):
            raise ParameterFileError(f"Header.{k} must be a string, got {type(v).__name__}")
        texts[k.lower()] = v
    if not isinstance(params, dict):
        raise ParameterFileError("Parameters must be an object")
    obj = _p2d_from_dict(params, check) if kind == "P2D" else _thinfilm_from_dict(params)
    return ParameterSet(kind=kind, params=obj, **texts)


def _match_keys(given: dict[str, Any], expected: dict[str, tuple[str, str]],
                optional: tuple[str, ...] = ()) -> dict[str, Any]:
    """``field -> value`` from the file's keys; unknown, missing or mis-united keys raise."""
    by_name = {name: (f, unit) for f, (name, unit) in expected.items()}
    out: dict[str, Any] = {}
    for k, v in given.items():
        if not isinstance(k, str):
            raise ParameterFileError(f"key {k!r} is not a string")
        name, unit = schema.split_key(k)
        if name not in by_name:
            import difflib

            close = difflib.get_close_matches(name, list(by_name), n=1)
            hint = f"; did you mean {schema.key(close[0], by_name[close[0]][1])!r}?" if (
                close) else ""
            raise ParameterFileError(f"unknown parameter {k!r}{hint}")
        f, want = by_name[name]
        if f in out:
            raise ParameterFileError(f"{k!r} gives {schema.key(name, want)!r} a second time")
        if unit != want:
            raise ParameterFileError(
                f"{k!r}: unit [{unit}] is not the expected "
                f"{'[' + want + ']' if want else 'none (dimensionless)'} (write the value in "
                f"{want or 'no unit'} as {schema.key(name, want)!r}; no unit conversion)")
        out[f] = v
    missing = [schema.key(*expected[f]) for f in expected
               if f not in out and f not in optional]
    if missing:
        shown = ", ".join(repr(m) for m in missing[:4])
        more = f" and {len(missing) - 4} more" if len(missing) > 4 else ""
        raise ParameterFileError(f"missing parameter(s): {shown}{more} (every parameter of "
                                 "the kind is required)")
    return out


def _check_number(key: str, v: Any) -> float | int:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ParameterFileError(f"{key!r} must be a number, got {json.dumps(v)[:60]}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ParameterFileError(f"{key!r} must be finite, got {v!r}")
    if isinstance(v, int) and abs(v) > 2**53:
        raise ParameterFileError(f"{key!r}: integer {v} is too large to be exact")
    return v


def _rename(err: Exception, cls_name: str, table: dict[str, tuple[str, str]]) -> str:
    msg = str(err.args[0] if err.args else err)
    for f in sorted(table, key=len, reverse=True):
        msg = msg.replace(f"{cls_name}.{f} ", f"{schema.key(*table[f])!r} ")
    for f in sorted(table, key=len, reverse=True):
        msg = msg.replace(f"{cls_name}.{f}", repr(schema.key(*table[f])))
    return msg


def _p2d_from_dict(d: dict[str, Any], check: bool) -> Any:
    from lionmpc._validation import check_range
    from lionmpc.models.p2d.parameters import PARAMETER_RANGES, P2DParameters

    table = {**schema.P2D_NUMBERS, **schema.P2D_FUNCTIONS}
    values = _match_keys(d, table, tuple(schema.P2D_OPTIONAL))
    nums: dict[str, Any] = {}
    for f in schema.P2D_NUMBERS:
        k = schema.key(*table[f])
        if f not in values:  # an optional key left out: its documented default
            nums[f] = schema.P2D_OPTIONAL[f]
            continue
        v = _check_number(k, values[f])
        if f == "n_electrode_pairs" and not isinstance(v, int):
            raise ParameterFileError(f"{k!r} must be an integer, got {v!r}")
        lo, hi, lo_open, hi_open, unit = PARAMETER_RANGES[f]
        try:
            check_range(repr(k), v, lo, hi, lo_open=lo_open, hi_open=hi_open, unit=unit)
        except ValueError as err:
            raise ParameterFileError(str(err)) from None
        nums[f] = v
    for r in "pn":
        if not nums[f"eps_{r}"] + nums[f"epsf_{r}"] < 1:
            a, b = (schema.key(*table[f]) for f in (f"eps_{r}", f"epsf_{r}"))
            raise ParameterFileError(f"{a!r} + {b!r} must be < 1 (no room left for active "
                                     f"material), got {nums[f'eps_{r}'] + nums[f'epsf_{r}']:g}")
    funs: dict[str, Any] = {}
    for f in schema.P2D_FUNCTIONS:
        k = schema.key(*table[f])
        try:
            funs[f] = make_function(f, values[f])
        except ValueError as err:
            raise ParameterFileError(f"{k!r}: {err}") from None
    try:
        p = P2DParameters(**nums, functions=P2DFunctions(**funs))
    except (ValueError, TypeError) as err:
        raise ParameterFileError(_rename(err, "P2DParameters", table)) from None
    if check:
        try:
            check_p2d_functions(p)
        except ValueError as err:
            raise ParameterFileError(str(err)) from None
    return p


def _thinfilm_from_dict(d: dict[str, Any]) -> Any:
    from lionmpc.models.thinfilm import ThinFilmParameters

    table = schema.THINFILM_NUMBERS
    values = _match_keys(d, table)
    nums = {f: _check_number(schema.key(*table[f]), values[f]) for f in table}
    try:
        return ThinFilmParameters(**nums)
    except (ValueError, TypeError) as err:
        raise ParameterFileError(_rename(err, "ThinFilmParameters", table)) from None


def check_p2d_functions(p: Any) -> None:
    """Check the functions of a :class:`P2DParameters` on its operating window.

    * both OCPs finite and strictly decreasing in theta over the stoichiometry window
      (negative: ``[theta_min, theta_max]``; positive: the matching
      ``[theta_p(theta_max), theta_p(theta_min)]``), on :data:`OCP_CHECK_POINTS` points;
      an OCP table must cover its window (its linear extrapolation is a solver
      safeguard, not data);
    * ``D``, ``kappa`` and the thermodynamic factor finite and > 0 for ``c`` in
      :data:`ELECTROLYTE_CHECK_SPAN` times ``c0``.

    ``ValueError`` naming the function's file key and where it fails.
    """
    names = {f: schema.key(*v) for f, v in schema.P2D_FUNCTIONS.items()}
    fn = p.functions
    T = p.T
    c = np.linspace(ELECTROLYTE_CHECK_SPAN[0] * p.c0, ELECTROLYTE_CHECK_SPAN[1] * p.c0, 501)
    for f in ("D_e", "kappa_e", "tdf"):
        v = np.broadcast_to(np.asarray(getattr(fn, f)(c, T), dtype=float), c.shape)
        bad = ~(np.isfinite(v) & (v > 0))
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"{names[f]!r} must be finite and > 0 for c in "
                             f"[{c[0]:g}, {c[-1]:g}] mol.m-3 at T = {T:g} K, got {float(v[i]):g} "
                             f"at c = {c[i]:g}")
    for f in ("U_n", "U_p"):
        u = np.broadcast_to(np.asarray(getattr(fn, f)(np.linspace(0.01, 0.99, 99), T),
                                       dtype=float), (99,))
        if not np.all(np.isfinite(u)):
            raise ValueError(f"{names[f]!r} is not finite on theta in [0.01, 0.99]")
    try:
        th_min = p.theta_min
    except ValueError as err:
        raise ValueError(f"the OCPs do not give a stoichiometry window: {err}") from None
    th_n = np.linspace(th_min, p.theta_max, OCP_CHECK_POINTS)
    th_p = np.array([p.theta_p_of_theta_n(t) for t in (p.theta_max, th_min)])
    grids = {"U_n": th_n, "U_p": np.linspace(th_p[0], th_p[1], OCP_CHECK_POINTS)}
    for f, th in grids.items():
        tab = getattr(fn, f)
        if isinstance(tab, Table1D) and not tab.x[0] <= th[0] < th[-1] <= tab.x[-1]:
            raise ValueError(
                f"{names[f]!r}: the table covers theta in [{tab.x[0]:.6g}, {tab.x[-1]:.6g}], "
                f"not the whole stoichiometry window [{th[0]:.6g}, {th[-1]:.6g}] (an OCP "
                "is not extrapolated inside the operating window)")
        u = np.broadcast_to(np.asarray(getattr(fn, f)(th, T), dtype=float), th.shape)
        if not np.all(np.isfinite(u)):
            i = int(np.argmax(~np.isfinite(u)))
            raise ValueError(f"{names[f]!r} is not finite at theta = {th[i]:.6g}")
        du = np.diff(u)
        if not np.all(du < 0):
            i = int(np.argmax(~(du < 0)))
            raise ValueError(
                f"{names[f]!r} must decrease strictly in theta over the stoichiometry "
                f"window [{th[0]:.6g}, {th[-1]:.6g}], but rises (or is flat) between theta = "
                f"{th[i]:.6g} ({u[i]:.6g} V) and {th[i + 1]:.6g} ({u[i + 1]:.6g} V)")


def to_document(pset: ParameterSet) -> dict[str, Any]:
    """The JSON document of a parameter set (keys in the schema's order)."""
    header: dict[str, Any] = {"lionmpc": FORMAT_VERSION, "Kind": pset.kind}
    for k in _HEADER_TEXT:
        v = getattr(pset, k.lower())
        if v:
            header[k] = v
    p = pset.params
    params: dict[str, Any] = {}
    if pset.kind == "P2D":
        for f, (name, unit) in schema.P2D_NUMBERS.items():
            if getattr(p, f) is not None:  # None: an optional quantity not given
                params[schema.key(name, unit)] = getattr(p, f)
        for f, (name, unit) in schema.P2D_FUNCTIONS.items():
            params[schema.key(name, unit)] = getattr(p.functions, f).to_json()
    elif pset.kind == "thin film":
        for f, (name, unit) in schema.THINFILM_NUMBERS.items():
            params[schema.key(name, unit)] = getattr(p, f)
    else:
        raise ValueError(f"kind must be one of {KINDS}, got {pset.kind!r}")
    return {"Header": header, "Parameters": params}


def dumps_parameter_set(pset: ParameterSet) -> str:
    """The file text of a parameter set (JSON, 2-space indent, final newline)."""
    return json.dumps(to_document(pset), indent=2, ensure_ascii=False, allow_nan=False) + "\n"


def save_parameter_set(pset: ParameterSet | Any, path: str | Path, **header: str) -> Path:
    """Write a parameter set (or bare :class:`P2DParameters` / ``ThinFilmParameters``,
    with ``title=``, ``description=``, ``references=``) to ``path``."""
    if not isinstance(pset, ParameterSet):
        from lionmpc.models.p2d.parameters import P2DParameters
        from lionmpc.models.thinfilm import ThinFilmParameters

        if isinstance(pset, P2DParameters):
            kind = "P2D"
        elif isinstance(pset, ThinFilmParameters):
            kind = "thin film"
        else:
            raise TypeError(f"cannot save a {type(pset).__name__} as a parameter set")
        pset = ParameterSet(kind=kind, params=pset, **header)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps_parameter_set(pset), encoding="utf-8")
    return path


def load_p2d(source: str | Path) -> Any:
    """The :class:`P2DParameters` of a P2D parameter file (path or shipped name)."""
    pset = load_parameter_set(source)
    if pset.kind != "P2D":
        raise ParameterFileError(f"{source}: holds a {pset.kind!r} set, not a P2D cell")
    return pset.params


__all__ = [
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
    "to_document",
]
