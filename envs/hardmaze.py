"""HardMaze: Lehman & Stanley's hard maze in fastsim (the authors' gym_fastsim SimpleNavEnv on
LS_maze_hard.xml), re-written in jax.numpy.

This module owns the maze (its walls as data, the start, the reward areas, the frame) and the
env's settings; the robot's physics and senses are envs/fastsim.py's. A 600x600 world (y down)
whose walls are thick segments fitted to the original `maze_hard.pbm` (200x200 px, 3 units per
pixel; IoU 0.978, 118 of 40,000 pixels differ, mostly where two walls meet; tested). The robot
(radius 10) starts at (60, 450) heading 45 degrees (the XML's theta, which fastsim's Settings
reads in degrees) and is driven by a 5-5-5-2 network (genome 63) reading 3 lasers (+45, 0, -45
degrees, range 100, a miss reads 100) and 2 bumpers; `controller_kind="taxons"` gives TAXONS'
agent instead (5-5-2, genome 43, the same 5 inputs; the ICRA code's maze env is not public, so
its inputs are assumed to be these). Each episode lasts 2000 steps; the reward
areas at (60, 60) and (100, 200), radius 50, pay (R - d) / R at the final step only. The
ground-truth descriptor is the final position / 600.

World model. By default the code's: libfastsim's pixel collision (a 3-px disk around the robot's
pixel) and pixel lasers on the 200x200 rasterisation of the fitted walls (`collision="pixel"`,
`lasers="pixel"`). On the 1,000 random genomes the authors' env rolled out
(the authors' outcomes of fixed random genomes), 94.6 % of final positions lie within one 50x50 grid cell of
theirs (energy distance 1.5e-5; the original bitmap itself would give 96.4 %). The exact
geometry of the fitted walls (`collision="disk"`, `lasers="exact"`, the earlier model) gives
78.3 % (energy distance 1.8e-4) and is about twice as fast on CPU. Frames draw the robot as the
code does, a 2-px disk of its 200-px frame (`render_robot_radius` 6 world units; 15 was drawn
larger to stay visible at 64x64).
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs import fastsim, render2d
from envs.base import area_reward
from envs.controllers import MLPController, TaxonsMLP
from envs.geometry import Walls, border_walls, rasterize, walls_from_segments

WORLD_SIZE = 600.0
BORDER = 9.0  # the bitmap's 3-px frame
# Thick segments (x1, y1, x2, y2, half width) in world units, fitted to maze_hard.pbm by
# maximising the IoU of their rasterisation with the bitmap.
MAZE_WALLS = np.array(
    [
        (8.5, 135.5, 216.7, 149.1, 9.1),
        (175.6, 137.5, 175.4, 458.5, 8.1),
        (177.0, 306.7, 462.4, 466.2, 6.9),
        (323.8, 473.4, 220.7, 592.8, 7.4),
        (7.9, 219.5, 106.9, 347.6, 8.0),
        (258.8, 257.8, 592.0, 431.7, 6.8),
        (399.1, 79.0, 136.0, 157.7, 8.3),
    ],
    np.float32,
)


#: The named settings of HardMaze and their choices; the first is the default (the code's).
CHOICES = {"collision": ("pixel", "disk"), "lasers": ("pixel", "exact"), "controller_kind": ("serene", "taxons")}


def maze_walls() -> Walls:
    return border_walls(WORLD_SIZE, BORDER) + walls_from_segments(MAZE_WALLS[:, :4], MAZE_WALLS[:, 4])


@flax.struct.dataclass
class MazeState:
    pose: fastsim.Pose
    lasers: jax.Array  # (3,) readings at the current pose
    bumpers: jax.Array  # (2,) left, right, from the last attempted move


@dataclasses.dataclass(frozen=True, eq=False)
class HardMaze:
    name: ClassVar[str] = "hardmaze"
    episode_length: int = 2000
    start: tuple[float, float, float] = (60.0, 450.0, 45.0)  # x, y, heading in degrees
    #: `pixel`: libfastsim's collision test on the 200x200 rasterisation of the fitted walls (a
    #: disk of round(10 / 3) = 3 pixels around the robot's pixel; bumpers from the touching
    #: pixels). `disk`: the exact radius-10 disk against the fitted walls.
    collision: str = "pixel"
    #: `pixel`: libfastsim's lasers, pixel lines on the same rasterisation reading the distance
    #: to the hit pixel's centre. `exact`: exact rays against the fitted walls.
    lasers: str = "pixel"
    #: The robot's radius in frames, in world units: 6 is the code's 2-px disk of its 200-px
    #: frame (x 3 units per px); 15 was drawn larger so that it stays visible at 64x64.
    render_robot_radius: float = 6.0
    #: `serene`: the SERENE/STAX 5-5-5-2 network (genome 63). `taxons`: TAXONS' ICRA agent,
    #: 5-5-2 with per-neuron biases, sigmoid then tanh, output x 5, zero after its action-length
    #: gene (genome 43; `envs.controllers.TaxonsMLP`).
    controller_kind: str = "serene"
    #: Roll out through the env's fused Pallas kernel on a GPU (`envs.kernels`); false: the jnp
    #: rollout everywhere. Off a GPU the jnp rollout runs either way.
    fused: bool = True

    robot: ClassVar[fastsim.Robot] = fastsim.Robot()
    descriptor_low: ClassVar[tuple[float, float]] = (0.0, 0.0)
    descriptor_high: ClassVar[tuple[float, float]] = (1.0, 1.0)
    reward_centers: ClassVar[np.ndarray] = np.array([[60.0, 60.0], [100.0, 200.0]], np.float32)
    reward_radii: ClassVar[np.ndarray] = np.array([50.0, 50.0], np.float32)
    render_state_size: ClassVar[int] = 2
    can_terminate: ClassVar[bool] = False
    # Measured on an H100 (README) with the geometric world model: an NS generation of 200 takes
    # 18.5 ms unrolled 4x, 28.5 ms not.
    accelerator_unroll: ClassVar[int] = 4
    y_down: ClassVar[bool] = True  # image rows grow with the descriptor's y
    world_size: ClassVar[float] = WORLD_SIZE

    def __post_init__(self):
        if int(self.episode_length) < 1:
            raise ValueError(f"episode_length={self.episode_length}: must be >= 1")
        fastsim.check_choices(self, CHOICES)
        if not float(self.render_robot_radius) > 0:
            raise ValueError(f"HardMaze.render_robot_radius={self.render_robot_radius!r}: must be > 0")
        object.__setattr__(self, "walls", maze_walls())
        pixels = fastsim.PixelWorld(rasterize(self.walls, 200, WORLD_SIZE) >= 0.5, WORLD_SIZE, self.robot)
        object.__setattr__(self, "pixels", pixels)
        object.__setattr__(self, "_background", self.background_image(64))
        object.__setattr__(self, "_grid", render2d.pixel_centers((0.0, 0.0), (WORLD_SIZE, WORLD_SIZE)))
        controller = (MLPController((5, 5, 5, 2)) if self.controller_kind == "serene"
                      else TaxonsMLP((5, 5, 2), horizon=int(self.episode_length)))
        object.__setattr__(self, "_controller", controller)

    @property
    def controller(self) -> MLPController | TaxonsMLP:
        return self._controller

    def background_image(self, size: int = 600) -> np.ndarray:
        """The static scene (size, size, 3) for plots; row 0 is y = 0 (y points down)."""
        disks = [(tuple(c), float(r), render2d.RED) for c, r in zip(self.reward_centers, self.reward_radii)]
        return render2d.static_background(self.walls, WORLD_SIZE, disks, size=size, supersample=4 if size <= 128 else 2)

    def _lasers(self, pose):
        if self.lasers == "pixel":
            return fastsim.pixel_lasers(self.robot, self.pixels, pose)
        return fastsim.lasers(self.robot, self.walls, pose)

    def reset(self) -> MazeState:
        x, y, heading = self.start
        pose = fastsim.Pose(jnp.float32(x), jnp.float32(y), jnp.deg2rad(jnp.float32(heading)))
        return MazeState(pose, self._lasers(pose), jnp.zeros(2, jnp.float32))

    def step(self, state: MazeState, action, t=None) -> MazeState:
        pixels = self.pixels if self.collision == "pixel" else None
        pose, bumpers = fastsim.move(self.robot, self.walls, state.pose, action, pixels)
        return MazeState(pose, self._lasers(pose), bumpers)

    def observe(self, state: MazeState):
        return jnp.concatenate([state.lasers, state.bumpers])

    def done(self, state: MazeState):
        return jnp.bool_(False)

    def position(self, state: MazeState):
        return jnp.stack([state.pose.x, state.pose.y])

    def descriptor(self, state: MazeState):
        return self.position(state) / WORLD_SIZE

    def reward(self, state: MazeState):
        return area_reward(self.position(state), self.reward_centers, self.reward_radii)

    def render_state(self, state: MazeState):
        return self.position(state)

    def render(self, render_state):
        pixel = WORLD_SIZE / self._background.shape[0]
        robot = render2d.disk(self._grid, render_state[:2], self.render_robot_radius, pixel)
        return render2d.paint(jnp.asarray(self._background), robot, render2d.BLUE)
