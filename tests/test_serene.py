"""SERENE end to end: exact budgets, chunks never exceeded, NS when there is no reward, seeds
under vmap, one emitter at a time for E = 1 and several for E > 1, and the thesis' claim that
exploitation improves on NS's rewards."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import qdjax
from qdjax.run import run_search

# lambda = 40: 3 generations per chunk
SMALL = dict(generation={"population": 20}, scheduler={"chunk_size": 120}, variation={"sigma": 0.3},
             exploitation={"max_emitters": 16, "max_candidates": 32})


def with_(base: dict, **parts) -> dict:
    """`base` with some parts' settings added to (or a part's kind swapped)."""
    out = {k: dict(v) for k, v in base.items()}
    for part, value in parts.items():
        if isinstance(value, dict):
            out.setdefault(part, {}).update(value)
        else:
            out.setdefault(part, {})["kind"] = value
    return out


@pytest.fixture(scope="module")
def point():
    return envs.make_env("point2d")


def run_steps(algo, key, n):
    init, step = jax.jit(algo.init), jax.jit(algo.step)
    s = init(key)
    out = []
    for _ in range(n):
        s, m = step(s)
        out.append(jax.tree.map(np.asarray, m))
    return s, out


def test_budget_is_exact_and_chunks_are_never_exceeded(point):
    algo = qdjax.make("serene", point, budget=2000, **SMALL)
    explore, exploit = jax.jit(algo.explore_chunk), jax.jit(algo.exploit_chunk)
    s = jax.jit(algo.init)(jax.random.key(0))
    exploited = 0
    for _ in range(40):
        before = int(s.progress.evaluations)
        s = explore(s)
        assert int(s.progress.evaluations) - before <= 120
        if bool(algo.exploitation.has_work(s.exploitation)):
            before = int(s.progress.evaluations)
            could_bootstrap = 2000 - before >= algo.exploitation.bootstrap_cost
            running = bool(s.exploitation.emitters.active.any()) and before < 2000
            s = exploit(s)
            used = int(s.progress.evaluations) - before
            assert used <= 120
            assert used > 0 or not (could_bootstrap or running)
            exploited += used
    assert int(s.progress.evaluations) == 2000 and exploited > 500
    assert int(s.exploitation.emitters.active.sum()) > 0 and int(s.exploitation.reward_archive.count) > 0


def test_run_spends_the_budget_exactly_for_every_scheduler(point):
    for scheduler in ("alternating", "fixed", "time", "ucb"):
        algo = qdjax.make("serene", point, budget=1500, **with_(SMALL, scheduler=scheduler))
        _, history, _ = run_search(algo, [0])
        assert history.final("evaluations").tolist() == [1500], scheduler
        assert history.final("exploit_chunks").min() > 0, scheduler


def test_without_reward_serene_is_ns_generation_for_generation():
    env = envs.make_env("hardmaze", episode_length=60)  # no reward area within 60 steps of the start
    serene = qdjax.make("serene", env, budget=20 + 6 * 40, **SMALL)
    ns = qdjax.make("ns", env, budget=20 + 6 * 40, generation={"population": 20}, variation={"sigma": 0.3})
    key = jax.random.key(3)
    s, metrics = run_steps(serene, key, 2)  # 2 chunks = 6 generations
    n, _ = run_steps(ns, key, 6)
    assert all(int(m.exploit_chunks) == 0 for m in metrics) and int(s.exploitation.reward_archive.count) == 0
    np.testing.assert_array_equal(np.asarray(s.population.genome), np.asarray(n.population.genome))
    assert int(s.archive.count) == int(n.archive.count) == 30
    np.testing.assert_array_equal(np.asarray(s.archive.data.genome[:30]), np.asarray(n.archive.data.genome[:30]))
    np.testing.assert_array_equal(np.asarray(s.progress.coverage_grid), np.asarray(n.progress.coverage_grid))


def test_vmap_over_seeds_equals_separate_runs(point):
    algo = qdjax.make("serene", point, budget=1500, **with_(SMALL, exploitation={"parallel": 2}))
    seeds = [5, 6]
    keys = jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))
    batched = jax.jit(jax.vmap(algo.init))(keys)
    vstep = jax.jit(jax.vmap(algo.step))
    for _ in range(4):
        batched, _ = vstep(batched)
    for i, seed in enumerate(seeds):
        single, _ = run_steps(algo, jax.random.key(seed), 4)
        assert int(batched.progress.evaluations[i]) == int(single.progress.evaluations)
        assert int(batched.exploitation.reward_archive.count[i]) == int(single.exploitation.reward_archive.count)
        np.testing.assert_allclose(np.asarray(batched.population.genome[i]), np.asarray(single.population.genome), atol=1e-5)
        np.testing.assert_allclose(np.asarray(batched.exploitation.emitters.improvement[i]),
                                   np.asarray(single.exploitation.emitters.improvement), atol=1e-5)
        np.testing.assert_allclose(np.asarray(batched.progress.max_reward[i]), np.asarray(single.progress.max_reward),
                                   atol=1e-6)


def test_one_emitter_at_a_time_with_e1_and_several_with_e4(point):
    """Run the emitter phase of a chunk on a state holding several emitters: with E = 1 only one
    of them advances (another only if the first stagnates), with E = 4 four advance together."""
    for e, want in ((1, 1), (4, 4)):
        algo = qdjax.make("serene", point, budget=20000, **with_(SMALL, exploitation={"parallel": e}))
        s, _ = run_steps(algo, jax.random.key(1), 8)
        x = s.exploitation
        assert int(x.emitters.active.sum()) >= 4
        s = s.replace(exploitation=x.replace(candidates=x.candidates.replace(valid=jnp.zeros_like(x.candidates.valid))))
        before = np.asarray(x.emitters.steps)
        after_state = jax.jit(algo.exploit_chunk)(s)  # no candidate: the whole chunk of 120 runs emitters
        advanced = int((np.asarray(after_state.exploitation.emitters.steps) != before).sum())
        stopped = int(after_state.exploitation.counts.terminated) - int(x.counts.terminated)
        assert want <= advanced <= want + stopped, (e, advanced, stopped)
        assert int(after_state.progress.evaluations) - int(s.progress.evaluations) == 120


def test_emitters_climb_to_the_centre_of_a_reward_area(point):
    """On the smooth toy problem the elitist emitters reach the centre of the area NS found."""
    serene = qdjax.make("serene", point, budget=6000)
    ns = qdjax.make("ns", point, budget=6000)
    _, hs, _ = run_search(serene, [0, 1, 2])
    _, hn, _ = run_search(ns, [0, 1, 2])
    assert hs.final("max_reward")[:, 0].min() > 0.97
    assert hs.final("rewarded")[:, 0].sum() > 5 * hn.final("rewarded")[:, 0].sum()  # budget goes to the area


@pytest.mark.slow
def test_serene_on_curling_exploits_without_losing_exploration():
    """Curling, 4 seeds, 12,000 evaluations. SERENE spends a large share of its budget on the
    reward areas; at equal exploration evaluations it covers the table like NS, and in every area
    that it reached in all seeds its emitters make the best reward higher than NS's. (An area that
    some seeds find only late is left out: whether NS happens to land closer to its centre is
    chance at this small budget; the thesis' curves are at 500,000.)"""
    env = envs.make_env("curling")
    seeds = [0, 1, 2, 3]
    _, hs, _ = run_search(qdjax.make("serene", env, budget=12000, exploitation={"parallel": 4}), seeds)
    explored = int(hs.final("explore_evaluations").min())
    _, hn, _ = run_search(qdjax.make("ns", env, budget=100 + (explored - 100) // 200 * 200), seeds)
    share = hs.final("exploit_assigned").sum(1) / 12000
    assert share.min() > 0.25, share
    assert hs.final("coverage").mean() > hn.final("coverage").mean() - 5.0
    best_serene, best_ns = hs.final("max_reward"), hn.final("max_reward")  # (seeds, areas)
    reached = (best_serene > 0).all(0)
    assert reached.any(), best_serene
    assert (best_serene.mean(0) > best_ns.mean(0))[reached].all(), (best_serene, best_ns)


def test_automatic_settings_follow_the_backend(point, monkeypatch):
    """unroll=0 picks 1 on a CPU and, elsewhere, the env's own unroll (1 where it declares none:
    Curling and the point env; 4 for HardMaze). Emitters run one at a time on every backend (the
    thesis' schedule). Explicit values are kept."""
    maze, curling = envs.make_env("hardmaze"), envs.make_env("curling")
    unrolls = lambda: [qdjax.make(a, e, budget=2000).config.unroll for a, e in [("ns", maze), ("stax", curling)]]
    cpu = qdjax.make("serene", point, budget=2000, **SMALL).config
    assert (cpu.unroll, cpu.exploitation.parallel) == (1, 1) and unrolls() == [1, 1]
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    gpu = qdjax.make("serene", point, budget=2000, **SMALL).config
    assert (gpu.unroll, gpu.exploitation.parallel) == (1, 1)
    assert unrolls() == [4, 1]
    assert qdjax.make("serene", maze, budget=2000, **SMALL).config.unroll == 4
    kept = qdjax.make("serene", point, budget=2000, unroll=2, **with_(SMALL, exploitation={"parallel": 3})).config
    assert (kept.unroll, kept.exploitation.parallel) == (2, 3)


def test_parallel_bootstraps_never_take_more_than_the_serial_rule():
    """With E = 16 the first bootstrap batch of a chunk of 1000 takes as many candidates as the
    one-at-a-time rule would (while more than 333 is left: 11 x 66), not min(16, 1000 // 66) = 15,
    and leaves the rest of the chunk to the emitters."""
    algo = qdjax.make("serene", envs.make_env("point2d"), 20000, exploitation={"parallel": 16})
    x = algo.exploitation
    serial = [int(x._serial_bootstraps(algo, jnp.int32(left))) for left in (1000, 400, 334, 333, 65)]
    assert serial == [11, 2, 1, 0, 0]
    assert sum(1 for j in range(16) if 1000 - j * 66 > 1000 / 3 and 1000 - j * 66 >= 66) == 11  # the rule itself
