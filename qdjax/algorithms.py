"""The registry: every named algorithm of the thesis as a composition of parts.

Each entry reads as the thesis' definition of the method — a descriptor space, an exploration
selection, an archive policy, an exploitation and a scheduler (plus the variation and the
generation's sizes, which default to the authors' NS: M = 100, m = 2, k = 15, sigma = 0.05).
`make(name, task, budget, **overrides)` returns a `qdjax.search.Search`: `init(key) -> state`,
`step(state) -> (state, metrics)`, `ask`/`tell`, `metrics`, `archives`, `n_steps`. Names are the
thesis names in lower case with `_` for `-`; `qdjax show NAME` prints a composition.

Two code bases stand behind the thesis. The TAXONS chapter's runs come from the ICRA 2020 code
(GPaolo/taxons, read at commit 8d00ac5d, the last restructuring: core/rnd_qd.py,
core/utils/optimizer.py, core/evolution/agents.py, core/metrics/ae.py, baselines/): `taxons`,
`taxo_n`, `taxo_s`, `nt` and the chapter's baselines `ns_icra`, `pns_icra`, `rns_icra`, `rs_icra`
use its loop (`selection.ReplaceWorst`, `archive.Best(once=True)`, one offspring per agent), its
agents' mutation (`genome.Gaussian(genes="controller")`) and, on the command line, its
controllers: an entry's `env_defaults` (`controller_kind="taxons"` on HardMaze and Billiard) are
applied by `qdjax run` to environments that have the setting, unless `--set env.KEY=...` says
otherwise (`env_params(name, env_name)`; in Python pass them to `envs.make_env` yourself). The
other chapters ran the STAX code base (GPaolo/STAX): NS and its relatives, SERENE and STAX.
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
from qdjax.selection import NSGA2, Alternate, FromArchive, Keep, Novelty, Offspring, ReplaceWorst

NS = SearchConfig(descriptor=GroundTruth(), selection=Novelty(), archive=Random(per_generation=5),
                  scheduler=EveryGeneration())

# The TAXONS chapter's loop (the ICRA code, core/utils/optimizer.py and core/rnd_qd.py): 100
# agents, every one re-evaluated each generation (its one offspring: itself, mutated with
# p = 0.9); novelty against the re-evaluated population (self excluded) and the archive; the 5
# best by the generation's criterion archived (unless unchanged since archived) and copied over
# the 5 worst; the initial population is generation 0. Mutation as the code's agents: each
# weight and bias with p = 0.2, sigma 0.05, weights clipped, biases not (DMP agents: every
# parameter, unclipped), the action length always.
ICRA = dataclasses.replace(
    NS, selection=ReplaceWorst(criterion_kind="novelty", copies=5), archive=Best(per_generation=5, once=True),
    variation=Gaussian(sigma=0.05, gene_prob=0.2, agent_prob=0.9, genes="controller"),
    generation=Sizes(population=100, offspring_per_parent=1))
#: Environment settings of the TAXONS chapter's runs: the ICRA code's agents.
ICRA_ENV = {"controller_kind": "taxons"}

# TAXONS (ICRA 2020): the ICRA loop in the code of the ICRA autoencoder of the final frame,
# trained after generations 30, 60, ... for 5 epochs on the frames since the last training and
# the archive; novelty or surprise each generation (novelty only for the first 30).
TAXONS_SPACE = Learned(autoencoder="taxons", frames=1, schedule="every", interval=30, unit="generation", epochs=5,
                       data=("recent", "archive"))
TAXONS = dataclasses.replace(ICRA, descriptor=TAXONS_SPACE, selection=ReplaceWorst(criterion_kind="alternate", warmup=30))

SERENE = dataclasses.replace(NS, exploitation=ElitistEmitters(), scheduler=Alternating(chunk_size=1000))

# STAX: SERENE exploring in the STAX autoencoder's codes of 5 frames, NSGA-II on (novelty,
# surprise); trained after exploration chunks 1, 3, 6, 10, ... for at most 101 epochs (the code's
# `while epoch <= max_training_epochs = 100` with the increment first, as TAXONS_STAX below) with
# an 80/20 validation split and early stopping, on the archives, the population and the offspring.
STAX_SPACE = Learned(autoencoder="stax", frames=5, schedule="growing", unit="chunk", epochs=101, validation=0.2,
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

# The STAX chapter's TAXONS baseline, as the STAX code runs it (core/searcher.py exp_type
# TAXONS, core/evolvers/taxons.py TaxonsSearch, parameters.py): NS's (mu + lambda) loop with
# 200 offspring, a random archive of 5 per generation and sigma 0.05 on every gene; each
# generation draws novelty or surprise (no warm-up) for truncation; the STAX autoencoder of the
# final frame (samples_per_traj = 1), trained after exploration chunks 1, 3, 6, ... of 1000
# evaluations (the STAX schedule, counted in chunks by the same scheduler as SERENE's, with
# nothing to exploit) for at most 101 epochs (`while epoch <= max_training_epochs = 100`, the
# increment first) with a 20% validation split and early stopping, on archive + population +
# offspring (no reward archive without emitters).
TAXONS_STAX = dataclasses.replace(
    NS, descriptor=dataclasses.replace(STAX_SPACE, frames=1, data=("archive", "population", "offspring")),
    selection=Alternate(warmup=0), scheduler=Alternating(chunk_size=1000))


@dataclasses.dataclass(frozen=True)
class Entry:
    name: str
    thesis_name: str
    summary: str
    config: SearchConfig
    #: Environment settings of the runs behind this entry, applied by `qdjax run` where the
    #: environment has them and the user did not set them.
    env_defaults: tuple[tuple[str, Any], ...] = ()


def _e(name: str, thesis: str, summary: str, config: SearchConfig, env_defaults: dict | None = None) -> Entry:
    return Entry(name, thesis, summary, config, tuple(sorted((env_defaults or {}).items())))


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
    _e("cma_me", "CMA-ME", "MAP-Elites with 100 CMA-ES optimizing emitters (evosax), one advanced per iteration (the authors')",
       dataclasses.replace(NS, archive=Grid(initial=False), exploitation=CMAEmitters(), scheduler=ExploitOnly())),
    _e("moo_nr", "MOO-NR", "NSGA-II on (novelty, reward)",
       dataclasses.replace(NS, selection=NSGA2(objectives=("novelty", "reward")))),
    _e("taxons", "TAXONS", "NS in an autoencoder's code of the final frame, novelty or surprise each generation "
       "(the ICRA loop)", TAXONS, ICRA_ENV),
    _e("taxo_n", "TAXO-N", "TAXONS selecting on novelty only",
       dataclasses.replace(TAXONS, selection=ReplaceWorst(criterion_kind="novelty")), ICRA_ENV),
    _e("taxo_s", "TAXO-S", "TAXONS selecting on surprise only",
       dataclasses.replace(TAXONS, selection=ReplaceWorst(criterion_kind="surprise")), ICRA_ENV),
    _e("nt", "NT", "TAXONS' novelty with an untrained, random autoencoder",
       dataclasses.replace(TAXONS, selection=ReplaceWorst(criterion_kind="novelty"),
                           descriptor=dataclasses.replace(TAXONS_SPACE, train=False)), ICRA_ENV),
    _e("ns_icra", "NS (TAXONS chapter)", "NS on the ground-truth descriptor in the ICRA TAXONS loop", ICRA, ICRA_ENV),
    _e("pns_icra", "PNS (TAXONS chapter)", "PNS (genome as descriptor) in the ICRA TAXONS loop",
       dataclasses.replace(ICRA, descriptor=GenomeDescriptor()), ICRA_ENV),
    _e("rns_icra", "RNS (TAXONS chapter)", "RNS in the ICRA TAXONS loop: a random 10-D descriptor at every evaluation",
       dataclasses.replace(ICRA, descriptor=RandomDescriptor(dim=10)), ICRA_ENV),
    _e("rs_icra", "RS (TAXONS chapter)", "the ICRA code's random search: 5 random agents per generation, all archived",
       dataclasses.replace(NS, selection=Offspring(), archive=Random(per_generation=5),
                           variation=Resample(genes="controller"),
                           generation=Sizes(population=5, offspring_per_parent=1)), ICRA_ENV),
    _e("taxons_stax", "TAXONS (STAX chapter)", "TAXONS as the STAX code runs it: NS's loop, random archive, the STAX "
       "autoencoder of the final frame trained after chunks 1, 3, 6, ...", TAXONS_STAX),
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


def env_params(name: str, env_name: str, given: dict[str, Any] | None = None) -> dict[str, Any]:
    """The environment parameters of a run of `name` on `env_name`: the entry's `env_defaults`
    that the environment has as fields, overridden by `given` (the user's)."""
    import envs

    given = dict(given or {})
    cls = envs.ENVIRONMENTS.get(env_name)
    fields = {f.name for f in dataclasses.fields(cls)} if cls is not None else set()
    return {**{k: v for k, v in resolve(name).env_defaults if k in fields}, **given}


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
