"""Experiment specs: the cells of `qdjax experiment`, read from a TOML or JSON file and checked.

A spec names a list of algorithms and a list of environments; every pair is a cell, run for the
same seeds and for its budget (the algorithm entry's, else the environment entry's, else the
spec's). A spec may also record the thesis's published numbers and claims (`published`,
`claims`), which the report sets beside the runs (`qdjax.report`). The thesis's chapters ship
as specs (`qdjax/thesis/*.toml`, named `thesis:<chapter>`); `load` can run a spec at a smaller
scale (fewer seeds, a budget scale, a subset of cells) and records the scale. This module owns the spec's format (the `FORMAT` text that `qdjax
experiment --help` prints), its structural checks (fields, types, names, `--set`-style settings,
through `qdjax run`'s own `split_settings`) and the cells' order and folder names
(`<algo>__<env>[__tag]`, the order of `Spec.cells`, which also decides which process runs a
cell). Nothing here starts JAX's backend, so a spec is checked before `jax.distributed` is
initialized; the checks that need the backend (the budget against the population, memory, the
folders) are `qdjax.experiment`'s, through `qdjax.run.plan_run`.
"""
from __future__ import annotations

import dataclasses
import fnmatch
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
  title = "..."                        # one line (optional); chapter = "..." names its thesis chapter
  budget = 20000                       # evaluations per seed (required): every cell's default
  seeds = 3                            # seeds per cell (default 1)
  first_seed = 0                       # seeds are first_seed .. first_seed+seeds-1 (default 0)
  set = ["generation.population=20"]   # --set items for every cell (optional)
  algorithms = ["ns", {name = "serene", tag = "ucb", set = ["scheduler=ucb"]}]
  envs = ["hardmaze", {name = "curling", set = ["episode_length=300"], budget = 50000}]
  metric = "coverage"                  # the headline metric of the report's tables (optional)
  notes = ["..."]                      # what a reader of the report must know (optional)
  [[published]]                        # the thesis's numbers, shown beside ours (optional, repeatable)
  env = "hardmaze"; metric = "coverage"; values = {ns = 72.99}; source = "Table 3.1"
  [[claims]]                           # a comparison the report tests (optional, repeatable)
  id = "ns-beats-rs"; text = "..."; env = ["hardmaze"]; metric = "coverage"; kind = "greater"
  a = "ns"; b = ["rs"]; thesis = "p = 1e-6"   # kind: greater | less | similar (with tolerance = 0.1)
An entry is a name or a table {name, set, tag, budget}; an environment's set items are its
parameters (env. prefix optional); set may also be a table ({"generation.k" = 10}). Cells are
every algorithm x every environment, in that order; cell i is the folder OUT/<algo>__<env>[__tag]
(tag: the algorithm's and the environment's tags, joined by -); its budget is the algorithm
entry's, else the environment entry's, else the spec's. Metrics: coverage, coverage_all,
archive_coverage, max_reward:N, max_reward_archived:N, budget_split:N (or :none),
time_coverage:T (T in [0, 1]), learned_gt_correlation. A claim's a and b name algorithms (or
entry tags) of the spec."""

FIELDS = ("algorithms", "budget", "chapter", "claims", "envs", "first_seed", "metric", "notes", "published", "seeds",
          "set", "title")
ENTRY_FIELDS = ("budget", "name", "set", "tag")
CLAIM_FIELDS = ("a", "b", "env", "id", "kind", "metric", "text", "thesis", "tolerance")
PUBLISHED_FIELDS = ("env", "metric", "source", "values")
CLAIM_KINDS = ("greater", "less", "similar")
METRIC = re.compile(r"(coverage|coverage_all|archive_coverage|learned_gt_correlation|(max_reward|max_reward_archived|"
                    r"budget_split):(\d+|none)|time_coverage:(0(\.\d+)?|1(\.0+)?))")
#: The chapters of the thesis shipped as specs: `thesis:<name>` in place of a spec's path.
THESIS_PREFIX = "thesis:"
TAG = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


@dataclasses.dataclass(frozen=True)
class Entry:
    """One algorithm or environment of a spec: its name, --set items and folder tag."""

    name: str
    settings: tuple[str, ...] = ()
    tag: str = ""
    budget: int | None = None

    @property
    def key(self) -> str:
        """How claims and published numbers name this entry: its tag, else its name."""
        return self.tag or self.name


@dataclasses.dataclass(frozen=True)
class Cell:
    """One algorithm on one environment: a run folder `name` of the experiment."""

    index: int
    name: str
    algo: str
    env: str
    settings: tuple[str, ...]  # --set items: the spec's, the algorithm's, then env.KEY=VALUE
    where: str  # the spec fields it comes from, for error messages
    budget: int = 0  # evaluations per seed
    key: str = ""  # the algorithm entry's key (tag, else name), as claims name it

    def split(self) -> tuple[dict[str, str], dict[str, Any]]:
        """(algorithm settings as text, typed environment parameters), as `qdjax run` splits them."""
        return split_settings(self.algo, self.env, list(self.settings))


@dataclasses.dataclass(frozen=True)
class Spec:
    """A checked spec: its file, default budget, seeds and cells, and the scale it runs at."""

    path: Path
    budget: int
    seeds: tuple[int, ...]
    cells: tuple[Cell, ...]
    raw: dict[str, Any]  # the file's content, recorded in report.json
    #: {"seeds": the spec's seeds, "budget_scale": x, "only": patterns}: what `load` changed.
    scale: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def title(self) -> str:
        return str(self.raw.get("title") or self.path.name)

    @property
    def metric(self) -> str:
        return str(self.raw.get("metric", "coverage"))

    @property
    def claims(self) -> list[dict[str, Any]]:
        return list(self.raw.get("claims", []))

    @property
    def published(self) -> list[dict[str, Any]]:
        return list(self.raw.get("published", []))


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
    budget = value.get("budget")
    if budget is not None:
        config_lib.check_int(f"{field}.budget", budget, 1)
    return Entry(name, _settings(value.get("set", []), f"{field}.set"), tag, budget)


def _entries(raw: dict, field: str) -> list[Entry]:
    value = raw.get(field)
    if not isinstance(value, list) or not value:
        config_lib.fail(field, value, "must be a non-empty list of names or {name, set, tag} tables")
    return [_entry(v, f"{field}[{i}]") for i, v in enumerate(value)]


def _env_items(entry: Entry) -> tuple[str, ...]:
    return tuple(item if item.startswith("env.") else f"env.{item}" for item in entry.settings)


def thesis_specs() -> dict[str, Path]:
    """The shipped chapter specs: {chapter: path}, in the thesis's order."""
    folder = Path(__file__).parent / "thesis"
    order = ("taxons", "signatures", "serene", "stax")
    found = {p.stem: p for p in folder.glob("*.toml")}
    return {k: found[k] for k in sorted(found, key=lambda k: (order.index(k) if k in order else len(order), k))}


def resolve_path(name: str | Path) -> Path:
    """A spec's path: `thesis:<chapter>` names a shipped chapter spec, anything else is a file."""
    text = str(name)
    if text.startswith(THESIS_PREFIX):
        chapter = text[len(THESIS_PREFIX):]
        shipped = thesis_specs()
        if chapter not in shipped:
            raise SpecError(f"unknown thesis spec {text!r}; valid: {', '.join(THESIS_PREFIX + k for k in shipped)}")
        return shipped[chapter]
    return Path(name)


def read(path: str | Path) -> dict[str, Any]:
    """The spec file's content (TOML by default, JSON for a .json file)."""
    path = resolve_path(path)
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


def load(path: str | Path, seeds: int | None = None, budget_scale: float = 1.0,
         only: str | None = None) -> Spec:
    """Read and check a spec (see `FORMAT`): every cell's names and settings, before JAX starts.
    `seeds` replaces the spec's number of seeds, `budget_scale` multiplies every cell's budget
    (rounded, at least 1), `only` keeps the cells whose folder name matches one of its
    comma-separated shell patterns (`ns__*,*__hardmaze`); the spec's `scale` records them.
    Raises `SpecError` (a ValueError) with one line naming the file and the field."""
    path = resolve_path(path)
    raw = read(path)
    try:
        if seeds is not None:
            config_lib.check_int("--seeds", seeds, 1)
        if not (isinstance(budget_scale, (int, float)) and 0 < budget_scale <= 1e6):
            config_lib.fail("--budget-scale", budget_scale, "must be a number > 0")
        spec = _check(path, raw, seeds)
        return _scaled(spec, budget_scale, only)
    except SpecError:
        raise
    except ValueError as e:
        raise SpecError(f"{path}: {e}") from None


def _scaled(spec: Spec, budget_scale: float, only: str | None) -> Spec:
    cells = list(spec.cells)
    patterns = [p.strip() for p in (only or "").split(",") if p.strip()]
    if patterns:
        cells = [c for c in cells if any(fnmatch.fnmatchcase(c.name, p) for p in patterns)]
        if not cells:
            raise ValueError(f"--only={only!r} matches no cell; the cells: {', '.join(c.name for c in spec.cells)}")
    if budget_scale != 1:
        cells = [dataclasses.replace(c, budget=max(1, round(c.budget * budget_scale))) for c in cells]
    cells = [dataclasses.replace(c, index=i) for i, c in enumerate(cells)]
    scale = {"seeds": len(spec.seeds), "spec_seeds": int(spec.raw.get("seeds", 1)), "budget_scale": budget_scale,
             "only": patterns, "cells": len(cells), "spec_cells": len(spec.cells)}
    return dataclasses.replace(spec, cells=tuple(cells), scale=scale)


def _check(path: Path, raw: dict[str, Any], seeds: int | None = None) -> Spec:
    unknown = sorted(set(raw) - set(FIELDS))
    if unknown:
        raise ValueError(f"unknown field {unknown[0]!r}; valid: {', '.join(FIELDS)}")
    if "budget" not in raw:
        raise ValueError("budget is missing: must be an integer >= 1 (evaluations per seed)")
    budget, n_seeds, first = raw["budget"], raw.get("seeds", 1), raw.get("first_seed", 0)
    for field in ("title", "chapter"):
        if field in raw and not isinstance(raw[field], str):
            config_lib.fail(field, raw[field], "must be a string")
    if "metric" in raw:
        _metric("metric", raw["metric"])
    notes = raw.get("notes", [])
    if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes):
        config_lib.fail("notes", notes, "must be a list of strings (printed at the top of the report)")
    config_lib.check_int("budget", budget, 1)
    config_lib.check_int("seeds", n_seeds, 1)
    if isinstance(first, bool) or not isinstance(first, int) or not 0 <= first <= 2**32 - n_seeds:
        config_lib.fail("first_seed", first, f"seeds must lie in 0 .. {2**32 - 1} (they are the PRNG seeds)")
    n_seeds = n_seeds if seeds is None else seeds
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
            cell_budget = a.budget if a.budget is not None else e.budget if e.budget is not None else budget
            cell = Cell(len(cells), name, a.name, e.name, common + a.settings + _env_items(e), where,
                        int(cell_budget), a.key)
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
    _check_published_and_claims(raw, {a.key for a in algos}, {e.name for e in env_entries})
    return Spec(path, int(budget), tuple(range(first, first + n_seeds)), tuple(cells), raw)


def _metric(field: str, value: Any) -> str:
    if not isinstance(value, str) or not METRIC.fullmatch(value):
        config_lib.fail(field, value, "must be coverage, coverage_all, archive_coverage, learned_gt_correlation, "
                        "max_reward:N, max_reward_archived:N, budget_split:N (or :none) or time_coverage:T")
    return value


def _names(field: str, value: Any, valid: set[str], what: str) -> list[str]:
    names = [value] if isinstance(value, str) else value
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        config_lib.fail(field, value, f"must be {what} or a non-empty list of them")
    for n in names:
        if n not in valid:
            raise ValueError(f"{field}: {n!r} is not {what} of this spec; valid: {', '.join(sorted(valid))}")
    return names


def _table_list(raw: dict, field: str, allowed: tuple[str, ...]) -> list[dict]:
    value = raw.get(field, [])
    if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
        config_lib.fail(field, value, "must be a list of tables ([[" + field + "]])")
    for i, t in enumerate(value):
        unknown = sorted(set(t) - set(allowed))
        if unknown:
            raise ValueError(f"unknown field {field}[{i}].{unknown[0]}; valid: {', '.join(allowed)}")
    return value


def _check_published_and_claims(raw: dict, algos: set[str], env_names: set[str]) -> None:
    """The thesis's numbers and claims name this spec's algorithms, envs and known metrics."""
    for i, t in enumerate(_table_list(raw, "published", PUBLISHED_FIELDS)):
        f = f"published[{i}]"
        _names(f"{f}.env", t.get("env"), env_names, "an environment")
        _metric(f"{f}.metric", t.get("metric"))
        values = t.get("values")
        if not isinstance(values, Mapping) or not values:
            config_lib.fail(f"{f}.values", values, "must be a table {algorithm = number}")
        for k, v in values.items():
            _names(f"{f}.values", k, algos, "an algorithm")
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                config_lib.fail(f"{f}.values.{k}", v, "must be a number")
    ids = set()
    for i, t in enumerate(_table_list(raw, "claims", CLAIM_FIELDS)):
        f = f"claims[{i}]"
        cid = t.get("id")
        if not isinstance(cid, str) or not TAG.fullmatch(cid) or cid in ids:
            config_lib.fail(f"{f}.id", cid, "must be a unique name of letters, digits, '.', '_' or '-'")
        ids.add(cid)
        if not isinstance(t.get("text"), str):
            config_lib.fail(f"{f}.text", t.get("text"), "must be a string")
        _names(f"{f}.env", t.get("env"), env_names, "an environment")
        _metric(f"{f}.metric", t.get("metric"))
        if t.get("kind") not in CLAIM_KINDS:
            config_lib.fail(f"{f}.kind", t.get("kind"), f"must be one of {', '.join(CLAIM_KINDS)}")
        _names(f"{f}.a", t.get("a"), algos, "an algorithm")
        if not isinstance(t.get("a"), str):
            config_lib.fail(f"{f}.a", t.get("a"), "must be one algorithm")
        _names(f"{f}.b", t.get("b"), algos, "an algorithm")
        if "tolerance" in t:
            config_lib.check_number(f"{f}.tolerance", t["tolerance"], 0.0, low_open=True)


def from_record(record: dict[str, Any]) -> Spec:
    """The Spec an experiment ran, from its experiment.json (`qdjax.report.record_experiment`):
    the spec's content checked again, at the recorded scale."""
    raw, scale = record["raw"], record.get("scale") or {}
    path = Path(record["spec"])
    try:
        spec = _check(path, raw, scale.get("seeds"))
        spec = _scaled(spec, scale.get("budget_scale", 1.0), ",".join(scale.get("only", [])) or None)
    except ValueError as e:
        raise SpecError(f"{path} (as recorded in experiment.json): {e}") from None
    return spec
