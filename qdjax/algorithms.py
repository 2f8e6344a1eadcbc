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


# TAXONS (ICRA 2020): the autoencoder with BatchNorm on the final frame, trained every 30
# generations for 5 epochs; the 5 best by the generation's criterion are archived; mutation of
# each gene with p = 0.2 in each genome with p = 0.9.
TAXONS = dict(descriptor="learned", ae_kind="taxons", ae_frames=1, ae_schedule="every", ae_interval=30,
              ae_epochs=5, selection="alternate", novelty_warmup=30, archive_policy="best", gene_prob=0.2,
              agent_prob=0.9)

# STAX: SERENE exploring in the STAX autoencoder's codes of 5 frames, NSGA-II on (novelty,
# surprise), trained after exploration chunks 1, 3, 6, 10, ... for at most 100 epochs with an
# 80/20 validation split and early stopping.
STAX = dict(descriptor="learned", ae_kind="stax", ae_frames=5, ae_schedule="growing", ae_epochs=100,
            ae_validation=0.2, selection="nsga_surprise")
STAX_ALT = {**STAX, "selection": "alternate"}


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
        Entry("taxons", "TAXONS: NS in an autoencoder's code of the final frame, novelty or surprise each generation",
              NoveltySearch, NSConfig, TAXONS),
        Entry("taxo_n", "TAXO-N: TAXONS selecting on novelty only", NoveltySearch, NSConfig,
              {**TAXONS, "selection": "novelty"}),
        Entry("taxo_s", "TAXO-S: TAXONS selecting on surprise only", NoveltySearch, NSConfig,
              {**TAXONS, "selection": "surprise"}),
        Entry("nt", "NT: TAXONS' novelty with an untrained, random autoencoder", NoveltySearch, NSConfig,
              {**TAXONS, "selection": "novelty", "ae_train": False}),
        Entry("stax", "STAX (= STAX_multi): SERENE exploring in a learned space of 5 frames, NSGA-II on (novelty, surprise)",
              Serene, SereneConfig, STAX),
        Entry("stax_single", "STAX_single: STAX with the final frame only", Serene, SereneConfig, {**STAX, "ae_frames": 1}),
        Entry("stax_alt_multi", "STAX-ALT_multi: STAX with TAXONS' novelty/surprise alternation instead of NSGA-II",
              Serene, SereneConfig, STAX_ALT),
        Entry("stax_alt_single", "STAX-ALT_single: STAX-ALT with the final frame only", Serene, SereneConfig,
              {**STAX_ALT, "ae_frames": 1}),
        Entry("stax_nt", "STAX-NT: STAX with an untrained, random autoencoder", Serene, SereneConfig,
              {**STAX, "ae_train": False}),
        Entry("stax_nt_reset", "STAX-NT_reset: STAX re-randomising its untrained autoencoder at each training time",
              Serene, SereneConfig, {**STAX, "ae_train": False, "ae_reset": True}),
        Entry("stax_reset", "STAX_reset: STAX re-initialising its autoencoder before each training", Serene,
              SereneConfig, {**STAX, "ae_reset": True}),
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


def functions(name: str, env, budget: int, **overrides):
    """The pure pair `(init, step)` of a named algorithm: `init(key) -> State` and
    `step(State) -> (State, Metrics)`; `jax.jit(step)` runs one step (a generation, or a SERENE /
    STAX chunk with its training) and `jax.vmap` of either runs many seeds in one call."""
    algo = make(name, env, budget, **overrides)
    return algo.init, algo.step


def names() -> list[str]:
    return sorted(REGISTRY)
