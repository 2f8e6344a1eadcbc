"""Descriptor spaces: how a rollout becomes the behaviour descriptor novelty is measured in.

ground_truth  the environment's hand-designed descriptor of the final state (NS)
multi_point   the ground-truth descriptor at K = n_points times, concatenated (NS_multi)
genome        the genome itself (PNS)
random        a fresh uniform [0, 1)^random_dim vector per evaluation, drawn once (RNS)
learned       autoencoder codes of rendered frames (TAXONS, STAX), see `qdjax.learned`
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

DESCRIPTOR_SPACES = ("ground_truth", "multi_point", "genome", "random", "learned")


def descriptor_size(space: str, env, n_points: int, random_dim: int) -> int:
    gt = len(env.descriptor_low)
    return {
        "ground_truth": gt,
        "multi_point": gt * n_points,
        "genome": env.controller.genome_size,
        "random": random_dim,
    }[space]


def n_samples(space: str, n_points: int) -> int:
    """Samples along the trajectory the rollout must record for this space."""
    return n_points if space == "multi_point" else 1


def describe(space: str, key, rollout, genomes, random_dim: int):
    """Descriptors (B, d) of a batch of evaluated genomes."""
    if space == "ground_truth":
        return rollout.descriptor
    if space == "multi_point":
        return rollout.points.reshape(rollout.points.shape[0], -1)
    if space == "genome":
        return genomes
    if space == "random":
        return jax.random.uniform(key, (genomes.shape[0], random_dim), jnp.float32)
    raise ValueError(f"descriptor space {space!r}; valid: {', '.join(DESCRIPTOR_SPACES)}")
