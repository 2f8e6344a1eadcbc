"""Experiment specs: the cells of `qdjax experiment`, read from a TOML or JSON file and checked.

A spec names a list of algorithms and a list of environments; every pair is a cell, run for the
same budget and seeds. This module owns the spec's format (the `FORMAT` text that `qdjax
experiment --help` prints), its structural checks (fields, types, names, `--set`-style settings,
through `qdjax run`'s own `split_settings`) and the cells' order and folder names
(`<algo>__<env>[__tag]`, the order of `Spec.cells`, which also decides which process runs a
cell). Nothing here starts JAX's backend, so a spec is checked before `jax.distributed` is
initialized; the checks that need the backend (the budget against the population, memory, the
folders) are `qdjax.experiment`'s, through `qdjax.run.plan_run`.
"""
from __future__ import annotations

import dataclasses
import json
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from qdjax import algorithms
from qdjax import config as config_lib
from qdjax.cli import split_settings

FORMAT = """\
spec file (TOML, or JSON with the same fields):
  budget = 20000                       # evaluations per seed (required)
  seeds = 3                            # seeds per cell (default 1)
  first_seed = 0                       # seeds are first_seed .. first_seed+seeds-1 (default 0)
  set = ["generation.population=20"]   # --set items for every cell (optional)
  algorithms = ["ns", {name = "serene", tag = "ucb", set = ["scheduler=ucb"]}]
  envs = ["hardmaze", {name = "curling", set = ["episode_length=300"]}]
An entry is a name or a table {name, set, tag}; an environment's set items are its parameters
(env. prefix optional); set may also be a table ({"generation.k" = 10}). Cells are every
algorithm x every environment, in that order; cell i is the folder OUT/<algo>__<env>[__tag]
(tag: the algorithm's and the environment's tags, joined by -)."""

FIELDS = ("algorithms", "budget", "envs", "first_seed", "seeds", "set")
ENTRY_FIELDS = ("name", "set", "tag")
TAG = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


@dataclasses.dataclass(frozen=True)
class Entry:
    """One algorithm or environment of a spec: its name, --set items and folder tag."""

    name: str
    settings: tuple[str, ...] = ()
    tag: str = ""


@dataclasses.dataclass(frozen=True)
class Cell:
    """One algorithm on one environment: a run folder `name` of the experiment."""

    index: int
    name: str
    algo: str
    env: str
    settings: tuple[str, ...]  # --set items: the spec's, the algorithm's, then env.KEY=VALUE
    where: str  # the spec fields it comes from, for error messages

    def split(self) -> tuple[dict[str, str], dict[str, Any]]:
        """(algorithm settings as text, typed environment parameters), as `qdjax run` splits them."""
        return split_settings(self.algo, self.env, list(self.settings))


@dataclasses.dataclass(frozen=True)
class Spec:
    """A checked spec: its file, budget, seeds and cells."""

    path: Path
    budget: int
    seeds: tuple[int, ...]
    cells: tuple[Cell, ...]
    raw: dict[str, Any]  # the file's content, recorded in report.json


class SpecError(ValueError):
    """A spec that cannot run; the message names the file, the field, the value and the rule."""


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return ",".join(_text(v) for v in value)
    return str(value)


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    # TOML reads `{generation.k = 10}` as nested tables: dotted keys again.
    out = {}
    for k, v in table.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _settings(value: Any, field: str) -> tuple[str, ...]:
    if isinstance(value, Mapping):
        return tuple(f"{k}={_text(v)}" for k, v in _flatten(value).items())
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        config_lib.fail(field, value, "must be a list of KEY=VALUE strings or a table of settings")
    config_lib.parse_items(value)  # KEY=VALUE form
    return tuple(value)


def _entry(value: Any, field: str) -> Entry:
    if isinstance(value, str):
        return Entry(value)
    if not isinstance(value, Mapping):
        config_lib.fail(field, value, "must be a name or a table {name, set, tag}")
    unknown = sorted(set(value) - set(ENTRY_FIELDS))
    if unknown:
        raise ValueError(f"unknown field {field}.{unknown[0]}; valid: {', '.join(ENTRY_FIELDS)}")
    name, tag = value.get("name"), value.get("tag", "")
    if not isinstance(name, str) or not name:
        config_lib.fail(f"{field}.name", name, "must be an algorithm or environment name")
    if not isinstance(tag, str) or (tag and not TAG.fullmatch(tag)):
        config_lib.fail(f"{field}.tag", tag, "must be letters, digits, '.', '_' or '-' (a folder name's part)")
    return Entry(name, _settings(value.get("set", []), f"{field}.set"), tag)


def _entries(raw: dict, field: str) -> list[Entry]:
    value = raw.get(field)
    if not isinstance(value, list) or not value:
        config_lib.fail(field, value, "must be a non-empty list of names or {name, set, tag} tables")
    return [_entry(v, f"{field}[{i}]") for i, v in enumerate(value)]


def _env_items(entry: Entry) -> tuple[str, ...]:
    return tuple(item if item.startswith("env.") else f"env.{item}" for item in entry.settings)


def read(path: str | Path) -> dict[str, Any]:
    """The spec file's content (TOML by default, JSON for a .json file)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise SpecError(f"cannot read the spec {path}: {e.strerror or e}") from None
    try:
        raw = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as e:
        kind = "JSON" if path.suffix == ".json" else "TOML"
        raise SpecError(f"{path} is not valid {kind}: {e}") from None
    if not isinstance(raw, dict):
        raise SpecError(f"{path}: must hold a table of fields ({', '.join(FIELDS)})")
    return raw


def load(path: str | Path) -> Spec:
    """Read and check a spec (see `FORMAT`): every cell's names and settings, before JAX starts.
    Raises `SpecError` (a ValueError) with one line naming the file and the field."""
    path = Path(path)
    raw = read(path)
    try:
        return _check(path, raw)
    except SpecError:
        raise
    except ValueError as e:
        raise SpecError(f"{path}: {e}") from None


def _check(path: Path, raw: dict[str, Any]) -> Spec:
    unknown = sorted(set(raw) - set(FIELDS))
    if unknown:
        raise ValueError(f"unknown field {unknown[0]!r}; valid: {', '.join(FIELDS)}")
    if "budget" not in raw:
        raise ValueError("budget is missing: must be an integer >= 1 (evaluations per seed)")
    budget, n_seeds, first = raw["budget"], raw.get("seeds", 1), raw.get("first_seed", 0)
    config_lib.check_int("budget", budget, 1)
    config_lib.check_int("seeds", n_seeds, 1)
    if isinstance(first, bool) or not isinstance(first, int) or not 0 <= first <= 2**32 - n_seeds:
        config_lib.fail("first_seed", first, f"seeds must lie in 0 .. {2**32 - 1} (they are the PRNG seeds)")
    common = _settings(raw.get("set", []), "set")
    algos, env_entries = _entries(raw, "algorithms"), _entries(raw, "envs")
    cells, names = [], {}
    for a_i, a in enumerate(algos):
        try:
            algorithms.resolve(a.name)
        except ValueError as e:
            raise ValueError(f"algorithms[{a_i}]: {e}") from None
        for e_i, e in enumerate(env_entries):
            tag = "-".join(t for t in (a.tag, e.tag) if t)
            name = f"{a.name}__{e.name}" + (f"__{tag}" if tag else "")
            where = f"algorithms[{a_i}] x envs[{e_i}]"
            cell = Cell(len(cells), name, a.name, e.name, common + a.settings + _env_items(e), where)
            if name in names:
                raise ValueError(f"cells {names[name]} and {where} are both {name!r}: give one a tag")
            names[name] = where
            try:
                cell.split()
            except ValueError as err:
                if "unknown environment" in str(err):
                    raise ValueError(f"envs[{e_i}]: {err}") from None
                raise ValueError(f"cell {name} ({where}): {err}") from None
            cells.append(cell)
    return Spec(path, int(budget), tuple(range(first, first + n_seeds)), tuple(cells), raw)
