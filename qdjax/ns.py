"""Novelty Search and its relatives (PNS, RNS, NS_multi, RS, MOO-NR, TAXONS and its ablations)
as one configurable search.

A generation: every parent of the population (M = 100) gets m = 2 mutated offspring; the
offspring are evaluated; the novelty of parents and offspring is measured against parents,
offspring and the novelty archive (k = 15); N_Q = 5 offspring join the archive (chosen at random,
or the most novel); the M most novel of parents and offspring survive ((mu + lambda)
truncation). Random search instead draws a fresh population each generation and archives 5 of
it at random. `init` evaluates the initial population; `step` runs one generation. The budget is
exact: the last generation evaluates only what is left, the rest of it is masked out.

Survivors are chosen by `selection`: novelty truncation; NSGA-II on (novelty, reward) (MOO-NR);
and, with a learned descriptor (an autoencoder's codes of rendered frames, `qdjax.learned`),
surprise truncation (TAXO-S), TAXONS' random alternation of novelty and surprise, or NSGA-II on
(novelty, surprise). TAXONS trains its autoencoder every `ae_interval` generations on the
frames of the offspring of the last `ae_interval` generations and of the archive, then
re-encodes the population and the archive.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from envs.base import accelerator_unroll, evaluate
from qdjax import archive as archive_lib
from qdjax import autoencoder as ae_lib
from qdjax import descriptors, genome, grid, learned, novelty
from qdjax.config import check_choice, check_int, fail, per_backend
from qdjax.population import Individuals, Progress, concat, empty_progress, take, top_indices
from qdjax.selection import nsga2_select

SELECTIONS = ("novelty", "nsga_reward", "surprise", "alternate", "nsga_surprise")
NEEDS_SURPRISE = ("surprise", "alternate", "nsga_surprise")


@dataclasses.dataclass(frozen=True)
class NSConfig:
    budget: int
    pop_size: int = 100  # M
    offspring_per_parent: int = 2  # m
    k: int = 15  # nearest neighbours for novelty
    archive_per_gen: int = 5  # N_Q
    archive_policy: str = "random"  # "random" (SERENE/STAX) or "best" (TAXONS ICRA)
    search: str = "novelty"  # "novelty", or "random" for random search (RS)
    selection: str = "novelty"  # survivors: "novelty" truncation, or "nsga_reward" (NSGA-II on novelty, reward: MOO-NR)
    descriptor: str = "ground_truth"  # see qdjax.descriptors
    n_points: int = 5  # samples along the trajectory for descriptor="multi_point"
    random_dim: int = 10  # RNS descriptor size
    sigma: float = 0.05  # mutation std (SERENE/STAX text: 0.5)
    gene_prob: float = 1.0  # per-gene mutation probability (TAXONS: 0.2)
    agent_prob: float = 1.0  # per-genome mutation probability (TAXONS: 0.9)
    genome_low: float = genome.DEFAULT_BOUNDS[0]
    genome_high: float = genome.DEFAULT_BOUNDS[1]
    # Learned descriptors (descriptor="learned"):
    ae_kind: str = "stax"  # autoencoder architecture: "taxons" or "stax"
    ae_frames: int = 1  # frames per rollout; 1 = the final frame, 5 = STAX's samples
    ae_train: bool = True  # False: an untrained, randomly initialised AE (NT)
    ae_reset: bool = False  # re-initialise the AE at each training time (the _reset ablations)
    ae_schedule: str = "every"  # "every" ae_interval steps, or "growing" (after steps 1, 3, 6, 10, ...)
    ae_interval: int = 30
    ae_epochs: int = 5  # epochs per training (at most, with validation)
    ae_validation: float = 0.0  # share held out for early stopping (STAX: 0.2)
    novelty_warmup: int = 30  # generations of novelty only before selection="alternate" starts
    # Env steps per iteration of the compiled rollout loop: fewer, larger iterations cut the
    # per-iteration launch cost that bounds small batches on a GPU, but multiply the program that
    # is compiled. 0 = automatic (see with_automatic_unroll).
    unroll: int = 0

    @property
    def learned(self) -> bool:
        return self.descriptor == "learned"

    @property
    def offspring_size(self) -> int:
        """Evaluations per generation (lambda)."""
        return self.pop_size if self.search == "random" else self.pop_size * self.offspring_per_parent

    @property
    def n_generations(self) -> int:
        return math.ceil((self.budget - self.pop_size) / self.offspring_size)

    @property
    def archive_capacity(self) -> int:
        return self.archive_per_gen * self.n_generations

    def validate(self) -> "NSConfig":
        check_int("pop_size", self.pop_size, 1)
        check_int("offspring_per_parent", self.offspring_per_parent, 1)
        check_choice("search", self.search, ("novelty", "random"))
        check_choice("descriptor", self.descriptor, descriptors.DESCRIPTOR_SPACES)
        check_choice("archive_policy", self.archive_policy, ("random", "best"))
        check_choice("selection", self.selection, SELECTIONS)
        if self.selection in NEEDS_SURPRISE and not self.learned:
            fail("selection", self.selection, "needs a learned descriptor (descriptor=learned) for the surprise")
        if self.learned:
            check_choice("ae_kind", self.ae_kind, ae_lib.KINDS)
            check_int("ae_frames", self.ae_frames, 1)
            check_choice("ae_schedule", self.ae_schedule, ("every", "growing"))
            check_int("ae_interval", self.ae_interval, 1)
            check_int("ae_epochs", self.ae_epochs, 1)
            check_int("novelty_warmup", self.novelty_warmup, 0)
            if not 0.0 <= self.ae_validation < 1.0:
                fail("ae_validation", self.ae_validation, "must be a fraction in [0, 1)")
        check_int("budget", self.budget, 1)
        one_generation = self.pop_size + self.offspring_size
        if self.budget < one_generation:
            fail("budget", self.budget, f"must cover the initial population and one generation (>= {one_generation})")
        check_int("archive_per_gen", self.archive_per_gen, 1)
        if self.archive_per_gen > self.offspring_size:
            fail("archive_per_gen", self.archive_per_gen, f"must be <= the offspring per generation ({self.offspring_size})")
        check_int("k", self.k, 1)
        reference = self.pop_size + self.offspring_size
        if self.search == "novelty" and self.k >= reference:
            fail("k", self.k, f"must be < the smallest reference set, population + offspring = {reference}")
        check_int("n_points", self.n_points, 1)
        check_int("random_dim", self.random_dim, 1)
        if not (isinstance(self.sigma, (int, float)) and self.sigma > 0 and math.isfinite(self.sigma)):
            fail("sigma", self.sigma, "must be a finite number > 0")
        for name in ("gene_prob", "agent_prob"):
            p = getattr(self, name)
            if not (isinstance(p, (int, float)) and 0.0 < p <= 1.0):
                fail(name, p, "must be a probability in (0, 1]")
        if not self.genome_low < self.genome_high:
            fail("genome_low", self.genome_low, f"must be < genome_high ({self.genome_high})")
        check_int("unroll", self.unroll, 0)
        return self

    def with_automatic_unroll(self, env) -> "NSConfig":
        """`unroll=0` resolved for `env`: 1 on a CPU (unrolling only grows the program), the env's
        `accelerator_unroll` elsewhere (1 unless measured to pay: at 4, STAX on Curling took 341 s
        to compile on an H100, for rollouts 2 % faster)."""
        return self if self.unroll else dataclasses.replace(self, unroll=per_backend(1, accelerator_unroll(env)))


@flax.struct.dataclass
class NSState:
    key: jax.Array
    population: Individuals
    novelty: jax.Array  # (M,) novelty of the population when it was selected
    archive: archive_lib.Archive  # of Individuals
    progress: Progress
    generation: jax.Array
    learner: Any = None  # learned.Learner: the autoencoder, its schedule and its recent frames


@flax.struct.dataclass
class Metrics:
    evaluations: jax.Array
    coverage: jax.Array  # % of the grid reached by exploration evaluations
    coverage_all: jax.Array  # % of the grid reached by all evaluations
    archive_size: jax.Array
    mean_novelty: jax.Array
    max_reward: jax.Array  # (A,)
    rewarded: jax.Array  # (A,)
    archive_coverage: jax.Array  # % of the grid reached by the archive's final points (TAXONS' metric)


@flax.struct.dataclass
class LearnedMetrics(Metrics):
    mean_surprise: jax.Array = 0.0
    ae_trainings: jax.Array = 0
    ae_epochs: jax.Array = 0  # of the last training
    ae_loss: jax.Array = 0.0  # last training epoch's loss
    ae_validation: jax.Array = 0.0  # last validation error (0 without validation)


def learned_metrics(learner, population: Individuals) -> dict[str, jax.Array]:
    """The LearnedMetrics fields: the population's surprise and the autoencoder's last training."""
    st = learner.status
    return dict(mean_surprise=population.surprise.mean(), ae_trainings=st.trainings, ae_epochs=st.epochs,
                ae_loss=st.loss, ae_validation=st.validation)


class NoveltySearch:
    """init(key) -> NSState and step(NSState) -> (NSState, Metrics) for one NSConfig and env."""

    def __init__(self, env, config: NSConfig):
        self.env = env
        self.config = c = config.validate().with_automatic_unroll(env)
        if c.learned:
            self.space = learned.LearnedSpace(env, c.ae_kind, c.ae_frames)
            self.descriptor_size = self.space.descriptor_size
            self.n_samples = c.ae_frames
        else:
            self.space = None
            self.descriptor_size = descriptors.descriptor_size(c.descriptor, env, c.n_points, c.random_dim)
            self.n_samples = descriptors.n_samples(c.descriptor, c.n_points)

    @property
    def n_steps(self) -> int:
        return self.config.n_generations

    def evaluate(self, key, genomes, learner=None) -> Individuals:
        """Roll out and describe a batch of genomes (with the learner's autoencoder if learned)."""
        c = self.config
        rollout = evaluate(self.env, genomes, n_samples=self.n_samples, with_render=c.learned, unroll=c.unroll)
        if c.learned:
            desc, surprise = self.space.describe(learner.ae, rollout.render_states)
            return Individuals(genome=genomes, descriptor=desc, point=rollout.descriptor, reward=rollout.reward,
                               area=rollout.area, render_states=rollout.render_states, surprise=surprise)
        return Individuals(
            genome=genomes,
            descriptor=descriptors.describe(c.descriptor, key, rollout, genomes, c.random_dim),
            point=rollout.descriptor,
            reward=rollout.reward,
            area=rollout.area,
        )

    def init_learner(self, key):
        c = self.config
        frames = c.ae_interval * c.offspring_size if c.ae_schedule == "every" else 0
        return learned.init_learner(self.space, key, frames, self.env.render_state_size)

    def _random_genomes(self, key, n: int):
        return genome.random_genomes(key, n, self.env.controller.genome_size, (self.config.genome_low, self.config.genome_high))

    def init(self, key) -> NSState:
        c = self.config
        key, k_genomes, k_desc = jax.random.split(key, 3)
        learner = self.init_learner(jax.random.fold_in(key, 1)) if c.learned else None
        population = self.evaluate(k_desc, self._random_genomes(k_genomes, c.pop_size), learner)
        example = take(population, 0)
        return NSState(
            key=key,
            population=population,
            novelty=jnp.zeros((c.pop_size,), jnp.float32),
            archive=archive_lib.empty_archive(example, c.archive_capacity),
            progress=empty_progress(self.env).record(self.env, population, jnp.ones((c.pop_size,), bool)),
            generation=jnp.int32(0),
            learner=learner,
        )

    def breed(self, key, population: Individuals):
        """Offspring genomes (lambda, n): m mutants per parent, or fresh genomes for random search."""
        c = self.config
        if c.search == "random":
            return self._random_genomes(key, c.offspring_size)
        parents = jnp.repeat(population.genome, c.offspring_per_parent, axis=0)
        return genome.mutate(key, parents, c.sigma, c.gene_prob, c.agent_prob, (c.genome_low, c.genome_high))

    def select(self, key, population: Individuals, offspring: Individuals, valid, archive, extra_reference=None,
               generation=0):
        """Novelty of parents and offspring against parents + offspring + archive (+ an extra
        masked reference set, e.g. SERENE's reward archive), the offspring to archive, and the
        survivors. Returns (survivor indices into parents ++ offspring, their novelty,
        archive picks and whether each pick is valid)."""
        c = self.config
        m = population.genome.shape[0]
        lam = offspring.genome.shape[0]
        if c.search == "random":
            picks, picks_ok = top_indices(jax.random.uniform(key, (lam,)), valid, c.archive_per_gen)
            return m + jnp.arange(c.pop_size), jnp.zeros((c.pop_size,), jnp.float32), picks, picks_ok
        candidates = concat(population, offspring)
        cand_mask = jnp.concatenate([jnp.ones((m,), bool), valid])
        refs, ref_masks = [candidates.descriptor, archive.data.descriptor], [cand_mask, archive.mask]
        if extra_reference is not None:
            refs.append(extra_reference[0])
            ref_masks.append(extra_reference[1])
        nov = novelty.knn_novelty(candidates.descriptor, jnp.concatenate(refs), jnp.concatenate(ref_masks), c.k)
        # The archive draw keeps the key itself, so runs without a learned criterion are unchanged.
        k_arch, k_crit = key, jax.random.fold_in(key, 1)
        score = self.criterion(k_crit, nov, candidates, generation)
        arch_scores = jax.random.uniform(k_arch, (lam,)) if c.archive_policy == "random" else score[m:]
        picks, picks_ok = top_indices(arch_scores, valid, c.archive_per_gen)
        if c.selection == "nsga_reward":
            survivors, _ = nsga2_select(jnp.stack([nov, candidates.reward], -1), cand_mask, c.pop_size)
        elif c.selection == "nsga_surprise":
            survivors, _ = nsga2_select(jnp.stack([nov, candidates.surprise], -1), cand_mask, c.pop_size)
        else:
            survivors, _ = top_indices(score, cand_mask, c.pop_size)
        return survivors, nov[survivors], picks, picks_ok

    def criterion(self, key, nov, candidates: Individuals, generation):
        """The score of truncation and of archive="best": novelty, surprise, or TAXONS' coin
        flip between them each generation (novelty only during the warm-up)."""
        c = self.config
        if c.selection == "surprise":
            return candidates.surprise
        if c.selection == "alternate":
            use_surprise = (generation >= c.novelty_warmup) & (jax.random.uniform(key) < 0.5)
            return jnp.where(use_surprise, candidates.surprise, nov)
        return nov

    def step(self, state: NSState) -> tuple[NSState, Metrics]:
        """One generation; the last one of a run evaluates only what is left of the budget."""
        c = self.config
        key, k_gen, k_desc, k_sel = jax.random.split(state.key, 4)
        valid = jnp.arange(c.offspring_size) < c.budget - state.progress.evaluations
        offspring = self.evaluate(k_desc, self.breed(k_gen, state.population), state.learner)
        survivors, nov, picks, picks_ok = self.select(k_sel, state.population, offspring, valid, state.archive,
                                                      generation=state.generation)
        new_state = NSState(
            key=key,
            population=take(concat(state.population, offspring), survivors),
            novelty=nov,
            archive=archive_lib.add(state.archive, take(offspring, picks), picks_ok),
            progress=state.progress.record(self.env, offspring, valid),
            generation=state.generation + 1,
            learner=state.learner,
        )
        if c.learned:
            new_state = self._learn(new_state, offspring, valid, jax.random.fold_in(key, 7))
        return new_state, self.metrics(new_state)

    def _learn(self, s: NSState, offspring: Individuals, valid, key) -> NSState:
        """Remember the offspring's frames; when training is due, train on them and the
        archive's, then re-encode the population and the archive."""
        c = self.config
        learner = learned.remember(s.learner, offspring.render_states, valid)
        rs = jnp.concatenate([learner.frames, s.archive.data.render_states])
        mask = jnp.concatenate([learner.frames_mask, s.archive.mask])
        stored = [(s.population, jnp.ones(s.novelty.shape, bool)), (s.archive.data, s.archive.mask)]
        learner, (population, archive_data) = learned.update(self.space, c, learner, key, rs, mask, stored)
        return s.replace(learner=learner, population=population, archive=s.archive.replace(data=archive_data))

    def metrics(self, state: NSState) -> Metrics:
        p = state.progress
        a = state.archive
        base = dict(
            evaluations=p.evaluations,
            coverage=grid.coverage(p.coverage_grid),
            coverage_all=grid.coverage(p.all_grid),
            archive_size=a.count,
            mean_novelty=state.novelty.mean(),
            max_reward=p.max_reward,
            rewarded=p.rewarded,
            archive_coverage=grid.coverage(grid.mark(grid.empty_grid(a.data.point.shape[-1]), a.data.point, a.mask,
                                                     self.env.descriptor_low, self.env.descriptor_high)),
        )
        if not self.config.learned:
            return Metrics(**base)
        return LearnedMetrics(**base, **learned_metrics(state.learner, state.population))

    def archives(self, state: NSState) -> dict[str, Any]:
        """Named archives to save: {name: Archive of Individuals}."""
        return {"archive": state.archive}
