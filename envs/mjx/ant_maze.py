"""Robotic ant maze (SERENE): a MuJoCo ant walks a walled maze towards two goal areas, on MJX.

This module owns the model (our own MJCF of the authors' `ant_obstaclesbig2.xml` from the facts
in the fidelity audit and SPEC §3: RK4, dt 0.005, 5 physics steps per env step; gym's ant with a
sphere torso r 0.25, since MJX has no ellipsoid-box collision, and a head sphere r 0.25 at
(0.4, 0, 0.25); explicit masses, 41.45 kg in all, torso + head 14.91 kg split by the original's
densities 5 and 0.01 (the head weighs 0.03 kg, AUDIT #32), the legs sharing the rest in
proportion to their capsules' volumes, instead of the original's invisible 25.7-tonne
"monster" and `settotalmass`; hips +-30 deg, ankles [30, 70] / [-70, -30] deg, joint damping and
armature 1, 8 motors of gear 150 with controls in [-1, 1]; friction (1, 0.5, 0.5), margin 0.01;
border walls at x, y = -30 and 40 (closed at the corners) and three inner walls ending at their
end points, 0.6 thick and 4 high; every ant geom
collides with the floor and the walls, never with itself) and the task: the torso starts at
(-25, -25, 0.6) with the joints at 0 (outside the ankles' ranges, as gym's ant: the limits push
them in); inputs qpos (15) + qvel (14) with qpos[:2] replaced by (xy - 5) / 70; the
29-10-10-10-8 controller (genome 574); reset noise qpos U(+-0.1), qvel 0.1 N(0, 1) drawn from the
fixed key `reset_seed` (an episode is a pure function of the genome, as the authors' reseeding
made it; the noisy quaternion is normalised); 3000 steps, no early end; reward areas (35, -25)
and (-25, 35) radius 3 paid at the end; descriptor the final (xy - 5) / 70 in [-0.5, 0.5]^2; a
top-down 64x64 frame of the arena (white floor, red reward areas, walls at their true width, so
grey where they cover part of a 1.1 m pixel; the ant a blue disk of radius 1.2 m with a black
dot towards its heading). The goal boxes of the original (collidable, at z = 3, out of the ant's
reach) are drawn but do not collide: each would add 14 box pairs to every collision pass.
mujoco is imported when the env is built (`envs.mjx.import_mjx`); the MJX model is MJX's JAX
implementation. On 2 CPU cores a jitted env step compiles in about 40 s.

MJX against C MuJoCo on this model (tests/test_ant_maze.py): 1e-5 apart over 10 env steps in
flight, standing, and standing under the motors; from a foot's landing or sliding they part,
because MJX's plane contacts take another tangent frame than C MuJoCo's (which follows the
capsule), and the pyramidal friction cone (the original's, MuJoCo's default) turns with it.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs import render2d
from envs.base import area_reward
from envs.controllers import MLPController
from envs.geometry import Walls, walls_from_segments
from envs.mjx import import_mjx

TIMESTEP = 0.005
FRAME_SKIP = 5
START = (-25.0, -25.0, 0.6)  # torso position; the legs start at their joints' zero
ARENA = (-30.0, 40.0)  # the border walls' centre lines, in x and in y
WALL_HALF_WIDTH, WALL_HEIGHT = 0.3, 4.0
# Wall centre lines (x1, y1, x2, y2): the border, then x = -15 for y in [3, 37], y = -15 for
# x in [-16, 10], x = 10 for y in [-30, 0].
WALL_SEGMENTS = np.array(
    [(-30, -30, 40, -30), (-30, 40, 40, 40), (-30, -30, -30, 40), (40, -30, 40, 40),
     (-15, 3, -15, 37), (-16, -15, 10, -15), (10, -30, 10, 0)], np.float32)
REWARD_CENTERS = np.array([[35.0, -25.0], [-25.0, 35.0]], np.float32)
REWARD_RADII = np.array([3.0, 3.0], np.float32)
ANT_MASS, TORSO_MASS = 41.45, 14.91  # the original's ant and its torso body (torso + head)
# The original gives the head sphere density 0.01 against the torso's 5 (two spheres of one
# volume), so the torso body's mass sits almost all in the torso: the head weighs ~0.03 kg.
TORSO_DENSITY, HEAD_DENSITY = 5.0, 0.01
N_BORDER_WALLS = 4  # WALL_SEGMENTS' first four; only they extend past their end points
LEG_RADIUS = 0.08
# gym's ant legs: (direction in the xy plane, ankle axis, ankle range in degrees). Each leg is
# a hip link (on the torso, no joint), a thigh after the hip joint and a shin after the ankle.
LEGS = (((1, 1), (-1, 1, 0), (30, 70)), ((-1, 1), (1, 1, 0), (-70, -30)),
        ((-1, -1), (-1, 1, 0), (-70, -30)), ((1, -1), (1, 1, 0), (30, 70)))
ACTUATED = ("hip_4", "ankle_4", "hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3")  # gym's order


def _capsule_volume(length: float) -> float:
    return np.pi * LEG_RADIUS**2 * length + 4.0 / 3.0 * np.pi * LEG_RADIUS**3


def model_xml(solver_iterations: int = 100, ls_iterations: int = 50) -> str:
    """The MJCF of the ant and the maze. The legs share the ant's mass less the torso's in
    proportion to their capsules' volumes (the original's uniform density); the torso and the
    head, two spheres alike, share the torso's by their densities."""
    hip, shin = 0.2 * np.sqrt(2), 0.4 * np.sqrt(2)
    per_volume = (ANT_MASS - TORSO_MASS) / (4 * (2 * _capsule_volume(hip) + _capsule_volume(shin)))
    m_hip, m_shin = per_volume * _capsule_volume(hip), per_volume * _capsule_volume(shin)
    legs = []
    for i, ((dx, dy), axis, (lo, hi)) in enumerate(LEGS, start=1):
        a, b = f"{0.2 * dx:g} {0.2 * dy:g}", f"{0.4 * dx:g} {0.4 * dy:g}"
        legs.append(f"""
      <body name="leg_{i}">
        <geom name="hip_{i}_geom" fromto="0 0 0 {a} 0" mass="{m_hip:.12g}"/>
        <body name="thigh_{i}" pos="{a} 0">
          <joint name="hip_{i}" axis="0 0 1" range="-30 30"/>
          <geom name="thigh_{i}_geom" fromto="0 0 0 {a} 0" mass="{m_hip:.12g}"/>
          <body name="shin_{i}" pos="{a} 0">
            <joint name="ankle_{i}" axis="{axis[0]} {axis[1]} {axis[2]}" range="{lo} {hi}"/>
            <geom name="shin_{i}_geom" fromto="0 0 0 {b} 0" mass="{m_shin:.12g}"/>
          </body>
        </body>
      </body>""")
    walls = []
    for k, (x1, y1, x2, y2) in enumerate(WALL_SEGMENTS):
        hx, hy = _wall_half_extents(k, x1, y1, x2, y2)
        walls.append(f'    <geom name="wall_{k}" type="box" pos="{(x1 + x2) / 2:g} {(y1 + y2) / 2:g} {WALL_HEIGHT / 2:g}" '
                     f'size="{hx:g} {hy:g} {WALL_HEIGHT / 2:g}" conaffinity="1" rgba="0.4 0.4 0.4 1"/>')
    goals = [f'    <geom name="goal_{k}" type="box" pos="{x:g} {y:g} 3" size="0.5 0.5 0.5" contype="0" '
             f'conaffinity="0" rgba="1 0 0 1"/>' for k, (x, y) in enumerate(REWARD_CENTERS)]
    motors = "\n".join(f'    <motor joint="{j}" gear="150" ctrllimited="true" ctrlrange="-1 1"/>' for j in ACTUATED)
    torso_mass = TORSO_MASS * TORSO_DENSITY / (TORSO_DENSITY + HEAD_DENSITY)
    head_mass = TORSO_MASS * HEAD_DENSITY / (TORSO_DENSITY + HEAD_DENSITY)
    return f"""<mujoco model="ant_maze">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option integrator="RK4" timestep="{TIMESTEP}" iterations="{solver_iterations}" ls_iterations="{ls_iterations}"/>
  <default>
    <joint type="hinge" limited="true" armature="1" damping="1"/>
    <!-- The ant: contype 1, conaffinity 0, so it touches the floor and the walls (conaffinity
         1) and never itself. -->
    <geom type="capsule" size="{LEG_RADIUS}" contype="1" conaffinity="0" condim="3" friction="1 0.5 0.5"
          margin="0.01" rgba="0.8 0.6 0.4 1"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="40 40 40" pos="5 5 0" conaffinity="1" rgba="0.8 0.9 0.8 1"/>
{chr(10).join(walls)}
{chr(10).join(goals)}
    <body name="torso" pos="{START[0]:g} {START[1]:g} {START[2]:g}">
      <freejoint name="root"/>
      <geom name="torso_geom" type="sphere" size="0.25" mass="{torso_mass:.12g}"/>
      <geom name="head_geom" type="sphere" size="0.25" pos="0.4 0 0.25" mass="{head_mass:.12g}"/>{''.join(legs)}
    </body>
  </worldbody>
  <actuator>
{motors}
  </actuator>
</mujoco>
"""


def _wall_half_extents(k: int, x1: float, y1: float, x2: float, y2: float) -> tuple[float, float]:
    """Half extents (x, y) of wall k's box. The border walls extend half a thickness past their
    end points, closing the corners; the inner walls end at their end points, as the original's
    (so the gap between the x = -15 wall and the border at y = 40 is 2.7 m)."""
    over = WALL_HALF_WIDTH if k < N_BORDER_WALLS else 0.0
    along_x = abs(x2 - x1) >= abs(y2 - y1)
    hx = abs(x2 - x1) / 2 + (over if along_x else WALL_HALF_WIDTH)
    hy = abs(y2 - y1) / 2 + (WALL_HALF_WIDTH if along_x else over)
    return float(hx), float(hy)


def maze_walls() -> Walls:
    """The walls' footprints in the plane, for frames: the model's boxes."""
    seg = WALL_SEGMENTS.reshape(-1, 2, 2)
    unit = (seg[:, 1] - seg[:, 0]) / np.linalg.norm(seg[:, 1] - seg[:, 0], axis=-1, keepdims=True)
    over = np.where(np.arange(len(seg)) < N_BORDER_WALLS, WALL_HALF_WIDTH, 0.0)[:, None]
    ends = np.stack([seg[:, 0] - over * unit, seg[:, 1] + over * unit], 1)
    return walls_from_segments(ends.reshape(-1, 4), WALL_HALF_WIDTH)


def build_models(xml: str, env_name: str):
    """(MjModel, mjx.Model, mjx.Data at qpos0) of an MJCF. The MJX ones use the pure-JAX
    implementation (`impl="jax"` where this mujoco-mjx has the argument, older releases have
    only that one). Shared by the MJX environments."""
    mujoco, mjx = import_mjx(env_name)
    mj_model = mujoco.MjModel.from_xml_string(xml)
    try:
        mjx_model, data0 = mjx.put_model(mj_model, impl="jax"), mjx.make_data(mj_model, impl="jax")
    except TypeError:
        mjx_model, data0 = mjx.put_model(mj_model), mjx.make_data(mj_model)
    return mj_model, mjx_model, data0


def check_episode_and_solver(env) -> None:
    """The settings every MJX env shares: an episode of at least one step and the constraint
    solver's iteration limits >= 1, checked before any model is built."""
    if int(env.episode_length) < 1:
        raise ValueError(f"episode_length={env.episode_length}: must be >= 1")
    for field in ("solver_iterations", "ls_iterations"):
        if int(getattr(env, field)) < 1:
            raise ValueError(f"{type(env).__name__}.{field}={getattr(env, field)}: must be >= 1")


def attach_models(env, models) -> None:
    """Set (MjModel, mjx.Model, mjx.Data) on a frozen env as `mj_model`, `mjx_model`, `_data0`."""
    for attr, value in zip(("mj_model", "mjx_model", "_data0"), models):
        object.__setattr__(env, attr, value)


def physics_steps(env_name: str, mjx_model, data, n: int):
    """`n` MJX physics steps (one env step), as one scan."""
    _, mjx = import_mjx(env_name)
    data, _ = jax.lax.scan(lambda d, _: (mjx.step(mjx_model, d), None), data, None, length=n)
    return data


def torso_yaw(qpos):
    """The heading (rad) of a free body's quaternion qpos[3:7] (w, x, y, z)."""
    w, x, y, z = (qpos[3 + i] for i in range(4))
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def mjx_summary(mj_model, data0) -> dict[str, Any]:
    """Sizes that set the cost of a physics step: contacts (all candidate pairs, active or
    not) and constraint rows."""
    impl = getattr(data0, "_impl", data0)  # mujoco-mjx >= 3.3 keeps them in the implementation's data
    return {"nq": mj_model.nq, "nv": mj_model.nv, "nu": mj_model.nu, "ncon": int(impl.ncon), "nefc": int(impl.nefc)}


@functools.lru_cache(maxsize=8)
def _models(solver_iterations: int, ls_iterations: int):
    """(MjModel, mjx.Model, mjx.Data at qpos0), built once per solver setting."""
    return build_models(model_xml(solver_iterations, ls_iterations), AntMaze.name)


@flax.struct.dataclass
class AntState:
    """What an env step needs of mjx.Data: the rest is recomputed by the first forward pass."""

    qpos: jax.Array  # (15,) torso xyz, torso quaternion (w, x, y, z), 8 joint angles
    qvel: jax.Array  # (14,)
    qacc_warmstart: jax.Array  # (14,) the constraint solver's warm start, as MuJoCo keeps it


@dataclasses.dataclass(frozen=True, eq=False)
class AntMaze:
    name: ClassVar[str] = "antmaze"
    #: 3000 in SERENE (STAX: 1000).
    episode_length: int = 3000
    #: The key of the reset noise (the authors reseed with the run's seed before each episode).
    reset_seed: int = 0
    #: The constraint solver's (Newton) iteration limits; MuJoCo's defaults. Each stops earlier
    #: once converged, but under vmap a loop runs until every episode of the batch converges.
    solver_iterations: int = 100
    ls_iterations: int = 50

    controller: ClassVar[MLPController] = MLPController((29, 10, 10, 10, 8))
    descriptor_low: ClassVar[tuple[float, float]] = (-0.5, -0.5)
    descriptor_high: ClassVar[tuple[float, float]] = (0.5, 0.5)
    reward_centers: ClassVar[np.ndarray] = REWARD_CENTERS
    reward_radii: ClassVar[np.ndarray] = REWARD_RADII
    render_state_size: ClassVar[int] = 3  # torso x, y, yaw
    can_terminate: ClassVar[bool] = False
    y_down: ClassVar[bool] = False
    background_bounds: ClassVar[tuple] = ((-0.5, -0.5), (0.5, 0.5))  # the frame spans the arena
    #: The robot's radius in frames (m): about its legs' reach, so that it covers a pixel or two.
    render_robot_radius: ClassVar[float] = 1.2

    def __post_init__(self):
        check_episode_and_solver(self)
        attach_models(self, _models(int(self.solver_iterations), int(self.ls_iterations)))
        object.__setattr__(self, "_background", self.background_image(64))
        lo, hi = ARENA
        object.__setattr__(self, "_grid", render2d.pixel_centers((lo, lo), (hi, hi), y_down=False))

    @staticmethod
    def normalize_xy(xy):
        """World xy -> the inputs' and the descriptor's (xy - 5) / 70."""
        return (xy - 5.0) / 70.0

    def background_image(self, size: int = 280) -> np.ndarray:
        """The arena from above (size, size, 3), y up (row 0 is y = 40): white floor, red reward
        areas, black walls."""
        lo, hi = ARENA
        shift = lambda w: Walls(w.center - lo, w.axis, w.half_length, w.half_width)
        disks = [(tuple(c - lo), float(r), render2d.RED) for c, r in zip(self.reward_centers, self.reward_radii)]
        # static_background draws y down on [0, 70]^2: shift the world there, then flip the rows.
        image = render2d.static_background(shift(maze_walls()), hi - lo, disks, size=size, supersample=4)
        return np.ascontiguousarray(image[::-1])

    def reset(self) -> AntState:
        d = self._data0
        qpos_key, qvel_key = jax.random.split(jax.random.PRNGKey(self.reset_seed))
        qpos = d.qpos + jax.random.uniform(qpos_key, d.qpos.shape, d.qpos.dtype, -0.1, 0.1)
        qvel = d.qvel + 0.1 * jax.random.normal(qvel_key, d.qvel.shape, d.qvel.dtype)
        # MuJoCo normalises the noisy quaternion in its first integration; do it before.
        qpos = qpos.at[3:7].set(qpos[3:7] / jnp.linalg.norm(qpos[3:7]))
        return AntState(qpos, qvel, jnp.zeros_like(d.qvel))

    def step(self, state: AntState, action, t=None) -> AntState:
        d = self._data0.replace(qpos=state.qpos, qvel=state.qvel, qacc_warmstart=state.qacc_warmstart, ctrl=action)
        d = physics_steps(self.name, self.mjx_model, d, FRAME_SKIP)
        return AntState(d.qpos, d.qvel, d.qacc_warmstart)

    def observe(self, state: AntState):
        return jnp.concatenate([self.normalize_xy(state.qpos[:2]), state.qpos[2:], state.qvel])

    def done(self, state: AntState):
        return jnp.bool_(False)

    def position(self, state: AntState):
        return state.qpos[:2]

    def descriptor(self, state: AntState):
        return self.normalize_xy(self.position(state))

    def reward(self, state: AntState):
        return area_reward(self.position(state), self.reward_centers, self.reward_radii)

    def render_state(self, state: AntState):
        return jnp.stack([state.qpos[0], state.qpos[1], torso_yaw(state.qpos)])

    def render(self, render_state):
        """The background with the ant as a blue disk and its head (the heading) as a black one."""
        pixel = (ARENA[1] - ARENA[0]) / self._background.shape[0]
        xy, yaw = render_state[:2], render_state[2]
        head = xy + 0.6 * self.render_robot_radius * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
        image = render2d.paint(jnp.asarray(self._background), render2d.disk(self._grid, xy, self.render_robot_radius, pixel),
                               render2d.BLUE)
        return render2d.paint(image, render2d.disk(self._grid, head, 0.4 * self.render_robot_radius, pixel), render2d.BLACK)

    def model_summary(self) -> dict[str, Any]:
        """Sizes that set the cost of a physics step: contacts (all candidate pairs, active or
        not) and constraint rows."""
        return mjx_summary(self.mj_model, self._data0)
