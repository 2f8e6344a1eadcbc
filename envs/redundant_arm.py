"""Redundant arm (Loviken & Hemion), as used by SERENE/STAX, re-written in jax.numpy.

This module owns the arm's kinematics, its integration, the rules that end an episode early and
its rendering. A planar chain of 20 segments of length 0.05 is fixed at (0.5, 0.5) in the arena
[0, 1)^2 (y up; rendered with row 0 at y = 1); the absolute angle of segment i is
pi/2 + sum_{j<=i} q_j, so q = 0 points the arm straight up. It starts in the spiral
q = linspace(4 pi/20, pi/20, 20) at rest (end effector (0.30647, 0.69174)); an action is a joint
acceleration clipped to [-1, 1], integrated over 2 sub-steps of dt = 0.01 by semi-implicit Euler
(qdot += a dt; q += qdot dt). A sub-step is illegal, and ends the episode with the arm in its last
legal configuration at rest (`done` True, `t` counting the step that ended it), when the end
effector moves faster than 1, any of the 21 joint points (base to end effector) leaves [0, 1)^2 or
lies in one of the four walls (x, y, w, h) = (0.49, 0, 0.02, 0.2), (0.49, 0.8, 0.02, 0.2),
(0, 0.49, 0.2, 0.02), (0.8, 0.49, 0.2, 0.02), or two joint points not adjacent along the chain are
closer than 0.95 segment lengths (points two apart included: this bounds each of the joints
1..19 to |q| < 2 acos(0.475) ~ 123 degrees). Episodes last 100 steps; the 20-5-5-20 network
(genome 228) reads wrap(q)/pi. The reward areas (0.25, 0.25), (0.85, 0.85), (0.25, 0.90),
radius 0.05, pay (R - d) / R for the final end-effector position whether the episode ended early
or not (the original paid only on early ends, a quirk not kept); the ground-truth descriptor is
the final end-effector position, in (0, 0)-(1, 1).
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
MAX_EE_SPEED = 1.0
SELF_COLLISION_FACTOR = 0.95  # two non-adjacent joint points closer than this x segment length collide
#: Axis-aligned walls (x, y, w, h): a point p is inside when x <= p_x <= x + w and y <= p_y <= y + h.
WALL_RECTS = np.array(
    [(0.49, 0.0, 0.02, 0.2), (0.49, 0.8, 0.02, 0.2), (0.0, 0.49, 0.2, 0.02), (0.8, 0.49, 0.2, 0.02)],
    np.float32,
)
#: Order of the verdicts of `violations`.
RULES = ("speed", "arena", "wall", "self_collision")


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


# Pairs (i, j) of the 21 joint points tested for self-collision: |i - j| >= 2, each pair once.
_PAIR_MASK = np.triu(np.ones((N_JOINTS + 1, N_JOINTS + 1), bool), k=2)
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


def violations_xy(x, y, ee_old):
    """Which rules (RULES order) the configuration with joint points x, y (21,), reached in one
    sub-step from an end effector at ee_old (2,), breaks: (4,) bool. (x and y apart, not (21, 2):
    a minor axis of 2 vectorises badly on CPU.)

    Only the 21 points are tested, as in the spec: a segment (0.05 long) can straddle a wall
    (0.02 thick) with both ends outside it. Two non-adjacent segments that cross always have a
    tested pair of end points within L / sqrt(2) < 0.95 L, so a crossed posture is caught (one
    passed through between two sub-steps is not)."""
    dx, dy = x[-1] - ee_old[0], y[-1] - ee_old[1]
    speed = dx * dx + dy * dy > (MAX_EE_SPEED * DT) ** 2
    arena = jnp.any((x < 0.0) | (x >= 1.0) | (y < 0.0) | (y >= 1.0))
    r = WALL_RECTS
    xc, yc = x[:, None], y[:, None]
    wall = jnp.any((xc >= r[:, 0]) & (xc <= r[:, 0] + r[:, 2]) & (yc >= r[:, 1]) & (yc <= r[:, 1] + r[:, 3]))
    d2 = (x[:, None] - x[None, :]) ** 2 + (y[:, None] - y[None, :]) ** 2
    self_collision = jnp.any(_PAIR_MASK & (d2 < (SELF_COLLISION_FACTOR * SEGMENT_LENGTH) ** 2))
    return jnp.stack([speed, arena, wall, self_collision])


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

    n_joints: ClassVar[int] = N_JOINTS
    segment_length: ClassVar[float] = SEGMENT_LENGTH
    base: ClassVar[tuple[float, float]] = BASE
    dt: ClassVar[float] = DT
    n_substeps: ClassVar[int] = N_SUBSTEPS
    max_ee_speed: ClassVar[float] = MAX_EE_SPEED
    self_collision_distance: ClassVar[float] = SELF_COLLISION_FACTOR * SEGMENT_LENGTH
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

    def violations(self, points, ee_old):
        """Which rules (RULES order) joint points (21, 2) break, reached in one sub-step from an end
        effector at ee_old: (4,) bool."""
        return violations_xy(points[:, 0], points[:, 1], jnp.asarray(ee_old))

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
            qdot_new = qdot + a * DT
            q_new = q + qdot_new * DT
            x, y = joint_xy(q_new)
            legal = ~jnp.any(violations_xy(x, y, ee))
            take = running & legal
            stop = running & ~legal
            q = jnp.where(take, q_new, q)
            qdot = jnp.where(take, qdot_new, jnp.where(stop, 0.0, qdot))
            ee = jnp.where(take, jnp.stack([x[-1], y[-1]]), ee)
            running = take
        return ArmState(q, qdot, ee, state.done | ~running, state.t + (~state.done).astype(jnp.int32))

    def observe(self, state: ArmState):
        return wrap_angle(state.q) / jnp.pi

    def done(self, state: ArmState):
        return state.done

    def descriptor(self, state: ArmState):
        return state.ee

    def reward(self, state: ArmState):
        return area_reward(state.ee, self.reward_centers, self.reward_radii)

    def render_state(self, state: ArmState):
        return self.joint_points(state.q).reshape(-1)

    def render(self, render_state):
        points = render_state.reshape(N_JOINTS + 1, 2)
        pixel = 1.0 / self._background.shape[0]
        grid = jnp.asarray(self._grid)
        capsule = lambda a, b: render2d.capsule(grid, a, b, self.render_half_width, pixel)
        cov = jax.vmap(capsule)(points[:-1], points[1:])  # (20, 64, 64), one per segment
        return render2d.paint(jnp.asarray(self._background), jnp.max(cov, axis=0), render2d.BLACK)

