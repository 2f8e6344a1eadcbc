"""The environment protocol and the batched rollout every algorithm calls.

An environment is a frozen dataclass of static parameters with pure functions over its own state
pytree: `reset`, `step`, `observe`, `descriptor` (the ground-truth behaviour, inside
`descriptor_low/high`), `reward`, `render_state` (the few numbers a frame is drawn from) and
`render` (a 64x64x3 image in [0, 1]). `evaluate` rolls a batch of genomes out in one compiled call
(`vmap` over genomes of a loop over time) and returns a `Rollout` holding only the final outcome
and K states sampled along the way, never whole trajectories.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Protocol

import chex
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
    signature: jax.Array | None = None  # (B, n) the path signature, when asked for


@dataclasses.dataclass(frozen=True)
class PathSignature:
    """The truncated signature (`qdjax.signatures`) of the path of ground-truth descriptors
    after each step (the initial state excluded, as the authors' observation functions do),
    accumulated inside the rollout: S <- S (x) exp(dx) at every step, so no trajectory is stored.
    `time` adds the authors' time channel, linspace(0, T + 1, T) / T over the T observations (so
    0 .. (T + 1) / T); after an early end every increment is zero, the time channel's too (the
    authors' shorter trajectory would spread its time channel over fewer steps instead). `log`
    gives the log-signature in the Lyndon basis."""

    depth: int
    time: bool = False
    log: bool = False


def sample_indices(episode_length: int, n_samples: int, rounding: str = "ceil") -> tuple[int, ...]:
    """Trajectory indices round(linspace(0, T-1, K+1)[1:]); index i is the state after i+1
    steps, so the last sample is always the final state. STAX's frames round up (ceil); the
    authors' NS_multi truncates (`linspace(..., dtype=int)`, floor)."""
    if n_samples < 1:
        raise ValueError(f"n_samples={n_samples}: need at least 1")
    if rounding not in ("ceil", "floor"):
        raise ValueError(f"rounding={rounding!r}: must be ceil or floor")
    at = np.linspace(0, episode_length - 1, n_samples + 1)[1:]
    idx = (np.ceil(at) if rounding == "ceil" else np.floor(at)).astype(int)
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


def rollout(env: Env, genome, n_samples: int = 1, with_render: bool = False, unroll: int = 1,
            rounding: str = "ceil", indices: tuple[int, ...] | None = None, signature: PathSignature | None = None):
    """One episode of one genome; `evaluate` is its vmap. Returns an unbatched Rollout. The K
    samples are taken at `sample_indices(T, n_samples, rounding)`, or at explicit `indices`."""
    params = env.controller.decode(genome)
    if indices is None:
        indices = sample_indices(env.episode_length, n_samples, rounding)
    track = _SignatureTrack(env, signature) if signature is not None else None
    # One loop over every step (one compiled step body, whatever the sample times): step t
    # writes the state it reached into its sample's slot, or into a spare slot K where no
    # sample is taken. Repeated indices share a slot. Nothing per time step is stored.
    unique, inverse = np.unique(np.asarray(indices, np.int64), return_inverse=True)
    slots = np.full(env.episode_length, len(unique), np.int32)
    slots[unique] = np.arange(len(unique), dtype=np.int32)
    slots = jnp.asarray(slots)

    def record(state):
        rs = env.render_state(state) if with_render else jnp.zeros((0,), jnp.float32)
        return env.descriptor(state), rs

    def one_step(carry, _):
        state, t, steps, sig, samples = carry
        action = env.controller(params, env.observe(state), t)
        new = env.step(state, action, t)
        finished = jnp.bool_(False)
        if env.can_terminate:
            # A finished episode stands still: later samples and the reward see its last state.
            finished = env.done(state)
            new = jax.tree.map(lambda a, b: jnp.where(finished, a, b), state, new)
            steps = steps + (~finished).astype(jnp.int32)
        else:
            steps = steps + 1
        if track is not None:
            sig = track.update(sig, env.descriptor(new), (t > 0) & ~finished)
        samples = jax.tree.map(lambda buf, x: buf.at[slots[t]].set(x), samples, record(new))
        return (new, t + 1, steps, sig, samples), None

    state0 = env.reset()
    samples0 = jax.tree.map(lambda x: jnp.zeros((len(unique) + 1,) + x.shape, x.dtype), record(state0))
    carry = (state0, jnp.int32(0), jnp.int32(0), track.init(env.descriptor(state0)) if track else None, samples0)
    carry, _ = jax.lax.scan(one_step, carry, None, length=env.episode_length,
                            unroll=max(1, min(unroll, env.episode_length)))
    state, _, steps, sig, (points, render_states) = carry
    pick = jnp.asarray(inverse.reshape(-1))
    reward, area = env.reward(state)
    return Rollout(
        descriptor=env.descriptor(state),
        reward=reward,
        area=area,
        points=points[pick],
        render_states=render_states[pick],
        steps=steps,
        signature=track.finish(sig) if track else None,
    )


class _SignatureTrack:
    """The online signature of a rollout: the levels and the last path point in the scan carry."""

    def __init__(self, env: Env, spec: PathSignature):
        from qdjax import signatures  # the mathematics lives with the descriptor spaces

        self.sg, self.spec = signatures, spec
        self.dim = len(env.descriptor_low) + int(spec.time)
        t = env.episode_length
        self.dt = (t + 1) / ((t - 1) * t) if t > 1 else 0.0  # linspace(0, T + 1, T)[1] / T

    def init(self, start_point):
        return self.sg.signature_init(self.dim, self.spec.depth), start_point

    def update(self, carry, point, active):
        """One more path point; `active` False (the first point, or after the end) adds nothing."""
        levels, prev = carry
        increment = point - prev
        if self.spec.time:
            increment = jnp.concatenate([increment, jnp.full((1,), self.dt, increment.dtype)])
        increment = jnp.where(active, increment, 0.0)
        return self.sg.signature_update(levels, increment, self.spec.depth), point

    def finish(self, carry):
        levels, _ = carry
        if self.spec.log:
            return self.sg.signature_to_log(levels, self.spec.depth)
        return self.sg.signature_flatten(levels)


def accelerator_unroll(env: Env) -> int:
    """The env's rollout unroll on an accelerator: its `accelerator_unroll`, else 1."""
    return int(getattr(env, "accelerator_unroll", 1))


def evaluate(env: Env, genomes, n_samples: int = 1, with_render: bool = False, unroll: int = 1,
             rounding: str = "ceil", indices: tuple[int, ...] | None = None,
             signature: PathSignature | None = None, fused: bool | None = None) -> Rollout:
    """Roll out a batch of genomes (B, genome_size) in one call; jit it or call it inside a jitted step.

    `fused` picks the fused Pallas rollout (`envs.kernels`): None (default) uses it on a GPU for
    the default HardMaze, CollectBall, Curling or Billiard without a signature, unless the env's
    `fused` setting is false; False never; True whenever the env is supported (interpreted,
    slowly, off a GPU). Either way the result is the same Rollout, to float rounding. On a GPU a
    kernel that does not lower raises `envs.kernels.FusedKernelError`, naming the opt-out."""
    chex.assert_rank(genomes, 2)  # checked while tracing: a wrong shape names itself, not a scan error
    chex.assert_axis_dimension(genomes, 1, env.controller.genome_size)
    from envs import kernels  # imports envs.hardmaze, which imports this module

    if kernels.use_fused(env, fused, with_render, signature):
        if indices is None:
            indices = sample_indices(env.episode_length, n_samples, rounding)
        on_gpu = jax.default_backend() == "gpu"
        if on_gpu:
            kernels.check_lowers(env, int(genomes.shape[0]), tuple(int(i) for i in indices), bool(with_render))
        return kernels.fused_rollout(env, genomes, indices, with_render=with_render, interpret=not on_gpu)
    return jax.vmap(lambda g: rollout(env, g, n_samples, with_render, unroll, rounding, indices, signature))(genomes)


def render_frames(env: Env, render_states):
    """Frames (..., 64, 64, 3) for render states (..., R), rendered on demand."""
    flat = render_states.reshape((-1, render_states.shape[-1]))
    frames = jax.vmap(env.render)(flat)
    return frames.reshape(render_states.shape[:-1] + frames.shape[1:])
