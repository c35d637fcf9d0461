"""The sweep description as TOML: read (:func:`load_spec`, :func:`loads_spec`) and
written back (:func:`dumps_spec`, the ``sweep.toml`` of a sweep folder). The format and
its decisions: :mod:`lionmpc.sweep.spec`."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from lionmpc.charge.config import (
    OPTION_BY_KEY,
    OPTIONS,
    SECTIONS,
    ChargeConfig,
    _check_value,
    _toml_value,
)
from lionmpc.sweep import spec as _spec
from lionmpc.sweep.spec import DISTRIBUTIONS, RandomParameter, SweepSpec

TOP_LEVEL = ("base", "grid", "mismatch", "random", "sweep")


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _base_config(table: Any, folder: Path) -> ChargeConfig:
    from lionmpc.charge.config import load_config

    if not isinstance(table, dict):
        raise ValueError("[base] must be a table")
    values: dict[str, Any] = {}
    table = dict(table)
    file = table.pop("config", None)
    if file is not None:
        if not isinstance(file, str):
            raise ValueError(f"base.config must be a file name, got {file!r}")
        values.update(load_config(folder / file))
    for section, sub in table.items():
        if section not in SECTIONS or not isinstance(sub, dict):
            raise ValueError(f"[base.{section}]: unknown; allowed: config, "
                             + ", ".join(f"[base.{s}]" for s in SECTIONS))
        for key, v in sub.items():
            opt = OPTION_BY_KEY.get(key)
            if opt is None or opt.section != section:
                raise ValueError(f"base.{section}.{key}: unknown key; allowed: "
                                 + ", ".join(o.key for o in OPTIONS if o.section == section))
            try:
                values[key] = _check_value(opt, v)
            except ValueError as err:
                raise ValueError(f"base.{section}.{key}: {err}") from None
    try:
        return ChargeConfig(**values)
    except ValueError as err:
        raise ValueError(f"[base]: {err}") from None


def _random(table: Any) -> tuple[tuple[RandomParameter, ...], int, int]:
    if not isinstance(table, dict):
        raise ValueError("[random] must be a table")
    table = dict(table)
    n, seed = table.pop("n", 0), table.pop("seed", 0)
    params = []
    for name, d in table.items():
        if not isinstance(d, dict):
            raise ValueError(f"random.{name} must be a table {{ dist = ..., ... }}, got {d!r}")
        d = dict(d)
        dist = d.pop("dist", None)
        if dist not in DISTRIBUTIONS:
            raise ValueError(f"random.{name}.dist must be one of "
                             f"{', '.join(DISTRIBUTIONS)}, got {dist!r}")
        pa, pb = DISTRIBUTIONS[dist]
        extra = sorted(set(d) - {pa, pb})
        if extra or pa not in d or pb not in d:
            raise ValueError(f"random.{name}: a {dist} distribution takes {pa} and {pb}, "
                             f"got {', '.join(sorted(d)) or 'none'}")
        params.append(RandomParameter(name, dist, d[pa], d[pb]))
    return tuple(params), n, seed


def parse_spec(doc: dict[str, Any], folder: str | Path = ".") -> SweepSpec:
    """A :class:`SweepSpec` from a parsed TOML document (``folder``: where relative file
    names are looked up)."""
    unknown = sorted(set(doc) - set(TOP_LEVEL))
    if unknown:
        raise ValueError(f"unknown table(s) {', '.join(unknown)}; allowed: "
                         + ", ".join(TOP_LEVEL))
    base = _base_config(doc.get("base", {}), Path(folder))
    for name in ("grid", "mismatch", "sweep"):
        if not isinstance(doc.get(name, {}), dict):
            raise ValueError(f"[{name}] must be a table")
    grid = tuple(_flatten(doc.get("grid", {})).items())
    mismatch = tuple(doc.get("mismatch", {}).items())
    random, n, seed = _random(doc.get("random", {}))
    opts = dict(doc.get("sweep", {}))
    combine = opts.pop("combine", "product")
    trajectories = opts.pop("trajectories", False)
    if opts:
        raise ValueError(f"sweep.{sorted(opts)[0]}: unknown key; allowed: combine, "
                         "trajectories")
    if not isinstance(trajectories, bool):
        raise ValueError(f"sweep.trajectories must be true or false, got {trajectories!r}")
    return SweepSpec(base=base, grid=grid, mismatch=mismatch, random=random, n_random=n,
                     seed=seed, combine=combine, trajectories=trajectories)


def loads_spec(text: str, folder: str | Path = ".") -> SweepSpec:
    """:func:`parse_spec` of TOML text."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"not valid TOML: {err}") from None
    return parse_spec(doc, folder)


def load_spec(path: str | Path) -> SweepSpec:
    """The sweep of a TOML file (errors name the file and the key); parameter names
    checked against the plant cell."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ValueError(f"{path}: cannot read ({err.strerror or err})") from None
    try:
        spec = loads_spec(text, path.parent)
        _spec.check_names(spec)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return spec


def dumps_spec(spec: SweepSpec) -> str:
    """The TOML text of ``spec`` (:func:`loads_spec` reads it back equal); the base has
    every option that differs from the charge default."""
    lines = ["# lionmpc sweep description"]
    default = ChargeConfig()
    for section in SECTIONS:
        rows = [f"{o.key} = {_toml_value(getattr(spec.base, o.key))}" for o in OPTIONS
                if o.section == section and getattr(spec.base, o.key) is not None
                and getattr(spec.base, o.key) != getattr(default, o.key)]
        if rows:
            lines += [f"\n[base.{section}]", *rows]
    if spec.grid:
        lines += ["\n[grid]", *(f'"{k}" = {_toml_value(v)}' for k, v in spec.grid)]
    if spec.mismatch:
        lines += ["\n[mismatch]", *(f"{k} = {_toml_value(v)}" for k, v in spec.mismatch)]
    if spec.random:
        lines += ["\n[random]", f"n = {spec.n_random}", f"seed = {spec.seed}"]
        for r in spec.random:
            pa, pb = DISTRIBUTIONS[r.dist]
            lines.append(f'{r.name} = {{ dist = "{r.dist}", {pa} = {r.a!r}, {pb} = {r.b!r} }}')
    lines += ["\n[sweep]", f'combine = "{spec.combine}"',
              f"trajectories = {_toml_value(spec.trajectories)}"]
    return "\n".join(lines) + "\n"
