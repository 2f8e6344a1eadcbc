"""TAXONS' agents (GPaolo/taxons core/evolution/agents.py at a2c7a102, genome.py at 8d00ac5d):
the Maze network and the Billiard DMP against forward passes written from the code, their
genes' initial values, and the mutation's probabilities and clipping measured on large batches.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.controllers import TaxonsDMP, TaxonsMLP
from qdjax import genome

MAZE = TaxonsMLP((5, 5, 2), horizon=100)
DMP = TaxonsDMP(n_joints=2, horizon=300)


def code_neural(genome_, obs, t_normalised):
    """FFNeuralAgent.evaluate: [obs, t] -> zeros once t > action_len, else
    tanh(W2 sigmoid(W1 x + b1) + b2); utils.action_formatting multiplies by 5."""
    w1, b1 = genome_[:25].reshape(5, 5), genome_[25:30]
    w2, b2 = genome_[30:40].reshape(5, 2), genome_[40:42]
    action_len = genome_[42]
    if t_normalised > action_len:
        return np.zeros(2)
    h = 0.5 * (1.0 + np.tanh(0.5 * (obs @ w1 + b1)))  # the logistic sigmoid, without overflow
    return 5.0 * np.tanh(h @ w2 + b2)


def test_maze_network_and_its_action_length():
    rng = np.random.default_rng(0)
    g = rng.normal(size=43).astype(np.float32)
    g[42] = 0.6  # the output stops after 60 of the 100 steps
    params = MAZE.decode(jnp.asarray(g))
    for t in (0, 17, 59, 60, 61, 99):
        obs = rng.uniform(0, 100, size=5).astype(np.float32)
        np.testing.assert_allclose(np.asarray(MAZE(params, jnp.asarray(obs), t)), code_neural(g, obs, t / 100),
                                   rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(MAZE(params, jnp.ones(5), 61)) == 0) and np.any(np.asarray(MAZE(params, jnp.ones(5), 60)))


def code_dmp(genome_, t_normalised):
    """DMPAgent.evaluate with DMPPoly: per joint sum_i w_i cos(t / scale)^i, zeros once
    t / 500 > action_len (t already divided by the horizon in rnd_qd.evaluate_agent)."""
    out = np.zeros(2)
    if t_normalised / 500.0 <= genome_[-1]:
        for j in range(2):
            w, scale = genome_[7 * j:7 * j + 6], genome_[7 * j + 6]
            out[j] = sum(w[i] * np.cos(t_normalised / scale) ** i for i in range(6))
    return out


def test_billiard_dmp_with_scale_and_action_length():
    rng = np.random.default_rng(1)
    g = rng.normal(size=15).astype(np.float32)
    g[6], g[13], g[14] = 0.7, 1.3, 0.9
    params = DMP.decode(jnp.asarray(g))
    for t in (0, 1, 150, 299):
        np.testing.assert_allclose(np.asarray(DMP(params, None, t)), code_dmp(g, t / 300), rtol=1e-5, atol=1e-5)
    g[14] = 0.001  # cut off at t / 300 / 500 > 0.001, i.e. after 150 steps
    params = DMP.decode(jnp.asarray(g))
    assert np.any(np.asarray(DMP(params, None, 150))) and not np.any(np.asarray(DMP(params, None, 151)))


def test_env_settings_select_the_controllers():
    maze = envs.make_env("hardmaze", controller_kind="taxons", episode_length=40)
    assert isinstance(maze.controller, TaxonsMLP) and maze.controller.genome_size == 43 == 5 * 5 + 5 + 5 * 2 + 2 + 1
    assert envs.make_env("hardmaze").controller.genome_size == 63
    billiard = envs.make_env("billiard", controller_kind="taxons")
    assert isinstance(billiard.controller, TaxonsDMP) and billiard.controller.genome_size == 15 == 2 * (6 + 1) + 1
    assert envs.make_env("billiard").controller.genome_size == 12
    with pytest.raises(ValueError, match="controller_kind"):
        envs.make_env("hardmaze", controller_kind="mlp")


def test_maze_robot_stops_after_its_action_length():
    """A 40-step episode with L = 0.5 ends where the robot was after 21 steps (t = 0 .. 20 act)."""
    full = envs.make_env("hardmaze", controller_kind="taxons", episode_length=40)
    short = envs.make_env("hardmaze", controller_kind="taxons", episode_length=21)
    g = np.random.default_rng(2).normal(size=(4, 43)).astype(np.float32)
    g[:, 42] = 0.5
    g[:, 40:42] = 3.0  # drive forward
    a = envs.evaluate(full, jnp.asarray(g)).descriptor
    # The short env's horizon is 21: t / 21 <= 0.5 stops earlier, so drive it with L = 1.
    g_short = g.copy()
    g_short[:, 42] = 1.0
    b = envs.evaluate(short, jnp.asarray(g_short)).descriptor
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)


def test_initial_genes():
    genes = MAZE.genes
    g = np.asarray(genome.initial_genomes(jax.random.key(0), 20000, genes))
    weights_and_biases = g[:, :42]
    assert abs(weights_and_biases.std() - 1.0) < 0.01 and abs(weights_and_biases.mean()) < 0.01
    assert 0.5 <= g[:, 42].min() and g[:, 42].max() < 1.0 and abs(g[:, 42].mean() - 0.75) < 0.01
    d = np.asarray(genome.initial_genomes(jax.random.key(1), 1000, DMP.genes))
    assert np.all(d[:, [6, 13]] == 1.0)  # DMPPoly.scale = 1
    assert 0.5 <= d[:, 14].min() and d[:, 14].max() < 1.0
    assert abs(d[:, :6].std() - 1.0) < 0.05


@pytest.fixture(scope="module")
def maze_mutation():
    n = 20000
    parents = np.asarray(genome.initial_genomes(jax.random.key(2), n, MAZE.genes)).copy()
    parents[:, 0] = 7.0  # a weight beyond the bounds (N(0, 1) is never clipped at birth)
    parents[:, 25] = 7.0  # a bias beyond them
    var = genome.Gaussian(sigma=0.05, gene_prob=0.2, agent_prob=0.9, genes="controller").bind(_Task(MAZE))
    children = np.asarray(jax.jit(lambda k, p: var(k, p, (-5.0, 5.0)))(jax.random.key(3), jnp.asarray(parents)))
    return parents, children


class _Task:
    def __init__(self, controller):
        self.policy, self.genome_size = controller, controller.genome_size


def test_maze_mutation_probabilities(maze_mutation):
    parents, children = maze_mutation
    mutated = np.any(children != parents, axis=1)
    assert abs(mutated.mean() - 0.9) < 0.01  # each agent with p = 0.9
    changed = children[mutated] != parents[mutated]
    weights = np.r_[1:25, 30:40]  # (gene 0 is clipped, so it always changes in a mutated agent)
    biases = np.r_[26:30, 40:42]
    assert abs(changed[:, weights].mean() - 0.2) < 0.01  # each weight with p = 0.2
    assert abs(changed[:, biases].mean() - 0.2) < 0.01  # each bias with p = 0.2
    assert changed[:, 42].all()  # the action length whenever the agent is mutated
    delta = (children - parents)[mutated][:, weights][changed[:, weights]]
    assert abs(delta.std() - 0.05) < 0.002


def test_maze_mutation_clips_weights_not_biases(maze_mutation):
    parents, children = maze_mutation
    mutated = np.any(children[:, 1:] != parents[:, 1:], axis=1)
    assert np.all(children[mutated, 0] == 5.0)  # every weight of a mutated agent is clipped
    assert np.all(children[~mutated, 0] == 7.0)  # an unmutated agent is left alone
    assert np.all(np.abs(children[:, 25] - 7.0) < 0.5) and np.any(children[:, 25] > 7.0)  # biases unclipped
    assert children[:, 42].min() >= 0.5 and children[:, 42].max() <= 1.0  # clip(L + noise, 0.5, 1)


def test_dmp_mutation_moves_every_parameter_unclipped():
    n = 20000
    parents = np.asarray(genome.initial_genomes(jax.random.key(4), n, DMP.genes)).copy()
    parents[:, 0] = 9.0
    parents[:, 14] = 0.999
    var = genome.Gaussian(sigma=0.05, gene_prob=0.2, agent_prob=0.9, genes="controller").bind(_Task(DMP))
    children = np.asarray(var(jax.random.key(5), jnp.asarray(parents), (-5.0, 5.0)))
    mutated = np.any(children != parents, axis=1)
    assert abs(mutated.mean() - 0.9) < 0.01
    assert np.all(children[mutated] != parents[mutated])  # every coefficient, scale and L
    assert np.any(children[:, 0] > 9.0)  # coefficients unclipped
    assert children[:, 14].max() <= 1.0 and np.any(children[:, 14] == 1.0)  # L clipped to [0, 1]
    assert abs((children - parents)[mutated][:, [6, 13]].std() - 0.05) < 0.003  # the scales move


def test_uniform_genes_are_the_old_mutation():
    """genes=controller on a controller without genes, and genes=uniform, are `genome.mutate`."""
    parents = jnp.asarray(np.random.default_rng(0).normal(size=(64, 7)), jnp.float32)
    key = jax.random.key(6)
    want = genome.mutate(key, parents, 0.05, 0.2, 0.9, (-5.0, 5.0))
    for genes in ("uniform", "controller"):
        var = genome.Gaussian(0.05, 0.2, 0.9, genes=genes).bind(envs.make_env("point2d"))
        np.testing.assert_array_equal(np.asarray(var(key, parents, (-5.0, 5.0))), np.asarray(want))
