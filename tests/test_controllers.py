"""The MLP controller against a numpy forward pass written from the thesis' genome layout."""
import jax
import numpy as np

from envs.controllers import MLPController


def numpy_forward(sizes, genome, obs):
    """Layer by layer: weights (inputs x outputs, row-major), then one scalar bias; 2*sigmoid-1."""
    x, i = np.asarray(obs, np.float64), 0
    for a, b in zip(sizes[:-1], sizes[1:]):
        w = np.asarray(genome[i : i + a * b], np.float64).reshape(a, b)
        bias = float(genome[i + a * b])
        i += a * b + 1
        x = 2.0 / (1.0 + np.exp(-(x @ w + bias))) - 1.0
    assert i == len(genome)
    return x


def test_mlp_matches_numpy_for_single_and_batched_genomes():
    rng = np.random.default_rng(0)
    for sizes in [(5, 5, 2), (6, 5, 5, 5, 2), (3, 1), (1, 4, 3)]:
        ctrl = MLPController(sizes)
        genomes = rng.uniform(-5, 5, (7, ctrl.genome_size)).astype(np.float32)
        obs = rng.uniform(-2, 2, (7, sizes[0])).astype(np.float32)
        ref = np.stack([numpy_forward(sizes, g, o) for g, o in zip(genomes, obs)])
        one = np.asarray(ctrl(ctrl.decode(genomes[0]), obs[0]))
        batched = np.asarray(jax.vmap(lambda g, o: ctrl(ctrl.decode(g), o))(genomes, obs))
        np.testing.assert_allclose(one, ref[0], atol=2e-6)
        np.testing.assert_allclose(batched, ref, atol=2e-6)


def test_mlp_genome_size_counts_one_bias_per_layer():
    assert MLPController((5, 5, 2)).genome_size == 5 * 5 + 1 + 5 * 2 + 1
    assert MLPController((6, 5, 5, 5, 2)).genome_size == 94
