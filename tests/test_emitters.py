"""SERENE's emitter rules on hand-made genomes and reward histories."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdjax import emitters as em
from qdjax.individuals import Individuals

P, W, R = 6, 130, 5


def individuals(n, genome_size=3, d=2, reward=None, shape=None):
    shape = shape or (n,)
    return Individuals(
        genome=jnp.zeros(shape + (genome_size,)), descriptor=jnp.zeros(shape + (d,)), point=jnp.zeros(shape + (d,)),
        reward=jnp.zeros(shape) if reward is None else jnp.asarray(reward, jnp.float32), area=jnp.zeros(shape, jnp.int32))


def emitter_set(n=1):
    return em.empty_emitters(jax.tree.map(lambda x: x[0], individuals(1)), n, P, W, R)


def with_history(values):
    """One emitter whose recorded population rewards are `values` (T, P), value 0 first."""
    e = emitter_set(1)
    values = np.asarray(values, np.float32)
    for i, v in enumerate(values):
        e = e.replace(pop=e.pop.replace(reward=jnp.asarray(v)[None]))
        e = em.record_values(e, jnp.array([i]))
    return e.replace(steps=jnp.array([len(values) - 1]), active=jnp.array([True]))


def test_initial_sigma_is_a_third_of_the_nearest_other_genome():
    g = jnp.array([[0.0, 0.0], [3.0, 4.0], [0.0, 1.5], [10.0, 10.0]])
    mask = jnp.array([True, True, True, False])  # the last is padding: not a neighbour
    sigma = em.initial_sigma(g, jnp.ones(4, bool), mask, fallback=0.05)
    np.testing.assert_allclose(np.asarray(sigma[:3]), [1.5 / 3, np.hypot(3, 2.5) / 3, 1.5 / 3], rtol=1e-6)
    twins = em.initial_sigma(jnp.array([[1.0, 1.0], [1.0, 1.0]]), jnp.ones(2, bool), jnp.ones(2, bool), 0.05)
    np.testing.assert_allclose(np.asarray(twins), [0.05, 0.05])  # distance 0 falls back to sigma


def test_improvement_is_last_three_minus_first_three_frozen():
    values = [[0.0] * P, [0.1] * P, [0.2] * P, [0.3] * P, [0.5] * P, [0.7] * P]
    e = em.estimate_improvement(with_history(values), set_init=jnp.array([True]))
    assert float(e.improvement[0]) == pytest.approx((0.3 + 0.5 + 0.7) / 3 - 0.1)
    # Later estimates keep the first three frozen and clip at 0.
    e = e.replace(pop=e.pop.replace(reward=jnp.zeros((1, P))))
    for i in range(6, 9):
        e = em.record_values(e, jnp.array([i]))
    e = em.estimate_improvement(e.replace(steps=jnp.array([8])), set_init=jnp.array([False]))
    assert float(e.improvement[0]) == 0.0 and float(e.init_mean[0]) == pytest.approx(0.1)


def test_stagnation_window_rules():
    rng = np.random.default_rng(0)
    rising = np.linspace(0, 1, W + 5)[:, None] + 0.001 * rng.random((W + 5, P))
    assert not bool(em.stagnated(with_history(rising))[0])
    flat = np.full((W + 5, P), 0.5)
    assert bool(em.stagnated(with_history(flat))[0])  # median(first 20) >= median(last 20)
    # A higher max early in the window stops it even when the median improves.
    peak = rising.copy()
    peak[W + 5 - W + 3, 0] = 10.0  # inside the first 20 of the last W values
    assert bool(em.stagnated(with_history(peak))[0])
    # Never before W generations, however flat.
    assert not bool(em.stagnated(with_history(flat[: W - 2]))[0])


def test_reward_archive_takes_the_best_first_then_only_strictly_better():
    e = emitter_set(1).replace(active=jnp.array([True]))
    occupied = jnp.array([True])
    e = e.replace(pop=e.pop.replace(reward=jnp.array([[0.0, 0.3, 0.2, 0.0, 0.3, 0.1]])))
    enter, e = em.reward_archive_entries(e, occupied)
    assert np.asarray(enter).sum() == 1 and bool(enter[0, 1]) and float(e.archived_best[0]) == pytest.approx(0.3)
    e = e.replace(pop=e.pop.replace(reward=jnp.array([[0.3, 0.35, 0.3, 0.4, 0.1, 0.29]])))
    enter, e = em.reward_archive_entries(e, occupied)
    np.testing.assert_array_equal(np.asarray(enter[0]), [False, True, False, True, False, False])
    assert float(e.archived_best[0]) == pytest.approx(0.4)
    zero = emitter_set(1).replace(pop=e.pop.replace(reward=jnp.zeros((1, P))))
    assert not np.asarray(em.reward_archive_entries(zero, occupied)[0]).any()  # nothing positive yet


def test_elitist_update_keeps_the_best_of_population_and_valid_offspring():
    e = emitter_set(1).replace(pop=individuals(1, reward=[[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]], shape=(1, P)))
    off = individuals(1, reward=[np.arange(12) / 10.0], shape=(1, 12))
    valid = jnp.array([[True] * 8 + [False] * 4])  # 0.8 .. 1.1 were not evaluated
    out = em.elitist_update(e, off, valid)
    np.testing.assert_allclose(np.sort(np.asarray(out.pop.reward[0])), [0.4, 0.5, 0.5, 0.6, 0.6, 0.7], rtol=1e-6)


def test_reservoir_holds_only_genomes_more_novel_than_the_best_so_far():
    e = emitter_set(1).replace(active=jnp.array([True]), best_novelty=jnp.array([0.5]))
    pop = individuals(1, shape=(1, P))
    desc = jnp.array([[[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [5.0, 0.0], [6.0, 0.0], [7.0, 0.0]]])
    e = e.replace(pop=pop.replace(descriptor=desc))
    reference = jnp.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0]])
    e = em.update_novelty(jax.random.key(0), e, reference, jnp.ones(3, bool), 2, jnp.array([True]))
    stored = np.asarray(e.reservoir.descriptor[0])[np.isfinite(np.asarray(e.reservoir_key[0]))]
    assert sorted(stored[:, 0].tolist()) == [5.0, 6.0, 7.0]
    assert not bool(e.novel_is_ancestor[0]) and float(e.best_novelty[0]) > 6.0


def test_reservoir_is_a_uniform_sample():
    def sample(key):
        e = emitter_set(1).replace(active=jnp.array([True]))
        for batch in range(5):  # 5 batches of 6 distinct items, all eligible
            desc = jnp.stack([jnp.arange(6.0) + 6 * batch, jnp.zeros(6)], -1)[None]
            e = e.replace(pop=e.pop.replace(descriptor=desc), best_novelty=jnp.array([-1.0]))
            key, k = jax.random.split(key)
            e = em.update_novelty(k, e, jnp.zeros((1, 2)), jnp.zeros(1, bool), 1, jnp.array([True]))
        return e.reservoir.descriptor[0, :, 0]

    drawn = np.asarray(jax.jit(jax.vmap(sample))(jax.random.split(jax.random.key(0), 600))).astype(int)
    counts = np.bincount(drawn.ravel(), minlength=30)
    # 600 draws of 5 distinct among 30: each item expected 100 times
    assert all(len(set(row)) == 5 for row in drawn)
    assert counts.sum() == 3000 and counts.min() > 65 and counts.max() < 140


def test_promote_keeps_the_most_improving_when_full():
    e = emitter_set(3).replace(active=jnp.array([True, True, False]), improvement=jnp.array([0.5, 0.1, 0.0]))
    new = emitter_set(2).replace(improvement=jnp.array([0.3, 0.05]))
    out, lost = em.promote(e, new, jnp.array([True, True]))
    assert int(lost) == 1
    np.testing.assert_allclose(np.sort(np.asarray(out.improvement)[np.asarray(out.active)]), [0.1, 0.3, 0.5])


def test_candidate_buffer_keeps_the_most_novel_when_full():
    c = em.empty_candidates(jax.tree.map(lambda x: x[0], individuals(1)), 3)
    c = em.add_candidates(c, individuals(4), jnp.ones(4), jnp.array([0.4, 0.1, 0.9, 0.5]), jnp.array([True] * 4))
    assert int(c.dropped) == 1
    np.testing.assert_allclose(np.sort(np.asarray(c.novelty)[np.asarray(c.valid)]), [0.4, 0.5, 0.9])
