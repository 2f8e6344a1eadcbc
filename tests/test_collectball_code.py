"""Tests of CollectBall's defaults, the authors' code (gym_collectball's CollectBall on libfastsim):
binary light sensors in the code's order, the start heading read in radians, the grab and release
at the previous step's position in dict order, sensing before the grab, the pixel world.

References are derived by hand from the code's formulas: libfastsim's `LightSensor::update`
(strict aperture, normalize(atan2(dy, dx) - theta) in (axis - 25, axis + 25) degrees, line of
sight), `Posture(100, 500, 45)` taking radians, the env's `catch` / `release` (`self.pos`, set at
the end of the previous step; the first ball of the `self.balls` dict strictly within 10; a
dropped ball re-inserted last), and the step order (the sensors are updated inside
`robot.move`, before catch / release; the holding flag after). The bookkeeping is checked over
many pursuit episodes by a numpy replay of those rules."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_file
from test_collectball import BALLS, BASKET, Script, _pursuit_rollouts

from envs import evaluate, fastsim, make_env
from envs.collectball import COLLECTED, HELD, ON_FLOOR, BallState, CollectBall
from envs.geometry import read_pbm, walls_from_segments

STILL_OFF = np.array([0.0, 0.0, -1.0], np.float32)
STILL_ON = np.array([0.0, 0.0, 1.0], np.float32)
FORWARD_ON = np.array([0.5, 0.5, 1.0], np.float32)  # x 2: both wheels 1 forward
FORWARD_OFF = np.array([0.5, 0.5, -1.0], np.float32)
HEADING = 45.0 - 14 * math.pi  # 45 rad, normalised: 1.0177 rad = 58.31 deg


@pytest.fixture(scope="module")
def env():
    return CollectBall(episode_length=300)


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def variant():
    """name -> (env, jitted step) for the other settings, compiled once."""
    envs = {"nearest": CollectBall(grab_rule="nearest"), "symmetric": CollectBall(light_order="symmetric"),
            "distance": CollectBall(light_sensors="distance")}
    return {k: (e, jax.jit(e.step)) for k, e in envs.items()}


def _f32(v):
    return jnp.asarray(np.asarray(v, np.float32))


def _state(x, y, theta, balls=None, status=None, order=None):
    """A state at a pose (its sensors are stale until the next step)."""
    return BallState(fastsim.Pose(_f32(x), _f32(y), _f32(theta)), jnp.zeros(3), jnp.zeros(2), jnp.zeros(4),
                     _f32(BALLS if balls is None else balls),
                     jnp.asarray(np.zeros(6, np.int32) if status is None else np.asarray(status, np.int32)),
                     jnp.asarray(np.arange(6, dtype=np.int32) if order is None else np.asarray(order, np.int32)))


def _only(i, pos, n=6):
    """Balls and statuses with ball i on the floor at pos and the others collected (collected
    balls shine no light and cannot be grabbed)."""
    balls = np.tile(BASKET, (n, 1))
    balls[i] = pos
    status = np.full(n, COLLECTED)
    status[i] = ON_FLOOR
    return balls, status


# --------------------------------------------------------------------------------------------
# Settings


def test_defaults_and_validation():
    env = make_env("collectball")
    assert (env.light_sensors, env.light_order, env.heading_units, env.grab_rule, env.collision, env.lasers) == (
        "binary", "code", "radians", "code", "pixel", "pixel")
    cases = [("light_sensors", "analog", "'binary', 'distance'"), ("light_order", "xml", "'code', 'symmetric'"),
             ("heading_units", "deg", "'radians', 'degrees'"), ("grab_rule", "first", "'code', 'nearest'"),
             ("collision", "bitmap", "'pixel', 'disk'"), ("lasers", "rays", "'pixel', 'exact'")]
    for field, bad, choices in cases:
        with pytest.raises(ValueError) as e:
            make_env("collectball", **{field: bad})
        assert str(e.value) == f"CollectBall.{field}={bad!r}: must be one of {choices}"


def test_arena_raster_is_the_bitmap():
    """The pixel world rasterises the fitted walls; for this arena that is the bitmap exactly."""
    env = make_env("collectball")
    np.testing.assert_array_equal(env.pixels.obstacle, read_pbm(shared_file("collectball_arena.pbm")))


# --------------------------------------------------------------------------------------------
# Start and light sensors


def test_start_heading_is_45_radians(env):
    assert float(jax.jit(env.reset)().pose.theta) == pytest.approx(HEADING, abs=1e-6)
    assert math.degrees(HEADING) == pytest.approx(58.31, abs=5e-3)
    assert CollectBall(heading_units="degrees").start_heading == pytest.approx(math.pi / 4, abs=1e-12)


def test_reset_observation_by_hand(env):
    """From (100, 500) heading 58.31 deg.

    Lasers (pixel lines from pixel (33, 167)): +45 (103.31 deg) ends at pixel (26, 199), a
    y-major line (n = 32, m = 7) that first meets the frame (rows 195..199) at step 28, pixel
    (33 - floor((31 + 392) / 64), 195) = (27, 195), i.e. (81, 585): sqrt(19^2 + 85^2) away;
    0 (58.31 deg) meets it at its end pixel (51, 195), 100.17 away: clipped to 100; -45 reaches
    (197, 523) in the open: 100.
    Ball sensors (-20, +20): (225, 540) has bearing 17.74 deg, relative -40.57: inside the -20
    sensor's (-45, 5), outside the +20 sensor's (-5, 45); every other ball is more than 60 deg
    off. Basket sensors: the basket is the robot's centre, bearing atan2(0, 0) = 0, relative
    -58.31: neither. Not holding."""
    obs = np.asarray(jax.jit(lambda: env.observe(env.reset()))())
    bearing = lambda b: math.atan2(b[1] - 500, b[0] - 100)  # noqa: E731
    rel = {tuple(b): math.degrees(math.remainder(bearing(b) - HEADING, 2 * math.pi)) for b in BALLS}
    assert rel[(225.0, 540.0)] == pytest.approx(-40.57, abs=0.01)
    assert all(abs(r) > 60 for b, r in rel.items() if b != (225.0, 540.0))
    np.testing.assert_allclose(obs, [math.hypot(19, 85), 100, 100, 0, 0, 1, 0, 0, 0, 0], atol=1e-3)


@pytest.mark.parametrize(
    "rel, dist, ball_lights",
    [(30.0, 50.0, (0, 1)), (-30.0, 50.0, (1, 0)), (0.0, 50.0, (1, 1)), (0.0, 250.0, (1, 1)), (4.0, 50.0, (1, 1)),
     (6.0, 50.0, (0, 1)), (-6.0, 50.0, (1, 0)), (44.0, 50.0, (0, 1)), (46.0, 50.0, (0, 0)), (-44.0, 50.0, (1, 0)),
     (-46.0, 50.0, (0, 0)), (180.0, 50.0, (0, 0))],
)
def test_ball_sensors_binary_in_code_order(env, step, variant, rel, dist, ball_lights):
    """Robot at (300, 450) heading 0 (no wall within 250 in these directions); one ball on the
    floor at a relative bearing (+ is clockwise on screen). Observation 5 is the -20 sensor
    (sees (-45, 5)), 6 the +20 sensor ((-5, 45)); a seen ball reads 1 at any distance."""
    a = math.radians(rel)
    balls, status = _only(3, (300 + dist * math.cos(a), 450 + dist * math.sin(a)))
    s = step(_state(300.0, 450.0, 0.0, balls, status), STILL_OFF)
    obs = np.asarray(env.observe(s))
    np.testing.assert_array_equal(obs[5:7], ball_lights)
    np.testing.assert_array_equal(obs[7:9], [0, 0])  # the basket is behind (bearing 166 deg)
    # the symmetric order swaps the ball sensors; distance readings give 1 - d / (600 sqrt 2)
    sym, sym_step = variant["symmetric"]
    got = np.asarray(sym.observe(sym_step(_state(300.0, 450.0, 0.0, balls, status), STILL_OFF)))
    np.testing.assert_array_equal(got[5:7], ball_lights[::-1])
    dist_env, dist_step = variant["distance"]
    got = np.asarray(dist_env.observe(dist_step(_state(300.0, 450.0, 0.0, balls, status), STILL_OFF)))
    np.testing.assert_allclose(got[5:7], np.asarray(ball_lights) * (1 - dist / (600 * math.sqrt(2))), atol=1e-5)


@pytest.mark.parametrize("heading, basket_lights", [(60.0, (1, 0)), (120.0, (0, 1)), (90.0, (1, 1)), (20.0, (0, 0))])
def test_basket_sensors_in_code_order(env, step, heading, basket_lights):
    """From (100, 350) the basket (100, 500) has bearing 90 deg: at heading 60 it is at +30, seen
    by the +20 sensor, observation 7; at heading 120, at -30: the -20 sensor, observation 8."""
    balls, status = _only(0, (75.0, 75.0))  # ball 0 far above the wall: hidden
    s = step(_state(100.0, 350.0, math.radians(heading), balls, status), STILL_OFF)
    obs = np.asarray(env.observe(s))
    np.testing.assert_array_equal(obs[7:9], basket_lights)
    np.testing.assert_array_equal(obs[5:7], [0, 0])


def _libfastsim_light(x, y, theta, targets, axis_deg, aperture_deg=50.0):
    """LightSensor::update's activation, transliterated (float64, no walls)."""
    def norm(a):
        while a > math.pi:
            a -= 2 * math.pi
        while a < -math.pi:
            a += 2 * math.pi
        return a
    lo, hi = norm(math.radians(axis_deg - aperture_deg / 2)), norm(math.radians(axis_deg + aperture_deg / 2))
    return float(any(lo < norm(math.atan2(ty - y, tx - x) - theta) < hi for tx, ty in targets))


def test_light_activated_matches_libfastsim():
    """Random poses and targets in the open (one wall far away), including targets at the robot's
    centre (bearing atan2(0, 0) = 0) and axes whose aperture wraps past +-180 (never active)."""
    walls = walls_from_segments([(5000.0, 5000.0, 5010.0, 5000.0)], 1.0)
    rng = np.random.default_rng(4)
    n, m = 400, 3
    pose = rng.uniform([0, 0, -math.pi], [600, 600, math.pi], size=(n, 3))
    tgt = rng.uniform(0, 600, size=(n, m, 2))
    tgt[::5, 0] = pose[::5, :2]  # one target at the centre in a fifth of the cases
    axes = (-20.0, 20.0, 170.0, -100.0)
    f = jax.jit(jax.vmap(lambda p, t: fastsim.light_activated(walls, fastsim.Pose(p[0], p[1], p[2]), t[:, 0], t[:, 1],
                                                              jnp.ones(m, bool), axes)))
    got = np.asarray(f(jnp.asarray(pose, jnp.float32), jnp.asarray(tgt, jnp.float32)))
    pose32, tgt32 = pose.astype(np.float32).astype(float), tgt.astype(np.float32).astype(float)
    exp = np.array([[_libfastsim_light(*p, t, a) for a in axes] for p, t in zip(pose32, tgt32)])
    assert exp[:, :2].mean() > 0.2 and not exp[:, 2].any()  # varied; the 170 axis wraps: never
    mismatch = np.argwhere(got != exp)
    assert len(mismatch) == 0, mismatch
    centre = exp[::5, :2]
    np.testing.assert_array_equal(got[::5, :2], centre)


def test_line_of_sight(env, step):
    # (200, 400) facing up: ball (225, 225) at relative +8.1 deg, but behind the wall at y = 301.5
    balls, status = _only(5, (225.0, 225.0))
    s = step(_state(200.0, 400.0, -math.pi / 2, balls, status), STILL_OFF)
    np.testing.assert_array_equal(np.asarray(env.observe(s))[5:9], [0, 0, 0, 0])
    # under the gap (x in 381..522), facing up: (450, 75) straight ahead, seen by both
    balls, status = _only(4, (450.0, 75.0))
    s = step(_state(450.0, 400.0, -math.pi / 2, balls, status), STILL_OFF)
    np.testing.assert_array_equal(np.asarray(env.observe(s))[5:9], [1, 1, 0, 0])


# --------------------------------------------------------------------------------------------
# Grab and release


def test_sensed_before_the_grab(env, step, variant):
    """The sensors are updated inside the move, before the catch: in the step that takes a ball
    the ball sensors still see it and the holding flag is already 1; one step later they do not."""
    balls, status = _only(5, (204.0, 200.0))  # 4 ahead of (200, 200) heading 0
    s = step(_state(200.0, 200.0, 0.0, balls, status), STILL_ON)
    assert np.asarray(s.status)[5] == HELD
    np.testing.assert_array_equal(np.asarray(env.observe(s))[5:10], [1, 1, 0, 0, 1])
    s = step(s, STILL_ON)
    np.testing.assert_array_equal(np.asarray(env.observe(s))[5:10], [0, 0, 0, 0, 1])
    # the nearest rule grabs first and senses after
    near, near_step = variant["nearest"]
    s = near_step(_state(200.0, 200.0, 0.0, balls, status), STILL_ON)
    np.testing.assert_array_equal(np.asarray(near.observe(s))[5:10], [0, 0, 0, 0, 1])


def test_grab_at_the_previous_position(env, step, variant):
    """A ball 10.5 ahead, driving at 1 per step with the grab on: the first step tests the
    previous position (10.5 away: no), the second the position after the first (9.5: taken)."""
    balls, status = _only(5, (210.5, 200.0))
    s = step(_state(200.0, 200.0, 0.0, balls, status), FORWARD_ON)
    assert float(s.pose.x) == pytest.approx(201.0, abs=1e-4) and np.asarray(s.status)[5] == ON_FLOOR
    s = step(s, FORWARD_ON)
    assert np.asarray(s.status)[5] == HELD
    np.testing.assert_allclose(np.asarray(s.balls)[5], [float(s.pose.x), float(s.pose.y)], atol=1e-6)
    # the nearest rule tests the new position: taken in the first step
    near, near_step = variant["nearest"]
    s = near_step(_state(200.0, 200.0, 0.0, balls, status), FORWARD_ON)
    assert np.asarray(s.status)[5] == HELD


@pytest.mark.parametrize("offset, taken", [(10.0, False), (9.99, True), (0.0, True)])
def test_grab_is_strict(env, step, offset, taken):
    balls, status = _only(5, (200.0 + offset, 200.0))
    s = step(_state(200.0, 200.0, 0.0, balls, status), STILL_ON)
    assert (np.asarray(s.status)[5] == HELD) == taken


def test_first_ball_in_dict_order_and_dropped_ball_goes_last(env, step, variant):
    """Balls 0 (8 away) and 5 (2 away) in reach: the dict {0, ..., 5} yields ball 0 first, though
    5 is nearer. Dropped (away from the basket) it is re-inserted last, {1, ..., 5, 0}: the next
    grab, both still in reach, takes ball 5."""
    balls, status = _only(0, (208.0, 200.0))
    balls[5], status[5] = (202.0, 200.0), ON_FLOOR
    s = step(_state(200.0, 200.0, 0.0, balls, status), STILL_ON)
    assert list(np.asarray(s.status)[[0, 5]]) == [HELD, ON_FLOOR]
    s = step(s, STILL_OFF)  # dropped at (200, 200)
    assert list(np.asarray(s.status)[[0, 5]]) == [ON_FLOOR, ON_FLOOR]
    np.testing.assert_allclose(np.asarray(s.balls)[0], [200.0, 200.0], atol=1e-6)
    assert int(np.argmax(np.asarray(s.order))) == 0
    s = step(s, STILL_ON)
    assert list(np.asarray(s.status)[[0, 5]]) == [ON_FLOOR, HELD]
    # the nearest rule takes ball 5 at once
    near, near_step = variant["nearest"]
    s = near_step(_state(200.0, 200.0, 0.0, balls, status), STILL_ON)
    assert list(np.asarray(s.status)[[0, 5]]) == [ON_FLOOR, HELD]


def test_release_at_the_previous_position(env, step, variant):
    """Holding ball 2 and driving away from the basket (+x, 1 per step) with the grab off:
    from x = 109.5 the previous position is 9.5 from the basket: collected (the new one is 10.5
    away: the nearest rule drops it there). From x = 150 the ball is dropped at (150, 500), where
    the robot was, not where it is."""
    status = np.zeros(6, np.int32)
    status[2] = HELD
    for x0, collected in [(109.5, True), (150.0, False)]:
        balls = BALLS.copy()
        balls[2] = (x0, 500.0)
        s = step(_state(x0, 500.0, 0.0, balls, status), FORWARD_OFF)
        assert float(s.pose.x) == pytest.approx(x0 + 1.0, abs=1e-4)
        assert np.asarray(s.status)[2] == (COLLECTED if collected else ON_FLOOR)
        np.testing.assert_allclose(np.asarray(s.balls)[2], BASKET if collected else (x0, 500.0), atol=1e-5)
        assert float(env.reward(s)[0]) == float(collected) and float(env.observe(s)[9]) == 0.0
    near, near_step = variant["nearest"]
    balls = BALLS.copy()
    balls[2] = (109.5, 500.0)
    s = near_step(_state(109.5, 500.0, 0.0, balls, status), FORWARD_OFF)
    assert np.asarray(s.status)[2] == ON_FLOOR
    np.testing.assert_allclose(np.asarray(s.balls)[2], (110.5, 500.0), atol=1e-4)


class _Script(Script):
    def __init__(self, env, step):
        self.env, self.step = env, step
        self.s = jax.jit(env.reset)()
        self.log = [self.s]


def test_scripted_collect_two(env, step):
    """Drive to ball 1 and back, then to ball 2 and back, with the code's rules: two collected."""
    sc = _Script(env, step)
    sc.drive_to(BALLS[1], grab=True)
    sc.act(STILL_ON)  # the grab tests the position before the last move
    assert np.asarray(sc.s.status)[1] == HELD
    sc.drive_to(BASKET, grab=True)
    sc.act(STILL_OFF)
    assert float(env.reward(sc.s)[0]) == 1.0
    sc.drive_to(BALLS[2], grab=True)
    sc.act(STILL_ON)
    sc.drive_to(BASKET, grab=True)
    sc.act(STILL_OFF)
    r, a = env.reward(sc.s)
    assert float(r) == 2.0 and int(a) == 0
    np.testing.assert_array_equal(np.asarray(sc.s.status), [0, COLLECTED, COLLECTED, 0, 0, 0])


# --------------------------------------------------------------------------------------------
# Bookkeeping over many episodes, against a numpy replay of the env's catch / release


def _replay_check(rs, reset_rs):
    """rs (B, T, 20): robot x, y; balls; statuses after each step. Replays `catch` / `release`
    with a Python dict per episode and checks every transition."""
    rs = np.concatenate([np.broadcast_to(reset_rs, (rs.shape[0], 1, rs.shape[-1])), rs], axis=1)
    counts = dict(grabs=0, drops=0, collections=0, not_nearest=0)
    for ep in rs:
        pos, balls, st = ep[:, :2], ep[:, 2:14].reshape(-1, 6, 2), ep[:, 14:].astype(int)
        floor = {i: tuple(BALLS[i]) for i in range(6)}  # the env's self.balls, in dict order
        held = -1
        for t in range(1, len(ep)):
            prev = pos[t - 1]  # the env's self.pos during step t
            new_st = st[t]
            changed = np.nonzero(new_st != st[t - 1])[0]
            assert len(changed) <= 1
            if held == -1 and len(changed):  # a catch
                i = int(changed[0])
                assert new_st[i] == HELD
                reach = [j for j in floor if math.dist(prev, floor[j]) < 10.0]
                assert reach and reach[0] == i, (t, reach, i)
                counts["not_nearest"] += i != min(reach, key=lambda j: math.dist(prev, floor[j]))
                del floor[i]
                held = i
                counts["grabs"] += 1
            elif held != -1 and len(changed):  # a release
                i = int(changed[0])
                assert i == held
                if math.dist(prev, BASKET) < 10.0:
                    assert new_st[i] == COLLECTED
                    counts["collections"] += 1
                else:
                    assert new_st[i] == ON_FLOOR
                    np.testing.assert_allclose(balls[t, i], prev, atol=1e-4)
                    floor[i] = tuple(prev)
                    counts["drops"] += 1
                held = -1
            for j, p in floor.items():
                np.testing.assert_allclose(balls[t, j], p, atol=1e-4)
            if held != -1:
                np.testing.assert_allclose(balls[t, held], pos[t], atol=1e-5)
            assert (np.linalg.norm(balls[t][new_st == COLLECTED] - BASKET, axis=-1) < 1e-4).all()
    return counts


def test_pursuit_bookkeeping(env):
    rs, (reward, area) = _pursuit_rollouts(env, n_seeds=24, n_steps=400)
    rs, reward = np.asarray(rs), np.asarray(reward)
    counts = _replay_check(rs, np.asarray(jax.jit(lambda: env.render_state(env.reset()))()))
    assert counts["grabs"] >= 25 and counts["drops"] >= 10 and counts["collections"] >= 5, counts
    np.testing.assert_array_equal(reward, (rs[:, -1, 14:] == COLLECTED).sum(-1))


def test_genome_rollouts_deterministic(env):
    g = np.random.default_rng(3).normal(size=(16, env.controller.genome_size)).astype(np.float32)
    f = jax.jit(lambda g: evaluate(env, g, n_samples=50, with_render=True))
    a, b = f(jnp.asarray(g)), f(jnp.asarray(g[::-1]))
    np.testing.assert_array_equal(np.asarray(a.render_states), np.asarray(b.render_states)[::-1])
    d = np.asarray(a.descriptor) * 600
    assert (d >= 15 + 7.5 - 1e-3).all() and (d <= 585 - 10.5).all()  # the 3-px disk stays off the frame
