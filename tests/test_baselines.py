"""MAP-Elites' grid insertion against sequential insertion, CMA-ME and MOO-NR end to end."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import qdjax
from qdjax import grid
from qdjax.run import run_search


def test_grid_insert_matches_sequential_insertion():
    rng = np.random.default_rng(0)
    n = 400
    pts = rng.uniform(0, 1, size=(n, 2)).astype(np.float32) ** 3  # crowded cells near 0
    reward = np.round(rng.uniform(0, 1, size=n), 1).astype(np.float32)  # many ties
    mask = rng.random(n) < 0.9
    items = {"id": jnp.arange(n), "reward": jnp.asarray(reward)}
    archive = grid.empty_grid_archive({"id": jnp.int32(0), "reward": jnp.float32(0)})
    # two batches, to also check against elites already stored
    for part in (slice(0, 200), slice(200, 400)):
        archive, stored = grid.insert(archive, jax.tree.map(lambda x: x[part], items), jnp.asarray(pts[part]),
                                      lambda d: d["reward"], jnp.asarray(mask[part]), (0.0, 0.0), (1.0, 1.0))
    elite = {}
    for i in range(n):  # the authors' rule, one agent at a time: replace if reward >= stored
        if not mask[i]:
            continue
        cell = min(int(pts[i, 0] * 50), 49) * 50 + min(int(pts[i, 1] * 50), 49)
        if cell not in elite or reward[i] >= reward[elite[cell]]:
            elite[cell] = i
    filled = np.flatnonzero(np.asarray(archive.filled))
    assert set(filled.tolist()) == set(elite)
    assert all(int(archive.data["id"][c]) == elite[c] for c in filled)


@pytest.fixture(scope="module")
def point():
    return envs.make_env("point2d")


@pytest.mark.parametrize("name", ["me", "cma_me", "moo_nr"])
def test_baselines_spend_the_budget_exactly_and_store_what_they_found(point, name):
    algo = qdjax.make(name, point, budget=2550)
    state, history, _ = run_search(algo, [0, 1])
    assert history.final("evaluations").tolist() == [2550, 2550]
    arch = algo.archives(state)
    a = next(iter(arch.values()))
    assert np.all(np.asarray(a.count) > 0)
    if name != "moo_nr":  # one elite per cell, as many as the cells the evaluations reached
        lo, hi = point.descriptor_low, point.descriptor_high
        pts = np.asarray(a.data.point)[0, : int(a.count[0])]
        cells = {tuple(np.minimum(((p - lo) / (np.array(hi) - lo) * 50).astype(int), 49)) for p in pts}
        assert len(cells) == int(a.count[0])
        reached = history.final("coverage")[0] / 100 * 2500
        if name == "me":
            assert int(a.count[0]) == pytest.approx(reached, abs=1)
        else:  # CMA-ME does not store its initial genomes, only uses them as emitter means
            assert int(a.count[0]) <= reached + 1


def test_cma_me_emitters_restart_when_they_store_nothing(point):
    algo = qdjax.make("cma_me", point, budget=2000, generation={"population": 4}, exploitation={"population": 6})
    s = jax.jit(algo.init)(jax.random.key(0))
    step = jax.jit(algo.step)
    cma = lambda s: s.exploitation.cma
    means = np.asarray(cma(s).mean).copy()
    for _ in range(20):
        s, _ = step(s)
    # Restarted emitters sit on an elite's genome with the initial step size again.
    std = np.asarray(cma(s).std)
    assert np.any(np.isclose(std, 0.5)) or not np.allclose(np.asarray(cma(s).mean), means)
    elites = np.asarray(s.archive.data.genome)[np.asarray(s.archive.filled)]
    fresh = np.isclose(std, 0.5)
    for m in np.asarray(cma(s).mean)[fresh]:
        assert np.any(np.all(np.isclose(elites, m, atol=1e-6), axis=1))


def test_moo_nr_survivors_are_the_nsga2_selection(point):
    from qdjax import genome
    from qdjax.novelty import knn_novelty
    from qdjax.selection import nsga2_select

    algo = qdjax.make("moo_nr", point, budget=600, generation={"population": 20})
    s = jax.jit(algo.init)(jax.random.key(4))
    new, _ = jax.jit(algo.step)(s)
    _, k_gen, k_desc, _ = jax.random.split(s.key, 4)
    off = jax.jit(algo.evaluate)(k_desc, genome.mutate(k_gen, jnp.repeat(s.population.genome, 2, axis=0), 0.05))
    union_d = jnp.concatenate([s.population.descriptor, off.descriptor])
    union_r = jnp.concatenate([s.population.reward, off.reward])
    nov = knn_novelty(union_d, union_d, jnp.ones(60, bool), 15)
    idx, _ = nsga2_select(jnp.stack([nov, union_r], -1), jnp.ones(60, bool), 20)
    assert {tuple(np.round(x, 5)) for x in np.asarray(union_d[idx])} == \
        {tuple(np.round(x, 5)) for x in np.asarray(new.population.descriptor)}


def test_cma_me_advances_the_emitter_that_stored_fewest(point):
    """As the authors' np.argmin over `stored`: the fewest stored, the lowest index among equals;
    only that emitter's CMA-ES and count change in the iteration."""
    algo = qdjax.make("cma_me", point, budget=2000, generation={"population": 4})
    s = jax.jit(algo.init)(jax.random.key(0))
    s = s.replace(exploitation=s.exploitation.replace(stored=jnp.array([3, 1, 1, 5], jnp.int32)))
    req = jax.jit(lambda s: algo.exploitation.request(algo, s, 0))(s)
    assert np.asarray(req.aux[0]).tolist() == [1] and req.genomes.shape == (1, 6, 3)
    new, _ = jax.jit(algo.step)(s)
    before, after = np.asarray(s.exploitation.cma.mean), np.asarray(new.exploitation.cma.mean)
    np.testing.assert_array_equal(np.delete(after, 1, axis=0), np.delete(before, 1, axis=0))
    assert int(new.exploitation.stored[1]) != 1 or not np.allclose(after[1], before[1])
    assert int(new.progress.evaluations) == int(s.progress.evaluations) + 6


def test_cma_me_resamples_out_of_bounds_genomes_as_the_cmaes_package(point):
    """With a step size wide enough that most samples leave [-5, 5], `resample` redraws them (few
    end exactly on a bound), `clip` piles them on the bounds."""
    on_bound = {}
    for bounds in ("resample", "clip"):
        algo = qdjax.make("cma_me", point, budget=2000, generation={"population": 4},
                          exploitation={"sigma0": 6.0, "bounds": bounds, "parallel": 4})
        s = jax.jit(algo.init)(jax.random.key(1))
        g = np.asarray(jax.jit(lambda s: algo.exploitation.request(algo, s, 0))(s).genomes)
        assert np.all(np.abs(g) <= 5.0)
        on_bound[bounds] = float(np.mean(np.isclose(np.abs(g), 5.0)))
    assert on_bound["resample"] < 0.02 < 0.1 < on_bound["clip"], on_bound


def test_cma_me_counts_its_initial_genomes_but_does_not_record_them(point):
    algo = qdjax.make("cma_me", point, budget=2000)
    s = jax.jit(algo.init)(jax.random.key(0))
    assert int(s.progress.evaluations) == 100 and not bool(s.progress.coverage_grid.any())
    assert int(s.archive.count) == 0
