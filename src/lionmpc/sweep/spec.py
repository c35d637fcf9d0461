"""A sweep description: a base charge configuration and the axes that vary it.

TOML (``lionmpc sweep``) or Python (:class:`SweepSpec`), both validated before anything
runs (``ValueError`` naming the key and what is allowed)::

    [base]                      # the same sections and keys as a `lionmpc charge` file
    config = "charge.toml"      # optional: a charge file (relative to this file) ...
    [base.tuning]               # ... overridden by these tables
    dt = 60.0

    [grid]                      # charge options ("section.key") -> list of values
    tuning.p = [2, 4, 8]
    tuning.m = [1, 2, 4]
    constraints.eta_min = [0.0, 0.01]

    [mismatch]                  # plant numbers -> relative changes [%]
    Ds_p = [-30, 0, 30]         # -> cell.plant_mismatch = "Ds_p=-30.0%"

    [random]                    # cell-to-cell variation of the plant
    n = 20                      # samples
    seed = 1
    Ds_p = { dist = "normal", mean = 0.0, std = 10.0 }     # relative change [%]
    k_n = { dist = "uniform", low = -20.0, high = 20.0 }   # relative change [%]
    Rp_n = { dist = "lognormal", mu = 0.0, sigma = 0.1 }   # factor exp(N(mu, sigma))

    [sweep]
    combine = "product"         # or "zip"
    trajectories = false        # write each point's dense plant trajectory

Decisions:

* **Axes.** Each grid option and each mismatch parameter is one axis (its list); the
  random samples are one axis of ``n`` entries (sample i draws every random parameter
  from the seeded generator, so the samples are the same on every machine).
  ``combine = "product"``: every combination (the axes in file order, the last
  varying fastest); ``"zip"``: the i-th entries of all axes together (all of length
  the same, checked).
* **Mismatch and random values** are relative changes of the plant's number in %
  (``+30`` is times 1.3), appended to the base's ``cell.plant_mismatch``; a parameter
  may appear in only one of base mismatch, ``[mismatch]`` and ``[random]``. A lognormal
  draw is the factor ``exp(N(mu, sigma))``, stored as its change in %.
* **Invalid combinations are skipped and counted, not errors**: a point whose options
  contradict each other (``m > p``, ``v_min >= v_max``) or whose changed plant leaves a
  parameter's range (e.g. a normal draw at -100 % or below) is left out, with its
  reason, in :attr:`SweepPoints.skipped` (``sweep.json`` of the run). Two points with
  the same resolved configuration (e.g. a repeated grid value) are run once; the
  repeat is skipped as ``"duplicate"``. A value that is wrong on its own (``p = 0``, an
  unknown key or parameter) is an error of the description.
* **Point id** (:func:`point_id`): the first 12 hex digits of the SHA-256 of the
  point's charge configuration (canonical JSON of the options off their table
  default, so an option added later with a behaviour-keeping default changes no id):
  the same configuration has the same id on every run and machine, whatever axis produced it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lionmpc.charge.config import (
    OPTION_BY_KEY,
    OPTIONS,
    ChargeConfig,
    _check_value,
    parse_mismatch,
)
from lionmpc.sweep.schema import axis_column

COMBINES = ("product", "zip")
DISTRIBUTIONS = {"normal": ("mean", "std"), "uniform": ("low", "high"),
                 "lognormal": ("mu", "sigma")}
#: charge options a grid may not vary (their own axis, or not a per-point setting)
NOT_GRID = ("plant_mismatch", "from_run")
#: length of a point id (hex digits of SHA-256): 48 bits, a collision among 1e5 points
#: has probability ~2e-5
ID_LENGTH = 12
ID_SALT = "lionmpc.sweep/1"
MAX_POINTS = 1_000_000


def point_id(cfg: ChargeConfig) -> str:
    """The stable id of a point (see the module docstring)."""
    # options at their table default are left out, so that a new option (added with a
    # default that keeps the old behaviour) does not change the ids of existing sweeps
    values = {o.key: getattr(cfg, o.key) for o in OPTIONS
              if getattr(cfg, o.key) != o.default}
    text = json.dumps({"salt": ID_SALT, "config": values}, sort_keys=True,
                      separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:ID_LENGTH]


@dataclass(frozen=True)
class RandomParameter:
    """One plant number drawn per sample: ``dist`` ``"normal"`` (a, b = mean, std of the
    change [%]), ``"uniform"`` (a, b = low, high [%]) or ``"lognormal"`` (a, b = mu, sigma
    of the log of the factor)."""

    name: str
    dist: str
    a: float
    b: float

    def __post_init__(self) -> None:
        where = f"random.{self.name}"
        if self.dist not in DISTRIBUTIONS:
            raise ValueError(f"{where}.dist must be one of {', '.join(DISTRIBUTIONS)}, got "
                             f"{self.dist!r}")
        pa, pb = DISTRIBUTIONS[self.dist]
        for label, v in ((pa, self.a), (pb, self.b)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{where}.{label} must be a finite number, got {v!r}")
        object.__setattr__(self, "a", float(self.a))
        object.__setattr__(self, "b", float(self.b))
        if self.dist == "uniform" and not self.a < self.b:
            raise ValueError(f"{where}: low must be < high, got [{self.a}, {self.b}]")
        if self.dist == "uniform" and self.a <= -100.0:
            raise ValueError(f"{where}.low must be > -100 %, got {self.a}")
        if self.dist != "uniform" and not self.b > 0:
            raise ValueError(f"{where}.{pb} must be > 0, got {self.b}")

    def draw(self, rng: Any) -> float:
        """One relative change [%]."""
        if self.dist == "normal":
            return float(rng.normal(self.a, self.b))
        if self.dist == "uniform":
            return float(rng.uniform(self.a, self.b))
        return float(100.0 * (math.exp(rng.normal(self.a, self.b)) - 1.0))


@dataclass(frozen=True)
class Point:
    """One charge of a sweep: ``id``, its position ``index`` in the enumeration, its axis
    values (column -> value, :func:`lionmpc.sweep.schema.axis_column`) and its charge
    configuration."""

    id: str
    index: int
    axes: tuple[tuple[str, Any], ...]
    config: ChargeConfig

    def task(self, trajectory: bool = False) -> dict[str, Any]:
        """What a worker gets: plain data only (no CasADi objects)."""
        return {"id": self.id, "index": self.index, "axes": dict(self.axes),
                "config": {o.key: getattr(self.config, o.key) for o in OPTIONS},
                "trajectory": bool(trajectory)}


@dataclass(frozen=True)
class SweepPoints:
    """The points of a sweep and the combinations left out (``(axis values, reason)``)."""

    points: tuple[Point, ...]
    skipped: tuple[tuple[dict[str, Any], str], ...]
    axis_columns: tuple[str, ...]


@dataclass(frozen=True)
class SweepSpec:
    """A sweep (see the module docstring).

    Attributes:
        base: the charge configuration every point starts from.
        grid: ``(("tuning.p", (2, 4)), ...)``: charge option -> values.
        mismatch: ``(("Ds_p", (-30.0, 0.0, 30.0)), ...)``: plant number -> changes [%].
        random: the randomly varied plant numbers; n_random samples, seed.
        combine: ``"product"`` or ``"zip"``.
        trajectories: write each point's dense plant trajectory (Parquet).
    """

    base: ChargeConfig = field(default_factory=ChargeConfig)
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    mismatch: tuple[tuple[str, tuple[float, ...]], ...] = ()
    random: tuple[RandomParameter, ...] = ()
    n_random: int = 0
    seed: int = 0
    combine: str = "product"
    trajectories: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.base, ChargeConfig):
            raise ValueError(f"base must be a ChargeConfig, got {type(self.base).__name__}")
        if self.combine not in COMBINES:
            raise ValueError(f"sweep.combine must be one of {', '.join(COMBINES)}, got "
                             f"{self.combine!r}")
        object.__setattr__(self, "grid", tuple(
            (k, _grid_values(k, v)) for k, v in _pairs(self.grid, "grid")))
        object.__setattr__(self, "mismatch", tuple(
            (k, _mismatch_values(k, v)) for k, v in _pairs(self.mismatch, "mismatch")))
        object.__setattr__(self, "random", tuple(self.random))
        for name in ("n_random", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 2**31 - 1:
                label = "random.n" if name == "n_random" else "random.seed"
                raise ValueError(f"{label} must be an integer in [0, 2147483647], got {v!r}")
        if self.random and self.n_random < 1:
            raise ValueError("random.n must be >= 1 when random parameters are given")
        if self.n_random and not self.random:
            raise ValueError("random.n is given but no random parameter")
        seen: dict[str, str] = {k: "base cell.plant_mismatch"
                                for k in parse_mismatch(self.base.plant_mismatch)}
        for where, names in (("mismatch", [k for k, _ in self.mismatch]),
                             ("random", [r.name for r in self.random])):
            for name in names:
                if name in seen:
                    raise ValueError(f"{where}.{name}: the parameter is already varied by "
                                     f"{seen[name]}; give it in one place only")
                seen[name] = where
        if self.combine == "zip":
            lengths = {**{f"grid.{k}": len(v) for k, v in self.grid},
                       **{f"mismatch.{k}": len(v) for k, v in self.mismatch}}
            if self.random:
                lengths["random.n"] = self.n_random
            if len(set(lengths.values())) > 1:
                raise ValueError("combine = 'zip' needs axes of one length, got "
                                 + ", ".join(f"{k}: {n}" for k, n in lengths.items()))
        n = self.size
        if n > MAX_POINTS:
            raise ValueError(f"the sweep has {n} combinations; at most {MAX_POINTS}")

    @property
    def axes(self) -> list[tuple[str, list[dict[str, Any]]]]:
        """Each axis as (name, its entries); an entry maps axis columns to values."""
        out: list[tuple[str, list[dict[str, Any]]]] = []
        for key, values in self.grid:
            col = _grid_column(key)
            out.append((f"grid.{key}", [{col: v} for v in values]))
        for name, values in self.mismatch:
            col = axis_column("mismatch", name, "%")
            out.append((f"mismatch.{name}", [{col: v} for v in values]))
        if self.random:
            import numpy as np

            rng = np.random.default_rng(self.seed)
            entries = []
            for i in range(self.n_random):
                entry: dict[str, Any] = {axis_column("random", "sample"): i}
                for r in self.random:
                    entry[axis_column("random", r.name, "%")] = r.draw(rng)
                entries.append(entry)
            out.append(("random", entries))
        return out

    @property
    def size(self) -> int:
        """Number of combinations (before invalid ones are skipped)."""
        lengths = [len(v) for _, v in self.grid] + [len(v) for _, v in self.mismatch]
        if self.random:
            lengths.append(self.n_random)
        if not lengths:
            return 1
        return math.prod(lengths) if self.combine == "product" else lengths[0]

    def points(self) -> SweepPoints:
        """The sweep's points (see the module docstring for what is skipped)."""
        axes = self.axes
        columns = tuple(c for _, entries in axes for c in (entries[0] if entries else {}))
        lists = [entries for _, entries in axes]
        combos = (itertools.product(*lists) if self.combine == "product"
                  else zip(*lists, strict=True))
        cells: dict[tuple[str, str], Any] = {}  # (plant, model) numbers per (params, plant)
        points: list[Point] = []
        skipped: list[tuple[dict[str, Any], str]] = []
        ids: set[str] = set()
        for combo in combos:
            values: dict[str, Any] = {}
            for entry in combo:
                values.update(entry)
            try:
                cfg = self._config(values, cells)
            except ValueError as err:
                skipped.append((values, str(err)))
                continue
            pid = point_id(cfg)
            if pid in ids:
                skipped.append((values, f"duplicate of point {pid}"))
                continue
            ids.add(pid)
            points.append(Point(pid, len(points), tuple(values.items()), cfg))
        return SweepPoints(tuple(points), tuple(skipped), columns)

    def _config(self, values: dict[str, Any], cells: dict[tuple[str, str], Any]
                ) -> ChargeConfig:
        changes: dict[str, Any] = {}
        for key, _ in self.grid:
            changes[key.split(".", 1)[1]] = values[_grid_column(key)]
        items = [self.base.plant_mismatch] if self.base.plant_mismatch.strip() else []
        for col, v in values.items():
            kind, _, rest = col.partition(".")
            if kind in ("mismatch", "random") and rest.endswith(" [%]"):
                items.append(f"{rest[:-4]}={float(v)!r}%")
        if items:
            changes["plant_mismatch"] = ",".join(items)
        return resolve_config(self.base.replace(**changes), cells)


def _pairs(value: Any, where: str) -> list[tuple[str, Any]]:
    items = list(value.items()) if isinstance(value, dict) else list(value)
    keys = [k for k, _ in items]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ValueError(f"{where}: {', '.join(dup)} given twice")
    return items


def _grid_column(key: str) -> str:
    section, name = key.split(".", 1)
    return axis_column(section, name, OPTION_BY_KEY[name].unit)


def _grid_values(key: str, values: Any) -> tuple[Any, ...]:
    section, _, name = key.partition(".")
    opt = OPTION_BY_KEY.get(name)
    if opt is None or opt.section != section or not name:
        known = ", ".join(f"{o.section}.{o.key}" for o in OPTIONS if o.key not in NOT_GRID)
        raise ValueError(f"grid.{key}: not a charge option; allowed: {known}")
    if name in NOT_GRID:
        hint = " (use [mismatch] / [random])" if name == "plant_mismatch" else ""
        raise ValueError(f"grid.{key} cannot be swept{hint}")
    if not isinstance(values, list | tuple) or not values:
        raise ValueError(f"grid.{key} must be a non-empty list of values, got {values!r}")
    out = []
    for i, v in enumerate(values):
        try:
            out.append(_check_value(opt, v))
        except ValueError as err:
            raise ValueError(f"grid.{key}[{i}]: {err}") from None
    return tuple(out)


def _mismatch_values(name: str, values: Any) -> tuple[float, ...]:
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"mismatch.{name}: not a parameter name")
    if not isinstance(values, list | tuple) or not values:
        raise ValueError(f"mismatch.{name} must be a non-empty list of changes [%], got "
                         f"{values!r}")
    out = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                or v <= -100.0:
            raise ValueError(f"mismatch.{name}[{i}] must be a relative change in % > -100, "
                             f"got {v!r}")
        out.append(float(v))
    return tuple(out)


def _plant_params(base: ChargeConfig) -> Any:
    """The base plant's numbers (names of [mismatch]/[random] are checked against them)."""
    from lionmpc.charge.run import resolve_cells

    return resolve_cells(base.replace(plant_mismatch=""))[0]


def resolve_config(cfg: ChargeConfig, cells: dict[tuple[str, str], Any] | None = None
                   ) -> ChargeConfig:
    """``cfg`` with its derived defaults made explicit, as ``lionmpc charge`` resolves them
    (``charge.run.resolved_settings``: voltage window from the plant cell, current limit
    3C of the controller's cell, start SOC, stop SOC, EKF guess), so two configurations
    that run the same charge have the same :func:`point_id`. ``ValueError`` when the
    plant mismatch leaves a parameter's range or the window is empty. ``cells``: a cache
    of the loaded parameter sets, keyed by ``(params, plant)``."""
    from lionmpc.charge.config import apply_mismatch
    from lionmpc.charge.run import resolve_cells, resolved_settings

    cells = {} if cells is None else cells
    key = (cfg.params, cfg.plant)
    if key not in cells:
        cells[key] = resolve_cells(cfg.replace(plant_mismatch=""))
    plant, model = cells[key]
    if cfg.plant_mismatch:
        plant = apply_mismatch(plant, cfg.plant_mismatch)
    res = resolved_settings(cfg, plant, model)
    return cfg.replace(**{k: v for k, v in res.items() if k in OPTION_BY_KEY})


def check_names(spec: SweepSpec) -> None:
    """``ValueError`` naming the key when a mismatch or random parameter is not a number
    of the base plant (called by :func:`load_spec` and ``run_sweep``)."""
    names = [(f"mismatch.{k}", k) for k, _ in spec.mismatch] + \
        [(f"random.{r.name}", r.name) for r in spec.random]
    if not names:
        return
    plant = _plant_params(spec.base)
    known = [k for k, v in plant.as_dict().items() if isinstance(v, int | float)
             and not isinstance(v, bool)]
    for where, name in names:
        if name not in known:
            raise ValueError(f"{where}: {name!r} is not a number of the plant cell; known: "
                             f"{', '.join(known)}")


def spec_as_dict(spec: SweepSpec) -> dict[str, Any]:
    """Plain data of ``spec`` (for ``sweep.json``)."""
    d = dataclasses.asdict(spec)
    d["base"] = {o.key: getattr(spec.base, o.key) for o in OPTIONS}
    return d


# ----- the TOML side (lionmpc.sweep.spec_file, its own file for length) --------------------
def parse_spec(doc: dict[str, Any], folder: str | Path = ".") -> SweepSpec:
    """A :class:`SweepSpec` from a parsed TOML document (see
    :func:`lionmpc.sweep.spec_file.parse_spec`)."""
    from lionmpc.sweep import spec_file

    return spec_file.parse_spec(doc, folder)


def loads_spec(text: str, folder: str | Path = ".") -> SweepSpec:
    """A :class:`SweepSpec` from TOML text (relative file names from ``folder``)."""
    from lionmpc.sweep import spec_file

    return spec_file.loads_spec(text, folder)


def load_spec(path: str | Path) -> SweepSpec:
    """The sweep of a TOML file, parameter names checked against the plant cell."""
    from lionmpc.sweep import spec_file

    return spec_file.load_spec(path)


def dumps_spec(spec: SweepSpec) -> str:
    """The TOML text of ``spec`` (:func:`loads_spec` reads it back equal)."""
    from lionmpc.sweep import spec_file

    return spec_file.dumps_spec(spec)
