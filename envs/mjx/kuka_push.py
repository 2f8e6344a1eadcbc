"""Kuka push (TAXONS): a 7-joint Kuka iiwa arm pushes a cube across a table, seen from the side, on MJX.

This module owns the model (our own MJCF of the authors' PyBullet scene), the motor law, the
via-point controller, the end rule, the descriptor and the frame. Sources: GPaolo/Kuka
envs/kuka_push.py and kuka_no_tray.py (the authors' env), pybullet_envs kuka.py and kukaGymEnv.py
(which they subclass), pybullet_data kuka_iiwa/kuka_with_gripper2.sdf (the arm they load),
kuka_iiwa/model.urdf (the same arm as a joint chain) and table/table.urdf, their
assets/cube_small.urdf; the thesis' TAXONS chapter; the fidelity audit "Facts for what is not
built yet".

Facts, with their source:
- Gravity -10, timestep 1/240 (kukaGymEnv), one physics step per env step (`_actionRepeat = 1`).
- The arm (kuka_with_gripper2.sdf): link poses at zero angles, masses, inertial offsets and
  diagonal inertias (link_7 1.3 kg, where model.urdf says 0.3), joint axes (each the child
  link's z), ranges +-2.96706 / +-2.0944 /
  +-2.96706 / +-2.0944 / +-2.96706 / +-2.0944 / +-3.05433, joint damping 0.5; link_0 has mass
  0, a fixed base. `resetBasePositionAndOrientation(.., [-0.1, 0, 0.07])` places the base's
  centre of mass (PyBullet's base frame, bullet3 issues #2096, #2411), which the SDF puts at
  (-0.1, 0, 0.07) in link_0's frame: so link_0's frame stays at the world origin (the start
  pose then puts link_7 at (0.532, 0, 0.300), kuka.py's `endEffectorPos = [0.537, 0, 0.3]`).
- Start pose (KukaNoTray.reset) 0.00465, 0.69563, -0.00907, -1.72862, 0.00883, 0.71738, -0.00897;
  the pose the arm is reset to before the frame (KukaPush.reset_arm_pose) 1.006418, 0, -0.011401,
  -1.589317, 0.005379, 1.137684, -0.006539.
- Motors (KukaNoTray.applyAction): POSITION_CONTROL of the 7 arm joints, force 200
  (kuka.py maxForce), maxVelocity 1.05 (kuka.py 0.35 x 3), PyBullet's default positionGain 0.1
  and velocityGain 1 (pybullet.c). Bullet's joint motor (btMultiBodyJointMotor) is a velocity
  constraint of target clip(0.1 (q* - q) / dt + q' + 1 (0 - q'), +-maxVelocity) = clip(24 (q* -
  q), +-1.05) rad/s, met with at most 200 N m.
- Table (table.urdf at (0.5, 0, -0.63)): a static box 1.5 x 1 x 0.05 centred 0.6 above its origin,
  so its top is at z = -0.005; lateral friction 1. Four legs 0.1 x 0.1 x 0.58 at (+-0.65, +-0.4,
  0.29) from its origin (drawn only). The authors' plane at z = -1 (drawn only: nothing reaches it).
- Cube (cube_small.urdf): a box of side 0.15, mass 0.1, lateral friction 1, red, spawned at
  (0.7, 0, 0.05) with yaw 3.14. PyBullet computes its inertia from the collision box (loadURDF
  without URDF_USE_INERTIA_FROM_FILE ignores the file's 1 kg m^2) times the file's
  inertia_scaling 3: 3 x 0.1 x 0.15^2 / 6 = 1.125e-3 kg m^2.
- Contact friction is the product of the two bodies' lateral frictions (Bullet's combine):
  cube-table 1, cube or table against an arm link 0.5 (URDF default), against a finger 0.8 (the
  SDF's finger contacts). Restitution 0, no spinning or rolling friction (defaults). The arm
  does not collide with itself (loadSDF without URDF_USE_SELF_COLLISION).
- The episode ends after the step at which the cube's x leaves [0.1, 1.1] or |y| > 0.45 (the
  newer kuka_push.py; the older had x in [0, 1.2]), or at the step counter 1999 (reset's one
  physics step + 1999 env steps: 2000 physics steps, here 2000 env steps).
- Descriptor (the thesis' NS baseline): the cube's final (x, y), in the bounds of the end rule,
  x in [0.1, 1.1], y in [-0.45, 0.45] (the last step can carry it a little beyond them).
- Camera (KukaPush.render): computeViewMatrixFromYawPitchRoll(target (0.65, 0.236, 0), distance
  1.2, yaw 230, pitch -56, roll 0, up axis z) (the code's variables `pitch = 230` and `yaw = -56`
  are passed as yaw and pitch), projection matrix P00 = 0.75, P11 = 1 (90 degrees vertically,
  4:3) onto a 600 x 400 image. PyBullet's view (PhysicsClientC_API.cpp, up axis 2): eye = target +
  Rz(yaw) Rx(pitch) (0, -distance, 0), up = Rz(yaw) Rx(pitch) (0, 0, 1), then an OpenGL lookAt:
  here the eye is at (0.136, 0.667, 0.995), above and to the +y side of the table.
- No reward areas (none in the thesis): `reward_centers` has shape (0, 2); every reward is 0.

Our choices (none is public):
- The controller (`ViaPoints`): the thesis says "a sequence of 5 points in the 7-dimensional joint
  space that need to be reached in a time interval of 2000 timesteps". Genome: 5 via-points x 7
  joints (35 genes), each gene clipped to [-1, 1] and times its joint's limit (ranges are
  symmetric), so a gene beyond +-1 (searches draw N(0, 1) within +-5) holds its joint at a limit.
  Target: linear in time from the start pose to via-point 1, reached after T/5 steps, on to
  via-point 2 after 2T/5, ..., via-point 5 after the last step (T the episode length: step t,
  counted from 0, aims at s = 5 (t + 1) / T along the knots start, 1, ..., 5). The joints then
  follow by PyBullet's motor law above; a segment faster than 1.05 rad/s is not reached in
  time. Declared genes (for `genes="controller"`): U(-1, 1), mutated per gene, clipped to [-1, 1].
- The motor law in MuJoCo: per joint a velocity actuator of gain kv = 200 / 1.05 = 190.5 N m s/rad
  driven to v* = clip(24 (q* - q), +-1.05), which `step` computes before each physics step (the
  ctrlrange clips it too): a joint stalled at the speed limit pushes with exactly 200 N m. Gravity
  is compensated through the actuators (`gravcomp` on the arm's bodies, `actuatorgravcomp`), as
  Bullet's exact velocity constraint leaves gravity no say on the speed, and each joint's total
  actuator force, servo plus the arm's weight, is clipped to +-200 (`actuatorfrcrange`), as
  Bullet's motor carries both within its 200. Integrated implicitly (implicitfast), so that the
  servo is stable at dt = 1/240 for any inertia. Bullet meets v* in one step; here a joint
  approaches it with the time constant (I + kv dt) / kv (a step for the wrist, about three for the
  shoulder, I its inertia). While the force is clipped MJX keeps kv in the implicit step (the
  joint accelerates as if kv dt = 0.79 kg m^2 heavier); C MuJoCo 4.2 integrates it explicitly
  then, which makes a light wrist overshoot wildly when a reversal is clipped: the two agree
  only away from clipping (tests/test_kuka_push.py compares them on motions without reversal).
- Geometry (no meshes): capsules along each link's segment of the chain (radii 0.09 base, 0.07,
  0.07, 0.065, 0.065, 0.06, 0.055, 0.045: about the iiwa's), the gripper rigid (its finger joints
  are not modelled; the original holds them with motors at their start angles): the SDF's base box
  0.05 x 0.05 x 0.1 at 0.044 beyond link_7 and one capsule (r 0.01) per finger from the base to
  the SDF's finger tips (0.235 beyond the gripper base, at y 0.024 and x +-0.015). Arm links' mass,
  centre of mass and inertia are the SDF's (PyBullet would recompute the inertias from the
  meshes' bounding boxes); the gripper's 1.4 kg (its seven 0.2 kg links) is spread over its geoms,
  inertia from their shapes (the SDF's 1 and 0.1 kg m^2 are placeholders PyBullet ignores).
- Collisions are explicit pairs: cube-table, cube against every arm geom, table against every
  arm geom from link_3 on (link_0..2 cannot reach it). The cube starts at rest on the table,
  (0.7, 0, 0.07), not 2 cm inside it at z = 0.05 as spawned (PyBullet pushes it out at once).
- The frame (64 x 64 x 3): the original's projection mapped onto 64 x 64 (what resizing its
  600 x 400 frame would give; the resize is not public). The static scene (floor, table, the arm in
  the reset pose) is ray cast once through MuJoCo (`mj_multiRay`, 4 x 4 rays a pixel) into a
  background, with the share of each pixel the arm covers and its nearest distance there; per
  genome the cube's front faces are projected and filled in jnp on top (anti-aliased by their
  signed distance), except, where the cube lies behind the arm's nearest point in a pixel, for
  the share the arm covers (a pixel-level depth test). The arm in the reset pose stands close
  to the camera and hides about 18% of the descriptor region from it (cube centres with x in
  0.26 .. 0.66, most of the y range; with our capsules, the original's meshes are a little
  larger). Flat colours (no lighting, shadows or textures): floor
  grey, table white (table.urdf's colour), arm light blue (the SDF's link colour), cube red.

mujoco is imported when the env is built (`envs.mjx.import_mjx`); the MJX model is MJX's JAX
implementation. On CPU, XLA's new fusion emitters (the default of jaxlib 0.10) fuse MJX's forward
kinematics of this 8-level chain into kernels whose cost grows exponentially with the depth:
a rollout step at batch 1 costs 15 ms on 2 idle cores (45 ms under load), against 0.3 to 0.6 ms
with the older emitters (`compiler_options()`, for jax.jit; or
XLA_FLAGS=--xla_cpu_use_fusion_emitters=false), which also halve the compile (10 to 20 s).
The shallower ants need no such option: the Ant's 50-step rollout costs 2.48 / 2.66 ms per step
at batch 1 and 54 / 57 ms at batch 32 with the new / older emitters, the ant maze's 21.6 / 23.0 ms.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, ClassVar

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs import render2d
from envs.controllers import Genes
from envs.mjx import import_mjx
from envs.mjx.ant_maze import attach_models, build_models, check_episode_and_solver

TIMESTEP = 1.0 / 240.0
GRAVITY = -10.0
EPISODE_STEPS = 2000
N_JOINTS = 7

# kuka_with_gripper2.sdf, link by link: the link's pose in the model frame at zero angles
# (x, y, z, roll, pitch, yaw), its centre of mass in its own frame, mass, diagonal inertia, and
# the limit of the joint that moves it (its axis is the link's z; ranges are symmetric).
LINKS = (
    ((0, 0, 0.1575, 0, 0, 0), (0, -0.03, 0.12), 4.0, (0.1, 0.09, 0.02), 2.96706),
    ((0, 0, 0.36, 1.5708, 0, -3.14159), (0.0003, 0.059, 0.042), 4.0, (0.05, 0.018, 0.044), 2.0944),
    ((0, 0, 0.5645, 0, 0, 0), (0, 0.03, 0.13), 3.0, (0.08, 0.075, 0.01), 2.96706),
    ((0, 0, 0.78, 1.5708, 0, 0), (0, 0.067, 0.034), 2.7, (0.03, 0.01, 0.029), 2.0944),
    ((0, 0, 0.9645, 0, 0, -3.14159), (0.0001, 0.021, 0.076), 1.7, (0.02, 0.018, 0.005), 2.96706),
    ((0, 0, 1.18, 1.5708, 0, -3.14159), (0, 0.0006, 0.0004), 1.8, (0.005, 0.0036, 0.0047), 2.0944),
    ((0, 0, 1.261, 0, 0, 0), (0, 0, 0.02), 1.3, (0.001, 0.001, 0.001), 3.05433),
)
JOINT_LIMITS = tuple(link[4] for link in LINKS)
JOINT_DAMPING = 0.5
GRIPPER_Z = 1.305  # the gripper's base_link, in the model frame at zero angles
BASE_COM = (-0.1, 0.0, 0.07)  # PyBullet's base position: link_0's centre of mass (link_0 at the origin)
LINK_RADII = (0.09, 0.07, 0.07, 0.065, 0.065, 0.06, 0.055, 0.045)  # ours: link_0 .. link_7
START_POSE = (0.004650348419804516, 0.6956324512525387, -0.009067755447290828, -1.7286201257556935,
              0.008833701273411756, 0.7173796539426073, -0.008965729120192811)
RESET_POSE = (1.006418, 0.0, -0.011401, -1.589317, 0.005379, 1.137684, -0.006539)

MAX_FORCE = 200.0
MAX_VELOCITY = 1.05
POSITION_GAIN = 0.1  # PyBullet's default positionGain (velocityGain 1 cancels the velocity terms)
KV = MAX_FORCE / MAX_VELOCITY  # ours: the velocity servo's gain (190.5 N m s / rad): 200 N m when stalled at 1.05 rad/s

TABLE_ORIGIN = (0.5, 0.0, -0.63)
TABLE_HALF = (0.75, 0.5, 0.025)
TABLE_TOP = TABLE_ORIGIN[2] + 0.6 + TABLE_HALF[2]  # -0.005
TABLE_LEGS = ((-0.65, -0.4), (-0.65, 0.4), (0.65, -0.4), (0.65, 0.4))
FLOOR_Z = -1.0

CUBE_HALF = 0.075
CUBE_MASS = 0.1
CUBE_INERTIA = 3.0 * CUBE_MASS * (2 * CUBE_HALF) ** 2 / 6.0  # the box's, times inertia_scaling 3
CUBE_SPAWN = (0.7, 0.0, 0.05)  # the original's spawn point, 2 cm inside the table top
CUBE_START = (0.7, 0.0, TABLE_TOP + CUBE_HALF)  # ours: at rest on the table
CUBE_YAW = 3.14
ARM_FRICTION, FINGER_FRICTION, CUBE_FRICTION, TABLE_FRICTION = 0.5, 0.8, 1.0, 1.0

X_RANGE = (0.1, 1.1)
Y_MAX = 0.45

CAMERA_TARGET = (0.65, 0.236, 0.0)
CAMERA_DISTANCE = 1.2
CAMERA_YAW = 230.0
CAMERA_PITCH = -56.0
PROJECTION = (0.75, 1.0)  # P00 (x), P11 (y) of the original's projection matrix

FLOOR_RGB = (0.5, 0.5, 0.5)
TABLE_RGB = (1.0, 1.0, 1.0)
ARM_RGB = (0.5, 0.7, 1.0)
CUBE_RGB = (1.0, 0.0, 0.0)
SKY_RGB = (0.7, 0.7, 0.8)  # where a ray meets nothing (no pixel of this camera does)
CUBE_GROUP = 3  # the cube's geom group, left out of the background


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF/SDF fixed-axis roll-pitch-yaw: Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _quat(r: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def _f(v) -> str:
    return " ".join(f"{float(x):.12g}" for x in np.atleast_1d(v))


def model_xml(solver_iterations: int = 100, ls_iterations: int = 50) -> str:
    """The MJCF of the arm, the table and the cube. Body frames are the SDF's link frames (each
    placed relative to its parent from their poses in the model frame), so that joint axes,
    centres of mass and inertias are the SDF's own numbers; every geom collides only through the
    explicit pairs at the end."""
    poses = [(np.zeros(3), np.eye(3))]  # link_0 at the origin
    for (x, y, z, roll, pitch, yaw), *_ in LINKS:
        poses.append((np.array([x, y, z], float), rpy_matrix(roll, pitch, yaw)))
    poses.append((np.array([0.0, 0.0, GRIPPER_Z]), np.eye(3)))  # the gripper's base_link (rpy 0)

    def segment(i):
        """Link i's capsule: from its origin to the next frame's, in its own frame."""
        (p, r), (p_next, _) = poses[i], poses[i + 1]
        return np.zeros(3), r.T @ (p_next - p)

    arm = f'      <geom name="link_0_geom" type="capsule" fromto="0 0 0.09 0 0 0.1" size="{LINK_RADII[0]}" mass="0"/>'
    body = ""
    for i in range(len(LINKS), 0, -1):  # built inside out
        (p, r), (p_parent, r_parent) = poses[i], poses[i - 1]
        (_, com, mass, inertia, limit) = LINKS[i - 1]
        a, b = segment(i)
        child = body or (
            f'<body name="gripper" pos="{_f(r.T @ (poses[-1][0] - p))}" gravcomp="1">\n'
            f'  <geom name="gripper_base" type="box" size="0.025 0.025 0.05" mass="0.2"/>\n'
            f'  <geom name="finger_left" type="capsule" fromto="-0.002 0.024 0.05 -0.015 0.024 0.225" size="0.01" '
            f'mass="0.6"/>\n'
            f'  <geom name="finger_right" type="capsule" fromto="0.002 0.024 0.05 0.015 0.024 0.225" size="0.01" '
            f'mass="0.6"/>\n'
            f'</body>')
        body = (f'<body name="link_{i}" pos="{_f(r_parent.T @ (p - p_parent))}" quat="{_f(_quat(r_parent.T @ r))}" '
                f'gravcomp="1">\n'
                f'  <inertial pos="{_f(com)}" mass="{mass:g}" diaginertia="{_f(inertia)}"/>\n'
                f'  <joint name="J{i - 1}" axis="0 0 1" range="{-limit:g} {limit:g}"/>\n'
                f'  <geom name="link_{i}_geom" type="capsule" fromto="{_f(a)} {_f(b)}" size="{LINK_RADII[i]}"/>\n'
                + "\n".join("  " + line for line in child.splitlines()) + "\n</body>")
    arm += "\n" + "\n".join("      " + line for line in body.splitlines())

    legs = "\n".join(
        f'    <geom name="table_leg_{k}" type="box" pos="{_f(np.add(TABLE_ORIGIN, [x, y, 0.29]))}" '
        f'size="0.05 0.05 0.29" rgba="{_f(TABLE_RGB)} 1"/>' for k, (x, y) in enumerate(TABLE_LEGS))
    arm_geoms = ["link_0_geom"] + [f"link_{i}_geom" for i in range(1, 8)] + ["gripper_base"]
    fingers = ["finger_left", "finger_right"]
    pair = lambda g1, g2, mu: (f'    <pair geom1="{g1}" geom2="{g2}" condim="3" '
                               f'friction="{mu:g} {mu:g} 0.005 0.0001 0.0001"/>')
    pairs = [pair("cube_geom", "table", CUBE_FRICTION * TABLE_FRICTION)]
    pairs += [pair(g, "cube_geom", ARM_FRICTION * CUBE_FRICTION) for g in arm_geoms]
    pairs += [pair(g, "cube_geom", FINGER_FRICTION * CUBE_FRICTION) for g in fingers]
    pairs += [pair(g, "table", ARM_FRICTION * TABLE_FRICTION) for g in arm_geoms[3:]]
    pairs += [pair(g, "table", FINGER_FRICTION * TABLE_FRICTION) for g in fingers]
    motors = "\n".join(
        f'    <velocity name="motor_{j}" joint="J{j}" kv="{KV:.12g}" ctrlrange="{-MAX_VELOCITY:g} {MAX_VELOCITY:g}"/>'
        for j in range(N_JOINTS))
    qpos0 = np.concatenate([START_POSE, CUBE_START, [math.cos(CUBE_YAW / 2), 0, 0, math.sin(CUBE_YAW / 2)]])
    return f"""<mujoco model="kuka_push">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP:.17g}" gravity="0 0 {GRAVITY:g}" integrator="implicitfast"
          iterations="{solver_iterations}" ls_iterations="{ls_iterations}"/>
  <default>
    <joint type="hinge" damping="{JOINT_DAMPING:g}" actuatorfrcrange="{-MAX_FORCE:g} {MAX_FORCE:g}"
           actuatorgravcomp="true"/>
    <geom contype="0" conaffinity="0" rgba="{_f(ARM_RGB)} 1"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" pos="0 0 {FLOOR_Z:g}" size="0 0 1" rgba="{_f(FLOOR_RGB)} 1"/>
    <geom name="table" type="box" pos="{_f(np.add(TABLE_ORIGIN, [0, 0, 0.6]))}" size="{_f(TABLE_HALF)}"
          rgba="{_f(TABLE_RGB)} 1"/>
{legs}
    <body name="link_0">
{arm}
    </body>
    <body name="cube" pos="{_f(CUBE_START)}" quat="{_f(qpos0[10:])}">
      <freejoint name="cube_joint"/>
      <inertial pos="0 0 0" mass="{CUBE_MASS:g}" diaginertia="{_f([CUBE_INERTIA] * 3)}"/>
      <geom name="cube_geom" type="box" size="{_f([CUBE_HALF] * 3)}" group="{CUBE_GROUP}" rgba="{_f(CUBE_RGB)} 1"/>
    </body>
  </worldbody>
  <contact>
{chr(10).join(pairs)}
  </contact>
  <actuator>
{motors}
  </actuator>
  <keyframe>
    <key name="start" qpos="{_f(qpos0)}"/>
  </keyframe>
</mujoco>
"""


def compiler_options() -> dict[str, Any]:
    """Options for `jax.jit(..., compiler_options=...)` that keep this env's steps fast: on CPU the
    older fusion emitters (see the module's docstring); nothing elsewhere."""
    return {"xla_cpu_use_fusion_emitters": False} if jax.default_backend() == "cpu" else {}


def motor_velocity(target, q):
    """PyBullet's POSITION_CONTROL velocity target: clip(positionGain (q* - q) / dt, +-maxVelocity)."""
    return jnp.clip(POSITION_GAIN * (target - q) / TIMESTEP, -MAX_VELOCITY, MAX_VELOCITY)


@dataclasses.dataclass(frozen=True)
class ViaPoints:
    """Our 5-via-point joint-space controller (the original's is not public): genome (5, 7)
    row-major, genes clipped to [-1, 1] and scaled by the joint limits; the target moves linearly
    from `start` through the via-points, reaching via-point k at step k T / n - 1 (T the horizon,
    n the via-points), and stays at the last."""

    horizon: int
    n_points: int = 5
    limits: tuple[float, ...] = JOINT_LIMITS
    start: tuple[float, ...] = START_POSE

    @property
    def genome_size(self) -> int:
        return self.n_points * len(self.limits)

    @property
    def output_size(self) -> int:
        return len(self.limits)

    @property
    def genes(self) -> Genes:
        return Genes.group(self.genome_size, ("uniform", -1.0, 1.0), True, (-1.0, 1.0))

    def decode(self, genome):
        """The knots (n + 1, joints): the start pose, then the via-points in radians."""
        points = jnp.clip(genome.reshape(self.n_points, len(self.limits)), -1.0, 1.0) * jnp.asarray(self.limits)
        return jnp.concatenate([jnp.asarray(self.start, points.dtype)[None], points])

    def __call__(self, knots, obs, t):
        s = jnp.clip((jnp.asarray(t, jnp.float32) + 1.0) * self.n_points / self.horizon, 0.0, self.n_points)
        k = jnp.minimum(jnp.floor(s).astype(jnp.int32), self.n_points - 1)
        return knots[k] + (s - k) * (knots[k + 1] - knots[k])


@functools.lru_cache(maxsize=8)
def _models(solver_iterations: int, ls_iterations: int):
    """(MjModel, mjx.Model, mjx.Data at the start pose), built once per solver setting, with MJX's
    pure-JAX implementation (`impl="jax"` where this mujoco-mjx has the argument)."""
    mujoco, _ = import_mjx(KukaPush.name)
    mj_model, mjx_model, data0 = build_models(model_xml(solver_iterations, ls_iterations), KukaPush.name)
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, mj_data, 0)
    data0 = data0.replace(qpos=jnp.asarray(mj_data.qpos, data0.qpos.dtype))
    return mj_model, mjx_model, data0


def camera(target=CAMERA_TARGET, distance=CAMERA_DISTANCE, yaw=CAMERA_YAW, pitch=CAMERA_PITCH):
    """(eye, right, up, forward) of PyBullet's computeViewMatrixFromYawPitchRoll with up axis z:
    eye = target + Rz(yaw) Rx(pitch) (0, -distance, 0), up Rz(yaw) Rx(pitch) z, then lookAt."""
    r = rpy_matrix(math.radians(pitch), 0.0, math.radians(yaw))  # Rz(yaw) Rx(pitch)
    eye = np.asarray(target, float) + r @ np.array([0.0, -distance, 0.0])
    up = r @ np.array([0.0, 0.0, 1.0])
    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return eye, right, np.cross(right, forward), forward


def project(points, size: int = 64, cam=None):
    """World points (..., 3) -> continuous pixel coordinates (..., 2) as (column, row) of a
    size x size frame (row 0 at the top; pixel (r, c) covers [c, c + 1) x [r, r + 1)). Works on
    numpy and jnp arrays."""
    eye, right, up, forward = camera() if cam is None else cam
    xnp = jnp if isinstance(points, jax.Array) else np
    d = points - xnp.asarray(eye, points.dtype)
    depth = d @ xnp.asarray(forward, points.dtype)
    x_ndc = PROJECTION[0] * (d @ xnp.asarray(right, points.dtype)) / depth
    y_ndc = PROJECTION[1] * (d @ xnp.asarray(up, points.dtype)) / depth
    return xnp.stack([(x_ndc + 1.0) * size / 2, (1.0 - y_ndc) * size / 2], -1)


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """The static scene through the camera, per pixel of a size x size frame: its colour, the
    share of it the arm covers and the arm's nearest distance from the eye there (inf where
    none), and the unit ray through its centre."""

    image: np.ndarray  # (size, size, 3) in [0, 1]
    arm_cover: np.ndarray  # (size, size)
    arm_depth: np.ndarray  # (size, size), metres
    rays: np.ndarray  # (size, size, 3)


@functools.lru_cache(maxsize=8)
def _scene(solver_iterations: int, ls_iterations: int, size: int, supersample: int) -> Scene:
    """Floor, table and the arm in the reset pose ray cast through MuJoCo (`mj_multiRay`) from
    the eye, supersample^2 rays a pixel averaged; the cube (geom group CUBE_GROUP) left out."""
    mujoco, _ = import_mjx(KukaPush.name)
    m = _models(solver_iterations, ls_iterations)[0]
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    d.qpos[:N_JOINTS] = RESET_POSE
    mujoco.mj_kinematics(m, d)
    eye, right, up, forward = camera()

    def rays_through(n):  # unit rays through the centres of an n x n grid over the frame
        sub = (np.arange(n) + 0.5) / n
        gx, gy = np.meshgrid((2 * sub - 1) / PROJECTION[0], (1 - 2 * sub) / PROJECTION[1])  # rows: y
        r = forward + gx[..., None] * right + gy[..., None] * up
        return r / np.linalg.norm(r, axis=-1, keepdims=True)

    n = size * supersample
    rays = np.ascontiguousarray(rays_through(n).reshape(-1, 3), np.float64)
    geomid = np.zeros(len(rays), np.int32)
    dist = np.zeros(len(rays), np.float64)
    groups = np.ones(6, np.uint8)
    groups[CUBE_GROUP] = 0
    mujoco.mj_multiRay(m, d, np.asarray(eye, np.float64), rays.reshape(-1), groups, 1, -1, geomid, dist, None,
                       len(rays), 1e3)
    hit = geomid >= 0
    colors = np.where(hit[:, None], m.geom_rgba[np.maximum(geomid, 0), :3], np.asarray(SKY_RGB))
    arm = hit & (m.geom_bodyid[np.maximum(geomid, 0)] != 0)  # the world body holds floor and table
    block = lambda a: a.reshape(size, supersample, size, supersample, *a.shape[1:])
    return Scene(image=block(colors).mean((1, 3)).astype(np.float32),
                 arm_cover=block(arm.astype(np.float64)).mean((1, 3)).astype(np.float32),
                 arm_depth=block(np.where(arm, dist, np.inf)).min((1, 3)).astype(np.float32),
                 rays=rays_through(size).astype(np.float32))


def quat_matrix(q):
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first), in jnp."""
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# The cube's corners (signs of x, y, z) and its faces as corner indices, counter-clockwise seen
# from outside, with their outward normals.
CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float32)
FACES = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]], np.int32)
FACE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], np.float32)


@flax.struct.dataclass
class KukaState:
    """What an env step needs of mjx.Data: the rest is recomputed by the first forward pass."""

    qpos: jax.Array  # (14,) the 7 joint angles, the cube's xyz and quaternion (w, x, y, z)
    qvel: jax.Array  # (13,) joint speeds, the cube's linear and angular velocity
    qacc_warmstart: jax.Array  # (13,) the constraint solver's warm start, as MuJoCo keeps it


@dataclasses.dataclass(frozen=True, eq=False)
class KukaPush:
    name: ClassVar[str] = "kuka_push"
    #: The XLA options its programs want (qdjax's Runner passes them to jax.jit): see `compiler_options`.
    compiler_options: ClassVar = staticmethod(compiler_options)
    #: 2000 physics steps of 1/240 s (the original: reset's step + 1999 env steps).
    episode_length: int = EPISODE_STEPS
    #: The constraint solver's (Newton) iteration limits; MuJoCo's defaults.
    solver_iterations: int = 100
    ls_iterations: int = 50

    descriptor_low: ClassVar[tuple[float, float]] = (X_RANGE[0], -Y_MAX)
    descriptor_high: ClassVar[tuple[float, float]] = (X_RANGE[1], Y_MAX)
    reward_centers: ClassVar[np.ndarray] = np.zeros((0, 2), np.float32)
    reward_radii: ClassVar[np.ndarray] = np.zeros((0,), np.float32)
    render_state_size: ClassVar[int] = 7  # cube xyz, quaternion (w, x, y, z)
    can_terminate: ClassVar[bool] = True

    def __post_init__(self):
        check_episode_and_solver(self)
        attach_models(self, _models(int(self.solver_iterations), int(self.ls_iterations)))
        object.__setattr__(self, "_scene", self.scene())
        cols, rows = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
        object.__setattr__(self, "_pixels", np.stack([cols, rows], -1).astype(np.float32))

    @property
    def controller(self) -> ViaPoints:
        return ViaPoints(horizon=int(self.episode_length))

    def scene(self, size: int = 64, supersample: int = 4) -> Scene:
        """The camera's view of the static scene: floor, table, the arm in its reset pose; no cube."""
        return _scene(int(self.solver_iterations), int(self.ls_iterations), size, supersample)

    def reset(self) -> KukaState:
        d = self._data0
        return KukaState(d.qpos, d.qvel, jnp.zeros_like(d.qvel))

    def step(self, state: KukaState, action, t=None) -> KukaState:
        """One physics step with the joints driven towards the targets `action` (7) by the motor law."""
        _, mjx = import_mjx(self.name)
        ctrl = motor_velocity(action, state.qpos[:N_JOINTS])
        d = self._data0.replace(qpos=state.qpos, qvel=state.qvel, qacc_warmstart=state.qacc_warmstart,
                                ctrl=ctrl.astype(self._data0.ctrl.dtype))
        d = mjx.step(self.mjx_model, d)
        return KukaState(d.qpos, d.qvel, d.qacc_warmstart)

    def observe(self, state: KukaState):
        return state.qpos[:N_JOINTS]  # the controller is open loop; the joint angles, for others

    def done(self, state: KukaState):
        x, y = state.qpos[N_JOINTS], state.qpos[N_JOINTS + 1]
        return (x < X_RANGE[0]) | (x > X_RANGE[1]) | (jnp.abs(y) > Y_MAX)

    def position(self, state: KukaState):
        return state.qpos[N_JOINTS:N_JOINTS + 2]

    def descriptor(self, state: KukaState):
        return self.position(state)

    def reward(self, state: KukaState):
        return jnp.float32(0.0), jnp.int32(-1)  # no reward areas

    def render_state(self, state: KukaState):
        return state.qpos[N_JOINTS:N_JOINTS + 7]

    def render(self, render_state):
        """The background with the cube's visible faces filled in red (anti-aliased by one pixel),
        hidden where the arm stands between it and the eye."""
        scene = self._scene
        eye = jnp.asarray(camera()[0], jnp.float32)
        centre, rot = render_state[:3], quat_matrix(render_state[3:7])
        corners = centre + (CUBE_HALF * jnp.asarray(CORNER_SIGNS)) @ rot.T  # (8, 3)
        quads = project(corners)[FACES]  # (6, 4, 2) pixel coordinates of each face's corners
        normals = jnp.asarray(FACE_NORMALS) @ rot.T  # (6, 3)
        offsets = ((centre + CUBE_HALF * normals - eye) * normals).sum(-1)  # (6,) < 0: the face looks at the eye
        nxt = jnp.roll(quads, -1, axis=1)
        edges = nxt - quads  # (6, 4, 2)
        area = (quads[..., 0] * nxt[..., 1] - nxt[..., 0] * quads[..., 1]).sum(-1)
        orient = jnp.where(area >= 0, 1.0, -1.0)  # the quad's turning sense on screen
        p = jnp.asarray(self._pixels)[:, :, None, None, :] - quads  # (64, 64, 6, 4, 2)
        length2 = jnp.maximum((edges * edges).sum(-1), 1e-12)
        cross = edges[..., 0] * p[..., 1] - edges[..., 1] * p[..., 0]
        line = (-orient[:, None] * cross / jnp.sqrt(length2)).max(-1)  # < 0 inside: the nearest edge's
        along_edge = jnp.clip((p * edges).sum(-1) / length2, 0.0, 1.0)
        segment = jnp.linalg.norm(p - along_edge[..., None] * edges, axis=-1).min(-1)  # outside: the nearest point's
        dist = jnp.where(line < 0, line, segment)  # the signed distance to the projected face, in pixels
        near = (offsets < 0) & (dist < 0.5)  # (64, 64, 6): front faces covering part of the pixel
        coverage = jnp.where(near, render2d.coverage_from_distance(dist, 1.0), 0.0).max(-1)
        # Occlusion: the cube's distance along the pixel's ray against the arm's nearest.
        along = jnp.asarray(scene.rays) @ normals.T  # (64, 64, 6)
        depth = jnp.where(near & (along < 0), offsets / jnp.where(along < 0, along, -1.0), jnp.inf).min(-1)
        behind = depth > jnp.asarray(scene.arm_depth)
        coverage = coverage * jnp.where(behind, 1.0 - jnp.asarray(scene.arm_cover), 1.0)
        return render2d.paint(jnp.asarray(scene.image), coverage, CUBE_RGB)

    def model_summary(self) -> dict[str, Any]:
        """Sizes that set the cost of a physics step: contacts (all candidate pairs, active or
        not) and constraint rows."""
        d = self._data0
        impl = getattr(d, "_impl", d)
        return {"nq": self.mj_model.nq, "nv": self.mj_model.nv, "nu": self.mj_model.nu,
                "ncon": int(impl.ncon), "nefc": int(impl.nefc)}
