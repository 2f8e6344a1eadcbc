"""The 50x50 coverage grid over an environment's ground-truth descriptor bounds.

Cells follow numpy.histogram2d: equal bins between the bounds, a point on the upper bound falls
in the last bin, points outside the bounds fall in no cell (computed in float32, so a point
within rounding of an inner bin edge may land in the neighbouring cell). Coverage is the percentage of cells
reached at least once. The same cell indexing serves the MAP-Elites grid.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

BINS = 50


def cell_index(points, low, high, bins: int = BINS):
    """Flat cell index (row-major over dimensions) of each point (B, D), -1 when outside."""
    low = jnp.asarray(low, jnp.float32)
    high = jnp.asarray(high, jnp.float32)
    rel = (points - low) / (high - low)
    inside = jnp.all((rel >= 0.0) & (rel <= 1.0), axis=-1)
    idx = jnp.clip(jnp.floor(rel * bins).astype(jnp.int32), 0, bins - 1)
    flat = jnp.zeros(points.shape[:-1], jnp.int32)
    for d in range(points.shape[-1]):
        flat = flat * bins + idx[..., d]
    return jnp.where(inside, flat, -1)


def empty_grid(dims: int = 2, bins: int = BINS):
    return jnp.zeros((bins**dims,), bool)


def mark(grid, points, mask, low, high, bins: int = BINS):
    """Grid with the cells of the masked-in points set."""
    idx = cell_index(points, low, high, bins)
    target = jnp.where(mask & (idx >= 0), idx, grid.shape[0])
    return grid.at[target].set(True, mode="drop")


def coverage(grid):
    """Percentage of cells reached."""
    return 100.0 * grid.mean(dtype=jnp.float32)


def coverage_of_points(points: np.ndarray, low, high, bins: int = BINS) -> float:
    """Host-side coverage (%) of a set of points, for analysis of saved archives."""
    points = np.asarray(points, np.float64).reshape(-1, len(low))
    hist, _ = np.histogramdd(points, bins=bins, range=list(zip(low, high)))
    return 100.0 * float((hist > 0).mean())
