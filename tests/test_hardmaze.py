"""Tests of HardMaze (envs/hardmaze.py, envs/fastsim.py, envs/controllers.py) against references
computed by hand from the spec, brute-force numpy over the wall list, and the maze bitmap.

This module runs the geometric settings (collision `disk`, lasers `exact`, the 15-unit robot in
frames): the rules shared by both settings (drive, reset, reward, descriptor, controller) are
tested here too. The default pixel world of libfastsim, and the match with the authors' rollouts,
are tested in tests/test_hardmaze_pixels.py."""
from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import evaluate, fastsim, make_env
from envs.hardmaze import MAZE_WALLS, MazeState

PBM = Path(__file__).resolve().parents[2] / "shared" / "data" / "maze_hard.pbm"
RADIUS = 10.0
INNER_LO, INNER_HI = 9.0, 591.0  # inner faces of the outer border
T = 300  # short horizon for the rollouts


LEGACY = dict(collision="disk", lasers="exact", render_robot_radius=15.0)


@pytest.fixture(scope="module")
def env():
    return make_env("hardmaze", episode_length=T, **LEGACY)


@pytest.fixture(scope="module")
def run_batch(env):
    return jax.jit(lambda g: evaluate(env, g, n_samples=T))


@pytest.fixture(scope="module")
def genomes(env):
    rng = np.random.default_rng(42)
    n = env.controller.genome_size
    # half N(0, 1) like the search's initial population, half wider so that robots turn and
    # drive hard into walls
    return np.concatenate([rng.normal(size=(10, n)), rng.uniform(-5, 5, size=(10, n))]).astype(np.float32)


@pytest.fixture(scope="module")
def rollouts(run_batch, genomes):
    return jax.tree.map(np.asarray, run_batch(jnp.asarray(genomes)))


def _pose(x, y, theta):
    f = lambda v: jnp.asarray(np.asarray(v, np.float32))
    return fastsim.Pose(f(x), f(y), f(theta))


def _state(x, y, theta):
    pose = _pose(x, y, theta)
    return MazeState(pose, jnp.zeros(3, jnp.float32), jnp.zeros(2, jnp.float32))


# --------------------------------------------------------------------------------------------
# Independent numpy model of the walls: the rectangles spanned by MAZE_WALLS (segment + half
# width) and the outer frame whose inner faces are at 9 and 591.


def _maze_rects():
    rects = []
    for x1, y1, x2, y2, hw in MAZE_WALLS.astype(np.float64):
        a, b = np.array([x1, y1]), np.array([x2, y2])
        length = np.linalg.norm(b - a)
        u = (b - a) / length
        rects.append((a, u, length, hw))
    return rects


def _dist_to_walls(pts):
    """(N, W) distance from each point to each wall (frame as 4 half-planes + maze rectangles)."""
    pts = np.asarray(pts, np.float64)
    x, y = pts[:, 0], pts[:, 1]
    cols = [np.maximum(x - INNER_LO, 0), np.maximum(INNER_HI - x, 0),
            np.maximum(y - INNER_LO, 0), np.maximum(INNER_HI - y, 0)]
    for a, u, length, hw in _maze_rects():
        r = pts - a
        s = r @ u  # along the segment
        v = r @ np.array([-u[1], u[0]])  # across
        ds = np.maximum(np.maximum(-s, s - length), 0)
        dv = np.maximum(np.abs(v) - hw, 0)
        cols.append(np.hypot(ds, dv))
    return np.stack(cols, axis=1)


def _in_wall(pts):
    return (_dist_to_walls(pts) == 0).any(axis=1)


def _march(p, d, max_range=100.0, step=5e-3):
    """First hit along a ray by brute-force sampling against the numpy wall model."""
    ts = np.arange(0, max_range + step, step)
    hit = _in_wall(np.asarray(p) + ts[:, None] * np.asarray(d))
    return float(ts[np.argmax(hit)]) if hit.any() else max_range


def _face_hit(p, d, wall_index):
    """Hand formula: distance along the ray p + t d to the face of maze wall `wall_index` that
    faces p (the centre line offset by the half width towards p), and where along the wall it is."""
    x1, y1, x2, y2, hw = MAZE_WALLS[wall_index].astype(np.float64)
    a, b = np.array([x1, y1]), np.array([x2, y2])
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-u[1], u[0]])
    s0 = (np.asarray(p) - a) @ n
    if s0 < 0:
        n, s0 = -n, -s0
    t = (hw - s0) / (np.asarray(d) @ n)
    along = (np.asarray(p) + t * np.asarray(d) - a) @ u
    return t, along, np.linalg.norm(b - a)


def _lasers(env, x, y, theta):
    return np.asarray(fastsim.lasers(env.robot, env.walls, _pose(x, y, theta)))


# --------------------------------------------------------------------------------------------
# Controller


def _mlp_reference(genome, obs, sizes=(5, 5, 5, 2)):
    g = np.asarray(genome, np.float64)
    x = np.asarray(obs, np.float64)
    i = 0
    for a, b in zip(sizes[:-1], sizes[1:]):
        w = g[i : i + a * b].reshape(a, b)
        bias = g[i + a * b]
        i += a * b + 1
        with np.errstate(over="ignore"):  # exp overflow -> inf -> output -1, as it should
            x = 2.0 / (1.0 + np.exp(-(x @ w + bias))) - 1.0
    assert i == len(g)
    return x


def test_genome_size(env):
    assert env.controller.genome_size == 63 == (5 * 5 + 1) + (5 * 5 + 1) + (5 * 2 + 1)


def test_mlp_matches_numpy_reference(env):
    rng = np.random.default_rng(0)
    ctrl = env.controller
    for scale in (0.5, 1.0, 3.0):
        for _ in range(5):
            g = (scale * rng.normal(size=63)).astype(np.float32)
            obs = rng.uniform(-1, 100, size=(7, 5)).astype(np.float32)
            obs[:, 3:] = rng.integers(0, 2, size=(7, 2))  # bumpers
            params = ctrl.decode(jnp.asarray(g))
            got = np.asarray(ctrl(params, jnp.asarray(obs), 0))
            exp = _mlp_reference(g, obs)
            assert got.shape == (7, 2)
            np.testing.assert_allclose(got, exp, atol=1e-5, rtol=1e-5)


def test_mlp_layout_single_weights(env):
    """A genome whose only non-zero genes are chosen weights gives outputs computable by hand."""
    ctrl = env.controller
    g = np.zeros(63, np.float32)
    obs = np.array([0.0, 2.0, 0.0, 0.0, 0.0], np.float32)
    # layer 1: w[1, 3] (row-major, index 1*5+3 = 8); layer 1 bias at 25
    g[8] = 1.0
    g[25] = 0.0
    # layer 2 starts at 26: w[3, 0] at 26 + 3*5 + 0 = 41; bias at 51
    g[41] = 2.0
    # layer 3 starts at 52: w[0, 1] at 52 + 0*2 + 1 = 53; bias at 62
    g[53] = 3.0
    g[62] = 0.5
    f = lambda v: 2 / (1 + math.exp(-v)) - 1
    h1 = f(2.0)  # hidden unit 3 of layer 1, others f(0) = 0
    h2 = f(2.0 * h1)  # hidden unit 0 of layer 2
    out = [f(0.5), f(3.0 * h2 + 0.5)]
    got = np.asarray(ctrl(ctrl.decode(jnp.asarray(g)), jnp.asarray(obs), 0))
    np.testing.assert_allclose(got, out, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Lasers


def test_reset_state(env):
    s = env.reset()
    np.testing.assert_allclose([float(s.pose.x), float(s.pose.y)], [60.0, 450.0])
    np.testing.assert_allclose(float(s.pose.theta), math.pi / 4, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(s.bumpers), [0.0, 0.0])
    # From the start every laser misses within 100: down-right, straight down (the bottom face is
    # 141 away) and right (the face of wall 1 is ~107 away).
    t, _, _ = _face_hit((60.0, 450.0), (1.0, 0.0), 1)
    assert t > 100.0
    np.testing.assert_allclose(np.asarray(s.lasers), [100.0, 100.0, 100.0], atol=1e-3)
    assert np.asarray(env.observe(s)).shape == (5,)


def _border_distance(x, y, a):
    c, s = math.cos(a), math.sin(a)
    ts = []
    if c > 1e-12:
        ts.append((INNER_HI - x) / c)
    if c < -1e-12:
        ts.append((INNER_LO - x) / c)
    if s > 1e-12:
        ts.append((INNER_HI - y) / s)
    if s < -1e-12:
        ts.append((INNER_LO - y) / s)
    return min(min(ts), 100.0)


R2 = math.sqrt(2.0)


@pytest.mark.parametrize(
    "pose, expected",
    [
        # bottom-left corner, facing left (-x): +45 deg (clockwise on screen, y down) points
        # up-left onto x = 9, 0 deg onto x = 9, -45 deg down-left onto y = 591.
        ((40.0, 570.0, math.pi), (31 * R2, 31.0, 21 * R2)),
        # near the top border, facing up (-y): both diagonals onto y = 9
        ((300.0, 40.0, -math.pi / 2), (31 * R2, 31.0, 31 * R2)),
        # near the right border, facing right: both diagonals onto x = 591
        ((570.0, 520.0, 0.0), (21 * R2, 21.0, 21 * R2)),
        ((575.0, 555.0, 0.0), (16 * R2, 16.0, 16 * R2)),
        # top-right corner, heading 0.3 rad: each laser computed by hand against the faces
        ((560.0, 40.0, 0.3), None),
        ((30.0, 30.0, -2.5), None),
    ],
)
def test_lasers_against_outer_border(env, pose, expected):
    x, y, th = pose
    hand = [_border_distance(x, y, th + math.radians(a)) for a in (45.0, 0.0, -45.0)]
    if expected is not None:
        np.testing.assert_allclose(hand, expected, atol=1e-9)  # the hand formula itself
    # no maze wall in the way (brute force over the wall list)
    march = [_march((x, y), (math.cos(th + math.radians(a)), math.sin(th + math.radians(a)))) for a in (45.0, 0.0, -45.0)]
    np.testing.assert_allclose(march, hand, atol=1e-2)
    np.testing.assert_allclose(_lasers(env, x, y, th), hand, atol=1e-3)


def test_laser_order_is_plus45_zero_minus45(env):
    """Bottom-right corner, facing +x from (570, 575): with y down the +45 laser points down-right
    and hits y = 591 after 16*sqrt(2); -45 points up-right and hits x = 591 after 21*sqrt(2)."""
    got = _lasers(env, 570.0, 575.0, 0.0)
    np.testing.assert_allclose(got, [16 * R2, 21.0, 21 * R2], atol=1e-3)


def test_lasers_against_maze_walls(env):
    # Wall 1 is the long near-vertical wall at x ~ 175.5 (half width 8.1); its left face is at
    # x ~ 167.4. From (120, 300) facing +x every laser hits that face.
    p = (120.0, 300.0)
    hand = []
    for a in (45.0, 0.0, -45.0):
        d = (math.cos(math.radians(a)), math.sin(math.radians(a)))
        t, along, length = _face_hit(p, d, 1)
        assert 0 < along < length and 0 < t < 100
        hand.append(t)
    assert abs(hand[1] - (175.5 - 8.1 - 120.0)) < 0.2  # sanity of the hand formula
    np.testing.assert_allclose(_lasers(env, *p, 0.0), hand, atol=1e-3)

    # Wall 2 is the diagonal (177, 306.7) -> (462.4, 466.2), half width 6.9. From (300, 430)
    # facing up (-y): the 0 and +45 (up-right) lasers hit its lower face; -45 (up-left) misses
    # within 100.
    p = (300.0, 430.0)
    th = -math.pi / 2
    exp = []
    for a in (45.0, 0.0, -45.0):
        d = (math.cos(th + math.radians(a)), math.sin(th + math.radians(a)))
        t, along, length = _face_hit(p, d, 2)
        exp.append(t if (0 < along < length and 0 < t < 100) else 100.0)
        assert abs(_march(p, d) - exp[-1]) < 1e-2  # nothing else in the way
    assert exp[2] == 100.0 and exp[0] < 100.0 and exp[1] < 100.0
    np.testing.assert_allclose(_lasers(env, *p, th), exp, atol=1e-3)


def test_lasers_miss_in_open_space(env):
    # (480, 150) facing +x: the right face is 111 away, the diagonals reach (550.7, 220.7) and
    # (550.7, 79.3) without meeting a wall
    np.testing.assert_allclose(_lasers(env, 480.0, 150.0, 0.0), [100.0, 100.0, 100.0], atol=1e-6)
    for a in (45.0, 0.0, -45.0):
        assert _march((480.0, 150.0), (math.cos(math.radians(a)), math.sin(math.radians(a)))) == 100.0


# --------------------------------------------------------------------------------------------
# Drive kinematics


def _drive(env, x, y, th, dl, dr):
    p = fastsim.drive(env.robot, _pose(x, y, th), jnp.asarray(np.float32(dl)), jnp.asarray(np.float32(dr)))
    return np.array([float(p.x), float(p.y), float(p.theta)])


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _libfastsim_move(x, y, th, dl, dr, w=20.0, m=4.0):
    """libfastsim Posture::move (with its straight-line branch), in float64."""
    dl, dr = float(np.clip(dl, -m, m)), float(np.clip(dr, -m, m))
    alpha = (dr - dl) / w
    if abs(alpha) < 1e-10:
        return np.array([x + dl * math.cos(th), y + dl * math.sin(th), _wrap(th)])
    r = dl / alpha + w / 2
    lx, ly = (math.cos(alpha) - 1) * r, math.sin(alpha) * r
    rot = th - math.pi / 2
    px = lx * math.cos(rot) - ly * math.sin(rot)
    py = lx * math.sin(rot) + ly * math.cos(rot)
    return np.array([x + px, y + py, _wrap(th + alpha)])


@pytest.mark.parametrize("th", [0.0, 0.3, 2.0, -1.2, math.pi / 4])
@pytest.mark.parametrize("d", [0.5, 1.0, 3.0, -2.0, 4.0])
def test_drive_straight(env, th, d):
    got = _drive(env, 100.0, 200.0, th, d, d)
    np.testing.assert_allclose(got[:2], [100.0 + d * math.cos(th), 200.0 + d * math.sin(th)], atol=1e-4)
    assert abs(_wrap(got[2] - th)) < 1e-6


@pytest.mark.parametrize("th", [0.0, 1.0, -2.5])
@pytest.mark.parametrize("d", [0.5, 1.0, 2.0, -3.0])
def test_drive_rotate_in_place(env, th, d):
    got = _drive(env, 100.0, 200.0, th, d, -d)
    np.testing.assert_allclose(got[:2], [100.0, 200.0], atol=1e-4)
    assert abs(_wrap(got[2] - (th - 2 * d / 20.0))) < 1e-5, got


def test_drive_clipping(env):
    th = 0.7
    # straight at more than 4 moves by 4 (or -4)
    for d, eff in [(10.0, 4.0), (4.5, 4.0), (-7.0, -4.0)]:
        got = _drive(env, 0.0, 0.0, th, d, d)
        np.testing.assert_allclose(got[:2], [eff * math.cos(th), eff * math.sin(th)], atol=1e-4)
    # rotate in place at most by 2 * 4 / 20 = 0.4 rad
    got = _drive(env, 0.0, 0.0, th, 9.0, -9.0)
    np.testing.assert_allclose(got, [0.0, 0.0, th - 0.4], atol=1e-5)
    # each wheel clipped separately
    np.testing.assert_allclose(_drive(env, 5.0, 5.0, th, 6.0, 2.0), _drive(env, 5.0, 5.0, th, 4.0, 2.0), atol=1e-6)
    np.testing.assert_allclose(_drive(env, 5.0, 5.0, th, 1.0, -20.0), _drive(env, 5.0, 5.0, th, 1.0, -4.0), atol=1e-6)


def test_drive_matches_libfastsim_formula(env):
    rng = np.random.default_rng(3)
    for _ in range(40):
        x, y = rng.uniform(50, 550, size=2)
        th = rng.uniform(-math.pi, math.pi)
        dl, dr = rng.uniform(-6, 6, size=2)
        got = _drive(env, x, y, th, dl, dr)
        exp = _libfastsim_move(x, y, th, dl, dr)
        np.testing.assert_allclose(got[:2], exp[:2], atol=2e-4)
        assert abs(_wrap(got[2] - exp[2])) < 1e-5
    # nearly straight (alpha ~ 1e-7): no 0/0, continuous with the straight line
    got = _drive(env, 10.0, 10.0, 0.5, 2.0, 2.0 + 2e-6)
    np.testing.assert_allclose(got[:2], [10 + 2 * math.cos(0.5), 10 + 2 * math.sin(0.5)], atol=1e-4)
    assert np.isfinite(got).all()


# --------------------------------------------------------------------------------------------
# Collisions


def test_rollouts_never_enter_walls(rollouts):
    pts = rollouts.points.reshape(-1, 2) * 600.0
    d = _dist_to_walls(pts)
    worst = d.min()
    assert worst >= RADIUS - 1e-3, f"a robot centre came within {worst:.4f} of a wall"
    # the test is meaningful: some robots actually touch walls
    assert (d.min(axis=1) < RADIUS + 0.5).sum() > 0, "no robot ever reached a wall"


def test_rollouts_stay_out_of_bitmap_walls(rollouts):
    """Against the original bitmap: a robot centre never lies in a wall pixel, and stays at least
    radius - 1.5 px (the fit's tolerance) from every wall pixel."""
    if not PBM.exists():
        pytest.skip(f"{PBM} is absent")
    from envs.geometry import read_pbm

    bmp = read_pbm(PBM)
    pts = rollouts.points.reshape(-1, 2) * 600.0
    col = np.clip((pts[:, 0] // 3).astype(int), 0, 199)
    row = np.clip((pts[:, 1] // 3).astype(int), 0, 199)
    assert not bmp[row, col].any()
    rows, cols = np.nonzero(bmp)
    lo = np.stack([cols * 3.0, rows * 3.0], 1)  # wall pixel squares [lo, lo + 3]
    worst = np.inf
    for chunk in np.array_split(np.unique(np.round(pts, 2), axis=0), 20):
        gap = np.maximum(np.maximum(lo[None] - chunk[:, None], chunk[:, None] - (lo[None] + 3.0)), 0)
        worst = min(worst, float(np.sqrt((gap**2).sum(-1)).min()))
    assert worst >= RADIUS - 4.5, f"a robot centre came within {worst:.3f} of a wall pixel"


def test_start_area_is_free_and_robot_can_move(rollouts):
    pts = rollouts.points * 600.0
    # after the first few steps every robot is still near the start
    assert np.all(np.linalg.norm(pts[:, 0] - [60.0, 450.0], axis=-1) <= 2 * 4.0 + 1e-3)
    # steps are bounded by the wheel clip (|displacement| <= 4 per step)
    steps = np.linalg.norm(np.diff(pts, axis=1), axis=-1)
    assert steps.max() <= 4.0 + 1e-3
    # robots do spread out
    assert np.ptp(pts[:, -1], axis=0).max() > 20.0


def test_turn_away_from_wall(env):
    step = jax.jit(env.step)
    # Against the left border (inner face x = 9), centre 10.5 from it, facing it (heading pi).
    s = _state(19.5, 500.0, math.pi)
    # forward: the attempted pose (x = 18.5) overlaps the wall -> position unchanged
    s1 = step(s, jnp.array([1.0, 1.0]))
    np.testing.assert_array_equal([float(s1.pose.x), float(s1.pose.y)], [19.5, 500.0])
    assert np.asarray(s1.bumpers).max() == 1.0, "a bumper must fire for a frontal contact"
    # Contact on the robot's right (heading pi - 0.8: the wall is at +0.8 rad relative, i.e.
    # clockwise on screen): right bumper only. The contact arc of the attempted pose (x ~ 18.5)
    # spans 0.8 rad +- acos(8.5 / 10) = [14, 78] deg, inside (0, 90).
    s_r = step(_state(19.2, 500.0, math.pi - 0.8), jnp.array([1.0, 1.0]))
    np.testing.assert_array_equal(np.asarray(s_r.bumpers), [0.0, 1.0])
    np.testing.assert_array_equal([float(s_r.pose.x), float(s_r.pose.y)], np.float32([19.2, 500.0]))
    s_l = step(_state(19.2, 500.0, -math.pi + 0.8), jnp.array([1.0, 1.0]))
    np.testing.assert_array_equal(np.asarray(s_l.bumpers), [1.0, 0.0])
    np.testing.assert_array_equal([float(s_l.pose.x), float(s_l.pose.y)], np.float32([19.2, 500.0]))
    # Backing into the wall behind: blocked, but the contact (180 +- 32 deg) is in no bumper's
    # quadrant; driving forward away from it is free.
    s_b = step(_state(19.2, 500.0, 0.0), jnp.array([-1.0, -1.0]))
    np.testing.assert_array_equal(np.asarray(s_b.bumpers), [0.0, 0.0])
    assert float(s_b.pose.x) == np.float32(19.2)
    s_f = step(_state(19.2, 500.0, 0.0), jnp.array([1.0, 1.0]))
    np.testing.assert_array_equal(np.asarray(s_f.bumpers), [0.0, 0.0])
    assert float(s_f.pose.x) == pytest.approx(20.2, abs=1e-5)

    # Different wheels against the wall: position unchanged, heading changes by (dr - dl) / 20.
    s2 = step(s, jnp.array([1.0, 0.6]))
    np.testing.assert_array_equal([float(s2.pose.x), float(s2.pose.y)], [19.5, 500.0])
    assert abs(_wrap(float(s2.pose.theta) - (math.pi - 0.02))) < 1e-5
    assert np.asarray(s2.bumpers).max() == 1.0

    # Keep pushing while turning: stuck in place but turning, until it faces away from the wall.
    s3 = s
    for _ in range(40):
        s3 = step(s3, jnp.array([1.0, 0.6]))
    np.testing.assert_allclose([float(s3.pose.x), float(s3.pose.y)], [19.5, 500.0], atol=1e-5)
    assert abs(_wrap(float(s3.pose.theta) - (math.pi - 0.8))) < 1e-4
    # Turn in place by pi (alpha = 0.1 per step) then drive: it moves away from the wall.
    for _ in range(31):
        s3 = step(s3, jnp.array([-1.0, 1.0]))
    np.testing.assert_allclose([float(s3.pose.x), float(s3.pose.y)], [19.5, 500.0], atol=1e-3)
    th = float(s3.pose.theta)
    assert abs(_wrap(th - (math.pi - 0.8 + 3.1))) < 1e-4 and math.cos(th) > 0.6
    x0, y0 = float(s3.pose.x), float(s3.pose.y)
    for _ in range(10):
        s3 = step(s3, jnp.array([1.0, 1.0]))
    np.testing.assert_allclose([float(s3.pose.x), float(s3.pose.y)],
                               [x0 + 10 * math.cos(th), y0 + 10 * math.sin(th)], atol=1e-3)
    np.testing.assert_array_equal(np.asarray(s3.bumpers), [0.0, 0.0])
    # the lasers of the state are those of its pose
    np.testing.assert_allclose(np.asarray(s3.lasers), _lasers(env, float(s3.pose.x), float(s3.pose.y), th), atol=1e-4)


def test_collision_with_maze_wall_reverts_position(env):
    """Against wall 1's left face (x ~ 167.4 at y = 300): a robot centre 10.2 from the face
    facing +x cannot move forward by 1, but can move along the face."""
    step = jax.jit(env.step)
    t, _, _ = _face_hit((100.0, 300.0), (1.0, 0.0), 1)
    x = 100.0 + t - 10.2
    s = step(_state(x, 300.0, 0.0), jnp.array([1.0, 1.0]))
    assert float(s.pose.x) == pytest.approx(x, abs=1e-5) and float(s.pose.y) == pytest.approx(300.0)
    np.testing.assert_array_equal(np.asarray(s.bumpers), [1.0, 1.0])  # frontal: both quadrants
    s = step(_state(x, 300.0, math.pi / 2), jnp.array([1.0, 1.0]))  # along the face (down)
    assert float(s.pose.y) == pytest.approx(301.0, abs=1e-4)
    np.testing.assert_array_equal(np.asarray(s.bumpers), [0.0, 0.0])


# --------------------------------------------------------------------------------------------
# Determinism


def test_rollouts_deterministic(run_batch, genomes, rollouts):
    again = jax.tree.map(np.asarray, run_batch(jnp.asarray(genomes)))
    for name in ("descriptor", "reward", "area", "points", "render_states", "steps"):
        np.testing.assert_array_equal(getattr(again, name), getattr(rollouts, name), err_msg=name)
    # the same genomes in another order give the same rollouts
    perm = np.random.default_rng(5).permutation(len(genomes))
    shuffled = jax.tree.map(np.asarray, run_batch(jnp.asarray(genomes[perm])))
    for name in ("descriptor", "reward", "area", "points", "steps"):
        np.testing.assert_array_equal(getattr(shuffled, name), getattr(rollouts, name)[perm], err_msg=name)


def test_rollout_same_in_other_batch(env, genomes, rollouts):
    """Genome 3 in a batch of a different size, at another position, among other genomes."""
    rng = np.random.default_rng(9)
    batch = rng.normal(size=(5, genomes.shape[1])).astype(np.float32)
    batch[2] = genomes[3]
    other = jax.tree.map(np.asarray, jax.jit(lambda g: evaluate(env, g, n_samples=T))(jnp.asarray(batch)))
    np.testing.assert_array_equal(other.points[2], rollouts.points[3])
    np.testing.assert_array_equal(other.descriptor[2], rollouts.descriptor[3])


# --------------------------------------------------------------------------------------------
# Reward


@pytest.mark.parametrize(
    "x, y, reward, area",
    [
        (60.0, 60.0, 1.0, 0),
        (85.0, 60.0, 0.5, 0),
        (90.0, 60.0, 0.4, 0),
        (60.0 - 18.0, 60.0 + 24.0, 0.4, 0),  # d = 30
        (100.0, 240.0, 0.2, 1),
        (100.0 - 6.0, 200.0 - 8.0, 0.8, 1),  # d = 10
        (100.0, 200.0, 1.0, 1),
        (60.0 + 49.0, 60.0, 0.02, 0),
        (60.0 + 51.0, 60.0, 0.0, -1),
        (100.0, 260.0, 0.0, -1),
        (300.0, 300.0, 0.0, -1),
        (60.0, 450.0, 0.0, -1),
    ],
)
def test_reward(env, x, y, reward, area):
    r, a = env.reward(_state(x, y, 0.3))
    d = min(math.hypot(x - 60, y - 60), math.hypot(x - 100, y - 200))
    hand = max(0.0, (50.0 - d) / 50.0)
    assert hand == pytest.approx(reward, abs=1e-9)  # the table agrees with (R - d) / R
    assert float(r) == pytest.approx(reward, abs=1e-5)
    assert int(a) == area


def test_rollout_reward_consistent_with_final_point(rollouts):
    final = rollouts.descriptor * 600.0
    for p, r, a in zip(final, rollouts.reward, rollouts.area):
        d = np.hypot(*(np.array([[60.0, 60.0], [100.0, 200.0]]) - p).T)
        inside = np.nonzero(d <= 50.0)[0]
        if len(inside):
            assert a == inside[0] and r == pytest.approx((50 - d[inside[0]]) / 50, abs=1e-5)
        else:
            assert a == -1 and r == 0.0
    np.testing.assert_array_equal(rollouts.descriptor, rollouts.points[:, -1])
    np.testing.assert_array_equal(rollouts.steps, T)


# --------------------------------------------------------------------------------------------
# Render


@pytest.fixture(scope="module")
def render(env):
    return jax.jit(env.render)


def _pix(x, y):
    return int(y // (600 / 64)), int(x // (600 / 64))  # (row, col), y down


def _bitmap_block(bmp, row, col, margin):
    """Bitmap pixels whose centres lie in render pixel (row, col) grown by `margin` world units."""
    s = 600 / 64
    centres = (np.arange(200) + 0.5) * 3.0
    rows = (centres >= row * s - margin) & (centres < (row + 1) * s + margin)
    cols = (centres >= col * s - margin) & (centres < (col + 1) * s + margin)
    return bmp[np.ix_(rows, cols)]


def test_render_colours(env, render):
    robot = (450.0, 200.0)  # not on the diagonal, so that swapping x and y would show
    img = np.asarray(render(jnp.array(robot)))
    assert img.shape == (64, 64, 3)
    assert img.dtype == np.float32
    assert img.min() >= 0.0 and img.max() <= 1.0
    np.testing.assert_allclose(img[_pix(60.0, 60.0)], [1, 0, 0], atol=1e-3)  # reward centre: red
    np.testing.assert_allclose(img[_pix(100.0, 200.0)], [1, 0, 0], atol=1e-3)
    np.testing.assert_allclose(img[0, 0], [0, 0, 0], atol=1e-3)  # the frame: black
    np.testing.assert_allclose(img[_pix(595.0, 300.0)], [0, 0, 0], atol=1e-3)
    np.testing.assert_allclose(img[_pix(*robot)], [0, 0, 1], atol=1e-3)  # the robot: blue
    np.testing.assert_allclose(img[_pix(520.0, 300.0)], [1, 1, 1], atol=1e-3)  # free: white
    np.testing.assert_allclose(img[_pix(200.0, 450.0)], [1, 1, 1], atol=1e-3)  # robot's mirror
    # the robot is a small disk: a few blue pixels (radius 15 drawn -> about pi * 1.6^2 px)
    blue = (img[..., 2] > 0.5) & (img[..., 0] < 0.5)
    assert 3 <= blue.sum() <= 20
    rows, cols = np.nonzero(blue)
    assert np.abs(rows - _pix(*robot)[0]).max() <= 2 and np.abs(cols - _pix(*robot)[1]).max() <= 2


def test_render_walls_follow_bitmap(env, render):
    """Render pixels that are wall in the bitmap are black, those free in the bitmap white.

    The fitted walls differ from the bitmap by about a bitmap pixel, so: a render pixel whose
    bitmap pixels (and those within 1.5 units) are all wall must be black; one whose bitmap pixels
    are all wall must be mostly black; one free with a 6-unit margin, away from the reward areas
    and the robot, must be white."""
    if not PBM.exists():
        pytest.skip(f"{PBM} is absent")
    from envs.geometry import read_pbm

    bmp = read_pbm(PBM)
    img = np.asarray(render(jnp.array([300.0, 300.0])))
    s = 600 / 64
    n_black = n_inner_black = n_dark = n_free = 0
    for r in range(64):
        for c in range(64):
            centre = np.array([(c + 0.5) * s, (r + 0.5) * s])
            if _bitmap_block(bmp, r, c, 1.5).all():
                n_black += 1
                n_inner_black += 0 < r < 63 and 0 < c < 63
                np.testing.assert_allclose(img[r, c], [0, 0, 0], atol=0.01, err_msg=f"pixel {(r, c)}")
            if _bitmap_block(bmp, r, c, 0.0).all():
                n_dark += 1
                assert img[r, c].max() <= 0.3, f"pixel {(r, c)} = {img[r, c]} should be mostly black"
            elif not _bitmap_block(bmp, r, c, 6.0).any():
                far = all(np.linalg.norm(centre - q) > 50 + 2 * s for q in ([60, 60], [100, 200], [300, 300]))
                if far:
                    n_free += 1
                    np.testing.assert_allclose(img[r, c], [1, 1, 1], atol=0.01, err_msg=f"pixel {(r, c)}")
    # interior walls are checked, not only the frame
    assert n_inner_black >= 30 and n_dark >= 300 and n_free >= 2000, (n_inner_black, n_dark, n_free)


def test_render_robot_moves(env, render):
    a, b = (300.0, 300.0), (480.0, 120.0)
    img_a = np.asarray(render(jnp.array(a)))
    img_b = np.asarray(render(jnp.array(b)))
    np.testing.assert_allclose(img_a[_pix(*a)], [0, 0, 1], atol=1e-3)
    np.testing.assert_allclose(img_b[_pix(*b)], [0, 0, 1], atol=1e-3)
    np.testing.assert_allclose(img_b[_pix(*a)], [1, 1, 1], atol=1e-3)
    np.testing.assert_allclose(img_a[_pix(*b)], [1, 1, 1], atol=1e-3)
    # outside the two robots' neighbourhoods the frames are identical
    diff = np.abs(img_a - img_b).max(-1) > 1e-6
    rows, cols = np.nonzero(diff)
    near = lambda p: (np.abs(rows - _pix(*p)[0]) <= 3) & (np.abs(cols - _pix(*p)[1]) <= 3)
    assert np.all(near(a) | near(b))
    # moving by one pixel to the right moves the blue centre by one column
    c = np.asarray(render(jnp.array([300.0 + 600 / 64, 300.0])))
    r0, c0 = _pix(*a)
    np.testing.assert_allclose(c[r0, c0 + 1], [0, 0, 1], atol=1e-3)


# --------------------------------------------------------------------------------------------
# Descriptors


def test_descriptors_in_unit_square(env, rollouts):
    for arr in (rollouts.descriptor, rollouts.points.reshape(-1, 2)):
        assert np.isfinite(arr).all()
        assert (arr >= 0.0).all() and (arr <= 1.0).all()
        # strictly inside the free space: at least (9 + radius) / 600 from the edges
        assert (arr >= (INNER_LO + RADIUS) / 600 - 1e-6).all() and (arr <= (INNER_HI - RADIUS) / 600 + 1e-6).all()
    assert env.descriptor_low == (0.0, 0.0) and env.descriptor_high == (1.0, 1.0)
    np.testing.assert_allclose(np.asarray(env.descriptor(_state(150.0, 450.0, 0.0))), [0.25, 0.75], atol=1e-7)
