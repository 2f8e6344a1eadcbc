"""The ICRA TAXONS loop (selection=replace_worst, archive=best with once=True) against a numpy
replay of the ICRA code's rule (GPaolo/taxons core/utils/optimizer.py and core/rnd_qd.py at
8d00ac5d), written from that code and not from ours: every agent is evaluated each generation;
its novelty is the mean distance to its k nearest among the other agents and the archive; the
Q best (pandas' sort, descending) are archived unless their *name* is already there, then copies
of them (new names) replace the Q worst (`iloc[-Q:]` of the same sort, paired in order); every
agent is then mutated (new name) with probability agent_prob. Generation 0 is the random initial
population. The mutated genomes are read from the search (its random numbers are its own); all
the rest is recomputed here.
"""
from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qdjax
from qdjax import archive as archive_lib
from qdjax.individuals import Individuals
from qdjax.selection import replace_worst
from qdjax.task import Outcome

M, K, Q = 12, 3, 2


@dataclasses.dataclass(frozen=True)
class Toy:
    """Descriptor = the first two genes: novelty is computable by hand."""

    genome_size: int = 4
    descriptor_low: tuple = (-10.0, -10.0)
    descriptor_high: tuple = (10.0, 10.0)
    n_areas: int = 0

    def evaluate(self, genomes, key):
        n = genomes.shape[0]
        return Outcome(descriptor=genomes[:, :2], reward=jnp.zeros((n,)), area=jnp.full((n,), -1, jnp.int32))


def novelty(desc, archive, k):
    out = []
    for i in range(len(desc)):
        ref = np.concatenate([np.delete(desc, i, axis=0), archive]) if len(archive) else np.delete(desc, i, axis=0)
        d = np.sqrt(((ref - desc[i]) ** 2).sum(-1))
        out.append(np.sort(d)[:k].mean())
    return np.array(out)


class CodeReplay:
    """The ICRA optimizer's NoveltyOptimizer.step, with its agent names."""

    def __init__(self):
        self.archive_genomes, self.archive_names, self.next_name = [], set(), 0

    def new_name(self):
        self.next_name += 1
        return self.next_name - 1

    def step(self, genomes, names):
        """One generation on evaluated agents (genomes, names): returns the population after the
        replacement, its names, and the genomes archived."""
        desc = genomes[:, :2]
        arch = np.array([g[:2] for g in self.archive_genomes]).reshape(-1, 2)
        nov = novelty(desc, arch, K)
        order = np.argsort(-nov, kind="stable")  # pandas sort_values, ties in index order
        best, dead = order[:Q], order[-Q:]
        added = []
        for i in best:
            if names[i] not in self.archive_names:
                self.archive_names.add(names[i])
                self.archive_genomes.append(genomes[i].copy())
                added.append(genomes[i].copy())
        pop, new_names = genomes.copy(), list(names)
        for i, j in zip(dead, best):  # copy(i) without data: a new name
            pop[i] = genomes[j]
            new_names[i] = self.new_name()
        return pop, new_names, added


@pytest.fixture(scope="module")
def run():
    algo = qdjax.make("ns_icra", Toy(), M + 12 * M, generation={"population": M, "k": K},
                      selection={"copies": Q}, archive={"per_generation": Q}, variation={"agent_prob": 0.5})
    key = jax.random.key(3)
    initial = np.asarray(algo._request_init(algo.start(key)).genomes)
    s = jax.jit(algo.init)(key)
    step = jax.jit(algo.step)
    states = [s]
    for _ in range(12):
        s, _ = step(s)
        states.append(s)
    return algo, initial, states


def archived(s):
    c = int(s.archive.count)
    return np.asarray(s.archive.data.genome)[:c]


def test_generation_zero_is_the_initial_population_selected(run):
    _, initial, states = run
    code = CodeReplay()
    names = [code.new_name() for _ in range(M)]
    pop, _, added = code.step(initial, names)
    s0 = states[0]
    assert int(s0.progress.evaluations) == M  # the initial population is the only evaluation
    np.testing.assert_array_equal(archived(s0), np.array(added))
    np.testing.assert_array_equal(np.asarray(s0.population.genome), pop)
    assert int(s0.generation) == 1


def test_generations_replay_the_code(run):
    """Twelve generations: archive and population equal the code's, including the agents whose
    names were already archived (unmutated since) and were skipped."""
    _, initial, states = run
    code = CodeReplay()
    names = [code.new_name() for _ in range(M)]
    pop, names, _ = code.step(initial, names)
    skipped = 0
    for prev, s in itertools.pairwise(states):
        offspring = np.asarray(s.offspring.genome)
        parents = np.asarray(prev.population.genome)
        np.testing.assert_array_equal(parents, pop)
        unmutated = np.all(offspring == parents, axis=1)
        names = [n if same else code.new_name() for n, same in zip(names, unmutated)]
        pop, names, added = code.step(offspring, names)
        skipped += Q - len(added)
        assert int(s.progress.evaluations) - int(prev.progress.evaluations) == M
        np.testing.assert_array_equal(np.asarray(s.population.genome), pop)
        np.testing.assert_array_equal(archived(s), np.array(code.archive_genomes))
    assert skipped > 0  # the name rule was exercised
    unchanged = np.mean([np.mean(np.all(np.asarray(b.offspring.genome) == np.asarray(a.population.genome), 1))
                         for a, b in itertools.pairwise(states)])
    # agent_prob 0.5, and a mutated agent of 4 genes drawn with p = 0.2 may keep them all.
    assert abs(unchanged - (0.5 + 0.5 * 0.8 ** 4)) < 0.12


def test_replace_worst_pairs_as_the_code():
    crit = jnp.array([0.3, 0.9, 0.1, 0.5, 0.7, 0.2])
    # Descending: 1 (0.9), 4 (0.7), 3, 0, 5, 2. Best [1, 4]; iloc[-2:] = [5, 2]: 5 <- 1, 2 <- 4.
    np.testing.assert_array_equal(replace_worst(crit, jnp.ones(6, bool), 2), [0, 1, 4, 3, 4, 1])
    # Invalid slots are neither best nor worst and keep their agent.
    valid = jnp.array([True, False, True, True, True, True])
    np.testing.assert_array_equal(replace_worst(crit, valid, 1), [0, 1, 4, 3, 4, 5])


def test_once_skips_unchanged_agents_only():
    policy = archive_lib.Best(per_generation=2, once=True)
    example = Individuals(genome=jnp.zeros(2), descriptor=jnp.zeros(2), point=jnp.zeros(2), reward=jnp.float32(0),
                          area=jnp.int32(-1))
    state = policy.init(example, 10, None, slots=3)

    def batch(genomes):
        g = jnp.asarray(genomes, jnp.float32)
        return Individuals(genome=g, descriptor=g, point=g, reward=jnp.zeros(3), area=jnp.full(3, -1, jnp.int32))

    valid = jnp.ones(3, bool)
    state = policy.update(None, None, state, batch([[0, 0], [1, 1], [2, 2]]), valid, jnp.array([3.0, 2.0, 1.0]))
    assert int(state.count) == 2
    # Slot 0 unchanged (the same agent: skipped), slot 1 changed (archived), slot 2 never was.
    state = policy.update(None, None, state, batch([[0, 0], [1, 5], [2, 2]]), valid, jnp.array([3.0, 2.0, 1.0]))
    np.testing.assert_array_equal(np.asarray(state.data.genome)[:int(state.count)], [[0, 0], [1, 1], [1, 5]])
    # The agent once in slot 0 moves nowhere; a copy of it in slot 2 is a new agent: archived.
    state = policy.update(None, None, state, batch([[0, 0], [3, 3], [0, 0]]), valid, jnp.array([3.0, 1.0, 2.0]))
    np.testing.assert_array_equal(np.asarray(state.data.genome)[:int(state.count)], [[0, 0], [1, 1], [1, 5], [0, 0]])


def test_checks_name_the_rule():
    with pytest.raises(ValueError, match="offspring_per_parent"):
        qdjax.make("ns_icra", Toy(), 1000, generation={"offspring_per_parent": 2})
    with pytest.raises(ValueError, match="archive.once"):
        qdjax.make("ns", Toy(), 1000, archive={"kind": "best", "once": True})


def test_replace_worst_breaks_ties_in_index_order():
    crit = jnp.array([0.5, 0.1, 0.9, 0.1])
    # Stable descending: 2, 0, 1, 3 -> best [2], iloc[-1:] = [3].
    np.testing.assert_array_equal(replace_worst(crit, jnp.ones(4, bool), 1), [0, 1, 2, 2])


def test_ask_tell_equals_step():
    """The initial population's selection also runs when a simulator outside JAX tells it."""
    algo = qdjax.make("ns_icra", Toy(), 5 * M, generation={"population": M, "k": K},
                      selection={"copies": Q}, archive={"per_generation": Q})
    key = jax.random.key(1)
    s, step = jax.jit(algo.init)(key), jax.jit(algo.step)
    for _ in range(algo.n_steps):
        s, _ = step(s)
    t = algo.start(key)
    while not algo.done(t):
        genomes, t = algo.ask(t)
        g = np.asarray(genomes)
        t, _ = algo.tell(t, Outcome(descriptor=g[:, :2], reward=np.zeros(len(g)), area=np.full(len(g), -1)))
    assert int(t.archive.count) == int(s.archive.count) == Q * 5
    # (equal up to float rounding: one compiled step against ask and tell compiled apart)
    np.testing.assert_allclose(np.asarray(t.archive.data.genome), np.asarray(s.archive.data.genome), atol=1e-6)
    np.testing.assert_allclose(np.asarray(t.population.genome), np.asarray(s.population.genome), atol=1e-6)
