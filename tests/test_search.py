"""The one search: a user's own task, ask/tell equal to step over whole runs, compositions
that the parts refuse, and the metrics schema."""
from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import qdjax
from qdjax import Outcome
from qdjax.run import run_search

SMALL = dict(generation={"population": 20}, variation={"sigma": 0.3})
SERENE_SMALL = dict(generation={"population": 20}, variation={"sigma": 0.3}, scheduler={"chunk_size": 120},
                    exploitation={"max_emitters": 16, "max_candidates": 32})


@dataclasses.dataclass(frozen=True)
class Rosenbrock:
    """A user task in pure jnp: the descriptor is where a genome's first two genes point, the
    reward is paid near (0.5, 0.5)."""

    genome_size: int = 4
    descriptor_low: tuple = (-1.0, -1.0)
    descriptor_high: tuple = (1.0, 1.0)
    n_areas: int = 1

    def evaluate(self, genomes, key):
        point = jnp.tanh(genomes[:, :2] + 0.1 * genomes[:, 2:])
        d = jnp.linalg.norm(point - 0.5, axis=-1)
        inside = d < 0.2
        return Outcome(descriptor=point, reward=jnp.where(inside, (0.2 - d) / 0.2, 0.0),
                       area=jnp.where(inside, 0, -1).astype(jnp.int32))


def test_ns_and_serene_run_on_a_task_defined_here():
    """The same algorithms and budgets as the ask/tell test below, so the compiled init and step
    are shared with it (the tests' persistent compilation cache)."""
    task = Rosenbrock()
    ns = qdjax.make("ns", task, 420, **SMALL)
    serene = qdjax.make("serene", task, 2500, **SERENE_SMALL)
    _, mn = step_run(ns, jax.random.key(3))
    _, ms = step_run(serene, jax.random.key(3))
    assert int(mn.evaluations) == 420 and float(mn.coverage) > 5.0
    assert int(ms.evaluations) == 2500
    assert float(ms.max_reward[0]) > 0.9  # the emitters climb to the centre
    assert int(ms.emitters_created) > 0


def simulate(genomes: np.ndarray) -> Outcome:
    """The same task as an external simulator: numpy only, no JAX."""
    g = np.asarray(genomes, np.float64)
    point = np.tanh(g[:, :2] + 0.1 * g[:, 2:])
    d = np.linalg.norm(point - 0.5, axis=-1)
    inside = d < 0.2
    return Outcome(descriptor=point, reward=np.where(inside, (0.2 - d) / 0.2, 0.0), area=np.where(inside, 0, -1))


def ask_tell_run(algo, key):
    s = algo.start(key)
    batches = 0
    while not algo.done(s):
        genomes, s = algo.ask(s)
        s, metrics = algo.tell(s, simulate(np.asarray(genomes)))
        batches += 1
    return s, metrics, batches


def step_run(algo, key):
    init, step = jax.jit(algo.init), jax.jit(algo.step)
    s = init(key)
    for _ in range(algo.n_steps):
        s, m = step(s)
    return s, m


def assert_same_search(a, b, algo):
    for name, archive in algo.archives(a).items():
        other = algo.archives(b)[name]
        n = int(archive.count)
        assert n == int(other.count), name
        np.testing.assert_allclose(np.asarray(archive.data.genome)[:n], np.asarray(other.data.genome)[:n], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(a.progress.coverage_grid), np.asarray(b.progress.coverage_grid))
    assert int(a.progress.evaluations) == int(b.progress.evaluations) == algo.budget
    np.testing.assert_allclose(np.asarray(a.population.genome), np.asarray(b.population.genome), atol=1e-5)


@pytest.mark.parametrize("name,budget,settings", [
    ("ns", 420, SMALL), ("serene", 2500, SERENE_SMALL),
    pytest.param("serene", 2500, {**SERENE_SMALL, "scheduler": {"kind": "ucb", "chunk_size": 120}},
                 marks=pytest.mark.slow)], ids=["ns", "serene", "ucb"])
def test_ask_tell_equals_step_over_a_whole_run(name, budget, settings):
    """A simulator outside JAX driving ask/tell gets exactly the run `step` computes with the
    task's own jnp evaluate (emitter batches included)."""
    algo = qdjax.make(name, Rosenbrock(), budget, **settings)
    key = jax.random.key(3)
    stepped, m_step = step_run(algo, key)
    told, m_tell, batches = ask_tell_run(algo, key)
    assert_same_search(stepped, told, algo)
    # Every archived field: genomes bitwise, outcomes to float32 rounding (numpy vs jnp arithmetic).
    chex.assert_trees_all_equal(stepped.archive.data.genome, told.archive.data.genome)
    chex.assert_trees_all_close(stepped.archive, told.archive, rtol=1e-6, atol=1e-6)
    assert float(m_step.coverage) == float(m_tell.coverage)
    if name == "serene":
        assert int(m_tell.emitters_created) > 0 and batches > budget // 200  # emitter batches were asked
        np.testing.assert_array_equal(np.asarray(stepped.exploitation.reward_archive.data.genome),
                                      np.asarray(told.exploitation.reward_archive.data.genome))


def test_tell_validates_the_outcome():
    algo = qdjax.make("ns", Rosenbrock(), 420, **SMALL)
    genomes, s = algo.ask(algo.start(jax.random.key(0)))
    assert genomes.shape == (20, 4)
    good = simulate(np.asarray(genomes))
    with pytest.raises(ValueError, match=r"outcome.descriptor has shape \(19, 2\), expected \(20, 2\)"):
        algo.tell(s, dataclasses.replace(good, descriptor=good.descriptor[:19]))
    with pytest.raises(ValueError, match="outcome.area must lie in -1 .. 0"):
        algo.tell(s, dataclasses.replace(good, area=np.full(20, 3)))
    with pytest.raises(ValueError, match="NaN"):
        algo.tell(s, dataclasses.replace(good, reward=np.full(20, np.nan)))
    s, _ = algo.tell(s, good)
    with pytest.raises(ValueError, match=r"expected \(40, 2\) \(one row per asked genome\)"):
        algo.tell(s, good)  # the state from tell waits for the first generation's 40 offspring


def test_compositions_the_parts_refuse():
    point = envs.make_env("point2d")
    with pytest.raises(ValueError, match="selects on surprise, which needs descriptor=learned"):
        qdjax.make("ns", point, 1000, selection="surprise")
    with pytest.raises(ValueError, match="needs a scheduler with exploitation chunks"):
        qdjax.make("ns", point, 1000, exploitation="elitist")
    with pytest.raises(ValueError, match="unknown setting 'descriptor.epochs': descriptor is 'ground_truth'"):
        qdjax.make("ns", point, 1000, descriptor={"epochs": 5})
    with pytest.raises(ValueError, match="did you mean generation.k"):
        qdjax.make("ns", point, 1000, k=10)
    with pytest.raises(ValueError, match="scheduler='bandit' is invalid: must be one of"):
        qdjax.make("serene", point, 1000, scheduler="bandit")
    with pytest.raises(ValueError, match="descriptor.data=.*'reward_archive' needs an exploitation"):
        qdjax.make("taxons", point, 1000, descriptor={"data": ("archive", "reward_archive")})


def test_a_new_variant_is_a_new_composition():
    """SERENE with NSGA-II on (novelty, reward) exploration and a UCB scheduler: no new code."""
    point = envs.make_env("point2d")
    settings = {**SERENE_SMALL, "scheduler": {"kind": "ucb", "chunk_size": 120}}
    algo = qdjax.make("serene", point, 2000, **settings, selection="nsga2")
    _, h, _ = run_search(algo, [0])
    assert h.final("evaluations").tolist() == [2000]


def test_metrics_are_assembled_from_the_parts():
    point = envs.make_env("point2d")
    ns, serene = qdjax.make("ns", point, 1000), qdjax.make("serene", point, 2000)
    names = lambda a: [f.name for f in a.fields]
    assert "exploit_assigned" not in names(ns) and "exploit_assigned" in names(serene)
    assert {"mean_novelty", "archive_size", "coverage"} <= set(names(ns))
    m = jax.jit(serene.metrics)(jax.jit(serene.init)(jax.random.key(0)))
    assert list(m) == names(serene)
    assert [f.name for f in serene.fields if f.per_area] == ["max_reward", "rewarded", "max_reward_archived",
                                                             "exploit_assigned"]
    assert [f.name for f in serene.fields if f.drop] == ["archive_dropped", "reward_archive_dropped",
                                                         "candidates_dropped", "emitters_evicted"]
    with pytest.raises(AttributeError, match="these metrics have no 'ae_loss'"):
        _ = m.ae_loss


def test_a_reset_step_environment_as_a_task():
    """A brax/MJX-style env (pure reset/step over a state with obs and done) through
    `ResetStepTask`: NS runs on it, episodes are deterministic and stop at `done`."""
    import flax.struct

    from envs.controllers import MLPController
    from qdjax.task import ResetStepTask

    @flax.struct.dataclass
    class State:
        pos: jax.Array
        obs: jax.Array
        done: jax.Array

    def reset(key):
        pos = 0.01 * jax.random.normal(key, (2,))
        return State(pos=pos, obs=pos, done=jnp.bool_(False))

    def step(state, action):
        pos = jnp.clip(state.pos + 0.1 * action, -1.0, 1.0)
        return State(pos=pos, obs=pos, done=jnp.linalg.norm(pos) > 0.9)

    task = ResetStepTask(reset=reset, step=step, policy=MLPController((2, 4, 2)), descriptor=lambda s: s.pos,
                         descriptor_low=(-1.0, -1.0), descriptor_high=(1.0, 1.0), episode_length=30)
    genomes = jax.random.normal(jax.random.key(0), (64, task.genome_size))
    a, b = jax.jit(task.evaluate)(genomes), jax.jit(task.evaluate)(genomes, jax.random.key(5))
    np.testing.assert_array_equal(np.asarray(a.descriptor), np.asarray(b.descriptor))
    assert np.all(np.linalg.norm(np.asarray(a.descriptor), axis=1) <= 0.9 + 0.1 * np.sqrt(2) + 1e-6)
    _, history, _ = run_search(qdjax.make("ns", task, 420, **SMALL), [0])
    assert history.final("evaluations").tolist() == [420] and history.final("coverage")[0] > 1.0
