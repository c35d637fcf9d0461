"""Export of lionmpc P2D sets to BPX (used through :mod:`lionmpc.params.bpx`).

:func:`to_bpx` is the inverse of :func:`lionmpc.params.bpx.from_bpx` (the mapping table
is in that module's docstring and in ``docs/bpx.md``): our functions of ``(theta, T)`` /
``(c, T)`` become functions of ``x`` at the set's temperature (``T`` substituted,
constant sub-expressions folded with the evaluator's own arithmetic, so the values are
bit-identical), ``sqrt(u)`` is written ``(u)**0.5``; a function that still calls anything
but BPX's ``exp``, ``tanh``, ``cosh`` (``atan`` of the paper's U_n) is tabulated on an
adaptive grid on which linear interpolation (PyBaMM's, for BPX tables) is within
:data:`TABLE_TOLERANCE_V` (OCPs) or :data:`TABLE_TOLERANCE_REL` (electrolyte). The
thermodynamic factor and F and R have no BPX field and go to ``User-defined`` (read
back by ``from_bpx``). The Reference temperature is the set's temperature, so no
activation energy is written. A set without an electrode area is written with 1 m2
(currents in A are then A/m2); without a nominal capacity, with the model's capacity of
the SOC window.
"""

from __future__ import annotations

import copy
import json
import math
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.params import expressions as ex
from lionmpc.params.io import ParameterFileError, ParameterSet
from lionmpc.params.tables import Table1D

#: Version written into the Header of exported files.
BPX_VERSION = "1.0.0"
#: BPX's default electrolyte concentration when the State omits it [mol.m-3].
DEFAULT_ELECTROLYTE_CONCENTRATION = 1000.0
#: CODATA 2018 (exact SI) Faraday and gas constants, used when the file does not carry
#: ours (the values PyBaMM uses).
FARADAY = 1.602176634e-19 * 6.02214076e23
GAS_CONSTANT = 1.380649e-23 * 6.02214076e23
#: Functions a BPX expression may call (bpx evaluates with ``from math import exp,
#: tanh, cosh``, PyBaMM with the same three).
BPX_FUNCTIONS = ("exp", "tanh", "cosh")
#: Largest error of linear interpolation between the points of an exported OCP table [V].
TABLE_TOLERANCE_V = 1e-6
#: Relative tolerance of an exported electrolyte-function table [-].
TABLE_TOLERANCE_REL = 1e-6
#: Names of the User-defined fields written and read by lionmpc.
UD_TDF = "Electrolyte thermodynamic factor times (1 - t+)"
UD_F = "Faraday constant [C.mol-1]"
UD_R = "Ideal gas constant [J.mol-1.K-1]"

def _bpx_module() -> Any:
    try:
        with warnings.catch_warnings():
            # bpx 1.1's expression parser calls a pyparsing API deprecated in pyparsing
            # 3.3 at import: not the user's concern
            warnings.simplefilter("ignore", DeprecationWarning)
            import bpx
    except ImportError:
        raise ParameterFileError("reading a BPX file needs the optional bpx package: "
                                 "pip install 'lionmpc[bpx]'") from None
    major = str(getattr(bpx, "__version__", "0")).split(".")[0]
    if not major.isdigit() or int(major) < 1:
        raise ParameterFileError(f"lionmpc reads BPX with bpx >= 1.1 (the v1 schema), "
                                 f"found bpx {getattr(bpx, '__version__', '?')}: pip install "
                                 "-U 'lionmpc[bpx]'")
    return bpx



# ----- lionmpc -> BPX ------------------------------------------------------------------
def _fold(tree: ex.Tree, env: dict[str, Any]) -> ex.Tree:
    """Substitute numeric variables and fold constant sub-trees (exact: the evaluator's
    own arithmetic is used); the first variable becomes ``x``."""
    kind = tree[0]
    if kind == "num":
        return tree
    if kind == "var":
        v = env.get(tree[1])
        return ("var", "x") if v is None else ("num", float(v))
    if kind in ("neg", "pos"):
        a = _fold(tree[1], env)
        return ("num", ex.evaluate((kind, a), {})) if a[0] == "num" else (kind, a)
    if kind == "bin":
        a, b = _fold(tree[2], env), _fold(tree[3], env)
        t = ("bin", tree[1], a, b)
        return ("num", ex.evaluate(t, {})) if a[0] == b[0] == "num" else t
    a = _fold(tree[2], env)
    t = ("call", tree[1], a)
    return ("num", ex.evaluate(t, {})) if a[0] == "num" else t


def _calls(tree: ex.Tree) -> set[str]:
    kind = tree[0]
    if kind in ("num", "var"):
        return set()
    if kind in ("neg", "pos"):
        return _calls(tree[1])
    if kind == "bin":
        return _calls(tree[2]) | _calls(tree[3])
    return {tree[1]} | _calls(tree[2])


def _text(tree: ex.Tree) -> str:
    """BPX text of a folded tree (``sqrt(u)`` as ``(u)**0.5``; numbers by ``repr``)."""
    kind = tree[0]
    if kind == "num":
        v = tree[1]
        if not math.isfinite(v):
            raise ValueError(f"number {v!r} cannot be written in a BPX expression")
        return repr(v) if v >= 0 else f"(-{-v!r})"
    if kind == "var":
        return "x"
    if kind in ("neg", "pos"):
        return f"({'-' if kind == 'neg' else '+'}{_text(tree[1])})"
    if kind == "bin":
        return f"({_text(tree[2])} {tree[1]} {_text(tree[3])})"
    if tree[1] == "sqrt":
        return f"(({_text(tree[2])}) ** 0.5)"
    return f"{tree[1]}({_text(tree[2])})"


def _tabulate(f: Callable[[np.ndarray], np.ndarray], lo: float, hi: float, tol: float,
              rel: bool, max_points: int = 20_000) -> dict[str, list[float]]:
    """Points on ``[lo, hi]`` such that linear interpolation is within ``tol`` (absolute,
    or relative to |f| if ``rel``), by bisecting the intervals that miss it."""
    x = np.linspace(lo, hi, 65)
    for _ in range(40):
        y = f(x)
        xm = 0.5 * (x[1:] + x[:-1])
        err = np.abs(f(xm) - 0.5 * (y[1:] + y[:-1]))
        lim = tol * np.abs(f(xm)) if rel else tol
        bad = err > lim
        if not bad.any():
            break
        x = np.sort(np.concatenate([x, xm[bad]]))
        if x.size > max_points:
            raise ValueError(f"cannot tabulate within {tol:g} on {max_points} points")
    y = f(x)
    if not np.all(np.isfinite(y)):
        raise ValueError(f"not finite on [{lo:g}, {hi:g}]")
    return {"x": [float(v) for v in x], "y": [float(v) for v in y]}


def _export_function(fun: Any, T: float, domain: tuple[float, float], tol: float,
                     rel: bool) -> Any:
    """BPX form of one of our functions at temperature ``T``: a number, an expression
    in ``x`` with BPX's functions only, or a table on ``domain``."""
    if isinstance(fun, Table1D):
        return {"x": list(fun.x), "y": list(fun.y)}
    env = {fun.variables[0]: None, "x": None, **{v: T for v in fun.variables[1:]}}
    tree = _fold(fun.tree, env)
    if tree[0] == "num":
        return tree[1]
    if _calls(tree) <= {*BPX_FUNCTIONS, "sqrt"}:
        return _text(tree)

    def g(v: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.asarray(fun(v, T), dtype=float), v.shape)

    return _tabulate(g, domain[0], domain[1], tol, rel)


def to_bpx(params: Any, *, title: str = "", description: str = "", references: str = "",
           electrode_area: float | None = None) -> dict[str, Any]:
    """A P2D set (:class:`P2DParameters` or a P2D :class:`ParameterSet`) as a BPX object.

    The mapping is the inverse of :func:`from_bpx` (module docstring); the result is
    validated by ``bpx.parse_bpx_obj``. ``electrode_area`` [m2] overrides the set's
    (default: the set's, else 1 m2).
    """
    header_texts = {"title": title, "description": description, "references": references}
    if isinstance(params, ParameterSet):
        if params.kind != "P2D":
            raise ValueError(f"only a P2D set can be written as BPX, got {params.kind!r}")
        for k in header_texts:
            header_texts[k] = header_texts[k] or getattr(params, k)
        params = params.params
    from lionmpc.models.p2d.parameters import P2DParameters

    if not isinstance(params, P2DParameters):
        raise TypeError(f"to_bpx needs P2DParameters, got {type(params).__name__}")
    p = params
    area = electrode_area if electrode_area is not None else (
        p.electrode_area if p.electrode_area is not None else 1.0)
    capacity = p.nominal_capacity if p.nominal_capacity is not None else (
        p.capacity_Ah_per_m2 * area * p.n_electrode_pairs)
    th_n = (p.theta_min, p.theta_max)
    th_p = (p.cs0_p / p.cs_max_p, p.theta_p_of_theta_n(p.theta_min))
    fn = p.functions
    c_dom = (0.05 * p.c0, 4.0 * p.c0)

    def electrode(r: str, window: tuple[float, float]) -> dict[str, Any]:
        csmax = getattr(p, f"cs_max_{r}")
        return {
            "Thickness [m]": getattr(p, f"l_{r}"),
            "Porosity": getattr(p, f"eps_{r}"),
            "Transport efficiency": getattr(p, f"eps_{r}") ** getattr(p, f"brugg_{r}"),
            "Conductivity [S.m-1]": p.sigma_eff(r),
            "Particle radius [m]": getattr(p, f"Rp_{r}"),
            "Surface area per unit volume [m-1]": p.specific_area(r),
            "Maximum concentration [mol.m-3]": csmax,
            "Minimum stoichiometry": window[0],
            "Maximum stoichiometry": window[1],
            "Diffusivity [m2.s-1]": getattr(p, f"Ds_{r}"),
            "Reaction rate constant [mol.m-2.s-1]": getattr(p, f"k_{r}") * csmax
            * math.sqrt(p.c0),
            "OCP [V]": _export_function(getattr(fn, f"U_{r}"), p.T, (0.0, 1.0),
                                        TABLE_TOLERANCE_V, False),
        }

    header: dict[str, Any] = {"BPX": BPX_VERSION}
    for k, name in (("title", "Title"), ("description", "Description"),
                    ("references", "References")):
        if header_texts[k]:
            header[name] = header_texts[k]
    header["Model"] = "DFN"
    doc: dict[str, Any] = {
        "Header": header,
        "Parameterisation": {
            "Cell": {
                "Electrode area [m2]": area,
                "Number of electrode pairs connected in parallel to make a cell":
                    p.n_electrode_pairs,
                "Lower voltage cut-off [V]": p.v_min,
                "Upper voltage cut-off [V]": p.v_max,
                "Nominal cell capacity [A.h]": capacity,
                "Reference temperature [K]": p.T,
            },
            "Electrolyte": {
                "Cation transference number": p.t_plus,
                "Diffusivity [m2.s-1]": _export_function(fn.D_e, p.T, c_dom,
                                                         TABLE_TOLERANCE_REL, True),
                "Conductivity [S.m-1]": _export_function(fn.kappa_e, p.T, c_dom,
                                                         TABLE_TOLERANCE_REL, True),
            },
            "Negative electrode": electrode("n", th_n),
            "Positive electrode": electrode("p", th_p),
            "Separator": {
                "Thickness [m]": p.l_s,
                "Porosity": p.eps_s,
                "Transport efficiency": p.eps_s ** p.brugg_s,
            },
            "User-defined": {
                "description": (
                    "lionmpc: the electrolyte thermodynamic factor times (1 - t+) as a "
                    "function of the electrolyte concentration x [mol.m-3] at the "
                    "reference temperature (BPX has no field for it: its thermodynamic "
                    "factor is 1), and the Faraday and gas constants of the set"),
                UD_TDF: _export_function(fn.tdf, p.T, c_dom, TABLE_TOLERANCE_REL, True),
                UD_F: p.F,
                UD_R: p.R,
            },
        },
        "State": {
            "Initial conditions": {
                "Initial state-of-charge": 1.0,
                "Initial temperature [K]": p.T,
                "Initial electrolyte concentration [mol.m-3]": p.c0,
            },
            "Thermal environment": {"Ambient temperature [K]": p.T},
        },
    }
    bpx = _bpx_module()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        bpx.parse_bpx_obj(copy.deepcopy(doc))  # raises if we wrote something invalid
    return doc


def dumps_bpx(doc: Mapping[str, Any]) -> str:
    """The file text of a BPX object (JSON, 2-space indent, final newline)."""
    return json.dumps(doc, indent=2, ensure_ascii=False, allow_nan=False) + "\n"


def save_bpx(params: Any, path: str | Path, **kwargs: Any) -> Path:
    """Write :func:`to_bpx` of ``params`` to ``path`` (keyword arguments as to_bpx)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps_bpx(to_bpx(params, **kwargs)), encoding="utf-8")
    return path


__all__ = ["BPX_VERSION", "dumps_bpx", "save_bpx", "to_bpx"]
