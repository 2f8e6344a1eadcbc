"""Archives: the fixed-capacity container, and the archive policies of the novelty archive.

`Archive` is unstructured: padded arrays with a leading capacity axis (any pytree, usually
`Individuals`), a count, and an overflow counter. Adding a batch with a mask appends the
masked-in items in order. Capacity is sized from the budget, so overflow should not happen; if
it does, the policy is: items beyond capacity are dropped (the archive keeps its oldest entries)
and counted in `dropped`, never written over existing entries (`add_keep_best` instead keeps the
best scores, the reward archive's policy).

The archive policy parts decide what a generation stores:
random  N_Q = `per_generation` offspring drawn uniformly (NS, SERENE, STAX: the authors' code)
best    the N_Q best offspring by the selection's criterion (TAXONS, ICRA 2020); with `once`,
        as the ICRA code (core/utils/optimizer.py, commit 8d00ac5d): of the N_Q best, those
        already in the archive are skipped, i.e. agents not mutated since they were archived
        (the code compares names; a copy gets a new name, so an unmutated copy of an archived
        agent is archived again). Needs a selection that keeps agents in their slots.
grid    MAP-Elites' 50x50 grid over the ground-truth descriptor: every offspring goes to its
        cell if the cell is empty or its reward is >= the elite's (`qdjax.grid`)
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import flax.struct
import jax
import jax.numpy as jnp

from qdjax import grid
from qdjax.config import Part, check_int, fail, setting
from qdjax.individuals import take
from qdjax.metrics import Field
from qdjax.selection import top_indices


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


class ArchivePolicy(Part):
    """What a generation stores in the novelty archive, and how the archive is read. Methods
    that store take the task, whose descriptor bounds the grid needs."""

    KINDS = {}
    name: ClassVar[str] = "archive"  # the name its archive is saved under
    needs_criterion: ClassVar[bool] = False
    per_generation: ClassVar[int] = 0

    def init(self, example, capacity: int, task, slots: int = 0):
        """The empty archive; `slots` is the number of offspring per generation."""
        return empty_archive(example, capacity)

    def capacity(self, generations: int, additions: int) -> int:
        """Entries needed for `generations` generations and `additions` other entries."""
        return generations * self.per_generation + additions

    def rows(self, capacity: int, task) -> int:
        """Rows of the archive as allocated (its part of the novelty reference set)."""
        return capacity

    def add_initial(self, task, state, population):
        """The initial population's effect on the archive (none: only offspring are archived)."""
        return state

    def update(self, task, key, state, offspring, valid, criterion):
        """The archive after a generation's offspring (criterion: their selection scores)."""
        raise NotImplementedError

    def insert(self, task, state, items, mask):
        """Store entries from elsewhere (emitters); returns the archive and which were stored."""
        new = add(state, items, mask)
        return new, mask & (state.count + jnp.cumsum(mask) <= state.capacity)

    def stored(self, state):
        """(Individuals, mask) of the whole archive: what is stored where."""
        return state.data, state.mask

    def reference(self, state):
        """(descriptors, mask) of the stored entries: part of the novelty reference set."""
        data, mask = self.stored(state)
        return data.descriptor, mask

    def sample(self, key, state, n: int):
        """n stored genomes drawn uniformly (with replacement)."""
        mask = state.mask
        idx = jax.random.choice(key, mask.shape[0], (n,), p=mask / jnp.maximum(mask.sum(), 1))
        return state.data.genome[idx]

    def map_individuals(self, state, fn):
        return state.replace(data=fn(*self.stored(state)))

    def saved(self, state) -> Archive:
        """The archive as written to `<name>_seed<i>.npz`."""
        return state

    def fields(self) -> tuple[Field, ...]:
        return (Field("archive_size", "entries in the novelty archive"),
                Field("archive_coverage", "% of the grid reached by the archive's final points (TAXONS' coverage)"),
                Field("archive_dropped", "entries the full archive could not take", drop=True))

    def metrics(self, task, state) -> dict[str, jax.Array]:
        cells = grid.mark(grid.empty_grid(state.data.point.shape[-1]), state.data.point, state.mask,
                          task.descriptor_low, task.descriptor_high)
        return dict(archive_size=state.count, archive_coverage=grid.coverage(cells), archive_dropped=state.dropped)


@dataclasses.dataclass(frozen=True)
class _Picks(ArchivePolicy):
    """N_Q offspring archived per generation, the highest of `scores`."""

    per_generation: int = setting(5, "N_Q, offspring archived per generation")

    def validate(self, name: str) -> None:
        check_int(f"{name}.per_generation", self.per_generation, 1)

    def scores(self, key, valid, criterion):
        raise NotImplementedError

    def update(self, task, key, state, offspring, valid, criterion):
        picks, ok = top_indices(self.scores(key, valid, criterion), valid, self.per_generation)
        return add(state, take(offspring, picks), ok)


@dataclasses.dataclass(frozen=True)
class Random(_Picks):
    kind = "random"
    summary = "N_Q offspring drawn uniformly per generation (the authors' NS, SERENE, STAX)"

    def scores(self, key, valid, criterion):
        return jax.random.uniform(key, valid.shape)


@flax.struct.dataclass
class SlotArchive(Archive):
    """An archive that also remembers, per offspring slot, the genome of the agent there whose
    archived copy it holds (`Best(once=True)`): an offspring equal to it was not mutated since."""

    last: Any  # (lambda, G)
    last_valid: Any  # (lambda,)


@dataclasses.dataclass(frozen=True)
class Best(_Picks):
    kind = "best"
    summary = "the N_Q offspring of highest selection criterion per generation (TAXONS, ICRA 2020)"
    needs_criterion = True
    once: bool = setting(False, "skip agents unchanged since they were archived (the ICRA code's name check); "
                                "needs selection=replace_worst")

    def validate(self, name: str) -> None:
        super().validate(name)
        if not isinstance(self.once, bool):
            fail(f"{name}.once", self.once, "must be true or false")

    def check(self, search) -> None:
        if self.once and not search.selection.in_place:
            fail("archive.once", self.once, f"needs a selection that keeps agents in their slots "
                                            f"(selection=replace_worst), not {search.selection.kind}")

    def scores(self, key, valid, criterion):
        return criterion

    def init(self, example, capacity: int, task, slots: int = 0):
        base = empty_archive(example, capacity)
        if not self.once:
            return base
        return SlotArchive(data=base.data, count=base.count, dropped=base.dropped,
                           last=jnp.zeros((slots,) + example.genome.shape, example.genome.dtype),
                           last_valid=jnp.zeros((slots,), bool))

    def update(self, task, key, state, offspring, valid, criterion):
        if not self.once:
            return super().update(task, key, state, offspring, valid, criterion)
        same = state.last_valid & jnp.all(offspring.genome == state.last, axis=-1)
        picks, ok = top_indices(criterion, valid, self.per_generation)
        ok = ok & ~same[picks]
        new = add(state, take(offspring, picks), ok)
        archived = jnp.zeros(valid.shape, bool).at[picks].set(ok)
        keep = same | archived
        last = jnp.where((keep & valid)[:, None], offspring.genome, state.last)
        return SlotArchive(data=new.data, count=new.count, dropped=new.dropped, last=last,
                           last_valid=jnp.where(valid, keep, state.last_valid))

    def insert(self, task, state, items, mask):
        new, stored = super().insert(task, state, items, mask)
        if self.once:
            new = state.replace(data=new.data, count=new.count, dropped=new.dropped)
        return new, stored

    def saved(self, state) -> Archive:
        return Archive(data=state.data, count=state.count, dropped=state.dropped) if self.once else state


@dataclasses.dataclass(frozen=True)
class Grid(ArchivePolicy):
    kind = "grid"
    summary = "MAP-Elites' grid over the ground-truth descriptor: one elite per cell, replaced if reward >="
    name = "grid"
    initial: bool = setting(True, "store the initial population too (CMA-ME's only seed its emitters)")

    def init(self, example, capacity: int, task, slots: int = 0):
        return grid.empty_grid_archive(example, len(task.descriptor_low))

    def capacity(self, generations: int, additions: int) -> int:
        return 0  # the grid's cells, whatever the budget

    def rows(self, capacity: int, task) -> int:
        return grid.BINS ** len(task.descriptor_low)

    def insert(self, task, state, items, mask):
        return grid.insert(state, items, items.point, lambda d: d.reward, mask, task.descriptor_low,
                           task.descriptor_high)

    def add_initial(self, task, state, population):
        if not self.initial:
            return state
        return self.insert(task, state, population, jnp.ones(population.reward.shape, bool))[0]

    def update(self, task, key, state, offspring, valid, criterion):
        return self.insert(task, state, offspring, valid)[0]

    def stored(self, state):
        return state.data, state.filled

    def sample(self, key, state, n: int):
        filled = state.filled
        cells = jax.random.choice(key, filled.shape[0], (n,), p=filled / jnp.maximum(filled.sum(), 1))
        return state.data.genome[cells]

    def saved(self, state) -> Archive:
        return grid.compact(state) if state.filled.ndim == 1 else jax.vmap(grid.compact)(state)

    def fields(self) -> tuple[Field, ...]:
        return (Field("archive_size", "filled cells of the grid"),)

    def metrics(self, task, state) -> dict[str, jax.Array]:
        return dict(archive_size=state.count)
