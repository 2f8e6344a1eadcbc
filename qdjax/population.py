"""Batches of evaluated genomes and the counters every search keeps.

`Individuals` is a batch (leading axis n) of genomes with their descriptor in the search's
space, ground-truth final point, reward and reward area (and, for learned descriptors, the
render states of their frames and their surprise). `Progress` counts what the thesis
reports: the coverage grid of exploration evaluations (and of all evaluations, emitters
included), the best reward seen per reward area, how many evaluations earned a reward in each
area (the budget split) and the evaluations spent.
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from qdjax import grid


@flax.struct.dataclass
class Individuals:
    genome: jax.Array  # (n, genome_size)
    descriptor: jax.Array  # (n, d) in the search's descriptor space
    point: jax.Array  # (n, D) ground-truth descriptor of the final state
    reward: jax.Array  # (n,)
    area: jax.Array  # (n,) reward area, -1 for none
    render_states: jax.Array | None = None  # (n, K, R) frames to re-encode (learned descriptors)
    surprise: jax.Array | None = None  # (n,) reconstruction error (learned descriptors)


@flax.struct.dataclass
class Progress:
    coverage_grid: jax.Array  # (bins**D,) cells reached by exploration evaluations
    all_grid: jax.Array  # (bins**D,) cells reached by any evaluation
    max_reward: jax.Array  # (A,) best reward seen in each reward area (0 if none)
    rewarded: jax.Array  # (A,) evaluations that earned a reward in each area
    evaluations: jax.Array
    explore_evaluations: jax.Array  # the exploration share of `evaluations`

    def record(self, env, batch: Individuals, mask, exploration: bool = True) -> "Progress":
        """Count the masked-in evaluations of a batch."""
        n_areas = len(env.reward_radii)
        in_area = (batch.area[:, None] == jnp.arange(n_areas)[None, :]) & mask[:, None]
        best = jnp.max(jnp.where(in_area, batch.reward[:, None], 0.0), axis=0)
        lo, hi = env.descriptor_low, env.descriptor_high
        cov = grid.mark(self.coverage_grid, batch.point, mask, lo, hi) if exploration else self.coverage_grid
        return Progress(
            coverage_grid=cov,
            all_grid=grid.mark(self.all_grid, batch.point, mask, lo, hi),
            max_reward=jnp.maximum(self.max_reward, best),
            rewarded=self.rewarded + in_area.sum(0, dtype=jnp.int32),
            evaluations=self.evaluations + mask.sum(dtype=jnp.int32),
            explore_evaluations=self.explore_evaluations + (mask.sum(dtype=jnp.int32) if exploration else 0),
        )


def empty_progress(env) -> Progress:
    n_areas = len(env.reward_radii)
    return Progress(
        coverage_grid=grid.empty_grid(len(env.descriptor_low)),
        all_grid=grid.empty_grid(len(env.descriptor_low)),
        max_reward=jnp.zeros((n_areas,), jnp.float32),
        rewarded=jnp.zeros((n_areas,), jnp.int32),
        evaluations=jnp.int32(0),
        explore_evaluations=jnp.int32(0),
    )


def take(batch, idx):
    """Rows `idx` of every leaf of a batch pytree."""
    return jax.tree.map(lambda x: x[idx], batch)


def concat(*batches):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *batches)


def top_indices(scores, mask, n: int):
    """Indices of the n best masked-in scores (masked-out entries last), and whether each is valid."""
    idx = jax.lax.top_k(jnp.where(mask, scores, -jnp.inf), n)[1]
    return idx, mask[idx]
