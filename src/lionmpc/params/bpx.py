"""BPX (Battery Parameter eXchange) files <-> lionmpc P2D parameter sets.

:func:`from_bpx` reads a BPX file (or its parsed JSON object) with the maintained
``bpx`` package (``pip install 'lionmpc[bpx]'``; ``bpx.parse_bpx_obj`` validates it
against the BPX schema) and maps it onto a :class:`~lionmpc.models.p2d.P2DParameters`
inside a :class:`~lionmpc.params.io.ParameterSet`; :func:`to_bpx` / :func:`save_bpx`
export a set where BPX has the fields. Every error is a one-line
:class:`~lionmpc.params.io.ParameterFileError` naming the BPX field
(``Parameterisation > Negative electrode > Porosity``).

Mapping (``r`` = ``p``/``n`` for the electrodes, ``s`` the separator; the same table,
with the numbers of the test cell, is in ``docs/bpx.md``):

============================================================  =====================================
BPX field                                                     lionmpc
============================================================  =====================================
Header BPX, Model                                             checked (a DFN/SPMe/Partial set with
                                                              every P2D section; SPM: error)
Header Title, Description, References                         the set's header texts
Cell > Electrode area [m2]                                    ``electrode_area``
Cell > Number of electrode pairs connected in parallel ...    ``n_electrode_pairs``
Cell > Lower / Upper voltage cut-off [V]                      ``v_min`` / ``v_max``
Cell > Nominal cell capacity [A.h]                            ``nominal_capacity`` (reference only)
Cell > Reference temperature [K]                              ``T_ref`` of the Arrhenius factors and
                                                              of the entropic term (default: ``T``)
Cell > External surface area, Volume, Density,                not used (isothermal model, no
Specific heat capacity                                        thermal submodel)
State > Thermal environment > Ambient temperature [K]         ``T`` (isothermal; as PyBaMM's
                                                              isothermal DFN, which runs at T_amb);
                                                              else Initial temperature, else T_ref
State > Initial conditions > Initial temperature [K]          ``T`` if no ambient temperature
State > Initial conditions > Initial electrolyte conc.        ``c0`` (default 1000 mol.m-3, the BPX
                                                              reference; a warning, as PyBaMM)
State > Initial conditions > Initial state-of-charge          not used (a set describes the cell;
                                                              the initial SOC is a run's ``soc0``)
State > Thermal environment > Heat transfer coefficient       not used (isothermal)
State > Degradation (LLI, LAM), initial hysteresis state      error if given (not modelled)
Electrolyte > Cation transference number                      ``t_plus``
Electrolyte > Diffusivity [m2.s-1] (number/function/table)    ``D_e(c, T)`` x Arrhenius factor at T
Electrolyte > Conductivity [S.m-1]                            ``kappa_e(c, T)`` x Arrhenius factor
Electrolyte > ... activation energy [J.mol-1]                 Arrhenius factor
                                                              ``exp(Ea/R (1/T_ref - 1/T))`` (1 at
                                                              T = T_ref)
(no BPX field: thermodynamic factor; BPX's is 1)              ``tdf = 1 - t+``, or User-defined
                                                              "Electrolyte thermodynamic factor
                                                              times (1 - t+)" (written by to_bpx)
r/s > Thickness [m]                                           ``l_r``
r/s > Porosity                                                ``eps_r``
r/s > Transport efficiency (B = eps^b)                        ``brugg_r = ln(B) / ln(eps)``
r > Surface area per unit volume [m-1] (a)                    ``epsf_r = 1 - eps_r - a Rp / 3`` (our
                                                              ``a = 3 (1 - eps - eps_f) / Rp``)
r > Particle radius [m]                                       ``Rp_r``
r > Maximum concentration [mol.m-3]                           ``cs_max_r``
r > Minimum / Maximum stoichiometry                           SOC window (below)
r > Diffusivity [m2.s-1] (number) and activation energy       ``Ds_r`` x Arrhenius factor; a
                                                              function of theta: error (constant)
r > Reaction rate constant [mol.m-2.s-1] (K) and act. en.     ``k_r = K / (cs_max sqrt(c0))`` x
                                                              Arrhenius factor (below)
r > Conductivity [S.m-1] (effective, BPX's definition)        ``sigma_r``, ``brugg_solid_r = 0`` so
                                                              ``sigma_eff = sigma`` (as PyBaMM)
r > OCP [V] (number/function of x/table)                      ``U_r(theta, T)``; + (T - T_ref) dU/dT
                                                              if T != T_ref
r > Entropic change coefficient [V.K-1]                       that term; unused at T = T_ref (the
                                                              model is isothermal)
r > OCP (lithiation) / (delithiation), hysteresis decay       not used (no hysteresis model; the
                                                              OCP [V] branch is used)
r > Particle (blended electrode)                              error (one material per electrode)
User-defined > Faraday constant, Ideal gas constant           ``F``, ``R`` (written by to_bpx);
                                                              else CODATA values (as PyBaMM)
other User-defined fields, Validation                         not used
============================================================  =====================================

Conventions, with how they were fixed:

* **Reaction rate.** BPX's normalised rate constant ``K`` defines the exchange-current
  density ``i0 = F K sqrt((c/c0) (cs/cs_max) (1 - cs/cs_max))`` with Butler-Volmer
  ``j = 2 i0 sinh(F eta / (2 R T))`` (the definition PyBaMM's reader states and
  implements, ``k = K F / (cs_max sqrt(c0))`` in ``j0 = k sqrt(c cs (cs_max - cs))``;
  ``c0`` is the initial electrolyte concentration of BPX's State, BPX issue 133).
  Ours is ``i0 = F k sqrt(c) sqrt(cs_max - cs) sqrt(cs)`` with the same Butler-Volmer
  form (our model solves ``eta = 2RT/F asinh(j / (2 i0'))``), so
  ``k = K / (cs_max sqrt(c0))``; the test checks ``i0`` both ways on numbers.
* **Electrode conductivity.** BPX gives the *effective* conductivity of the porous
  electrode ("Effective electronic conductivity of the porous electrode matrix"),
  PyBaMM's reader sets its Bruggeman coefficient (electrode) to 0; we do the same
  (``brugg_solid = 0``, ``sigma_eff = sigma``); :func:`to_bpx` writes ``sigma_eff``.
* **SOC window.** BPX: SOC 100 % has the negative electrode at its maximum and the
  positive at its minimum stoichiometry, SOC 0 % the reverse. Our charged state is
  ``cs0_n = theta_n,max cs_max_n``, ``cs0_p = theta_p,min cs_max_p``; our SOC 0 % is
  the state of the same lithium inventory at ``ocv_min``, so ``ocv_min`` is set to the
  OCV at ``theta_n,min`` on that inventory: :attr:`P2DParameters.theta_min` is then the
  file's minimum negative stoichiometry (tested). The positive stoichiometry there is
  the inventory-consistent one, which differs from the file's maximum positive
  stoichiometry when the file's two windows do not hold the same charge
  (:func:`window_mismatch` gives the difference; the test cell: 2.6e-6, 6.5 uV).
* **Functions.** BPX functions are Python-syntax expressions in ``x``; our grammar
  (:mod:`lionmpc.params.expressions`) reads them as they are (``x`` is the first
  variable). BPX tables are read into :class:`~lionmpc.params.tables.Table1D` (cubic
  B-spline; PyBaMM interpolates BPX tables linearly, a difference of the order of the
  table's second differences).

Export (:func:`to_bpx`, :func:`save_bpx`; :mod:`lionmpc.params.bpx_export` says how
functions are written): the inverse mapping, with the thermodynamic factor and F and R
in ``User-defined`` (read back here), so paper set -> BPX -> set gives the same voltage
curve (2 uV, from the tabulated U_n; exact otherwise).
"""

from __future__ import annotations

import copy
import json
import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.params import expressions as ex
from lionmpc.params.bpx_export import (
    BPX_FUNCTIONS,
    BPX_VERSION,
    DEFAULT_ELECTROLYTE_CONCENTRATION,
    FARADAY,
    GAS_CONSTANT,
    TABLE_TOLERANCE_REL,
    TABLE_TOLERANCE_V,
    UD_F,
    UD_R,
    UD_TDF,
    _bpx_module,
    dumps_bpx,
    save_bpx,
    to_bpx,
)
from lionmpc.params.functions import P2DFunctions
from lionmpc.params.io import ParameterFileError, ParameterSet
from lionmpc.params.tables import Table1D

_P = "Parameterisation"
_SECTIONS = {"n": "Negative electrode", "p": "Positive electrode", "s": "Separator"}


def _path(*parts: str) -> str:
    return " > ".join(parts)


_TYPE_TOKENS = {"float", "int", "str", "bool", "InterpolatedTable", "Function", "list[float]",
                "ElectrodeSingle", "ElectrodeBlended", "ElectrodeSingleSPM",
                "ElectrodeBlendedSPM"}
#: bpx validates the Header and the Parameterisation separately: their errors' locations
#: start inside them
_PARENT = {**{k: "Header" for k in ("BPX", "Title", "Description", "References", "Model")},
           **{k: _P for k in ("Cell", "Electrolyte", "Negative electrode",
                              "Positive electrode", "Separator", "User-defined")}}


def _validation_message(err: Any) -> str:
    """One line from a pydantic ``ValidationError``: the most specific error (the longest
    location: of a union's members, the one that got furthest) with its field path."""
    errs = err.errors()
    if not errs:
        return f"BPX file: {str(err).splitlines()[0]}"
    e = max(errs, key=lambda x: len(x.get("loc", ())))
    loc = [str(x) for x in e.get("loc", ())
           if not (str(x) in _TYPE_TOKENS or str(x).startswith(
               ("function-", "json-or-python", "union[", "tagged-union[")))]
    msg = str(e.get("msg", "invalid")).replace("\n", " ")
    if not loc and "model type" in msg:
        loc = ["Header", "Model"]
    if loc and loc[0] in _PARENT:
        loc.insert(0, _PARENT[loc[0]])
    more = f" (and {len(errs) - 1} more error(s))" if len(errs) > 1 else ""
    return f"BPX {_path(*loc) if loc else 'file'}: {msg}{more}"


def _parse_errors() -> tuple[type[BaseException], ...]:
    try:
        import pyparsing
    except ImportError:  # pragma: no cover - bpx depends on pyparsing
        return ()
    return (pyparsing.ParseBaseException,)


def _unparsable_field(bpx: Any, doc: Mapping[str, Any]) -> str:
    """The first string field of the Parameterisation that bpx's parser rejects."""
    parser = bpx.ExpressionParser()

    def walk(obj: Any, path: tuple[str, ...]) -> str | None:
        if isinstance(obj, Mapping):
            for k, v in obj.items():
                found = walk(v, (*path, str(k)))
                if found:
                    return found
        elif isinstance(obj, str) and path[-1] != "description":
            try:
                parser.parse_string(obj)
            except Exception:  # any parser failure marks the field
                return _path(*path)
        return None

    return walk(doc.get(_P, {}), (_P,)) or "file"


def _evaluation_field(doc: Mapping[str, Any], err: Exception) -> str:
    """The field an exception of bpx's own validation comes from: bpx evaluates both
    electrodes' ``OCP [V]`` (at the stoichiometry limits) in its validator."""
    name = getattr(err, "name", None)
    try:
        par = doc[_P]
        hits = [_path(_P, sec, "OCP [V]") for sec in ("Negative electrode", "Positive electrode")
                if isinstance(par[sec].get("OCP [V]"), str) and (
                    name is None or name in par[sec]["OCP [V]"])]
    except (KeyError, TypeError, AttributeError):
        hits = []
    return " / ".join(hits) if hits else "file"


def parse_bpx(doc: Mapping[str, Any], where: str | None = "<BPX>") -> ParameterSet:
    """The P2D :class:`ParameterSet` of a parsed BPX JSON object (``where`` names it in
    errors; ``None``: no prefix)."""
    bpx = _bpx_module()
    from pydantic import ValidationError

    pre = f"{where}: " if where else ""
    if not isinstance(doc, Mapping):
        raise ParameterFileError(f"{pre}a BPX file must hold a JSON object")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model = bpx.parse_bpx_obj(copy.deepcopy(dict(doc)))
    except ValidationError as err:
        raise ParameterFileError(f"{pre}{_validation_message(err)}") from None
    except _parse_errors() as err:
        # bpx's expression parser lets a pyparsing syntax error through its validator
        raise ParameterFileError(f"{pre}BPX {_unparsable_field(bpx, doc)}: the expression "
                                 f"does not parse: {str(err).splitlines()[0]}") from None
    except (ValueError, TypeError, ArithmeticError, NameError, AttributeError, KeyError,
            RecursionError) as err:
        # bpx evaluates the OCPs in its own validator: an expression it cannot
        # evaluate (an unknown function, an overflow) arrives here
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ParameterFileError(f"{pre}BPX {_evaluation_field(doc, err)}: rejected by "
                                 f"the bpx package: {type(err).__name__}: {msg}") from None
    try:
        pset = _from_model(model)
    except ParameterFileError as err:
        raise ParameterFileError(f"{pre}{err}") from None
    except (ValueError, TypeError, ArithmeticError) as err:  # a safety net: one line
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ParameterFileError(f"{pre}BPX file gives no valid P2D cell: {msg}") from None
    # bpx's own warnings (e.g. the OCV at the stoichiometry limits beyond a cut-off, a
    # legacy v0.x file converted) are passed on once the file is known to be usable,
    # naming the file; a file that fails gives its one-line error alone
    for w in caught:
        if not issubclass(w.category, DeprecationWarning):
            warnings.warn(f"{pre}bpx: {w.message}", UserWarning, stacklevel=3)
    return pset


def from_bpx(source: str | Path | Mapping[str, Any]) -> ParameterSet:
    """A BPX file (path) or parsed BPX object as a P2D :class:`ParameterSet`.

    The file is validated by ``bpx.parse_bpx_obj``; the mapping is the module
    docstring's table. ``ParameterFileError`` (one line, naming the field) otherwise,
    also for a file that is not BPX (no ``Header.BPX``).
    """
    if isinstance(source, Mapping):
        return parse_bpx(source)
    from lionmpc.params.io import _no_duplicates, _reject_constant

    where = str(source)
    try:
        text = Path(source).read_text(encoding="utf-8")
        doc = json.loads(text, object_pairs_hook=_no_duplicates,
                         parse_constant=_reject_constant)
    except OSError as err:
        raise ParameterFileError(f"{where}: cannot read ({err.strerror or err})") from None
    except UnicodeDecodeError as err:
        raise ParameterFileError(f"{where}: not UTF-8 text ({err.reason})") from None
    except json.JSONDecodeError as err:
        raise ParameterFileError(f"{where}: not valid JSON: {err.msg} at line {err.lineno}"
                                 f" column {err.colno}") from None
    except ParameterFileError as err:
        raise ParameterFileError(f"{where}: {err}") from None
    if not (isinstance(doc, dict) and isinstance(doc.get("Header"), dict)
            and "BPX" in doc["Header"]):
        raise ParameterFileError(f"{where}: not a BPX file (no Header.BPX)")
    return parse_bpx(doc, where)


# ----- BPX -> lionmpc ------------------------------------------------------------------
def _arrhenius(Ea: Any, R: float, T: float, T_ref: float, path: str) -> float:
    """``exp(Ea/R (1/T_ref - 1/T))``; 1 without an activation energy or at T = T_ref."""
    if Ea is None or T_ref == T:
        return 1.0
    Ea = _number(path, Ea)
    try:
        return math.exp(Ea / R * (1.0 / T_ref - 1.0 / T))
    except OverflowError:
        raise ParameterFileError(f"BPX {path}: the Arrhenius factor at T = {T:g} K "
                                 "overflows") from None


def _number(path: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ParameterFileError(f"BPX {path}: must be a finite number, got {v!r}")
    return float(v)


def _function(path: str, spec: Any, name: str, factor: float = 1.0) -> Any:
    """A :class:`P2DFunctions` member ``name`` from a BPX number/expression/table."""
    from lionmpc.params.functions import FUNCTION_VARIABLES

    variables = FUNCTION_VARIABLES[name]
    try:
        if isinstance(spec, bool):
            raise ParameterFileError(f"BPX {path}: must be a number, expression or table")
        if isinstance(spec, int | float):
            v = _number(path, spec) * factor
            return ex.Expression(repr(float(v)), variables)
        if isinstance(spec, str):
            text = str(spec).strip()
            if factor != 1.0:
                text = f"{factor!r} * ({text})"
            return ex.Expression(text, variables)
        x = list(getattr(spec, "x", None) or spec["x"])
        y = list(getattr(spec, "y", None) or spec["y"])
        order = np.argsort(np.asarray(x, dtype=float), kind="stable")
        xs = [float(x[i]) for i in order]
        ys = [float(y[i]) * factor for i in order]
        return Table1D(tuple(xs), tuple(ys), variables)
    except ParameterFileError:
        raise
    except (ValueError, TypeError, KeyError) as err:
        raise ParameterFileError(f"BPX {path}: {err}") from None


def _ocp(path: str, ocp: Any, dudt: Any, dT: float) -> Any:
    """``U_ref(theta) + dT dU/dT(theta)`` (the entropic term only if ``dT != 0``)."""
    u = _function(path, ocp, "U_n")
    if dudt is None or dT == 0.0:
        return u
    d = _function(path.replace("OCP [V]", "Entropic change coefficient [V.K-1]"), dudt, "U_n")
    if isinstance(u, ex.Expression) and isinstance(d, ex.Expression):
        return ex.Expression(f"({u.text}) + {dT!r} * ({d.text})", ("theta", "T"))
    x = np.asarray(u.x if isinstance(u, Table1D) else d.x)
    y = np.asarray(u(x, 0.0)) + dT * np.asarray(d(x, 0.0))
    return Table1D(tuple(x), tuple(y), ("theta", "T"))


def _from_model(model: Any) -> ParameterSet:
    from bpx.schema import ElectrodeBlended, ElectrodeBlendedSPM

    from lionmpc.models.p2d.parameters import PARAMETER_RANGES, P2DParameters

    par = model.parameterisation
    header = model.header
    missing = [s for s, a in (("Cell", "cell"), ("Electrolyte", "electrolyte"),
                              ("Negative electrode", "negative_electrode"),
                              ("Positive electrode", "positive_electrode"),
                              ("Separator", "separator"))
               if getattr(par, a, None) is None]
    if missing:
        raise ParameterFileError(
            f"BPX {_P}: the P2D model needs the sections Cell, Electrolyte, Negative "
            f"electrode, Positive electrode and Separator; missing {', '.join(missing)} "
            f"(Header Model {header.model!r})")
    el = {"n": par.negative_electrode, "p": par.positive_electrode}
    for r, e in el.items():
        if isinstance(e, ElectrodeBlended | ElectrodeBlendedSPM):
            raise ParameterFileError(f"BPX {_path(_P, _SECTIONS[r], 'Particle')}: blended "
                                     "electrodes are not supported (one active material "
                                     "per electrode)")
        if not hasattr(e, "conductivity") or not hasattr(e, "porosity"):
            raise ParameterFileError(f"BPX {_path(_P, _SECTIONS[r])}: an SPM electrode (no "
                                     "Conductivity, Porosity, Transport efficiency); the P2D "
                                     "model needs a DFN parameterisation")
    state = model.state
    ic = state.initial_conditions if state is not None else None
    te = state.thermal_environment if state is not None else None
    if state is not None and state.degradation is not None:
        raise ParameterFileError("BPX State > Degradation: LLI/LAM are not modelled by "
                                 "lionmpc (remove the section or apply it to the parameters)")
    if ic is not None and (ic.initial_hysteresis_state_negative is not None
                           or ic.initial_hysteresis_state_positive is not None):
        raise ParameterFileError("BPX State > Initial conditions > Initial hysteresis "
                                 "state: the lionmpc P2D model has no OCP hysteresis")
    ud = par.user_defined
    extra = dict(ud.model_extra or {}) if ud is not None else {}
    cell = par.cell
    T_ref_given = cell.reference_temperature
    T = None
    for val in ((te.ambient_temperature if te else None),
                (ic.initial_temperature if ic else None), T_ref_given):
        if val is not None:
            T = _number("State > Thermal environment > Ambient temperature [K]", val)
            break
    if T is None:
        raise ParameterFileError("BPX State > Thermal environment > Ambient temperature "
                                 "[K]: no temperature given (nor an initial or reference "
                                 "temperature)")
    T_ref = (_number(_path(_P, "Cell", "Reference temperature [K]"), T_ref_given)
             if T_ref_given is not None else T)
    lo_T, hi_T = PARAMETER_RANGES["T"][:2]
    if not lo_T <= T <= hi_T:
        raise ParameterFileError(f"BPX State > Thermal environment > Ambient temperature "
                                 f"[K]: gives T = {T:g} K, outside the range [{lo_T:g}, "
                                 f"{hi_T:g}] of the lionmpc P2D model")
    if not T_ref > 0:
        raise ParameterFileError(f"BPX {_path(_P, 'Cell', 'Reference temperature [K]')}: "
                                 f"must be > 0 K, got {T_ref:g}")
    c0 = ic.initial_electrolyte_concentration if ic is not None else None
    if c0 is None:
        c0 = DEFAULT_ELECTROLYTE_CONCENTRATION
        warnings.warn("BPX State > Initial conditions > Initial electrolyte concentration "
                      f"[mol.m-3] not given: using {c0:g} mol.m-3 (the BPX reference)",
                      UserWarning, stacklevel=3)
    c0 = _number("State > Initial conditions > Initial electrolyte concentration [mol.m-3]",
                 c0)
    F = _number(_path(_P, "User-defined", UD_F), extra.get(UD_F, FARADAY))
    R = _number(_path(_P, "User-defined", UD_R), extra.get(UD_R, GAS_CONSTANT))

    nums: dict[str, Any] = {"F": F, "R": R, "T": T, "c0": c0}
    src: dict[str, str] = {"F": _path(_P, "User-defined", UD_F),
                           "R": _path(_P, "User-defined", UD_R),
                           "T": "State > Thermal environment > Ambient temperature [K]",
                           "c0": "State > Initial conditions > Initial electrolyte "
                                 "concentration [mol.m-3]"}
    cp = _path(_P, "Cell")
    for f, attr, name in (("electrode_area", "electrode_area", "Electrode area [m2]"),
                          ("v_min", "lower_voltage_cutoff", "Lower voltage cut-off [V]"),
                          ("v_max", "upper_voltage_cutoff", "Upper voltage cut-off [V]"),
                          ("nominal_capacity", "nominal_cell_capacity",
                           "Nominal cell capacity [A.h]")):
        nums[f] = _number(_path(cp, name), getattr(cell, attr))
        src[f] = _path(cp, name)
    nums["n_electrode_pairs"] = int(cell.number_of_electrodes)
    src["n_electrode_pairs"] = _path(cp, "Number of electrode pairs connected in parallel "
                                         "to make a cell")
    elec = par.electrolyte
    ep = _path(_P, "Electrolyte")
    nums["t_plus"] = _number(_path(ep, "Cation transference number"),
                             elec.cation_transference_number)
    src["t_plus"] = _path(ep, "Cation transference number")
    window: dict[str, tuple[float, float]] = {}
    for r in ("p", "s", "n"):
        sec = par.separator if r == "s" else el[r]
        sp = _path(_P, _SECTIONS[r])
        nums[f"l_{r}"] = _number(_path(sp, "Thickness [m]"), sec.thickness)
        src[f"l_{r}"] = _path(sp, "Thickness [m]")
        eps = _number(_path(sp, "Porosity"), sec.porosity)
        B = _number(_path(sp, "Transport efficiency"), sec.transport_efficiency)
        if not (0 < eps < 1):
            raise ParameterFileError(f"BPX {_path(sp, 'Porosity')}: must be in (0, 1), "
                                     f"got {eps!r}")
        if not (0 < B < 1):
            raise ParameterFileError(f"BPX {_path(sp, 'Transport efficiency')}: must be in "
                                     f"(0, 1), got {B!r}")
        nums[f"eps_{r}"] = eps
        src[f"eps_{r}"] = _path(sp, "Porosity")
        nums[f"brugg_{r}"] = math.log(B) / math.log(eps)
        src[f"brugg_{r}"] = _path(sp, "Transport efficiency") + " (b = ln(B)/ln(eps))"
        if r == "s":
            continue
        e = el[r]
        Rp = _number(_path(sp, "Particle radius [m]"), e.particle_radius)
        a = _number(_path(sp, "Surface area per unit volume [m-1]"),
                    e.surface_area_per_unit_volume)
        nums[f"Rp_{r}"] = Rp
        src[f"Rp_{r}"] = _path(sp, "Particle radius [m]")
        nums[f"epsf_{r}"] = 1.0 - eps - a * Rp / 3.0
        src[f"epsf_{r}"] = (_path(sp, "Surface area per unit volume [m-1]")
                            + " (eps_f = 1 - eps - a Rp / 3)")
        if nums[f"epsf_{r}"] < 0.0:
            raise ParameterFileError(
                f"BPX {_path(sp, 'Surface area per unit volume [m-1]')}: a Rp / 3 = "
                f"{a * Rp / 3.0:.6g} (active volume fraction) exceeds 1 - porosity = "
                f"{1.0 - eps:.6g}")
        csmax = _number(_path(sp, "Maximum concentration [mol.m-3]"), e.maximum_concentration)
        nums[f"cs_max_{r}"] = csmax
        src[f"cs_max_{r}"] = _path(sp, "Maximum concentration [mol.m-3]")
        lo = _number(_path(sp, "Minimum stoichiometry"), e.minimum_stoichiometry)
        hi = _number(_path(sp, "Maximum stoichiometry"), e.maximum_stoichiometry)
        if not 0.0 < lo < hi < 1.0:
            raise ParameterFileError(f"BPX {_path(sp, 'Minimum stoichiometry')}: need 0 < "
                                     f"minimum < maximum stoichiometry < 1, got {lo!r}, {hi!r}")
        window[r] = (lo, hi)
        if not isinstance(e.diffusivity, int | float) or isinstance(e.diffusivity, bool):
            raise ParameterFileError(
                f"BPX {_path(sp, 'Diffusivity [m2.s-1]')}: a stoichiometry-dependent particle "
                "diffusivity is not supported by the lionmpc P2D model (give a number)")
        fD = _arrhenius(e.diffusivity_activation_energy, R, T, T_ref,
                        _path(sp, "Diffusivity activation energy [J.mol-1]"))
        nums[f"Ds_{r}"] = _number(_path(sp, "Diffusivity [m2.s-1]"), e.diffusivity) * fD
        src[f"Ds_{r}"] = _path(sp, "Diffusivity [m2.s-1]")
        fk = _arrhenius(e.reaction_rate_constant_activation_energy, R, T, T_ref,
                        _path(sp, "Reaction rate constant activation energy [J.mol-1]"))
        K = _number(_path(sp, "Reaction rate constant [mol.m-2.s-1]"),
                    e.reaction_rate_constant)
        nums[f"k_{r}"] = K / (csmax * math.sqrt(c0)) * fk
        src[f"k_{r}"] = _path(sp, "Reaction rate constant [mol.m-2.s-1]")
        nums[f"sigma_{r}"] = _number(_path(sp, "Conductivity [S.m-1]"), e.conductivity)
        src[f"sigma_{r}"] = _path(sp, "Conductivity [S.m-1]")
        nums[f"brugg_solid_{r}"] = 0.0
        src[f"brugg_solid_{r}"] = _path(sp, "Conductivity [S.m-1]")
    nums["cs0_n"] = window["n"][1] * nums["cs_max_n"]
    nums["cs0_p"] = window["p"][0] * nums["cs_max_p"]
    src["cs0_n"] = _path(_P, _SECTIONS["n"], "Maximum stoichiometry")
    src["cs0_p"] = _path(_P, _SECTIONS["p"], "Minimum stoichiometry")
    nums["ocv_min"] = 3.0  # placeholder, replaced from the window below
    src["ocv_min"] = _path(_P, _SECTIONS["n"], "Minimum stoichiometry")
    for f, v in nums.items():
        lo_, hi_, lo_open, hi_open, unit = PARAMETER_RANGES[f]
        bad = (not lo_ <= v <= hi_ or (lo_open and v == lo_) or (hi_open and v == hi_))
        if bad:
            br = ("(" if lo_open else "[") + f"{lo_:g}, {hi_:g}" + (")" if hi_open else "]")
            raise ParameterFileError(f"BPX {src[f]}: gives {f} = {v:.6g} {unit}, outside "
                                     f"the range {br} of the lionmpc P2D model")

    dT = T - T_ref
    en, ep_ = el["n"], el["p"]
    fDe = _arrhenius(elec.diffusivity_activation_energy, R, T, T_ref,
                     _path(ep, "Diffusivity activation energy [J.mol-1]"))
    fke = _arrhenius(elec.conductivity_activation_energy, R, T, T_ref,
                     _path(ep, "Conductivity activation energy [J.mol-1]"))
    tdf_spec = extra.get(UD_TDF)
    tdf = (_function(_path(_P, "User-defined", UD_TDF), _plain(tdf_spec), "tdf")
           if tdf_spec is not None else ex.Expression(repr(1.0 - nums["t_plus"]), ("c", "T")))
    funs = P2DFunctions(
        U_p=_relabel(_ocp(_path(_P, _SECTIONS["p"], "OCP [V]"), _plain(ep_.ocp),
                          _plain(ep_.dudt), dT), ("theta", "T")),
        U_n=_relabel(_ocp(_path(_P, _SECTIONS["n"], "OCP [V]"), _plain(en.ocp),
                          _plain(en.dudt), dT), ("theta", "T")),
        D_e=_function(_path(ep, "Diffusivity [m2.s-1]"), _plain(elec.diffusivity), "D_e", fDe),
        kappa_e=_function(_path(ep, "Conductivity [S.m-1]"), _plain(elec.conductivity),
                          "kappa_e", fke),
        tdf=tdf,
    )
    try:
        p = P2DParameters(**nums, functions=funs)
        th_n_min = window["n"][0]
        th_p = p.theta_p_of_theta_n(th_n_min)
        if not 0.0 < th_p < 1.0:
            raise ParameterFileError(
                f"BPX {_path(_P, _SECTIONS['n'], 'Minimum stoichiometry')}: on the lithium "
                f"inventory of the SOC 100 % state the positive stoichiometry at SOC 0 % "
                f"would be {th_p:.6g}, outside (0, 1)")
        ocv = float(p.U_p(th_p) - p.U_n(th_n_min))
        lo_, hi_ = PARAMETER_RANGES["ocv_min"][:2]
        if not (math.isfinite(ocv) and lo_ <= ocv <= hi_):
            raise ParameterFileError(
                f"BPX {_path(_P, _SECTIONS['n'], 'Minimum stoichiometry')}: the OCV at SOC "
                f"0 % is {ocv:.6g} V, outside [{lo_:g}, {hi_:g}] V")
        p = p.replace(ocv_min=ocv)
    except ParameterFileError:
        raise
    except (ValueError, TypeError) as err:
        raise ParameterFileError(f"BPX file gives an invalid P2D cell: {err}") from None
    from lionmpc.params.io import check_p2d_functions
    from lionmpc.params.schema import P2D_FUNCTIONS, key

    try:
        check_p2d_functions(p)
    except ValueError as err:
        msg = str(err)
        bpx_names = {"U_p": _path(_P, _SECTIONS["p"], "OCP [V]"),
                     "U_n": _path(_P, _SECTIONS["n"], "OCP [V]"),
                     "D_e": _path(ep, "Diffusivity [m2.s-1]"),
                     "kappa_e": _path(ep, "Conductivity [S.m-1]"),
                     "tdf": _path(_P, "User-defined", UD_TDF)}
        for f, (name, unit) in P2D_FUNCTIONS.items():
            msg = msg.replace(repr(key(name, unit)), bpx_names[f])
        raise ParameterFileError(f"BPX {msg}") from None
    return ParameterSet(kind="P2D", params=p, title=header.title or "",
                        description=header.description or "",
                        references=header.references or "")


def _plain(spec: Any) -> Any:
    """A bpx ``Function`` as ``str``, an ``InterpolatedTable`` as a dict, else as is."""
    if spec is None or isinstance(spec, bool | int | float):
        return spec
    if isinstance(spec, str):
        return str(spec)
    if hasattr(spec, "x") and hasattr(spec, "y"):
        return {"x": list(spec.x), "y": list(spec.y)}
    return spec


def _relabel(fun: Any, variables: tuple[str, ...]) -> Any:
    if tuple(fun.variables) == variables:
        return fun
    if isinstance(fun, ex.Expression):
        return ex.Expression(fun.text, variables)
    return Table1D(fun.x, fun.y, variables)


def window_mismatch(pset_or_params: Any, doc: Mapping[str, Any]) -> dict[str, float]:
    """How far the file's positive window end is from the inventory-consistent one.

    Returns ``theta_p_file`` (the file's maximum positive stoichiometry),
    ``theta_p_model`` (ours at SOC 0 %), their difference and the OCV difference [V].
    """
    p = getattr(pset_or_params, "params", pset_or_params)
    th_file = float(doc[_P]["Positive electrode"]["Maximum stoichiometry"])
    th_model = p.theta_p_of_theta_n(p.theta_min)
    return {"theta_p_file": th_file, "theta_p_model": th_model,
            "difference": th_model - th_file,
            "ocv_difference_V": float(p.U_p(th_model) - p.U_p(th_file))}


__all__ = [
    "BPX_FUNCTIONS",
    "BPX_VERSION",
    "DEFAULT_ELECTROLYTE_CONCENTRATION",
    "FARADAY",
    "GAS_CONSTANT",
    "TABLE_TOLERANCE_REL",
    "TABLE_TOLERANCE_V",
    "dumps_bpx",
    "from_bpx",
    "parse_bpx",
    "save_bpx",
    "to_bpx",
    "window_mismatch",
]
