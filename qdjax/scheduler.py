"""Schedulers: what one step of a search runs, chunk by chunk, between exploration and
exploitation.

generation   one exploration generation per step, no exploitation (NS, TAXONS, ME)
alternating  SERENE's: an exploration chunk of `chunk_size` evaluations, then an exploitation
             chunk when there are candidates or emitters
fixed        one chunk per step: exploration with probability `explore_prob`, else exploitation
time         exploration with probability (budget left) / budget
ucb          a discounted-UCB bandit over the two arms (c = 1, step size 1 / pulls), rewarded
             with -tanh(change in candidates + emitters) for exploration and +tanh(...) for
             exploitation, as in the authors' code
exploit      one exploitation chunk per step, no exploration (CMA-ME)
For the random schedulers the first chunk always explores, and an exploitation chunk with
nothing to exploit becomes an exploration chunk, so every step spends budget.

A scheduler is read by the search at most twice per step: `start` gives the arm of the step's
first chunk and `after(i)` the arm after chunk i (NONE ends the step); `plan` says statically
which arms each chunk can take, so that a chunk that is always the same arm compiles without a
branch (under `vmap` over seeds a branch on a batched value runs both sides).
"""
from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import flax.struct
import jax
import jax.numpy as jnp

from qdjax.config import Part, check_int, check_number, setting
from qdjax.metrics import Field

EXPLORE, EXPLOIT, NONE = 0, 1, 2


@flax.struct.dataclass
class SchedulerState:
    explore_chunks: jax.Array
    exploit_chunks: jax.Array
    decided: jax.Array  # chunks decided by a random scheduler so far
    q: jax.Array  # (2,) value estimates (ucb)
    pulls: jax.Array  # (2,)
    arm: jax.Array  # the arm chosen for this step's chunk (random schedulers)
    work_before: jax.Array  # candidates + emitters when it was chosen (ucb's reward)


def init_scheduler() -> SchedulerState:
    z = jnp.int32(0)
    return SchedulerState(explore_chunks=z, exploit_chunks=z, decided=z, q=jnp.zeros(2), pulls=jnp.zeros(2),
                          arm=jnp.int32(EXPLORE), work_before=z)


def bandit_update(s: SchedulerState, arm, reward) -> SchedulerState:
    pulls = s.pulls.at[arm].add(1.0)
    q = s.q.at[arm].add((reward - s.q[arm]) / pulls[arm])
    return s.replace(decided=s.decided + 1, q=q, pulls=pulls)


class Scheduler(Part):
    KINDS = {}
    plan: ClassVar[tuple[tuple[int, ...], ...]] = ((EXPLORE,),)
    explores: ClassVar[bool] = True
    exploits: ClassVar[bool] = True
    chunk_size: int | None = None
    counts_chunks: ClassVar[bool] = True  # reports explore_chunks / exploit_chunks

    def chunk_evaluations(self, search) -> int:
        """Evaluations of an exploration chunk (its generations, the last one cut at the budget)."""
        return self.chunk_size

    def generations_per_chunk(self, search) -> int:
        return math.ceil(self.chunk_evaluations(search) / search.offspring_size)

    def n_steps(self, search) -> int:
        """Steps that spend the budget when nothing is exploited."""
        return math.ceil((search.budget - search.pop_size) / self.chunk_evaluations(search))

    def max_generations(self, search) -> int:
        """At most this many exploration generations are run (sizes the archive)."""
        return self.n_steps(search) * self.generations_per_chunk(search)

    def start(self, search, s):
        """(state, arm of the step's first chunk)."""
        return s, jnp.where(search.budget_left(s), EXPLORE, NONE).astype(jnp.int32)

    def after(self, search, s, position: int):
        """(state, arm of the chunk after chunk `position`, NONE to end the step)."""
        return s, jnp.int32(NONE)

    def fields(self) -> tuple[Field, ...]:
        if not self.counts_chunks:
            return ()
        return (Field("explore_chunks", "exploration chunks run"), Field("exploit_chunks", "exploitation chunks run"))

    def metrics(self, s: SchedulerState) -> dict[str, jax.Array]:
        return dict(explore_chunks=s.explore_chunks, exploit_chunks=s.exploit_chunks) if self.counts_chunks else {}


@dataclasses.dataclass(frozen=True)
class EveryGeneration(Scheduler):
    kind = "generation"
    summary = "one exploration generation per step, no exploitation"
    exploits = False
    counts_chunks = False

    def chunk_evaluations(self, search) -> int:
        return search.offspring_size

    def start(self, search, s):
        # Budgets are exact by the number of steps: no guard, no branch.
        return s, EXPLORE


@dataclasses.dataclass(frozen=True)
class Alternating(Scheduler):
    kind = "alternating"
    summary = "SERENE: an exploration chunk, then an exploitation chunk when there is something to exploit"
    plan = ((EXPLORE, NONE), (EXPLOIT, NONE))
    chunk_size: int = setting(1000, "K_Bud, evaluations per chunk")

    def validate(self, name: str) -> None:
        check_int(f"{name}.chunk_size", self.chunk_size, 1)

    def after(self, search, s, position: int):
        if position == 0:
            return s, jnp.where(search.budget_left(s) & search.exploitation.has_work(s.exploitation), EXPLOIT,
                                NONE).astype(jnp.int32)
        return s, jnp.int32(NONE)


class _Random(Scheduler):
    """One chunk per step, its arm drawn by `choose`; the first chunk always explores, and so
    does a chunk with nothing to exploit."""

    plan = ((EXPLORE, EXPLOIT, NONE),)

    def n_steps(self, search) -> int:
        # Every step explores or exploits one chunk: bounded by twice the exploring steps.
        return 2 * super().n_steps(search) + 8

    def max_generations(self, search) -> int:
        return super().n_steps(search) * self.generations_per_chunk(search)

    def validate(self, name: str) -> None:
        check_int(f"{name}.chunk_size", self.chunk_size, 1)

    def choose(self, key, s: SchedulerState, evaluations, budget: int):
        raise NotImplementedError

    def start(self, search, s):
        key, k_choose = jax.random.split(s.key)
        st = s.scheduler
        has_work = search.exploitation.has_work(s.exploitation)
        arm = self.choose(k_choose, st, s.progress.evaluations, search.budget)
        arm = jnp.where((st.decided == 0) | ~has_work, EXPLORE, arm).astype(jnp.int32)
        st = st.replace(arm=arm, work_before=search.exploitation.n_work(s.exploitation))
        return s.replace(key=key, scheduler=st), jnp.where(search.budget_left(s), arm, NONE).astype(jnp.int32)

    def after(self, search, s, position: int):
        st = s.scheduler
        change = jnp.tanh((search.exploitation.n_work(s.exploitation) - st.work_before).astype(jnp.float32))
        st = bandit_update(st, st.arm, jnp.where(st.arm == EXPLOIT, change, -change))
        return s.replace(scheduler=st), jnp.int32(NONE)


@dataclasses.dataclass(frozen=True)
class Fixed(_Random):
    kind = "fixed"
    summary = "each chunk explores with a fixed probability, else exploits"
    chunk_size: int = setting(1000, "K_Bud, evaluations per chunk")
    explore_prob: float = setting(0.5, "probability of an exploration chunk")

    def validate(self, name: str) -> None:
        super().validate(name)
        check_number(f"{name}.explore_prob", self.explore_prob, 0.0, 1.0)

    def choose(self, key, s, evaluations, budget):
        return jnp.where(jax.random.uniform(key) < jnp.float32(self.explore_prob), EXPLORE, EXPLOIT)


@dataclasses.dataclass(frozen=True)
class TimeBased(_Random):
    kind = "time"
    summary = "each chunk explores with probability (budget left) / budget"
    chunk_size: int = setting(1000, "K_Bud, evaluations per chunk")

    def choose(self, key, s, evaluations, budget):
        return jnp.where(jax.random.uniform(key) < (budget - evaluations) / budget, EXPLORE, EXPLOIT)


@dataclasses.dataclass(frozen=True)
class UCB(_Random):
    kind = "ucb"
    summary = "a UCB bandit over exploring and exploiting, rewarded by the change in candidates + emitters"
    chunk_size: int = setting(1000, "K_Bud, evaluations per chunk")
    c: float = setting(1.0, "exploration constant of the bandit")

    def validate(self, name: str) -> None:
        super().validate(name)
        check_number(f"{name}.c", self.c, 0.0)

    def choose(self, key, s, evaluations, budget):
        total = jnp.maximum(s.pulls.sum(), 1.0)
        bonus = self.c * jnp.sqrt(jnp.log(total) / jnp.maximum(s.pulls, 1.0))
        value = jnp.where(s.pulls > 0, s.q + bonus, jnp.inf)
        return jnp.argmax(value).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class ExploitOnly(Scheduler):
    kind = "exploit"
    summary = "one exploitation chunk per step, no exploration (CMA-ME)"
    plan = ((EXPLOIT,),)
    explores = False
    counts_chunks = False

    def chunk_evaluations(self, search) -> int:
        return search.exploitation.chunk_evaluations(search)

    def max_generations(self, search) -> int:
        return 0

    def start(self, search, s):
        return s, EXPLOIT
