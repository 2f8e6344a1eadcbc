"""Billiard (TAXONS): the Curling table with TAXONS' parameters and an open-loop DMP policy.

What this module owns: the task; the physics is `envs/table.py` with `BILLIARD_TABLE`. From the
authors' code (GPaolo/taxons gym_billiard): ball density 0.5, restitution 0.7, damping 1 (linear
and angular), links of restitution 0 (LINK_ELASTICITY), joint limits +-0.4 pi and +-0.9 pi, both
enabled, motor torques 1e5 / 1e4 (AUDIT #19; qdjax had pi/2 and a free joint 1, the limits of an
earlier gym_billiard: `joint_limits=(0.5 * math.pi, None)` gives them back). The ball radius 0.2
is SPEC's (that code's parameters file says 0.15; not changed here). Walls, skin and link 1's span are Curling's (the
same physics code). The policy is a 5th-degree polynomial DMP per joint of the normalised time
(genome 12), giving joint speeds; `controller_kind="taxons"` is the code's whole DMP agent
(core/evolution/agents.py DMPAgent: a scale gene per joint and an action-length gene, genome
15). 300 steps (the code; the text says 500). Two holes at (-1.5, 1.5) and (1.5, 1.5), radius 0.4: as in the original, the episode ends when the ball's
centre enters one, and a final position inside a hole is rewarded (R - d) / R. The descriptor
is the final ball position (grid [-1.35, 1.35]^2). Frames never show the arm: TAXONS moves it
out of the table before the final observation. Box2D lets Billiard's bodies sleep; this does not.
"""
from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from envs import table
from envs.base import area_reward
from envs.controllers import PolynomialDMP, TaxonsDMP
from envs.curling import Curling

BILLIARD_TABLE = table.TableParams(
    ball_radius=0.2,
    ball_density=0.5,
    ball_restitution=0.7,
    linear_damping=1.0,
    angular_damping=1.0,
    joint_limits=(0.4 * math.pi, 0.9 * math.pi),
    motor_torques=(1e5, 1e4),
)


@dataclasses.dataclass(frozen=True, eq=False)
class Billiard(Curling):
    """Billiard (TAXONS): an arm driven by polynomial DMPs hits a ball on a table with two holes."""

    name: ClassVar[str] = "billiard"
    episode_length: int = 300
    #: `dmp`: the 12 polynomial coefficients only (qdjax before). `taxons`: the ICRA code's
    #: DMPAgent, adding a `scale` gene per joint and the action-length gene (genome 15;
    #: `envs.controllers.TaxonsDMP`).
    controller_kind: str = "dmp"

    #: The table's fidelity choices (`envs/table.py: TableParams`), the authors' code by default.
    wall_material: str = "default_fixture"
    link_geometry: str = "box2d"
    skin: str = "box2d"
    arm: str = "kinematic"
    link_impacts: str = "free_link"
    #: Roll out through the env's fused Pallas kernel on a GPU (`envs.kernels`); false: the jnp
    #: rollout everywhere. Off a GPU the jnp rollout runs either way.
    fused: bool = True
    table_base: ClassVar[table.TableParams] = BILLIARD_TABLE
    reward_centers: ClassVar[np.ndarray] = np.array([[-1.5, 1.5], [1.5, 1.5]], np.float32)
    reward_radii: ClassVar[np.ndarray] = np.array([0.4, 0.4], np.float32)
    can_terminate: ClassVar[bool] = True
    render_arm: ClassVar[bool] = False

    def __post_init__(self):
        super().__post_init__()
        if self.controller_kind not in ("dmp", "taxons"):
            raise ValueError(f"Billiard.controller_kind={self.controller_kind!r}: must be one of 'dmp', 'taxons'")

    @property
    def controller(self) -> PolynomialDMP | TaxonsDMP:
        if self.controller_kind == "taxons":
            return TaxonsDMP(n_joints=2, horizon=self.episode_length, degree=5)
        return PolynomialDMP(n_joints=2, horizon=self.episode_length, degree=5)

    def done(self, state: table.TableState):
        d = jnp.linalg.norm(state.ball[None, :] - self.reward_centers, axis=-1)
        return jnp.any(d <= self.reward_radii)

    def reward(self, state: table.TableState):
        return area_reward(state.ball, self.reward_centers, self.reward_radii)
