"""The registry: every named algorithm of the thesis as a composition of parts.

Each entry reads as the thesis' definition of the method — a descriptor space, an exploration
selection, an archive policy, an exploitation and a scheduler (plus the variation and the
generation's sizes, which default to the authors' NS: M = 100, m = 2, k = 15, sigma = 0.05).
`make(name, task, budget, **overrides)` returns a `qdjax.search.Search`: `init(key) -> state`,
`step(state) -> (state, metrics)`, `ask`/`tell`, `metrics`, `archives`, `n_steps`. Names are the
thesis names in lower case with `_` for `-`; `qdjax show NAME` prints a composition.
"""
from __future__ import annotations

import dataclasses
from typing import Any

from qdjax import config as config_lib
from qdjax.archive import Best, Grid, Random
from qdjax.cma import CMAEmitters
from qdjax.descriptors import GenomeDescriptor, GroundTruth, Learned, MultiPoint, RandomDescriptor, Signature
from qdjax.elitist import ElitistEmitters
from qdjax.genome import Gaussian, Resample
from qdjax.scheduler import Alternating, EveryGeneration, ExploitOnly
from qdjax.search import Search, SearchConfig, Sizes
from qdjax.selection import NSGA2, Alternate, FromArchive, Keep, Novelty, Offspring, Surprise

NS = SearchConfig(descriptor=GroundTruth(), selection=Novelty(), archive=Random(per_generation=5),
                  scheduler=EveryGeneration())

# TAXONS (ICRA 2020): NS in the code of an autoencoder with BatchNorm of the final frame,
# trained every 30 generations for 5 epochs on the last 30 generations' frames and the archive;
# novelty or surprise each generation (novelty only for 30); the 5 best archived; each gene
# mutated with p = 0.2 in each genome mutated with p = 0.9.
TAXONS = dataclasses.replace(
    NS, descriptor=Learned(autoencoder="taxons", frames=1, schedule="every", interval=30, unit="generation", epochs=5,
                           data=("recent", "archive")),
    selection=Alternate(warmup=30), archive=Best(per_generation=5),
    variation=Gaussian(sigma=0.05, gene_prob=0.2, agent_prob=0.9))

SERENE = dataclasses.replace(NS, exploitation=ElitistEmitters(), scheduler=Alternating(chunk_size=1000))

# STAX: SERENE exploring in the STAX autoencoder's codes of 5 frames, NSGA-II on (novelty,
# surprise); trained after exploration chunks 1, 3, 6, 10, ... for at most 100 epochs with an
# 80/20 validation split and early stopping, on the archives, the population and the offspring.
STAX_SPACE = Learned(autoencoder="stax", frames=5, schedule="growing", unit="chunk", epochs=100, validation=0.2,
                     data=("archive", "reward_archive", "population", "offspring"))
STAX = dataclasses.replace(SERENE, descriptor=STAX_SPACE, selection=NSGA2(objectives=("novelty", "surprise")))
# STAX-ALT alternates as TAXONS does, but without TAXONS' warm-up (the authors' code).
STAX_ALT = dataclasses.replace(STAX, selection=Alternate(warmup=0))
# STAX-NT as the authors' code ran it (STAX serene_taxons.py STAX_NT): its population update
# archives a second time instead, so the population stays the initial one and 2 x 5 random
# offspring are archived per generation (the thesis text: STAX with an untrained autoencoder,
# `--set selection=nsga2 --set selection.objectives=novelty,surprise --set archive.per_generation=5`).
STAX_NT = dataclasses.replace(STAX, descriptor=dataclasses.replace(STAX_SPACE, train=False), selection=Keep(),
                              archive=Random(per_generation=10))
SINGLE = dataclasses.replace(STAX_SPACE, frames=1)


@dataclasses.dataclass(frozen=True)
class Entry:
    name: str
    thesis_name: str
    summary: str
    config: SearchConfig


def _e(name: str, thesis: str, summary: str, config: SearchConfig) -> Entry:
    return Entry(name, thesis, summary, config)


REGISTRY: dict[str, Entry] = {e.name: e for e in [
    _e("ns", "NS", "Novelty Search on the ground-truth descriptor (final position)", NS),
    _e("ns_multi", "NS_multi", "NS on 5 ground-truth points along the trajectory",
       dataclasses.replace(NS, descriptor=MultiPoint(points=5))),
    _e("sign", "SIGN", "NS on the depth-5 signature of the trajectory (62 numbers in 2-D)",
       dataclasses.replace(NS, descriptor=Signature(depth=5))),
    _e("time_sign", "TIME-SIGN", "NS on the depth-5 signature of the trajectory with a time channel (363 in 2-D)",
       dataclasses.replace(NS, descriptor=Signature(depth=5, time=True))),
    _e("sign_k2", "SIGN_K2", "NS on the depth-2 signature of the trajectory (6 numbers in 2-D)",
       dataclasses.replace(NS, descriptor=Signature(depth=2))),
    _e("time_sign_k2", "TIME-SIGN_K2", "NS on the depth-2 signature with a time channel (12 numbers in 2-D)",
       dataclasses.replace(NS, descriptor=Signature(depth=2, time=True))),
    _e("log_sign", "LOG-SIGN", "NS on the depth-5 log-signature of the trajectory (the authors' logsign_bd)",
       dataclasses.replace(NS, descriptor=Signature(depth=5, log=True))),
    _e("time_log_sign", "TIME-LOG-SIGN", "NS on the depth-5 log-signature with a time channel (time_logsign_bd)",
       dataclasses.replace(NS, descriptor=Signature(depth=5, time=True, log=True))),
    _e("pns", "PNS", "NS with the genome as descriptor", dataclasses.replace(NS, descriptor=GenomeDescriptor())),
    _e("rns", "RNS", "NS with a random 10-D descriptor per genome",
       dataclasses.replace(NS, descriptor=RandomDescriptor(dim=10))),
    _e("rs", "RS / RND", "random search: a fresh random population each generation, random archive",
       dataclasses.replace(NS, selection=Offspring(), variation=Resample(),
                           generation=Sizes(population=100, offspring_per_parent=1))),
    _e("me", "ME", "MAP-Elites: parents uniform from a 50x50 grid of the ground-truth descriptor, batch 100",
       dataclasses.replace(NS, selection=FromArchive(), archive=Grid(),
                           generation=Sizes(population=100, offspring_per_parent=1))),
    _e("cma_me", "CMA-ME", "MAP-Elites with CMA-ES optimizing emitters (evosax), all emitters in lockstep",
       dataclasses.replace(NS, archive=Grid(initial=False), exploitation=CMAEmitters(), scheduler=ExploitOnly())),
    _e("moo_nr", "MOO-NR", "NSGA-II on (novelty, reward)",
       dataclasses.replace(NS, selection=NSGA2(objectives=("novelty", "reward")))),
    _e("taxons", "TAXONS", "NS in an autoencoder's code of the final frame, novelty or surprise each generation",
       TAXONS),
    _e("taxo_n", "TAXO-N", "TAXONS selecting on novelty only", dataclasses.replace(TAXONS, selection=Novelty())),
    _e("taxo_s", "TAXO-S", "TAXONS selecting on surprise only", dataclasses.replace(TAXONS, selection=Surprise())),
    _e("nt", "NT", "TAXONS' novelty with an untrained, random autoencoder",
       dataclasses.replace(TAXONS, selection=Novelty(), descriptor=dataclasses.replace(TAXONS.descriptor, train=False))),
    _e("serene", "SERENE", "NS exploration + elitist emitters on the rewards found, alternating chunks", SERENE),
    _e("stax", "STAX (= STAX_multi)", "SERENE exploring in a learned space of 5 frames, NSGA-II on (novelty, surprise)",
       STAX),
    _e("stax_single", "STAX_single", "STAX with the final frame only", dataclasses.replace(STAX, descriptor=SINGLE)),
    _e("stax_alt_multi", "STAX-ALT_multi", "STAX with TAXONS' novelty/surprise alternation instead of NSGA-II",
       STAX_ALT),
    _e("stax_alt_single", "STAX-ALT_single", "STAX-ALT with the final frame only",
       dataclasses.replace(STAX_ALT, descriptor=SINGLE)),
    _e("stax_nt", "STAX-NT", "STAX with an untrained, random autoencoder (as the authors' code ran it)", STAX_NT),
    _e("stax_nt_reset", "STAX-NT_reset", "STAX-NT re-randomising its untrained autoencoder at each training time",
       dataclasses.replace(STAX_NT, descriptor=dataclasses.replace(STAX_SPACE, train=False, reset=True))),
    _e("stax_reset", "STAX_reset", "STAX re-initialising its autoencoder before each training",
       dataclasses.replace(STAX, descriptor=dataclasses.replace(STAX_SPACE, reset=True))),
]}
ALIASES = {"rnd": "rs"}


def resolve(name: str) -> Entry:
    key = ALIASES.get(name, name)
    if key not in REGISTRY:
        valid = sorted(REGISTRY) + [f"{a} (= {t})" for a, t in ALIASES.items()]
        raise ValueError(f"unknown algorithm {name!r}; valid: {', '.join(valid)}")
    return REGISTRY[key]


def configure(name: str, settings: dict[str, Any] | None = None, from_text: bool = False) -> SearchConfig:
    """The composition of a named algorithm with dotted settings applied (not yet validated)."""
    return config_lib.apply_settings(resolve(name).config, settings or {}, from_text=from_text)


def build(name: str, task, budget: int, settings: dict[str, Any] | None = None, from_text: bool = False) -> Search:
    """A named algorithm with dotted settings ({'generation.population': 20}, the command
    line's form; text values when `from_text`), validated as a whole."""
    return Search(configure(name, settings, from_text), task, budget, name=resolve(name).name)


def make(name: str, task, budget: int, **overrides) -> Search:
    """A named algorithm on a task (or environment) and budget. Overrides per part: a part
    value (`selection=NSGA2(...)`), a kind name (`scheduler="ucb"`), a dict of its settings
    (`generation={"population": 20}`, with an optional "kind"), or a top-level setting
    (`unroll=4`)."""
    return build(name, task, budget, config_lib.flatten_overrides(overrides, resolve(name).config))


def functions(name: str, task, budget: int, **overrides):
    """The pure pair `(init, step)` of a named algorithm: `init(key) -> State` and
    `step(State) -> (State, Metrics)`; `jax.jit(step)` runs one step (a generation, or a SERENE /
    STAX chunk with its training) and `jax.vmap` of either runs many seeds in one call."""
    algo = make(name, task, budget, **overrides)
    return algo.init, algo.step


def names() -> list[str]:
    return sorted(REGISTRY)
