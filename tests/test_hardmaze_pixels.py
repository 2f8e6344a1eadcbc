"""Tests of libfastsim's pixel world (envs/fastsim.py: PixelWorld, pixel_contacts, pixel_lasers) and
of HardMaze's default settings, which use it.

References: hand-computed cases, a line-by-line numpy transliteration of libfastsim's
`Robot::_check_collision`, `Map::check_inter_pixel` and `Laser::update` (sferes2/libfastsim,
src/robot.cpp, src/map.cpp, src/laser.cpp; `Map::real_to_pixel` = (unsigned) roundf(v * w / real_w))
run on random bitmaps, and the authors' own rollouts of 1,000 random genomes
(../shared/data/original_outcomes/hardmaze.npz, skipped when absent)."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_file

from envs import evaluate, fastsim, make_env, sample_indices
from envs.geometry import rasterize, read_pbm
from envs.hardmaze import MazeState
from qdjax.stats import energy_distance

SCALE = np.float32(200) / np.float32(600)  # libfastsim's _fx = w / real_w, in float
R2 = math.sqrt(2.0)


def _pose(x, y, theta):
    f = lambda v: jnp.asarray(np.asarray(v, np.float32))  # noqa: E731
    return fastsim.Pose(f(x), f(y), f(theta))


# --------------------------------------------------------------------------------------------
# libfastsim, transliterated (float64 except where the C++ rounds to float)


def _real_to_pixel(v):
    p = float(np.float32(np.float32(v) * SCALE))
    return int(math.floor(p + 0.5))  # roundf, v >= 0


def _get_pixel(bmp, i, j):
    n = bmp.shape[0]
    return bool(bmp[j, i]) if (0 <= i < n and 0 <= j < n) else False


def _check_collision(bmp, x, y, theta, radius=10.0):
    rp = _real_to_pixel(radius)
    r = rp * rp
    px, py = _real_to_pixel(x), _real_to_pixel(y)
    bbx, bby = _real_to_pixel(x - radius - 4), _real_to_pixel(y - radius - 4)
    bbw, bbh = _real_to_pixel(x - radius - 4 + 2 * radius + 8), _real_to_pixel(y - radius - 4 + 2 * radius + 8)
    points = [(i, j) for i in range(bbx, bbw) for j in range(bby, bbh)
              if _get_pixel(bmp, i, j) and (i - px) ** 2 + (j - py) ** 2 <= r]
    left = right = False
    for i, j in points:
        a = math.atan2(j - py, i - px) - theta
        while a > math.pi:
            a -= 2 * math.pi
        while a < -math.pi:
            a += 2 * math.pi
        right |= 0 < a < math.pi / 2
        left |= -math.pi / 2 < a < 0
    return bool(points), left, right


def _try_pixel(bmp, x, y):
    n = bmp.shape[0]
    return not (0 <= x < n and 0 <= y < n and not bmp[y, x])


def _check_inter_pixel(bmp, y1, x1, y2, x2):
    """Map::check_inter_pixel with the C++ parameter names (its `y` is the first coordinate):
    returns (inter, y_res, x_res)."""
    y, x = y1, x1
    dx, dy = x2 - x1, y2 - y1
    inter = _try_pixel(bmp, y1, x1)
    ystep, dy = (-1, -dy) if dy < 0 else (1, dy)
    xstep, dx = (-1, -dx) if dx < 0 else (1, dx)
    ddy, ddx = 2 * dy, 2 * dx
    if ddx >= ddy:
        errorprev = error = dx
        for _ in range(dx):
            x += xstep
            error += ddy
            if error > ddx:
                y += ystep
                error -= ddx
                if error + errorprev < ddx:
                    inter = inter or _try_pixel(bmp, y - ystep, x)
                elif error + errorprev > ddx:
                    inter = inter or _try_pixel(bmp, y, x - xstep)
                else:
                    inter = inter or _try_pixel(bmp, y - ystep, x)
                    inter = inter or _try_pixel(bmp, y, x - xstep)
            inter = inter or _try_pixel(bmp, y, x)
            errorprev = error
            if inter:
                return True, y, x
    else:
        errorprev = error = dy
        for _ in range(dy):
            y += ystep
            error += ddx
            if error > ddy:
                x += xstep
                error -= ddy
                if error + errorprev < ddy:
                    inter = inter or _try_pixel(bmp, y, x - xstep)
                elif error + errorprev > ddy:
                    inter = inter or _try_pixel(bmp, y - ystep, x)
                else:
                    inter = inter or _try_pixel(bmp, y, x - xstep)
                    inter = inter or _try_pixel(bmp, y - ystep, x)
            inter = inter or _try_pixel(bmp, y, x)
            errorprev = error
            if inter:
                return True, y, x
    return False, 0, 0


def _laser(bmp, x, y, theta, angle_deg, rng=100.0):
    """Laser::update then the gym env's reading (miss -> range, else clip to [0, range]), or
    None when an end point lies within 1e-3 pixel of a rounding boundary (float32 cos may differ)."""
    a = math.radians(angle_deg) + theta
    ex, ey = math.cos(a) * rng + x, math.sin(a) * rng + y
    for v in (ex * SCALE, ey * SCALE):
        if abs((v % 1.0) - 0.5) < 1e-3:
            return None
    # Laser::update passes (xx1, yy1, xx2, yy2) to check_inter_pixel(y1, x1, y2, x2, y_res, x_res)
    ends = (_real_to_pixel(x), _real_to_pixel(y), _real_to_pixel(ex), _real_to_pixel(ey))
    inter, hx, hy = _check_inter_pixel(bmp, *ends)
    if not inter:
        return rng
    d = math.hypot(x - hx / SCALE, y - hy / SCALE)
    return min(max(d, 0.0), rng)


def _random_bitmap(seed, density=0.03):
    rng = np.random.default_rng(seed)
    bmp = rng.random((200, 200)) < density
    bmp[:3], bmp[-3:], bmp[:, :3], bmp[:, -3:] = True, True, True, True
    # a few thick bars so that lines also meet long walls
    bmp[60:66, 30:170] = True
    bmp[100:180, 120:124] = True
    return bmp


@pytest.fixture(scope="module")
def world():
    return fastsim.PixelWorld(_random_bitmap(0), 600.0, fastsim.Robot())


def _random_poses(n, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(30, 570, n), rng.uniform(30, 570, n), rng.uniform(-math.pi, math.pi, n)


def test_pixel_contacts_match_libfastsim(world):
    x, y, th = _random_poses(3000, 1)
    f = jax.jit(jax.vmap(lambda x, y, t: fastsim.pixel_contacts(world, fastsim.Pose(x, y, t))))
    got = np.stack([np.asarray(v) for v in f(*(jnp.asarray(v, jnp.float32) for v in (x, y, th)))], -1)
    poses = zip(x.astype(np.float32), y.astype(np.float32), th.astype(np.float32))
    exp = np.array([_check_collision(world.obstacle, *p) for p in poses])
    assert exp[:, 0].mean() > 0.3 and exp[:, 1].any() and exp[:, 2].any()  # the cases are varied
    np.testing.assert_array_equal(got, exp)


def test_pixel_lasers_match_libfastsim(world):
    x, y, th = _random_poses(3000, 2)
    x, y, th = (v.astype(np.float32) for v in (x, y, th))
    f = jax.jit(jax.vmap(lambda x, y, t: fastsim.pixel_lasers(fastsim.Robot(), world, fastsim.Pose(x, y, t))))
    got = np.asarray(f(jnp.asarray(x), jnp.asarray(y), jnp.asarray(th)))
    checked = hits = 0
    for k, angle in enumerate((45.0, 0.0, -45.0)):
        for i in range(len(x)):
            exp = _laser(world.obstacle, float(x[i]), float(y[i]), float(th[i]), angle)
            if exp is None:
                continue
            checked += 1
            hits += exp < 100.0
            assert got[i, k] == pytest.approx(exp, abs=2e-4), (i, angle, float(x[i]), float(y[i]), float(th[i]))
    assert checked > 8900 and 0.3 * checked < hits < checked


def test_bresenham_checks_on_hand_lines():
    """From (0, 0): a horizontal line tests its pixels one by one; a diagonal (a tie: y major)
    steps both axes every time with the error at the corner (e_i + e_{i-1} = 2n), so both side
    squares are tested as well."""
    off, st = fastsim.bresenham_checks(5, 0)
    assert [tuple(o) for o in off] == [(0, 0)] + [(i, 0) for i in range(1, 6)]
    assert list(st) == [1, 1, 2, 3, 4, 5]
    off, st = fastsim.bresenham_checks(3, -3)
    pixels = {(int(s), tuple(int(v) for v in o)) for o, s in zip(off, st)}
    exp = {(1, (0, 0))}
    for i in (1, 2, 3):
        exp |= {(i, (i, -i)), (i, (i - 1, -i)), (i, (i, -i + 1))}
    assert pixels == exp
    # a shallow line (n = 4, m = 1): the error runs 4, 6, 8 (not > 8), 10 -> 2, 4, so the minor
    # axis steps once, at step 3; then e_3 + e_2 = 2 + 8 > 8 adds the square (major 2, minor 1)
    off, st = fastsim.bresenham_checks(4, 1)
    assert [tuple(o) for o in off] == [(0, 0), (1, 0), (2, 0), (3, 1), (4, 1), (2, 1)]
    assert list(st) == [1, 1, 2, 3, 4, 3]
    # the same line steep (y major) and mirrored: the roles swap, signs follow
    off, st = fastsim.bresenham_checks(-1, -4)
    assert [tuple(o) for o in off] == [(0, 0), (0, -1), (0, -2), (-1, -3), (-1, -4), (-1, -2)]
    assert len(fastsim.bresenham_checks(0, 0)[1]) == 0


def _column_world(col=110, rows=(50, 151)):
    bmp = np.zeros((200, 200), bool)
    bmp[rows[0] : rows[1], col] = True
    return fastsim.PixelWorld(bmp, 600.0, fastsim.Robot())


def test_pixel_collision_by_hand():
    """A wall pixel column at x pixel 110 (world 328.5 to 331.5), the robot on row y = 300
    (pixel 100). The robot's pixel is round(x / 3); it collides when some wall pixel is within
    3 pixels: from x pixel 107, i.e. x >= 319.5, at 9 to 12 units from the wall's face,
    depending on where the centre falls in its pixel."""
    w = _column_world()
    contacts = lambda x, th=0.0: tuple(bool(v) for v in fastsim.pixel_contacts(w, _pose(x, 300.0, th)))  # noqa: E731
    assert contacts(319.4) == (False, False, False)
    # pixel 107: the only touching pixel is (110, 100), straight ahead: a = 0 lies in neither
    # bumper's open quadrant
    assert contacts(319.6) == (True, False, False)
    assert contacts(322.4) == (True, False, False)
    # heading 0.3: the same pixel is at a = -0.3 (counter-clockwise on screen, the left)
    assert contacts(319.6, 0.3) == (True, True, False)
    assert contacts(319.6, -0.3) == (True, False, True)
    # pixel 108: pixels (110, 98..102) touch, at a = atan2(-2..2, 2): both bumpers
    assert contacts(322.6) == (True, True, True)
    # behind the robot (heading pi): no bumper
    assert contacts(322.6, math.pi) == (True, False, False)
    # off the column's rows, free: x pixel 108, y pixel 155 is 4 rows below its end (150)
    assert not bool(fastsim.pixel_contacts(w, _pose(322.6, 465.0, 0.0))[0])


def test_pixel_lasers_by_hand():
    """From (300, 300) heading 0 towards the column at x pixel 110: the 0-degree line (pixels
    100 -> 133 along y = 100) stops at pixel 110, read as the pixel's centre 330: 30 away (the
    exact ray stops at the face 328.5: 28.5). The +-45-degree lines end at pixels (124, 124)
    and (124, 76), diagonals that meet the column at (110, 110) and (110, 90): 30 sqrt(2)."""
    w = _column_world()
    got = np.asarray(fastsim.pixel_lasers(fastsim.Robot(), w, _pose(300.0, 300.0, 0.0)))
    np.testing.assert_allclose(got, [30 * R2, 30.0, 30 * R2], atol=1e-3)
    # facing away, nothing within range
    got = np.asarray(fastsim.pixel_lasers(fastsim.Robot(), w, _pose(300.0, 300.0, math.pi)))
    np.testing.assert_array_equal(got, [100.0, 100.0, 100.0])
    # further away: the hit pixel is 103 units ahead, read as the range (clipped) ...
    got = np.asarray(fastsim.pixel_lasers(fastsim.Robot(), w, _pose(227.0, 300.0, 0.0)))
    assert got[1] == 100.0
    # ... and 130 away it is beyond the line's end pixel (round(327 / 3) = 109): a miss
    got = np.asarray(fastsim.pixel_lasers(fastsim.Robot(), w, _pose(200.0, 300.0, 0.0)))
    assert got[1] == 100.0


def test_pixel_world_validation():
    with pytest.raises(ValueError, match="must be square"):
        fastsim.PixelWorld(np.zeros((10, 20), bool), 600.0, fastsim.Robot())
    with pytest.raises(ValueError, match="31-bit"):
        fastsim.PixelWorld(np.zeros((200, 200), bool), 600.0, fastsim.Robot(radius=20.0))


# --------------------------------------------------------------------------------------------
# HardMaze defaults


def test_settings_and_validation():
    env = make_env("hardmaze")
    assert (env.collision, env.lasers, env.render_robot_radius) == ("pixel", "pixel", 6.0)
    for key, bad, msg in [("collision", "pixels", "HardMaze.collision='pixels': must be one of 'pixel', 'disk'"),
                          ("lasers", "bitmap", "HardMaze.lasers='bitmap': must be one of 'pixel', 'exact'"),
                          ("render_robot_radius", 0.0, "HardMaze.render_robot_radius=0.0: must be > 0")]:
        with pytest.raises(ValueError) as e:
            make_env("hardmaze", **{key: bad})
        assert str(e.value) == msg


def test_maze_raster_close_to_bitmap():
    """The pixel world is the rasterisation of the fitted walls at pixel centres; it differs from
    the original bitmap in 118 of 40,000 pixels (mostly where two walls meet)."""
    env = make_env("hardmaze")
    bmp = read_pbm(shared_file("maze_hard.pbm"))
    ours = env.pixels.obstacle
    np.testing.assert_array_equal(ours, rasterize(env.walls, 200, 600.0) >= 0.5)
    assert (ours ^ bmp).sum() <= 120 and (ours & bmp).sum() / (ours | bmp).sum() > 0.977


def test_default_step_uses_the_pixel_world():
    """Against the left border (pixels 0..2), heading pi - 0.3 (facing left, turned): from
    x = 16.6 (pixel round(5.53) = 6, the nearest wall pixel 4 away) a step of 1 reaches x ~ 15.6,
    pixel 5, with border pixel (2, 100) exactly 3 away: blocked, the heading kept; that pixel is
    at a = pi - (pi - 0.3) = 0.3, the right bumper only. The state's lasers are libfastsim's."""
    env = make_env("hardmaze")
    step = jax.jit(env.step)
    th = math.pi - 0.3
    s = MazeState(_pose(16.6, 300.0, th), jnp.zeros(3, jnp.float32), jnp.zeros(2, jnp.float32))
    s1 = step(s, jnp.array([1.0, 1.0]))
    np.testing.assert_array_equal([float(s1.pose.x), float(s1.pose.y)], np.float32([16.6, 300.0]))
    np.testing.assert_array_equal(np.asarray(s1.bumpers), [0.0, 1.0])
    assert float(s1.pose.theta) == pytest.approx(th, abs=1e-6)
    x0, th0 = float(np.float32(16.6)), float(np.float32(th))
    exp = [_laser(env.pixels.obstacle, x0, 300.0, th0, a) for a in (45.0, 0.0, -45.0)]
    np.testing.assert_allclose(np.asarray(s1.lasers), exp, atol=1e-4)
    assert exp[1] < 12.0  # the 0-degree line meets the border within a few pixels


@pytest.fixture(scope="module")
def reference():
    return dict(np.load(shared_file("original_outcomes/hardmaze.npz")))




def _occupancy(p, bins=50):
    c = np.clip((p * bins).astype(int), 0, bins - 1)
    grid = np.zeros((bins, bins))
    np.add.at(grid, (c[:, 0], c[:, 1]), 1.0)
    return grid / len(p)


@pytest.mark.parametrize(
    "settings, within, energy, tv, points",
    [
        # The code's pixel world (measured: 94.6 % within one cell, energy 1.5e-5, TV 0.089,
        # sample points <= 2e-5); the bitmap itself would give 96.4 %, 1.1e-5, 0.074.
        ({}, 0.92, 5e-5, 0.12, 5e-5),
        # The geometric setting (measured: 78.3 %, 1.8e-4, 0.196, <= 2.2e-4).
        (dict(collision="disk", lasers="exact"), 0.75, 3e-4, 0.23, 3e-4),
    ],
    ids=["pixel", "disk"],
)
def test_matches_original_rollouts(reference, settings, within, energy, tv, points):
    """The 1,000 genomes the authors' SimpleNavEnv (libfastsim) rolled out for 2000 steps: the
    final positions per genome (fraction within one 50x50 grid cell, Chebyshev), in distribution
    (energy distance; two independent samples of 1,000 from one distribution give ~3.4e-4, so
    this compares far tighter than a two-sample test) and per cell (total variation of the 50x50
    occupancy), and the ten sample points along the way. The tolerances sit between the two
    settings' measured values, so either drifting is caught."""
    env = make_env("hardmaze", **settings)
    steps = tuple(int(s) for s in reference["sample_steps"])
    assert steps == tuple(i + 1 for i in sample_indices(2000, 10))
    f = jax.jit(lambda g: evaluate(env, g, n_samples=10))
    out = f(jnp.asarray(reference["genomes"]))
    final, pts = np.asarray(out.descriptor), np.asarray(out.points)
    ref_final, ref_pts = reference["final"], reference["points"]
    frac = np.mean(np.max(np.abs(final - ref_final), axis=1) < 1 / 50)
    ed = energy_distance(final, ref_final)
    tv_dist = 0.5 * np.abs(_occupancy(final) - _occupancy(ref_final)).sum()
    ed_pts = max(energy_distance(pts[:, k], ref_pts[:, k]) for k in range(10))
    assert frac >= within and ed <= energy and tv_dist <= tv and ed_pts <= points, (frac, ed, tv_dist, ed_pts)
    np.testing.assert_array_equal(np.asarray(out.steps), reference["steps"])


def test_rollouts_keep_the_pixel_disk_free():
    """No sampled pose of a default rollout has an obstacle pixel within the robot's 3-pixel disk."""
    env = make_env("hardmaze", episode_length=300)
    g = np.random.default_rng(7).uniform(-5, 5, size=(16, env.controller.genome_size)).astype(np.float32)
    pts = np.asarray(jax.jit(lambda g: evaluate(env, g, n_samples=300))(jnp.asarray(g)).points).reshape(-1, 2) * 600.0
    px = np.floor(pts.astype(np.float32) * SCALE + 0.5).astype(int)
    assert (env.pixels.disk_mask[px[:, 1], px[:, 0]] == 0).all()
    # and robots do reach walls: some pose is within one pixel of touching
    near = [_check_collision(env.pixels.obstacle, x + dx, y, 0.0)[0] for x, y in pts[::7] for dx in (-3.0, 3.0)]
    assert any(near)


def test_render_robot_is_the_codes_small_disk():
    """Radius 6 (the code's 2-px disk at 3 units per px), drawn at the centre of render pixel
    (21, 48) (9.375 units per pixel): that pixel is fully blue, its four neighbours (centres
    9.375 away) covered 0.5 - (9.375 - 6) / 9.375 = 0.14, the diagonal ones not at all."""
    env = make_env("hardmaze")
    s = 600 / 64
    img = np.asarray(jax.jit(env.render)(jnp.array([48.5 * s, 21.5 * s])))
    np.testing.assert_allclose(img[21, 48], [0, 0, 1], atol=1e-5)
    for r, c in [(20, 48), (22, 48), (21, 47), (21, 49)]:
        np.testing.assert_allclose(img[r, c], [0.86, 0.86, 1.0], atol=1e-3)
    for r, c in [(20, 47), (22, 49)]:
        np.testing.assert_allclose(img[r, c], [1, 1, 1], atol=1e-6)
