"""Genomes: flat float32 vectors within bounds, their random initialisation, and the variation
parts that make offspring from parents.

Initial genomes are N(0, 1) clipped to the bounds ([-5, 5] by default). `Gaussian` adds
N(0, sigma^2) noise and clips: on every gene of every genome by default (SERENE/STAX, sigma =
0.05, the authors' value; the SERENE/STAX text says 0.5), or, as in TAXONS, on each gene with
probability `gene_prob` of each genome selected with probability `agent_prob`. `Resample`
ignores the parents and draws fresh random genomes (random search).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from qdjax.config import Part, check_number, setting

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


class Variation(Part):
    """How offspring genomes are made from parent genomes: `self(key, parents, bounds)`."""

    KINDS = {}

    def __call__(self, key, parents, bounds):
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class Gaussian(Variation):
    kind = "gaussian"
    summary = "Gaussian mutation clipped to the genome bounds"
    sigma: float = setting(0.05, "mutation standard deviation (the authors' code; the SERENE/STAX text says 0.5)")
    gene_prob: float = setting(1.0, "probability that a gene is mutated (TAXONS: 0.2)")
    agent_prob: float = setting(1.0, "probability that a genome is mutated at all (TAXONS: 0.9)")

    def validate(self, name: str) -> None:
        check_number(f"{name}.sigma", self.sigma, 0.0, low_open=True)
        for p in ("gene_prob", "agent_prob"):
            check_number(f"{name}.{p}", getattr(self, p), 0.0, 1.0, low_open=True)

    def __call__(self, key, parents, bounds):
        return mutate(key, parents, self.sigma, self.gene_prob, self.agent_prob, bounds)


@dataclasses.dataclass(frozen=True)
class Resample(Variation):
    kind = "resample"
    summary = "fresh N(0, 1) genomes, whatever the parents (random search)"

    def __call__(self, key, parents, bounds):
        return random_genomes(key, parents.shape[0], parents.shape[-1], bounds)
