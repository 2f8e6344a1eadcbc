"""The registry: every named algorithm of the thesis as a configuration of a few parts.

`make(name, env, budget, **overrides)` returns an object with `init(key) -> State`,
`step(State) -> (State, Metrics)`, `metrics(State)`, `archives(State)`, `config` and `n_steps`
(the number of steps that spends the budget exactly). Names are the thesis names in lower case
with `_` for `-`.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

from qdjax.config import parse_overrides
from qdjax.me import MAPElites, MEConfig
from qdjax.ns import NoveltySearch, NSConfig
from qdjax.serene import Serene, SereneConfig


@dataclasses.dataclass(frozen=True)
class Entry:
    name: str
    summary: str
    family: Callable[..., Any]  # (env, config) -> algorithm
    config_cls: type
    preset: dict[str, Any] = dataclasses.field(default_factory=dict)


REGISTRY: dict[str, Entry] = {
    e.name: e
    for e in [
        Entry("ns", "Novelty Search on the ground-truth descriptor (final position)", NoveltySearch, NSConfig),
        Entry("ns_multi", "NS on 5 ground-truth points along the trajectory", NoveltySearch, NSConfig,
              {"descriptor": "multi_point"}),
        Entry("pns", "NS with the genome as descriptor", NoveltySearch, NSConfig, {"descriptor": "genome"}),
        Entry("rns", "NS with a random 10-D descriptor per genome", NoveltySearch, NSConfig, {"descriptor": "random"}),
        Entry("rs", "Random search: a fresh random population each generation, random archive",
              NoveltySearch, NSConfig, {"search": "random"}),
        Entry("serene", "SERENE: NS exploration + elitist emitters on the rewards found, alternating chunks",
              Serene, SereneConfig),
        Entry("me", "MAP-Elites on a 50x50 grid of the ground-truth descriptor", MAPElites, MEConfig),
        Entry("cma_me", "CMA-ME: MAP-Elites with CMA-ES optimizing emitters (evosax), all emitters in lockstep",
              MAPElites, MEConfig, {"emitter": "cma"}),
        Entry("moo_nr", "MOO-NR: NSGA-II on (novelty, reward)", NoveltySearch, NSConfig, {"selection": "nsga_reward"}),
    ]
}
ALIASES = {"rnd": "rs"}


def resolve(name: str) -> Entry:
    key = ALIASES.get(name, name)
    if key not in REGISTRY:
        valid = sorted(REGISTRY) + [f"{a} (= {t})" for a, t in ALIASES.items()]
        raise ValueError(f"unknown algorithm {name!r}; valid: {', '.join(valid)}")
    return REGISTRY[key]


def build_config(name: str, budget: int, overrides: dict[str, Any] | None = None):
    """The validated configuration of a named algorithm (raises ValueError before any tracing)."""
    entry = resolve(name)
    overrides = dict(overrides or {})
    fields = {f.name for f in dataclasses.fields(entry.config_cls)}
    for key in overrides:
        if key not in fields or key == "budget":
            raise ValueError(f"unknown setting {key!r} for {entry.name}; valid: {', '.join(sorted(fields - {'budget'}))}")
    return entry.config_cls(budget=budget, **{**entry.preset, **overrides}).validate()


def parse_settings(name: str, items) -> dict[str, Any]:
    """Typed overrides for a named algorithm from ['key=value', ...]."""
    return parse_overrides(resolve(name).config_cls, items)


def make(name: str, env, budget: int, **overrides):
    entry = resolve(name)
    return entry.family(env, build_config(name, budget, overrides))


def names() -> list[str]:
    return sorted(REGISTRY)
