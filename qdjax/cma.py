"""CMA-ME's exploitation: CMA-ES "optimizing" emitters that store into MAP-Elites' grid.

One emitter per genome of the initial population (100 in the authors' code, which does not
store them: the grid archive's `initial` is off), each a CMA-ES (evosax, minimising -reward)
with initial step size `sigma0` = 0.5 and population `population` = 6. A chunk is one
iteration: every emitter asks `population` genomes (clipped to the genome bounds), they are
evaluated in one call and offered to the grid, and each emitter is told their rewards; an
emitter that stored none of its solutions restarts from an elite drawn uniformly. The authors'
implementation runs one emitter per iteration; here all advance in lockstep. The thesis text's
setting (Fontaine et al.) is 15 emitters of population 37 (`--set generation.population=15
--set exploitation.population=37`).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from qdjax.config import check_int, check_number, fail, setting
from qdjax.exploitation import Exploitation, Request
from qdjax.individuals import flatten

ITERATE = 0


@flax.struct.dataclass
class CMAState:
    cma: Any  # evosax CMA-ES states, one per emitter (leading axis)


@functools.lru_cache(maxsize=None)
def _strategy(population: int, genome_size: int, sigma0: float):
    from evosax.algorithms import CMA_ES

    # Concrete arrays even when first asked inside a trace: the strategy is cached.
    with jax.ensure_compile_time_eval():
        es = CMA_ES(population_size=population, solution=jnp.zeros(genome_size))
        return es, es.default_params.replace(std_init=jnp.float32(sigma0))


@dataclasses.dataclass(frozen=True)
class CMAEmitters(Exploitation):
    kind = "cma"
    summary = "CMA-ES optimizing emitters, one per initial genome, storing into the grid (CMA-ME)"
    phases = ("cma_iteration",)
    population: int = setting(6, "lambda, genomes each emitter asks per iteration")
    sigma0: float = setting(0.5, "initial step size of each CMA-ES")

    def validate(self, name: str) -> None:
        check_int(f"{name}.population", self.population, 2)
        check_number(f"{name}.sigma0", self.sigma0, 0.0, low_open=True)

    def check(self, search) -> None:
        if search.archive_policy.kind != "grid":
            fail("archive", search.archive_policy.kind, "CMA emitters store into MAP-Elites' grid: needs archive=grid")
        if search.scheduler.explores:
            fail("scheduler", search.scheduler.kind, "CMA emitters run with scheduler=exploit (no exploration chunks)")

    def strategy(self, search):
        return _strategy(self.population, search.task.genome_size, float(self.sigma0))

    def chunk_evaluations(self, search) -> int:
        return search.pop_size * self.population

    def init(self, search, example) -> CMAState:
        es, params = self.strategy(search)
        n = search.pop_size
        cma = jax.vmap(es.init, in_axes=(0, 0, None))(jax.random.split(jax.random.key(0), n),
                                                       jnp.zeros((n, search.task.genome_size)), params)
        return CMAState(cma=_strong(cma))

    def after_init(self, search, s, key):
        """The initial genomes are the emitters' means."""
        es, params = self.strategy(search)
        keys = jax.random.split(key, search.pop_size)
        cma = jax.vmap(es.init, in_axes=(0, 0, None))(keys, s.population.genome, params)
        return s.replace(exploitation=CMAState(cma=_strong(cma)))

    def has_work(self, xs):
        return jnp.bool_(True)

    def begin(self, search, s):
        return search.set_exploit_phase(s, ITERATE)

    def request(self, search, s, phase: int) -> Request:
        es, params = self.strategy(search)
        e, lam = search.pop_size, self.population
        _, _, k_mut, k_ask, _, _ = jax.random.split(s.key, 6)
        asked, cma = jax.vmap(es.ask, in_axes=(0, 0, None))(jax.random.split(k_ask, e), s.exploitation.cma, params)
        solutions = jnp.clip(asked, search.bounds[0], search.bounds[1])
        valid = (jnp.arange(e * lam) < s.control.left).reshape(e, lam)
        return Request(solutions, valid, k_mut, aux=cma)

    def absorb(self, search, s, phase: int, request: Request, batch):
        es, params = self.strategy(search)
        e, lam = search.pop_size, self.population
        key, k_par, _, _, k_tell, k_restart = jax.random.split(s.key, 6)
        ok = request.valid
        flat = flatten(batch, 2)
        archive, stored = search.archive_policy.insert(search.task, s.archive, flat, ok.reshape(-1))
        fitness = jnp.where(ok, -batch.reward, jnp.inf)
        told, _ = jax.vmap(es.tell, in_axes=(0, 0, 0, 0, None))(jax.random.split(k_tell, e), request.genomes, fitness,
                                                                request.aux, params)
        # An emitter that stored nothing restarts from an elite drawn uniformly.
        restart = ~stored.reshape(e, lam).any(axis=1) & ok.any(axis=1)
        fresh = jax.vmap(es.init, in_axes=(0, 0, None))(jax.random.split(k_restart, e),
                                                        search.archive_policy.sample(k_par, archive, e), params)
        cma = jax.tree.map(lambda a, b: jnp.where(restart.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), fresh, told)
        s = s.replace(key=key, archive=archive, exploitation=CMAState(cma=cma),
                      progress=s.progress.record(search.task, flat, ok.reshape(-1)),
                      control=s.control.replace(left=s.control.left - ok.sum(dtype=jnp.int32)))
        return search.set_exploit_phase(s, self.DONE)

    def run_chunk(self, search, s):
        return search.evaluate_phase(s, ITERATE)


def _strong(tree):
    # evosax leaves some scalars weak-typed; a checkpoint cannot restore that, and the resumed
    # program's signature would differ (a recompilation).
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), tree)
