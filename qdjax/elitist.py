"""SERENE's exploitation: elitist emitters on the rewards the exploration finds.

Every rewarded genome of the exploration's population or offspring that has not spawned an
emitter yet becomes a candidate and enters the reward archive (which joins the exploration's
novelty reference). An exploitation chunk first bootstraps candidates, in order of novelty
against the reward archive, while more than K_Bud / 3 of the chunk is left: each gets 6 + 5 x 12
evaluations and is promoted to the emitter set only if its improvement is positive. The rest of
the chunk runs emitters: one chosen uniformly from the first Pareto front of (novelty of its
ancestor against the reward archive, improvement), run until the chunk ends or it stagnates
(then its ancestor enters the reward archive and N_Q random genomes of its novelty buffer the
novelty archive), its improvement re-estimated at the end of the chunk. The emitter rules
themselves are `qdjax.emitters`.

`parallel = E` runs E emitters (and bootstraps up to E candidates) in lockstep, sharing one
rollout call; E = 1, the default on every backend, is the thesis' one-at-a-time schedule. E > 1
is a variant that changes the schedule (emitters take turns E at a time); its bootstrap batches
never take more of a chunk than the one-at-a-time rule would from the same point (at most as
many candidates as that rule would bootstrap one after the other before K_Bud / 3 is left). A chunk's phases, each one evaluation batch:
bootstrap_population (E x 6), bootstrap_generation (E x 12, 5 times), emitter_generation
(E x 12, until the chunk ends).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from qdjax import archive as archive_lib
from qdjax import emitters as em
from qdjax import novelty
from qdjax.config import check_int, fail, setting
from qdjax.exploitation import Exploitation, Request
from qdjax.individuals import flatten, take
from qdjax.metrics import Field
from qdjax.selection import pareto_ranks

BOOT_POP, BOOT_GEN, EMIT, BOOT_END = 0, 1, 2, 3


@flax.struct.dataclass
class Counts:
    bootstrapped: jax.Array
    promoted: jax.Array  # emitters created
    terminated: jax.Array
    evicted: jax.Array  # emitters lost to a full set
    assigned: jax.Array  # (A,) exploitation evaluations per reward area of the emitters' ancestors


@flax.struct.dataclass
class ElitistState:
    reward_archive: archive_lib.Archive
    candidates: em.Candidates
    emitters: em.EmitterSet
    counts: Counts
    # A chunk in flight: the bootstrap order, the batch being bootstrapped, the emitters'
    # slots and the exploration reference they are judged against (frozen for the chunk).
    order: jax.Array  # (C + E,) candidates by novelty against the reward archive
    n_candidates: jax.Array
    cursor: jax.Array
    boot: em.EmitterSet  # (E,)
    boot_key: jax.Array
    boot_generation: jax.Array
    boot_n: jax.Array  # candidates in this bootstrap batch
    slots: jax.Array  # (E,) emitter index in each slot, -1 for empty
    reference: jax.Array  # (R, d)
    reference_mask: jax.Array  # (R,)


@dataclasses.dataclass(frozen=True)
class ElitistEmitters(Exploitation):
    kind = "elitist"
    summary = "SERENE's elitist emitters: bootstrap rewarded candidates, then run the most promising"
    phases = ("bootstrap_population", "bootstrap_generation", "emitter_generation")
    transitions = ("bootstrap_end",)
    training_sets_names = ("reward_archive",)
    population: int = setting(6, "M_E, genomes per emitter")
    offspring_per_parent: int = setting(2, "offspring per member and generation (12 per emitter generation)")
    bootstrap_generations: int = setting(5, "generations of a candidate's bootstrap")
    parallel: int = setting(1, "E, emitters in lockstep: 1 is the thesis' schedule; E > 1 a faster variant that "
                               "changes it (on a GPU, filling it with seeds keeps the schedule)")
    # Capacities sized so that a 500k-evaluation run drops nothing (measured peaks: README, Fidelity).
    max_emitters: int = setting(4096, "capacity of the emitter set; when full the least improving are evicted")
    max_candidates: int = setting(1024, "capacity of the candidate buffer; when full the most novel are kept")
    reward_archive_capacity: int = setting(0, "0 = automatic: min(budget, max(5000, budget // 25)); when full the "
                                              "best rewards are kept")

    def validate(self, name: str) -> None:
        for field, lo in [("population", 1), ("offspring_per_parent", 1), ("bootstrap_generations", 3),
                          ("max_emitters", 1), ("max_candidates", 1), ("reward_archive_capacity", 0)]:
            check_int(f"{name}.{field}", getattr(self, field), lo)
        check_int(f"{name}.parallel", self.parallel, 1, self.max_emitters)

    def check(self, search) -> None:
        env = getattr(search.task, "env", None)  # a built-in environment (EnvTask); other tasks may reward without areas
        if env is not None and len(getattr(env, "reward_radii", ())) == 0:
            fail("exploitation", self.kind, f"elitist emitters exploit rewards, and environment {env.name!r} has no "
                 "reward areas (env.reward_centers is empty), so it never pays one: use an algorithm without "
                 "exploitation (e.g. ns)")
        chunk = search.scheduler_chunk
        if chunk is None:
            fail("scheduler", search.scheduler.kind, "elitist emitters need a scheduler with a chunk_size")
        if chunk < self.bootstrap_cost:
            fail("scheduler.chunk_size", chunk, f"must be >= the cost of one bootstrap ({self.bootstrap_cost} "
                 f"evaluations: exploitation.population={self.population} x (1 + exploitation.bootstrap_generations="
                 f"{self.bootstrap_generations} x exploitation.offspring_per_parent={self.offspring_per_parent})), "
                 "or no emitter could ever start")

    def resolved(self, budget: int) -> ElitistEmitters:
        """The automatic settings made explicit."""
        return dataclasses.replace(self, reward_archive_capacity=self.reward_archive_capacity or min(budget, max(5_000, budget // 25)))

    @property
    def bootstrap_cost(self) -> int:
        return self.population * (1 + self.bootstrap_generations * self.offspring_per_parent)

    @property
    def per_emitter(self) -> int:
        return self.population * self.offspring_per_parent

    def window(self, search) -> int:
        """W = int(20 n / M_E + 120) emitter generations (n: genome size)."""
        return int(20 * search.task.genome_size / self.population + 120)

    def archive_additions(self, search) -> int:
        # An emitter stops by stagnation only after more than W generations of `per_emitter`
        # evaluations (its bootstrap's included), so few stop; + E for the batch in flight.
        terminations = search.budget // (self.window(search) * self.per_emitter) + self.parallel
        return search.archive_policy_per_generation * terminations

    # -- state -------------------------------------------------------------------------------
    def init(self, search, example) -> ElitistState:
        e, w, n_q = self.parallel, self.window(search), search.archive_policy_per_generation
        z = jnp.int32(0)
        return ElitistState(
            reward_archive=archive_lib.empty_archive(example, self.reward_archive_capacity),
            candidates=em.empty_candidates(example, self.max_candidates),
            emitters=em.empty_emitters(example, self.max_emitters, self.population, w, n_q),
            counts=Counts(bootstrapped=z, promoted=z, terminated=z, evicted=z,
                          assigned=jnp.zeros((search.n_areas,), jnp.int32)),
            order=jnp.zeros((self.max_candidates + e,), jnp.int32), n_candidates=z, cursor=z,
            boot=em.empty_emitters(example, e, self.population, w, n_q), boot_key=jax.random.key(0),
            boot_generation=z, boot_n=z, slots=jnp.full((e,), -1, jnp.int32),
            reference=jnp.zeros((search.reference_size, example.descriptor.shape[-1]), jnp.float32),
            reference_mask=jnp.zeros((search.reference_size,), bool))

    def observe(self, search, xs: ElitistState, union, mask, first_generation):
        """Rewarded genomes that have not spawned an emitter become candidates and enter the
        reward archive. A parent has spawned one if it is rewarded and has been through a
        generation already (every rewarded genome of a generation becomes a candidate), so
        only the initial population's parents are new at the first generation."""
        m = search.pop_size
        is_offspring = jnp.arange(union.reward.shape[0]) >= m
        new = mask & (union.reward > 0) & (is_offspring | first_generation)
        # A twin (distance 0) falls back to the exploration's mutation step.
        sigma = em.initial_sigma(union.genome, new, mask, getattr(search.config.variation, "sigma", 0.05))
        rew = archive_lib.add_keep_best(xs.reward_archive, union, new, lambda d: d.reward)
        nov_rew = novelty.knn_novelty(union.descriptor, rew.data.descriptor, rew.mask, search.k)
        return xs.replace(reward_archive=rew, candidates=em.add_candidates(xs.candidates, union, sigma, nov_rew, new))

    def reference(self, xs: ElitistState):
        return [(xs.reward_archive.data.descriptor, xs.reward_archive.mask)]

    def reference_rows(self) -> int:
        return self.reward_archive_capacity

    def has_work(self, xs: ElitistState):
        return jnp.any(xs.candidates.valid) | jnp.any(xs.emitters.active)

    def n_work(self, xs: ElitistState):
        return xs.candidates.valid.sum() + xs.emitters.active.sum()

    # -- a chunk -----------------------------------------------------------------------------
    def _can_bootstrap(self, search, s):
        left, xs = s.control.left, s.exploitation
        return (left > search.scheduler_chunk / 3) & (left >= self.bootstrap_cost) & (xs.cursor < xs.n_candidates)

    def _serial_bootstraps(self, search, left):
        """How many candidates the one-at-a-time rule would bootstrap from `left`: each needs
        more than K_Bud / 3 and at least one bootstrap's cost left when it starts."""
        above_third = jnp.ceil((left - search.scheduler_chunk / 3) / self.bootstrap_cost).astype(jnp.int32)
        return jnp.maximum(0, jnp.minimum(above_third, left // self.bootstrap_cost))

    def _next_after_bootstrap(self, search, s):
        """Bootstrap another batch, or freeze the exploration reference and run emitters."""
        def emitters_phase(s):
            ref, mask = search.exploration_reference(s)
            xs = s.exploitation.replace(reference=ref, reference_mask=mask,
                                        slots=jnp.full_like(s.exploitation.slots, -1))
            return self._next_emitter_phase(search, s.replace(exploitation=xs))

        return jax.lax.cond(self._can_bootstrap(search, s), lambda s: search.set_exploit_phase(s, BOOT_POP),
                            emitters_phase, s)

    def _next_emitter_phase(self, search, s):
        xs = s.exploitation
        go = (s.control.left > 0) & (jnp.any(xs.emitters.active) | jnp.any(xs.slots >= 0))
        return search.set_exploit_phase(s, jnp.where(go, EMIT, self.DONE))

    def begin(self, search, s):
        xs = s.exploitation
        cand_nov = novelty.knn_novelty(xs.candidates.ancestor.descriptor, xs.reward_archive.data.descriptor,
                                       xs.reward_archive.mask, search.k)
        order = jnp.argsort(jnp.where(xs.candidates.valid, -cand_nov, jnp.inf))
        order = jnp.concatenate([order, jnp.zeros((self.parallel,), order.dtype)])
        xs = xs.replace(order=order, n_candidates=xs.candidates.valid.sum(dtype=jnp.int32), cursor=jnp.int32(0))
        return self._next_after_bootstrap(search, s.replace(exploitation=xs))

    def _record(self, search, s, batch, mask, ancestor_area):
        """Count emitter evaluations (batch (E, n)), assigning them to their ancestor's area."""
        per_emitter = mask.reshape(mask.shape[0], -1).sum(1, dtype=jnp.int32)
        areas = jnp.arange(search.n_areas)
        assigned = ((ancestor_area[:, None] == areas[None, :]) * per_emitter[:, None]).sum(0, dtype=jnp.int32)
        xs = s.exploitation
        return s.replace(progress=s.progress.record(search.task, flatten(batch, mask.ndim), mask.reshape(-1),
                                                    exploration=False),
                         exploitation=xs.replace(counts=xs.counts.replace(assigned=xs.counts.assigned + assigned)))

    def _generation_done(self, search, s, batch, off, valid):
        """An emitter generation's selection and records: (mu + lambda) on reward, the reward
        history, reward-archive entries, counters."""
        occupied = valid.any(axis=1)
        batch = em.elitist_update(batch, off, valid)
        batch = batch.replace(steps=batch.steps + occupied)
        batch = em.record_values(batch, em.n_values(batch) - 1)
        enter, batch = em.reward_archive_entries(batch, occupied)
        s = self._record(search, s, off, valid, batch.ancestor.area)
        xs = s.exploitation
        return s.replace(exploitation=xs.replace(
            reward_archive=em.add_to_reward_archive(xs.reward_archive, batch.pop, enter))), batch

    def request(self, search, s, phase: int) -> Request:
        xs, e = s.exploitation, self.parallel
        if phase == BOOT_POP:
            _, k_new, k_eval, _ = jax.random.split(s.key, 4)
            n_b = jnp.minimum(jnp.minimum(e, self._serial_bootstraps(search, s.control.left)), xs.n_candidates - xs.cursor)
            slot_ok = jnp.arange(e) < n_b
            idx = jax.lax.dynamic_slice(xs.order, (xs.cursor,), (e,))
            batch = em.new_emitters(k_new, take(xs.candidates.ancestor, idx), xs.candidates.sigma[idx], self.population,
                                    self.window(search), search.archive_policy_per_generation, search.bounds)
            valid = jnp.repeat(slot_ok[:, None], self.population, axis=1)
            return Request(batch.pop.genome, valid, k_eval, aux=(batch, idx, n_b))
        if phase == BOOT_GEN:
            k_breed, k_eval = jax.random.split(jax.random.fold_in(xs.boot_key, xs.boot_generation))
            slot_ok = jnp.arange(e) < xs.boot_n
            valid = jnp.repeat(slot_ok[:, None], self.per_emitter, axis=1)
            return Request(em.breed(k_breed, xs.boot, self.offspring_per_parent, search.bounds), valid, k_eval)
        # EMIT: fill the empty slots with emitters chosen on the Pareto front, breed.
        _, k_choose, k_gen, _ = jax.random.split(s.key, 4)
        slots, n_set = xs.slots, xs.emitters.active.shape[0]
        slotted = jnp.zeros((n_set,), bool).at[jnp.where(slots >= 0, slots, n_set)].set(True, mode="drop")
        free = slots < 0
        available = xs.emitters.active & ~slotted
        # Choosing costs a novelty pass over the set: only when a slot can be filled.
        picks, picks_ok = jax.lax.cond(
            jnp.any(free) & jnp.any(available), lambda: self._choose(search, k_choose, xs, available),
            lambda: (jnp.zeros((e,), jnp.int32), jnp.zeros((e,), bool)))
        j = jnp.clip(jnp.cumsum(free) - 1, 0, e - 1)  # the j-th free slot takes the j-th pick
        new_slot = jnp.where(free, jnp.where(picks_ok[j], picks[j], -1), slots)
        fresh = free & (new_slot >= 0)
        occupied = new_slot >= 0
        batch = em.gather(xs.emitters, new_slot)
        # A new turn: the ancestor's novelty against the current exploration reference.
        anc_nov = novelty.knn_novelty(batch.ancestor.descriptor, xs.reference, xs.reference_mask, search.k)
        batch = batch.replace(best_novelty=jnp.where(fresh & batch.novel_is_ancestor, anc_nov, batch.best_novelty))
        # Offspring in slot-major order, cut at what is left of the chunk.
        flat_ok = jnp.repeat(occupied, self.per_emitter)
        valid = (flat_ok & (jnp.cumsum(flat_ok) <= s.control.left)).reshape(e, self.per_emitter)
        k_breed, k_eval = jax.random.split(k_gen)
        genomes = em.breed(k_breed, batch, self.offspring_per_parent, search.bounds)
        return Request(genomes, valid, k_eval, aux=(batch, new_slot))

    def _choose(self, search, key, xs: ElitistState, available):
        """E emitters among the available ones: the first Pareto front of (novelty of the
        ancestor against the reward archive, improvement) first, uniformly within a front."""
        e = xs.emitters
        nov = novelty.knn_novelty(e.ancestor.descriptor, xs.reward_archive.data.descriptor, xs.reward_archive.mask,
                                  search.k)
        nov = jnp.where(xs.reward_archive.count > 0, nov, 0.0)  # empty archive: improvement alone
        ranks = pareto_ranks(jnp.stack([nov, e.improvement], -1), available)
        order = jnp.lexsort((jax.random.uniform(key, ranks.shape), ranks))
        return order[:self.parallel].astype(jnp.int32), available[order[:self.parallel]]

    def absorb(self, search, s, phase: int, request: Request, batch):
        xs, e = s.exploitation, self.parallel
        used = request.valid.sum(dtype=jnp.int32)
        s = s.replace(control=s.control.replace(left=s.control.left - used))
        if phase == BOOT_POP:
            key, _, _, k_gen = jax.random.split(s.key, 4)
            boot, idx, n_b = request.aux
            boot = em.record_values(boot.replace(pop=batch), jnp.zeros((e,), jnp.int32))
            s = self._record(search, s.replace(key=key), batch, request.valid, boot.ancestor.area)
            xs = s.exploitation.replace(boot=boot, boot_key=k_gen, boot_generation=jnp.int32(0), boot_n=n_b)
            return search.set_exploit_phase(s.replace(exploitation=xs), BOOT_GEN)
        if phase == BOOT_GEN:
            s, boot = self._generation_done(search, s, xs.boot, batch, request.valid)
            xs = s.exploitation.replace(boot=boot, boot_generation=xs.boot_generation + 1)
            last = xs.boot_generation == self.bootstrap_generations
            return search.set_exploit_phase(s.replace(exploitation=xs), jnp.where(last, BOOT_END, BOOT_GEN))
        key, _, _, k_nov = jax.random.split(s.key, 4)
        slot_batch, new_slot = request.aux
        occupied = new_slot >= 0
        s, slot_batch = self._generation_done(search, s.replace(key=key), slot_batch, batch, request.valid)
        slot_batch = em.update_novelty(k_nov, slot_batch, xs.reference, xs.reference_mask, search.k, occupied)
        stop = em.stagnated(slot_batch) & occupied
        res_ok = stop[:, None] & jnp.isfinite(slot_batch.reservoir_key)
        xs = s.exploitation
        archive, _ = search.archive_policy.insert(search.task, s.archive, flatten(slot_batch.reservoir, 2),
                                                  res_ok.reshape(-1))
        xs = xs.replace(
            reward_archive=em.add_to_reward_archive(xs.reward_archive, slot_batch.ancestor, stop),
            emitters=em.scatter(xs.emitters, new_slot, slot_batch.replace(active=slot_batch.active & ~stop), occupied),
            counts=xs.counts.replace(terminated=xs.counts.terminated + stop.sum(dtype=jnp.int32)),
            slots=jnp.where(stop, -1, new_slot))
        return self._next_emitter_phase(search, s.replace(archive=archive, exploitation=xs))

    def transition(self, search, s, phase: int):
        return self._promote(search, s)  # the only transition: bootstrap_end

    def _promote(self, search, s):
        """The end of a bootstrap batch: promote the improving candidates, then go on."""
        xs = s.exploitation
        slot_ok = jnp.arange(self.parallel) < xs.boot_n
        idx = jax.lax.dynamic_slice(xs.order, (xs.cursor,), (self.parallel,))
        boot = em.estimate_improvement(xs.boot, set_init=jnp.ones((self.parallel,), bool))
        improved = slot_ok & (boot.improvement > 0)
        emitters, evicted = em.promote(xs.emitters, boot, improved)
        valid = xs.candidates.valid.at[jnp.where(slot_ok, idx, xs.candidates.valid.shape[0])].set(False, mode="drop")
        counts = xs.counts.replace(bootstrapped=xs.counts.bootstrapped + xs.boot_n,
                                   promoted=xs.counts.promoted + improved.sum(dtype=jnp.int32),
                                   evicted=xs.counts.evicted + evicted)
        xs = xs.replace(emitters=emitters, candidates=xs.candidates.replace(valid=valid), counts=counts,
                        cursor=xs.cursor + xs.boot_n)
        return self._next_after_bootstrap(search, s.replace(exploitation=xs))

    def run_chunk(self, search, s):
        def bootstrap(s):
            s = search.evaluate_phase(s, BOOT_POP)
            s = jax.lax.fori_loop(0, self.bootstrap_generations, lambda _, s: search.evaluate_phase(s, BOOT_GEN), s)
            return self._promote(search, s)

        s = jax.lax.while_loop(lambda s: search.exploit_phase(s) == BOOT_POP, bootstrap, s)
        return jax.lax.while_loop(lambda s: search.exploit_phase(s) == EMIT,
                                  lambda s: search.evaluate_phase(s, EMIT), s)

    def end(self, search, s):
        """Re-estimate the improvement of the emitters still running when the chunk ends."""
        xs = s.exploitation
        occupied = xs.slots >= 0
        batch = em.estimate_improvement(em.gather(xs.emitters, xs.slots), set_init=jnp.zeros((self.parallel,), bool))
        return s.replace(exploitation=xs.replace(emitters=em.scatter(xs.emitters, xs.slots, batch, occupied),
                                                 slots=jnp.full_like(xs.slots, -1)))

    # -- what it stores and reports ------------------------------------------------------------
    def training_sets(self, xs: ElitistState):
        return {"reward_archive": (xs.reward_archive.data, xs.reward_archive.mask)}

    def map_individuals(self, xs: ElitistState, fn):
        e, c, r = xs.emitters, xs.candidates, xs.reward_archive
        return xs.replace(
            reward_archive=r.replace(data=fn(r.data, r.mask)),
            candidates=c.replace(ancestor=fn(c.ancestor, c.valid)),
            emitters=e.replace(ancestor=fn(e.ancestor, e.active), pop=fn(e.pop, e.active[:, None]),
                               reservoir=fn(e.reservoir, e.active[:, None] & jnp.isfinite(e.reservoir_key))))

    def archives(self, xs: ElitistState) -> dict[str, Any]:
        return {"reward_archive": xs.reward_archive}

    def fields(self) -> tuple[Field, ...]:
        return (Field("reward_archive_size", "entries in the reward archive"),
                Field("emitters", "emitters active now"), Field("candidates", "candidates waiting for a bootstrap"),
                Field("emitters_created", "emitters promoted so far"),
                Field("emitters_terminated", "emitters stopped by stagnation so far"),
                Field("explore_evaluations", "evaluations spent exploring"),
                Field("exploit_assigned", "exploitation evaluations spent on each reward area", per_area=True),
                Field("reward_archive_dropped", "rewarded genomes the full reward archive dropped (it keeps the best)",
                      drop=True),
                Field("candidates_dropped", "candidates the full buffer dropped (it keeps the most novel)", drop=True),
                Field("emitters_evicted", "emitters the full set evicted (it keeps the most improving)", drop=True))

    def metrics(self, xs: ElitistState, progress) -> dict[str, jax.Array]:
        return dict(reward_archive_size=xs.reward_archive.count, emitters=xs.emitters.active.sum(dtype=jnp.int32),
                    candidates=xs.candidates.valid.sum(dtype=jnp.int32), emitters_created=xs.counts.promoted,
                    emitters_terminated=xs.counts.terminated, explore_evaluations=progress.explore_evaluations,
                    exploit_assigned=xs.counts.assigned, reward_archive_dropped=xs.reward_archive.dropped,
                    candidates_dropped=xs.candidates.dropped, emitters_evicted=xs.counts.evicted)
