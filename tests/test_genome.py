import jax
import jax.numpy as jnp
import numpy as np

from qdjax import genome


def test_random_genomes_are_clipped_standard_normal():
    g = np.asarray(genome.random_genomes(jax.random.key(0), 4000, 63, (-1.0, 1.0)))
    assert g.shape == (4000, 63) and g.dtype == np.float32
    assert g.min() >= -1.0 and g.max() <= 1.0
    # N(0,1) clipped at +-1: P(|x| = 1) = 2 * (1 - Phi(1)) = 0.3173
    assert abs(np.mean(np.abs(g) == 1.0) - 0.3173) < 0.01


def test_mutation_respects_bounds_and_sigma():
    g = jnp.full((2000, 63), 4.99, jnp.float32)
    m = np.asarray(genome.mutate(jax.random.key(1), g, sigma=0.5))
    assert m.min() >= -5.0 and m.max() <= 5.0
    assert np.mean(m == 5.0) > 0.4  # about half the noise pushes past the bound and is clipped
    free = np.asarray(genome.mutate(jax.random.key(2), jnp.zeros((2000, 63)), sigma=0.05))
    assert abs(free.std() - 0.05) < 0.002 and np.all(free != 0.0)


def test_taxons_mutation_probabilities():
    g = jnp.zeros((4000, 50))
    m = np.asarray(genome.mutate(jax.random.key(3), g, sigma=0.05, gene_prob=0.2, agent_prob=0.9))
    changed_agents = np.any(m != 0, axis=1)
    assert abs(changed_agents.mean() - 0.9) < 0.02
    assert abs((m[changed_agents] != 0).mean() - 0.2) < 0.01
