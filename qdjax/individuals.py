"""Evaluated genomes: the `Individuals` every part of a search stores, and batch helpers.

`Individuals` is a batch (leading axes, usually one) of genomes with their descriptor in the
search's behaviour space, the task's ground-truth final point, reward and reward area (and, for
learned descriptors, the render states of their frames and their surprise). Archives, emitter
populations and candidates all hold `Individuals`, so re-describing everything stored after an
autoencoder's training is one function mapped over them (`Search.map_individuals`).
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class Individuals:
    genome: jax.Array  # (n, genome_size)
    descriptor: jax.Array  # (n, d) in the search's descriptor space
    point: jax.Array  # (n, D) ground-truth descriptor of the final state
    reward: jax.Array  # (n,)
    area: jax.Array  # (n,) reward area, -1 for none
    render_states: jax.Array | None = None  # (n, K, R) frames to re-encode (learned descriptors)
    surprise: jax.Array | None = None  # (n,) reconstruction error (learned descriptors)


def take(batch, idx):
    """Rows `idx` of every leaf of a batch pytree."""
    return jax.tree.map(lambda x: x[idx], batch)


def concat(*batches):
    """The batches one after the other along the leading axis."""
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *batches)


def flatten(batch, lead: int):
    """The first `lead` axes of every leaf merged into one."""
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[lead:]), batch)


def zeros_like_batch(example, n: int):
    """A batch of n zero entries shaped like one unbatched `example` entry."""
    return jax.tree.map(lambda x: jnp.zeros((n,) + jnp.shape(x), jnp.asarray(x).dtype), example)
