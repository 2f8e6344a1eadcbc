"""Genomes: flat float32 vectors bounded to [-5, 5], their random initialisation and mutation.

Initial genomes are N(0, 1) clipped to the bounds. Mutation adds N(0, sigma^2) noise and clips:
on every gene of every genome by default (SERENE/STAX, sigma = 0.05), or, as in TAXONS, on each
gene with probability `gene_prob` of each genome selected with probability `agent_prob`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

DEFAULT_BOUNDS = (-5.0, 5.0)


def random_genomes(key, n: int, size: int, bounds=DEFAULT_BOUNDS):
    """(n, size) genomes drawn from N(0, 1), clipped to the bounds."""
    return jnp.clip(jax.random.normal(key, (n, size), jnp.float32), bounds[0], bounds[1])


def mutate(key, genomes, sigma: float, gene_prob: float = 1.0, agent_prob: float = 1.0, bounds=DEFAULT_BOUNDS):
    """Gaussian mutation of a batch (n, size), clipped to the bounds."""
    k_noise, k_gene, k_agent = jax.random.split(key, 3)
    noise = sigma * jax.random.normal(k_noise, genomes.shape, genomes.dtype)
    if gene_prob < 1.0:
        noise = jnp.where(jax.random.uniform(k_gene, genomes.shape) < gene_prob, noise, 0.0)
    if agent_prob < 1.0:
        chosen = jax.random.uniform(k_agent, genomes.shape[:1]) < agent_prob
        noise = jnp.where(chosen[:, None], noise, 0.0)
    return jnp.clip(genomes + noise, bounds[0], bounds[1])
