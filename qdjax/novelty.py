"""Novelty: mean Euclidean distance to the k nearest neighbours in a masked reference set.

As in the authors' implementation, the queries are usually members of the reference set; the
nearest reference (the query itself, or a twin with the same descriptor) is then skipped, so
novelty is the mean of the 2nd ... (k+1)-th smallest distances. Padding entries of the reference
set (mask False) are never neighbours. With fewer valid neighbours than k, the mean is over those
that exist, as numpy's slicing does in the original.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def ordered_sum(x):
    """The sum over the last axis, added left to right: XLA:CPU's reduction of a short minor axis
    adds in an order that depends on the batch shape, so a seed's result would depend on how many
    seeds share its device; elementwise adds do not."""
    if x.shape[-1] > 64:  # (long axes: the reduction, whose order no test depends on)
        return x.sum(-1)
    total = x[..., 0]
    for i in range(1, x.shape[-1]):
        total = total + x[..., i]
    return total


def pairwise_distances(a, b):
    """Euclidean distances (Q, R) between rows of a (Q, D) and b (R, D)."""
    if a.shape[-1] <= 16:
        # Direct differences: exact, and cheap for low-dimensional descriptors.
        return jnp.sqrt(ordered_sum(jnp.square(a[:, None, :] - b[None, :, :])))
    # |a|^2 + |b|^2 - 2 a.b avoids a (Q, R, D) temporary; full float32 precision for the dot
    # (GPUs would otherwise use TF32, whose error exceeds small distances).
    ab = jnp.dot(a, b.T, precision=jax.lax.Precision.HIGHEST)
    sq = (a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * ab
    return jnp.sqrt(jnp.maximum(sq, 0.0))


def knn_novelty(queries, reference, reference_mask, k: int, queries_in_reference: bool = True):
    """Novelty (Q,) of each query against the valid rows of `reference`."""
    d = pairwise_distances(queries, reference)
    d = jnp.where(reference_mask[None, :], d, jnp.inf)
    skip = 1 if queries_in_reference else 0
    n = min(k + skip, reference.shape[0])
    nearest = -jax.lax.top_k(-d, n)[0]  # ascending
    # Skip the first column with a mask, not a slice: on XLA:CPU slicing the top_k output made
    # it fall back to a full sort (12x slower at 300 x 12,800).
    valid = jnp.isfinite(nearest) & (jnp.arange(n) >= skip)[None, :]
    total = ordered_sum(jnp.where(valid, nearest, 0.0))
    return total / jnp.maximum(valid.sum(-1), 1)
