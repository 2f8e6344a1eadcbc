"""Tasks: what a search evaluates, and the built-in environments as tasks.

A task is any object with
- `genome_size: int` and `descriptor_low`, `descriptor_high` (the bounds of its ground-truth
  descriptor, over which coverage is counted on a 50x50 grid);
- optionally `n_areas: int` (reward areas; 0 when absent): an outcome's `area` says which area
  paid its reward (-1: none), for the per-area metrics and SERENE's budget split;
- `evaluate(genomes, key) -> Outcome` for a batch (B, genome_size), pure and jit-able, so that a
  whole search step compiles into one program. A simulator outside JAX needs no `evaluate`: it
  drives the search through `ask`/`tell` instead.
Descriptor spaces that need more than the final point ask for it through `Needs`: K points
along the trajectory (`Outcome.points`, NS_multi) or the render states of K frames
(`Outcome.render_states` plus `task.render(render_state) -> (64, 64, 3)` and
`task.render_state_size`, the learned spaces). A task with a `with_needs(needs)` method is told
what to record. The built-in environments become tasks through `EnvTask`, whose `evaluate` is
`envs.base.evaluate`: a `vmap` over genomes of a `lax.scan` over time steps.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs import base as env_base


@flax.struct.dataclass
class Outcome:
    """What the evaluation of a batch of B genomes returns."""

    descriptor: Any  # (B, D) ground-truth descriptor of the final state, inside the task's bounds
    reward: Any  # (B,) reward of the episode (0 for none)
    area: Any  # (B,) int: the reward area that paid it, -1 for none
    points: Any = None  # (B, K, D) ground-truth descriptors at K times along the trajectory
    render_states: Any = None  # (B, K, R) what the K frames are drawn from (learned spaces)
    signature: Any = None  # (B, n) the path signature of the trajectory (signature spaces)


@dataclasses.dataclass(frozen=True)
class Needs:
    """What a descriptor space needs from an evaluation beyond the final point."""

    points: int = 0  # ground-truth points along the trajectory
    frames: int = 0  # render states of frames along the trajectory
    rounding: str = "ceil"  # sample times round(linspace(0, T-1, K+1)[1:]): ceil (STAX) or floor (NS_multi)
    signature: env_base.PathSignature | None = None  # the path signature, computed inside the rollout

    @property
    def samples(self) -> int:
        return max(self.points, self.frames, 1)


class Task(Protocol):
    genome_size: int
    descriptor_low: tuple[float, ...]
    descriptor_high: tuple[float, ...]

    def evaluate(self, genomes, key) -> Outcome: ...


@dataclasses.dataclass(frozen=True)
class EnvTask:
    """A built-in environment (an `envs.base.Env`) as a task: its rollout records what `needs`
    asks for; `unroll` env steps run per iteration of the compiled time loop."""

    env: Any
    needs: Needs = Needs()
    unroll: int = 1

    @property
    def genome_size(self) -> int:
        return self.env.controller.genome_size

    @property
    def descriptor_low(self):
        return self.env.descriptor_low

    @property
    def descriptor_high(self):
        return self.env.descriptor_high

    @property
    def n_areas(self) -> int:
        return len(self.env.reward_radii)

    @property
    def render_state_size(self) -> int:
        return self.env.render_state_size

    def render(self, render_state):
        return self.env.render(render_state)

    def evaluate(self, genomes, key=None) -> Outcome:
        r = env_base.evaluate(self.env, genomes, n_samples=self.needs.samples, with_render=self.needs.frames > 0,
                              unroll=self.unroll, rounding=self.needs.rounding, signature=self.needs.signature)
        return Outcome(descriptor=r.descriptor, reward=r.reward, area=r.area, points=r.points,
                       render_states=r.render_states if self.needs.frames else None, signature=r.signature)


def is_env(obj) -> bool:
    """Whether obj is a built-in style environment (reset/step/controller) rather than a task."""
    return all(hasattr(obj, a) for a in ("reset", "step", "observe", "controller"))


def n_areas(task) -> int:
    """The task's reward areas: its `n_areas`, 0 when it has none."""
    return int(getattr(task, "n_areas", 0))


def compiler_options(task) -> dict | None:
    """XLA options that the task's environment asks its programs to be compiled with (an env's
    optional `compiler_options()`, e.g. kuka_push on a CPU), or None."""
    env = getattr(task, "env", task)
    return (env.compiler_options() if hasattr(env, "compiler_options") else None) or None


def as_task(task, needs: Needs, unroll: int = 1):
    """The task a search evaluates: an environment wrapped in an EnvTask, a task told its needs
    (`with_needs`), or the task itself; checked for what the needs require."""
    if is_env(task):
        return EnvTask(task, needs, unroll)
    if hasattr(task, "with_needs"):
        task = task.with_needs(needs)
    for attr in ("genome_size", "descriptor_low", "descriptor_high"):
        if not hasattr(task, attr):
            raise ValueError(f"task {type(task).__name__} has no {attr!r}; a task needs genome_size, descriptor_low, "
                             "descriptor_high and evaluate(genomes, key) (see qdjax.task)")
    size = task.genome_size
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"task {type(task).__name__}.genome_size={size!r}: must be an integer >= 1")
    areas = getattr(task, "n_areas", 0)
    if isinstance(areas, bool) or not isinstance(areas, (int, np.integer)) or areas < 0:
        raise ValueError(f"task {type(task).__name__}.n_areas={areas!r}: must be an integer >= 0 (or absent: 0)")
    if hasattr(task, "evaluate") and not callable(task.evaluate):
        raise ValueError(f"task {type(task).__name__}.evaluate is not callable: it must be evaluate(genomes, key) "
                         "-> Outcome (or absent, for a task driven by ask/tell)")
    if len(task.descriptor_low) != len(task.descriptor_high) or not all(
            lo < hi for lo, hi in zip(task.descriptor_low, task.descriptor_high)):
        raise ValueError(f"task descriptor bounds {task.descriptor_low} .. {task.descriptor_high}: need one (low < high) "
                         "pair per dimension")
    if needs.frames and not (hasattr(task, "render") and hasattr(task, "render_state_size")):
        raise ValueError(f"task {type(task).__name__}: a learned descriptor needs render(render_state) and "
                         "render_state_size, and outcomes with render_states")
    return task


def outcome_shapes(task, needs: Needs) -> Outcome:
    """One unbatched outcome of zeros, shaped as the task's outcomes are."""
    d = len(task.descriptor_low)
    return Outcome(
        descriptor=jnp.zeros((d,), jnp.float32), reward=jnp.float32(0), area=jnp.int32(-1),
        points=jnp.zeros((needs.points, d), jnp.float32) if needs.points else None,
        render_states=jnp.zeros((needs.frames, task.render_state_size), jnp.float32) if needs.frames else None,
        signature=jnp.zeros((signature_terms(task, needs),), jnp.float32) if needs.signature else None)


def signature_terms(task, needs: Needs) -> int:
    """Numbers in the path signature the needs ask for (of the task's descriptor path)."""
    from qdjax import signatures

    spec = needs.signature
    d = len(task.descriptor_low) + int(spec.time)
    size = signatures.log_signature_size if spec.log else signatures.signature_size
    return size(d, spec.depth)


def check_outcome(task, needs: Needs, outcome: Outcome, n: int) -> Outcome:
    """Validate an outcome of n evaluations handed to `tell` (host side) and return it as
    float32/int32 arrays; every problem names the field and the expected shape."""
    if not isinstance(outcome, Outcome):
        raise ValueError(f"tell expects a qdjax.task.Outcome, got {type(outcome).__name__}")
    d = len(task.descriptor_low)
    expected = {"descriptor": (n, d), "reward": (n,), "area": (n,)}
    if needs.points:
        expected["points"] = (n, needs.points, d)
    if needs.frames:
        expected["render_states"] = (n, needs.frames, task.render_state_size)
    if needs.signature:
        expected["signature"] = (n, signature_terms(task, needs))
    fields = {}
    for name, shape in expected.items():
        value = getattr(outcome, name)
        if value is None:
            raise ValueError(f"outcome.{name} is missing: this search needs it with shape {shape}")
        value = np.asarray(value)
        if value.shape != shape:
            raise ValueError(f"outcome.{name} has shape {value.shape}, expected {shape} (one row per asked genome)")
        if name != "area" and not np.all(np.isfinite(value)):
            raise ValueError(f"outcome.{name} holds NaN or infinite values")
        fields[name] = jnp.asarray(value, jnp.int32 if name == "area" else jnp.float32)
    area = np.asarray(fields["area"])
    if np.any((area < -1) | (area >= n_areas(task))):
        raise ValueError(f"outcome.area must lie in -1 .. {n_areas(task) - 1} (the task has {n_areas(task)} reward areas)")
    return Outcome(**fields)


def pad_outcome(outcome: Outcome, size: int) -> Outcome:
    """The outcome of the first rows padded with zeros to `size` rows (masked-out evaluations)."""
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.zeros((size - x.shape[0],) + x.shape[1:], x.dtype)]),
                        outcome)


@dataclasses.dataclass(frozen=True)
class ResetStepTask:
    """A task from a brax/MJX-style environment: pure `reset(key) -> state` and
    `step(state, action) -> state`, where a state may carry `obs` and `done` (brax's
    `State(pipeline_state, obs, reward, done, ...)` does). A genome is decoded by `policy`:
    `policy.genome_size`, `policy.decode(genome)` and `policy(params, obs, t) -> action` (e.g.
    `envs.controllers.MLPController`). An episode runs `episode_length` steps (frozen once
    `done`); `descriptor(state)` maps the final state into [descriptor_low, descriptor_high] and
    `reward(state) -> (reward, area)` scores it (no reward when absent). Every episode resets
    with the same key (`reset_seed`), so a genome always gets the same outcome, as in the
    thesis' environments. The rollout is a `vmap` over genomes of a `lax.scan` over steps, like
    the built-in environments'."""

    reset: Any
    step: Any
    policy: Any
    descriptor: Any
    descriptor_low: tuple[float, ...]
    descriptor_high: tuple[float, ...]
    episode_length: int
    reward: Any = None
    n_areas: int = 0
    reset_seed: int = 0

    @property
    def genome_size(self) -> int:
        return self.policy.genome_size

    def _episode(self, genome):
        params = self.policy.decode(genome)

        def one_step(carry, t):
            state, done = carry
            new = self.step(state, self.policy(params, state.obs, t))
            new = jax.tree.map(lambda a, b: jnp.where(done, a, b), state, new)  # a finished episode stands still
            return (new, done | jnp.asarray(getattr(new, "done", False), bool)), None

        state0 = self.reset(jax.random.key(self.reset_seed))
        (state, _), _ = jax.lax.scan(one_step, (state0, jnp.asarray(getattr(state0, "done", False), bool)),
                                     jnp.arange(self.episode_length))
        reward, area = self.reward(state) if self.reward is not None else (jnp.float32(0), jnp.int32(-1))
        return self.descriptor(state), jnp.asarray(reward, jnp.float32), jnp.asarray(area, jnp.int32)

    def evaluate(self, genomes, key=None) -> Outcome:
        d, r, a = jax.vmap(self._episode)(genomes)
        return Outcome(descriptor=d, reward=r, area=a)
