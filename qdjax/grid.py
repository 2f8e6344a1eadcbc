"""The 50x50 coverage grid over an environment's ground-truth descriptor bounds.

Cells follow numpy.histogram2d: equal bins between the bounds, a point on the upper bound falls
in the last bin, points outside the bounds fall in no cell (computed in float32, so a point
within rounding of an inner bin edge may land in the neighbouring cell). Coverage is the percentage of cells
reached at least once. The same cells hold MAP-Elites' elites (`GridArchive`).
"""
from __future__ import annotations

from typing import Any

import flax.struct
import jax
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


@flax.struct.dataclass
class GridArchive:
    """MAP-Elites' archive: one elite per cell of the 50x50 grid over the descriptor bounds."""

    data: Any  # pytree with a leading axis of bins**D cells
    filled: jax.Array  # (cells,)

    @property
    def count(self):
        return self.filled.sum(dtype=jnp.int32)


def empty_grid_archive(example, dims: int = 2, bins: int = BINS) -> GridArchive:
    cells = bins**dims
    data = jax.tree.map(lambda x: jnp.zeros((cells,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return GridArchive(data=data, filled=jnp.zeros((cells,), bool))


def insert(archive: GridArchive, items, points, fitness, mask, low, high, bins: int = BINS):
    """Insert a batch: each cell takes its best candidate (the last of equals, as sequential
    insertion would) if the cell is empty or the candidate's fitness is >= the elite's.
    `fitness` is a function of the data pytree. Returns the archive and which items were stored."""
    cells = archive.filled.shape[0]
    idx = cell_index(points, low, high, bins)
    ok = mask & (idx >= 0)
    seg = jnp.where(ok, idx, cells)  # an extra segment for the invalid ones
    f = jnp.where(ok, fitness(items), -jnp.inf)
    best = jax.ops.segment_max(f, seg, num_segments=cells + 1)
    order = jnp.arange(f.shape[0])
    is_best = ok & (f >= best[seg])
    winner = jax.ops.segment_max(jnp.where(is_best, order, -1), seg, num_segments=cells + 1)
    chosen = ok & (winner[seg] == order)
    stored_f = fitness(archive.data)[jnp.clip(idx, 0, cells - 1)]
    beats = chosen & (~archive.filled[jnp.clip(idx, 0, cells - 1)] | (f >= stored_f))
    target = jnp.where(beats, idx, cells)
    data = jax.tree.map(lambda buf, x: buf.at[target].set(x.astype(buf.dtype), mode="drop"), archive.data, items)
    return GridArchive(data=data, filled=archive.filled.at[target].set(True, mode="drop")), beats


def compact(archive: GridArchive):
    """The filled cells first, as a plain `qdjax.archive.Archive` (for saving and plotting)."""
    from qdjax.archive import Archive

    order = jnp.argsort(~archive.filled, stable=True)
    return Archive(data=jax.tree.map(lambda x: x[order], archive.data), count=archive.count, dropped=jnp.int32(0))
