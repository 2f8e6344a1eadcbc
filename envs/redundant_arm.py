"""Redundant arm (Loviken & Hemion), as used by SERENE/STAX, re-written in jax.numpy.

This module owns the arm: its kinematics, its integration, the rules that end an episode early, its
observation, its reward rule and its rendering. The defaults are what the authors' code does
(GPaolo/SERENE environments/assets/gym_redarm/envs/arm_env.py, the ArmEnv that made the published
figures), except the reward rule, which is the thesis text's. The thesis says only that a policy
runs 100 steps "or until the arm collides either with the wall or itself" and that the reward is
given if the end effector reaches an area; the rest is the code's. The other rules (the code's
reward rule, and qdjax's own choices up to b8ffdbd) stay reachable as fields of the env, strings
checked in `__post_init__` (CHOICES lists them, the default first):

- `integration`: "code" (default), per sub-step q += w dt + a dt^2 / 2, w += a dt / 2 (arm_env.py
  step: angle_next = a/2 dt^2 + w dt + q, w = (angle_next - q) / dt, so half the acceleration
  reaches the velocity); "euler", semi-implicit Euler w += a dt, q += w dt (qdjax up to b8ffdbd).
- `speed_rule`: "code" (default), a sub-step is illegal when |ee' - ee| / 2 + w_19 > 1, ee and ee'
  the end effector before and after it, w_19 the signed velocity of the last joint before it
  (arm_env.py isLegal, TEST 1: the norm over update_steps = 2, plus joint_speeds[-1]). |w_19|
  grows by at most dt / 2 a sub-step, so it stays within 0.995 over the 200 sub-steps of an
  episode: the rule fires only for a last joint pushed at nearly +1 throughout and a fast end
  effector, practically never. "ee_speed", illegal when |ee' - ee| / dt > 1, the end effector faster
  than 1 (qdjax up to b8ffdbd; no speed rule is in the text).
- `self_collision`: "l1" (default), |dx| + |dy| < 0.95 L for any two of the 21 joint points
  (arm_env.py TEST 3: its loop over the points sorted by x, which stops once dx > 0.95 L, visits
  every pair that can collide; adjacent points are included, but they are L apart and an L1
  distance is never below the Euclidean one, so they never collide); "euclidean",
  |p_i - p_j| < 0.95 L over the pairs |i - j| >= 2 (qdjax up to b8ffdbd).
- `observation`: "angle" (default), q / pi unwrapped (arm_env.py get_state: 2 (q / 2 pi + 1/2) - 1);
  "wrapped", wrap(q) / pi in [-1, 1) (qdjax up to b8ffdbd).
- `reward_rule`: "end" (default, the text and SPEC.md), paid for the final end-effector position at
  every episode end, early or not; "early_stop", the code's, paid only when the episode ends on an
  illegal sub-step or at the code's max_Steps = 250 (`done = stopped or ts >= max_Steps`; reward
  only if done), which the 100-step episodes of STAX's loop never reach.

The rest is common to every setting. A planar chain of 20 segments of length L = 0.05 is fixed at
(0.5, 0.5) in the arena [0, 1)^2 (y up; rendered with row 0 at y = 1); the absolute angle of
segment i is pi/2 + sum_{j<=i} q_j, so q = 0 points the arm straight up. It starts in the spiral
q = linspace(4 pi/20, pi/20, 20) at rest (end effector (0.30647, 0.69174)); an action is a joint
acceleration clipped to [-1, 1] (the network's outputs already are; the code does not clip),
integrated over 2 sub-steps of dt = 0.01. A sub-step is illegal, and ends the episode with the arm
in its last legal configuration at rest (`done` True, `t` counting the step that ended it), when it
breaks the speed rule, any of the 21 joint points (base to end effector) leaves [0, 1)^2 or lies
strictly inside one of the four walls (x, y, w, h) = (0.49, 0, 0.02, 0.2), (0.49, 0.8, 0.02, 0.2),
(0, 0.49, 0.2, 0.02), (0.8, 0.49, 0.2, 0.02) (x < p_x < x + w and y < p_y < y + h, as in the code;
qdjax up to b8ffdbd counted the faces in, a difference of measure zero, not kept), or the
self-collision rule fires. Either self-collision rule bounds each of the joints 1..19, through the
points on either side of it (2 L cos(q_i / 2) apart): Euclidean |q_i| < 2 acos(0.475) ~ 123
degrees; L1 (which fires less) between that, when those two points lie along an axis, and
2 acos(0.475 / sqrt 2) ~ 141 degrees, along a diagonal. Episodes last 100 steps; the 20-5-5-20
network (genome 228) reads the observation. The reward areas (0.25, 0.25), (0.85, 0.85),
(0.25, 0.90), radius 0.05, pay (R - d) / R in the first area containing the end effector; the
ground-truth descriptor is the final end-effector position, in (0, 0)-(1, 1).

With the defaults, the 1,000 random genomes of shared/data/original_outcomes/redundant_arm.npz end
as in the authors' ArmEnv: the same steps, early flag and rule for every genome, final positions
within 1.5e-6 (tests/test_redundant_arm_original.py).
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs import render2d
from envs.base import area_reward
from envs.controllers import MLPController
from envs.geometry import Walls, walls_from_segments

N_JOINTS = 20
SEGMENT_LENGTH = 0.05
BASE = (0.5, 0.5)
DT = 0.01
N_SUBSTEPS = 2
MAX_EE_SPEED = 1.0  # both speed rules' threshold (the code's max_update_speed)
SELF_COLLISION_FACTOR = 0.95  # two joint points closer than this x segment length collide
CODE_MAX_STEPS = 250  # the code's max_Steps: reward_rule "early_stop" also pays at this step
#: Axis-aligned walls (x, y, w, h): a point p is inside when x < p_x < x + w and y < p_y < y + h.
WALL_RECTS = np.array(
    [(0.49, 0.0, 0.02, 0.2), (0.49, 0.8, 0.02, 0.2), (0.0, 0.49, 0.2, 0.02), (0.8, 0.49, 0.2, 0.02)],
    np.float32,
)
#: Order of the verdicts of `violations`.
RULES = ("speed", "arena", "wall", "self_collision")
#: The settings (env fields) and their allowed values, the default first.
CHOICES = {
    "integration": ("code", "euler"),
    "speed_rule": ("code", "ee_speed"),
    "self_collision": ("l1", "euclidean"),
    "observation": ("angle", "wrapped"),
    "reward_rule": ("end", "early_stop"),
}


def start_angles() -> np.ndarray:
    return np.linspace(4 * np.pi / 20, np.pi / 20, N_JOINTS).astype(np.float32)


def wrap_angle(q):
    """Angles wrapped to [-pi, pi)."""
    return jnp.mod(q + jnp.pi, 2 * jnp.pi) - jnp.pi


def rect_walls() -> Walls:
    """WALL_RECTS as thick segments along each rectangle's long axis (for the renderer)."""
    segments, half_widths = [], []
    for x, y, w, h in WALL_RECTS.astype(np.float64):
        if h >= w:
            segments.append((x + w / 2, y, x + w / 2, y + h))
            half_widths.append(w / 2)
        else:
            segments.append((x, y + h / 2, x + w, y + h / 2))
            half_widths.append(h / 2)
    return walls_from_segments(segments, half_widths)


# Pairs (i, j) of the 21 joint points tested for self-collision, each pair once: "l1" tests every
# pair (the code's loop over x-sorted points, which breaks once dx > 0.95 L, visits every pair
# that can collide), "euclidean" those with |i - j| >= 2.
_PAIR_MASKS = {
    "l1": np.triu(np.ones((N_JOINTS + 1, N_JOINTS + 1), bool), k=1),
    "euclidean": np.triu(np.ones((N_JOINTS + 1, N_JOINTS + 1), bool), k=2),
}
# Cumulative sums as products with constant triangular matrices: one small GEMM per batch under
# vmap, several times faster on CPU than jnp.cumsum. _CUMSUM_ANGLES: (20,) -> (20,) sums
# sum_{j<=i}; _CUMSUM_POINTS: (20,) segment offsets -> (21,) joint offsets, the base's 0 first.
_CUMSUM_ANGLES = np.triu(np.ones((N_JOINTS, N_JOINTS), np.float32))
_CUMSUM_POINTS = np.concatenate([np.zeros((N_JOINTS, 1), np.float32), _CUMSUM_ANGLES], axis=1)


def _cumsum(v, matrix):
    # HIGHEST: full float32 also where the default matmul precision is lower (TF32 on GPUs).
    return jnp.dot(v, matrix, precision=jax.lax.Precision.HIGHEST)


def joint_xy(q):
    """x and y (..., 21) of the joint points for relative angles q (..., 20), base first."""
    a = jnp.pi / 2 + _cumsum(q, _CUMSUM_ANGLES)
    x = BASE[0] + _cumsum(SEGMENT_LENGTH * jnp.cos(a), _CUMSUM_POINTS)
    y = BASE[1] + _cumsum(SEGMENT_LENGTH * jnp.sin(a), _CUMSUM_POINTS)
    return x, y


def integrate(q, qdot, a, integration: str = "code"):
    """One sub-step of dt from angles q and velocities qdot under accelerations a: (q', qdot')."""
    if integration == "code":
        return q + qdot * DT + a * (0.5 * DT * DT), qdot + a * (0.5 * DT)
    if integration == "euler":
        qdot_new = qdot + a * DT
        return q + qdot_new * DT, qdot_new
    raise ValueError(f"integration={integration!r}: must be one of {CHOICES['integration']}")


def violations_xy(x, y, ee_old, omega_last=0.0, speed_rule: str = "code", self_collision: str = "l1"):
    """Which rules (RULES order) the configuration with joint points x, y (21,), reached in one
    sub-step from an end effector at ee_old (2,) with the last joint turning at omega_last
    (signed, before the sub-step), breaks: (4,) bool. (x and y apart, not (21, 2): a minor axis
    of 2 vectorises badly on CPU.)

    Only the 21 points are tested, as in the code: a segment (0.05 long) can straddle a wall
    (0.02 thick) with both ends outside it. Two non-adjacent segments that cross always have a
    tested pair of end points within L / sqrt(2) < 0.95 L (Euclidean; within L in L1, which can
    miss a crossing), so a crossed posture is mostly caught (one passed through between two
    sub-steps is not)."""
    dx, dy = x[-1] - ee_old[0], y[-1] - ee_old[1]
    if speed_rule == "code":
        speed = jnp.sqrt(dx * dx + dy * dy) / N_SUBSTEPS + omega_last > MAX_EE_SPEED
    elif speed_rule == "ee_speed":
        speed = dx * dx + dy * dy > (MAX_EE_SPEED * DT) ** 2
    else:
        raise ValueError(f"speed_rule={speed_rule!r}: must be one of {CHOICES['speed_rule']}")
    arena = jnp.any((x < 0.0) | (x >= 1.0) | (y < 0.0) | (y >= 1.0))
    r = WALL_RECTS
    xc, yc = x[:, None], y[:, None]
    wall = jnp.any((xc > r[:, 0]) & (xc < r[:, 0] + r[:, 2]) & (yc > r[:, 1]) & (yc < r[:, 1] + r[:, 3]))
    ddx, ddy = x[:, None] - x[None, :], y[:, None] - y[None, :]
    if self_collision == "l1":
        close = jnp.abs(ddx) + jnp.abs(ddy) < SELF_COLLISION_FACTOR * SEGMENT_LENGTH
    elif self_collision == "euclidean":
        close = ddx * ddx + ddy * ddy < (SELF_COLLISION_FACTOR * SEGMENT_LENGTH) ** 2
    else:
        raise ValueError(f"self_collision={self_collision!r}: must be one of {CHOICES['self_collision']}")
    self_collision_hit = jnp.any(_PAIR_MASKS[self_collision] & close)
    return jnp.stack([speed, arena, wall, self_collision_hit])


@flax.struct.dataclass
class ArmState:
    q: jax.Array  # (20,) relative joint angles, unwrapped
    qdot: jax.Array  # (20,) joint velocities
    ee: jax.Array  # (2,) end-effector position of q (cached for the speed rule)
    done: jax.Array  # () bool: an illegal sub-step ended the episode
    t: jax.Array  # () int32: steps simulated, the one that ended the episode included


@dataclasses.dataclass(frozen=True, eq=False)
class RedundantArm:
    name: ClassVar[str] = "redundant_arm"
    episode_length: int = 100
    #: See the module docstring (and CHOICES) for what each value does.
    integration: str = "code"
    speed_rule: str = "code"
    self_collision: str = "l1"
    observation: str = "angle"
    reward_rule: str = "end"

    n_joints: ClassVar[int] = N_JOINTS
    segment_length: ClassVar[float] = SEGMENT_LENGTH
    base: ClassVar[tuple[float, float]] = BASE
    dt: ClassVar[float] = DT
    n_substeps: ClassVar[int] = N_SUBSTEPS
    max_ee_speed: ClassVar[float] = MAX_EE_SPEED
    self_collision_distance: ClassVar[float] = SELF_COLLISION_FACTOR * SEGMENT_LENGTH
    code_max_steps: ClassVar[int] = CODE_MAX_STEPS
    wall_rects: ClassVar[np.ndarray] = WALL_RECTS
    controller: ClassVar[MLPController] = MLPController((N_JOINTS, 5, 5, N_JOINTS))
    descriptor_low: ClassVar[tuple[float, float]] = (0.0, 0.0)
    descriptor_high: ClassVar[tuple[float, float]] = (1.0, 1.0)
    reward_centers: ClassVar[np.ndarray] = np.array([[0.25, 0.25], [0.85, 0.85], [0.25, 0.90]], np.float32)
    reward_radii: ClassVar[np.ndarray] = np.array([0.05, 0.05, 0.05], np.float32)
    render_state_size: ClassVar[int] = 2 * (N_JOINTS + 1)  # the 21 joint points, flattened
    can_terminate: ClassVar[bool] = True
    y_down: ClassVar[bool] = False  # image row 0 is y = 1
    world_size: ClassVar[float] = 1.0
    #: The arm is drawn 3 px wide at 64x64 (a segment is 3.2 px long) so that it stays visible.
    render_half_width: ClassVar[float] = 1.5 / 64

    def __post_init__(self):
        if int(self.episode_length) < 1:
            raise ValueError(f"episode_length={self.episode_length}: must be >= 1")
        for field, allowed in CHOICES.items():
            value = getattr(self, field)
            if not isinstance(value, str) or value not in allowed:
                raise ValueError(
                    f"RedundantArm.{field}={value!r}: must be one of {', '.join(repr(c) for c in allowed)}"
                )
        object.__setattr__(self, "walls", rect_walls())
        object.__setattr__(self, "_background", self.background_image(64))
        object.__setattr__(self, "_grid", render2d.pixel_centers((0.0, 0.0), (1.0, 1.0), 64, y_down=False))

    def background_image(self, size: int = 600) -> np.ndarray:
        """The static scene (size, size, 3); row 0 is y = 1 (y points up). Walls are sampled at
        pixel centres up to 128 px, so that at 64x64 the 1.3-px-wide walls are 2 solid black px."""
        disks = [(tuple(c), float(r), render2d.RED) for c, r in zip(self.reward_centers, self.reward_radii)]
        img = render2d.static_background(self.walls, 1.0, disks, size=size, supersample=1 if size <= 128 else 2)
        return np.ascontiguousarray(img[::-1])  # static_background draws y down

    # ----------------------------------------------------------------------------------------
    # Kinematics and rules

    def joint_points(self, q):
        """The 21 joint points (..., 21, 2), base first, end effector last."""
        return jnp.stack(joint_xy(q), axis=-1)

    def violations(self, points, ee_old, omega_last=0.0):
        """Which rules (RULES order) joint points (21, 2) break, reached in one sub-step from an end
        effector at ee_old with the last joint turning at omega_last (before the sub-step; only
        speed_rule "code" reads it): (4,) bool, under this env's speed and self-collision rules."""
        return violations_xy(
            points[:, 0], points[:, 1], jnp.asarray(ee_old), omega_last, self.speed_rule, self.self_collision
        )

    def make_state(self, q, qdot=None) -> ArmState:
        """A running state at angles q (velocities qdot, default 0)."""
        q = jnp.asarray(q, jnp.float32)
        qdot = jnp.zeros_like(q) if qdot is None else jnp.asarray(qdot, jnp.float32)
        return ArmState(q, qdot, self.joint_points(q)[-1], jnp.bool_(False), jnp.int32(0))

    # ----------------------------------------------------------------------------------------
    # Env protocol

    def reset(self) -> ArmState:
        return self.make_state(start_angles())

    def step(self, state: ArmState, action, t=None) -> ArmState:
        """One step of N_SUBSTEPS sub-steps; stops at the first illegal one, keeping the last legal
        configuration at rest. A done state is returned unchanged."""
        a = jnp.clip(action, -1.0, 1.0)
        q, qdot, ee = state.q, state.qdot, state.ee
        running = ~state.done
        for _ in range(N_SUBSTEPS):
            q_new, qdot_new = integrate(q, qdot, a, self.integration)
            x, y = joint_xy(q_new)
            legal = ~jnp.any(violations_xy(x, y, ee, qdot[-1], self.speed_rule, self.self_collision))
            take = running & legal
            stop = running & ~legal
            q = jnp.where(take, q_new, q)
            qdot = jnp.where(take, qdot_new, jnp.where(stop, 0.0, qdot))
            ee = jnp.where(take, jnp.stack([x[-1], y[-1]]), ee)
            running = take
        return ArmState(q, qdot, ee, state.done | ~running, state.t + (~state.done).astype(jnp.int32))

    def observe(self, state: ArmState):
        q = wrap_angle(state.q) if self.observation == "wrapped" else state.q
        return q / jnp.pi

    def done(self, state: ArmState):
        return state.done

    def descriptor(self, state: ArmState):
        return state.ee

    def reward(self, state: ArmState):
        """(reward, area) for the end effector; under reward_rule "early_stop" (0, -1) unless the
        episode ended on an illegal sub-step or has run the code's max_Steps."""
        reward, area = area_reward(state.ee, self.reward_centers, self.reward_radii)
        if self.reward_rule == "early_stop":
            paid = state.done | (state.t >= CODE_MAX_STEPS)
            reward, area = jnp.where(paid, reward, 0.0), jnp.where(paid, area, -1)
        return reward, area

    def render_state(self, state: ArmState):
        return self.joint_points(state.q).reshape(-1)

    def render(self, render_state):
        points = render_state.reshape(N_JOINTS + 1, 2)
        pixel = 1.0 / self._background.shape[0]
        grid = jnp.asarray(self._grid)
        capsule = lambda a, b: render2d.capsule(grid, a, b, self.render_half_width, pixel)
        cov = jax.vmap(capsule)(points[:-1], points[1:])  # (20, 64, 64), one per segment
        return render2d.paint(jnp.asarray(self._background), jnp.max(cov, axis=0), render2d.BLACK)

