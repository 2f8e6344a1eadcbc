"""The fused CollectBall rollout: the default CollectBall's whole episode in one Pallas call (issue #16).

This module owns CollectBall's `Model` for `envs.kernels.launch` (which runs it as the HardMaze
kernel runs the maze: one Triton program per block of genomes, a `fori_loop` over the steps) and
the vector form of its light sensors. Per robot the carry holds the pose, the 3 lasers, 2 bumpers
and 4 binary light sensors of the last step, and the 6 balls unrolled as [block] vectors: x, y,
status (on the floor, held, collected) and the code's dict order (a dropped ball re-inserted
last = the largest order plus one; the grab takes the reachable ball of least order). A step
follows `CollectBall.step` with the default settings (light_sensors="binary",
light_order="code", heading_units="radians", grab_rule="code", collision="pixel",
lasers="pixel") operation for operation: move (the shared `contacts`), the lights at the new pose
against the balls as they were (`lights`, libfastsim's get_activated with line of sight by the
slab test of `envs.geometry.ray_distance`, each wall unrolled as scalar constants and the robot's
wall-frame coordinates shared by all targets), then the release or grab at the previous position,
then the shared `lasers`. The final statuses come out of the kernel; the reward, area and
descriptors are the env's own functions of them. Any other setting falls back to the jnp rollout
(`supported`).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import fastsim
from envs.base import Rollout
from envs.controllers import MLPController
from envs.geometry import Walls
from envs.kernels import Tables, contacts, lasers, launch, mlp, rollout_of, start_state, start_vector

_INT_MAX = int(np.iinfo(np.int32).max)


def supported(env) -> bool:
    """Whether the fused kernel implements `env`: a CollectBall (or a subclass that moves the
    balls or the start but keeps CollectBall's step and senses) with every setting at its
    default and the 10-5-5-3 `MLPController` layout (lasers, bumpers, 4 lights, holding in;
    two wheels and the grab out)."""
    from envs.collectball import CHOICES, CollectBall

    if not isinstance(env, CollectBall) or env.can_terminate:
        return False
    if any(getattr(env, field) != valid[0] for field, valid in CHOICES.items()):
        return False
    own = all(getattr(type(env), f) is getattr(CollectBall, f) for f in ("step", "observe", "_lights", "_lasers"))
    ctrl = env.controller
    n_in = len(env.robot.laser_angles_deg) + 2 + sum(len(a) for a in env.light_angles) + 1
    return (own and isinstance(ctrl, MLPController) and ctrl.layer_sizes[0] == n_in
            and ctrl.layer_sizes[-1] == 3)


_TINY = np.float32(1e-9)  # geometry.ray_distance's floor on a direction's component


def _wall_frames(walls: Walls, x: jax.Array, y: jax.Array) -> list[tuple]:
    """Per wall: (ax, ay) (float32 scalars) and the point's slab offsets in its frame,
    (-hl - u, hl - u, -hw - v, hw - v) with (u, v) as `envs.geometry._local` computes them.
    They depend on the point alone, so every target's line of sight shares them."""
    frames = []
    for cx, cy, ax, ay, hl, hw in walls.rows():
        ax, ay, hl, hw = (np.float32(v) for v in (ax, ay, hl, hw))
        rx, ry = x - np.float32(cx), y - np.float32(cy)
        u, v = rx * ax + ry * ay, ry * ax - rx * ay
        frames.append(((ax, ay), (-hl - u, hl - u, -hw - v, hw - v)))
    return frames


def _inverse(d: jax.Array) -> jax.Array:
    """1 / d with |d| < 1e-9 read as 1e-9, as geometry.ray_distance guards its slabs."""
    return 1.0 / jnp.where(jnp.abs(d) < _TINY, _TINY, d)


def ray_distance(frames: list[tuple], cos_a: jax.Array, sin_a: jax.Array, max_range: jax.Array) -> jax.Array:
    """`envs.geometry.ray_distance` from the point whose wall frames are `frames` (`_wall_frames`),
    the walls unrolled: the same slab test, in the same operations. Where a wall's axis is
    (1, 0) or (0, 1) (all of CollectBall's), its direction components are cos_a, sin_a or
    -cos_a: their reciprocals are computed once for all walls instead of two divisions per wall
    (bitwise the same: x * 1 + y * 0 is x but for the sign of a zero, which the 1e-9 floor
    erases, and 1 / -c = -(1 / c) where |c| >= 1e-9)."""
    inv_cos, inv_sin = _inverse(cos_a), _inverse(sin_a)
    best = None
    for (ax, ay), (lo_u, hi_u, lo_v, hi_v) in frames:
        if (ax, ay) == (1.0, 0.0):
            inv_u, inv_v = inv_cos, inv_sin
        elif (ax, ay) == (0.0, 1.0):  # du = sin_a, dv = -cos_a
            inv_u, inv_v = inv_sin, jnp.where(jnp.abs(cos_a) < _TINY, inv_cos, -inv_cos)
        else:
            inv_u, inv_v = _inverse(cos_a * ax + sin_a * ay), _inverse(sin_a * ax - cos_a * ay)
        tu1, tu2 = lo_u * inv_u, hi_u * inv_u
        tv1, tv2 = lo_v * inv_v, hi_v * inv_v
        t_near = jnp.maximum(jnp.minimum(tu1, tu2), jnp.minimum(tv1, tv2))
        t_far = jnp.minimum(jnp.maximum(tu1, tu2), jnp.maximum(tv1, tv2))
        near = jnp.maximum(t_near, 0.0)
        t = jnp.where(t_far >= near, near, max_range)
        best = t if best is None else jnp.minimum(best, t)  # min is exact: any order gives the same
    return jnp.minimum(best, max_range)


def lights(frames: list[tuple], x: jax.Array, y: jax.Array, theta: jax.Array, targets: list[tuple],
           angles_deg: tuple[float, ...], aperture_deg: float) -> list[jax.Array]:
    """`fastsim.light_activated` for vectors of poses: one float32 reading (N,) per sensor axis
    (`angles_deg`), 1 where some target (tx, ty, on) of `targets` (vectors or scalars; `on` a
    bool vector or True) lies strictly inside the aperture in line of sight. `frames` are the
    robot position's wall frames (`_wall_frames`), shared by all targets."""
    sensors = []
    for angle in angles_deg:
        lo = math.remainder(math.radians(angle - aperture_deg / 2), 2 * math.pi)
        hi = math.remainder(math.radians(angle + aperture_deg / 2), 2 * math.pi)
        if lo >= hi:  # a wrapping aperture sees nothing, as in libfastsim
            sensors.append(None)
            continue
        a = theta + np.float32((lo + hi) / 2)
        sensors.append((jnp.cos(a), jnp.sin(a), np.float32(math.cos((hi - lo) / 2))))
    seen = [jnp.zeros(jnp.shape(x), bool) for _ in angles_deg]
    for tx, ty, on in targets:
        dx, dy = tx - x, ty - y
        d = jnp.sqrt(dx * dx + dy * dy)
        inv = 1.0 / jnp.maximum(d, np.float32(1e-6))
        visible = (ray_distance(frames, dx * inv, dy * inv, d) >= d) & on
        centre = d == 0  # bearing atan2(0, 0) = 0: the direction (1, 0)
        ux, uy, dd = jnp.where(centre, 1.0, dx), jnp.where(centre, 0.0, dy), jnp.where(centre, 1.0, d)
        for k, sensor in enumerate(sensors):
            if sensor is not None:
                cos_a, sin_a, cos_half = sensor
                seen[k] = seen[k] | (visible & (ux * cos_a + uy * sin_a > dd * cos_half))
    return [s.astype(jnp.float32) for s in seen]


@dataclasses.dataclass(frozen=True, eq=False)
class BallModel:
    """CollectBall's episode. The carry is a dict of [block] vectors: x, y, theta, lasers (3),
    bumpers (2), lights (4), and per ball bx, by (float32), status and order (int32)."""

    env: Any
    #: Whether a sample step also records the balls' positions and statuses (the render state).
    with_render: bool = False

    @property
    def final_rows(self) -> int:
        """The final statuses, one row per ball."""
        return len(self.env.ball_positions)

    def arrays(self) -> dict[str, np.ndarray]:
        return Tables.of(self.env.pixels).arrays()

    def init(self, block: int) -> dict:
        s = start_state(self.env)
        vec = lambda values: [start_vector(v, block) for v in np.asarray(values).reshape(-1)]
        return {"x": start_vector(s.pose.x, block), "y": start_vector(s.pose.y, block),
                "theta": start_vector(s.pose.theta, block), "lasers": vec(s.lasers), "bumpers": vec(s.bumpers),
                "lights": vec(s.lights), "bx": vec(s.balls[:, 0]), "by": vec(s.balls[:, 1]),
                "status": vec(s.status), "order": vec(s.order)}

    def position(self, carry: dict) -> tuple[jax.Array, jax.Array]:
        return carry["x"], carry["y"]

    def record(self, carry: dict) -> list[jax.Array]:
        """The position; with render states also each ball's x, y, then the statuses."""
        if not self.with_render:
            return [carry["x"], carry["y"]]
        balls = [v for xy in zip(carry["bx"], carry["by"]) for v in xy]
        return [carry["x"], carry["y"], *balls, *(s.astype(jnp.float32) for s in carry["status"])]

    def final(self, carry: dict) -> list[jax.Array]:
        return list(carry["status"])

    def step(self, c: dict, weights: list[jax.Array], refs: dict, t: jax.Array) -> dict:
        from envs.collectball import COLLECTED, HELD, ON_FLOOR

        env = self.env
        robot, world = env.robot, env.pixels
        n = len(c["status"])
        held = [s == HELD for s in c["status"]]
        any_held = _any(held)
        obs = [*c["lasers"], *c["bumpers"], *c["lights"], any_held.astype(jnp.float32)]  # env.observe
        action = mlp(env.controller, weights, obs)
        gain = np.float32(env.wheel_gain)
        x, y = c["x"], c["y"]
        # fastsim.move
        new = fastsim.drive(robot, fastsim.Pose(x, y, c["theta"]), action[0] * gain, action[1] * gain)
        hit, left, right = contacts(world, refs["disk_mask"], new.x, new.y, new.theta)
        nx, ny, theta = jnp.where(hit, x, new.x), jnp.where(hit, y, new.y), new.theta
        grab = action[2] > 0
        # grab_rule="code": the sensors at the new pose see the balls as they were
        (ball_axes, basket_axes), aperture = env.light_angles, env.light_aperture_deg
        frames = _wall_frames(env.walls, nx, ny)
        balls = [(bx, by, s == ON_FLOOR) for bx, by, s in zip(c["bx"], c["by"], c["status"])]
        bkx, bky = (np.float32(v) for v in env.basket)
        lit = (lights(frames, nx, ny, theta, balls, ball_axes, aperture)
               + lights(frames, nx, ny, theta, [(bkx, bky, True)], basket_axes, aperture))
        # release or grab at the previous position (the env's self.pos)
        ex, ey = x - bkx, y - bky
        in_basket = jnp.sqrt(ex * ex + ey * ey) < np.float32(env.basket_radius)
        release = [h & ~grab for h in held]
        dropped = [r & ~in_basket for r in release]
        status = [jnp.where(r, jnp.where(in_basket, COLLECTED, ON_FLOOR), s) for r, s in zip(release, c["status"])]
        top = _reduce(jnp.maximum, c["order"])
        order = [jnp.where(dr, top + 1, o) for dr, o in zip(dropped, c["order"])]  # re-inserted last
        reach = []
        for bx, by, s in zip(c["bx"], c["by"], status):
            dx, dy = bx - x, by - y
            reach.append((s == ON_FLOOR) & (jnp.sqrt(dx * dx + dy * dy) < np.float32(env.grab_radius)))
        take = grab & ~any_held & _any(reach)
        status = [jnp.where(take & f, HELD, s) for f, s in zip(first_in_order(reach, order), status)]
        bx_new, by_new = [], []
        for k in range(n):
            now_held, is_in = status[k] == HELD, status[k] == COLLECTED
            bx_new.append(jnp.where(is_in, bkx, jnp.where(now_held, nx, jnp.where(dropped[k], x, c["bx"][k]))))
            by_new.append(jnp.where(is_in, bky, jnp.where(now_held, ny, jnp.where(dropped[k], y, c["by"][k]))))
        readings = lasers(robot, world, Tables.of(world), refs, nx, ny, theta)
        return {"x": nx, "y": ny, "theta": theta, "lasers": list(readings),
                "bumpers": [left.astype(jnp.float32), right.astype(jnp.float32)], "lights": lit,
                "bx": bx_new, "by": by_new, "status": status, "order": order}


def first_in_order(reach: list[jax.Array], order: list[jax.Array]) -> list[jax.Array]:
    """Per ball, whether it is the reachable ball of least order (the first of the code's dict
    among those within reach; the env's argmin). Orders are distinct (a dropped ball gets the
    largest plus one), so at most one is."""
    keys = [jnp.where(r, o, _INT_MAX) for r, o in zip(reach, order)]
    least = _reduce(jnp.minimum, keys)
    return [r & (k == least) for r, k in zip(reach, keys)]


def _reduce(op, values: list[jax.Array]) -> jax.Array:
    """op folded over the values, left to right (an unrolled reduction over the balls)."""
    out = values[0]
    for v in values[1:]:
        out = op(out, v)
    return out


def _any(values: list[jax.Array]) -> jax.Array:
    return _reduce(jnp.logical_or, values)


def collectball_rollout_pallas(env, genomes, indices: tuple[int, ...], with_render: bool = False,
                               interpret: bool = False, block: int | None = None, num_warps: int | None = None,
                               debug: bool = False) -> Rollout:
    """The fused rollout of a batch of genomes (B, 93) on a supported CollectBall (`supported`):
    the Rollout `envs.base.evaluate(env, genomes, indices=indices, with_render=with_render)`
    returns (signature None), from one Pallas call (`envs.kernels.launch` documents the other
    arguments)."""
    if not supported(env):
        raise ValueError(f"the fused rollout supports CollectBall with its default settings only, not {env!r}")
    x, y, sampled, status = launch(BallModel(env, with_render), genomes, indices, "collectball_rollout",
                                   interpret=interpret, block=block, num_warps=num_warps, debug=debug)
    return outcomes(env, x, y, sampled, status, with_render)


def outcomes(env, x: jax.Array, y: jax.Array, sampled: jax.Array, status: jax.Array,
             with_render: bool = False) -> Rollout:
    """The Rollout from the kernel's outputs (`launch`: final x, y (B,), the sample steps'
    records (B, K, 2), or (B, K, 20) with the balls for render states, final ball statuses
    (6, B)), through the env's own descriptor, reward and render state on states that carry what
    they read."""
    n = len(env.ball_positions)
    final = jax.vmap(lambda px, py, st: _state(env, px, py, st))(x, y, status.T)
    if with_render:
        at = lambda r: _state(env, r[0], r[1], r[2 + 2 * n:].astype(jnp.int32), r[2:2 + 2 * n].reshape(n, 2))
    else:
        at = lambda r: _state(env, r[0], r[1], jnp.zeros(n, jnp.int32))
    return rollout_of(env, final, jax.vmap(jax.vmap(at))(sampled), with_render)


def _state(env, x: jax.Array, y: jax.Array, status: jax.Array, balls: jax.Array | None = None):
    """A CollectBall state with this position, these ball statuses and ball positions (n, 2)
    (the rest zero): what env.descriptor, env.reward and env.render_state read."""
    from envs.collectball import BallState

    n, zero = len(env.ball_positions), jnp.zeros((), jnp.float32)
    balls = jnp.zeros((n, 2), jnp.float32) if balls is None else balls
    return BallState(fastsim.Pose(x, y, zero), jnp.zeros(3, jnp.float32), jnp.zeros(2, jnp.float32),
                     jnp.zeros(4, jnp.float32), balls, status, jnp.arange(n, dtype=jnp.int32))
