"""A fixed-capacity, unstructured archive: padded arrays, a count, and an overflow counter.

Entries are any pytree with a leading capacity axis (genomes, descriptors, ...). Adding a batch
with a mask appends the masked-in items in order. Capacity is sized from the budget, so overflow
should not happen; if it does, the policy is: items beyond capacity are dropped (the archive
keeps its oldest entries) and counted in `dropped`, never written over existing entries.
"""
from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class Archive:
    data: Any
    count: jax.Array
    dropped: jax.Array

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]

    @property
    def mask(self):
        return jnp.arange(self.capacity) < self.count


def empty_archive(example, capacity: int) -> Archive:
    """An archive of `capacity` entries shaped like `example` (one unbatched entry), zero-filled."""
    if capacity < 1:
        raise ValueError(f"archive capacity={capacity}: must be >= 1")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return Archive(data=data, count=jnp.int32(0), dropped=jnp.int32(0))


def add(archive: Archive, items, mask) -> Archive:
    """Append the items (leading axis B) where mask is True, in order."""
    mask = jnp.asarray(mask, bool)
    position = archive.count + jnp.cumsum(mask) - 1
    fits = mask & (position < archive.capacity)
    # Items that are masked out or do not fit go to an out-of-range index and are dropped.
    target = jnp.where(fits, position, archive.capacity)
    data = jax.tree.map(lambda buf, x: buf.at[target].set(x.astype(buf.dtype), mode="drop"), archive.data, items)
    n_fit = fits.sum(dtype=jnp.int32)
    return Archive(data=data, count=archive.count + n_fit, dropped=archive.dropped + mask.sum(dtype=jnp.int32) - n_fit)


def add_keep_best(archive: Archive, items, mask, score) -> Archive:
    """Append like `add`; when the archive is full, keep the `capacity` entries of highest
    `score(data)` among the old and the new ones (order is then not preserved). This is the
    reward archive's overflow policy: it never loses a better genome to a worse one."""
    mask = jnp.asarray(mask, bool)
    n_new = mask.sum(dtype=jnp.int32)
    fits = archive.count + n_new <= archive.capacity

    def keep_best(_):
        pool = jax.tree.map(lambda a, b: jnp.concatenate([a, b.astype(a.dtype)]), archive.data, items)
        valid = jnp.concatenate([archive.mask, mask])
        s = jnp.where(valid, score(pool), -jnp.inf)
        idx = jax.lax.top_k(s, archive.capacity)[1]
        return Archive(data=jax.tree.map(lambda x: x[idx], pool), count=jnp.int32(archive.capacity),
                       dropped=archive.dropped + archive.count + n_new - archive.capacity)

    return jax.lax.cond(fits, lambda _: add(archive, items, mask), keep_best, None)
