"""PyBaMM interoperability: ``pybamm.ParameterValues`` <-> lionmpc P2D parameter sets.

Needs the optional extra ``lionmpc[pybamm]``; PyBaMM is imported only when a function
of this module is called.

:func:`from_pybamm` converts a named PyBaMM set (``"Chen2020"``, ``"Marquis2019"``, or
any ``pybamm.ParameterValues``) into :class:`~lionmpc.models.p2d.P2DParameters`;
:func:`to_pybamm` is the reverse, so the same cell runs in PyBaMM's DFN. The mapping,
term by term (PyBaMM's DFN with ``thermal="isothermal"``, no SEI, no plating, no
contact resistance, current collectors of the 1-D model):

=========================================  ==============================================
lionmpc                                    PyBaMM
=========================================  ==============================================
``l_*``, ``eps_*``, ``brugg_*``            thicknesses, porosities, "Bruggeman
                                           coefficient (electrolyte)"
``epsf = 1 - eps - active``                "... active material volume fraction"
``sigma (1 - eps - epsf)^b``               ``sigma_pb (1 - eps)^b`` (PyBaMM's solid
                                           fraction ``1 - eps`` includes the filler):
                                           ``sigma = sigma_pb ((1 - eps) / (1 - eps -
                                           epsf))^b``, ``b`` = "Bruggeman coefficient
                                           (electrode)"
``k``                                      ``j0 = F k c_e^0.5 cs^0.5 (cs_max - cs)^0.5``
                                           (checked numerically to be of this form)
``Ds``, ``t_plus``, ``sigma``              numbers; PyBaMM functions of stoichiometry
                                           or T are evaluated at the set's T and must be
                                           constant over the window
``tdf = (1 - t+) TDF``                     PyBaMM's chi = 2 (1 - t+) TDF
``U(theta, T)``                            ``U_ref(sto) + (T - T_ref) dU/dT(sto)``
``D_e(c, T)``, ``kappa_e(c, T)``           the electrolyte functions
``F``, ``R``                               ``pybamm.constants`` (see
                                           :func:`pybamm_constants` for the reverse)
``T``                                      "Ambient temperature [K]"
``cs0 = theta_100 cs_max``                 PyBaMM's electrode-SOH window at the cut-offs
``ocv_min``, ``v_min``, ``v_max``          the lower/upper voltage cut-offs
``electrode_area``                         electrode height x width
``n_electrode_pairs``                      "Number of electrodes connected in parallel"
=========================================  ==============================================

Not mapped (PyBaMM terms that the lionmpc P2D model does not have): the OCP barrier
``U_asymptotes`` that PyBaMM adds to every OCP (below 1e-9 V for stoichiometries in
[0.005, 0.995], about 1 mV at 1e-3), the square-root regularisation of j0 near
cs = 0 / cs_max, the double layer, SEI, plating, thermal models and the clipping of
stoichiometries to [1e-10, 1 - 1e-10]. A contact resistance other than 0, more than one
cell in series or a charge-transfer coefficient other than 0.5 raise ``ValueError``.

Functions are converted *exactly* where PyBaMM's expression tree (built by calling the
parameter function on ``pybamm.InputParameter`` symbols) uses only nodes our grammar
(:mod:`lionmpc.params.expressions`) has: numbers, ``+ - * / **``, negation, ``abs``,
``exp log sqrt sin cos sinh cosh tanh asinh atan``. Otherwise (``pybamm.Interpolant``,
``maximum``, ``erf``, ...) the function is tabulated into a
:class:`~lionmpc.params.tables.Table1D` (B-spline) on :data:`TABLE_POINTS` uniform
points of :data:`OCP_TABLE_SPAN` (OCPs) or :data:`ELECTROLYTE_TABLE_SPAN` x c0
(electrolyte functions, at the set's T), and the maximum deviation from PyBaMM at the
midpoints of the grid is reported in :attr:`PyBaMMConversion.notes`.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.params.expressions import Expression, Tree
from lionmpc.params.functions import FUNCTION_VARIABLES, CellFunction, P2DFunctions
from lionmpc.params.tables import Table1D

#: Points of a tabulated function (uniform grid) [decision: 1001, < 1 uV for the
#: smooth OCP data of PyBaMM's sets; the error is measured and reported].
TABLE_POINTS = 1001
#: Stoichiometry span of a tabulated OCP [-].
OCP_TABLE_SPAN = (1e-4, 1.0 - 1e-4)
#: Electrolyte concentration span of a tabulated electrolyte function, times c0.
ELECTROLYTE_TABLE_SPAN = (0.01, 4.0)
#: Relative spread allowed when a PyBaMM function must be a constant (Ds, t+, sigma) or
#: when j0 / (F sqrt(c_e cs (cs_max - cs))) must be: round-off only.
CONSTANT_RTOL = 1e-9

_MISSING = ("PyBaMM is not installed: install the optional extra with "
            "`pip install 'lionmpc[pybamm]'`")

_FUNCTION_NODES = {
    "Exp": "exp", "Log": "log", "Sqrt": "sqrt", "Sin": "sin", "Cos": "cos",
    "Sinh": "sinh", "Cosh": "cosh", "Tanh": "tanh", "Arcsinh": "asinh", "Arctan": "atan",
}
_BINARY_NODES = {"Addition": "+", "Subtraction": "-", "Multiplication": "*",
                 "Division": "/", "Power": "**"}


def _pybamm() -> Any:
    try:
        import pybamm
    except ImportError as err:  # pragma: no cover - exercised without the extra
        raise ImportError(_MISSING) from err
    return pybamm


class UnsupportedNode(ValueError):
    """A PyBaMM expression node our grammar has no counterpart for."""


@dataclass(frozen=True)
class PyBaMMConversion:
    """Result of :func:`convert_pybamm`.

    Attributes:
        params: the converted :class:`~lionmpc.models.p2d.P2DParameters`.
        parameter_set: the same as a :class:`~lionmpc.params.io.ParameterSet` (title,
            description with the notes, references), ready to save.
        notes: what was approximated or dropped, with numbers (tabulation errors, the
            SOC-window check against PyBaMM's x_0).
        window: PyBaMM's electrode-SOH window ``(x_0, x_100, y_100, y_0)``.
        table_errors: function field -> max |table - PyBaMM| on the grid midpoints (unit
            of the function), for tabulated functions only.
    """

    params: Any
    parameter_set: Any
    notes: tuple[str, ...]
    window: tuple[float, float, float, float]
    table_errors: dict[str, float] = field(default_factory=dict)


# ----- PyBaMM expression trees -> our grammar ----------------------------------------------
def _number_text(v: float) -> str:
    if not math.isfinite(v):
        raise UnsupportedNode(f"non-finite number {v!r}")
    return repr(float(v)) if v >= 0 else f"(-{float(-v)!r})"


def symbol_to_text(sym: Any, names: dict[str, str]) -> str:
    """Text in our grammar of a PyBaMM expression tree.

    ``names`` maps the ``pybamm.InputParameter`` names of the tree to our variable
    names. :class:`UnsupportedNode` for a node without a counterpart.
    """
    pybamm = _pybamm()
    if isinstance(sym, int | float | np.floating | np.integer):
        return _number_text(float(sym))
    if isinstance(sym, pybamm.Scalar):  # Constant (F, R) is a Scalar
        return _number_text(float(sym.value))
    if isinstance(sym, pybamm.InputParameter):
        if sym.name not in names:
            raise UnsupportedNode(f"input {sym.name!r}")
        return names[sym.name]
    kind = type(sym).__name__
    if kind in _BINARY_NODES and type(sym).__module__.startswith("pybamm"):
        a, b = (symbol_to_text(c, names) for c in sym.children)
        return f"({a} {_BINARY_NODES[kind]} {b})"
    if kind == "Negate":
        return f"(-{symbol_to_text(sym.children[0], names)})"
    if kind == "AbsoluteValue":
        return f"abs({symbol_to_text(sym.children[0], names)})"
    if kind in _FUNCTION_NODES and isinstance(sym, pybamm.SpecificFunction):
        return f"{_FUNCTION_NODES[kind]}({symbol_to_text(sym.children[0], names)})"
    raise UnsupportedNode(f"{kind} ({sym.name!r})")


def _inputs(args: tuple[str, ...]) -> list[Any]:
    pybamm = _pybamm()
    return [pybamm.InputParameter(a) for a in args]


def _call(value: Any, args: tuple[str, ...]) -> Any:
    """The parameter ``value`` (number or function) applied to InputParameters."""
    if callable(value):
        return value(*_inputs(args))
    return value


def _casadi(value: Any, args: tuple[str, ...]) -> Callable[..., np.ndarray]:
    """A NumPy-vectorised evaluator of a PyBaMM parameter (number or function) of
    ``args``, through PyBaMM's own CasADi converter (independent of our grammar)."""
    pybamm = _pybamm()
    sym = _call(value, args)
    syms = [ca.MX.sym(a) for a in args]
    if isinstance(sym, pybamm.Symbol):
        expr = sym.to_casadi(inputs=dict(zip(args, syms, strict=True)))
    else:
        expr = ca.MX(float(sym))
    f = ca.Function("f", syms, [expr])

    def evaluate(*vals: Any) -> np.ndarray:
        arrs = np.broadcast_arrays(*[np.asarray(v, dtype=float) for v in vals])
        shape = arrs[0].shape
        n = max(arrs[0].size, 1)
        out = f.map(n)(*[a.reshape(1, -1) for a in arrs])
        return np.asarray(out, dtype=float).reshape(shape)

    return evaluate


def _constant(value: Any, args: tuple[str, ...], grid: list[np.ndarray], what: str,
              hint: str = "") -> float:
    """A PyBaMM parameter that must be a number over ``grid`` (one array per arg)."""
    if not callable(value):
        return float(_pybamm().Scalar(value).value if not isinstance(value, int | float)
                     else value)
    v = _casadi(value, args)(*grid)
    spread = float(np.max(v) - np.min(v))
    mean = float(np.mean(v))
    if not np.all(np.isfinite(v)) or spread > CONSTANT_RTOL * abs(mean):
        raise ValueError(f"{what}: the PyBaMM function {getattr(value, '__name__', value)!r} "
                         f"is not constant over the operating window (it ranges "
                         f"{np.min(v):.6g}..{np.max(v):.6g}); the lionmpc P2D model takes a "
                         f"number here{hint}")
    return mean


# ----- the conversion ---------------------------------------------------------------------
def _parameter_values(source: Any) -> Any:
    pybamm = _pybamm()
    if isinstance(source, str):
        try:
            return pybamm.ParameterValues(source)
        except Exception as err:
            raise ValueError(f"parameter_values: {source!r} is not a PyBaMM parameter set "
                             f"({err})") from None
    if isinstance(source, pybamm.ParameterValues):
        return source.copy()
    raise TypeError(f"parameter_values must be a pybamm.ParameterValues or a set name, got "
                    f"{type(source).__name__}")


def _get(pv: Any, name: str) -> Any:
    try:
        return pv[name]
    except KeyError:
        raise ValueError(f"the PyBaMM parameter set has no {name!r}") from None


def _num(pv: Any, name: str) -> float:
    v = _get(pv, name)
    if callable(v):
        raise ValueError(f"{name!r} is a function in the PyBaMM set; a number is expected")
    pybamm = _pybamm()
    if isinstance(v, pybamm.Symbol):
        return float(v.evaluate())
    return float(v)


def _soc_window(pv: Any) -> tuple[float, float, float, float]:
    """PyBaMM's electrode-SOH window at the set's voltage cut-offs."""
    pybamm = _pybamm()
    q = pv.copy()
    q.update({"Open-circuit voltage at 0% SOC [V]": _num(pv, "Lower voltage cut-off [V]"),
              "Open-circuit voltage at 100% SOC [V]": _num(pv, "Upper voltage cut-off [V]")})
    x0, x100, y100, y0 = pybamm.lithium_ion.get_min_max_stoichiometries(q)
    return float(x0), float(x100), float(y100), float(y0)


def _tabulate(field_name: str, value: Any, args: tuple[str, ...], lo: float, hi: float,
              fixed: dict[str, float]) -> tuple[Table1D, float]:
    """Tabulate the PyBaMM function on [lo, hi] in its first argument (the others fixed);
    returns the table and its max error at the grid midpoints."""
    f = _casadi(value, args)
    x = np.linspace(lo, hi, TABLE_POINTS)
    rest = [np.full_like(x, fixed[a]) for a in args[1:]]
    y = f(x, *rest)
    table = Table1D(tuple(x), tuple(y), FUNCTION_VARIABLES[field_name])
    xm = 0.5 * (x[1:] + x[:-1])
    err = float(np.max(np.abs(table(xm) - f(xm, *[r[:-1] for r in rest]))))
    return table, err


def _function(field_name: str, sym: Any, names: dict[str, str]) -> Expression:
    return Expression(symbol_to_text(sym, names), FUNCTION_VARIABLES[field_name])


def _check_same(field_name: str, ours: CellFunction, ref: Callable[..., np.ndarray],
                grid: list[np.ndarray]) -> float:
    """Max relative difference of a converted function against PyBaMM's CasADi form."""
    a = np.asarray(ours(*grid), dtype=float)
    b = ref(*grid)
    rel = float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))
    if not rel < 1e-10:
        raise AssertionError(f"converted {field_name} differs from PyBaMM's by {rel:.3g} "
                             "(relative): a bug of the converter")
    return rel


def convert_pybamm(parameter_values: Any, *, temperature: float | None = None,
                   title: str | None = None, references: str | None = None,
                   repair_ocp: bool = False) -> PyBaMMConversion:
    """Convert a PyBaMM parameter set into a lionmpc P2D set (see the module docstring).

    Args:
        parameter_values: a ``pybamm.ParameterValues`` or the name of a PyBaMM set
            (``"Chen2020"``, ``"Marquis2019"``, ...).
        temperature: the isothermal cell temperature [K] (default: the set's "Ambient
            temperature [K]"); Arrhenius factors of Ds and j0 are evaluated at it.
        title, references: header texts (default: from the set's name/citations).
        repair_ocp: an OCP that is not strictly decreasing over its stoichiometry window
            (checked on :data:`MONOTONE_CHECK_POINTS` points; lionmpc's loader rejects
            it) raises ``ValueError`` naming where it rises, unless this is True: then
            the OCP is tabulated (:data:`TABLE_POINTS` points) with each rising stretch
            (widened by :data:`REPAIR_MARGIN` on both sides) replaced by the straight
            line between its ends, and the deviation from PyBaMM's OCP is reported in
            the notes [decision: PyBaMM's Marquis2019 graphite OCP rises by 43 uV over
            theta 0.3136..0.3333].
    """
    pybamm = _pybamm()
    from lionmpc.models.p2d.parameters import P2DParameters
    from lionmpc.params.io import ParameterSet

    name = parameter_values if isinstance(parameter_values, str) else "PyBaMM set"
    pv = _parameter_values(parameter_values)
    notes: list[str] = []
    for key, want in (("Contact resistance [Ohm]", 0.0),
                      ("Number of cells connected in series to make a battery", 1.0),
                      ("Negative electrode charge transfer coefficient", 0.5),
                      ("Positive electrode charge transfer coefficient", 0.5)):
        if key in pv and _num(pv, key) != want:
            raise ValueError(f"{key!r} = {_num(pv, key)!r}: the lionmpc P2D model has "
                             f"{want!r} only")
    T = _num(pv, "Ambient temperature [K]") if temperature is None else float(temperature)
    T_ref = _num(pv, "Reference temperature [K]")
    F = float(pybamm.constants.F.value)
    R = float(pybamm.constants.R.value)
    v_min = _num(pv, "Lower voltage cut-off [V]")
    v_max = _num(pv, "Upper voltage cut-off [V]")
    x0, x100, y100, y0 = _soc_window(pv)

    D = {"p": "Positive", "n": "Negative"}
    nums: dict[str, Any] = {}
    for r, dom in D.items():
        eps = _num(pv, f"{dom} electrode porosity")
        active = _num(pv, f"{dom} electrode active material volume fraction")
        epsf = 1.0 - eps - active
        if abs(epsf) < 1e-12:  # 0.335 + 0.665 = 1 up to round-off
            epsf = 0.0
        if epsf < 0:
            raise ValueError(f"{dom} electrode: porosity {eps} + active material fraction "
                             f"{active} > 1")
        nums[f"eps_{r}"], nums[f"epsf_{r}"] = eps, epsf
        nums[f"l_{r}"] = _num(pv, f"{dom} electrode thickness [m]")
        nums[f"brugg_{r}"] = _num(pv, f"{dom} electrode Bruggeman coefficient (electrolyte)")
        b = _num(pv, f"{dom} electrode Bruggeman coefficient (electrode)")
        nums[f"brugg_solid_{r}"] = b
        nums[f"cs_max_{r}"] = _num(pv, f"Maximum concentration in {dom.lower()} electrode "
                                       "[mol.m-3]")
        nums[f"Rp_{r}"] = _num(pv, f"{dom} particle radius [m]")
        lo, hi = (y100, y0) if r == "p" else (x0, x100)
        sto = np.linspace(lo, hi, 201)
        sigma_pb = _get(pv, f"{dom} electrode conductivity [S.m-1]")
        if callable(sigma_pb):
            try:
                sigma_v = _constant(sigma_pb, ("sto", "T"), [sto, np.full_like(sto, T)],
                                    f"{dom} electrode conductivity")
            except TypeError:
                sigma_v = _constant(sigma_pb, ("T",), [np.array([T])],
                                    f"{dom} electrode conductivity")
        else:
            sigma_v = float(sigma_pb)
        nums[f"sigma_{r}"] = sigma_v * ((1.0 - eps) / (1.0 - eps - epsf)) ** b if b else sigma_v
        nums[f"Ds_{r}"] = _constant(
            _get(pv, f"{dom} particle diffusivity [m2.s-1]"), ("sto", "T"),
            [sto, np.full_like(sto, T)], f"{dom} particle diffusivity",
            " (a stoichiometry-dependent diffusivity needs a Ds factor function, which "
            "this version of the model does not have)")
        nums[f"k_{r}"] = _rate_constant(pv, dom, sto, nums[f"cs_max_{r}"], T, F,
                                        _num(pv, "Initial concentration in electrolyte "
                                                 "[mol.m-3]"))
    eps_s = _num(pv, "Separator porosity")
    if eps_s >= 1.0:
        # our range is 0 < eps < 1 (open): the largest double below 1 changes every
        # separator term by 1e-16 relative
        notes.append(f"Separator porosity {eps_s!r} (PyBaMM) is stored as the largest "
                     "double below 1 (lionmpc's porosity range is open at 1; relative "
                     "change 1.1e-16)")
        eps_s = float(np.nextafter(1.0, 0.0))
    c0 = _num(pv, "Initial concentration in electrolyte [mol.m-3]")
    c_grid = np.linspace(ELECTROLYTE_TABLE_SPAN[0] * c0, ELECTROLYTE_TABLE_SPAN[1] * c0, 201)
    t_plus = _constant(_get(pv, "Cation transference number"), ("c", "T"),
                       [c_grid, np.full_like(c_grid, T)], "Cation transference number")
    area = _num(pv, "Electrode height [m]") * _num(pv, "Electrode width [m]")
    n_par = _num(pv, "Number of electrodes connected in parallel to make a cell")
    if n_par != round(n_par) or n_par < 1:
        raise ValueError(f"'Number of electrodes connected in parallel to make a cell' = "
                         f"{n_par!r} must be a positive integer")
    nums.update(
        l_s=_num(pv, "Separator thickness [m]"), eps_s=eps_s,
        brugg_s=_num(pv, "Separator Bruggeman coefficient (electrolyte)"),
        cs0_p=y100 * nums["cs_max_p"], cs0_n=x100 * nums["cs_max_n"], c0=c0,
        F=F, R=R, T=T, t_plus=t_plus, ocv_min=v_min, v_min=v_min, v_max=v_max,
        electrode_area=area, n_electrode_pairs=round(n_par),
        nominal_capacity=_num(pv, "Nominal cell capacity [A.h]"),
    )

    funcs: dict[str, CellFunction] = {}
    errors: dict[str, float] = {}
    ocp_names = {"theta": "theta", "T": "T"}
    for fld, dom in (("U_p", "Positive"), ("U_n", "Negative")):
        u_ref = _get(pv, f"{dom} electrode OCP [V]")
        dudt = _get(pv, f"{dom} electrode OCP entropic change [V.K-1]")
        try:
            u_sym = _call(u_ref, ("theta",))
            if callable(dudt) or float(dudt) != 0.0:
                u_sym = u_sym + (pybamm.InputParameter("T") - T_ref) * _call(dudt, ("theta",))
            funcs[fld] = _function(fld, u_sym, ocp_names)
            th = np.linspace(0.01, 0.99, 197)
            _check_same(fld, funcs[fld], _ocp_ref(u_ref, dudt, T_ref), [th, np.full_like(th, T)])
        except UnsupportedNode as err:
            funcs[fld], errors[fld] = _tabulate_ocp(fld, u_ref, dudt, T, T_ref)
            notes.append(f"{fld}: PyBaMM's {dom.lower()} OCP has a {err} node; tabulated on "
                         f"{TABLE_POINTS} points of theta in [{OCP_TABLE_SPAN[0]:g}, "
                         f"{OCP_TABLE_SPAN[1]:g}] at T = {T:g} K, max error "
                         f"{errors[fld]:.3g} V at the grid midpoints")
    el = {"D_e": "Electrolyte diffusivity [m2.s-1]",
          "kappa_e": "Electrolyte conductivity [S.m-1]"}
    c_names = {"c": "c", "T": "T"}
    for fld, key in el.items():
        val = _get(pv, key)
        try:
            funcs[fld] = _function(fld, _call(val, ("c", "T")), c_names)
            _check_same(fld, funcs[fld], _casadi(val, ("c", "T")),
                        [c_grid, np.full_like(c_grid, T)])
        except UnsupportedNode as err:
            funcs[fld], errors[fld] = _tabulate(fld, val, ("c", "T"), c_grid[0], c_grid[-1],
                                                {"T": T})
            notes.append(f"{fld}: {key!r} has a {err} node; tabulated on {TABLE_POINTS} "
                         f"points of c in [{c_grid[0]:g}, {c_grid[-1]:g}] mol.m-3 at T = "
                         f"{T:g} K, max error {errors[fld]:.3g} at the grid midpoints")
    tdf = _get(pv, "Thermodynamic factor")
    try:
        sym = (1.0 - t_plus) * _call(tdf, ("c", "T")) if callable(tdf) else None
        text = (symbol_to_text(sym, c_names) if sym is not None
                else _number_text((1.0 - t_plus) * float(tdf)))
        funcs["tdf"] = Expression(text, FUNCTION_VARIABLES["tdf"])
    except UnsupportedNode as err:
        def tdf_ref(c: Any, temp: Any) -> np.ndarray:
            return (1.0 - t_plus) * _casadi(tdf, ("c", "T"))(c, temp)
        funcs["tdf"], errors["tdf"] = _tabulate_fn("tdf", tdf_ref, c_grid[0], c_grid[-1], T)
        notes.append(f"tdf: the thermodynamic factor has a {err} node; tabulated, max error "
                     f"{errors['tdf']:.3g}")

    params = P2DParameters(**nums, functions=P2DFunctions(**funcs))
    windows = {"U_n": (x0, x100), "U_p": (y100, y0)}
    for fld, (lo, hi) in windows.items():
        fixed = _monotone(fld, getattr(params.functions, fld), lo, hi, T, repair_ocp)
        if fixed is not None:
            table, note, dev = fixed
            funcs[fld] = table
            errors[fld] = dev
            notes.append(note)
            params = P2DParameters(**nums, functions=P2DFunctions(**funcs))
    diff = params.theta_min - x0
    notes.append(f"SOC window: PyBaMM's electrode-SOH solver at {v_min:g}..{v_max:g} V gives "
                 f"x_0 = {x0:.10f}, x_100 = {x100:.10f}, y_100 = {y100:.10f}, y_0 = "
                 f"{y0:.10f}; lionmpc's theta_min = {params.theta_min:.10f} (difference "
                 f"{diff:.2e})")
    cites = pv.get("citations", [])
    refs = references if references is not None else (
        f"PyBaMM {pybamm.__version__} parameter set {name!r}"
        + (f" (citations: {', '.join(map(str, cites))})" if cites else ""))
    desc = (f"Converted from PyBaMM {pybamm.__version__} set {name!r} by "
            "lionmpc.params.pybamm.from_pybamm at T = "
            f"{T:g} K (isothermal). SOC 100 % / 0 % = PyBaMM's electrode-SOH window at the "
            f"cut-offs {v_min:g} / {v_max:g} V. Not mapped: PyBaMM's OCP asymptote term and "
            "j0 regularisation near empty/full particles. " + "; ".join(notes) + ".")
    pset = ParameterSet(kind="P2D", params=params,
                        title=title if title is not None else f"PyBaMM {name}",
                        description=desc, references=refs)
    return PyBaMMConversion(params=params, parameter_set=pset, notes=tuple(notes),
                            window=(x0, x100, y100, y0), table_errors=errors)


#: Points of the stoichiometry grid of the OCP monotonicity check (finer than the
#: loader's 2001, so that a repaired OCP passes it).
MONOTONE_CHECK_POINTS = 20001
#: Stoichiometry added on both sides of a rising stretch that is replaced by a line.
REPAIR_MARGIN = 0.005


def _monotone(fld: str, fun: CellFunction, lo: float, hi: float, T: float, repair: bool
              ) -> tuple[Table1D, str, float] | None:
    """``None`` if ``fun`` decreases strictly on [lo, hi]; else the repaired table, a
    note and its max deviation [V] (or ``ValueError`` if not ``repair``)."""
    th = np.linspace(lo, hi, MONOTONE_CHECK_POINTS)
    u = np.asarray(fun(th, T), dtype=float)
    rising = np.diff(u) >= 0
    if not rising.any():
        return None
    idx = np.flatnonzero(rising)
    stretches = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    where = ", ".join(f"theta {th[s[0]]:.4f}..{th[s[-1] + 1]:.4f} (rises "
                      f"{1e6 * (u[s[-1] + 1] - u[s[0]]):.3g} uV)" for s in stretches)
    if not repair:
        raise ValueError(f"{fld}: PyBaMM's OCP is not strictly decreasing over the "
                         f"stoichiometry window [{lo:.6g}, {hi:.6g}]: {where}; pass "
                         "repair_ocp=True to bridge it with a straight line (tabulated)")
    x = np.linspace(*OCP_TABLE_SPAN, TABLE_POINTS)
    y = np.asarray(fun(x, T), dtype=float)
    for s in stretches:
        a = th[s[0]] - REPAIR_MARGIN
        # the end: where the OCP is back below its value at the stretch's start
        after = np.flatnonzero((th > th[s[-1] + 1]) & (u < u[s[0]]))
        if after.size == 0:
            raise ValueError(f"{fld}: cannot repair the rising stretch at the end of the "
                             f"window ({where})")
        b = th[after[0]] + REPAIR_MARGIN
        ua, ub = float(fun(a, T)), float(fun(b, T))
        inside = (x > a) & (x < b)
        y[inside] = ua + (ub - ua) * (x[inside] - a) / (b - a)
    table = Table1D(tuple(x), tuple(y), FUNCTION_VARIABLES[fld])
    fine = np.linspace(*OCP_TABLE_SPAN, 20 * TABLE_POINTS)
    dev = float(np.max(np.abs(table(fine) - np.asarray(fun(fine, T), dtype=float))))
    check = np.asarray(table(th), dtype=float)
    if not np.all(np.diff(check) < 0):
        raise AssertionError(f"{fld}: the repaired OCP table is still not decreasing")
    note = (f"{fld}: PyBaMM's OCP is not strictly decreasing over the window ({where}); "
            f"stored as a {TABLE_POINTS}-point table of theta in [{OCP_TABLE_SPAN[0]:g}, "
            f"{OCP_TABLE_SPAN[1]:g}] with that stretch (+-{REPAIR_MARGIN:g}) bridged by a "
            f"straight line: max deviation from PyBaMM's OCP {1e6 * dev:.3g} uV")
    return table, note, dev


def _ocp_ref(u_ref: Any, dudt: Any, T_ref: float) -> Callable[..., np.ndarray]:
    fu = _casadi(u_ref, ("theta",))
    fd = _casadi(dudt, ("theta",))

    def f(theta: Any, T: Any) -> np.ndarray:
        return fu(theta) + (np.asarray(T) - T_ref) * fd(theta)
    return f


def _tabulate_fn(field_name: str, f: Callable[..., np.ndarray], lo: float, hi: float,
                 T: float) -> tuple[Table1D, float]:
    x = np.linspace(lo, hi, TABLE_POINTS)
    y = f(x, np.full_like(x, T))
    table = Table1D(tuple(x), tuple(y), FUNCTION_VARIABLES[field_name])
    xm = 0.5 * (x[1:] + x[:-1])
    return table, float(np.max(np.abs(table(xm) - f(xm, np.full_like(xm, T)))))


def _tabulate_ocp(fld: str, u_ref: Any, dudt: Any, T: float, T_ref: float
                  ) -> tuple[Table1D, float]:
    return _tabulate_fn(fld, _ocp_ref(u_ref, dudt, T_ref), *OCP_TABLE_SPAN, T)


def _rate_constant(pv: Any, dom: str, sto: np.ndarray, cs_max: float, T: float, F: float,
                   c0: float) -> float:
    """``k`` of ``j0 = F k sqrt(c_e cs (cs_max - cs))``, checked over the window."""
    key = f"{dom} electrode exchange-current density [A.m-2]"
    j0 = _get(pv, key)
    ce = np.array([0.2, 0.5, 1.0, 1.5, 2.0]) * c0
    CE, CS = np.meshgrid(ce, sto * cs_max)
    v = _casadi(j0, ("c_e", "c_s_surf", "c_s_max", "T"))(CE, CS, np.full_like(CE, cs_max),
                                                          np.full_like(CE, T))
    ratio = v / (F * np.sqrt(CE * CS * (cs_max - CS)))
    spread = float(np.max(ratio) - np.min(ratio))
    k = float(np.mean(ratio))
    if not (np.all(np.isfinite(ratio)) and spread <= CONSTANT_RTOL * abs(k)):
        name = getattr(j0, "__name__", repr(j0))
        raise ValueError(
            f"{key}: the PyBaMM function {name!r} is not of the form F k c_e^0.5 cs^0.5 "
            f"(cs_max - cs)^0.5 over the window (j0 / (F sqrt(c_e cs (cs_max - cs))) ranges "
            f"{np.min(ratio):.6g}..{np.max(ratio):.6g}); the lionmpc P2D model needs a "
            "constant rate constant k (a stoichiometry factor is not in this version)")
    return k


def from_pybamm(parameter_values: Any, *, temperature: float | None = None) -> Any:
    """The :class:`~lionmpc.models.p2d.P2DParameters` of a PyBaMM set (see
    :func:`convert_pybamm`, which also returns the notes and a saveable set)."""
    return convert_pybamm(parameter_values, temperature=temperature).params


# ----- lionmpc -> PyBaMM --------------------------------------------------------------------
def _pybamm_functions() -> dict[str, Callable[[Any], Any]]:
    pybamm = _pybamm()
    return {"exp": pybamm.exp, "log": pybamm.log, "log10": pybamm.log10,
            "sqrt": pybamm.sqrt, "sin": pybamm.sin, "cos": pybamm.cos,
            "tan": lambda v: pybamm.sin(v) / pybamm.cos(v), "sinh": pybamm.sinh,
            "cosh": pybamm.cosh, "tanh": pybamm.tanh, "asinh": pybamm.arcsinh,
            "atan": pybamm.arctan, "abs": pybamm.AbsoluteValue}


def _tree_to_pybamm(tree: Tree, env: dict[str, Any], funs: dict[str, Callable]) -> Any:
    kind = tree[0]
    if kind == "num":
        return tree[1]
    if kind == "var":
        return env[tree[1]]
    if kind == "neg":
        return -_tree_to_pybamm(tree[1], env, funs)
    if kind == "pos":
        return _tree_to_pybamm(tree[1], env, funs)
    if kind == "bin":
        a = _tree_to_pybamm(tree[2], env, funs)
        b = _tree_to_pybamm(tree[3], env, funs)
        op = tree[1]
        if op == "+":
            return a + b
        if op == "-":
            return a - b
        if op == "*":
            return a * b
        if op == "/":
            return a / b
        return a**b
    return funs[tree[1]](_tree_to_pybamm(tree[2], env, funs))


def function_to_pybamm(fun: CellFunction, name: str) -> Callable[..., Any]:
    """A Python function of PyBaMM symbols evaluating one of our cell functions
    (an :class:`Expression` exactly; a :class:`Table1D` as a ``pybamm.Interpolant``
    with cubic interpolation, linear extrapolation being PyBaMM's own)."""
    pybamm = _pybamm()
    if isinstance(fun, Table1D):
        x = np.asarray(fun.x)
        y = np.asarray(fun.y)

        def table(v: Any, *ignored: Any) -> Any:
            return pybamm.Interpolant(x, y, v, name=name, interpolator="cubic")
        return table
    funs = _pybamm_functions()

    def f(*args: Any) -> Any:
        env = dict(zip(fun.variables, args, strict=True))
        env["x"] = args[0]
        return _tree_to_pybamm(fun.tree, env, funs)
    return f


@contextlib.contextmanager
def pybamm_constants(F: float, R: float) -> Iterator[None]:
    """Use these F [C/mol] and R [J/(mol K)] while a PyBaMM model is being built.

    ``pybamm.LithiumIonParameters`` copies ``pybamm.constants.F`` and ``.R`` when a model
    is constructed, so building the DFN inside this context makes every F and R of its
    expression tree ours (the paper's cell uses F = 96487); restored on exit.
    """
    pybamm = _pybamm()
    old_f, old_r = pybamm.constants.F, pybamm.constants.R
    pybamm.constants.F = pybamm.Constant(F, "F")
    pybamm.constants.R = pybamm.Constant(R, "R")
    try:
        yield
    finally:
        pybamm.constants.F, pybamm.constants.R = old_f, old_r


def to_pybamm(params: Any, *, soc: float = 100.0, current_density: float = 0.0) -> Any:
    """``pybamm.ParameterValues`` of a lionmpc P2D set, for PyBaMM's isothermal DFN.

    Args:
        params: the :class:`~lionmpc.models.p2d.P2DParameters`.
        soc: initial SOC [%] of the rested cell (uniform concentrations, c = c0), on
            our SOC window (:meth:`P2DParameters.stoichiometries`).
        current_density: "Current function [A]" as our current density [A/m^2],
            positive *charging* (PyBaMM's positive current discharges, so PyBaMM gets
            ``-current_density`` x the total electrode area).

    Geometry: a cell without an electrode area is 1 m^2 (height = width = 1 m, one
    pair), so PyBaMM's current [A] is our density [A/m^2]; otherwise height = area,
    width = 1 m. F and R are not parameters in PyBaMM: build the model inside
    :func:`pybamm_constants` ``(params.F, params.R)`` when they differ from
    ``pybamm.constants`` (the paper's F = 96487). The exchange-current functions carry
    ``params.F`` as a number, so ``j0 = F k sqrt(c_e cs (cs_max - cs))`` holds
    whatever F the model is built with. The solid conductivity is passed so that
    PyBaMM's ``sigma_pb (1 - eps)^b`` equals our ``sigma (1 - eps - eps_f)^b``.
    """
    pybamm = _pybamm()
    from lionmpc.models.p2d.parameters import P2DParameters

    if not isinstance(params, P2DParameters):
        raise TypeError(f"params must be P2DParameters, got {type(params).__name__}")
    p = params
    th_p, th_n = p.stoichiometries(soc)
    fn = p.functions
    F = p.F
    area = 1.0 if p.electrode_area is None else p.electrode_area
    n_pairs = 1 if p.electrode_area is None else p.n_electrode_pairs
    u_p = function_to_pybamm(fn.U_p, "U_p")
    u_n = function_to_pybamm(fn.U_n, "U_n")
    d_e = function_to_pybamm(fn.D_e, "D_e")
    kappa = function_to_pybamm(fn.kappa_e, "kappa_e")
    tdf = function_to_pybamm(fn.tdf, "tdf")
    T, t_plus = p.T, p.t_plus

    def ocp_p(sto: Any) -> Any:
        return u_p(sto, T)

    def ocp_n(sto: Any) -> Any:
        return u_n(sto, T)

    def thermodynamic_factor(c_e: Any, temp: Any) -> Any:
        # PyBaMM: chi = 2 (1 - t+) TDF; ours is the product (1 - t+) TDF
        return tdf(c_e, temp) / (1.0 - t_plus)

    def j0(k: float) -> Callable[..., Any]:
        def j0_fun(c_e: Any, c_s_surf: Any, c_s_max: Any, temp: Any) -> Any:
            return F * k * c_e**0.5 * c_s_surf**0.5 * (c_s_max - c_s_surf) ** 0.5
        return j0_fun

    def sigma_pb(r: str) -> float:
        b = getattr(p, f"brugg_solid_{r}")
        eps = getattr(p, f"eps_{r}")
        sigma = getattr(p, f"sigma_{r}")
        return sigma * (p.solid_fraction(r) / (1.0 - eps)) ** b if b else sigma

    values: dict[str, Any] = {
        "Electrode height [m]": area,
        "Electrode width [m]": 1.0,
        "Number of electrodes connected in parallel to make a cell": float(n_pairs),
        "Number of cells connected in series to make a battery": 1.0,
        "Negative electrode thickness [m]": p.l_n,
        "Separator thickness [m]": p.l_s,
        "Positive electrode thickness [m]": p.l_p,
        "Negative current collector thickness [m]": 1e-5,  # unused (uniform collectors)
        "Positive current collector thickness [m]": 1e-5,
        "Negative current collector conductivity [S.m-1]": 1e8,
        "Positive current collector conductivity [S.m-1]": 1e8,
        "Contact resistance [Ohm]": 0.0,
        "Negative electrode porosity": p.eps_n,
        "Separator porosity": p.eps_s,
        "Positive electrode porosity": p.eps_p,
        "Negative electrode active material volume fraction": p.solid_fraction("n"),
        "Positive electrode active material volume fraction": p.solid_fraction("p"),
        "Negative electrode Bruggeman coefficient (electrolyte)": p.brugg_n,
        "Separator Bruggeman coefficient (electrolyte)": p.brugg_s,
        "Positive electrode Bruggeman coefficient (electrolyte)": p.brugg_p,
        "Negative electrode Bruggeman coefficient (electrode)": p.brugg_solid_n,
        "Positive electrode Bruggeman coefficient (electrode)": p.brugg_solid_p,
        "Negative electrode conductivity [S.m-1]": sigma_pb("n"),
        "Positive electrode conductivity [S.m-1]": sigma_pb("p"),
        "Negative particle radius [m]": p.Rp_n,
        "Positive particle radius [m]": p.Rp_p,
        "Negative particle diffusivity [m2.s-1]": p.Ds_n,
        "Positive particle diffusivity [m2.s-1]": p.Ds_p,
        "Maximum concentration in negative electrode [mol.m-3]": p.cs_max_n,
        "Maximum concentration in positive electrode [mol.m-3]": p.cs_max_p,
        "Negative electrode OCP [V]": ocp_n,
        "Positive electrode OCP [V]": ocp_p,
        "Negative electrode OCP entropic change [V.K-1]": 0.0,
        "Positive electrode OCP entropic change [V.K-1]": 0.0,
        "Negative electrode exchange-current density [A.m-2]": j0(p.k_n),
        "Positive electrode exchange-current density [A.m-2]": j0(p.k_p),
        "Negative electrode charge transfer coefficient": 0.5,
        "Positive electrode charge transfer coefficient": 0.5,
        "Negative electrode double-layer capacity [F.m-2]": 0.2,  # unused (no DL option)
        "Positive electrode double-layer capacity [F.m-2]": 0.2,
        "Initial concentration in electrolyte [mol.m-3]": p.c0,
        "Cation transference number": t_plus,
        "Thermodynamic factor": thermodynamic_factor,
        "Electrolyte diffusivity [m2.s-1]": d_e,
        "Electrolyte conductivity [S.m-1]": kappa,
        "Reference temperature [K]": T,
        "Ambient temperature [K]": T,
        "Initial temperature [K]": T,
        "Total heat transfer coefficient [W.m-2.K-1]": 10.0,
        "Initial concentration in negative electrode [mol.m-3]": th_n * p.cs_max_n,
        "Initial concentration in positive electrode [mol.m-3]": th_p * p.cs_max_p,
        "Nominal cell capacity [A.h]": (p.nominal_capacity if p.nominal_capacity
                                        is not None and p.electrode_area is not None
                                        else p.capacity_Ah_per_m2 * area * n_pairs),
        "Current function [A]": -current_density * area * n_pairs,
        "Lower voltage cut-off [V]": p.v_min,
        "Upper voltage cut-off [V]": p.v_max,
        "Open-circuit voltage at 0% SOC [V]": p.ocv_min,
        "Open-circuit voltage at 100% SOC [V]": p.ocv_at_soc(100.0),
    }
    return pybamm.ParameterValues(values)


__all__ = [
    "PyBaMMConversion",
    "UnsupportedNode",
    "convert_pybamm",
    "from_pybamm",
    "function_to_pybamm",
    "pybamm_constants",
    "symbol_to_text",
    "to_pybamm",
]
