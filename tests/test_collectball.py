"""Tests of CollectBall (envs/collectball.py, fastsim.light_sensors) against references computed by
hand from the spec, scripted policies driving the robot through `step`, brute-force numpy checks
of the ball bookkeeping, and the arena bitmap.

This module runs the settings that are not the code's (distance-valued light sensors in the
symmetric order, the 45-degree heading, the nearest-ball grab at the new position, the exact disk
and rays); the bookkeeping invariants hold under both. The defaults (the authors' code) are tested
in tests/test_collectball_code.py."""
from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import evaluate, fastsim
from envs.collectball import ARENA_WALLS, COLLECTED, HELD, ON_FLOOR, CollectBall, arena_walls
from envs.geometry import rasterize, read_pbm, walls_from_segments

PBM = Path(__file__).resolve().parents[2] / "shared" / "data" / "collectball_arena.pbm"
T = 300  # short horizon for the genome rollouts
BASKET = np.array([100.0, 500.0])
BALLS = np.array([(75, 75), (75, 540), (225, 540), (450, 450), (450, 75), (225, 225)], float)
DIAG = 600.0 * math.sqrt(2.0)  # light readings are 1 - d / DIAG
INNER_LO, INNER_HI = 15.0, 585.0  # inner faces of the 5-px frame
R2 = math.sqrt(2.0)


LEGACY = dict(light_sensors="distance", light_order="symmetric", heading_units="degrees", grab_rule="nearest",
              collision="disk", lasers="exact")


@pytest.fixture(scope="module")
def env():
    return CollectBall(episode_length=T, **LEGACY)


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def run_batch(env):
    return jax.jit(lambda g: evaluate(env, g, n_samples=T, with_render=True))


@pytest.fixture(scope="module")
def genomes(env):
    rng = np.random.default_rng(42)
    n = env.controller.genome_size
    return np.concatenate([rng.normal(size=(8, n)), rng.uniform(-5, 5, size=(8, n))]).astype(np.float32)


@pytest.fixture(scope="module")
def rollouts(run_batch, genomes):
    return jax.tree.map(np.asarray, run_batch(jnp.asarray(genomes)))


def _f32(v):
    return jnp.asarray(np.asarray(v, np.float32))


def _pose(x, y, theta):
    return fastsim.Pose(_f32(x), _f32(y), _f32(theta))


def _state(env, x, y, theta, balls=None, status=None):
    """The reset state moved to a pose, with balls / statuses replaced (sensors are stale until
    the next step)."""
    s = env.reset()
    return s.replace(pose=_pose(x, y, theta),
                     balls=_f32(BALLS if balls is None else balls),
                     status=jnp.asarray(np.zeros(6, np.int32) if status is None else np.asarray(status, np.int32)))


STILL_OFF = np.array([0.0, 0.0, -1.0], np.float32)  # no motion, grab off
STILL_ON = np.array([0.0, 0.0, 1.0], np.float32)  # no motion, grab on


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


# --------------------------------------------------------------------------------------------
# Controller, reset, observation


def test_genome_size_and_io(env):
    assert env.controller.genome_size == 93 == (10 * 5 + 1) + (5 * 5 + 1) + (5 * 3 + 1)
    assert env.controller.input_size == 10 and env.controller.output_size == 3
    s = env.reset()
    g = jnp.asarray(np.random.default_rng(0).normal(size=93).astype(np.float32))
    out = env.controller(env.controller.decode(g), env.observe(s), 0)
    assert out.shape == (3,)


def test_reset_state_and_observation(env):
    s = env.reset()
    np.testing.assert_allclose([float(s.pose.x), float(s.pose.y)], BASKET)
    np.testing.assert_allclose(float(s.pose.theta), math.pi / 4, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(s.balls), BALLS)
    np.testing.assert_array_equal(np.asarray(s.status), np.zeros(6))
    obs = np.asarray(env.observe(s))
    assert obs.shape == (10,)
    # lasers: +45 (clockwise on screen, y down) points straight down onto y = 585 after 85;
    # 0 (down-right) and -45 (right) see nothing within 100.
    np.testing.assert_allclose(obs[:3], [85.0, 100.0, 100.0], atol=1e-3)
    np.testing.assert_array_equal(obs[3:5], [0.0, 0.0])
    # ball sensors: only (225, 540) is inside an aperture: bearing atan2(40, 125) = 17.7 deg,
    # relative -27.3 deg, within 25 of the -20 sensor only; the others are > 25 deg off both
    bearing = math.degrees(math.atan2(40.0, 125.0)) - 45.0
    assert abs(bearing + 20) <= 25 < abs(bearing - 20)
    for b in BALLS[[0, 1, 3, 4, 5]]:
        rel = _wrap(math.atan2(b[1] - 500, b[0] - 100) - math.pi / 4)
        assert abs(math.degrees(rel) - 20) > 25 and abs(math.degrees(rel) + 20) > 25
    np.testing.assert_allclose(obs[5:7], [0.0, 1 - math.hypot(125, 40) / DIAG], atol=1e-6)
    # basket sensors: the basket is at the robot's centre, seen by both; not holding
    np.testing.assert_allclose(obs[7:10], [1.0, 1.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("action, forward, turn", [((0.5, 0.5), 1.0, 0.0), ((1.0, 1.0), 2.0, 0.0),
                                                   ((3.0, 3.0), 4.0, 0.0), ((-9.0, -9.0), -4.0, 0.0),
                                                   ((-1.0, 1.0), 0.0, 0.2), ((0.25, -0.25), 0.0, -0.05)])
def test_wheels_are_outputs_times_two_clipped_to_four(env, step, action, forward, turn):
    """From (300, 450) heading 0 (free all around): straight moves of 2 x the output, at most 4;
    turning in place by (d_r - d_l) / 20."""
    s = step(_state(env, 300.0, 450.0, 0.0), np.array([*action, -1.0], np.float32))
    np.testing.assert_allclose([float(s.pose.x), float(s.pose.y)], [300.0 + forward, 450.0], atol=1e-4)
    assert float(s.pose.theta) == pytest.approx(turn, abs=1e-6)


# --------------------------------------------------------------------------------------------
# Geometry: the fitted walls against the bitmap, lasers against hand-computed distances


@pytest.fixture(scope="module")
def bitmap():
    if not PBM.exists():
        pytest.skip(f"{PBM} is absent")
    return read_pbm(PBM)


def _iou(a, b):
    return float((a & b).sum() / (a | b).sum())


def test_arena_walls_match_bitmap(bitmap):
    assert bitmap.shape == (200, 200)
    frame = np.ones((200, 200), bool)
    frame[5:-5, 5:-5] = False
    assert bitmap[frame].all() and not bitmap[5:-5, 5].all(), "the frame is 5 px = 15 units"
    iou = _iou(rasterize(arena_walls(), 200, 600.0) > 0.5, bitmap)
    assert iou >= 0.9, f"IoU(arena_walls, bitmap) = {iou:.4f} < 0.9"
    # the interior walls alone on the interior
    inner = rasterize(walls_from_segments(ARENA_WALLS[:, :4], ARENA_WALLS[:, 4]), 200, 600.0) > 0.5
    iou_inner = _iou(inner & ~frame, bitmap & ~frame)
    assert iou_inner >= 0.9, f"IoU(interior walls, bitmap interior) = {iou_inner:.4f}"
    # the gap of the horizontal wall is free in both; the wall row is wall either side of it
    row = int(301.5 // 3)
    assert not bitmap[row, 381 // 3 + 1 : 522 // 3 - 1].any() and bitmap[row, 10:120].all()
    print(f"IoU full = {iou:.4f}, interior = {iou_inner:.4f}")


def _lasers(env, x, y, theta):
    return np.asarray(fastsim.lasers(env.robot, env.walls, _pose(x, y, theta)))


@pytest.mark.parametrize(
    "pose, expected",
    [
        # under the horizontal wall (lower face y = 306), facing up: 0 hits it after 44, the
        # diagonals after 44 sqrt 2 (at x = 244 and 156, clear of the stub at x >= 297)
        ((200.0, 350.0, -math.pi / 2), (44 * R2, 44.0, 44 * R2)),
        # left of the stub (left face x = 297, bottom y = 381), facing right: 0 hits it after 47;
        # +45 (down-right) passes under the stub's end (y = 387 at x = 297) and misses; -45
        # (up-right) meets the wall's lower face y = 306 at x = 284 after 34 sqrt 2
        ((250.0, 340.0, 0.0), (100.0, 47.0, 34 * R2)),
        # under the gap (x in (381, 522)), facing up: 0 and +45 go through; -45 (up-left) hits
        # the lower face of the left part at x = 376 < 381 after 24 sqrt 2
        ((400.0, 330.0, -math.pi / 2), (100.0, 100.0, 24 * R2)),
        # in the gap, on the wall's centre line: facing left the end face x = 381 is 69 away and
        # the diagonals clear it; facing right the end face x = 522 is 72 away
        ((450.0, 301.5, math.pi), (100.0, 69.0, 100.0)),
        ((450.0, 301.5, 0.0), (100.0, 72.0, 100.0)),
        # bottom-left corner, facing left: +45 (up-left) onto x = 15, -45 (down-left) onto y = 585
        ((40.0, 570.0, math.pi), (25 * R2, 25.0, 15 * R2)),
        # right of the bottom stub (right face x = 306), facing left: all three hit it
        ((340.0, 560.0, math.pi), (34 * R2, 34.0, 25 * R2)),
    ],
)
def test_lasers_hand_values(env, pose, expected):
    np.testing.assert_allclose(_lasers(env, *pose), expected, atol=1e-3)


# --------------------------------------------------------------------------------------------
# Light sensors


def _lights(walls, pose, targets, on=None):
    t = np.asarray(targets, np.float32).reshape(-1, 2)
    on = np.ones(len(t), bool) if on is None else np.asarray(on, bool)
    return np.asarray(fastsim.light_sensors(walls, pose, _f32(t[:, 0]), _f32(t[:, 1]), jnp.asarray(on)))


@pytest.mark.parametrize("heading", [0.0, 1.0, -2.5])
def test_light_sensor_aperture(heading):
    """Axes at +20 and -20 deg, aperture 50: the +20 sensor sees relative bearings in [-5, 45],
    the -20 sensor [-45, 5]. No walls near the targets."""
    walls = walls_from_segments([(1000.0, 1000.0, 1010.0, 1000.0)], 1.0)
    pose = _pose(0.0, 0.0, heading)
    cases = {0.0: (1, 1), 3.0: (1, 1), -3.0: (1, 1), 10.0: (1, 0), -10.0: (0, 1), 30.0: (1, 0), -30.0: (0, 1),
             44.0: (1, 0), -44.0: (0, 1), 46.0: (0, 0), -46.0: (0, 0), 90.0: (0, 0), 180.0: (0, 0), -120.0: (0, 0)}
    for rel, (plus, minus) in cases.items():
        a = heading + math.radians(rel)
        d = 37.0
        got = _lights(walls, pose, [d * math.cos(a), d * math.sin(a)])
        exp = [d if plus else np.inf, d if minus else np.inf]
        np.testing.assert_allclose(got, exp, rtol=1e-5, err_msg=f"relative bearing {rel}")


def test_light_sensor_nearest_on_and_line_of_sight():
    # a wall x in [50, 54], y in [-30, 10]: it hides targets straight ahead beyond it
    walls = walls_from_segments([(52.0, -30.0, 52.0, 10.0)], 2.0)
    pose = _pose(0.0, 0.0, 0.0)
    # nearest of several inside the aperture
    got = _lights(walls, pose, [(40.0, 0.0), (30.0, 5.0), (20.0, -25.0)])
    assert got[0] == pytest.approx(math.hypot(30, 5), rel=1e-6)
    # a target that is off is ignored
    got = _lights(walls, pose, [(40.0, 0.0), (30.0, 5.0)], on=[True, False])
    np.testing.assert_allclose(got, [40.0, 40.0], rtol=1e-6)
    # behind the wall: unseen; the nearer one in front of it is seen
    np.testing.assert_array_equal(_lights(walls, pose, [(80.0, 0.0)]), [np.inf, np.inf])
    np.testing.assert_allclose(_lights(walls, pose, [(80.0, 0.0), (45.0, 3.0)]), [math.hypot(45, 3)] * 2, rtol=1e-6)
    # a ray that passes the wall's end: seen (+20 sensor only, bearing 20.6 deg)
    clear = (80.0, 30.0)  # the ray crosses x = 50..54 at y = 18.8..20.3, past the end y = 10
    np.testing.assert_allclose(_lights(walls, pose, [clear]), [math.hypot(*clear), np.inf], rtol=1e-6)
    # a wall beyond a target does not hide it
    np.testing.assert_allclose(_lights(walls, pose, [(49.0, 0.0)]), [49.0, 49.0], rtol=1e-6)
    # a target at the robot's centre is seen by both sensors, at distance 0
    np.testing.assert_array_equal(_lights(walls, pose, [(0.0, 0.0)]), [0.0, 0.0])


def test_light_sensors_in_the_arena(env, step):
    # Under the left part of the wall, facing up: every ball within the apertures is above the
    # wall, hence hidden; so is the basket (behind the robot anyway).
    s = step(_state(env, 200.0, 400.0, -math.pi / 2), STILL_OFF)
    np.testing.assert_array_equal(np.asarray(env.observe(s))[5:9], [0.0, 0.0, 0.0, 0.0])
    # Under the gap, facing up: (450, 75) is straight ahead through the gap, 325 away; the other
    # balls are more than 45 deg off.
    s = step(_state(env, 450.0, 400.0, -math.pi / 2), STILL_OFF)
    r = 1 - 325.0 / DIAG
    np.testing.assert_allclose(np.asarray(env.observe(s))[5:7], [r, r], atol=1e-6)
    # ... unless it is held or collected: only on-floor balls shine
    for st in (HELD, COLLECTED):
        status = np.zeros(6, np.int32)
        status[4] = st
        s = step(_state(env, 450.0, 400.0, -math.pi / 2, status=status), STILL_ON)
        np.testing.assert_array_equal(np.asarray(env.observe(s))[5:7], [0.0, 0.0])
    # Basket: from (100, 350) facing down it is 150 ahead; from (100, 200) the wall hides it.
    s = step(_state(env, 100.0, 350.0, math.pi / 2), STILL_OFF)
    np.testing.assert_allclose(np.asarray(env.observe(s))[7:9], [1 - 150.0 / DIAG] * 2, atol=1e-6)
    s = step(_state(env, 100.0, 200.0, math.pi / 2), STILL_OFF)
    np.testing.assert_array_equal(np.asarray(env.observe(s))[7:9], [0.0, 0.0])
    # The +20 sensor is clockwise on screen: from (100, 350) heading 90 - 30 deg the basket
    # (bearing 90) is at relative +30, seen only by it.
    s = step(_state(env, 100.0, 350.0, math.radians(60.0)), STILL_OFF)
    np.testing.assert_allclose(np.asarray(env.observe(s))[7:9], [1 - 150.0 / DIAG, 0.0], atol=1e-6)


# --------------------------------------------------------------------------------------------
# Grab and release, one step at a time from placed states


def _balls_with(idx_pos):
    balls = BALLS.copy()
    for i, p in idx_pos.items():
        balls[i] = p
    return balls


@pytest.mark.parametrize(
    "offset, taken",
    [((9.9, 0.0), True), ((0.0, -9.9), True), ((6.0, 8.0), True), ((10.1, 0.0), False), ((-7.2, 7.2), False),
     ((0.0, 0.0), True)],
)
def test_grab_radius(env, step, offset, taken):
    """A ball is grabbed iff its centre is within 10 (inclusive) of the robot's centre;
    (6, 8) is exactly 10, (-7.2, 7.2) is 10.18."""
    p = np.array([200.0, 200.0])  # the nearest original ball, (225, 225), is 35 away
    balls = _balls_with({5: p + offset})
    s = step(_state(env, *p, 0.3, balls=balls), STILL_ON)
    exp = np.zeros(6, int)
    exp[5] = HELD if taken else ON_FLOOR
    np.testing.assert_array_equal(np.asarray(s.status), exp)
    if taken:  # the held ball moves to the robot's centre, and the holding flag is on
        np.testing.assert_allclose(np.asarray(s.balls)[5], p, atol=1e-6)
        assert float(env.observe(s)[9]) == 1.0
    else:
        np.testing.assert_allclose(np.asarray(s.balls)[5], p + offset, atol=1e-5)
        assert float(env.observe(s)[9]) == 0.0
    # with the grab off nothing is ever taken
    s = step(_state(env, *p, 0.3, balls=balls), STILL_OFF)
    np.testing.assert_array_equal(np.asarray(s.status), np.zeros(6))


def test_grab_takes_nearest_and_one_at_a_time(env, step):
    p = np.array([200.0, 200.0])
    # three balls within reach, the nearest last in index order: 8 > 7.07 > 4
    balls = _balls_with({0: p + (0.0, 8.0), 4: p + (-5.0, -5.0), 5: p + (4.0, 0.0)})
    only5 = [0, 0, 0, 0, 0, HELD]
    s = step(_state(env, *p, 0.0, balls=balls), STILL_ON)
    np.testing.assert_array_equal(np.asarray(s.status), only5)
    # holding: the grab stays on, the others stay on the floor, the held one follows the robot
    for _ in range(3):
        s = step(s, np.array([0.5, 0.5, 1.0], np.float32))
        np.testing.assert_array_equal(np.asarray(s.status), only5)
        np.testing.assert_allclose(np.asarray(s.balls)[5], [float(s.pose.x), float(s.pose.y)], atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.balls)[[0, 4]], balls[[0, 4]], atol=1e-5)
    # release away from the basket while moving: dropped at the robot's new centre (204, 200);
    # grabbing again takes the nearest, the dropped ball (distance 0, ball 0 is 8.9 away)
    x_before = float(s.pose.x)
    s = step(s, np.array([0.5, 0.5, -1.0], np.float32))
    assert float(s.pose.x) == pytest.approx(x_before + 1.0, abs=1e-4)
    np.testing.assert_array_equal(np.asarray(s.status), np.zeros(6))
    np.testing.assert_allclose(np.asarray(s.balls)[5], [float(s.pose.x), float(s.pose.y)], atol=1e-6)
    assert float(env.observe(s)[9]) == 0.0
    s = step(s, STILL_ON)
    np.testing.assert_array_equal(np.asarray(s.status), only5)


@pytest.mark.parametrize("offset, collected", [((0.0, 0.0), True), ((9.9, 0.0), True), ((-6.0, -8.0), True),
                                               ((0.0, 10.1), False), ((25.0, -30.0), False)])
def test_release_in_basket(env, step, offset, collected):
    p = BASKET + offset
    status = np.zeros(6, np.int32)
    status[2] = HELD
    s0 = _state(env, *p, 1.0, balls=_balls_with({2: p}), status=status)
    s = step(s0, STILL_ON)  # holding, grab on: nothing changes
    np.testing.assert_array_equal(np.asarray(s.status), status)
    s = step(s, STILL_OFF)
    exp = np.zeros(6, int)
    exp[2] = COLLECTED if collected else ON_FLOOR
    np.testing.assert_array_equal(np.asarray(s.status), exp)
    r, a = env.reward(s)
    assert float(r) == (1.0 if collected else 0.0) and int(a) == (0 if collected else -1)
    np.testing.assert_allclose(np.asarray(s.balls)[2], BASKET if collected else p, atol=1e-5)
    # a collected ball cannot be grabbed again, though it is within reach
    s = step(s, STILL_ON)
    exp_after = exp.copy()
    if not collected:
        exp_after[2] = HELD
    np.testing.assert_array_equal(np.asarray(s.status), exp_after)


# --------------------------------------------------------------------------------------------
# Scripted policies: a closed-loop driver in Python, one env.step per action


class Script:
    """Turn in place towards a target, then drive straight to it; every state is logged."""

    def __init__(self, env, step):
        self.env, self.step = env, step
        self.s = env.reset()
        self.log = [self.s]

    def act(self, action):
        self.s = self.step(self.s, np.asarray(action, np.float32))
        self.log.append(self.s)
        return self.s

    @property
    def pos(self):
        return np.array([float(self.s.pose.x), float(self.s.pose.y)])

    def drive_to(self, target, grab, tol=0.5, max_steps=600):
        g = 1.0 if grab else -1.0
        for _ in range(max_steps):
            to = np.asarray(target, float) - self.pos
            dist = float(np.hypot(*to))
            if dist <= tol:
                return self.s
            err = _wrap(math.atan2(to[1], to[0]) - float(self.s.pose.theta))
            if abs(err) > 0.02:
                u = float(np.clip(5.0 * err, -1.0, 1.0))  # wheels -+2u: alpha = 4u / 20 = err
                self.act([-u, u, g])
            else:
                v = min(1.0, dist / 2.0)  # both wheels 2v forward
                self.act([v, v, g])
        raise AssertionError(f"did not reach {target} from {self.pos}")

    def face(self, target, grab):
        g = 1.0 if grab else -1.0
        for _ in range(100):
            to = np.asarray(target, float) - self.pos
            err = _wrap(math.atan2(to[1], to[0]) - float(self.s.pose.theta))
            if abs(err) < 1e-3:
                return self.s
            u = float(np.clip(5.0 * err, -1.0, 1.0))
            self.act([-u, u, g])
        raise AssertionError("did not turn")

    def statuses(self):
        return np.array([np.asarray(s.status) for s in self.log])

    def render_states(self):
        return np.array([np.asarray(self.env.render_state(s)) for s in self.log])


def _first_change(sc, ball, status):
    """Index of the first logged state where `ball` has `status`."""
    hits = np.nonzero(sc.statuses()[:, ball] == status)[0]
    assert len(hits), f"ball {ball} never had status {status}"
    return int(hits[0])


def test_scripted_collect_one_then_two(env, step):
    sc = Script(env, step)
    # to ball 1 (75, 540), 47 away, with the grab on: it is taken as soon as its centre is
    # within 10, not before
    sc.drive_to(BALLS[1], grab=True)
    k = _first_change(sc, 1, HELD)
    pos = lambda s: np.array([float(s.pose.x), float(s.pose.y)])
    assert np.linalg.norm(pos(sc.log[k]) - BALLS[1]) <= 10.0 < np.linalg.norm(pos(sc.log[k - 1]) - BALLS[1])
    # back to the start with the ball; it follows the robot
    sc.drive_to(BASKET, grab=True)
    np.testing.assert_allclose(np.asarray(sc.s.balls)[1], sc.pos, atol=1e-5)
    assert float(env.reward(sc.s)[0]) == 0.0 and float(env.observe(sc.s)[9]) == 1.0
    sc.act(STILL_OFF)  # release in the basket
    r, a = env.reward(sc.s)
    assert float(r) == 1.0 and int(a) == 0
    np.testing.assert_array_equal(np.asarray(sc.s.status), [0, COLLECTED, 0, 0, 0, 0])
    # the grab on in the basket does not take the collected ball back
    sc.act(STILL_ON)
    np.testing.assert_array_equal(np.asarray(sc.s.status), [0, COLLECTED, 0, 0, 0, 0])
    # a second ball, (225, 540): the count goes to 2
    sc.drive_to(BALLS[2], grab=True)
    sc.drive_to(BASKET, grab=True)
    sc.act(STILL_OFF)
    assert float(env.reward(sc.s)[0]) == 2.0
    np.testing.assert_array_equal(np.asarray(sc.s.status), [0, COLLECTED, COLLECTED, 0, 0, 0])
    _check_ball_invariants(sc.render_states()[None], reset_rs=np.asarray(env.render_state(env.reset())))


def test_scripted_drop_elsewhere_then_pick_again(env, step):
    sc = Script(env, step)
    sc.drive_to(BALLS[2], grab=True)
    assert np.asarray(sc.s.status)[2] == HELD
    # over ball 1 with the grab on while holding ball 2: ball 1 stays on the floor
    sc.drive_to(BALLS[1], grab=True)
    np.testing.assert_array_equal(np.asarray(sc.s.status), [0, 0, HELD, 0, 0, 0])
    # release at (75, 440), 65 from the basket: dropped there
    sc.drive_to((75.0, 440.0), grab=True)
    drop = sc.pos
    sc.act(STILL_OFF)
    np.testing.assert_array_equal(np.asarray(sc.s.status), np.zeros(6))
    np.testing.assert_allclose(np.asarray(sc.s.balls)[2], drop, atol=1e-5)
    assert float(env.reward(sc.s)[0]) == 0.0
    # drive away and look back: both ball sensors see it where it was dropped
    sc.drive_to((150.0, 440.0), grab=False)
    sc.face(drop, grab=False)
    d = np.linalg.norm(drop - sc.pos)
    np.testing.assert_allclose(np.asarray(env.observe(sc.s))[5:7], [1 - d / DIAG] * 2, atol=1e-5)
    # pick it again and bring it home
    sc.drive_to(drop, grab=True)
    assert np.asarray(sc.s.status)[2] == HELD
    sc.drive_to(BASKET, grab=True)
    sc.act(STILL_OFF)
    r, a = env.reward(sc.s)
    assert float(r) == 1.0 and int(a) == 0
    np.testing.assert_array_equal(np.asarray(sc.s.status), [0, 0, COLLECTED, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(sc.s.balls)[1], BALLS[1])  # ball 1 never moved
    _check_ball_invariants(sc.render_states()[None], reset_rs=np.asarray(env.render_state(env.reset())))


# --------------------------------------------------------------------------------------------
# Ball bookkeeping over many trajectories: a jnp pursuit policy with random actions mixed in,
# vmapped over seeds, checked step by step in numpy


def _check_ball_invariants(rs, reset_rs):
    """rs: (B, T, 20) render states (robot x, y; 6 balls x, y; 6 statuses) after each step."""
    rs = np.concatenate([np.broadcast_to(reset_rs, (rs.shape[0], 1, rs.shape[-1])), rs], axis=1)
    pos = rs[..., :2]
    balls = rs[..., 2:14].reshape(rs.shape[:2] + (6, 2))
    st = rs[..., 14:]
    assert np.isin(st, [ON_FLOOR, HELD, COLLECTED]).all(), "each ball is exactly one of floor/held/collected"
    assert ((st == HELD).sum(-1) <= 1).all(), "at most one ball held"
    held = st == HELD
    d_robot = np.linalg.norm(balls - pos[..., None, :], axis=-1)
    assert (d_robot[held] < 1e-4).all(), "a held ball is at the robot's centre"
    assert (np.linalg.norm(balls - BASKET, axis=-1)[st == COLLECTED] < 1e-4).all(), "collected: in the basket"
    prev, cur = st[:, :-1], st[:, 1:]
    assert not ((prev == COLLECTED) & (cur != COLLECTED)).any(), "collected is for good"
    assert not ((prev == ON_FLOOR) & (cur == COLLECTED)).any(), "only a held ball can be collected"
    grabbed = (prev == ON_FLOOR) & (cur == HELD)
    # grabbed: the ball's previous position was within 10 of the robot's new centre
    d_grab = np.linalg.norm(balls[:, :-1] - pos[:, 1:, None, :], axis=-1)
    assert (d_grab[grabbed] <= 10.0 + 1e-4).all()
    assert (grabbed.sum(-1) <= 1).all()
    in_basket = np.linalg.norm(pos[:, 1:] - BASKET, axis=-1) <= 10.0 + 1e-4
    collected = (prev == HELD) & (cur == COLLECTED)
    dropped = (prev == HELD) & (cur == ON_FLOOR)
    assert np.broadcast_to(in_basket[..., None], collected.shape)[collected].all()
    assert not np.broadcast_to((np.linalg.norm(pos[:, 1:] - BASKET, axis=-1) < 10.0 - 1e-4)[..., None],
                               dropped.shape)[dropped].any(), "a release in the basket collects"
    # a ball on the floor stays where it is, unless it was just dropped (then: at the robot)
    stay = (prev == ON_FLOOR) & (cur == ON_FLOOR)
    assert (np.linalg.norm(balls[:, 1:] - balls[:, :-1], axis=-1)[stay] < 1e-5).all(), "floor balls do not move"
    d_drop = np.linalg.norm(balls[:, 1:] - pos[:, 1:, None, :], axis=-1)
    assert (d_drop[dropped] < 1e-4).all(), "a dropped ball lies at the robot's centre"
    return dict(grabs=int(grabbed.sum()), drops=int(dropped.sum()), collections=int(collected.sum()))


def _pursuit_rollouts(env, n_seeds, n_steps):
    basket = jnp.asarray(BASKET, jnp.float32)

    def episode(key):
        def body(carry, key):
            s, goal = carry
            k_noise, k_act, k_goal, k_pt = jax.random.split(key, 4)
            pos = jnp.stack([s.pose.x, s.pose.y])
            holding = jnp.any(s.status == HELD)
            d = jnp.linalg.norm(s.balls - pos, axis=-1)
            nearest = s.balls[jnp.argmin(jnp.where(s.status == ON_FLOOR, d, jnp.inf))]
            target = jnp.where(holding, goal, nearest)
            to = target - pos
            dist = jnp.linalg.norm(to)
            err = jnp.mod(jnp.arctan2(to[1], to[0]) - s.pose.theta + jnp.pi, 2 * jnp.pi) - jnp.pi
            turn = jnp.clip(5.0 * err, -1.0, 1.0)
            fwd = jnp.where(jnp.abs(err) < 0.3, jnp.clip(dist / 2.0, 0.0, 1.0), 0.0)
            grab = jnp.where(holding & (dist < 2.0), -1.0, 1.0)
            action = jnp.stack([fwd - turn, fwd + turn, grab])
            noise = jax.random.uniform(k_act, (3,), minval=-1.5, maxval=1.5)
            action = jnp.where(jax.random.uniform(k_noise) < 0.15, noise, action)
            new = env.step(s, action)
            # after each grab, a new place to take the ball: the basket half of the time
            point = jax.random.uniform(k_pt, (2,), minval=40.0, maxval=560.0)
            fresh = jnp.where(jax.random.uniform(k_goal) < 0.5, basket, point)
            goal = jnp.where(jnp.any(new.status == HELD) & ~holding, fresh, goal)
            return (new, goal), env.render_state(new)

        (final, _), rs = jax.lax.scan(body, (env.reset(), basket), jax.random.split(key, n_steps))
        return rs, env.reward(final)

    return jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(0), n_seeds))


def test_balls_never_in_two_places(env):
    rs, (reward, area) = _pursuit_rollouts(env, n_seeds=48, n_steps=400)
    rs, reward, area = np.asarray(rs), np.asarray(reward), np.asarray(area)
    counts = _check_ball_invariants(rs, reset_rs=np.asarray(env.render_state(env.reset())))
    # the check is not vacuous: many grabs, drops away from the basket and collections
    assert counts["grabs"] >= 50 and counts["drops"] >= 20 and counts["collections"] >= 10, counts
    # the reward is the final count of collected balls
    np.testing.assert_array_equal(reward, (rs[:, -1, 14:] == COLLECTED).sum(-1))
    np.testing.assert_array_equal(area, np.where(reward > 0, 0, -1))
    print(counts)


def test_genome_rollouts_keep_invariants(env, rollouts):
    _check_ball_invariants(rollouts.render_states, reset_rs=np.asarray(env.render_state(env.reset())))
    np.testing.assert_array_equal(rollouts.reward, (rollouts.render_states[:, -1, 14:] == COLLECTED).sum(-1))
    np.testing.assert_array_equal(rollouts.steps, T)


# --------------------------------------------------------------------------------------------
# Determinism, descriptors


def test_rollouts_deterministic(run_batch, genomes, rollouts):
    again = jax.tree.map(np.asarray, run_batch(jnp.asarray(genomes)))
    for name in ("descriptor", "reward", "area", "points", "render_states", "steps"):
        np.testing.assert_array_equal(getattr(again, name), getattr(rollouts, name), err_msg=name)
    perm = np.random.default_rng(5).permutation(len(genomes))
    shuffled = jax.tree.map(np.asarray, run_batch(jnp.asarray(genomes[perm])))
    for name in ("descriptor", "reward", "area", "points", "render_states"):
        np.testing.assert_array_equal(getattr(shuffled, name), getattr(rollouts, name)[perm], err_msg=name)


def test_descriptors_in_unit_square(env, rollouts):
    for arr in (rollouts.descriptor, rollouts.points.reshape(-1, 2)):
        assert np.isfinite(arr).all()
        assert (arr >= (INNER_LO + 10.0) / 600 - 1e-6).all() and (arr <= (INNER_HI - 10.0) / 600 + 1e-6).all()
    np.testing.assert_array_equal(rollouts.descriptor, rollouts.points[:, -1])
    np.testing.assert_allclose(rollouts.descriptor, rollouts.render_states[:, -1, :2] / 600.0, atol=1e-7)
    assert env.descriptor_low == (0.0, 0.0) and env.descriptor_high == (1.0, 1.0)
    np.testing.assert_allclose(np.asarray(env.descriptor(_state(env, 150.0, 450.0, 0.0))), [0.25, 0.75], atol=1e-7)
    # the robots moved: not all final positions are the start
    assert np.abs(rollouts.descriptor * 600 - BASKET).max() > 50.0
    np.testing.assert_allclose(env.reward_centers, [BASKET])
    np.testing.assert_allclose(env.reward_radii, [10.0])


# --------------------------------------------------------------------------------------------
# Render

PIX = 600 / 64


def _pix(x, y):
    return int(y // PIX), int(x // PIX)  # (row, col), y down


def _rs(robot, balls=BALLS, status=None):
    status = np.zeros(6) if status is None else status
    rs = np.concatenate([np.asarray(robot, float), np.asarray(balls, float).ravel(), status])
    return jnp.asarray(rs.astype(np.float32))


@pytest.fixture(scope="module")
def render(env):
    return jax.jit(env.render)


def test_render_colours(env, render):
    robot = (450.0, 200.0)
    img = np.asarray(render(_rs(robot)))
    assert img.shape == (64, 64, 3) and img.dtype == np.float32
    assert img.min() >= 0.0 and img.max() <= 1.0
    np.testing.assert_allclose(img[0, 0], [0, 0, 0], atol=1e-3)  # the frame: black
    np.testing.assert_allclose(img[_pix(300.0, 595.0)], [0, 0, 0], atol=1e-3)
    for b in BALLS:  # balls: red
        np.testing.assert_allclose(img[_pix(*b)], [1, 0, 0], atol=1e-3, err_msg=str(b))
    np.testing.assert_allclose(img[_pix(*BASKET)], [0, 1, 0], atol=1e-3)  # basket: green
    np.testing.assert_allclose(img[_pix(*robot)], [0, 0, 1], atol=1e-3)  # robot: blue
    np.testing.assert_allclose(img[_pix(520.0, 520.0)], [1, 1, 1], atol=1e-3)  # free: white
    np.testing.assert_allclose(img[_pix(200.0, 450.0)], [1, 1, 1], atol=1e-3)  # robot's mirror
    # the interior walls (9 units, under a render pixel) are dark along their centre lines,
    # the gap is white
    for x in (60.0, 200.0, 360.0, 550.0):
        assert img[_pix(x, 301.5)].max() <= 0.4, x
    for y in (320.0, 370.0, 540.0, 570.0):
        assert img[_pix(301.5, y)].max() <= 0.4, y
    np.testing.assert_allclose(img[_pix(450.0, 301.5)], [1, 1, 1], atol=1e-3)
    # the small things cover a few pixels each
    blue = (img[..., 2] > 0.5) & (img[..., 0] < 0.5) & (img[..., 1] < 0.5)
    red = (img[..., 0] > 0.5) & (img[..., 1] < 0.5) & (img[..., 2] < 0.5)
    green = (img[..., 1] > 0.5) & (img[..., 0] < 0.5) & (img[..., 2] < 0.5)
    assert 3 <= blue.sum() <= 20 and 6 * 3 <= red.sum() <= 6 * 16 and 5 <= green.sum() <= 30
    np.testing.assert_array_equal(np.asarray(env.background_image(64)), np.asarray(env._background))


def test_render_held_collected_dropped(env, render):
    robot = np.array([44.5, 40.5]) * PIX  # on a pixel centre, under the gap
    # ball 1 held: drawn as a red dot on the blue robot, not at (75, 540)
    status = np.zeros(6)
    status[1] = HELD
    img = np.asarray(render(_rs(robot, _balls_with({1: robot}), status)))
    r0, c0 = _pix(*robot)
    np.testing.assert_allclose(img[r0, c0], [1, 0, 0], atol=1e-3)
    for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):  # the robot around it: mostly blue
        px = img[r0 + dr, c0 + dc]
        assert px[2] > 0.5 > px[0] and px[1] < 1e-3, px
    np.testing.assert_allclose(img[_pix(*BALLS[1])], [1, 1, 1], atol=1e-3)
    # the same robot without a ball: blue centre
    img_empty = np.asarray(render(_rs(robot)))
    np.testing.assert_allclose(img_empty[r0, c0], [0, 0, 1], atol=1e-3)
    # ball 1 collected: not drawn; the basket stays green
    status[1] = COLLECTED
    img = np.asarray(render(_rs(robot, _balls_with({1: BASKET}), status)))
    np.testing.assert_allclose(img[_pix(*BASKET)], [0, 1, 0], atol=1e-3)
    np.testing.assert_allclose(img[_pix(*BALLS[1])], [1, 1, 1], atol=1e-3)
    np.testing.assert_allclose(img[r0, c0], [0, 0, 1], atol=1e-3)
    # ball 1 dropped at (520, 150): red there, white at its start
    status[1] = ON_FLOOR
    img = np.asarray(render(_rs(robot, _balls_with({1: (520.0, 150.0)}), status)))
    np.testing.assert_allclose(img[_pix(520.0, 150.0)], [1, 0, 0], atol=1e-3)
    np.testing.assert_allclose(img[_pix(*BALLS[1])], [1, 1, 1], atol=1e-3)
    # elsewhere these frames equal the background plus the robot and the other balls
    diff = np.abs(img - img_empty).max(-1) > 1e-6
    rows, cols = np.nonzero(diff)
    near = lambda p: (np.abs(rows - _pix(*p)[0]) <= 2) & (np.abs(cols - _pix(*p)[1]) <= 2)
    assert np.all(near(BALLS[1]) | near((520.0, 150.0)))


def test_render_walls_follow_bitmap(env, render, bitmap):
    """Render pixels whose bitmap pixels are all wall are black; those free with a 6-unit margin
    and away from the moving parts and the basket are white."""
    img = np.asarray(render(_rs((300.0, 450.0))))
    centres = (np.arange(200) + 0.5) * 3.0
    n_black = n_free = 0
    for r in range(64):
        rows = (centres >= r * PIX - 6) & (centres < (r + 1) * PIX + 6)
        rows0 = (centres >= r * PIX) & (centres < (r + 1) * PIX)
        for c in range(64):
            cols = (centres >= c * PIX - 6) & (centres < (c + 1) * PIX + 6)
            cols0 = (centres >= c * PIX) & (centres < (c + 1) * PIX)
            centre = np.array([(c + 0.5) * PIX, (r + 0.5) * PIX])
            if bitmap[np.ix_(rows0, cols0)].all():
                n_black += 1
                assert img[r, c].max() <= 0.5, (r, c, img[r, c])
            elif not bitmap[np.ix_(rows, cols)].any():
                things = list(BALLS) + [BASKET, (300.0, 450.0)]
                if all(np.linalg.norm(centre - np.asarray(q)) > 25 + 2 * PIX for q in things):
                    n_free += 1
                    np.testing.assert_allclose(img[r, c], [1, 1, 1], atol=0.01, err_msg=f"pixel {(r, c)}")
    assert n_black >= 200 and n_free >= 2500, (n_black, n_free)
