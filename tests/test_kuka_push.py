"""Tests of the Kuka push env (envs/mjx/kuka_push.py) against the facts in its docstring (GPaolo/Kuka
envs/kuka_push.py and kuka_no_tray.py, pybullet_data's kuka_with_gripper2.sdf, model.urdf and
table.urdf, the authors' cube_small.urdf, ../shared/AUDIT.md): the compiled model read back from
the MjModel; the arm's forward kinematics against a hand computation from model.urdf's joint
origins (numpy rotation matrices, no MuJoCo); our via-point controller and the motor law against
their formulas; the end rule, descriptor and reward at hand-placed states; the physics at rest,
under the motors and against the cube, run by the C MuJoCo on the same MjModel (milliseconds),
with negative controls; the frame against PyBullet's camera recomputed here from its view and
projection matrices. What compiles an MJX rollout (tens of seconds on 2 cores) is marked slow."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")

import envs  # noqa: E402
from envs.base import RENDER_SIZE, evaluate, render_frames  # noqa: E402
from envs.mjx import MissingMuJoCo  # noqa: E402
from envs.mjx import kuka_push as kp  # noqa: E402

LIMITS = (2.96705972839, 2.09439510239, 2.96705972839, 2.09439510239, 2.96705972839, 2.09439510239, 3.05432619099)
START = (0.004650348419804516, 0.6956324512525387, -0.009067755447290828, -1.7286201257556935,
         0.008833701273411756, 0.7173796539426073, -0.008965729120192811)
RESET = (1.006418, 0.0, -0.011401, -1.589317, 0.005379, 1.137684, -0.006539)
# model.urdf's joints lbr_iiwa_joint_1 .. 7: origin xyz and rpy in the parent link's frame (axis z).
PI, HALF = 3.14159265359, 1.57079632679
URDF_JOINTS = (((0, 0, 0.1575), (0, 0, 0)), ((0, 0, 0.2025), (HALF, 0, PI)), ((0, 0.2045, 0), (HALF, 0, PI)),
               ((0, 0, 0.2155), (HALF, 0, 0)), ((0, 0.1845, 0), (-HALF, PI, 0)), ((0, 0, 0.2155), (HALF, 0, 0)),
               ((0, 0.081, 0), (-HALF, PI, 0)))
CAMERA = dict(target=(0.65, 0.236, 0.0), distance=1.2, yaw=230.0, pitch=-56.0)
# The original's projection matrix (column-major, as kuka_push.py passes it to getCameraImage).
PROJECTION = np.array([0.75, 0, 0, 0, 0, 1, 0, 0, 0, 0, -1.0000200271606445, -1, 0, 0, -0.02000020071864128, 0],
                      float).reshape(4, 4).T


@pytest.fixture(scope="module")
def env():
    return envs.make_env("kuka_push", episode_length=40)


@pytest.fixture(scope="module")
def model(env):
    return env.mj_model


@pytest.fixture(scope="module")
def render(env):
    return jax.jit(env.render)


def oid(model, kind, name):
    i = mujoco.mj_name2id(model, kind, name)
    assert i >= 0, name
    return i


def body(model, name):
    return oid(model, mujoco.mjtObj.mjOBJ_BODY, name)


def geom(model, name):
    return oid(model, mujoco.mjtObj.mjOBJ_GEOM, name)


def start_data(model, arm=None):
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    if arm is not None:
        d.qpos[:7] = arm
    mujoco.mj_forward(model, d)
    return d


def motor_step(model, d, target):
    """One physics step under the motor law, in numpy: v* = clip(0.1 (q* - q) / dt, +-1.05)."""
    d.ctrl[:] = np.clip(0.1 * (np.asarray(target) - d.qpos[:7]) * 240.0, -1.05, 1.05)
    mujoco.mj_step(model, d)


def cube_state(x, y, z=0.07, yaw=0.0):
    qpos = np.zeros(14, np.float32)
    qpos[:7] = START
    qpos[7:10] = x, y, z
    qpos[10], qpos[13] = math.cos(yaw / 2), math.sin(yaw / 2)
    return kp.KukaState(jnp.asarray(qpos), jnp.zeros(13), jnp.zeros(13))


# --------------------------------------------------------------------------------------------
# Hand computations, independent of the module


def rot(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return (np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
            @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]]))


def urdf_fk(q):
    """World frames (position, rotation) of link_1 .. link_7 from model.urdf's chain, link_0 at the origin."""
    p, r, frames = np.zeros(3), np.eye(3), []
    for (xyz, rpy), qi in zip(URDF_JOINTS, q):
        p = p + r @ np.array(xyz, float)
        r = r @ rot(*rpy) @ rot(0, 0, qi)
        frames.append((p.copy(), r.copy()))
    return frames


def pybullet_camera():
    """Eye, view matrix of computeViewMatrixFromYawPitchRoll (up axis z: eye rotation
    setEulerZYX(yaw, roll, pitch), eye at (0, -distance, 0) rotated, then lookAt)."""
    yaw, pitch, dist = math.radians(CAMERA["yaw"]), math.radians(CAMERA["pitch"]), CAMERA["distance"]
    r = rot(pitch, 0.0, yaw)  # Rz(yaw) Ry(roll = 0) Rx(pitch)
    target = np.array(CAMERA["target"])
    eye = target + r @ np.array([0, -dist, 0])
    up = r @ np.array([0, 0, 1.0])
    f = (target - eye) / np.linalg.norm(target - eye)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = s, u, -f
    view[:3, 3] = -view[:3, :3] @ eye
    return eye, view


def pixel(point, size=RENDER_SIZE):
    """(column, row) of a world point in a size x size frame: clip = P V p, NDC, rows from the top."""
    _, view = pybullet_camera()
    clip = PROJECTION @ view @ np.append(point, 1.0)
    x, y = clip[0] / clip[3], clip[1] / clip[3]
    return np.array([(x + 1) * size / 2, (1 - y) * size / 2])


def targets(genome, horizon):
    """Our via-point schedule by hand: from the start pose to via-point k at step k T / 5 - 1."""
    via = np.clip(np.asarray(genome, float).reshape(5, 7), -1, 1) * np.array(LIMITS)
    knots = [np.array(START)] + list(via)
    seg = horizon / 5
    out = []
    for t in range(horizon):
        k = min(int((t + 1) // seg), 4) if t + 1 < horizon else 4
        frac = (t + 1) / seg - k
        out.append(knots[k] + frac * (knots[k + 1] - knots[k]))
    return np.array(out)


# --------------------------------------------------------------------------------------------
# The model


def test_timestep_gravity_sizes_and_integrator(env, model):
    assert model.opt.timestep == pytest.approx(1 / 240, rel=1e-12)
    np.testing.assert_array_equal(model.opt.gravity, [0, 0, -10])
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert (model.nq, model.nv, model.nu) == (14, 13, 7)
    assert envs.make_env("kuka_push").episode_length == 2000
    assert env.controller.genome_size == 35 and env.controller.output_size == 7


def test_joints_are_the_sdf_ones(model):
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    assert names == [f"J{i}" for i in range(7)] + ["cube_joint"]
    assert list(model.jnt_qposadr) == list(range(8))
    for j, limit in enumerate(LIMITS):
        assert model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and model.jnt_limited[j]
        np.testing.assert_allclose(model.jnt_range[j], (-limit, limit), atol=1e-5)  # the SDF's 5 decimals
        np.testing.assert_allclose(model.jnt_axis[j], (0, 0, 1))  # each the child link's z
    # The brief's rounded ranges.
    np.testing.assert_allclose(model.jnt_range[:7, 1], [2.967, 2.094, 2.967, 2.094, 2.967, 2.094, 3.054], atol=6e-4)
    np.testing.assert_allclose(model.dof_damping[:7], 0.5)
    np.testing.assert_array_equal(model.dof_damping[7:], 0)
    assert model.jnt_type[7] == mujoco.mjtJoint.mjJNT_FREE


def test_masses_and_inertias_are_the_sdfs(model):
    masses = {f"link_{i}": m for i, m in enumerate((0, 4, 4, 3, 2.7, 1.7, 1.8, 1.3))}
    masses["gripper"] = 1.4  # its seven 0.2 kg links
    for name, mass in masses.items():
        assert model.body_mass[body(model, name)] == pytest.approx(mass, abs=1e-9), name
    np.testing.assert_allclose(model.body_inertia[body(model, "link_1")], (0.1, 0.09, 0.02))
    np.testing.assert_allclose(model.body_ipos[body(model, "link_2")], (0.0003, 0.059, 0.042))
    np.testing.assert_allclose(model.body_inertia[body(model, "link_6")], (0.005, 0.0036, 0.0047))
    np.testing.assert_allclose(model.body_ipos[body(model, "link_7")], (0, 0, 0.02))


def test_base_table_and_floor(model):
    d = start_data(model)
    # PyBullet's base position (-0.1, 0, 0.07) is link_0's centre of mass, which the SDF puts at
    # (-0.1, 0, 0.07) in link_0's frame: the frame is at the origin.
    np.testing.assert_allclose(np.subtract(kp.BASE_COM, (-0.1, 0, 0.07)), 0)
    np.testing.assert_allclose(d.xpos[body(model, "link_0")], 0)
    np.testing.assert_allclose(d.xquat[body(model, "link_0")], (1, 0, 0, 0))
    assert model.body_parentid[body(model, "link_0")] == 0 and model.body_jntnum[body(model, "link_0")] == 0
    t = geom(model, "table")
    assert model.geom_type[t] == mujoco.mjtGeom.mjGEOM_BOX and model.geom_bodyid[t] == 0
    # table.urdf at (0.5, 0, -0.63): a 1.5 x 1 x 0.05 box 0.6 above its origin; its top at -0.005.
    np.testing.assert_allclose(model.geom_pos[t], (0.5, 0, -0.63 + 0.6), atol=1e-12)
    np.testing.assert_allclose(model.geom_size[t], (0.75, 0.5, 0.025))
    assert kp.TABLE_TOP == pytest.approx(-0.005)
    f = geom(model, "floor")
    assert model.geom_type[f] == mujoco.mjtGeom.mjGEOM_PLANE and model.geom_pos[f][2] == -1.0


def test_cube(model):
    c, g = body(model, "cube"), geom(model, "cube_geom")
    assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
    np.testing.assert_allclose(model.geom_size[g], [0.075] * 3)  # a 0.15 m cube
    assert model.body_mass[c] == pytest.approx(0.1)
    # PyBullet's inertia from the collision box, times the URDF's inertia_scaling 3.
    np.testing.assert_allclose(model.body_inertia[c], [3 * 0.1 * 0.15**2 / 6] * 3, rtol=1e-9)
    d = start_data(model)
    # Spawned at (0.7, 0, 0.05) with yaw 3.14, 2 cm inside the table top; here at rest on it.
    np.testing.assert_allclose(d.qpos[7:10], (0.7, 0, -0.005 + 0.075), atol=1e-12)
    np.testing.assert_allclose(d.qpos[10:14], (math.cos(1.57), 0, 0, math.sin(1.57)), atol=1e-12)
    assert kp.CUBE_SPAWN == (0.7, 0.0, 0.05)
    np.testing.assert_allclose(d.qpos[:7], START)  # the arm's start pose (the keyframe)


def test_collisions_are_the_pairs_with_bullets_frictions(model):
    # No automatic collisions: every geom has contype = conaffinity = 0; explicit pairs only.
    np.testing.assert_array_equal(model.geom_contype, 0)
    np.testing.assert_array_equal(model.geom_conaffinity, 0)
    name = lambda g: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
    pairs = {frozenset((name(a), name(b))): (mu, dim) for a, b, mu, dim in
             zip(model.pair_geom1, model.pair_geom2, model.pair_friction[:, 0], model.pair_dim)}
    arm = ["link_0_geom"] + [f"link_{i}_geom" for i in range(1, 8)] + ["gripper_base"]
    expected = {frozenset(("cube_geom", "table")): 1.0}
    expected.update({frozenset((g, "cube_geom")): 0.5 for g in arm})
    expected.update({frozenset((g, "cube_geom")): 0.8 for g in ("finger_left", "finger_right")})
    expected.update({frozenset((g, "table")): 0.5 for g in arm[3:]})
    expected.update({frozenset((g, "table")): 0.8 for g in ("finger_left", "finger_right")})
    assert {k: v[0] for k, v in pairs.items()} == pytest.approx(expected)
    assert all(dim == 3 for _, dim in pairs.values())
    np.testing.assert_array_equal(model.pair_friction[:, 1], model.pair_friction[:, 0])


def test_motors(model):
    for a in range(7):
        assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0]) == f"J{a}"
    kv = 200 / 1.05
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], kv)  # velocity servos
    np.testing.assert_allclose(model.actuator_biasprm[:, 2], -kv)
    np.testing.assert_allclose(model.actuator_ctrlrange, np.tile([-1.05, 1.05], (7, 1)))
    assert model.actuator_ctrllimited.all() and not model.actuator_forcelimited.any()
    # The force limit 200 on each joint's total actuator force, gravity compensation included.
    assert model.jnt_actfrclimited[:7].all()
    np.testing.assert_allclose(model.jnt_actfrcrange[:7], np.tile([-200.0, 200.0], (7, 1)))
    assert model.jnt_actgravcomp[:7].all()
    arm = [body(model, f"link_{i}") for i in range(1, 8)] + [body(model, "gripper")]
    np.testing.assert_array_equal(model.body_gravcomp[arm], 1)
    assert model.body_gravcomp[body(model, "cube")] == 0


# --------------------------------------------------------------------------------------------
# Kinematics


@pytest.mark.parametrize("q", [np.zeros(7), np.array(START), np.array(RESET),
                               np.array([0.7, -1.2, 2.1, 1.5, -2.5, -0.4, 2.9]),
                               np.array([-2.9, 2.0, -0.3, -2.0, 1.1, 2.05, -3.0])])
def test_forward_kinematics_is_model_urdfs_chain(model, q):
    d = mujoco.MjData(model)
    d.qpos[:7] = q
    d.qpos[10] = 1
    mujoco.mj_kinematics(model, d)
    for i, (p, r) in enumerate(urdf_fk(q), start=1):
        b = body(model, f"link_{i}")
        # The SDF rounds pi / 2 and pi to 1.5708 and 3.14159: a few micrometres over the arm.
        np.testing.assert_allclose(d.xpos[b], p, atol=2e-5, err_msg=f"link_{i}")
        np.testing.assert_allclose(d.xmat[b].reshape(3, 3), r, atol=2e-5, err_msg=f"link_{i}")
        np.testing.assert_allclose(d.xaxis[i - 1], r[:, 2], atol=2e-5)  # joint i-1 turns about the link's z
    # The gripper's base 0.044 beyond link_7 along its z.
    p7, r7 = urdf_fk(q)[-1]
    np.testing.assert_allclose(d.xpos[body(model, "gripper")], p7 + r7 @ [0, 0, 0.044], atol=2e-5)


def test_start_pose_puts_the_gripper_behind_the_cube(model):
    d = start_data(model)
    # kuka.py's initial endEffectorPos [0.537, 0, 0.3] (the IK target the start pose came from).
    np.testing.assert_allclose(d.xpos[body(model, "link_7")], (0.537, 0, 0.3), atol=6e-3)
    tips = []
    for f in ("finger_left", "finger_right"):
        g = geom(model, f)
        ends = [d.geom_xpos[g] + sign * model.geom_size[g, 1] * d.geom_xmat[g].reshape(3, 3)[:, 2] for sign in (-1, 1)]
        tips.append(min(ends, key=lambda e: e[2]))
    for tip in tips:  # pointing down, 2 to 3 cm above the table, a few cm behind the cube's face
        assert 0.015 < tip[2] - 0.01 - kp.TABLE_TOP < 0.04 and 0.5 < tip[0] < 0.6
    assert d.ncon == 0  # nothing touches at the start: the arm is clear of the cube and the table


# --------------------------------------------------------------------------------------------
# Controller and motor law


@pytest.mark.parametrize("horizon", [2000, 40, 7])
def test_via_point_schedule(horizon):
    rng = np.random.default_rng(horizon)
    genome = rng.uniform(-1.3, 1.3, 35).astype(np.float32)  # some genes beyond +-1: held at the limits
    ctrl = kp.ViaPoints(horizon=horizon)
    knots = ctrl.decode(jnp.asarray(genome))
    np.testing.assert_allclose(knots[0], START, atol=1e-6)
    np.testing.assert_allclose(knots[1:], np.clip(genome.reshape(5, 7), -1, 1) * np.array(LIMITS), rtol=1e-5,
                               atol=1e-5)
    expected = targets(genome, horizon)
    got = np.asarray(jax.vmap(lambda t: ctrl(knots, None, t))(jnp.arange(horizon)))
    np.testing.assert_allclose(got, expected, atol=2e-5)
    if horizon % 5 == 0:
        for k in range(1, 6):  # via-point k is the target of step k T / 5 - 1
            np.testing.assert_allclose(got[k * horizon // 5 - 1], knots[k], atol=2e-5)
    genes = ctrl.genes
    assert genes.size == 35 and not genes.normal.any() and genes.per_gene.all()
    np.testing.assert_array_equal(genes.init_low, -1)
    np.testing.assert_array_equal(genes.high, 1)


def test_motor_law_is_pybullets_position_control():
    q = jnp.asarray(START, jnp.float32)
    for err, v in ((0.001, 0.024), (-0.02, -0.48), (0.05, 1.05), (-3.0, -1.05), (0.0, 0.0)):
        np.testing.assert_allclose(kp.motor_velocity(q + err, q), np.full(7, v), rtol=1e-4, atol=1e-6)


def test_joint_moves_at_the_speed_limit_and_pushes_with_200(model):
    d = start_data(model)
    target = np.array(START)
    target[0] += 1.0  # the base joint (no gravity about it) towards a target 1 rad away
    speeds = []
    for _ in range(60):
        motor_step(model, d, target)
        speeds.append(d.qvel[0])
    assert max(speeds) < 1.055  # the other joints' reaction lets it overshoot by a fraction of a %
    assert 1.04 < speeds[-1] <= 1.05  # Bullet's maxVelocity, less the joint damping's 0.5 q' / kv
    assert d.qpos[0] - START[0] == pytest.approx(1.05 * 60 / 240, abs=0.02)
    np.testing.assert_allclose(d.qvel[1:7], 0, atol=1e-2)  # the other joints hold
    # At rest and asked for the full speed, a motor gives 200 N m, its limit; with the arm's
    # weight on the shoulder (J1) the total still stops at 200.
    d = start_data(model)
    d.ctrl[:] = 1.05
    mujoco.mj_forward(model, d)
    np.testing.assert_allclose(d.actuator_force, 200, rtol=1e-9)
    assert abs(d.qfrc_gravcomp[1]) > 40
    np.testing.assert_allclose(d.qfrc_actuator[:7], np.clip(200 + d.qfrc_gravcomp[:7], -200, 200), rtol=1e-9)


# --------------------------------------------------------------------------------------------
# The task's pure functions


@pytest.mark.parametrize("xy,done", [((0.7, 0.0), False), ((0.1001, 0.0), False), ((0.0999, 0.0), True),
                                     ((1.0999, 0.3), False), ((1.1001, 0.3), True), ((0.5, 0.4499), False),
                                     ((0.5, 0.4501), True), ((0.5, -0.4501), True), ((1.3, -0.6), True)])
def test_end_rule_and_descriptor(env, xy, done):
    s = cube_state(*xy)
    assert bool(env.done(s)) == done
    np.testing.assert_allclose(env.descriptor(s), xy, rtol=1e-6)
    reward, area = env.reward(s)
    assert float(reward) == 0 and int(area) == -1


def test_bounds_and_no_reward_areas(env):
    assert env.descriptor_low == (0.1, -0.45) and env.descriptor_high == (1.1, 0.45)
    assert env.reward_centers.shape == (0, 2) and env.reward_radii.shape == (0,)
    assert env.can_terminate and env.render_state_size == 7
    s = env.reset()
    assert not bool(env.done(s))
    np.testing.assert_allclose(env.descriptor(s), (0.7, 0), atol=1e-7)
    np.testing.assert_allclose(env.observe(s), START, atol=1e-6)
    np.testing.assert_array_equal(env.render_state(s), s.qpos[7:14])


def test_registry_and_parameter_checks():
    assert envs.ENVIRONMENTS["kuka_push"] is kp.KukaPush
    assert "kuka" in envs.describe(kp.KukaPush).lower()
    for bad in ({"episode_length": 0}, {"solver_iterations": 0}, {"ls_iterations": -1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            envs.make_env("kuka_push", **bad)


def test_missing_mujoco_is_one_clear_error(monkeypatch):
    import sys

    kp._models.cache_clear()
    kp._scene.cache_clear()
    try:
        monkeypatch.setitem(sys.modules, "mujoco", None)
        with pytest.raises(MissingMuJoCo, match="pip install mujoco-mjx"):
            envs.make_env("kuka_push")
    finally:
        monkeypatch.undo()
        kp._models.cache_clear()
        kp._scene.cache_clear()
    assert envs.make_env("kuka_push").mj_model.nq == 14


# --------------------------------------------------------------------------------------------
# Physics (the C MuJoCo on the same MjModel)


def test_cube_at_rest_on_the_table_stays_put(model):
    d = start_data(model)
    q0 = d.qpos.copy()
    for _ in range(60):
        motor_step(model, d, START)
    np.testing.assert_allclose(d.qpos[7:9], q0[7:9], atol=1e-7)
    assert abs(d.qpos[9] - q0[9]) < 5e-4  # settles into the soft contact by a fraction of a mm
    np.testing.assert_allclose(d.qpos[10:14], q0[10:14], atol=1e-6)
    np.testing.assert_allclose(d.qpos[:7], START, atol=1e-6)  # the arm holds its pose
    assert np.abs(d.qvel).max() < 1e-3


def test_without_the_table_pair_the_cube_falls():
    lines = [ln for ln in kp.model_xml().splitlines() if '<pair geom1="cube_geom" geom2="table"' not in ln]
    m = mujoco.MjModel.from_xml_string("\n".join(lines))
    assert m.npair == kp.KukaPush().mj_model.npair - 1
    d = start_data(m)
    for _ in range(60):
        motor_step(m, d, START)
    assert d.qpos[9] < 0.07 - 0.1  # 1/2 g t^2 = 0.13 m in 0.25 s


def test_the_arm_pushes_the_cube_forward(model):
    # Shoulder forward, elbow and wrist opening: the fingers sweep along the table top into the cube.
    genome = np.tile(np.array([0, 1.8, 0, -0.1, 0, 0, 0]) / np.array(LIMITS), 5)
    d = start_data(model)
    for target in targets(genome, 150):
        motor_step(model, d, target)
        if d.qpos[7] > 1.1:
            break
    assert d.qpos[7] > 0.9 and abs(d.qpos[8]) < 0.2
    # Negative control: the same sweep with the arm-cube pairs gone leaves the cube where it was.
    xml = kp.model_xml()
    lines = [ln for ln in xml.splitlines() if not ('<pair' in ln and 'geom2="cube_geom"' in ln)]
    m = mujoco.MjModel.from_xml_string("\n".join(lines))
    d = start_data(m)
    for target in targets(genome, 150):
        motor_step(m, d, target)
    np.testing.assert_allclose(d.qpos[7:9], (0.7, 0), atol=1e-6)


# --------------------------------------------------------------------------------------------
# The frame


def test_camera_is_pybullets(env):
    eye, view = pybullet_camera()
    np.testing.assert_allclose(kp.camera()[0], eye, atol=1e-9)
    np.testing.assert_allclose(eye, (0.136, 0.667, 0.995), atol=1e-3)  # above and to the +y side of the table
    for point in [(0.7, 0, 0.07), (0.1, -0.45, 0), (1.1, 0.45, 0.2), (0.3, 0.3, 0.6), (-0.5, 0.3, -1.0)]:
        np.testing.assert_allclose(kp.project(np.array(point)), pixel(np.array(point)), atol=1e-6)


def visible_floor(point):
    """The eye sees this floor point past the table: its line of sight misses the table top."""
    eye, _ = pybullet_camera()
    t = (kp.TABLE_TOP - eye[2]) / (point[2] - eye[2])
    x, y = eye[:2] + t * (np.asarray(point[:2]) - eye[:2])
    return not (-0.25 <= x <= 1.25 and -0.5 <= y <= 0.5)


def block(image, point):
    c, r = pixel(np.asarray(point, float)).astype(int)
    assert 1 <= c < RENDER_SIZE - 1 and 1 <= r < RENDER_SIZE - 1, point
    return image[r - 1:r + 2, c - 1:c + 2].reshape(-1, 3)


def test_background_floor_table_and_arm(env):
    image = env.scene().image
    assert image.shape == (RENDER_SIZE, RENDER_SIZE, 3) and image.dtype == np.float32
    for p in [(1.0, 0.0, -0.005), (0.9, -0.3, -0.005), (1.1, 0.3, -0.005)]:  # the table top, away from the arm
        np.testing.assert_allclose(block(image, p), np.tile(kp.TABLE_RGB, (9, 1)), atol=1e-6)
    for p in [(1.6, 0.6, -1.0), (2.5, 1.5, -1.0), (3.0, -1.0, -1.0), (0.5, 1.3, -1.0), (2.0, -2.5, -1.0)]:
        assert visible_floor(p)
        np.testing.assert_allclose(block(image, p), np.tile(kp.FLOOR_RGB, (9, 1)), atol=1e-6)
    # The arm in the reset pose: its wrist and elbow joints (hand FK from model.urdf).
    for i in (4, 5, 6):
        p, _ = urdf_fk(RESET)[i]
        c, r = pixel(p).astype(int)
        np.testing.assert_allclose(image[r, c], kp.ARM_RGB, atol=1e-6)
    # Distinct colours, each covering whole regions; nothing else but their mixtures at edges.
    assert len({kp.FLOOR_RGB, kp.TABLE_RGB, kp.ARM_RGB, kp.CUBE_RGB}) == 4
    pure = [np.all(np.abs(image - c) < 1e-6, axis=-1) for c in (kp.FLOOR_RGB, kp.TABLE_RGB, kp.ARM_RGB)]
    assert all(m.sum() > 200 for m in pure)
    assert sum(m.sum() for m in pure) > 0.85 * RENDER_SIZE**2
    assert not np.any(np.all(np.abs(image - kp.CUBE_RGB) < 0.2, axis=-1))  # no cube in the background


@pytest.mark.parametrize("xy,yaw", [((0.7, 0.0), 3.14), ((1.0, 0.3), 0.5), ((0.9, -0.35), -0.3), ((0.15, 0.4), 1.0)])
def test_cube_is_drawn_where_the_camera_puts_it(env, render, xy, yaw):
    state = cube_state(*xy, yaw=yaw)
    frame = np.asarray(render(env.render_state(state)))
    assert frame.shape == (RENDER_SIZE, RENDER_SIZE, 3) and frame.min() >= 0 and frame.max() <= 1
    background = env.scene().image
    changed = np.abs(frame - background).sum(-1)
    red = (frame[..., 0] > 0.9) & (frame[..., 1] < 0.1) & (frame[..., 2] < 0.1)
    assert red.sum() >= 4  # a 15 cm cube at 1 to 1.5 m spans a few pixels
    # Only within the projection of its 8 corners (plus the one-pixel blur), centred on its centre.
    r = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    corners = np.array([[*xy, 0.07] + r @ (0.075 * np.array(s)) for s in kp.CORNER_SIGNS])
    pix = np.array([pixel(c) for c in corners])
    rows, cols = np.nonzero(changed > 0)
    assert cols.min() >= pix[:, 0].min() - 1 and cols.max() + 1 <= pix[:, 0].max() + 1
    assert rows.min() >= pix[:, 1].min() - 1 and rows.max() + 1 <= pix[:, 1].max() + 1
    grid_c, grid_r = np.meshgrid(np.arange(RENDER_SIZE) + 0.5, np.arange(RENDER_SIZE) + 0.5)
    w = changed / changed.sum()
    centroid = np.array([(w * grid_c).sum(), (w * grid_r).sum()])
    np.testing.assert_allclose(centroid, pixel(np.array([*xy, 0.07])), atol=1.0)
    assert np.all(np.abs(frame - kp.CUBE_RGB) < 1e-6, axis=-1).sum() >= 2  # some pixels wholly the cube's red


def test_arm_hides_a_cube_behind_it(env, render):
    scene = env.scene()
    # (0.45, -0.2) is behind the arm's forearm in the reset pose.
    c, r = pixel(np.array([0.45, -0.2, 0.07])).astype(int)
    assert scene.arm_cover[r - 1:r + 2, c - 1:c + 2].min() == 1
    frame = np.asarray(render(env.render_state(cube_state(0.45, -0.2))))
    changed = np.abs(frame - scene.image).sum(-1) > 1e-6
    assert changed.sum() <= 3 and np.all(scene.arm_cover[changed] < 1)  # at most through the arm's edge pixels
    # In front of the arm nothing is hidden: the cube lifted to 1 m, between the eye and the arm.
    eye, _ = pybullet_camera()
    near = eye + 0.25 * (np.array([0.45, -0.2, 0.07]) - eye)
    frame = np.asarray(render(env.render_state(cube_state(*near[:2], z=near[2]))))
    assert (np.abs(frame - scene.image).sum(-1) > 0.5).sum() > 20


# --------------------------------------------------------------------------------------------
# MJX (each a compile of tens of seconds on 2 cores)


@pytest.mark.slow
def test_evaluate_two_genomes(env):
    still = np.tile(np.array(START) / np.array(LIMITS), 5)
    push = np.tile(np.array([0, 1.8, 0, -0.1, 0, 0, 0]) / np.array(LIMITS), 5)
    genomes = jnp.asarray(np.stack([still, push]), jnp.float32)
    big = envs.make_env("kuka_push", episode_length=150)
    f = jax.jit(lambda g: evaluate(big, g, n_samples=3, with_render=True), compiler_options=kp.compiler_options())
    out = f(genomes)
    assert np.isfinite(np.asarray(out.descriptor)).all() and np.isfinite(np.asarray(out.render_states)).all()
    assert out.render_states.shape == (2, 3, 7)
    np.testing.assert_allclose(out.points[:, -1], out.descriptor)
    # Held at the start pose, the cube does not move; pushed, it goes far forward (the C MuJoCo:
    # out past x = 1.1 after about 80 steps; the contact's details differ between the two).
    np.testing.assert_allclose(out.descriptor[0], (0.7, 0), atol=1e-4)
    assert int(out.steps[0]) == 150
    assert float(out.descriptor[1, 0]) > 0.9
    frames = np.asarray(render_frames(big, out.render_states))
    assert frames.shape == (2, 3, RENDER_SIZE, RENDER_SIZE, 3) and np.isfinite(frames).all()


@pytest.mark.slow
def test_mjx_arm_follows_the_c_mujoco(env, model):
    # The base joint sweeping one way and the elbow opening: no reversal and no clipped force,
    # where MJX's and C MuJoCo's implicit steps are the same computation.
    genome = np.tile(np.array([1.2, 0.7, 0, -1.3, 0, 0.7, 0]) / np.array(LIMITS), 5)
    horizon = 40
    tg = targets(genome, 2000)[:horizon]

    def body(s, a):
        s = env.step(s, a)
        return s, s.qpos

    f = jax.jit(lambda s, tg: jax.lax.scan(body, s, tg)[1], compiler_options=kp.compiler_options())
    got = np.asarray(f(env.reset(), jnp.asarray(tg, jnp.float32)))
    d = start_data(model)
    ref = []
    for target in tg:
        motor_step(model, d, target)
        assert np.all(np.abs(d.qfrc_actuator[:7]) < 199.0)  # never clipped
        ref.append(d.qpos.copy())
    ref = np.array(ref)
    np.testing.assert_allclose(got[:, :7], ref[:, :7], atol=2e-4)
    assert np.abs(ref[-1, :7] - START).max() > 0.05  # it moved (the base joint 0.09 rad)
    np.testing.assert_allclose(got[:, 7:9], ref[:, 7:9], atol=1e-5)


def test_runner_compiles_with_the_envs_compiler_options():
    """qdjax's Runner hands an env's `compiler_options()` to XLA (how kuka_push gets its fast CPU
    emitters): an option XLA does not know fails the compile, which it would not if dropped."""
    import dataclasses

    import qdjax
    import qdjax.run
    from envs.point2d import Point2D

    @dataclasses.dataclass(frozen=True, eq=False)
    class Picky(Point2D):
        def compiler_options(self):
            return {"xla_qdjax_no_such_option": True}

    with pytest.raises(Exception, match="xla_qdjax_no_such_option"):
        qdjax.run.run_search(qdjax.make("ns", Picky(), 40, generation={"population": 10}), [0])
