"""Multi-objective selection: non-dominated sorting, crowding distance and NSGA-II survival.

All objectives are maximised. Everything works on padded arrays with a mask: masked-out entries
neither dominate nor are dominated, get the worst rank and are selected last. Truncation on one
score lives in `qdjax.population.top_indices`.

The crowding distance is Deb et al.'s (2002): within each front, per objective, the normalised
gap between a point's two neighbours (the front's extreme points get +inf). The authors' code
used a variant that mixes sorted and unsorted indices and normalises by the whole population's
range; it is not reproduced.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def dominance(objectives, mask):
    """(N, N) matrix: [i, j] is True when i dominates j (>= on all objectives, > on one)."""
    a, b = objectives[:, None, :], objectives[None, :, :]
    dom = jnp.all(a >= b, axis=-1) & jnp.any(a > b, axis=-1)
    return dom & mask[:, None] & mask[None, :]


def pareto_ranks(objectives, mask):
    """Front index of every point (0 = non-dominated); masked-out points get N."""
    n = objectives.shape[0]
    dom = dominance(objectives, mask)

    def body(carry):
        ranks, remaining, r = carry
        dominated = jnp.any(dom & remaining[:, None], axis=0)
        front = remaining & ~dominated
        return jnp.where(front, r, ranks), remaining & ~front, r + 1

    ranks, _, _ = jax.lax.while_loop(lambda c: jnp.any(c[1]), body,
                                     (jnp.full((n,), n, jnp.int32), mask, jnp.int32(0)))
    return ranks


def crowding_distance(objectives, ranks, mask):
    """Crowding distance (N,) of every point within its front; masked-out points get 0."""
    n, k = objectives.shape
    distance = jnp.zeros((n,), jnp.float32)
    for d in range(k):
        v = jnp.where(mask, objectives[:, d], 0.0)
        order = jnp.lexsort((v, ranks))  # by front, then by value
        sv, sr = v[order], ranks[order]
        same_prev = jnp.concatenate([jnp.array([False]), sr[1:] == sr[:-1]])
        same_next = jnp.concatenate([sr[1:] == sr[:-1], jnp.array([False])])
        lo = jax.ops.segment_min(sv, sr, num_segments=n + 1)[sr]
        hi = jax.ops.segment_max(sv, sr, num_segments=n + 1)[sr]
        prev = jnp.concatenate([sv[:1], sv[:-1]])
        nxt = jnp.concatenate([sv[1:], sv[-1:]])
        span = hi - lo
        gap = jnp.where(span > 0, (nxt - prev) / jnp.where(span > 0, span, 1.0), 0.0)
        contribution = jnp.where(same_prev & same_next, gap, jnp.inf)
        distance = distance.at[order].add(contribution)
    return jnp.where(mask, distance, 0.0)


def nsga2_select(objectives, mask, n: int):
    """Indices of the n survivors of NSGA-II: whole fronts in order, the last one filled by
    decreasing crowding distance. Returns (indices, valid)."""
    ranks = pareto_ranks(objectives, mask)
    crowd = crowding_distance(objectives, ranks, mask)
    order = jnp.lexsort((-crowd, ranks))
    idx = order[:n]
    return idx, mask[idx]
