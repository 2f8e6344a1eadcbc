"""The environment protocol and the batched rollout every algorithm calls.

An environment is a frozen dataclass of static parameters with pure functions over its own state
pytree: `reset`, `step`, `observe`, `descriptor` (the ground-truth behaviour, inside
`descriptor_low/high`), `reward`, `render_state` (the few numbers a frame is drawn from) and
`render` (a 64x64x3 image in [0, 1]). `evaluate` rolls a batch of genomes out in one compiled call
(`vmap` over genomes of a loop over time) and returns a `Rollout` holding only the final outcome
and K states sampled along the way, never whole trajectories.
"""
from __future__ import annotations

from typing import Any, ClassVar, Protocol

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

RENDER_SIZE = 64


class Controller(Protocol):
    genome_size: int

    def decode(self, genome) -> Any: ...

    def __call__(self, params, obs, t) -> jax.Array: ...


class Env(Protocol):
    """What an environment provides. See `envs/hardmaze.py` for a complete example."""

    name: ClassVar[str]
    episode_length: int
    controller: Controller
    descriptor_low: tuple[float, ...]
    descriptor_high: tuple[float, ...]
    reward_centers: np.ndarray  # (A, D) in the world's units
    reward_radii: np.ndarray  # (A,)
    render_state_size: int
    #: True when an episode can end before `episode_length` (`done` must then be meaningful).
    can_terminate: bool
    # Optional, so not a member here (a Protocol member is required): `accelerator_unroll: int`,
    # env steps per rollout-loop iteration on an accelerator (`unroll=0`; 1 when absent, read by
    # `accelerator_unroll(env)`). Unrolling cuts launches per step but multiplies the program.

    def reset(self) -> Any: ...

    def step(self, state, action, t) -> Any: ...

    def observe(self, state) -> jax.Array: ...

    def done(self, state) -> jax.Array: ...

    def descriptor(self, state) -> jax.Array: ...

    def reward(self, state) -> tuple[jax.Array, jax.Array]: ...

    def render_state(self, state) -> jax.Array: ...

    def render(self, render_state) -> jax.Array: ...


@flax.struct.dataclass
class Rollout:
    """Outcome of a batch of episodes (leading axis B).

    descriptor: (B, D) ground-truth descriptor of the final state.
    reward, area: (B,) reward paid at the end, and the reward area it came from (-1: none).
    points: (B, K, D) ground-truth descriptors at the K sample times.
    render_states: (B, K, R) render states at the same times (R = 0 unless asked for).
    steps: (B,) steps actually simulated (less than the horizon after an early end).
    """

    descriptor: jax.Array
    reward: jax.Array
    area: jax.Array
    points: jax.Array
    render_states: jax.Array
    steps: jax.Array


def sample_indices(episode_length: int, n_samples: int) -> tuple[int, ...]:
    """Trajectory indices ceil(linspace(0, T-1, K+1)[1:]) of STAX; index i is the state after i+1
    steps, so the last sample is always the final state."""
    if n_samples < 1:
        raise ValueError(f"n_samples={n_samples}: need at least 1")
    idx = np.ceil(np.linspace(0, episode_length - 1, n_samples + 1)[1:]).astype(int)
    return tuple(int(i) for i in idx)


def area_reward(point, centers, radii):
    """Sparse reward (R - d) / R inside the first reward area containing `point`, else 0.

    Returns (reward, area index or -1)."""
    d = jnp.linalg.norm(point[None, :] - centers, axis=-1)
    inside = d <= radii
    area = jnp.where(jnp.any(inside), jnp.argmax(inside), -1)
    r = jnp.where(inside, (radii - d) / radii, 0.0)
    reward = jnp.where(area >= 0, r[jnp.maximum(area, 0)], 0.0)
    return reward.astype(jnp.float32), area.astype(jnp.int32)


def _segment_runs(indices: tuple[int, ...]) -> list[tuple[int, int]]:
    """Steps between consecutive samples as runs of (length, repeats)."""
    lengths = np.diff(np.array((0,) + tuple(i + 1 for i in indices)))
    runs: list[tuple[int, int]] = []
    for n in lengths:
        if runs and runs[-1][0] == n:
            runs[-1] = (int(n), runs[-1][1] + 1)
        else:
            runs.append((int(n), 1))
    return runs


def rollout(env: Env, genome, n_samples: int = 1, with_render: bool = False, unroll: int = 1):
    """One episode of one genome; `evaluate` is its vmap. Returns an unbatched Rollout."""
    params = env.controller.decode(genome)
    indices = sample_indices(env.episode_length, n_samples)

    def one_step(carry, _):
        state, t, steps = carry
        action = env.controller(params, env.observe(state), t)
        new = env.step(state, action, t)
        if env.can_terminate:
            # A finished episode stands still: later samples and the reward see its last state.
            finished = env.done(state)
            new = jax.tree.map(lambda a, b: jnp.where(finished, a, b), state, new)
            steps = steps + (~finished).astype(jnp.int32)
        else:
            steps = steps + 1
        return (new, t + 1, steps), None

    def segment(carry, length):
        carry, _ = jax.lax.scan(one_step, carry, None, length=length, unroll=min(unroll, length))
        state = carry[0]
        rs = env.render_state(state) if with_render else jnp.zeros((0,), jnp.float32)
        return carry, (env.descriptor(state), rs)

    carry = (env.reset(), jnp.int32(0), jnp.int32(0))
    points, render_states = [], []
    # Equal gaps between samples share one compiled loop (a scan over segments); the rest get
    # their own. Either way nothing per time step is stored.
    for length, repeats in _segment_runs(indices):
        if repeats == 1:
            carry, (p, rs) = segment(carry, length)
            points.append(p[None])
            render_states.append(rs[None])
        else:
            carry, (p, rs) = jax.lax.scan(lambda c, _: segment(c, length), carry, None, length=repeats)
            points.append(p)
            render_states.append(rs)
    state, _, steps = carry
    reward, area = env.reward(state)
    return Rollout(
        descriptor=env.descriptor(state),
        reward=reward,
        area=area,
        points=jnp.concatenate(points),
        render_states=jnp.concatenate(render_states),
        steps=steps,
    )


def accelerator_unroll(env: Env) -> int:
    """The env's rollout unroll on an accelerator: its `accelerator_unroll`, else 1."""
    return int(getattr(env, "accelerator_unroll", 1))


def evaluate(env: Env, genomes, n_samples: int = 1, with_render: bool = False, unroll: int = 1) -> Rollout:
    """Roll out a batch of genomes (B, genome_size) in one call; jit it or call it inside a jitted step."""
    return jax.vmap(lambda g: rollout(env, g, n_samples, with_render, unroll))(genomes)


def render_frames(env: Env, render_states):
    """Frames (..., 64, 64, 3) for render states (..., R), rendered on demand."""
    flat = render_states.reshape((-1, render_states.shape[-1]))
    frames = jax.vmap(env.render)(flat)
    return frames.reshape(render_states.shape[:-1] + frames.shape[1:])
