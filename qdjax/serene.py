"""SERENE: Novelty Search for exploration plus elitist emitters exploiting the rewards it finds.

The budget is spent in chunks of K_Bud = 1000 evaluations. An exploration chunk runs NS
generations (the reference set for novelty also holds the reward archive). Every rewarded
genome of the NS population or offspring that has not spawned an emitter yet becomes a
candidate and enters the reward archive. An exploitation chunk first bootstraps candidates, in
order of novelty against the reward archive, while more than K_Bud / 3 of the chunk is left:
each gets 6 + 5 x 12 evaluations and is promoted to the emitter set only if its improvement is
positive. The rest of the chunk runs emitters: one chosen uniformly from the first Pareto front
of (novelty of its ancestor against the reward archive, improvement), run until the chunk ends
or it stagnates (then its ancestor enters the reward archive and N_Q random genomes of its
novelty buffer the novelty archive), its improvement re-estimated at the end of the chunk.

`parallel_emitters = E` runs E emitters (and bootstraps E candidates) in lockstep, sharing one
rollout call; E = 1 is the thesis' one-at-a-time schedule. The budget is exact: no chunk and no
run ever exceeds its budget (the last generation of a chunk evaluates only what is left).
With no reward anywhere nothing is ever exploited and SERENE is NS, generation for generation.

STAX is SERENE exploring with a learned descriptor (`descriptor="learned"`, `qdjax.learned`):
every genome, emitter offspring included, is described by autoencoder codes of its frames, the
exploration selects with NSGA-II on (novelty, surprise), and after exploration chunks 1, 3, 6,
10, ... the autoencoder is trained on the frames of the novelty archive, the reward archive, the
population and the last offspring; then everything stored is re-encoded (population, offspring,
archives, candidates and every emitter's population, ancestor and novelty buffer).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from qdjax import archive as archive_lib
from qdjax import emitters as em
from qdjax import grid, learned, novelty
from qdjax import scheduler as sched
from qdjax.config import check_choice, check_int, fail, per_backend
from qdjax.ns import NoveltySearch, NSConfig, learned_metrics
from qdjax.population import Individuals, Progress, concat, empty_progress, take
from qdjax.selection import pareto_ranks

# Emitters in lockstep off a CPU (parallel_emitters=0). A GPU rollout is launch-bound up to
# thousands of genomes (HardMaze on an H100: 27 ms at 200, 45 ms at 32,768), so fewer, fuller
# emitter batches are faster: a 500,000-evaluation HardMaze run takes 75.5 s with 16 (README).
PARALLEL_EMITTERS_ACCELERATOR = 16


@dataclasses.dataclass(frozen=True)
class SereneConfig(NSConfig):
    chunk_size: int = 1000  # K_Bud
    emitter_pop: int = 6
    emitter_offspring_per_parent: int = 2  # 12 offspring per emitter generation
    bootstrap_generations: int = 5
    parallel_emitters: int = 0  # E; 0 = automatic: 1 on a CPU, PARALLEL_EMITTERS_ACCELERATOR elsewhere
    max_emitters: int = 128  # capacity of the emitter set
    max_candidates: int = 256  # capacity of the candidate buffer
    reward_archive_capacity: int = 0  # 0 = automatic: min(budget, 5000); when full the best are kept
    scheduler: str = "alternating"
    explore_prob: float = 0.5  # scheduler="fixed"
    ucb_c: float = 1.0  # scheduler="ucb"

    @property
    def bootstrap_cost(self) -> int:
        return self.emitter_pop * (1 + self.bootstrap_generations * self.emitter_offspring_per_parent)

    @property
    def n_chunks(self) -> int:
        """Exploration chunks that spend the budget when nothing is exploited."""
        return math.ceil((self.budget - self.pop_size) / self.chunk_size)

    def validate(self) -> "SereneConfig":
        self = NSConfig.validate(self)
        if self.search != "novelty":
            fail("search", self.search, "SERENE explores with novelty search")
        for name, lo in [("chunk_size", 1), ("emitter_pop", 1), ("emitter_offspring_per_parent", 1),
                         ("bootstrap_generations", 3), ("parallel_emitters", 0), ("max_emitters", 1),
                         ("max_candidates", 1), ("reward_archive_capacity", 0)]:
            check_int(name, getattr(self, name), lo)
        if self.chunk_size < self.bootstrap_cost:
            fail("chunk_size", self.chunk_size, f"must be >= the cost of one bootstrap ({self.bootstrap_cost} evaluations), "
                 "or no emitter could ever start")
        check_choice("scheduler", self.scheduler, sched.SCHEDULERS)
        if not 0.0 <= self.explore_prob <= 1.0:
            fail("explore_prob", self.explore_prob, "must be a probability in [0, 1]")
        e = self.parallel_emitters or per_backend(1, PARALLEL_EMITTERS_ACCELERATOR)
        if e > self.max_emitters:
            fail("parallel_emitters", e, f"must be <= max_emitters ({self.max_emitters})")
        cap = self.reward_archive_capacity or min(self.budget, 5_000)
        return dataclasses.replace(self, parallel_emitters=e, reward_archive_capacity=cap)


@flax.struct.dataclass
class Counts:
    generations: jax.Array
    explore_chunks: jax.Array
    exploit_chunks: jax.Array
    bootstrapped: jax.Array
    promoted: jax.Array  # emitters created
    terminated: jax.Array
    evicted: jax.Array  # emitters lost to a full set
    assigned: jax.Array  # (A,) exploitation evaluations per reward area of the emitters' ancestors


@flax.struct.dataclass
class SereneState:
    key: jax.Array
    population: Individuals
    novelty: jax.Array
    spawned: jax.Array  # (M,) the member already spawned a candidate
    offspring: Individuals  # the last NS generation's
    offspring_valid: jax.Array
    archive: archive_lib.Archive
    reward_archive: archive_lib.Archive
    candidates: em.Candidates
    emitters: em.EmitterSet
    scheduler: sched.SchedulerState
    progress: Progress
    counts: Counts
    learner: Any = None  # learned.Learner (STAX): the autoencoder and its schedule


@flax.struct.dataclass
class SereneMetrics:
    evaluations: jax.Array
    coverage: jax.Array  # exploration evaluations (the thesis' metric)
    coverage_all: jax.Array  # all evaluations, emitters included
    archive_size: jax.Array
    reward_archive_size: jax.Array
    mean_novelty: jax.Array
    max_reward: jax.Array  # (A,)
    rewarded: jax.Array  # (A,)
    emitters: jax.Array  # active now
    candidates: jax.Array  # waiting now
    emitters_created: jax.Array
    emitters_terminated: jax.Array
    explore_evaluations: jax.Array
    exploit_assigned: jax.Array  # (A,) exploitation evaluations spent on each reward area
    explore_chunks: jax.Array
    exploit_chunks: jax.Array


@flax.struct.dataclass
class StaxMetrics(SereneMetrics):
    mean_surprise: jax.Array = 0.0
    ae_trainings: jax.Array = 0
    ae_epochs: jax.Array = 0
    ae_loss: jax.Array = 0.0
    ae_validation: jax.Array = 0.0


class Serene:
    """init(key) -> SereneState and step(state) -> (state, metrics); one step is one scheduler
    decision: an exploration chunk and an exploitation chunk for the alternating scheduler."""

    def __init__(self, env, config: SereneConfig):
        self.env = env
        # NoveltySearch validates the (Serene) config and resolves the automatic settings once.
        self.ns = NoveltySearch(env, config)
        self.config = config = self.ns.config
        self.window = int(20 * env.controller.genome_size / config.emitter_pop + 120)
        self.bounds = (config.genome_low, config.genome_high)
        self.generations_per_chunk = math.ceil(config.chunk_size / config.offspring_size)

    @property
    def n_steps(self) -> int:
        c = self.config
        # Every alternating step explores one chunk; other schedulers may spend less per step.
        return c.n_chunks if c.scheduler == "alternating" else 2 * c.n_chunks + 8

    @property
    def archive_capacity(self) -> int:
        c = self.config
        generations = c.n_chunks * self.generations_per_chunk
        terminations = c.budget // (self.window * c.emitter_pop * c.emitter_offspring_per_parent) + c.max_emitters
        return c.archive_per_gen * (generations + terminations)

    # -- state ------------------------------------------------------------------------------
    def init(self, key) -> SereneState:
        c = self.config
        key, k_genomes, k_desc = jax.random.split(key, 3)
        learner = self.ns.init_learner(jax.random.fold_in(key, 1)) if c.learned else None
        population = self.ns.evaluate(k_desc, self.ns._random_genomes(k_genomes, c.pop_size), learner)
        example = take(population, 0)
        zeros = lambda n: jax.tree.map(lambda x: jnp.zeros((n,) + x.shape[1:], x.dtype), population)
        return SereneState(
            key=key,
            population=population,
            novelty=jnp.zeros((c.pop_size,)),
            spawned=jnp.zeros((c.pop_size,), bool),
            offspring=zeros(c.offspring_size),
            offspring_valid=jnp.zeros((c.offspring_size,), bool),
            archive=archive_lib.empty_archive(example, self.archive_capacity),
            reward_archive=archive_lib.empty_archive(example, c.reward_archive_capacity),
            candidates=em.empty_candidates(example, c.max_candidates),
            emitters=em.empty_emitters(example, c.max_emitters, c.emitter_pop, self.window, c.archive_per_gen),
            scheduler=sched.init_scheduler(),
            progress=empty_progress(self.env).record(self.env, population, jnp.ones((c.pop_size,), bool)),
            counts=Counts(*(jnp.int32(0) for _ in range(7)), assigned=jnp.zeros((len(self.env.reward_radii),), jnp.int32)),
            learner=learner,
        )

    def _evaluate(self, key, genomes, learner):
        """Evaluate genomes of any batch shape (..., G) into Individuals of that shape."""
        shape = genomes.shape[:-1]
        out = self.ns.evaluate(key, genomes.reshape(-1, genomes.shape[-1]), learner)
        return jax.tree.map(lambda x: x.reshape(shape + x.shape[1:]), out)

    def _chunk_budget(self, s: SereneState):
        return jnp.minimum(self.config.chunk_size, self.config.budget - s.progress.evaluations)

    # -- exploration ------------------------------------------------------------------------
    def _generation(self, s: SereneState, left):
        c, m, lam = self.config, self.config.pop_size, self.config.offspring_size
        key, k_gen, k_desc, k_sel = jax.random.split(s.key, 4)
        valid = jnp.arange(lam) < left
        off = self.ns.evaluate(k_desc, self.ns.breed(k_gen, s.population), s.learner)
        union = concat(s.population, off)
        umask = jnp.concatenate([jnp.ones((m,), bool), valid])
        spawned = jnp.concatenate([s.spawned, jnp.zeros((lam,), bool)])
        new = umask & (union.reward > 0) & ~spawned
        sigma = em.initial_sigma(union.genome, new, umask, c.sigma)
        rew = archive_lib.add_keep_best(s.reward_archive, union, new, lambda d: d.reward)
        nov_rew = novelty.knn_novelty(union.descriptor, rew.data.descriptor, rew.mask, c.k)
        candidates = em.add_candidates(s.candidates, union, sigma, nov_rew, new)
        survivors, nov, picks, picks_ok = self.ns.select(k_sel, s.population, off, valid, s.archive,
                                                         (rew.data.descriptor, rew.mask), s.counts.generations)
        return s.replace(
            key=key,
            population=take(union, survivors),
            novelty=nov,
            spawned=(spawned | new)[survivors],
            offspring=off,
            offspring_valid=valid,
            archive=archive_lib.add(s.archive, take(off, picks), picks_ok),
            reward_archive=rew,
            candidates=candidates,
            progress=s.progress.record(self.env, off, valid),
            counts=s.counts.replace(generations=s.counts.generations + 1),
        ), valid.sum(dtype=jnp.int32)

    def explore(self, s: SereneState) -> SereneState:
        def body(_, carry):
            st, left = carry
            st, used = self._generation(st, left)
            return st, left - used

        s, _ = jax.lax.fori_loop(0, self.generations_per_chunk, body, (s, self._chunk_budget(s)))
        s = s.replace(counts=s.counts.replace(explore_chunks=s.counts.explore_chunks + 1))
        return self._learn(s) if self.config.learned else s

    def stored(self, s: SereneState) -> list:
        """Everything described in the learned space, as (Individuals, mask): what a training
        re-encodes (population, offspring, archives, candidates, every emitter's ancestor,
        population and novelty buffer)."""
        e = s.emitters
        return [(s.population, jnp.ones_like(s.spawned)), (s.offspring, s.offspring_valid),
                (s.archive.data, s.archive.mask), (s.reward_archive.data, s.reward_archive.mask),
                (s.candidates.ancestor, s.candidates.valid), (e.ancestor, e.active), (e.pop, e.active[:, None]),
                (e.reservoir, e.active[:, None] & jnp.isfinite(e.reservoir_key))]

    def _learn(self, s: SereneState) -> SereneState:
        """STAX: advance the training schedule by one exploration chunk; when due, train on the
        frames of the archives, the population and the last offspring, then re-encode everything
        stored."""
        key, k = jax.random.split(s.key)
        rs = jnp.concatenate([s.archive.data.render_states, s.reward_archive.data.render_states,
                              s.population.render_states, s.offspring.render_states])
        mask = jnp.concatenate([s.archive.mask, s.reward_archive.mask, jnp.ones_like(s.spawned), s.offspring_valid])
        learner, new = learned.update(self.ns.space, self.config, s.learner, k, rs, mask, self.stored(s))
        population, offspring, archive, reward_archive, candidates, ancestor, pop, reservoir = new
        e = s.emitters
        return s.replace(key=key, learner=learner, population=population, offspring=offspring,
                         archive=s.archive.replace(data=archive), reward_archive=s.reward_archive.replace(data=reward_archive),
                         candidates=s.candidates.replace(ancestor=candidates),
                         emitters=e.replace(ancestor=ancestor, pop=pop, reservoir=reservoir))

    # -- exploitation -----------------------------------------------------------------------
    def _reference(self, s: SereneState):
        """The exploration reference set, frozen for the emitters of a chunk."""
        ref = jnp.concatenate([s.population.descriptor, s.offspring.descriptor, s.archive.data.descriptor,
                               s.reward_archive.data.descriptor])
        mask = jnp.concatenate([jnp.ones_like(s.novelty, bool), s.offspring_valid, s.archive.mask, s.reward_archive.mask])
        return ref, mask

    def _record(self, s: SereneState, batch: Individuals, mask, ancestor_area) -> SereneState:
        """Count emitter evaluations (batch (E, n)), assigning them to their ancestor's area."""
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[mask.ndim:]), batch)
        per_emitter = mask.reshape(mask.shape[0], -1).sum(1, dtype=jnp.int32)
        areas = jnp.arange(len(self.env.reward_radii))
        assigned = ((ancestor_area[:, None] == areas[None, :]) * per_emitter[:, None]).sum(0, dtype=jnp.int32)
        return s.replace(progress=s.progress.record(self.env, flat, mask.reshape(-1), exploration=False),
                         counts=s.counts.replace(assigned=s.counts.assigned + assigned))

    def _emitter_generation(self, key, s: SereneState, batch: em.EmitterSet, valid):
        """One generation of a batch of emitters: breed, evaluate, select, record, archive."""
        c = self.config
        k_breed, k_eval = jax.random.split(key)
        off = self._evaluate(k_eval, em.breed(k_breed, batch, c.emitter_offspring_per_parent, self.bounds), s.learner)
        occupied = valid.any(axis=1)
        batch = em.elitist_update(batch, off, valid)
        batch = batch.replace(steps=batch.steps + occupied)
        batch = em.record_values(batch, em.n_values(batch) - 1)
        enter, batch = em.reward_archive_entries(batch, occupied)
        s = self._record(s, off, valid, batch.ancestor.area)
        return s.replace(reward_archive=em.add_to_reward_archive(s.reward_archive, batch.pop, enter)), batch

    def _bootstrap(self, s: SereneState, left):
        """Bootstrap candidates in batches of E while more than K_Bud / 3 of the chunk is left."""
        c, e = self.config, self.config.parallel_emitters
        cost = c.bootstrap_cost
        cand_nov = novelty.knn_novelty(s.candidates.ancestor.descriptor, s.reward_archive.data.descriptor,
                                       s.reward_archive.mask, c.k)
        order = jnp.argsort(jnp.where(s.candidates.valid, -cand_nov, jnp.inf))
        order = jnp.concatenate([order, jnp.zeros((e,), order.dtype)])
        n_cand = s.candidates.valid.sum(dtype=jnp.int32)

        def cond(carry):
            st, left, cursor = carry
            return (left > c.chunk_size / 3) & (left >= cost) & (cursor < n_cand)

        def body(carry):
            st, left, cursor = carry
            key, k_new, k_eval, k_gen = jax.random.split(st.key, 4)
            n_b = jnp.minimum(jnp.minimum(e, left // cost), n_cand - cursor)
            slot_ok = jnp.arange(e) < n_b
            idx = jax.lax.dynamic_slice(order, (cursor,), (e,))
            batch = em.new_emitters(k_new, take(st.candidates.ancestor, idx), st.candidates.sigma[idx], c.emitter_pop,
                                    self.window, c.archive_per_gen, self.bounds)
            batch = batch.replace(pop=self._evaluate(k_eval, batch.pop.genome, st.learner))
            batch = em.record_values(batch, jnp.zeros((e,), jnp.int32))
            pop_ok = jnp.repeat(slot_ok[:, None], c.emitter_pop, axis=1)
            st = self._record(st.replace(key=key), batch.pop, pop_ok, batch.ancestor.area)
            off_ok = jnp.repeat(slot_ok[:, None], c.emitter_pop * c.emitter_offspring_per_parent, axis=1)

            def generation(g, carry):
                st, batch = carry
                return self._emitter_generation(jax.random.fold_in(k_gen, g), st, batch, off_ok)

            st, batch = jax.lax.fori_loop(0, c.bootstrap_generations, generation, (st, batch))
            batch = em.estimate_improvement(batch, set_init=jnp.ones((e,), bool))
            emitters, evicted = em.promote(st.emitters, batch, slot_ok & (batch.improvement > 0))
            valid = st.candidates.valid.at[jnp.where(slot_ok, idx, st.candidates.valid.shape[0])].set(False, mode="drop")
            counts = st.counts.replace(bootstrapped=st.counts.bootstrapped + n_b,
                                       promoted=st.counts.promoted + (slot_ok & (batch.improvement > 0)).sum(dtype=jnp.int32),
                                       evicted=st.counts.evicted + evicted)
            st = st.replace(emitters=emitters, candidates=st.candidates.replace(valid=valid), counts=counts)
            return st, left - n_b * cost, cursor + n_b

        s, left, _ = jax.lax.while_loop(cond, body, (s, left, jnp.int32(0)))
        return s, left

    def _choose(self, key, s: SereneState, available, n):
        """n emitters among the available ones: the first Pareto front of (novelty of the
        ancestor against the reward archive, improvement) first, uniformly within a front."""
        e = s.emitters
        nov = novelty.knn_novelty(e.ancestor.descriptor, s.reward_archive.data.descriptor, s.reward_archive.mask,
                                  self.config.k)
        nov = jnp.where(s.reward_archive.count > 0, nov, 0.0)  # empty archive: improvement alone
        ranks = pareto_ranks(jnp.stack([nov, e.improvement], -1), available)
        order = jnp.lexsort((jax.random.uniform(key, ranks.shape), ranks))
        return order[:n].astype(jnp.int32), available[order[:n]]

    def _run_emitters(self, s: SereneState, left):
        c, e = self.config, self.config.parallel_emitters
        per_emitter = c.emitter_pop * c.emitter_offspring_per_parent
        ref, ref_mask = self._reference(s)

        def cond(carry):
            st, left, slots = carry
            return (left > 0) & (jnp.any(st.emitters.active) | jnp.any(slots >= 0))

        def body(carry):
            st, left, slots = carry
            key, k_choose, k_gen, k_nov = jax.random.split(st.key, 4)
            # Fill the empty slots with emitters chosen on the Pareto front.
            n_set = st.emitters.active.shape[0]
            slotted = jnp.zeros((n_set,), bool).at[jnp.where(slots >= 0, slots, n_set)].set(True, mode="drop")
            free = slots < 0
            available = st.emitters.active & ~slotted
            # Choosing costs a novelty pass over the set: only when a slot can be filled.
            picks, picks_ok = jax.lax.cond(
                jnp.any(free) & jnp.any(available), lambda: self._choose(k_choose, st, available, e),
                lambda: (jnp.zeros((e,), jnp.int32), jnp.zeros((e,), bool)))
            j = jnp.clip(jnp.cumsum(free) - 1, 0, e - 1)  # the j-th free slot takes the j-th pick
            new_slot = jnp.where(free, jnp.where(picks_ok[j], picks[j], -1), slots)
            fresh = free & (new_slot >= 0)
            occupied = new_slot >= 0
            batch = em.gather(st.emitters, new_slot)
            # A new turn: the ancestor's novelty against the current exploration reference.
            anc_nov = novelty.knn_novelty(batch.ancestor.descriptor, ref, ref_mask, c.k)
            batch = batch.replace(best_novelty=jnp.where(fresh & batch.novel_is_ancestor, anc_nov, batch.best_novelty))
            # Offspring in slot-major order, cut at what is left of the chunk.
            flat_ok = jnp.repeat(occupied, per_emitter)
            valid = (flat_ok & (jnp.cumsum(flat_ok) <= left)).reshape(e, per_emitter)
            st = st.replace(key=key)
            st, batch = self._emitter_generation(k_gen, st, batch, valid)
            batch = em.update_novelty(k_nov, batch, ref, ref_mask, c.k, occupied)
            stop = em.stagnated(batch) & occupied
            res_ok = stop[:, None] & jnp.isfinite(batch.reservoir_key)
            st = st.replace(
                reward_archive=em.add_to_reward_archive(st.reward_archive, batch.ancestor, stop),
                archive=em.add_to_archive(st.archive, batch.reservoir, res_ok),
                emitters=em.scatter(st.emitters, new_slot, batch.replace(active=batch.active & ~stop), occupied),
                counts=st.counts.replace(terminated=st.counts.terminated + stop.sum(dtype=jnp.int32)),
            )
            return st, left - valid.sum(dtype=jnp.int32), jnp.where(stop, -1, new_slot)

        s, left, slots = jax.lax.while_loop(cond, body, (s, left, jnp.full((e,), -1, jnp.int32)))
        # Re-estimate the improvement of the emitters still running when the chunk ends.
        occupied = slots >= 0
        batch = em.estimate_improvement(em.gather(s.emitters, slots), set_init=jnp.zeros((e,), bool))
        return s.replace(emitters=em.scatter(s.emitters, slots, batch, occupied))

    def exploit(self, s: SereneState) -> SereneState:
        s, left = self._bootstrap(s, self._chunk_budget(s))
        s = self._run_emitters(s, left)
        return s.replace(counts=s.counts.replace(exploit_chunks=s.counts.exploit_chunks + 1))

    # -- the step -----------------------------------------------------------------------------
    def has_work(self, s: SereneState):
        return jnp.any(s.candidates.valid) | jnp.any(s.emitters.active)

    def _n_work(self, s: SereneState):
        return s.candidates.valid.sum() + s.emitters.active.sum()

    def step(self, s: SereneState) -> tuple[SereneState, SereneMetrics]:
        c = self.config
        budget_left = lambda st: st.progress.evaluations < c.budget
        if c.scheduler == "alternating":
            s = jax.lax.cond(budget_left(s), self.explore, lambda st: st, s)
            s = jax.lax.cond(budget_left(s) & self.has_work(s), self.exploit, lambda st: st, s)
        else:
            key, k_choose = jax.random.split(s.key)
            s = s.replace(key=key)
            arm = sched.choose(c.scheduler, k_choose, s.scheduler, s.progress.evaluations, c.budget, c.explore_prob,
                               c.ucb_c, self.has_work(s))
            before = self._n_work(s)
            s = jax.lax.cond(budget_left(s), lambda st: jax.lax.cond(arm == sched.EXPLOIT, self.exploit, self.explore, st),
                             lambda st: st, s)
            change = jnp.tanh((self._n_work(s) - before).astype(jnp.float32))
            s = s.replace(scheduler=sched.update(s.scheduler, arm, jnp.where(arm == sched.EXPLOIT, change, -change)))
        return s, self.metrics(s)

    def metrics(self, s: SereneState) -> SereneMetrics:
        p = s.progress
        base = dict(
            evaluations=p.evaluations,
            coverage=grid.coverage(p.coverage_grid),
            coverage_all=grid.coverage(p.all_grid),
            archive_size=s.archive.count,
            reward_archive_size=s.reward_archive.count,
            mean_novelty=s.novelty.mean(),
            max_reward=p.max_reward,
            rewarded=p.rewarded,
            emitters=s.emitters.active.sum(dtype=jnp.int32),
            candidates=s.candidates.valid.sum(dtype=jnp.int32),
            emitters_created=s.counts.promoted,
            emitters_terminated=s.counts.terminated,
            explore_evaluations=p.explore_evaluations,
            exploit_assigned=s.counts.assigned,
            explore_chunks=s.counts.explore_chunks,
            exploit_chunks=s.counts.exploit_chunks,
        )
        if not self.config.learned:
            return SereneMetrics(**base)
        return StaxMetrics(**base, **learned_metrics(s.learner, s.population))

    def archives(self, s: SereneState):
        return {"archive": s.archive, "reward_archive": s.reward_archive}
