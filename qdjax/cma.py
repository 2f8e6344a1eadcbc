"""CMA-ME's exploitation: CMA-ES "optimizing" emitters that store into MAP-Elites' grid.

As the authors' code (SERENE core/evolvers/cma_me.py) does: one emitter per genome of the
initial population (100), which are neither stored nor counted in the coverage (they only seed
the emitters: the grid archive's `initial` is off); each a CMA-ES minimising -reward, with
initial step size `sigma0` = 0.5 and population `population` = 6. An iteration advances the
emitter that has stored the fewest solutions so far (`parallel` = 1; the lowest index among
equals): it asks `population` genomes, they are evaluated and offered to the grid; an emitter
that stored some is told their rewards, one that stored none restarts from an elite drawn
uniformly (with a fresh count). Samples outside the genome bounds are redrawn, as the `cmaes`
package the authors used does (up to 100 times, then clipped; `bounds=clip` clips at once).

The CMA-ES is evosax's (Hansen's defaults), not the `cmaes` package: the same algorithm, not
bit-for-bit the same updates. `parallel = E` advances the E emitters with the fewest stored
together in one rollout call (E = `generation.population`: all of them in lockstep), a faster
variant that changes the schedule. The thesis text's setting (Fontaine et al.) is 15 emitters
of population 37 (`--set generation.population=15 --set exploitation.population=37`).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from qdjax.config import check_choice, check_int, check_number, fail, setting
from qdjax.exploitation import Exploitation, Request
from qdjax.individuals import flatten, take

ITERATE = 0
RESAMPLES = 100  # the cmaes package's n_max_resampling


@flax.struct.dataclass
class CMAState:
    cma: Any  # evosax CMA-ES states, one per emitter (leading axis)
    stored: jax.Array  # (emitters,) solutions each emitter stored since it (re)started


@functools.cache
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
    records_initial = False
    population: int = setting(6, "lambda, genomes an emitter asks per iteration")
    sigma0: float = setting(0.5, "initial step size of each CMA-ES (and of a restart)")
    parallel: int = setting(1, "emitters advanced per iteration, those that stored fewest (the authors: 1)")
    bounds: str = setting("resample", "samples outside the genome bounds: resample (the cmaes package) or clip")

    def validate(self, name: str) -> None:
        check_int(f"{name}.population", self.population, 2)
        check_number(f"{name}.sigma0", self.sigma0, 0.0, low_open=True)
        check_int(f"{name}.parallel", self.parallel, 1)
        check_choice(f"{name}.bounds", self.bounds, ("resample", "clip"))

    def check(self, search) -> None:
        if search.archive_policy.kind != "grid":
            fail("archive", search.archive_policy.kind, "CMA emitters store into MAP-Elites' grid: needs archive=grid")
        if search.scheduler.explores:
            fail("scheduler", search.scheduler.kind, "CMA emitters run with scheduler=exploit (no exploration chunks)")
        if self.parallel > search.pop_size:
            fail("exploitation.parallel", self.parallel,
                 f"must be <= the number of emitters, generation.population ({search.pop_size})")

    def strategy(self, search):
        return _strategy(self.population, search.task.genome_size, float(self.sigma0))

    def chunk_evaluations(self, search) -> int:
        return self.parallel * self.population

    def _init_states(self, search, key, means):
        es, params = self.strategy(search)
        keys = jax.random.split(key, means.shape[0])
        # evosax leaves some scalars weak-typed; a checkpoint cannot restore that, and the
        # resumed program's signature would differ (a recompilation).
        cma = jax.vmap(es.init, in_axes=(0, 0, None))(keys, means, params)
        return jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), cma)

    def init(self, search, example) -> CMAState:
        n = search.pop_size
        return CMAState(cma=self._init_states(search, jax.random.key(0), jnp.zeros((n, search.task.genome_size))),
                        stored=jnp.zeros((n,), jnp.int32))

    def after_init(self, search, s, key):
        """The initial genomes are the emitters' means."""
        return s.replace(exploitation=CMAState(cma=self._init_states(search, key, s.population.genome),
                                               stored=jnp.zeros((search.pop_size,), jnp.int32)))

    def has_work(self, xs):
        return jnp.bool_(True)

    def begin(self, search, s):
        return search.set_exploit_phase(s, ITERATE)

    def _chosen(self, xs: CMAState):
        # The fewest stored first, the lowest index among equals (numpy's argmin).
        return jnp.argsort(xs.stored, stable=True)[:self.parallel]

    def _ask(self, search, key, cma):
        """(population, G) genomes within the bounds, and the state `ask` left."""
        es, params = self.strategy(search)
        lo, hi = search.bounds
        if self.bounds == "clip":
            asked, cma = es.ask(key, cma, params)
            return jnp.clip(asked, lo, hi), cma
        draws, states = jax.vmap(lambda k: es.ask(k, cma, params))(jax.random.split(key, RESAMPLES))
        feasible = jnp.all((draws >= lo) & (draws <= hi), axis=-1)  # (R, population)
        first = jnp.argmax(feasible, axis=0)
        picked = jnp.take_along_axis(draws, first[None, :, None], axis=0)[0]
        return jnp.clip(picked, lo, hi), jax.tree.map(lambda x: x[0], states)

    def request(self, search, s, phase: int) -> Request:
        _, _, k_mut, k_ask, _, _ = jax.random.split(s.key, 6)
        idx = self._chosen(s.exploitation)
        keys = jax.random.split(k_ask, self.parallel)
        genomes, cma = jax.vmap(lambda k, st: self._ask(search, k, st))(keys, take(s.exploitation.cma, idx))
        valid = (jnp.arange(self.parallel * self.population) < s.control.left).reshape(self.parallel, self.population)
        return Request(genomes, valid, k_mut, aux=(idx, cma))

    def absorb(self, search, s, phase: int, request: Request, batch):
        es, params = self.strategy(search)
        _, k_par, _, _, k_tell, k_restart = jax.random.split(s.key, 6)
        key = jax.random.split(s.key, 6)[0]
        idx, asked = request.aux
        ok, e = request.valid, self.parallel
        flat = flatten(batch, 2)
        archive, stored = search.archive_policy.insert(search.task, s.archive, flat, ok.reshape(-1))
        stored = stored.reshape(e, self.population)
        fitness = jnp.where(ok, -batch.reward, jnp.inf)
        told, _ = jax.vmap(es.tell, in_axes=(0, 0, 0, 0, None))(jax.random.split(k_tell, e), request.genomes, fitness,
                                                                asked, params)
        # An emitter that stored nothing restarts from an elite drawn uniformly.
        restart = ~stored.any(axis=1) & ok.any(axis=1)
        fresh = self._init_states(search, k_restart, search.archive_policy.sample(k_par, archive, e))
        def pick(mask, a, b):
            return jax.tree.map(lambda x, y: jnp.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), a, b)

        # Told only when it stored something (as the authors'); restarted when it stored nothing.
        chosen = pick(restart, fresh, pick(stored.any(axis=1), told, asked))
        xs = s.exploitation
        counts = jnp.where(restart, 0, xs.stored[idx] + stored.sum(axis=1, dtype=jnp.int32))
        xs = CMAState(cma=jax.tree.map(lambda full, part: full.at[idx].set(part), xs.cma, chosen),
                      stored=xs.stored.at[idx].set(counts))
        s = s.replace(key=key, archive=archive, exploitation=xs,
                      progress=s.progress.record(search.task, flat, ok.reshape(-1)),
                      control=s.control.replace(left=s.control.left - ok.sum(dtype=jnp.int32)))
        return search.set_exploit_phase(s, self.DONE)

    def run_chunk(self, search, s):
        return search.evaluate_phase(s, ITERATE)
