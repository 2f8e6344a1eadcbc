"""MAP-Elites and CMA-ME on the 50x50 grid over the ground-truth descriptor.

ME: each generation draws `batch_size` = 100 parents uniformly from the filled cells, mutates
them (sigma = 0.05 on every gene) and stores each offspring in its cell if the cell is empty or
its reward is >= the elite's; the initial random batch is stored too.

CMA-ME: `n_emitters` CMA-ES "optimizing" emitters (evosax, minimising -reward) started from the
initial random genomes (which are not stored), step size 0.5. The authors' implementation runs
100 emitters of population 6, one emitter per iteration; here every step advances all emitters
at once (one rollout call of n_emitters x 6 genomes). An emitter that stores none of its
solutions restarts from a uniformly drawn elite. The thesis text's setting (Fontaine et al.)
is `--set n_emitters=15 --set emitter_pop=37`.
"""
from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp

from envs.base import evaluate
from qdjax import genome, grid
from qdjax.config import check_choice, check_int, fail
from qdjax.population import Individuals, Progress, empty_progress, take


@dataclasses.dataclass(frozen=True)
class MEConfig:
    budget: int
    emitter: str = "mutation"  # "mutation" (ME) or "cma" (CMA-ME)
    batch_size: int = 100  # ME offspring per generation (and initial batch)
    sigma: float = 0.05  # ME mutation
    n_emitters: int = 100  # CMA-ME
    emitter_pop: int = 6  # CMA-ME lambda
    cma_sigma0: float = 0.5
    genome_low: float = genome.DEFAULT_BOUNDS[0]
    genome_high: float = genome.DEFAULT_BOUNDS[1]

    @property
    def initial_size(self) -> int:
        return self.batch_size if self.emitter == "mutation" else self.n_emitters

    @property
    def step_size(self) -> int:
        return self.batch_size if self.emitter == "mutation" else self.n_emitters * self.emitter_pop

    @property
    def n_steps(self) -> int:
        return math.ceil((self.budget - self.initial_size) / self.step_size)

    def validate(self) -> "MEConfig":
        check_choice("emitter", self.emitter, ("mutation", "cma"))
        for name in ("batch_size", "n_emitters", "emitter_pop"):
            check_int(name, getattr(self, name), 2 if name == "emitter_pop" else 1)
        check_int("budget", self.budget, 1)
        if self.budget < self.initial_size + self.step_size:
            fail("budget", self.budget, f"must cover the initial batch and one step (>= {self.initial_size + self.step_size})")
        for name in ("sigma", "cma_sigma0"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                fail(name, v, "must be a finite number > 0")
        if not self.genome_low < self.genome_high:
            fail("genome_low", self.genome_low, f"must be < genome_high ({self.genome_high})")
        return self


@flax.struct.dataclass
class MEState:
    key: jax.Array
    grid: grid.GridArchive  # of Individuals
    progress: Progress
    cma: object  # evosax CMA-ES states of the emitters (None for ME)


@flax.struct.dataclass
class MEMetrics:
    evaluations: jax.Array
    coverage: jax.Array
    coverage_all: jax.Array
    archive_size: jax.Array  # filled cells
    max_reward: jax.Array
    rewarded: jax.Array


class MAPElites:
    """ME and CMA-ME: init(key) -> MEState, step(state) -> (state, metrics)."""

    def __init__(self, env, config: MEConfig):
        self.env = env
        self.config = config = config.validate()
        self.bounds = (config.genome_low, config.genome_high)
        if config.emitter == "cma":
            from evosax.algorithms import CMA_ES

            self.es = CMA_ES(population_size=config.emitter_pop, solution=jnp.zeros(env.controller.genome_size))
            self.es_params = self.es.default_params.replace(std_init=jnp.float32(config.cma_sigma0))

    @property
    def n_steps(self) -> int:
        return self.config.n_steps

    def evaluate(self, genomes) -> Individuals:
        r = evaluate(self.env, genomes)
        return Individuals(genome=genomes, descriptor=r.descriptor, point=r.descriptor, reward=r.reward, area=r.area)

    def _insert(self, archive, batch: Individuals, mask):
        lo, hi = self.env.descriptor_low, self.env.descriptor_high
        return grid.insert(archive, batch, batch.point, lambda d: d.reward, mask, lo, hi)

    def init(self, key) -> MEState:
        c = self.config
        key, k_g, k_cma = jax.random.split(key, 3)
        first = self.evaluate(genome.random_genomes(k_g, c.initial_size, self.env.controller.genome_size, self.bounds))
        archive = grid.empty_grid_archive(take(first, 0), len(self.env.descriptor_low))
        ones = jnp.ones((c.initial_size,), bool)
        cma = None
        if c.emitter == "mutation":
            archive, _ = self._insert(archive, first, ones)
        else:  # the initial genomes only seed the emitters, as in the authors' code
            keys = jax.random.split(k_cma, c.n_emitters)
            cma = jax.vmap(self.es.init, in_axes=(0, 0, None))(keys, first.genome, self.es_params)
            # evosax leaves some scalars weak-typed; a checkpoint cannot restore that, and the
            # resumed program's signature would differ (a recompilation).
            cma = jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), cma)
        return MEState(key=key, grid=archive, progress=empty_progress(self.env).record(self.env, first, ones), cma=cma)

    def _parents(self, key, archive, n):
        filled = archive.filled
        cells = jax.random.choice(key, filled.shape[0], (n,), p=filled / jnp.maximum(filled.sum(), 1))
        return archive.data.genome[cells]

    def step(self, s: MEState):
        c = self.config
        key, k_par, k_mut, k_ask, k_tell, k_restart = jax.random.split(s.key, 6)
        valid = jnp.arange(c.step_size) < c.budget - s.progress.evaluations
        if c.emitter == "mutation":
            children = genome.mutate(k_mut, self._parents(k_par, s.grid, c.batch_size), c.sigma, bounds=self.bounds)
            batch = self.evaluate(children)
            archive, _ = self._insert(s.grid, batch, valid)
            cma = None
        else:
            e, lam = c.n_emitters, c.emitter_pop
            asked, cma = jax.vmap(self.es.ask, in_axes=(0, 0, None))(jax.random.split(k_ask, e), s.cma, self.es_params)
            solutions = jnp.clip(asked, self.bounds[0], self.bounds[1])
            batch = self.evaluate(solutions.reshape(e * lam, -1))
            archive, stored = self._insert(s.grid, batch, valid)
            ok = valid.reshape(e, lam)
            fitness = jnp.where(ok, -batch.reward.reshape(e, lam), jnp.inf)
            told, _ = jax.vmap(self.es.tell, in_axes=(0, 0, 0, 0, None))(jax.random.split(k_tell, e), solutions, fitness,
                                                                         cma, self.es_params)
            # An emitter that stored nothing restarts from an elite drawn uniformly.
            restart = ~stored.reshape(e, lam).any(axis=1) & ok.any(axis=1)
            fresh = jax.vmap(self.es.init, in_axes=(0, 0, None))(jax.random.split(k_restart, e),
                                                                 self._parents(k_par, archive, e), self.es_params)
            cma = jax.tree.map(lambda a, b: jnp.where(restart.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), fresh, told)
        new = MEState(key=key, grid=archive, progress=s.progress.record(self.env, batch, valid), cma=cma)
        return new, self.metrics(new)

    def metrics(self, s: MEState) -> MEMetrics:
        p = s.progress
        return MEMetrics(evaluations=p.evaluations, coverage=grid.coverage(p.coverage_grid),
                         coverage_all=grid.coverage(p.all_grid), archive_size=s.grid.count, max_reward=p.max_reward,
                         rewarded=p.rewarded)

    def archives(self, s: MEState):
        compact = grid.compact if s.grid.filled.ndim == 1 else jax.vmap(grid.compact)
        return {"grid": compact(s.grid)}
