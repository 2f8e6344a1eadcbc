"""What a search reports: the thesis' counters (`Progress`) and one metrics schema.

`Progress` counts what the thesis reports: the coverage grid of exploration evaluations (and of
all evaluations, emitters included), the best reward seen per reward area, how many evaluations
earned a reward in each area (the budget split) and the evaluations spent. `Metrics` is the
pytree a step returns: a mapping {name: array} with attribute access (`metrics.coverage`),
assembled from the fields each part of a search declares (`Field`), so the command line, the
CSV and the plots ask it what it holds instead of guessing from the algorithm.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from qdjax import grid
from qdjax.task import n_areas as n_areas_of


@dataclasses.dataclass(frozen=True)
class Field:
    """One reported quantity: its name, what it is, and whether it has one value per reward area."""

    name: str
    doc: str
    per_area: bool = False
    drop: bool = False  # counts what a full fixed-capacity buffer had to drop (reported in summary.json)


@jax.tree_util.register_pytree_node_class
class Metrics(Mapping):
    """{name: array}, a pytree (so steps can return it under jit, scan and vmap), readable as
    `metrics.coverage` or `metrics["coverage"]`."""

    def __init__(self, values: Mapping[str, Any]):
        object.__setattr__(self, "_values", dict(values))

    def __getitem__(self, name: str):
        return self._values[name]

    def __getattr__(self, name: str):
        try:
            return self._values[name]
        except KeyError:
            raise AttributeError(f"these metrics have no {name!r}; they hold {', '.join(self._values)}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __repr__(self) -> str:
        return f"Metrics({', '.join(self._values)})"

    def tree_flatten(self):
        return tuple(self._values.values()), tuple(self._values)

    @classmethod
    def tree_unflatten(cls, names, values):
        return cls(dict(zip(names, values)))


PROGRESS_FIELDS = (
    Field("evaluations", "evaluations spent"),
    Field("coverage", "% of the 50x50 grid reached by exploration evaluations (the thesis' coverage)"),
    Field("coverage_all", "% of the grid reached by all evaluations, exploitation included"),
    Field("max_reward", "best reward seen in each reward area (running maximum over all evaluations)", per_area=True),
    Field("rewarded", "evaluations that earned a reward in each area", per_area=True),
    Field("non_finite", "evaluations whose ground-truth point or reward was NaN or infinite (refused: a run "
                        "stops with an error after the chunk that met one)"),
)
ARCHIVED_REWARD = Field("max_reward_archived", "best reward in each area among the archived genomes (novelty and "
                        "reward archives: the thesis' definition)", per_area=True)


def best_per_area(batches, n_areas: int):
    """(A,) best reward per area over [(Individuals, mask)] (0 where none)."""
    best = jnp.zeros((n_areas,), jnp.float32)
    for ind, mask in batches:
        in_area = (ind.area.reshape(-1)[:, None] == jnp.arange(n_areas)[None, :]) & mask.reshape(-1)[:, None]
        best = jnp.maximum(best, jnp.max(jnp.where(in_area, ind.reward.reshape(-1)[:, None], 0.0), axis=0))
    return best


@flax.struct.dataclass
class Progress:
    coverage_grid: jax.Array  # (bins**D,) cells reached by exploration evaluations
    all_grid: jax.Array  # (bins**D,) cells reached by any evaluation
    max_reward: jax.Array  # (A,) best reward seen in each reward area (0 if none)
    rewarded: jax.Array  # (A,) evaluations that earned a reward in each area
    evaluations: jax.Array
    explore_evaluations: jax.Array  # the exploration share of `evaluations`
    non_finite: jax.Array  # evaluations with a NaN or infinite point or reward

    def record(self, task, batch, mask, exploration: bool = True) -> Progress:
        """Count the masked-in evaluations of a batch of Individuals."""
        in_area = (batch.area[:, None] == jnp.arange(n_areas_of(task))[None, :]) & mask[:, None]
        best = jnp.max(jnp.where(in_area, batch.reward[:, None], 0.0), axis=0)
        lo, hi = task.descriptor_low, task.descriptor_high
        cov = grid.mark(self.coverage_grid, batch.point, mask, lo, hi) if exploration else self.coverage_grid
        n = mask.sum(dtype=jnp.int32)
        finite = jnp.isfinite(batch.point).reshape(batch.point.shape[0], -1).all(-1) & jnp.isfinite(batch.reward)
        return Progress(
            non_finite=self.non_finite + (mask & ~finite).sum(dtype=jnp.int32),
            coverage_grid=cov,
            all_grid=grid.mark(self.all_grid, batch.point, mask, lo, hi),
            max_reward=jnp.maximum(self.max_reward, best),
            rewarded=self.rewarded + in_area.sum(0, dtype=jnp.int32),
            evaluations=self.evaluations + n,
            explore_evaluations=self.explore_evaluations + (n if exploration else 0),
        )

    def count(self, mask) -> Progress:
        """Count evaluations against the budget without recording what they found."""
        n = mask.sum(dtype=jnp.int32)
        return self.replace(evaluations=self.evaluations + n, explore_evaluations=self.explore_evaluations + n)

    def metrics(self) -> dict[str, jax.Array]:
        return dict(evaluations=self.evaluations, coverage=grid.coverage(self.coverage_grid),
                    coverage_all=grid.coverage(self.all_grid), max_reward=self.max_reward, rewarded=self.rewarded,
                    non_finite=self.non_finite)


def empty_progress(task) -> Progress:
    dims = len(task.descriptor_low)
    return Progress(
        coverage_grid=grid.empty_grid(dims),
        all_grid=grid.empty_grid(dims),
        max_reward=jnp.zeros((n_areas_of(task),), jnp.float32),
        rewarded=jnp.zeros((n_areas_of(task),), jnp.int32),
        evaluations=jnp.int32(0),
        explore_evaluations=jnp.int32(0),
        non_finite=jnp.int32(0),
    )
