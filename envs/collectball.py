"""CollectBall: the ball-collecting fastsim task of G. Paolo's thesis (Signatures chapter), in jax.numpy.

This module owns the arena (walls as data, balls, basket), the ball bookkeeping, the light-sensor
layout and the env's settings; the robot's physics and senses are envs/fastsim.py's. The
authors' env is gym_collectball's CollectBall on libfastsim; its defaults are followed here.

A 600x600 world (y down) whose walls are the 15-unit border and four thick segments fitted to
`collectball_arena.pbm` (200x200 px, 3 units per pixel; IoU 1.0 with the bitmap, tested): one
horizontal wall at y = 301.5 with a gap for x in (381, 522), and two stubs at x = 301.5. The
HardMaze robot (radius 10, 3 lasers at +45, 0, -45 degrees, 2 bumpers; libfastsim's pixel
collision and lasers by default, as in HardMaze) starts at (100, 500); that point is also the
basket. Six balls lie at (75, 75), (75, 540), (225, 540), (450, 450), (450, 75) and (225, 225).
A 10-5-5-3 network (genome 93) reads 10 inputs: the lasers (raw, 100 = miss), the bumpers, two
ball and two basket light sensors (aperture 50, line of sight required) and a holding flag. Its
outputs drive the wheels (x 2, clipped to 4) and a grab flag: on (> 0) with empty hands it takes
a ball within 10 of the robot's centre; off (<= 0) while holding it releases the ball, which is
collected if the robot's centre is within 10 of the basket and otherwise dropped where the robot
is. Each episode lasts 2000 steps; the reward, paid at the end, is the number of balls collected
(area 0, the basket, if any, else -1). The ground-truth descriptor is the final position / 600.

The code's rules (the defaults; AUDIT.md #25-27), each with the earlier reading as a setting:
- `light_sensors="binary"`: a light sensor reads libfastsim's `get_activated`, 1 if some target
  lies strictly inside its aperture in line of sight, else 0 (`"distance"`: 1 - d / (600 sqrt 2)
  of the nearest target seen).
- `light_order="code"`: observations 5, 6 are the ball sensors at -20, +20 degrees, 7, 8 the
  basket sensors at +20, -20 (`"symmetric"`: +20, -20 for both).
- `heading_units="radians"`: the start heading is `Posture(100, 500, 45)`'s, and fastsim's
  Posture takes radians: 45 rad = 58.31 degrees (`"degrees"`: the text's 45 degrees).
- `grab_rule="code"`: the sensors are read inside the move, before the balls change; then the
  grab or release uses the previous step's position (the env's `self.pos`), takes the first ball
  of its dict strictly within 10 (a dropped ball is re-inserted last), collects strictly within
  10 of the basket and drops the ball at that position (`"nearest"`: at the new position, the
  nearest ball within 10 inclusive, then sense).
Known deviations: the first observation is the sensors at the start pose (the code's reset
returns the sensors of the previous episode's last move, or their initial values); the line of
sight is tested against the fitted walls, not with libfastsim's pixel line; the first step's
grab uses the start position (the code's `self.pos` carries over from the previous episode).
"""
from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs import fastsim, render2d
from envs.controllers import MLPController
from envs.geometry import Walls, border_walls, rasterize, walls_from_segments

WORLD_SIZE = 600.0
BORDER = 15.0  # the bitmap's 5-px frame
# Thick segments (x1, y1, x2, y2, half width) in world units, fitted to collectball_arena.pbm by
# a one-off coordinate search from rough hand guesses that maximised the IoU of their
# rasterisation (with the border) with the bitmap, at pixel centres and then 6x6-supersampled
# (which settles the faces on pixel edges); ends inside the frame were set on its inner face.
# The walls are 3 px (9 units) thick: the horizontal one left and right of its gap, the stub
# under it and the stub on the bottom border.
ARENA_WALLS = np.array(
    [
        (15.0, 301.5, 381.0, 301.5, 4.5),
        (522.0, 301.5, 585.0, 301.5, 4.5),
        (301.5, 298.0, 301.5, 381.0, 4.5),
        (301.5, 522.0, 301.5, 585.0, 4.5),
    ],
    np.float32,
)
BALLS = np.array([(75, 75), (75, 540), (225, 540), (450, 450), (450, 75), (225, 225)], np.float32)
GREEN = (0.0, 1.0, 0.0)

# Ball status: each ball is in exactly one of these at every step.
ON_FLOOR, HELD, COLLECTED = 0, 1, 2


def arena_walls() -> Walls:
    return border_walls(WORLD_SIZE, BORDER) + walls_from_segments(ARENA_WALLS[:, :4], ARENA_WALLS[:, 4])


@flax.struct.dataclass
class BallState:
    pose: fastsim.Pose
    lasers: jax.Array  # (3,) readings at the current pose
    bumpers: jax.Array  # (2,) left, right, from the last attempted move
    lights: jax.Array  # (4,) two ball sensors, two basket sensors (angles: `light_angles`)
    balls: jax.Array  # (6, 2) positions: where it lies, the robot's if held, the basket's if collected
    status: jax.Array  # (6,) int32: ON_FLOOR, HELD or COLLECTED
    order: jax.Array  # (6,) int32: the code's dict order of the balls on the floor (a dropped ball goes last)


#: The named settings of CollectBall and their choices; the first is the default (the code's).
CHOICES = {
    "light_sensors": ("binary", "distance"),
    "light_order": ("code", "symmetric"),
    "heading_units": ("radians", "degrees"),
    "grab_rule": ("code", "nearest"),
    "collision": ("pixel", "disk"),
    "lasers": ("pixel", "exact"),
}


@dataclasses.dataclass(frozen=True, eq=False)
class CollectBall:
    name: ClassVar[str] = "collectball"
    episode_length: int = 2000
    #: Light sensors read 1 when a target is seen, else 0 (`binary`: the code's get_activated),
    #: or 1 - d / light_scale of the nearest target seen, 0 if none (`distance`).
    light_sensors: str = "binary"
    #: Sensor axes: ball (-20, +20) then basket (+20, -20) degrees (`code`: the authors' XML), or
    #: (+20, -20) for both (`symmetric`).
    light_order: str = "code"
    #: The start heading 45 read as radians (`radians`: fastsim's Posture(100, 500, 45) takes
    #: radians, 45 rad = 58.31 deg) or degrees (`degrees`: the text's 45 deg).
    heading_units: str = "radians"
    #: `code`: sense in the move, then grab / release at the previous step's position, the first
    #: ball in the code's dict order strictly within 10 (a dropped ball goes last), collected
    #: strictly within 10 of the basket, dropped at that position. `nearest`: grab / release at the
    #: new position, the nearest ball within 10 inclusive, collected within 10 inclusive, then sense.
    grab_rule: str = "code"
    #: As HardMaze: libfastsim's pixel collision / lasers on the 200x200 rasterisation of the
    #: fitted walls (`pixel`), or the exact disk / rays against the walls (`disk` / `exact`).
    collision: str = "pixel"
    lasers: str = "pixel"
    #: Roll out through the env's fused Pallas kernel on a GPU (`envs.kernels`); false: the jnp
    #: rollout everywhere. Off a GPU the jnp rollout runs either way.
    fused: bool = True
    #: x, y, heading (its units: `heading_units`); the basket is the start position, so neither is
    #: a parameter.
    start: ClassVar[tuple[float, float, float]] = (100.0, 500.0, 45.0)

    robot: ClassVar[fastsim.Robot] = fastsim.Robot()
    controller: ClassVar[MLPController] = MLPController((10, 5, 5, 3))
    ball_positions: ClassVar[np.ndarray] = BALLS
    #: A ball is grabbed when its centre is within this distance of the robot's centre (the code's
    #: proximity threshold; strict under grab_rule `code`, inclusive under `nearest`).
    grab_radius: ClassVar[float] = 10.0
    #: A released ball is collected when the robot's centre is within this distance of the basket.
    basket_radius: ClassVar[float] = 10.0
    wheel_gain: ClassVar[float] = 2.0  # network output -> wheel displacement, then fastsim's clip to 4
    light_aperture_deg: ClassVar[float] = 50.0
    #: Light readings are 1 - d / light_scale (the world's diagonal): in (0, 1] when seen, 0 if not.
    light_scale: ClassVar[float] = WORLD_SIZE * math.sqrt(2.0)
    descriptor_low: ClassVar[tuple[float, float]] = (0.0, 0.0)
    descriptor_high: ClassVar[tuple[float, float]] = (1.0, 1.0)
    reward_name: ClassVar[str] = "balls collected"  # what the plots call the reward
    #: The basket, as the one reward area generic metrics see; the reward itself is a count.
    reward_centers: ClassVar[np.ndarray] = np.array([[100.0, 500.0]], np.float32)
    reward_radii: ClassVar[np.ndarray] = np.array([10.0], np.float32)
    render_state_size: ClassVar[int] = 20  # robot x, y; 6 balls x, y; 6 statuses
    can_terminate: ClassVar[bool] = False
    y_down: ClassVar[bool] = True  # image rows grow with the descriptor's y
    world_size: ClassVar[float] = WORLD_SIZE
    #: Drawn sizes (world units; a 64x64 pixel is 9.4): everything at least ~1.5 px across so it
    #: stays visible. The basket is drawn wider than the robot so that a ring shows under it.
    render_robot_radius: ClassVar[float] = 15.0
    render_ball_radius: ClassVar[float] = 14.0
    render_held_radius: ClassVar[float] = 8.0  # a held ball: a red dot on the robot
    render_basket_radius: ClassVar[float] = 22.0

    def __post_init__(self):
        if int(self.episode_length) < 1:
            raise ValueError(f"episode_length={self.episode_length}: must be >= 1")
        fastsim.check_choices(self, CHOICES)
        object.__setattr__(self, "walls", arena_walls())
        pixels = fastsim.PixelWorld(rasterize(self.walls, 200, WORLD_SIZE) >= 0.5, WORLD_SIZE, self.robot)
        object.__setattr__(self, "pixels", pixels)
        object.__setattr__(self, "_background", self.background_image(64))
        object.__setattr__(self, "_grid", render2d.pixel_centers((0.0, 0.0), (WORLD_SIZE, WORLD_SIZE)))

    @property
    def basket(self) -> np.ndarray:
        return self.reward_centers[0]

    @property
    def light_angles(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """(ball sensor axes, basket sensor axes) in degrees, in observation order."""
        if self.light_order == "code":
            return (-20.0, 20.0), (20.0, -20.0)
        return (20.0, -20.0), (20.0, -20.0)

    @property
    def start_heading(self) -> float:
        """The start heading in radians, normalised to [-pi, pi) (45 rad -> 1.0177 = 58.31 deg)."""
        h = self.start[2] if self.heading_units == "radians" else math.radians(self.start[2])
        return math.remainder(h, 2 * math.pi)

    def background_image(self, size: int = 600) -> np.ndarray:
        """The static scene (size, size, 3) for plots: walls and the basket; row 0 is y = 0."""
        disks = [(tuple(self.basket), self.render_basket_radius, GREEN)]
        return render2d.static_background(self.walls, WORLD_SIZE, disks, size=size, supersample=4 if size <= 128 else 2)

    def _lights(self, pose: fastsim.Pose, balls, status):
        (ball_axes, basket_axes), aperture = self.light_angles, self.light_aperture_deg
        on_floor = status == ON_FLOOR
        b = jnp.asarray(self.basket)
        if self.light_sensors == "binary":
            return jnp.concatenate([
                fastsim.light_activated(self.walls, pose, balls[:, 0], balls[:, 1], on_floor, ball_axes, aperture),
                fastsim.light_activated(self.walls, pose, b[:1], b[1:], jnp.ones(1, bool), basket_axes, aperture)])
        ball_d = fastsim.light_sensors(self.walls, pose, balls[:, 0], balls[:, 1], on_floor, ball_axes, aperture)
        basket_d = fastsim.light_sensors(self.walls, pose, b[:1], b[1:], jnp.ones(1, bool), basket_axes, aperture)
        d = jnp.concatenate([ball_d, basket_d])
        return jnp.where(jnp.isfinite(d), 1.0 - d / self.light_scale, 0.0)

    def _lasers(self, pose):
        if self.lasers == "pixel":
            return fastsim.pixel_lasers(self.robot, self.pixels, pose)
        return fastsim.lasers(self.robot, self.walls, pose)

    def reset(self) -> BallState:
        x, y, _ = self.start
        pose = fastsim.Pose(jnp.float32(x), jnp.float32(y), jnp.float32(self.start_heading))
        balls = jnp.asarray(self.ball_positions)
        n = len(self.ball_positions)
        status = jnp.zeros(n, jnp.int32)
        return BallState(pose, self._lasers(pose), jnp.zeros(2, jnp.float32), self._lights(pose, balls, status),
                         balls, status, jnp.arange(n, dtype=jnp.int32))

    def step(self, state: BallState, action, t=None) -> BallState:
        """Move, then grab (grab on, hands empty) or release (grab off, holding), and sense, in
        the order and at the position `grab_rule` says. A held ball sits at the robot's centre,
        a collected one at the basket."""
        pixels = self.pixels if self.collision == "pixel" else None
        pose, bumpers = fastsim.move(self.robot, self.walls, state.pose, action[:2] * self.wheel_gain, pixels)
        new_pos = jnp.stack([pose.x, pose.y])
        grab = action[2] > 0
        status, order = state.status, state.order
        held = status == HELD
        idx = jnp.arange(status.shape[0])
        basket = jnp.asarray(self.basket)
        if self.grab_rule == "code":
            # the sensors are updated inside the move, before the balls change
            lights = self._lights(pose, state.balls, status)
            pos = jnp.stack([state.pose.x, state.pose.y])  # the env's self.pos: the previous step's
            in_basket = jnp.linalg.norm(pos - basket) < self.basket_radius
            release = held & ~grab
            dropped = release & ~in_basket
            status = jnp.where(release, jnp.where(in_basket, COLLECTED, ON_FLOOR), status)
            order = jnp.where(dropped, jnp.max(order) + 1, order)  # re-inserted last in the dict
            d = jnp.linalg.norm(state.balls - pos, axis=-1)
            reachable = (status == ON_FLOOR) & (d < self.grab_radius)
            first = jnp.argmin(jnp.where(reachable, order, jnp.iinfo(jnp.int32).max))
            take = grab & ~jnp.any(held) & jnp.any(reachable)
            status = jnp.where(take & (idx == first), HELD, status)
            # one select per case: splitting them into more jnp.where made XLA:CPU's loop ~40 % slower
            balls = jnp.where((status == HELD)[:, None], new_pos, jnp.where(dropped[:, None], pos, state.balls))
        else:
            # release: only with the grab off, so it never coincides with a grab
            in_basket = jnp.linalg.norm(new_pos - basket) <= self.basket_radius
            status = jnp.where(held & ~grab, jnp.where(in_basket, COLLECTED, ON_FLOOR), status)
            # grab: the nearest ball on the floor within the radius, if the hands were empty
            d = jnp.linalg.norm(state.balls - new_pos, axis=-1)
            reachable = (status == ON_FLOOR) & (d <= self.grab_radius)
            nearest = jnp.argmin(jnp.where(reachable, d, jnp.inf))
            take = grab & ~jnp.any(held) & jnp.any(reachable)
            status = jnp.where(take & (idx == nearest), HELD, status)
            # a ball held during the move is where the robot is now (also if just released)
            balls = jnp.where((held | (status == HELD))[:, None], new_pos, state.balls)
        balls = jnp.where((status == COLLECTED)[:, None], basket, balls)
        if self.grab_rule != "code":
            lights = self._lights(pose, balls, status)
        return BallState(pose, self._lasers(pose), bumpers, lights, balls, status, order)

    def observe(self, state: BallState):
        holding = jnp.any(state.status == HELD).astype(jnp.float32)
        return jnp.concatenate([state.lasers, state.bumpers, state.lights, holding[None]])

    def done(self, state: BallState):
        return jnp.bool_(False)

    def position(self, state: BallState):
        return jnp.stack([state.pose.x, state.pose.y])

    def descriptor(self, state: BallState):
        return self.position(state) / WORLD_SIZE

    def collected(self, state: BallState):
        return jnp.sum(state.status == COLLECTED).astype(jnp.float32)

    def reward(self, state: BallState):
        """(number of balls collected, 0 if any was, else -1)."""
        n = self.collected(state)
        return n, jnp.where(n > 0, 0, -1).astype(jnp.int32)

    def render_state(self, state: BallState):
        return jnp.concatenate([self.position(state), state.balls.reshape(-1), state.status.astype(jnp.float32)])

    def render(self, render_state):
        """Walls black, basket green, balls on the floor red, robot blue with a red dot while it
        holds a ball; collected balls are not drawn."""
        n = len(self.ball_positions)
        pixel = WORLD_SIZE / self._background.shape[0]
        pos = render_state[:2]
        balls = render_state[2 : 2 + 2 * n].reshape(n, 2)
        status = render_state[2 + 2 * n : 2 + 3 * n]
        grid = jnp.asarray(self._grid)
        on_floor = jnp.abs(status - ON_FLOOR) < 0.5
        ball_cov = jax.vmap(lambda c: render2d.disk(grid, c, self.render_ball_radius, pixel))(balls)
        floor_cov = jnp.max(jnp.where(on_floor[:, None, None], ball_cov, 0.0), axis=0)
        img = render2d.paint(jnp.asarray(self._background), floor_cov, render2d.RED)
        img = render2d.paint(img, render2d.disk(grid, pos, self.render_robot_radius, pixel), render2d.BLUE)
        holding = jnp.any(jnp.abs(status - HELD) < 0.5)
        dot = render2d.disk(grid, pos, self.render_held_radius, pixel)
        return render2d.paint(img, jnp.where(holding, dot, 0.0), render2d.RED)
