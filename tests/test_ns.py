"""The NS family: compiled steps, seeds under vmap, exact budgets, archive rules, and the
thesis' ordering of NS above its random baselines."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qdjax
from qdjax.run import run_search


@pytest.fixture(scope="module")
def tiny_ns(short_maze):
    # Initial 20 + 3 generations of 40 + a partial one of 10 (exactness of the last step).
    return qdjax.make("ns", short_maze, budget=20 + 3 * 40 + 10, generation={"population": 20, "offspring_per_parent": 2})


def test_genome_size_and_step_shapes(tiny_ns):
    state = jax.jit(tiny_ns.init)(jax.random.key(0))
    assert state.population.genome.shape == (20, 63)
    assert int(state.progress.evaluations) == 20
    state, metrics = jax.jit(tiny_ns.step)(state)
    assert int(metrics.evaluations) == 60 and int(metrics.archive_size) == 5
    assert state.archive.capacity == 5 * tiny_ns.n_steps


def test_budget_is_spent_exactly_and_archive_grows_by_five(tiny_ns):
    init, step = jax.jit(tiny_ns.init), jax.jit(tiny_ns.step)
    state = init(jax.random.key(1))
    evals, sizes = [], []
    for _ in range(tiny_ns.n_steps):
        state, m = step(state)
        evals.append(int(m.evaluations))
        sizes.append(int(m.archive_size))
    assert tiny_ns.n_steps == 4
    assert evals == [60, 100, 140, 150] and evals[-1] == tiny_ns.budget
    assert sizes == [5, 10, 15, 20]
    # Archived genomes are offspring that were evaluated: each is a mutation of some parent,
    # hence within the bounds and never a padding row of zeros.
    g = np.asarray(state.archive.data.genome)
    assert np.all(np.abs(g) <= 5.0) and np.all(np.any(g != 0, axis=1))


def test_generation_replayed_in_numpy(short_maze):
    """One step against an independent numpy replay of the rules: offspring = 2 mutants per
    parent; novelty = mean distance to the k nearest others in parents + offspring (+ the empty
    archive); survivors = the M most novel; 5 archived entries drawn from the offspring."""
    from qdjax import genome

    algo = qdjax.make("ns", short_maze, budget=300, generation={"population": 10, "offspring_per_parent": 2, "k": 3})
    state = jax.jit(algo.init)(jax.random.key(2))
    new, _ = jax.jit(algo.step)(state)
    _, k_gen, k_desc, _ = jax.random.split(state.key, 4)
    children = genome.mutate(k_gen, jnp.repeat(state.population.genome, 2, axis=0), 0.05)
    offspring = jax.tree.map(np.asarray, jax.jit(algo.evaluate)(k_desc, children))
    # The mutants really are small perturbations of their parents.
    parent_of = np.repeat(np.asarray(state.population.genome), 2, axis=0)
    assert 0 < np.abs(offspring.genome - parent_of).max() < 0.05 * 6
    union = np.concatenate([np.asarray(state.population.descriptor), offspring.descriptor])
    dist = np.linalg.norm(union[:, None] - union[None], axis=-1)
    nov = np.sort(dist, axis=1)[:, 1:4].mean(1)
    best = np.sort(nov)[::-1][:10]
    np.testing.assert_allclose(np.sort(np.asarray(new.novelty))[::-1], best, rtol=1e-4)
    survivors = {tuple(np.round(d, 5)) for d in np.asarray(new.population.descriptor)}
    expected = {tuple(np.round(union[i], 5)) for i in np.argsort(-nov)[:10]}
    assert survivors == expected
    archived = np.asarray(new.archive.data.genome)[: int(new.archive.count)]
    assert len(archived) == 5
    for g in archived:
        assert np.any(np.all(np.isclose(offspring.genome, g), axis=1))


def test_jit_step_and_vmap_over_seeds_equal_separate_runs(tiny_ns):
    seeds = [3, 4, 5]
    keys = jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))
    batched = jax.jit(jax.vmap(tiny_ns.init))(keys)
    vstep = jax.jit(jax.vmap(tiny_ns.step))
    for _ in range(3):
        batched, _ = vstep(batched)
    step = jax.jit(tiny_ns.step)
    for i, seed in enumerate(seeds):
        single = jax.jit(tiny_ns.init)(jax.random.key(seed))
        for _ in range(3):
            single, _ = step(single)
        np.testing.assert_allclose(np.asarray(batched.archive.data.genome[i]), np.asarray(single.archive.data.genome),
                                   atol=1e-5)
        np.testing.assert_allclose(np.asarray(batched.population.descriptor[i]), np.asarray(single.population.descriptor),
                                   atol=1e-4)
        assert int(batched.progress.evaluations[i]) == int(single.progress.evaluations)
        np.testing.assert_array_equal(np.asarray(batched.progress.coverage_grid[i]), np.asarray(single.progress.coverage_grid))


@pytest.mark.parametrize("name,dim", [("pns", 63), ("rns", 10), ("ns_multi", 10), ("rs", 2)])
def test_baselines_descriptor_spaces(short_maze, name, dim):
    algo = qdjax.make(name, short_maze, budget=300, generation={"population": 20})
    state = jax.jit(algo.init)(jax.random.key(0))
    state, m = jax.jit(algo.step)(state)
    assert state.population.descriptor.shape[-1] == dim
    if name == "pns":
        np.testing.assert_array_equal(np.asarray(state.population.descriptor), np.asarray(state.population.genome))
    if name == "rns":
        d = np.asarray(state.archive.data.descriptor[: int(state.archive.count)])
        assert d.min() >= 0 and d.max() < 1
    if name == "rs":
        assert int(m.evaluations) == 40  # a fresh population of 20 per generation


def test_rnd_is_an_alias_of_rs(short_maze):
    assert qdjax.make("rnd", short_maze, budget=300).config == qdjax.make("rs", short_maze, budget=300).config


@pytest.mark.slow
def test_ns_beats_random_baselines_in_coverage():
    """Thesis (TAXONS ch.): NS explores the maze far better than RNS and RS. 4 seeds each, a
    3,100-evaluation budget and a 500-step horizon, run under vmap."""
    import envs

    env = envs.make_env("hardmaze", episode_length=500)
    seeds = [0, 1, 2, 3]
    final = {}
    for name in ("ns", "rns", "rs"):
        _, history, _ = run_search(qdjax.make(name, env, budget=3100), seeds)
        final[name] = history.final("coverage")
    assert final["ns"].min() > final["rs"].max(), final
    assert final["ns"].min() > final["rns"].max(), final
    assert final["ns"].mean() > 1.3 * max(final["rs"].mean(), final["rns"].mean()), final


def assert_same_state(a, b):
    """Bitwise equality of two search states (PRNG keys compared by their data)."""
    data = lambda x: jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(data(x)), np.asarray(data(y)))


def test_run_chunk_steps_as_advance_does():
    """Runner.run_chunk (the benchmarks' way to time chunk by chunk) gives advance's state, step
    for step, and a chunk of n < chunk_steps advances n steps only."""
    import envs
    import qdjax
    from qdjax.runner import Runner

    algo = qdjax.make("ns", envs.make_env("point2d"), budget=1000)
    runner = Runner(algo, [0, 1], chunk_steps=2)
    state, history = runner.init()
    whole, _ = runner.advance(state, history)
    done = 0
    while done < algo.n_steps:
        n = min(2, algo.n_steps - done)
        state, metrics = runner.run_chunk(state, n)
        done += n
    assert algo.n_steps % 2 == 1  # the last chunk is a partial one
    assert_same_state(whole, state)
    evaluations = np.asarray(metrics["evaluations"])
    assert (evaluations[:, n - 1] == 1000).all()  # (seeds, chunk_steps)
    assert (evaluations[:, n:] == 0).all()  # the skipped step's row is padding


def test_chunks_bounded_in_time_give_the_same_run():
    """A chunk's steps follow the last chunk's wall time (CHUNK_SECONDS), through the same
    compiled program; the run's state and history do not depend on the chunking."""
    import envs
    import qdjax
    from qdjax.runner import CHUNK_GROWTH, Runner

    algo = qdjax.make("ns", envs.make_env("point2d"), budget=600)
    runner = Runner(algo, [0, 1], chunk_steps=algo.n_steps, chunk_seconds=None)
    state0, history0 = runner.init()
    whole, whole_history = runner.advance(state0, history0)
    sizes = []
    runner.chunk_seconds = 1e-9  # every chunk after the first: 1 step
    chunked, chunked_history = runner.advance(state0, history0, on_chunk=lambda s, h: sizes.append(h.steps))
    assert sizes == list(range(1, algo.n_steps + 1))
    assert_same_state(whole, chunked)
    for name, values in whole_history.arrays.items():
        np.testing.assert_array_equal(values, chunked_history.arrays[name], err_msg=name)

    runner.chunk_seconds, runner.chunk_steps = 10.0, 500
    assert runner.next_chunk(400, None) == 1  # no rate yet
    assert runner.next_chunk(400, (10, 1.0)) == min(100, CHUNK_GROWTH * 10)  # 10 steps/s for 10 s, growth-capped
    assert runner.next_chunk(400, (100, 5.0)) == 200  # 20 steps/s
    assert runner.next_chunk(150, (100, 5.0)) == 150  # what is left
    assert runner.next_chunk(400, (1, 60.0)) == 1  # slower than the bound: still a step
    with pytest.raises(ValueError, match="chunk_seconds=0"):
        Runner(algo, [0], chunk_seconds=0)
