"""Curling (SERENE/STAX): a two-link arm pushes a ball across a 3x3 table towards two goals.

What this module owns: the task (episode, controller, reward areas, descriptor, frames); the
physics is `envs/table.py` with the default `TableParams`. The values are the authors' code
(SERENE gym_billiard Curling, pybox2d 2.3.10): ball radius 0.15, density 1, restitution 0.9,
friction 0.9, linear damping 1.1, angular damping 2, start (-0.5, 0.2), a bullet; walls 0.1 thick
(inner faces at +-1.45) with pybox2d's default fixture, so ball-wall contacts mix to restitution
0.9, friction 0.42; links 0.1 wide, link 0 from the base to the elbow 1.0 away, link 1's box from
0.1 behind the elbow to 0.9 beyond, density 5 / 1, friction 0.9, restitution 0, based at
(0, -1.5); joint limits +-0.4 pi and +-0.9 pi, motor torque 100, joint speed = clip(action)
rad/s; Box2D's 0.01 polygon skin. 500 steps of 1/60 s. Inputs (6): ball x, y, joint angles and
speeds; controller 6-5-5-5-2 (genome 94). Reward areas (0.8, 0.8) r 0.4 and (0.8, -0.8) r 0.2
pay (R - d) / R at the final step (the text's rule). The descriptor is the final ball position
(grid [-1.35, 1.35]^2). The render shows the arm: it is the distractor the thesis discusses.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from envs import table
from envs.base import area_reward
from envs.controllers import MLPController


@dataclasses.dataclass(frozen=True, eq=False)
class Curling:
    """Curling (SERENE/STAX): an arm pushes a ball towards two goal areas, 500 steps."""

    name: ClassVar[str] = "curling"
    episode_length: int = 500

    #: The table's fidelity choices (`envs/table.py: TableParams`), the authors' code by default.
    wall_material: str = "default_fixture"
    link_geometry: str = "box2d"
    skin: str = "box2d"
    arm: str = "kinematic"
    link_impacts: str = "free_link"
    #: Roll out through the env's fused Pallas kernel on a GPU (`envs.kernels`); false: the jnp
    #: rollout everywhere. Off a GPU the jnp rollout runs either way.
    fused: bool = True
    table_base: ClassVar[table.TableParams] = table.TableParams()
    controller: ClassVar[MLPController] = MLPController((6, 5, 5, 5, 2))
    descriptor_low: ClassVar[tuple[float, float]] = (-1.35, -1.35)
    descriptor_high: ClassVar[tuple[float, float]] = (1.35, 1.35)
    reward_centers: ClassVar[np.ndarray] = np.array([[0.8, 0.8], [0.8, -0.8]], np.float32)
    reward_radii: ClassVar[np.ndarray] = np.array([0.4, 0.2], np.float32)
    render_state_size: ClassVar[int] = 4
    can_terminate: ClassVar[bool] = False
    y_down: ClassVar[bool] = False
    #: The background image spans the whole table, in descriptor coordinates.
    background_bounds: ClassVar[tuple] = ((-1.5, -1.5), (1.5, 1.5))
    render_arm: ClassVar[bool] = True

    def __post_init__(self):
        if int(self.episode_length) < 1:
            raise ValueError(f"episode_length={self.episode_length}: must be >= 1")
        object.__setattr__(self, "params", table.with_choices(self.table_base, self))
        object.__setattr__(self, "_background", self.background_image(64))

    def background_image(self, size: int = 300) -> np.ndarray:
        return table.table_background(self.params, zip(self.reward_centers, self.reward_radii), size)

    def reset(self) -> table.TableState:
        return table.table_reset(self.params)

    def step(self, state: table.TableState, action, t=None) -> table.TableState:
        return table.table_step(self.params, state, action)

    def observe(self, state: table.TableState):
        return table.table_observation(state)

    def done(self, state: table.TableState):
        return jnp.bool_(False)

    def descriptor(self, state: table.TableState):
        return state.ball

    def reward(self, state: table.TableState):
        return area_reward(state.ball, self.reward_centers, self.reward_radii)

    def render_state(self, state: table.TableState):
        return jnp.concatenate([state.ball, state.joints])

    def render(self, render_state):
        return table.table_render(self.params, self._background, render_state, self.render_arm)
