"""Meta-schedulers deciding, chunk by chunk, between exploration and exploitation.

alternating  SERENE's: every step is an exploration chunk followed by an exploitation chunk
             (when there are candidates or emitters)
fixed        exploration with probability `explore_prob`, else exploitation
time         exploration with probability (budget left) / budget
ucb          a discounted-UCB bandit over the two arms (c = 1, step size 1 / pulls), rewarded
             with -tanh(change in candidates + emitters) for exploration and +tanh(...) for
             exploitation, as in the authors' code; it explores until emitters exist
The first chunk always explores, and an exploitation chunk with nothing to exploit becomes an
exploration chunk, so every step spends budget.
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

SCHEDULERS = ("alternating", "fixed", "time", "ucb")
EXPLORE, EXPLOIT = 0, 1


@flax.struct.dataclass
class SchedulerState:
    chunks: jax.Array  # chunks decided so far
    q: jax.Array  # (2,) value estimates (ucb)
    pulls: jax.Array  # (2,)


def init_scheduler() -> SchedulerState:
    return SchedulerState(chunks=jnp.int32(0), q=jnp.zeros(2), pulls=jnp.zeros(2))


def choose(kind: str, key, s: SchedulerState, evaluations, budget: int, explore_prob: float, c: float, has_work):
    """The arm of the next chunk (EXPLORE or EXPLOIT) for the non-alternating schedulers."""
    if kind == "fixed":
        p_explore = jnp.float32(explore_prob)
        arm = jnp.where(jax.random.uniform(key) < p_explore, EXPLORE, EXPLOIT)
    elif kind == "time":
        p_explore = (budget - evaluations) / budget
        arm = jnp.where(jax.random.uniform(key) < p_explore, EXPLORE, EXPLOIT)
    elif kind == "ucb":
        total = jnp.maximum(s.pulls.sum(), 1.0)
        bonus = c * jnp.sqrt(jnp.log(total) / jnp.maximum(s.pulls, 1.0))
        value = jnp.where(s.pulls > 0, s.q + bonus, jnp.inf)
        arm = jnp.argmax(value).astype(jnp.int32)
    else:
        raise ValueError(f"scheduler {kind!r}; valid: {', '.join(SCHEDULERS)}")
    return jnp.where((s.chunks == 0) | ~has_work, EXPLORE, arm).astype(jnp.int32)


def update(s: SchedulerState, arm, reward) -> SchedulerState:
    pulls = s.pulls.at[arm].add(1.0)
    q = s.q.at[arm].add((reward - s.q[arm]) / pulls[arm])
    return SchedulerState(chunks=s.chunks + 1, q=q, pulls=pulls)
