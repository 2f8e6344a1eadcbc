"""SERENE's elitist emitters: a padded set of local reward optimisers advanced in lockstep.

An emitter is spawned from a rewarded genome (its ancestor) found by the exploration. It keeps a
population of P = 6 genomes around the ancestor, mutated with a fixed step size sigma = (the
ancestor's smallest genome distance to the rest of the NS population and offspring) / 3, and
each generation breeds 2 offspring per member and keeps the P best by reward ((mu + lambda)).
Its history of population rewards gives its improvement, mean(last 3) - mean(first 3), and its
stagnation test over a window of W = int(20 n / P + 120) generations. Rewarded genomes it finds
enter the reward archive (its best the first time, then every genome beating its best archived
reward); genomes more novel than its most novel one so far go to a buffer of which N_Q drawn at
random join the novelty archive when it ends (a reservoir sample: uniform over everything the
buffer ever received, in fixed memory).

Everything is padded: `Candidates` (rewarded ancestors waiting for their bootstrap) and
`EmitterSet` (active emitters) have fixed capacities with documented overflow policies, and the
functions here act on a batch of E "slots", emitters gathered from the set, so that E emitters
share one rollout call.
"""
from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from qdjax import archive as archive_lib
from qdjax import novelty as novelty_lib
from qdjax.individuals import Individuals, flatten, take


@flax.struct.dataclass
class Candidates:
    """Rewarded ancestors waiting for their bootstrap (capacity C). When full, the C most novel
    (against the reward archive, when they were found) are kept."""

    ancestor: Individuals  # (C,)
    sigma: jax.Array  # (C,)
    novelty: jax.Array  # (C,)
    valid: jax.Array  # (C,)
    dropped: jax.Array  # ()


def empty_candidates(example: Individuals, capacity: int) -> Candidates:
    z = lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype)
    return Candidates(ancestor=jax.tree.map(z, example), sigma=jnp.zeros((capacity,)), novelty=jnp.zeros((capacity,)),
                      valid=jnp.zeros((capacity,), bool), dropped=jnp.int32(0))


def add_candidates(c: Candidates, ancestors: Individuals, sigma, nov, mask) -> Candidates:
    pool = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), c.ancestor, ancestors)
    valid = jnp.concatenate([c.valid, mask])
    scores = jnp.where(valid, jnp.concatenate([c.novelty, nov]), -jnp.inf)
    cap = c.valid.shape[0]
    idx = jax.lax.top_k(scores, cap)[1]
    kept = valid[idx]
    return Candidates(
        ancestor=take(pool, idx),
        sigma=jnp.concatenate([c.sigma, sigma])[idx],
        novelty=jnp.concatenate([c.novelty, nov])[idx],
        valid=kept,
        dropped=c.dropped + valid.sum(dtype=jnp.int32) - kept.sum(dtype=jnp.int32),
    )


@flax.struct.dataclass
class EmitterSet:
    """Up to E_max emitters (leading axis). `history` is a ring buffer of the population rewards
    of the last W generations, written at (value index mod W); value 0 is the initial population."""

    active: jax.Array  # (E,)
    ancestor: Individuals  # (E,)
    sigma: jax.Array  # (E,)
    pop: Individuals  # (E, P)
    steps: jax.Array  # (E,) generations run (the initial population is not one)
    history: jax.Array  # (E, W, P)
    init_mean: jax.Array  # (E,) mean reward of the first 3 recorded populations
    improvement: jax.Array  # (E,)
    archived_best: jax.Array  # (E,) best reward this emitter archived, -inf if none yet
    best_novelty: jax.Array  # (E,) novelty of its most novel genome so far
    novel_is_ancestor: jax.Array  # (E,) the most novel is still the ancestor
    reservoir: Individuals  # (E, R) novelty-archive candidates
    reservoir_key: jax.Array  # (E, R) random priorities, +inf for empty entries


def empty_emitters(example: Individuals, capacity: int, pop_size: int, window: int, reservoir: int) -> EmitterSet:
    def z(shape):
        return lambda x: jnp.zeros(shape + jnp.shape(x), jnp.asarray(x).dtype)

    return EmitterSet(
        active=jnp.zeros((capacity,), bool),
        ancestor=jax.tree.map(z((capacity,)), example),
        sigma=jnp.zeros((capacity,)),
        pop=jax.tree.map(z((capacity, pop_size)), example),
        steps=jnp.zeros((capacity,), jnp.int32),
        history=jnp.zeros((capacity, window, pop_size)),
        init_mean=jnp.zeros((capacity,)),
        improvement=jnp.zeros((capacity,)),
        archived_best=jnp.full((capacity,), -jnp.inf, jnp.float32),
        best_novelty=jnp.zeros((capacity,)),
        novel_is_ancestor=jnp.ones((capacity,), bool),
        reservoir=jax.tree.map(z((capacity, reservoir)), example),
        reservoir_key=jnp.full((capacity, reservoir), jnp.inf, jnp.float32),
    )


def initial_sigma(genomes, candidate_mask, others_mask, fallback: float):
    """sigma_i = min distance from genome i to every other genome of the set / 3 (fallback if 0)."""
    d2 = novelty_lib.ordered_sum(jnp.square(genomes[:, None, :] - genomes[None, :, :]))
    n = genomes.shape[0]
    d2 = jnp.where(others_mask[None, :] & ~jnp.eye(n, dtype=bool), d2, jnp.inf)
    sigma = jnp.sqrt(jnp.min(d2, axis=1)) / 3.0
    return jnp.where(candidate_mask & (sigma > 0) & jnp.isfinite(sigma), sigma, fallback)


def new_emitters(key, ancestors: Individuals, sigma, pop_size: int, window: int, reservoir: int, bounds) -> EmitterSet:
    """Emitters (one per ancestor, batch axis n) whose populations are P mutants of the ancestor,
    not yet evaluated: `pop.reward` is filled by the first `record_generation`."""
    n, g = ancestors.genome.shape
    noise = jax.random.normal(key, (n, pop_size, g)) * sigma[:, None, None]
    genomes = jnp.clip(ancestors.genome[:, None, :] + noise, bounds[0], bounds[1])
    pop = jax.tree.map(lambda x: jnp.repeat(x[:, None], pop_size, axis=1), ancestors).replace(genome=genomes)
    res = jax.tree.map(lambda x: jnp.repeat(x[:, None], reservoir, axis=1), ancestors)
    return EmitterSet(
        active=jnp.ones((n,), bool),
        ancestor=ancestors,
        sigma=sigma,
        pop=pop,
        steps=jnp.zeros((n,), jnp.int32),
        history=jnp.zeros((n, window, pop_size)),
        init_mean=jnp.zeros((n,)),
        improvement=jnp.zeros((n,)),
        archived_best=jnp.full((n,), -jnp.inf, jnp.float32),
        best_novelty=jnp.zeros((n,)),
        novel_is_ancestor=jnp.ones((n,), bool),
        reservoir=res,
        reservoir_key=jnp.full((n, reservoir), jnp.inf, jnp.float32),
    )


def n_values(e: EmitterSet):
    """Rewards recorded so far: the initial population and one per generation."""
    return e.steps + 1


def record_values(e: EmitterSet, index):
    """Write the current population rewards as value number `index` (per emitter)."""
    w = e.history.shape[1]
    rows = jnp.arange(e.history.shape[0])
    return e.replace(history=e.history.at[rows, index % w].set(e.pop.reward))


def _values(e: EmitterSet, first, count: int):
    """Recorded values first .. first + count - 1 of every emitter, (E, count, P)."""
    w = e.history.shape[1]
    idx = (first[:, None] + jnp.arange(count)[None, :]) % w
    return jnp.take_along_axis(e.history, idx[:, :, None], axis=1)


def estimate_improvement(e: EmitterSet, set_init):
    """improvement = max(mean of the last 3 recorded populations - mean of the first 3, 0); the
    first 3 are frozen the first time (`set_init`), as in the authors' code."""
    first3 = _values(e, jnp.zeros_like(e.steps), 3).mean(axis=(1, 2))
    init_mean = jnp.where(set_init, first3, e.init_mean)
    last3 = _values(e, n_values(e) - 3, 3).mean(axis=(1, 2))
    return e.replace(init_mean=init_mean, improvement=jnp.maximum(last3 - init_mean, 0.0))


def stagnated(e: EmitterSet):
    """SERENE's custom stagnation: past W generations, over the last W recorded values, the
    first 20 are at least as good as the last 20 by median or by max."""
    w = e.history.shape[1]
    n = n_values(e)
    first = _values(e, n - w, 20).reshape(e.steps.shape[0], -1)
    last = _values(e, n - 20, 20).reshape(e.steps.shape[0], -1)
    worse = (jnp.median(first, axis=1) >= jnp.median(last, axis=1)) | (first.max(1) >= last.max(1))
    return (e.steps > w) & worse


def breed(key, e: EmitterSet, offspring_per_parent: int, bounds):
    """Offspring genomes (E, P * m, G): m Gaussian mutants of each member with the emitter's sigma."""
    parents = jnp.repeat(e.pop.genome, offspring_per_parent, axis=1)
    noise = jax.random.normal(key, parents.shape) * e.sigma[:, None, None]
    return jnp.clip(parents + noise, bounds[0], bounds[1])


def elitist_update(e: EmitterSet, offspring: Individuals, valid) -> EmitterSet:
    """(mu + lambda): the P best by reward of population and valid offspring, per emitter."""
    p = e.pop.reward.shape[1]

    def one(pop, off, ok):
        pool = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), pop, off)
        mask = jnp.concatenate([jnp.ones((p,), bool), ok])
        idx = jax.lax.top_k(jnp.where(mask, pool.reward, -jnp.inf), p)[1]
        return take(pool, idx)

    return e.replace(pop=jax.vmap(one)(e.pop, offspring, valid))


def reward_archive_entries(e: EmitterSet, occupied):
    """Which population members (E, P) enter the reward archive after a generation: the best if
    positive the first time, then every one beating the emitter's best archived reward."""
    r = e.pop.reward
    first_time = ~jnp.isfinite(e.archived_best)
    best = jnp.argmax(r, axis=1)
    is_best = jnp.arange(r.shape[1])[None, :] == best[:, None]
    first = is_best & (r > 0)
    later = r > e.archived_best[:, None]
    enter = jnp.where(first_time[:, None], first, later) & occupied[:, None]
    archived = jnp.max(jnp.where(enter, r, -jnp.inf), axis=1)
    return enter, e.replace(archived_best=jnp.maximum(e.archived_best, archived))


def update_novelty(key, e: EmitterSet, reference, reference_mask, k: int, occupied) -> EmitterSet:
    """Novelty of the population against the frozen exploration reference set; members more
    novel than the most novel so far enter the reservoir; then the most novel is updated."""
    n_e, p, d = e.pop.descriptor.shape
    nov = novelty_lib.knn_novelty(e.pop.descriptor.reshape(-1, d), reference, reference_mask, k).reshape(n_e, p)
    better = (nov > e.best_novelty[:, None]) & occupied[:, None]
    priority = jnp.where(better, jax.random.uniform(key, (n_e, p)), jnp.inf)
    r = e.reservoir_key.shape[1]

    def merge(res, res_key, pop, pri):
        pool = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), res, pop)
        keys = jnp.concatenate([res_key, pri])
        idx = jax.lax.top_k(-keys, r)[1]  # the r smallest priorities: a uniform sample
        return take(pool, idx), keys[idx]

    reservoir, reservoir_key = jax.vmap(merge)(e.reservoir, e.reservoir_key, e.pop, priority)
    top = nov.max(axis=1)
    improved = (top > e.best_novelty) & occupied
    return e.replace(reservoir=reservoir, reservoir_key=reservoir_key,
                     best_novelty=jnp.where(improved, top, e.best_novelty),
                     novel_is_ancestor=e.novel_is_ancestor & ~improved)


def gather(e: EmitterSet, idx) -> EmitterSet:
    """Emitters at indices idx (clipped into range; callers mask out empty slots)."""
    return take(e, jnp.clip(idx, 0, e.active.shape[0] - 1))


def scatter(e: EmitterSet, idx, batch: EmitterSet, occupied) -> EmitterSet:
    """Write a batch of emitters back at indices idx where occupied."""
    target = jnp.where(occupied, idx, e.active.shape[0])
    return jax.tree.map(lambda full, part: full.at[target].set(part, mode="drop"), e, batch)


def promote(e: EmitterSet, new: EmitterSet, mask) -> tuple[EmitterSet, Any]:
    """Add emitters (where mask); when the set is full, the least improving emitters make way
    for better new ones (the set's overflow policy). Returns the set and how many were lost."""
    pool = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), e, new)
    valid = jnp.concatenate([e.active, mask])
    scores = jnp.where(valid, pool.improvement, -jnp.inf)
    cap = e.active.shape[0]
    idx = jax.lax.top_k(scores, cap)[1]
    out = take(pool, idx)
    out = out.replace(active=valid[idx])
    return out, valid.sum(dtype=jnp.int32) - out.active.sum(dtype=jnp.int32)


def add_to_reward_archive(arch: archive_lib.Archive, items: Individuals, mask) -> archive_lib.Archive:
    """Add the masked entries of a (..., ) batch of Individuals, keeping the best rewards when full."""
    return archive_lib.add_keep_best(arch, flatten(items, mask.ndim), mask.reshape(-1), lambda d: d.reward)
