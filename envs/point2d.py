"""Point2D: a one-step toy problem for tests and quick experiments (not from the thesis).

A genome of 3 numbers moves a point in one step to 2*sigmoid(w + b) - 1 per axis (the MLP
controller with one input fixed at 1), so the descriptor, the final point in [-1, 1]^2, is a
smooth function of the genome. A reward area of radius 0.15 sits at (0.6, 0.6) and a second one
of radius 0.1 at (-0.7, 0.7). Cheap enough to run whole searches in a test.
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


@flax.struct.dataclass
class PointState:
    position: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class Point2D:
    """Point2D: a one-step toy problem with two reward areas (tests, quick experiments)."""

    name: ClassVar[str] = "point2d"
    episode_length: int = 1

    controller: ClassVar[MLPController] = MLPController((1, 2))
    descriptor_low: ClassVar[tuple[float, float]] = (-1.0, -1.0)
    descriptor_high: ClassVar[tuple[float, float]] = (1.0, 1.0)
    reward_centers: ClassVar[np.ndarray] = np.array([[0.6, 0.6], [-0.7, 0.7]], np.float32)
    reward_radii: ClassVar[np.ndarray] = np.array([0.15, 0.1], np.float32)
    render_state_size: ClassVar[int] = 2
    can_terminate: ClassVar[bool] = False
    y_down: ClassVar[bool] = False

    def reset(self) -> PointState:
        return PointState(jnp.zeros(2, jnp.float32))

    def step(self, state: PointState, action, t=None) -> PointState:
        return PointState(jnp.clip(action, -1.0, 1.0))

    def observe(self, state: PointState):
        return jnp.ones((1,), jnp.float32)

    def done(self, state: PointState):
        return jnp.bool_(False)

    def descriptor(self, state: PointState):
        return state.position

    def reward(self, state: PointState):
        return area_reward(state.position, self.reward_centers, self.reward_radii)

    def render_state(self, state: PointState):
        return state.position

    def render(self, render_state):
        grid = jnp.asarray(render2d.pixel_centers((-1.0, -1.0), (1.0, 1.0), 64, y_down=False))
        img = jnp.ones((64, 64, 3), jnp.float32)
        for c, r in zip(self.reward_centers, self.reward_radii):
            img = render2d.paint(img, render2d.disk(grid, jnp.asarray(c), float(r), 2 / 64), render2d.RED)
        return render2d.paint(img, render2d.disk(grid, render_state, 0.05, 2 / 64), render2d.BLUE)
