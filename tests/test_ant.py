"""Tests of the TAXONS Ant (envs/mjx/ant.py) against the facts in its docstring (../shared/AUDIT.md,
the TAXONS code, pybullet-gym and pybullet's MJCF importer): the compiled model (timestep, frame
skip, gravity, sizes, joint ranges, masses, actuators, contacts) read back from the MjModel; the
open-loop controller against a hand computation; the episode's end and the descriptor at
hand-placed states against the C MuJoCo's forward kinematics; the reset noise; the frame; the
ant at rest (C MuJoCo on the same MjModel); the refusal of SERENE-family algorithms, which need
reward areas. What compiles an MJX step or a rollout (MJX against C MuJoCo, `envs.evaluate`) is
marked slow."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")

import envs  # noqa: E402
import qdjax  # noqa: E402
from envs.base import RENDER_SIZE, evaluate  # noqa: E402
from envs.mjx import ant as ant_lib  # noqa: E402
from envs.mjx.ant_maze import AntState  # noqa: E402
from qdjax import genome as genome_lib  # noqa: E402

DEG = math.pi / 180
R = 0.08  # the legs' capsule radius
# (leg, direction of its hip link in the plane, ankle axis, ankle range in degrees): pybullet_data's ant.xml.
LEGS = {1: ((1, 1), (-1, 1, 0), (30, 100)), 2: ((-1, 1), (1, 1, 0), (-100, -30)),
        3: ((-1, -1), (-1, 1, 0), (-100, -30)), 4: ((1, -1), (1, 1, 0), (30, 100))}
BODY_NAMES = ["world", "torso", "front_left_leg", "aux_1", "front_left_foot", "front_right_leg", "aux_2",
              "front_right_foot", "left_back_leg", "aux_3", "left_back_foot", "right_back_leg", "aux_4",
              "right_back_foot"]


@pytest.fixture(scope="module")
def env():
    return envs.make_env("ant", episode_length=20)


@pytest.fixture(scope="module")
def model(env):
    return env.mj_model


@pytest.fixture(scope="module")
def position(env):
    return jax.jit(env.position)


@pytest.fixture(scope="module")
def done(env):
    return jax.jit(env.done)


def gid(model, kind, name):
    i = mujoco.mj_name2id(model, kind, name)
    assert i >= 0, name
    return i


def up_z(quat):
    w, x, y, z = quat / np.linalg.norm(quat)
    return 1 - 2 * (x * x + y * y)


def hand_qpos(xy=(0.0, 0.0), z=0.75, yaw=0.0, joints=None):
    qpos = np.zeros(15)
    qpos[:2], qpos[2] = xy, z
    qpos[3], qpos[6] = math.cos(yaw / 2), math.sin(yaw / 2)
    if joints is not None:
        qpos[7:] = joints
    return qpos


def state_of(qpos):
    return AntState(jnp.asarray(qpos, jnp.float32), jnp.zeros(14), jnp.zeros(14))


def c_parts_mean(model, qpos):
    """Independently of the env: the 13 bodies' centres of mass and the 8 hinges' anchors after
    the C MuJoCo's forward pass, their mean xy."""
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    hinges = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    points = np.concatenate([d.xipos[1:], d.xanchor[hinges]])
    assert points.shape == (21, 3)
    return points[:, :2].mean(0)


def c_run(model, qpos, qvel, n_env_steps, ctrl=None):
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = qpos, qvel
    if ctrl is not None:
        d.ctrl[:] = ctrl
    out = []
    for _ in range(n_env_steps):
        for _ in range(ant_lib.FRAME_SKIP):
            mujoco.mj_step(model, d)
        out.append(d.qpos.copy())
    return np.array(out), d


# --------------------------------------------------------------------------------------------
# The model


def test_sizes_time_gravity_and_start(env, model):
    assert (model.nq, model.nv, model.nu, model.nbody) == (15, 14, 8, 14)
    assert model.opt.timestep == 0.0165 / 4 and ant_lib.FRAME_SKIP == 4
    assert model.opt.timestep * ant_lib.FRAME_SKIP == pytest.approx(0.0165, abs=1e-15)  # pybullet-gym's env step
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    np.testing.assert_allclose(model.opt.gravity, (0, 0, -9.8))
    np.testing.assert_allclose(model.qpos0, [0, 0, 0.75, 1, 0, 0, 0] + [0] * 8)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(model.nbody)]
    assert names == BODY_NAMES  # pybullet_data's names (pybullet-gym's foot_list among them)
    assert envs.make_env("ant").episode_length == 300 and envs.make_env("ant", episode_length=500).episode_length == 500


def test_masses_are_pybullets_density_1000(model):
    capsule = lambda length: 1000 * (math.pi * R * R * length + 4 / 3 * math.pi * R**3)
    torso, hip, shin = 1000 * 4 / 3 * math.pi * 0.25**3, capsule(0.2 * math.sqrt(2)), capsule(0.4 * math.sqrt(2))
    body = lambda name: model.body_mass[gid(model, mujoco.mjtObj.mjOBJ_BODY, name)]
    assert model.body_mass[0] == 0
    assert body("torso") == pytest.approx(torso, rel=1e-9) == pytest.approx(65.4498, abs=1e-4)
    for leg, thigh, foot in ant_lib.BODIES:
        assert body(leg) == pytest.approx(hip, rel=1e-9) == pytest.approx(7.8316, abs=1e-4)
        assert body(thigh) == pytest.approx(hip, rel=1e-9)
        assert body(foot) == pytest.approx(shin, rel=1e-9) == pytest.approx(13.5184, abs=1e-4)
    assert model.body_mass.sum() == pytest.approx(torso + 4 * (2 * hip + shin), rel=1e-9) == pytest.approx(182.176, abs=1e-3)
    assert model.body_mass.sum() > 150  # not gym's density 5 (0.91 kg)


def test_torso_and_legs_geometry(model):
    sphere, capsule = mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE
    torso = gid(model, mujoco.mjtObj.mjOBJ_GEOM, "torso_geom")
    assert model.geom_type[torso] == sphere and model.geom_size[torso, 0] == pytest.approx(0.25)
    for i, ((dx, dy), _, _) in LEGS.items():
        for g, length in zip(ant_lib.GEOMS[i - 1], (0.2, 0.2, 0.4)):
            g = gid(model, mujoco.mjtObj.mjOBJ_GEOM, g)
            assert model.geom_type[g] == capsule
            np.testing.assert_allclose(model.geom_size[g, :2], (R, length * math.sqrt(2) / 2), rtol=1e-9)
            np.testing.assert_allclose(model.geom_pos[g], (length / 2 * dx, length / 2 * dy, 0), atol=1e-9)


def test_joints_and_motors(model):
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    # pybullet's MJCF importer drops damping and armature: none here.
    np.testing.assert_array_equal(model.dof_damping, 0)
    np.testing.assert_array_equal(model.dof_armature, 0)
    for i, (_, axis, (lo, hi)) in LEGS.items():
        hip, ankle = gid(model, mujoco.mjtObj.mjOBJ_JOINT, f"hip_{i}"), gid(model, mujoco.mjtObj.mjOBJ_JOINT, f"ankle_{i}")
        assert model.jnt_type[hip] == model.jnt_type[ankle] == mujoco.mjtJoint.mjJNT_HINGE
        assert model.jnt_limited[hip] and model.jnt_limited[ankle]
        np.testing.assert_allclose(model.jnt_range[hip], (-40 * DEG, 40 * DEG), rtol=1e-6)
        np.testing.assert_allclose(model.jnt_range[ankle], (lo * DEG, hi * DEG), rtol=1e-6)
        np.testing.assert_allclose(model.jnt_axis[hip], (0, 0, 1))
        np.testing.assert_allclose(model.jnt_axis[ankle], np.array(axis) / np.linalg.norm(axis), rtol=1e-6)
    # Motors in pybullet-gym's ordered_joints (body) order, torques of at most 2.5 x 100 N m.
    driven = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0]) for a in range(model.nu)]
    assert driven == [f"{k}_{i}" for i in (1, 2, 3, 4) for k in ("hip", "ankle")]
    np.testing.assert_array_equal(model.actuator_gear[:, 0], 1)
    assert model.actuator_ctrllimited.all() and ant_lib.MAX_TORQUE == 250
    np.testing.assert_array_equal(model.actuator_ctrlrange, np.tile([-250.0, 250.0], (8, 1)))


def test_gyms_joint_ranges_are_a_setting():
    gym = envs.make_env("ant", hip_range_deg=30, ankle_range_deg=(30, 70)).mj_model
    rng = np.degrees(gym.jnt_range[1:])
    np.testing.assert_allclose(rng[0::2], np.tile([-30, 30], (4, 1)), atol=1e-9)
    np.testing.assert_allclose(rng[1::2], [[30, 70], [-70, -30], [-70, -30], [30, 70]], atol=1e-9)
    for bad in ({"hip_range_deg": 0.0}, {"ankle_range_deg": (70.0, 30.0)}, {"episode_length": 0},
                {"solver_iterations": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            envs.make_env("ant", **bad)


def test_contacts_friction_and_margin(model):
    floor = gid(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    ant = [g for g in range(model.ngeom) if g != floor]
    assert len(ant) == 13
    collide = lambda a, b: bool(model.geom_contype[a] & model.geom_conaffinity[b]
                                or model.geom_contype[b] & model.geom_conaffinity[a])
    assert all(collide(a, floor) for a in ant)
    assert not any(collide(a, b) for a in ant for b in ant if a != b)
    np.testing.assert_allclose(model.geom_friction[:, 0], 1.5 * 0.8)  # the pair's: MuJoCo takes the max, both 1.2
    np.testing.assert_array_equal(model.geom_margin, 0)


# --------------------------------------------------------------------------------------------
# The controller


def hand_genome(periods, amplitudes, action_len):
    g = np.zeros(17, np.float32)
    g[0:16:2], g[1:16:2], g[16] = periods, amplitudes, action_len
    return g


def test_controller_is_a_sin_per_joint_cut_at_t_over_500(env):
    c = env.controller
    assert c.genome_size == 17 and c.output_size == 8
    assert env.observe(env.reset()).shape == (0,)  # open loop: no inputs
    periods = np.array([10.0, 12.5, 17.0, 23.0, 31.0, 40.0, 47.5, 50.0])
    amplitudes = np.array([0.3, -1.2, 2.0, -0.05, 7.0, -9.0, 0.0, 1.0])  # 7 and -9 are clipped to +-5
    g = hand_genome(periods, amplitudes, 0.551)
    params = c.decode(jnp.asarray(g))
    call = jax.jit(lambda t: c(params, jnp.zeros((0,)), t))
    a = np.clip(amplitudes, -5, 5)
    for t in (0, 1, 7, 13, 100, 275):
        np.testing.assert_allclose(call(t), a * np.sin(2 * np.pi * t / periods), atol=2e-5, err_msg=str(t))
    for t in (276, 299, 500):  # t / 500 > 0.551
        np.testing.assert_array_equal(call(t), 0)
    assert np.abs(np.asarray(call(7))).max() > 1  # outputs above 1 reach the env (which clips them)
    # The cut-off is the code's t / 500 whatever the horizon: at L = 1 the sinusoid never stops.
    full = c.decode(jnp.asarray(hand_genome(periods, amplitudes, 1.0)))
    np.testing.assert_allclose(c(full, None, 499), a * np.sin(2 * np.pi * 499 / periods), atol=1e-4)
    # A zero period (a uniform-genes genome can hold one) gives 0, not NaN.
    zero = c.decode(jnp.asarray(hand_genome(np.r_[0.0, periods[1:]], amplitudes, 1.0)))
    out = np.asarray(c(zero, None, 0))
    assert np.isfinite(out).all() and out[0] == 0


def test_controller_genes_are_taxons_dmpsin_agents(env):
    genes = env.controller.genes
    assert genes.size == 17
    period, amplitude, last = slice(0, 16, 2), slice(1, 16, 2), 16
    # Every gene mutated whenever its agent is (DMPAgent.mutate): none per gene.
    assert not genes.per_gene.any()
    assert not genes.normal[period].any() and genes.normal[amplitude].all() and not genes.normal[last]
    np.testing.assert_array_equal(genes.init_low[period], 10)
    np.testing.assert_array_equal(genes.init_high[period], 50)
    assert (genes.init_low[last], genes.init_high[last]) == (0.5, 1.0)
    assert np.isinf(genes.low[period]).all() and np.isinf(genes.high[period]).all()  # periods unclipped
    np.testing.assert_array_equal(genes.low[amplitude], -5)
    np.testing.assert_array_equal(genes.high[amplitude], 5)
    assert (genes.low[last], genes.high[last]) == (0.0, 1.0)
    g = np.asarray(genome_lib.initial_genomes(jax.random.key(0), 2000, genes))
    assert g[:, period].min() >= 10 and g[:, period].max() <= 50 and g[:, period].std() > 10
    assert 0.9 < g[:, amplitude].std() < 1.1 and abs(g[:, amplitude].mean()) < 0.05
    assert g[:, last].min() >= 0.5 and g[:, last].max() <= 1.0


# --------------------------------------------------------------------------------------------
# Parts, descriptor, episode end


def test_parts_are_pybulletgyms_links(env):
    # Upright, joints at 0: torso, then per leg its hip link's, thigh's and shin's midpoints and
    # the hip and ankle anchors, along the leg's diagonal.
    pts = np.asarray(jax.jit(env.parts)(state_of(hand_qpos((1.0, -2.0)))))
    assert pts.shape == (21, 3)
    np.testing.assert_allclose(pts[0], (1, -2, 0.75), atol=1e-6)
    for i, ((dx, dy), _, _) in LEGS.items():
        along = lambda s: (1 + s * dx, -2 + s * dy, 0.75)
        np.testing.assert_allclose(pts[1 + 3 * (i - 1): 4 + 3 * (i - 1)], [along(0.1), along(0.3), along(0.6)], atol=1e-6)
        np.testing.assert_allclose(pts[13 + 2 * (i - 1): 15 + 2 * (i - 1)], [along(0.2), along(0.4)], atol=1e-6)


@pytest.mark.parametrize("xy,yaw,joints", [
    ((0.0, 0.0), 0.0, None), ((1.3, -0.4), 0.7, [0.3, 0.9, -0.5, -1.2, 0.1, -0.6, 0.6, 1.6]),
    ((-2.2, 2.5), -2.5, [-0.6, 0.6, 0.6, -1.7, -0.2, -0.9, 0.0, 0.5])])
def test_descriptor_is_the_mean_of_the_parts(env, model, position, xy, yaw, joints):
    qpos = hand_qpos(xy, 0.6, yaw, joints)
    expected = c_parts_mean(model, qpos)
    np.testing.assert_allclose(position(state_of(qpos)), expected, atol=2e-6)
    np.testing.assert_allclose(jax.jit(env.descriptor)(state_of(qpos)), expected, atol=2e-6)
    if joints is not None:  # a bent ant's mean is not its torso (the control that the mean means something)
        assert np.linalg.norm(expected - np.array(xy)) > 0.01
    assert env.descriptor_low == (-3.5, -3.5) and env.descriptor_high == (3.5, 3.5)


@pytest.mark.parametrize("xy,z,ends", [((0.0, 0.0), 0.6, False), ((2.999, 0.0), 0.6, False), ((3.001, 0.0), 0.6, True),
                                       ((-3.001, 1.0), 0.6, True), ((0.5, -3.2), 0.6, True), ((-2.9, 2.9), 0.6, False),
                                       ((0.0, 0.0), 0.2, False), ((0.0, 0.0), -0.48, False), ((0.0, 0.0), -0.5, True)])
def test_episode_ends_at_the_bound_or_below_the_code_height(env, model, done, xy, z, ends):
    # Upright and symmetric: the parts' mean is the torso's xy. (Float32 sums 21 points: a mean of
    # exactly 3 may come out a rounding either side, so the bound is probed 1 mm off.)
    qpos = hand_qpos(xy, z)
    np.testing.assert_allclose(c_parts_mean(model, qpos), xy, atol=1e-9)
    assert bool(done(state_of(qpos))) == ends
    assert env.can_terminate


def test_the_texts_height_rule_is_a_setting(model):
    text = envs.make_env("ant", torso_min_z=0.26)
    done = jax.jit(text.done)
    assert bool(done(state_of(hand_qpos(z=0.25)))) and not bool(done(state_of(hand_qpos(z=0.27))))
    assert envs.make_env("ant").torso_min_z == pytest.approx(0.26 - 0.75)


def test_bent_ant_ends_by_its_parts_mean_not_its_torso(env, model, done):
    # Legs swung towards +x: the parts' mean lies ahead of the torso, and the episode ends on it.
    joints = [-0.6, 0.9, -0.6, -0.9, 0.6, -0.9, 0.6, 0.9]  # every hip turned towards +x
    probe = c_parts_mean(model, hand_qpos((0.0, 0.0), 0.6, 0.0, joints))
    assert probe[0] > 0.05 and abs(probe[1]) < 1e-9
    torso_x = math.copysign(3.0, probe[0]) - probe[0] + math.copysign(0.005, probe[0])  # mean just past 3
    qpos = hand_qpos((torso_x, 0.0), 0.6, 0.0, joints)
    assert abs(c_parts_mean(model, qpos)[0]) > 3 > abs(torso_x)
    assert bool(done(state_of(qpos)))


def test_no_reward_areas(env):
    assert env.reward_centers.shape == (0, 2) and env.reward_radii.shape == (0,)
    r, a = env.reward(env.reset())
    assert float(r) == 0 and int(a) == -1
    assert qdjax.task.EnvTask(env).n_areas == 0


# --------------------------------------------------------------------------------------------
# Reset


def test_reset_noise_is_a_fixed_draw_on_the_joints(env, model):
    s = env.reset()
    again, other = envs.make_env("ant").reset(), envs.make_env("ant", reset_seed=1).reset()
    np.testing.assert_array_equal(s.qpos, again.qpos)
    assert not np.array_equal(s.qpos, other.qpos)
    np.testing.assert_array_equal(s.qpos[:7], model.qpos0[:7])  # the torso at the model's pose
    noise = np.asarray(s.qpos[7:])
    assert np.abs(noise).max() <= 0.1 and np.abs(noise).max() > 0.05 and len(set(noise.tolist())) == 8
    np.testing.assert_array_equal(s.qvel, 0)
    np.testing.assert_array_equal(s.qacc_warmstart, 0)


# --------------------------------------------------------------------------------------------
# The frame


def frame_coordinates():
    half = 8 * math.tan(math.radians(30))
    pixel = 2 * half / RENDER_SIZE
    cols, rows = np.meshgrid(np.arange(RENDER_SIZE), np.arange(RENDER_SIZE))
    return half, pixel, (cols + 0.5) * pixel - half, half - (rows + 0.5) * pixel


@pytest.mark.parametrize("xy,z,yaw", [((0.0, 0.0), 0.6, 0.0), ((2.5, -1.5), 0.6, 1.0), ((-3.0, 3.0), 0.3, 3.0),
                                      ((1.0, 2.0), 0.0, -2.0)])
def test_frame_shows_the_ant_where_the_camera_sees_it(env, xy, z, yaw):
    half, pixel, wx, wy = frame_coordinates()
    assert half == pytest.approx(4.6188, abs=1e-4) and env.background_bounds == ((-half, -half), (half, half))
    rs = env.render_state(state_of(hand_qpos(xy, z, yaw)))
    np.testing.assert_allclose(rs, [*xy, z, yaw], atol=1e-5)
    frame = np.asarray(jax.jit(env.render)(rs))
    assert frame.shape == (RENDER_SIZE, RENDER_SIZE, 3) and frame.min() >= 0 and frame.max() <= 1
    scale = 8 / (8 - z)  # the camera's perspective at the torso's height
    centre, radius = np.array(xy) * scale, 0.65 * scale
    changed = (1 - frame).sum(-1)  # the floor is white
    assert changed[np.hypot(wx - centre[0], wy - centre[1]) > radius + 1.5 * pixel].max() == 0
    inside = np.hypot(wx - centre[0], wy - centre[1]) < radius - pixel
    assert inside.sum() > 30  # about 9 px across
    dot = centre + 0.6 * radius * np.array([math.cos(yaw), math.sin(yaw)])
    body = inside & (np.hypot(wx - dot[0], wy - dot[1]) > 0.4 * radius + pixel)  # away from the black dot
    assert body.sum() > 15  # in the ant's colour (0.2, 0.3, 0.4)
    np.testing.assert_allclose(frame[body], np.tile([0.2, 0.3, 0.4], (body.sum(), 1)), atol=1e-5)
    found = np.array([(changed * wx).sum(), (changed * wy).sum()]) / changed.sum()
    assert np.linalg.norm(found - centre) < 0.5 * pixel + 0.1 * radius
    dark = frame.sum(-1) < 0.5  # the heading dot, towards the yaw
    head = np.array([wx[dark].mean(), wy[dark].mean()]) - centre
    assert np.dot(head / np.linalg.norm(head), [math.cos(yaw), math.sin(yaw)]) > 0.95


def test_frame_of_a_lifted_ant_is_larger_and_the_background_is_plain(env):
    frames = jax.jit(jax.vmap(env.render))(jnp.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0]]))
    drawn = (np.asarray(frames) < 0.999).any(-1).sum((1, 2))
    assert drawn[1] > 1.5 * drawn[0]  # (8 / 6)^2 = 1.78 times the area
    np.testing.assert_array_equal(env.background_image(RENDER_SIZE), 1.0)


# --------------------------------------------------------------------------------------------
# Physics (the C MuJoCo on the same MjModel)


def test_ant_at_rest_stays_upright(env, model):
    # Without torques the ankles fold to their limits and the ant stands on its shins; with no
    # joint damping (pybullet's) the hips drift to their limits too, and it settles in about 3 s.
    s = env.reset()
    qpos, d = c_run(model, np.asarray(s.qpos, np.float64), np.zeros(14), 250)  # 4.1 s
    assert np.all(qpos[:, 2] > 0.55) and np.all(qpos[:, 2] < 0.8)
    assert min(up_z(q[3:7]) for q in qpos) > 0.97
    assert np.abs(qpos[:, :2]).max() < 0.3
    assert np.abs(qpos[-1] - qpos[-10]).max() < 1e-3  # settled
    assert np.all(np.abs(qpos[-1, 7::2]) < 40.5 * DEG)  # the hips within their limits (and the soft constraint's give)
    body = lambda g: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[g])
    touching = sorted({body(g) for c in d.contact[:d.ncon] for g in (c.geom1, c.geom2)} - {"world"})
    assert touching == ["front_left_foot", "front_right_foot", "left_back_foot", "right_back_foot"]


def test_a_saturating_genome_moves_the_ant_and_stays_finite(env, model):
    # 300 steps under 250 N m sinusoids (C MuJoCo, the env's torque rule): the ant moves, nothing blows up.
    g = hand_genome([11, 23, 17, 31, 13, 29, 19, 37], [3, -3, 2, -2, 3, -3, 2, -2], 1.0)
    params = env.controller.decode(jnp.asarray(g))
    d = mujoco.MjData(model)
    d.qpos[:] = np.asarray(env.reset().qpos)
    path = []
    for t in range(300):
        d.ctrl[:] = 250 * np.clip(np.asarray(env.controller(params, None, t)), -1, 1)
        for _ in range(ant_lib.FRAME_SKIP):
            mujoco.mj_step(model, d)
        path.append(c_parts_mean(model, d.qpos.copy()))
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
    assert np.linalg.norm(path[-1] - path[0]) > 0.1


# --------------------------------------------------------------------------------------------
# Algorithms that need reward areas


def test_serene_family_refuses_an_env_without_reward_areas(env):
    for name in ("serene", "stax", "stax_alt_single", "stax_nt"):
        with pytest.raises(ValueError, match="has no reward areas") as e:
            qdjax.make(name, env, 5000)
        assert "\n" not in str(e.value) and "exploitation" in str(e.value)
    qdjax.make("ns", env, 5000)  # exploration alone is fine
    qdjax.make("taxons", env, 5000)
    qdjax.make("serene", envs.make_env("point2d"), 5000)  # negative control: an env with reward areas


def test_cli_refuses_serene_on_ant_in_one_line(capsys, tmp_path):
    from qdjax import cli

    code = cli.main(["run", "serene", "ant", "--budget", "2000", "--out", str(tmp_path / "r"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "no reward areas" in err[0], err
    assert not (tmp_path / "r").exists()


# --------------------------------------------------------------------------------------------
# MJX


@pytest.fixture(scope="module")
def mjx_step(env):
    return jax.jit(env.step)


@pytest.mark.slow
def test_mjx_step_agrees_with_the_c_mujoco_under_the_torque_rule(env, model, mjx_step):
    # In flight (3 m up: no contact in 10 steps), actions beyond +-1: MJX's env step against the C
    # MuJoCo with ctrl = 250 clip(a, -1, 1), and against a wrong rule (gym's gear 150) as a control.
    a = np.array([0.8, -0.6, 2.5, 1.0, -3.0, 0.3, -0.4, 0.9])
    qpos = np.asarray(env.reset().qpos, np.float64)
    qpos[2] = 3.0
    ref, _ = c_run(model, qpos, np.zeros(14), 10, 250 * np.clip(a, -1, 1))
    wrong, _ = c_run(model, qpos, np.zeros(14), 10, 150 * np.clip(a, -1, 1))
    s, got = state_of(qpos), []
    for _ in range(10):
        s = mjx_step(s, jnp.asarray(a, jnp.float32))
        got.append(np.asarray(s.qpos))
    np.testing.assert_allclose(np.array(got), ref, atol=1e-4)
    assert np.abs(wrong - ref).max() > 1e-2 and np.abs(ref[-1, 7:] - qpos[7:]).max() > 0.3
    # Standing where the C MuJoCo settled it, at rest: MJX keeps it there.
    _, d = c_run(model, np.asarray(env.reset().qpos, np.float64), np.zeros(14), 300)  # settled (5 s)
    s = AntState(jnp.asarray(d.qpos, jnp.float32), jnp.asarray(d.qvel, jnp.float32),
                 jnp.asarray(d.qacc_warmstart, jnp.float32))
    for _ in range(20):
        s = mjx_step(s, jnp.zeros(8))
    np.testing.assert_allclose(np.asarray(s.qpos), d.qpos, atol=2e-3)


@pytest.mark.slow
def test_evaluate_two_genomes(env):
    g = genome_lib.initial_genomes(jax.random.key(3), 2, env.controller.genes)
    r = jax.jit(lambda g: evaluate(env, g, n_samples=2, with_render=True))(g)
    assert r.steps.tolist() == [20, 20] and r.render_states.shape == (2, 2, 4) and r.points.shape == (2, 2, 2)
    assert np.isfinite(np.asarray(r.descriptor)).all() and np.abs(np.asarray(r.descriptor)).max() < 3.5
    assert not np.allclose(r.descriptor[0], r.descriptor[1])  # two genomes, two outcomes
    np.testing.assert_allclose(r.points[:, -1], r.descriptor)
    assert r.reward.tolist() == [0, 0] and r.area.tolist() == [-1, -1]
