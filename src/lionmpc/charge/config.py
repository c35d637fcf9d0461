"""The settings of ``lionmpc charge``: one table of options, a frozen dataclass, TOML.

Every option is one row of :data:`OPTIONS`: its config-file section and key, its
command-line flag, type, default, unit, allowed values and help text. The command-line
parser, the config-file reader, the resolved ``config.toml`` a run writes and the
reference in the docs (:func:`reference_markdown`) are all generated from that table,
so they cannot drift apart.

Decisions:

* **The cell and the plant.** ``cell.params`` is the cell the controller is designed
  for (its model); ``cell.plant`` is the cell being charged: ``"same"`` (the default: no
  model-plant mismatch), another parameter set (a file or a shipped name; the paper's
  Table AIV study is ``params = "paper-controller"``, ``plant = "paper"``), each with
  optional perturbations ``cell.plant_mismatch = "Ds_p=+20%,k_p=-10%"`` (relative, in %)
  or ``"T=308.15"`` (absolute), applied to the plant's numbers; or PyBaMM's DFN as an
  independent plant: ``"pybamm"`` (the DFN of the same cell, mismatch allowed) or
  ``"pybamm:Chen2020"`` (PyBaMM's own parameter set).
* **Objectives.** ``"soc"``: track ``soc_target`` (the paper's Formulations IV/V);
  ``"voltage"``: track ``voltage_target`` [V] or the piecewise-linear profile of
  ``voltage_profile`` (CSV ``time [s], voltage [V]``; Formulation VI style);
  ``"min-time"``: track the current limit ``i_max`` (the largest current the
  constraints allow at each sample, i.e. greedy minimum-time charging).
* **Stops.** ``soc`` and ``min-time`` charges stop when the plant SOC reaches
  ``run.soc_stop`` (default: ``soc_target - 0.5`` for ``soc``, as the paper's 99.5 %
  for a 100 % target; ``soc_target`` for ``min-time``), or at ``run.t_max``; a
  ``voltage`` run lasts ``t_max``.
* **Defaults from the cell.** The voltage window is the plant cell's cut-offs
  (``v_min``, ``v_max`` of its parameter set) and the current limit is 3C of the
  controller's cell (62.5 A/m^2 for the paper's cell; the paper's 63 A/m^2 is given
  explicitly in ``examples/charge-paper-cell.toml``). The plating margin ``eta_min``
  and the surface-stoichiometry and electrolyte limits are off unless given.
* **Start.** A rested cell at ``start.soc0`` (default 0 %), or the end state of an
  earlier run folder (``start.from_run``), which must be of the same plant cell and
  discretization (checked).
* **Feedback.** ``"state"``: the plant state mapped onto the controller's cell (same
  through-plane points); ``"ekf"``: an extended Kalman filter, ``"mhe"``: a moving
  horizon estimator (10 samples), each on the controller's model from the measured
  voltage, with noise ``feedback.noise_v`` [V] (std) added to the measurement, starting
  from ``feedback.soc_guess`` (default: the true start SOC), set up as in the
  estimation study (:func:`lionmpc.studies.estimation.estimators.make_estimator`:
  initial covariance along the SOC direction, 30 points std). With output feedback the
  controller backs its output bounds off by the estimate's covariance. ``feedback.bias``
  removes the model-plant bias of the estimate: ``"parameters"`` (joint estimation of
  the controller cell's ``Ds_p`` and ``k_p``; the default with ``ekf``/``mhe``),
  ``"disturbance"`` (a voltage bias) or ``"none"`` (opt-in; 2.3 SOC points off after
  10 min in the estimation study's 63 A/m2 charge, target 2),
  :mod:`lionmpc.estimation.augment`. ``feedback.noise_v`` is also the estimator's
  voltage noise (``R_v = max(noise_v, 1 mV)^2``).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

OBJECTIVES = ("soc", "voltage", "min-time")
FEEDBACKS = ("state", "ekf", "mhe")
#: bias removal of an output-feedback estimator (``lionmpc.estimation.augment.BIAS_KINDS``)
BIASES = ("none", "parameters", "disturbance")
TRANSCRIPTIONS = ("collocation", "shooting", "sqp")
SOLVERS = ("ipopt", "sqpmethod")


@dataclass(frozen=True)
class Option:
    """One setting of ``lionmpc charge``.

    Attributes:
        section, key: where it sits in the config file (``[section] key = ...``); the
            key is also the :class:`ChargeConfig` field.
        kind: ``float``, ``int``, ``str`` or ``bool``.
        default: the value when neither the file nor the command line gives one
            (``None``: derived, see the help text, or off).
        help: one line for ``--help`` and the docs.
        unit: unit of the value ("" for none).
        choices: the allowed values of a ``str`` option (empty: free text).
        lo, hi: allowed range of a number (inclusive).
    """

    section: str
    key: str
    kind: type
    default: Any
    help: str
    unit: str = ""
    choices: tuple[str, ...] = ()
    lo: float = -math.inf
    hi: float = math.inf

    @property
    def flag(self) -> str:
        """The command-line flag, e.g. ``--soc-target``."""
        return "--" + self.key.replace("_", "-")

    @property
    def where(self) -> str:
        """``--flag / section.key``, for error messages."""
        return f"{self.flag} ({self.section}.{self.key})"


#: Every option of ``lionmpc charge`` (order: the config file's).
OPTIONS: tuple[Option, ...] = (
    Option("cell", "params", str, "paper",
           "the controller's cell: a parameter file (lionmpc JSON or BPX) or a shipped set"),
    Option("cell", "plant", str, "same",
           "the charged cell: 'same' as --params, another parameter file / shipped set, "
           "'pybamm' (PyBaMM's DFN of the --params cell) or 'pybamm:NAME' (PyBaMM's DFN "
           "of its set NAME, e.g. pybamm:Chen2020; needs lionmpc[pybamm])"),
    Option("cell", "plant_mismatch", str, "",
           "perturb the plant's numbers: 'Ds_p=+20%,k_p=-10%' (relative) or 'T=308.15'"),
    Option("cell", "n_points", int, 3,
           "interior collocation points per region (plant and controller)", lo=1, hi=12),
    Option("cell", "plant_n_r", int, 10, "radial points per particle of the plant",
           lo=2, hi=40),
    Option("cell", "model_n_r", int, 4, "radial points per particle of the controller's "
           "model", lo=2, hi=40),
    Option("objective", "objective", str, "soc", "what the NMPC tracks: 'soc' (target "
           "SOC), 'voltage' (target or profile), 'min-time' (the current limit)",
           choices=OBJECTIVES),
    Option("objective", "soc_target", float, 100.0, "SOC the charge aims at", "%",
           lo=1.0, hi=100.0),
    Option("objective", "voltage_target", float, None,
           "voltage setpoint of objective 'voltage'", "V", lo=1.0, hi=5.0),
    Option("objective", "voltage_profile", str, "",
           "CSV 'time [s], voltage [V]' (piecewise linear) for objective 'voltage'"),
    Option("constraints", "v_min", float, None, "lower voltage bound (default: the plant "
           "cell's lower cut-off)", "V", lo=1.0, hi=5.0),
    Option("constraints", "v_max", float, None, "upper voltage bound (default: the plant "
           "cell's upper cut-off)", "V", lo=1.0, hi=5.0),
    Option("constraints", "i_max", float, None, "charge current limit (default: 3C of the "
           "controller's cell)", "A/m2", lo=1e-6, hi=1e5),
    Option("constraints", "eta_min", float, None, "plating margin: eta_plating >= eta_min "
           "(off by default; 0 is Formulation V)", "V", lo=-1.0, hi=1.0),
    Option("constraints", "theta_surf_max", float, None, "upper bound on every particle "
           "surface stoichiometry (off by default)", "", lo=0.0, hi=1.0),
    Option("constraints", "c_min", float, None, "lower bound on the electrolyte "
           "concentration (off by default)", "mol/m3", lo=0.0, hi=1e4),
    Option("tuning", "p", int, 4, "prediction horizon (samples)", lo=1, hi=100),
    Option("tuning", "m", int, 1, "control horizon (free moves), <= p", lo=1, hi=100),
    Option("tuning", "dt", float, 30.0, "sampling time", "s", lo=0.1, hi=3600.0),
    Option("tuning", "Q", float, 1.0, "weight of the tracking error", lo=0.0, hi=1e12),
    Option("tuning", "R", float, 0.0, "weight of the input moves", lo=0.0, hi=1e12),
    Option("tuning", "transcription", str, "collocation", "NLP transcription",
           choices=TRANSCRIPTIONS),
    Option("tuning", "solver", str, "ipopt", "NLP solver", choices=SOLVERS),
    Option("tuning", "rti", bool, False, "real-time iterations: one SQP iteration per "
           "sample, feedback delay = one QP (transcription 'sqp' only; measured on the "
           "paper cell: up to 0.9 A/m2 and 0.09 % SOC from the converged plan)"),
    Option("tuning", "jit", bool, False, "compile the SQP's functions with gcc into the "
           "disk cache (transcription 'sqp' only; P2D: the intervals by simplified "
           "Newton; the first run compiles for 40-75 s, then 0.15-0.23x IPOPT's step "
           "instead of 0.6-0.75x)"),
    Option("start", "soc0", float, None, "SOC of the rested cell at the start "
           "(default 0 %; not with --from-run)", "%", lo=0.0, hi=100.0),
    Option("start", "from_run", str, "", "start from the end state of this earlier "
           "'lionmpc charge' run folder"),
    Option("feedback", "feedback", str, "state", "'state' (full state feedback), 'ekf' "
           "(extended Kalman filter on the measured voltage) or 'mhe' (moving horizon "
           "estimator, 10 samples, on the measured voltage)", choices=FEEDBACKS),
    Option("feedback", "noise_v", float, 0.0, "measurement noise on the voltage (std), "
           "added to the plant's measured voltage AND the estimator's voltage noise: its "
           "R_v = noise_v^2, with a 1 mV floor (R_v = (1 mV)^2 when noise_v < 1 mV, e.g. "
           "the noise-free default)", "V", lo=0.0, hi=0.1),
    Option("feedback", "soc_guess", float, None, "the estimator's initial SOC estimate "
           "(default: the true start SOC)", "%", lo=0.0, hi=100.0),
    Option("feedback", "bias", str, None, "bias removal of the output-feedback estimator: "
           "'parameters' (joint estimation of Ds_p and k_p; the default with --feedback ekf "
           "or mhe), 'disturbance' (a voltage bias state) or 'none' (opt-in: measured in "
           "the estimation study's 63 A/m2 charge, 2.3 SOC points off from 10 min on and "
           "1.0-1.3 at the end, t95 6.6-7.4 % late, against 0.6-0.7 / 0.07-0.10 and "
           "0.8-1.3 % with 'parameters'); 'none' with --feedback state",
           choices=BIASES),
    Option("feedback", "seed", int, 0, "seed of the measurement noise", lo=0, hi=2**31 - 1),
    Option("run", "t_max", float, 5400.0, "longest charge", "s", lo=1.0, hi=1e6),
    Option("run", "soc_stop", float, None, "stop once the plant SOC reaches this (default: "
           "soc_target - 0.5 for 'soc', soc_target for 'min-time', none for 'voltage')",
           "%", lo=0.0, hi=100.0),
    Option("run", "substeps", int, 3, "plant output points per sample (bounds checked "
           "there too)", lo=1, hi=100),
)

OPTION_BY_KEY: dict[str, Option] = {o.key: o for o in OPTIONS}
SECTIONS: tuple[str, ...] = tuple(dict.fromkeys(o.section for o in OPTIONS))


def _check_value(opt: Option, value: Any) -> Any:
    """``value`` as the option's type, range and choices checked; ``ValueError`` naming
    the option, the value and what is allowed."""
    if value is None:
        if opt.default is None:
            return None
        raise ValueError(f"{opt.where} must be given a value")
    if opt.kind is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{opt.where} must be true or false, got {value!r}")
        return value
    if opt.kind is str:
        if not isinstance(value, str):
            raise ValueError(f"{opt.where} must be a string, got {value!r}")
        if opt.choices and value not in opt.choices:
            raise ValueError(f"{opt.where} must be one of {', '.join(opt.choices)}; got "
                             f"{value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{opt.where} must be a number, got {value!r}")
    if opt.kind is int:
        if isinstance(value, float):
            if not value.is_integer():
                raise ValueError(f"{opt.where} must be an integer, got {value!r}")
            value = int(value)
    else:
        value = float(value)
    if not (math.isfinite(value) and opt.lo <= value <= opt.hi):
        unit = f" {opt.unit}" if opt.unit else ""
        raise ValueError(f"{opt.where} must be in [{opt.lo:g}, {opt.hi:g}]{unit}, got "
                         f"{value!r}")
    return value


@dataclass(frozen=True)
class ChargeConfig:
    """The settings of one ``lionmpc charge`` run (see :data:`OPTIONS` for each field's
    meaning, unit and range; the module docstring for the decisions)."""

    params: str = "paper"
    plant: str = "same"
    plant_mismatch: str = ""
    n_points: int = 3
    plant_n_r: int = 10
    model_n_r: int = 4
    objective: str = "soc"
    soc_target: float = 100.0
    voltage_target: float | None = None
    voltage_profile: str = ""
    v_min: float | None = None
    v_max: float | None = None
    i_max: float | None = None
    eta_min: float | None = None
    theta_surf_max: float | None = None
    c_min: float | None = None
    p: int = 4
    m: int = 1
    dt: float = 30.0
    Q: float = 1.0
    R: float = 0.0
    transcription: str = "collocation"
    solver: str = "ipopt"
    rti: bool = False
    jit: bool = False
    soc0: float | None = None
    from_run: str = ""
    feedback: str = "state"
    noise_v: float = 0.0
    soc_guess: float | None = None
    bias: str | None = None
    seed: int = 0
    t_max: float = 5400.0
    soc_stop: float | None = None
    substeps: int = 3

    def __post_init__(self) -> None:
        for opt in OPTIONS:
            object.__setattr__(self, opt.key, _check_value(opt, getattr(self, opt.key)))
        o = OPTION_BY_KEY
        if self.m > self.p:
            raise ValueError(f"{o['m'].where} must be <= {o['p'].where} = {self.p}, got "
                             f"{self.m}")
        if self.objective == "voltage":
            if (self.voltage_target is None) == (not self.voltage_profile):
                raise ValueError(f"objective 'voltage' needs exactly one of "
                                 f"{o['voltage_target'].where} and "
                                 f"{o['voltage_profile'].where}")
        elif self.voltage_target is not None or self.voltage_profile:
            raise ValueError(f"{o['voltage_target'].flag} / {o['voltage_profile'].flag} "
                             f"apply to objective 'voltage', not {self.objective!r}")
        for key in ("rti", "jit"):
            if getattr(self, key) and self.transcription != "sqp":
                raise ValueError(f"{o[key].where} needs {o['transcription'].where} = 'sqp', "
                                 f"got {self.transcription!r}")
        if self.from_run and self.soc0 is not None:
            raise ValueError(f"give {o['soc0'].where} or {o['from_run'].where}, not both")
        if self.v_min is not None and self.v_max is not None and not self.v_min < self.v_max:
            raise ValueError(f"{o['v_min'].where} = {self.v_min} must be < "
                             f"{o['v_max'].where} = {self.v_max}")
        if self.feedback == "state" and (self.noise_v > 0 or self.soc_guess is not None
                                         or self.bias not in (None, "none")):
            raise ValueError(f"{o['noise_v'].flag}, {o['soc_guess'].flag} and "
                             f"{o['bias'].flag} apply to "
                             f"{o['feedback'].flag} ekf or mhe (state feedback measures no "
                             "voltage)")
        parse_mismatch(self.plant_mismatch)  # syntax checked before anything runs

    def replace(self, **changes: Any) -> ChargeConfig:
        """A copy with the named options changed (checked again)."""
        unknown = sorted(set(changes) - set(OPTION_BY_KEY))
        if unknown:
            raise KeyError(f"unknown option(s) {', '.join(unknown)}")
        return dataclasses.replace(self, **changes)

    # ----- derived settings --------------------------------------------------------------
    @property
    def estimator_bias(self) -> str:
        """The bias removal in effect: ``bias``, or by default ``"parameters"`` with an
        estimator (``feedback`` ekf/mhe) and ``"none"`` with state feedback."""
        if self.bias is not None:
            return self.bias
        return "none" if self.feedback == "state" else "parameters"

    @property
    def stop_soc(self) -> float | None:
        """The SOC [%] at which the charge stops (see the module docstring)."""
        if self.soc_stop is not None:
            return self.soc_stop
        if self.objective == "soc":
            return max(self.soc_target - 0.5, 0.0)
        if self.objective == "min-time":
            return self.soc_target
        return None


# ----- plant mismatch ----------------------------------------------------------------------
_MISMATCH_ITEM = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*=\s*([+-]?[0-9.eE+-]+)\s*(%?)\s*$")


def parse_mismatch(text: str) -> dict[str, tuple[float, bool]]:
    """``"Ds_p=+20%,k_p=-10%,T=308.15"`` -> ``{name: (number, relative)}``.

    A ``%`` makes the change relative (``+20%``: times 1.2), without it the number is the
    new value. ``ValueError`` naming the item for a malformed one, a repeated name or a
    relative change of -100 % or less. Names are checked against the cell when the
    mismatch is applied (:func:`apply_mismatch`).
    """
    out: dict[str, tuple[float, bool]] = {}
    if not isinstance(text, str):
        raise ValueError(f"--plant-mismatch must be a string, got {text!r}")
    if not text.strip():
        return out
    for i, item in enumerate(text.split(","), start=1):
        match = _MISMATCH_ITEM.match(item)
        if match is None:
            raise ValueError(f"--plant-mismatch: item {i} {item.strip()!r} is not "
                             "'name=+20%' or 'name=value'")
        name, num, pct = match.groups()
        try:
            value = float(num)
        except ValueError:
            raise ValueError(f"--plant-mismatch: item {i} {item.strip()!r}: {num!r} is not "
                             "a number") from None
        if not math.isfinite(value):
            raise ValueError(f"--plant-mismatch: item {i} {item.strip()!r} is not finite")
        if pct and value <= -100.0:
            raise ValueError(f"--plant-mismatch: item {i} {item.strip()!r}: a relative "
                             "change must be > -100 %")
        if name in out:
            raise ValueError(f"--plant-mismatch: {name!r} is given twice")
        out[name] = (value, bool(pct))
    return out


def apply_mismatch(params: Any, text: str) -> Any:
    """The :class:`~lionmpc.models.p2d.P2DParameters` ``params`` with the changes of
    ``text`` (:func:`parse_mismatch`); an unknown name or an out-of-range result is a
    ``ValueError`` naming the option."""
    changes = {}
    for name, (value, relative) in parse_mismatch(text).items():
        if name == "functions" or not hasattr(params, name):
            known = ", ".join(k for k in params.as_dict())
            raise ValueError(f"--plant-mismatch: {name!r} is not a number of the cell; "
                             f"known: {known}")
        base = getattr(params, name)
        if base is None:
            raise ValueError(f"--plant-mismatch: {name!r} is not given for this cell")
        new = base * (1.0 + value / 100.0) if relative else value
        changes[name] = round(new) if isinstance(base, int) and not isinstance(
            base, bool) and float(new).is_integer() else new
    try:
        return params.replace(**changes)
    except (ValueError, TypeError) as err:
        raise ValueError(f"--plant-mismatch: {err}") from None


# ----- files --------------------------------------------------------------------------------
def load_config(path: str | Path) -> dict[str, Any]:
    """The options of a config file (TOML) as ``{key: value}``; ``ValueError`` naming
    the file and the section/key for unknown sections, unknown keys and bad values."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ValueError(f"--config {path}: cannot read ({err.strerror or err})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"--config {path}: not valid TOML: {err}") from None
    values: dict[str, Any] = {}
    for section, table in doc.items():
        if section not in SECTIONS:
            raise ValueError(f"--config {path}: unknown section [{section}]; allowed: "
                             f"{', '.join(SECTIONS)}")
        if not isinstance(table, dict):
            raise ValueError(f"--config {path}: [{section}] must be a table")
        for key, value in table.items():
            opt = OPTION_BY_KEY.get(key)
            if opt is None or opt.section != section:
                import difflib

                keys = [o.key for o in OPTIONS if o.section == section]
                close = [k for k in keys if k.lower() == key.lower()] or \
                    difflib.get_close_matches(key, keys, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ValueError(f"--config {path}: unknown key {section}.{key}{hint}")
            try:
                values[key] = _check_value(opt, value)
            except ValueError as err:
                raise ValueError(f"--config {path}: {err}") from None
    return values


def _toml_value(value: Any) -> str:
    """A TOML value: bool, int, float (shortest round-trip form; finite by
    construction), a list of those, or a basic string (also used by the sweep files)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in value) + "]"
    # a TOML basic string is a JSON string (quotes, backslashes, control characters)
    return json.dumps(str(value), ensure_ascii=False)


def dumps_config(cfg: ChargeConfig, resolved: dict[str, Any] | None = None) -> str:
    """The config file text of ``cfg`` (every option; an option that is off is left out,
    which reads back as off). ``resolved`` replaces derived defaults by the values the
    run used (e.g. ``v_max`` from the cell), so the file repeats the run exactly."""
    values = {o.key: getattr(cfg, o.key) for o in OPTIONS}
    values.update(resolved or {})
    lines = ["# lionmpc charge configuration (resolved: every value this run used)"]
    for section in SECTIONS:
        lines.append(f"\n[{section}]")
        for opt in OPTIONS:
            if opt.section != section:
                continue
            value = values[opt.key]
            if value is None:
                lines.append(f"# {opt.key}: off / not set")
                continue
            lines.append(f"{opt.key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def config_from_sources(file_values: dict[str, Any], cli_values: dict[str, Any]
                        ) -> ChargeConfig:
    """A :class:`ChargeConfig` from a config file's values overridden by the command
    line's (only options given on the command line: ``None`` there means not given)."""
    merged = dict(file_values)
    merged.update({k: v for k, v in cli_values.items() if v is not None})
    return ChargeConfig(**merged)


def reference_markdown() -> str:
    """The config-file reference (Markdown table), generated from :data:`OPTIONS`."""
    rows = ["| section | key | flag | type | default | unit | meaning |",
            "|---|---|---|---|---|---|---|"]
    for o in OPTIONS:
        default = "derived / off" if o.default is None else repr(o.default)
        kind = o.kind.__name__ + (f" ({' / '.join(o.choices)})" if o.choices else "")
        rng = "" if o.kind is str else (
            f" Range [{o.lo:g}, {o.hi:g}]." if math.isfinite(o.lo) or math.isfinite(o.hi)
            else "")
        rows.append(f"| {o.section} | `{o.key}` | `{o.flag}` | {kind} | {default} | "
                    f"{o.unit} | {o.help}.{rng} |")
    return "\n".join(rows) + "\n"


#: the callable type of a voltage setpoint: t [s] -> V [V]
Setpoint = Callable[[float], float]


def load_voltage_profile(path: str | Path) -> Setpoint:
    """A piecewise-linear voltage setpoint from a CSV ``time [s], voltage [V]`` (header
    row; first time 0, times increasing; held constant after the last row)."""
    import numpy as np

    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise ValueError(f"--voltage-profile {path}: cannot read ({err.strerror or err})"
                         ) from None
    rows = [ln for ln in lines[1:] if ln.strip()]
    t, v = [], []
    for i, ln in enumerate(rows, start=2):
        parts = [s.strip() for s in ln.split(",")]
        try:
            if len(parts) != 2:
                raise ValueError
            ti, vi = float(parts[0]), float(parts[1])
        except ValueError:
            raise ValueError(f"--voltage-profile {path}: line {i} must be 'time [s], "
                             f"voltage [V]', got {ln.strip()!r}") from None
        if not (math.isfinite(ti) and math.isfinite(vi) and 1.0 <= vi <= 5.0):
            raise ValueError(f"--voltage-profile {path}: line {i}: time must be finite and "
                             f"the voltage in [1, 5] V, got {ln.strip()!r}")
        t.append(ti)
        v.append(vi)
    if not t:
        raise ValueError(f"--voltage-profile {path}: no rows after the header")
    if t[0] != 0.0 or any(b <= a for a, b in itertools.pairwise(t)):
        raise ValueError(f"--voltage-profile {path}: times must start at 0 and increase")
    ta, va = np.array(t), np.array(v)
    return lambda time: float(np.interp(time, ta, va))
