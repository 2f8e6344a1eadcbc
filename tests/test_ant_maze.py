"""Tests of the Robotic ant maze (envs/mjx/ant_maze.py) against the facts of SPEC §3 and
../shared/AUDIT.md ("Facts for what is not built yet"): the compiled model (integrator, masses,
joints, sizes, walls, collision filter) read back from the MjModel; the task's pure functions
(inputs, descriptor, reward, reset noise, frame) at hand-placed states; and the physics at rest and
against the walls, run by the C MuJoCo on the same MjModel (milliseconds), with negative controls.
What needs an MJX compile of the step (the same genome twice, MJX against C MuJoCo) is marked slow
where it takes more than a few seconds on 2 cores."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")

import envs  # noqa: E402
from envs.base import RENDER_SIZE, evaluate  # noqa: E402
from envs.mjx import MissingMuJoCo  # noqa: E402
from envs.mjx import ant_maze as am  # noqa: E402

DEG = math.pi / 180
# (leg, direction of its hip link in the plane, ankle axis, ankle range in degrees): gym's ant.
LEGS = {1: ((1, 1), (-1, 1, 0), (30, 70)), 2: ((-1, 1), (1, 1, 0), (-70, -30)),
        3: ((-1, -1), (-1, 1, 0), (-70, -30)), 4: ((1, -1), (1, 1, 0), (30, 70))}
# The walls' footprints (x range, y range): 0.6 thick, 4 high; the border's corners closed, the
# inner walls ending at their end points as in the original (AUDIT #32: a 2.7 m gap at x = -15).
WALLS = [((-30.3, 40.3), (-30.3, -29.7)), ((-30.3, 40.3), (39.7, 40.3)), ((-30.3, -29.7), (-30.3, 40.3)),
         ((39.7, 40.3), (-30.3, 40.3)), ((-15.3, -14.7), (3.0, 37.0)), ((-16.0, 10.0), (-15.3, -14.7)),
         ((9.7, 10.3), (-30.0, 0.0))]


@pytest.fixture(scope="module")
def env():
    return envs.make_env("antmaze", episode_length=20)


@pytest.fixture(scope="module")
def model(env):
    return env.mj_model


def gid(model, kind, name):
    i = mujoco.mj_name2id(model, kind, name)
    assert i >= 0, name
    return i


def ant_geoms(model):
    torso = gid(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] >= torso]


def up_z(quat):
    """z component of the torso's up axis, from its quaternion (w, x, y, z)."""
    w, x, y, z = quat / np.linalg.norm(quat)
    return 1 - 2 * (x * x + y * y)


def c_run(model, qpos, qvel, n_env_steps, ctrl=None):
    """C MuJoCo on the same model: the torso's qpos after each env step (5 physics steps)."""
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = qpos, qvel
    if ctrl is not None:
        d.ctrl[:] = ctrl
    out = []
    for _ in range(n_env_steps):
        for _ in range(am.FRAME_SKIP):
            mujoco.mj_step(model, d)
        out.append(d.qpos.copy())
    return np.array(out), d


def hand_state(xy, yaw=0.0):
    qpos = np.zeros(15, np.float32)
    qpos[:2], qpos[2] = xy, 0.55
    qpos[3], qpos[6] = math.cos(yaw / 2), math.sin(yaw / 2)
    return am.AntState(jnp.asarray(qpos), jnp.zeros(14), jnp.zeros(14))


# --------------------------------------------------------------------------------------------
# The model


def test_model_sizes_integrator_and_start(env, model):
    assert (model.nq, model.nv, model.nu) == (15, 14, 8)
    assert model.opt.timestep == pytest.approx(0.005) and am.FRAME_SKIP == 5
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    np.testing.assert_allclose(model.qpos0[:3], (-25, -25, 0.6))
    np.testing.assert_allclose(model.qpos0[3:7], (1, 0, 0, 0))
    assert env.controller.layer_sizes == (29, 10, 10, 10, 8) and env.controller.genome_size == 574
    assert envs.make_env("antmaze").episode_length == 3000


def test_masses_are_the_originals_without_the_monster(model):
    torso = gid(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    assert model.body_mass[0] == 0  # the world: no static "monster"
    assert model.body_mass.sum() == pytest.approx(41.45, abs=1e-9)
    assert model.body_mass[torso] == pytest.approx(14.91, abs=1e-9)
    # The legs share the rest in proportion to their capsules' volumes (uniform density).
    legs = [model.body_mass[gid(model, mujoco.mjtObj.mjOBJ_BODY, f"{part}_{i}")] for i in LEGS
            for part in ("leg", "thigh", "shin")]
    assert sum(legs) == pytest.approx(41.45 - 14.91, abs=1e-9)
    r = 0.08
    vol = lambda length: math.pi * r * r * length + 4 / 3 * math.pi * r**3
    assert legs[2] / legs[0] == pytest.approx(vol(0.4 * math.sqrt(2)) / vol(0.2 * math.sqrt(2)), rel=1e-9)
    assert legs[0] == pytest.approx(legs[1], rel=1e-12)


def test_torso_body_mass_sits_in_the_torso(model):
    """AUDIT #32: the original's head has density 0.01 against the torso's 5, two spheres of one
    volume: the torso body's centre of mass and inertia from those densities, by hand."""
    torso = gid(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    m_torso, m_head = 14.91 * 5 / 5.01, 14.91 * 0.01 / 5.01
    assert m_head == pytest.approx(0.02976, abs=1e-5)
    head = np.array([0.4, 0.0, 0.25])
    com = m_head * head / 14.91
    np.testing.assert_allclose(model.body_ipos[torso], com, atol=1e-9)
    assert com[0] == pytest.approx(0.0008, abs=1e-4)
    # The trace of the inertia about the centre of mass: each sphere's 3 * 2/5 m r^2, plus the
    # parallel-axis terms 2 m |d|^2 (the trace is invariant under MuJoCo's diagonalisation).
    r = 0.25
    trace = 3 * 0.4 * (m_torso + m_head) * r * r + 2 * m_torso * com @ com + 2 * m_head * (head - com) @ (head - com)
    assert model.body_inertia[torso].sum() == pytest.approx(trace, rel=1e-9)
    assert model.body_inertia[torso].max() < 0.4  # not the 1.20 of a head weighing half


def test_torso_head_and_legs_geometry(model):
    sphere, capsule = mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE
    torso, head = gid(model, mujoco.mjtObj.mjOBJ_GEOM, "torso_geom"), gid(model, mujoco.mjtObj.mjOBJ_GEOM, "head_geom")
    assert model.geom_type[torso] == sphere and model.geom_size[torso, 0] == pytest.approx(0.25)
    assert model.geom_type[head] == sphere and model.geom_size[head, 0] == pytest.approx(0.25)
    np.testing.assert_allclose(model.geom_pos[head], (0.4, 0, 0.25), atol=1e-12)
    assert model.geom_bodyid[head] == model.geom_bodyid[torso] == gid(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    for i, ((dx, dy), _, _) in LEGS.items():
        for part, length in (("hip", 0.2), ("thigh", 0.2), ("shin", 0.4)):
            g = gid(model, mujoco.mjtObj.mjOBJ_GEOM, f"{part}_{i}_geom")
            assert model.geom_type[g] == capsule
            # A capsule's size is (radius, half length); it lies along the leg's diagonal.
            np.testing.assert_allclose(model.geom_size[g, :2], (0.08, length * math.sqrt(2) / 2), rtol=1e-9)
            np.testing.assert_allclose(model.geom_pos[g], (length / 2 * dx, length / 2 * dy, 0), atol=1e-9)


def test_joints_and_motors(model):
    hinge = mujoco.mjtJoint.mjJNT_HINGE
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    # The free joint takes no defaults (gym: damping and armature 0); the hinges damping 1, armature 1.
    np.testing.assert_array_equal(model.dof_damping[:6], 0)
    np.testing.assert_array_equal(model.dof_armature[:6], 0)
    np.testing.assert_array_equal(model.dof_damping[6:], 1)
    np.testing.assert_array_equal(model.dof_armature[6:], 1)
    for i, (_, axis, (lo, hi)) in LEGS.items():
        hip, ankle = gid(model, mujoco.mjtObj.mjOBJ_JOINT, f"hip_{i}"), gid(model, mujoco.mjtObj.mjOBJ_JOINT, f"ankle_{i}")
        assert model.jnt_type[hip] == model.jnt_type[ankle] == hinge
        assert model.jnt_limited[hip] and model.jnt_limited[ankle]
        np.testing.assert_allclose(model.jnt_range[hip], (-30 * DEG, 30 * DEG), rtol=1e-6)
        np.testing.assert_allclose(model.jnt_range[ankle], (lo * DEG, hi * DEG), rtol=1e-6)
        np.testing.assert_allclose(model.jnt_axis[hip], (0, 0, 1))
        np.testing.assert_allclose(model.jnt_axis[ankle], np.array(axis) / np.linalg.norm(axis), rtol=1e-6)
    # qpos holds the legs in body order (hip_1, ankle_1, ..., hip_4, ankle_4).
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(1, model.njnt)]
    assert names == [f"{k}_{i}" for i in (1, 2, 3, 4) for k in ("hip", "ankle")]
    assert list(model.jnt_qposadr[1:]) == list(range(7, 15))
    # The motors in gym's order, gear 150, controls clipped to [-1, 1].
    driven = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0]) for a in range(model.nu)]
    assert driven == ["hip_4", "ankle_4", "hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3"]
    np.testing.assert_array_equal(model.actuator_gear[:, 0], 150)
    assert model.actuator_ctrllimited.all()
    np.testing.assert_array_equal(model.actuator_ctrlrange, np.tile([-1.0, 1.0], (8, 1)))


def test_walls_where_the_facts_put_them(model):
    box = mujoco.mjtGeom.mjGEOM_BOX
    walls = [g for g in range(model.ngeom) if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith("wall_")]
    assert len(walls) == 7
    for g, (xr, yr) in zip(walls, WALLS):
        assert model.geom_type[g] == box and model.geom_bodyid[g] == 0
        lo, hi = model.geom_pos[g] - model.geom_size[g], model.geom_pos[g] + model.geom_size[g]
        np.testing.assert_allclose([lo[0], hi[0]], xr, atol=1e-6)
        np.testing.assert_allclose([lo[1], hi[1]], yr, atol=1e-6)
        np.testing.assert_allclose([lo[2], hi[2]], (0, 4), atol=1e-6)


def test_collision_filter_friction_and_margin(model):
    ant = ant_geoms(model)
    assert len(ant) == 14  # torso, head, 3 capsules per leg
    names = lambda gs: [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in gs]
    world = [g for g in range(model.ngeom) if model.geom_bodyid[g] == 0]
    floor_walls = [g for g in world if names([g])[0] == "floor" or names([g])[0].startswith("wall_")]
    goals = [g for g in world if names([g])[0].startswith("goal_")]
    assert len(floor_walls) == 8 and len(goals) == 2
    collide = lambda a, b: bool(model.geom_contype[a] & model.geom_conaffinity[b]
                                or model.geom_contype[b] & model.geom_conaffinity[a])
    assert all(collide(a, w) for a in ant for w in floor_walls)
    assert not any(collide(a, b) for a in ant for b in ant if a != b)
    # A documented deviation: the goal boxes (at z = 3, out of reach) are drawn only.
    assert not any(collide(a, g) for a in ant for g in goals)
    np.testing.assert_allclose(model.geom_friction[ant], np.tile([1.0, 0.5, 0.5], (14, 1)))
    np.testing.assert_allclose(model.geom_margin[ant], 0.01)


# --------------------------------------------------------------------------------------------
# The task's pure functions


def test_inputs_are_qpos_and_qvel_with_the_normalised_xy(env):
    qpos, qvel = jnp.arange(15.0) + 100, jnp.arange(14.0) - 50
    obs = np.asarray(env.observe(am.AntState(qpos, qvel, jnp.zeros(14))))
    assert obs.shape == (29,) == (env.controller.input_size,)
    np.testing.assert_allclose(obs[:2], (np.array([100.0, 101.0]) - 5) / 70, rtol=1e-6)
    np.testing.assert_array_equal(obs[2:15], np.arange(2.0, 15.0) + 100)
    np.testing.assert_array_equal(obs[15:], np.arange(14.0) - 50)


@pytest.mark.parametrize("xy,descriptor", [((5, 5), (0, 0)), ((-30, -30), (-0.5, -0.5)), ((40, 40), (0.5, 0.5)),
                                           ((-25, -25), (-30 / 70, -30 / 70)), ((12, -2), (0.1, -0.1))])
def test_descriptor_is_the_normalised_final_position(env, xy, descriptor):
    np.testing.assert_allclose(env.descriptor(hand_state(xy)), descriptor, atol=1e-6)
    assert env.descriptor_low == (-0.5, -0.5) and env.descriptor_high == (0.5, 0.5)


@pytest.mark.parametrize("xy,reward,area", [((35, -25), 1.0, 0), ((36.5, -25), 0.5, 0), ((35, -22.6), 0.2, 0),
                                            ((-25, 35), 1.0, 1), ((-25, 32.75), 0.25, 1), ((35, -21.9), 0.0, -1),
                                            ((-25, -25), 0.0, -1), ((5, 5), 0.0, -1)])
def test_reward_areas(env, xy, reward, area):
    r, a = env.reward(hand_state(xy))
    assert float(r) == pytest.approx(reward, abs=1e-5) and int(a) == area


def test_reset_noise_is_a_fixed_draw_of_the_stated_size(env):
    s = env.reset()
    again = envs.make_env("antmaze").reset()
    other = envs.make_env("antmaze", reset_seed=1).reset()
    np.testing.assert_array_equal(s.qpos, again.qpos)
    np.testing.assert_array_equal(s.qvel, again.qvel)
    assert not np.array_equal(s.qpos, other.qpos) and not np.array_equal(s.qvel, other.qvel)
    q0 = env.mj_model.qpos0
    noise = np.asarray(s.qpos) - q0
    assert np.all(np.abs(noise[[0, 1, 2, *range(7, 15)]]) <= 0.1) and np.abs(noise).max() > 0.05
    assert np.linalg.norm(s.qpos[3:7]) == pytest.approx(1.0, abs=1e-6)
    assert 0.04 < float(np.std(s.qvel)) < 0.2 and np.abs(s.qvel).max() < 0.5
    np.testing.assert_array_equal(s.qacc_warmstart, 0)


def test_episode_rules(env):
    assert not env.can_terminate and not bool(env.done(env.reset()))
    for bad in ({"episode_length": 0}, {"solver_iterations": 0}, {"ls_iterations": -1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            envs.make_env("antmaze", **bad)
    assert "antmaze" in envs.ENVIRONMENTS and "ant" in envs.describe(envs.ENVIRONMENTS["antmaze"]).lower()


def test_missing_mujoco_is_one_clear_error(monkeypatch, capsys, tmp_path):
    import sys

    from qdjax import cli

    am._models.cache_clear()
    try:
        monkeypatch.setitem(sys.modules, "mujoco", None)  # `import mujoco` now raises ImportError
        with pytest.raises(MissingMuJoCo, match="pip install mujoco-mjx"):
            envs.make_env("antmaze")
        code = cli.main(["run", "ns", "antmaze", "--budget", "10", "--out", str(tmp_path / "am"), "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert not (tmp_path / "am").exists()
        assert code == 2 and len(err) == 1 and "pip install mujoco-mjx" in err[0], err
    finally:
        monkeypatch.undo()
        am._models.cache_clear()
    assert envs.make_env("antmaze").mj_model.nq == 15


# --------------------------------------------------------------------------------------------
# The frame


@pytest.mark.parametrize("xy,yaw", [((-25, -25), 0.0), ((30, 30), 1.0), ((0, -20), 3.0), ((-22, 25), -2.0)])
def test_frame_shows_the_robot_where_its_position_says(env, xy, yaw):
    frame = np.asarray(env.render(env.render_state(hand_state(xy, yaw))))
    assert frame.shape == (RENDER_SIZE, RENDER_SIZE, 3) and frame.min() >= 0 and frame.max() <= 1
    background = env.background_image(RENDER_SIZE)
    pixel = 70 / RENDER_SIZE
    # Pixel centres in the world: row 0 is y = 40 (y up), column 0 is x = -30.
    cols, rows = np.meshgrid(np.arange(RENDER_SIZE), np.arange(RENDER_SIZE))
    wx, wy = (cols + 0.5) * pixel - 30, 40 - (rows + 0.5) * pixel
    changed = np.abs(frame - background).sum(-1)
    assert changed.sum() > 3  # the robot is drawn (a disk of radius 1.2 m: about 4 pixels' area)
    assert changed[np.hypot(wx - xy[0], wy - xy[1]) > 1.2 + 1.5 * pixel].max() == 0  # and only there
    centre = np.array([(changed * wx).sum(), (changed * wy).sum()]) / changed.sum()
    assert np.linalg.norm(centre - xy) < 0.5 * pixel
    # The heading's black disk (the only paint that darkens the blue channel) lies towards the yaw.
    dark = background[..., 2] - frame[..., 2]
    assert dark.min() >= 0 and dark.sum() > 0
    head = np.array([(dark * wx).sum(), (dark * wy).sum()]) / dark.sum() - xy
    assert np.dot(head / np.linalg.norm(head), [math.cos(yaw), math.sin(yaw)]) > 0.9
    np.testing.assert_allclose(env.render_state(hand_state(xy, yaw)), [*xy, yaw], atol=1e-5)


def test_background_walls_floor_and_reward_areas(env):
    for size, wall_max, border_max in ((RENDER_SIZE, 0.65, 0.8), (280, 0.0, 0.0)):
        img = env.background_image(size)
        pixel = 70 / size
        at = lambda x, y: img[int((40 - y) / pixel), min(size - 1, int((x + 30) / pixel))]
        np.testing.assert_allclose(at(35, -25), (1, 0, 0), atol=1e-6)  # reward areas red
        np.testing.assert_allclose(at(-25, 35), (1, 0, 0), atol=1e-6)
        for x, y in ((0, 20), (-14, 20), (-16, 20), (0, -14), (11, -20), (9, -20), (-28.5, 0), (0, 38.5)):
            np.testing.assert_allclose(at(x, y), (1, 1, 1), atol=1e-6)  # the floor, white up to the walls
        # Walls grey to black: 0.6 m thick, they cover about half a pixel of a 64-px frame.
        for x, y in ((-15, 20), (0, -15), (-15, -15), (10, -20), (10, -1.0)):
            assert at(x, y).max() <= wall_max + 1e-6 and np.ptp(at(x, y)) < 1e-6, (size, x, y, at(x, y))
        for x, y in ((-30, 0), (40, 0), (0, 40), (0, -29.99)):  # the border: its inner half is in the frame
            assert at(x, y).max() <= border_max + 1e-6, (size, x, y, at(x, y))
    # The inner walls end at their end points (AUDIT #32): floor just past them, at 0.25 m pixels.
    img, pixel = env.background_image(280), 0.25
    for x, y in ((-15.1, 37.2), (-15.1, 2.8), (-16.2, -15.1)):
        np.testing.assert_allclose(img[int((40 - y) / pixel), int((x + 30) / pixel)], (1, 1, 1), atol=1e-6)


# --------------------------------------------------------------------------------------------
# Physics (the C MuJoCo on the same MjModel)


def test_ant_at_rest_stays_upright(env, model):
    # Without control the legs sag until the ankles reach their limits (about 15 s), then it stands.
    s = env.reset()
    qpos, d = c_run(model, np.asarray(s.qpos, np.float64), np.asarray(s.qvel, np.float64), 800)  # 20 s
    assert np.all(qpos[:, 2] > 0.3) and np.all(qpos[:, 2] < 1.0)
    assert min(up_z(q[3:7]) for q in qpos) > 0.95
    assert np.linalg.norm(qpos[-1, :2] - qpos[0, :2]) < 0.3  # it does not wander off
    assert np.abs(qpos[-1] - qpos[-100]).max() < 1e-4  # settled: the last 2.5 s move nothing
    # It stands on its four shins; the torso and the head touch nothing.
    body = lambda g: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[g])
    touching = sorted({body(g) for c in d.contact[:d.ncon] for g in (c.geom1, c.geom2)} - {"world"})
    assert touching == ["shin_1", "shin_2", "shin_3", "shin_4"]
    # The joint limits hold the legs (within the soft constraint's give).
    for i, (_, _, (lo, hi)) in LEGS.items():
        hip, ankle = qpos[-1, 7 + 2 * (i - 1)], qpos[-1, 8 + 2 * (i - 1)]
        assert abs(hip) < 30.5 * DEG and (lo - 0.5) * DEG < ankle < (hi + 0.5) * DEG


# One throw per wall: (axis of its normal, its face's coordinate there, the point along it, the
# side the ant comes from), the inner walls at points away from their junctions.
THROWS = [(1, -29.7, 5.0, 1), (1, 39.7, 5.0, -1), (0, -29.7, 5.0, 1), (0, 39.7, 5.0, -1),
          (0, -14.7, 20.0, 1), (1, -15.3, -5.0, -1), (0, 9.7, -22.0, -1)]


def _throw(model, wall, speed=10.0):
    """The ant 1.5 m from a wall's face, thrown at it at 10 m/s: the torso centre's distance to
    the face after each env step (30 steps, 0.75 s)."""
    axis, face, along, side = THROWS[wall]
    qpos = model.qpos0.copy()
    qpos[axis], qpos[1 - axis] = face + side * 1.5, along
    qvel = np.zeros(model.nv)
    qvel[axis] = -side * speed
    path, _ = c_run(model, qpos, qvel, 30)
    return side * (path[:, axis] - face)


@pytest.mark.parametrize("wall", range(7))
def test_walls_stop_the_torso(model, wall):
    (x0, x1), (y0, y1) = WALLS[wall]
    axis, face, along, side = THROWS[wall]
    assert face == ((x0, x1) if axis == 0 else (y0, y1))[(1 + side) // 2]  # the throws aim at the walls
    gap = _throw(model, wall)
    assert gap.min() < 1.0  # it reached the wall
    assert gap.min() > 0.2  # and the torso sphere (r 0.25) stopped at it, within the contact's give


def test_without_the_walls_collision_the_torso_passes():
    # Negative control for the test above: the same throws through walls that no longer collide.
    m = mujoco.MjModel.from_xml_string(am.model_xml())
    for g in range(m.ngeom):
        if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith("wall_"):
            m.geom_conaffinity[g] = m.geom_contype[g] = 0
    for wall in range(7):
        assert _throw(m, wall).min() < -3.0


# --------------------------------------------------------------------------------------------
# MJX


@pytest.fixture(scope="module")
def mjx_step(env):
    return jax.jit(env.step)


def _mjx_and_c(env, model, step, qpos, qvel, warmstart, ctrl, n=10):
    ref, _ = c_run(model, qpos, qvel, n, ctrl)
    s = am.AntState(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32), jnp.asarray(warmstart, jnp.float32))
    got = []
    for _ in range(n):
        s = step(s, jnp.asarray(ctrl, jnp.float32))
        got.append(np.asarray(s.qpos))
    return np.array(got), ref


@pytest.mark.slow
def test_mjx_step_agrees_with_the_c_mujoco(env, model, mjx_step):
    # Measured: 1e-5 in flight, 1e-6 standing, 1.5e-5 standing under the motors. Where a foot
    # lands or slides they part (0.3 rad/s in a joint speed at the first touch, in float64 too):
    # MJX's plane contacts take another tangent frame than C MuJoCo's, which turns the pyramidal
    # friction cone (the original's) differently. So no comparison through a landing.
    ctrl = np.array([0.8, -0.6, 0.5, 1.0, -1.0, 0.3, -0.4, 0.9])
    s = env.reset()
    qpos, qvel = np.asarray(s.qpos, np.float64), np.asarray(s.qvel, np.float64)
    # In flight (3 m up, no contact in 10 steps): RK4, masses, motors, limits, damping.
    high = qpos.copy()
    high[2] = 3.0
    got, ref = _mjx_and_c(env, model, mjx_step, high, qvel, np.zeros(14), ctrl)
    np.testing.assert_allclose(got, ref, atol=1e-4)
    assert np.abs(ref[-1] - ref[0]).max() > 0.5  # the controls moved it: the comparison means something
    # Standing where the C MuJoCo settled it, at rest and pushing with the motors (static contacts).
    _, d = c_run(model, qpos, qvel, 800)
    for push in (0.0, 0.3):
        got, ref = _mjx_and_c(env, model, mjx_step, d.qpos.copy(), d.qvel.copy(), d.qacc_warmstart.copy(), push * ctrl)
        np.testing.assert_allclose(got, ref, atol=1e-4)
        assert (np.abs(ref[-1] - d.qpos).max() > 5e-3) == (push > 0)


@pytest.mark.slow
def test_same_genome_same_outcome_twice(env):
    g = 0.5 * jax.random.normal(jax.random.PRNGKey(3), (2, env.controller.genome_size))
    f = jax.jit(lambda g: evaluate(env, g, n_samples=2, with_render=True))
    a, b = f(g), f(g)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert a.steps.tolist() == [20, 20] and a.render_states.shape == (2, 2, 3)
    assert not np.allclose(a.descriptor[0], a.descriptor[1])  # two genomes, two outcomes
    np.testing.assert_allclose(a.points[:, -1], a.descriptor)
