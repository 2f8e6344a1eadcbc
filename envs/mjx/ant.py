"""Ant (TAXONS): pybullet-gym's MuJoCo-style ant walking open loop on a plain floor, on MJX.

This module owns the model, the open-loop controller and the task of the TAXONS chapter's Ant
(the ICRA 2020 code, GPaolo/taxons: scripts/parameters.py `AntMuJoCoEnv-v0`, core/evolution/
agents.py `DMPAgent` with genome.py `DMPSin`; pybullet-gym, GPaolo/pybullet-gym and
benelot/pybullet-gym). The facts and where they come from:

- Model: pybullet-gym's `Ant` loads pybullet's MJCF ant (pybullet_data mjcf/ant.xml, the copy
  of pybullet-gym's assets/mjcf/ant.xml read in rosagrandio/pybulletgym): gym's ant with named
  feet (`foot_list` of pybullet-gym's ant.py) and wider joints: torso sphere r 0.25 at z 0.75;
  per leg a hip link (capsule r 0.08 from the torso centre to 0.2 (+-1, +-1)), the hip joint
  (z axis, +-40 deg), a thigh capsule of the same size, the ankle joint (axis (-1, 1, 0) on
  legs 1 and 3, (1, 1, 0) on 2 and 4; [30, 100] deg on legs 1 and 4, [-100, -30] on 2 and 3)
  and a shin capsule to 0.4 (+-1, +-1). gym's own ant.xml (hips +-30 deg, ankles [30, 70])
  stays reachable: `hip_range_deg=30`, `ankle_range_deg=(30, 70)`. (That copy draws leg 1's
  shin 0.1 (1, 1) long, alone of the four and unlike pybullet_data's: not followed.)
- Masses: pybullet's MJCF importer ignores a geom's `density` (gym's 5) and gives a body
  without <inertial> 1000 x the volume of its geoms (BulletMJCFImporter.cpp parseBody,
  `double density = 1000`): the density here, MuJoCo's default. Torso 65.45 kg, each hip link
  and thigh 7.83 kg, each shin 13.52 kg: 182.18 kg in all (gym's density 5: 0.91 kg).
- Joints: no damping, no armature (the importer leaves both as TODO, so gym's damping 1 and
  armature 1 never reach pybullet); the limits are MuJoCo's soft ones.
- Actuation: pybullet-gym applies the torques itself (WalkerBase.apply_action:
  `power * power_coef * clip(a, -1, 1)` per joint of `ordered_joints`), with power 2.5 (Ant) and
  `power_coef = 100.0` set for every non-fixed joint in XmlBasedRobot.addToScene
  (benelot/pybullet-gym pybulletgym/envs/mujoco/robots/robot_bases.py, read at 1d541e63): 250 N m
  at |a| >= 1. Here 8 motors of gear 1 with ctrlrange +-250 (N m), in `ordered_joints`' order,
  the body order hip_1, ankle_1, ..., hip_4, ankle_4 (gym's <actuator> order is not used).
- Time: 0.0165 s per env step, 4 physics steps of 0.004125 s (pybullet-gym's StadiumScene,
  `timestep=0.0165/4, frame_skip=4`); gravity 9.8. MuJoCo's Euler integrator (pybullet's is a
  semi-implicit Euler too; the <option> of the MJCF is ignored by pybullet).
- Contacts: every ant geom touches the floor, never another ant geom (gym's contype /
  conaffinity; pybullet-gym loads with self-collision between non-adjacent links, which this
  model leaves out). Sliding friction 1.2: the ant's 1.5 (pybullet_data's ant.xml) times the
  floor's 0.8 (StadiumScene), as Bullet combines them; no restitution (the floor's 0.5 times
  the ant's 0); no contact margin.
- Reset: the torso at the model's pose ((0, 0, 0.75), upright), every joint at U(-0.1, 0.1)
  at rest (WalkerBase.robot_specific_reset); the ankles start outside their ranges, as in
  pybullet-gym, and the limits push them in. The draw comes from the fixed key `reset_seed`,
  so that an episode is a pure function of the genome.
- Controller (`SinusoidalDMP`): per joint A sin(2 pi t / P), t the step from 0, and zero for
  every joint once t / 500 > L (DMPAgent.evaluate: 500 is written in the code, whatever the
  horizon). 17 genes in the code's genome-list order: per joint its DMPSin params (period P,
  amplitude A), then the action length L. Initial P ~ U(10, 50) steps, A ~ N(0, 1) clipped to
  +-5 (the amplitude's setter, also after every mutation), L ~ U(0.5, 1); DMPAgent.mutate
  perturbs every gene each time (no per-gene probability), P and A unclipped but for A's +-5,
  L clipped to [0, 1] (BaseAgent's setter). Its output goes to the torques as above (so
  |A| > 1 saturates). No inputs: the policy is open loop in t. With the search's uniform genes
  a period gene is N(0, 1) clipped to the genome bounds; the TAXONS entries use the
  controller's genes (`variation.genes=controller`). A zero period gives 0.
- Episode: `episode_length` 300 (scripts/parameters.py; the thesis text says 500). It ends
  before when abs(x) or abs(y) of the mean position of the robot's parts >= 3 (the TAXONS
  code's bound, the fidelity audit), or when the torso's z < `torso_min_z`: pybullet-gym's
  alive test is `state[0] + initial_z > 0.26` (ant_env / walker_base_env), and the MuJoCo-style
  Ant's state[0] is the torso's z itself (not z - initial_z as in roboschool's), initial_z its
  start height 0.75; so the code ends an episode at z < -0.49, which a torso on the floor never
  reaches (the default), while its comment means z < 0.26, "die if it scrapes the ground"
  (`torso_min_z=0.26`).
- Parts: pybullet-gym's `robot.parts` of this model, whose mean xy is `robot.body_xyz[:2]`
  (WalkerBase.calc_state) and TAXONS' ground truth (utils.extact_hd_bs): the importer makes one
  link per MJCF body plus a massless link at each hinge's anchor, and a part's position is its
  link's centre of mass (getLinkState). So 21 points, unweighted: the torso's centre, the 12
  leg bodies' centres of mass (their capsules' midpoints) and the 8 hinges' anchors.
- Descriptor: that mean (x, y), on the grid [-3.5, 3.5]^2. No reward areas: the thesis defines
  none for this environment (reward_centers of shape (0, 2)); SERENE and its relatives, whose
  emitters need rewards, refuse it (qdjax.elitist).
- Frame: pybullet-gym renders with a 60 deg field of view (env_bases.py); TAXONS' camera looks
  straight down from 8 m (the fidelity audit), centred on the origin, so a 64x64 frame spans the
  floor's 2 x 8 tan 30 deg = 9.24 m square (1 px = 0.144 m), y up. White floor; the ant a disk of
  radius 0.65 m (torso, hip links and thighs; the shins left out) in pybullet-gym's ant colour
  (0.2, 0.3, 0.4) with a black dot towards its heading (the torso's x axis), both placed and
  sized by the camera's perspective at the torso's height.

mujoco is imported when the env is built (`envs.mjx.import_mjx`); the MJX model is MJX's JAX
implementation. MJX against C MuJoCo on this model (tests/test_ant.py): 1e-4 apart over 10 env
steps in flight under saturating torques, 2e-3 over 20 steps standing. On 2 shared CPU cores a
jitted env step compiles in 13-22 s and runs in 0.6-1.7 ms (batch 1); in `envs.evaluate` (vmap,
and the parts' kinematics for `done` and the descriptor at every step) a batch of 1 takes about
5.5 ms per env step.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from envs import render2d
from envs.base import RENDER_SIZE
from envs.controllers import Genes
from envs.mjx import ant_maze as am
from envs.mjx import import_mjx
from envs.mjx.ant_maze import AntState

TIMESTEP = 0.0165 / 4
FRAME_SKIP = 4
GRAVITY = 9.8
START_Z = 0.75  # the torso's height in the model (and pybullet-gym's initial_z)
MAX_TORQUE = 2.5 * 100.0  # WalkerBase power x XmlBasedRobot power_coef, N m at |a| = 1
DENSITY = 1000.0  # pybullet's MJCF importer's, for every body without <inertial>
FRICTION = 1.5 * 0.8  # ant geoms x StadiumScene floor, Bullet's product
BOUND = 3.0  # the episode ends once abs(x) or abs(y) of the parts' mean reaches it
CUTOFF_STEPS = 500.0  # DMPAgent.evaluate: zero once t / 500 > L
CAMERA_HEIGHT, CAMERA_FOV_DEG = 8.0, 60.0
VIEW_HALF = CAMERA_HEIGHT * float(np.tan(np.radians(CAMERA_FOV_DEG / 2)))  # 4.6188 m on the floor
ANT_COLOR = (0.2, 0.3, 0.4)  # pybullet-gym's walker_base_env reset
# pybullet_data's body and geom names per leg: (leg body, thigh body, foot body), (hip link,
# thigh, shin) geoms. The leg directions and ankle axes are gym's (ant_maze.LEGS).
BODIES = (("front_left_leg", "aux_1", "front_left_foot"), ("front_right_leg", "aux_2", "front_right_foot"),
          ("left_back_leg", "aux_3", "left_back_foot"), ("right_back_leg", "aux_4", "right_back_foot"))
GEOMS = (("aux_1_geom", "left_leg_geom", "left_ankle_geom"), ("aux_2_geom", "right_leg_geom", "right_ankle_geom"),
         ("aux_3_geom", "back_leg_geom", "third_ankle_geom"), ("aux_4_geom", "rightback_leg_geom", "fourth_ankle_geom"))
ACTUATED = tuple(f"{kind}_{i}" for i in range(1, 5) for kind in ("hip", "ankle"))  # ordered_joints


def model_xml(hip_range_deg: float = 40.0, ankle_range_deg: tuple[float, float] = (30.0, 100.0),
              solver_iterations: int = 100, ls_iterations: int = 50) -> str:
    """The MJCF of the ant on a floor. Ankles of legs 1 and 4 bend in [lo, hi] deg, of 2 and 3 in
    [-hi, -lo] (the sign of gym's ranges in ant_maze.LEGS)."""
    lo, hi = float(ankle_range_deg[0]), float(ankle_range_deg[1])
    hip_range_deg = float(hip_range_deg)
    legs = []
    for i, (((dx, dy), axis, (gym_lo, _)), (leg, thigh, foot), (g_hip, g_thigh, g_shin)) in enumerate(
            zip(am.LEGS, BODIES, GEOMS), start=1):
        a_lo, a_hi = (lo, hi) if gym_lo > 0 else (-hi, -lo)
        a, b = f"{0.2 * dx:g} {0.2 * dy:g}", f"{0.4 * dx:g} {0.4 * dy:g}"
        legs.append(f"""
      <body name="{leg}">
        <geom name="{g_hip}" fromto="0 0 0 {a} 0"/>
        <body name="{thigh}" pos="{a} 0">
          <joint name="hip_{i}" axis="0 0 1" range="{-hip_range_deg!r} {hip_range_deg!r}"/>
          <geom name="{g_thigh}" fromto="0 0 0 {a} 0"/>
          <body name="{foot}" pos="{a} 0">
            <joint name="ankle_{i}" axis="{axis[0]} {axis[1]} {axis[2]}" range="{a_lo!r} {a_hi!r}"/>
            <geom name="{g_shin}" fromto="0 0 0 {b} 0"/>
          </body>
        </body>
      </body>""")
    motors = "\n".join(f'    <motor joint="{j}" gear="1" ctrllimited="true" ctrlrange="{-MAX_TORQUE:g} {MAX_TORQUE:g}"/>'
                       for j in ACTUATED)
    return f"""<mujoco model="ant">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option timestep="{TIMESTEP!r}" gravity="0 0 {-GRAVITY:g}" iterations="{solver_iterations}" ls_iterations="{ls_iterations}"/>
  <default>
    <joint type="hinge" limited="true"/>
    <!-- The ant: contype 1, conaffinity 0, so it touches the floor (conaffinity 1), never itself. -->
    <geom type="capsule" size="{am.LEG_RADIUS}" density="{DENSITY:g}" contype="1" conaffinity="0" condim="3"
          friction="{FRICTION:g} 0.005 0.0001" rgba="{ANT_COLOR[0]} {ANT_COLOR[1]} {ANT_COLOR[2]} 1"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="40 40 40" conaffinity="1" friction="{FRICTION:g} 0.005 0.0001" rgba="1 1 1 1"/>
    <body name="torso" pos="0 0 {START_Z:g}">
      <freejoint name="root"/>
      <geom name="torso_geom" type="sphere" size="0.25"/>{''.join(legs)}
    </body>
  </worldbody>
  <actuator>
{motors}
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=8)
def _models(hip_range_deg: float, ankle_range_deg: tuple[float, float], solver_iterations: int, ls_iterations: int):
    """(MjModel, mjx.Model, mjx.Data at qpos0), built once per setting."""
    return am.build_models(model_xml(hip_range_deg, ankle_range_deg, solver_iterations, ls_iterations), Ant.name)


@dataclasses.dataclass(frozen=True)
class SinusoidalDMP:
    """TAXONS' sinusoidal DMP agent (DMPAgent with DMPSin): per joint A sin(2 pi t / P), all zero
    once t / 500 > L. Genome: per joint (P, A), then L (the code's genome list). Genes: P
    U(10, 50) unclipped, A N(0, 1) clipped to +-5, L U(0.5, 1) clipped to [0, 1]; every gene
    mutated whenever its agent is."""

    n_joints: int = 8
    cutoff_steps: float = CUTOFF_STEPS

    @property
    def genome_size(self) -> int:
        return 2 * self.n_joints + 1

    @property
    def output_size(self) -> int:
        return self.n_joints

    @property
    def genes(self) -> Genes:
        joint = [Genes.group(1, ("uniform", 10.0, 50.0), False, None), Genes.group(1, "normal", False, (-5.0, 5.0))]
        return Genes.concat(joint * self.n_joints + [Genes.group(1, ("uniform", 0.5, 1.0), False, (0.0, 1.0))])

    def decode(self, genome):
        """(periods (joints,), amplitudes (joints,) clipped to +-5, action length)."""
        per_joint = genome[:-1].reshape(self.n_joints, 2)
        return per_joint[:, 0], jnp.clip(per_joint[:, 1], -5.0, 5.0), genome[-1]

    def __call__(self, params, obs, t):
        period, amplitude, action_len = params
        t = jnp.asarray(t, jnp.float32)
        safe = jnp.where(period == 0, 1.0, period)
        wave = jnp.where(period == 0, 0.0, amplitude * jnp.sin(2 * jnp.pi * t / safe))
        return jnp.where(t / self.cutoff_steps <= action_len, wave, 0.0)


@dataclasses.dataclass(frozen=True, eq=False)
class Ant:
    name: ClassVar[str] = "ant"
    #: 300 in the TAXONS code (scripts/parameters.py); the thesis text says 500.
    episode_length: int = 300
    #: The key of the joints' reset noise.
    reset_seed: int = 0
    #: The episode ends once the torso's z is below this: -0.49 is the code's test (z + 0.75 >
    #: 0.26 to stay alive, never failed on the floor); 0.26 the test its comment means.
    torso_min_z: float = 0.26 - START_Z
    #: Joint ranges (deg): pybullet's ant.xml (hips +-40, ankles [30, 100]); gym's: 30, (30, 70).
    hip_range_deg: float = 40.0
    ankle_range_deg: tuple[float, float] = (30.0, 100.0)
    #: The constraint solver's (Newton) iteration limits; MuJoCo's defaults.
    solver_iterations: int = 100
    ls_iterations: int = 50

    controller: ClassVar[SinusoidalDMP] = SinusoidalDMP()
    descriptor_low: ClassVar[tuple[float, float]] = (-3.5, -3.5)
    descriptor_high: ClassVar[tuple[float, float]] = (3.5, 3.5)
    reward_centers: ClassVar[np.ndarray] = np.zeros((0, 2), np.float32)  # none: the thesis defines none
    reward_radii: ClassVar[np.ndarray] = np.zeros((0,), np.float32)
    render_state_size: ClassVar[int] = 4  # torso x, y, z, yaw
    can_terminate: ClassVar[bool] = True
    y_down: ClassVar[bool] = False
    background_bounds: ClassVar[tuple] = ((-VIEW_HALF, -VIEW_HALF), (VIEW_HALF, VIEW_HALF))  # the camera's view
    #: The robot's radius in frames (m): the torso with its hip links and thighs.
    render_robot_radius: ClassVar[float] = 0.65

    def __post_init__(self):
        am.check_episode_and_solver(self)
        if not 0 < self.hip_range_deg <= 180:
            raise ValueError(f"Ant.hip_range_deg={self.hip_range_deg}: must be in (0, 180]")
        lo, hi = self.ankle_range_deg
        if not 0 <= lo < hi <= 180:
            raise ValueError(f"Ant.ankle_range_deg={self.ankle_range_deg}: need 0 <= low < high <= 180")
        models = _models(float(self.hip_range_deg), (float(lo), float(hi)), int(self.solver_iterations),
                         int(self.ls_iterations))
        am.attach_models(self, models)
        object.__setattr__(self, "_grid", render2d.pixel_centers(*self.background_bounds, y_down=False))

    def background_image(self, size: int = 256) -> np.ndarray:
        """The floor from above (size, size, 3): white."""
        return np.ones((size, size, 3), np.float32)

    def reset(self) -> AntState:
        d = self._data0
        noise = jax.random.uniform(jax.random.PRNGKey(self.reset_seed), (self.mj_model.nu,), d.qpos.dtype, -0.1, 0.1)
        return AntState(d.qpos.at[7:].add(noise), jnp.zeros_like(d.qvel), jnp.zeros_like(d.qvel))

    def step(self, state: AntState, action, t=None) -> AntState:
        """One env step: torques 250 clip(a, -1, 1), 4 physics steps. A step that would leave the
        state non-finite leaves it as it was (pybullet-gym ends the episode there)."""
        torque = MAX_TORQUE * jnp.clip(action, -1.0, 1.0)
        d = self._data0.replace(qpos=state.qpos, qvel=state.qvel, qacc_warmstart=state.qacc_warmstart, ctrl=torque)
        d = am.physics_steps(self.name, self.mjx_model, d, FRAME_SKIP)
        new = AntState(d.qpos, d.qvel, d.qacc_warmstart)
        ok = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, state)

    def observe(self, state: AntState):
        return jnp.zeros((0,), jnp.float32)  # open loop

    def parts(self, state: AntState):
        """(21, 3) pybullet-gym's parts: the 13 bodies' centres of mass, then the 8 hinges' anchors."""
        _, mjx = import_mjx(self.name)
        d = mjx.kinematics(self.mjx_model, self._data0.replace(qpos=state.qpos))
        return jnp.concatenate([d.xipos[1:], d.xanchor[1:]])

    def position(self, state: AntState):
        """The mean xy of the parts (pybullet-gym's robot.body_xyz[:2])."""
        return self.parts(state)[:, :2].mean(0)

    def done(self, state: AntState):
        out = jnp.any(jnp.abs(self.position(state)) >= BOUND)
        return out | (state.qpos[2] < self.torso_min_z)

    def descriptor(self, state: AntState):
        return self.position(state)

    def reward(self, state: AntState):
        return jnp.float32(0.0), jnp.int32(-1)  # no reward areas

    def render_state(self, state: AntState):
        return jnp.stack([state.qpos[0], state.qpos[1], state.qpos[2], am.torso_yaw(state.qpos)])

    def render(self, render_state):
        """The floor with the ant's disk and heading dot, as the camera 8 m up sees them: a point
        at height z appears at xy 8 / (8 - z), its size scaled alike."""
        pixel = 2 * VIEW_HALF / RENDER_SIZE
        xy, z, yaw = render_state[:2], render_state[2], render_state[3]
        scale = CAMERA_HEIGHT / jnp.maximum(CAMERA_HEIGHT - z, 1e-3)
        radius = self.render_robot_radius * scale
        centre = xy * scale
        head = centre + 0.6 * radius * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
        image = jnp.ones(self._grid.shape[:2] + (3,), jnp.float32)
        image = render2d.paint(image, render2d.disk(self._grid, centre, radius, pixel), ANT_COLOR)
        return render2d.paint(image, render2d.disk(self._grid, head, 0.4 * radius, pixel), render2d.BLACK)

    def model_summary(self) -> dict[str, Any]:
        """Sizes that set the cost of a physics step: contacts (all candidate pairs, active or
        not) and constraint rows."""
        return am.mjx_summary(self.mj_model, self._data0)
