"""Tests of envs/geometry.py against hand-computed geometry, brute-force numpy and the bitmap."""
from __future__ import annotations

import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from envs.geometry import rasterize, ray_distance, read_pbm, wall_offsets, walls_from_segments

PBM = Path(__file__).resolve().parents[2] / "shared" / "data" / "maze_hard.pbm"


@pytest.fixture(scope="module")
def bitmap():
    if not PBM.exists():
        pytest.skip(f"{PBM} is absent")
    return read_pbm(PBM)


# --------------------------------------------------------------------------------------------
# Independent numpy model of a rectangle "thick segment": centre, angle of the long axis, half
# length, half width. Everything below is float64 and written without envs.geometry.


def _rect(cx, cy, angle_deg, hl, hw):
    a = math.radians(angle_deg)
    ux, uy = math.cos(a), math.sin(a)
    seg = (cx - hl * ux, cy - hl * uy, cx + hl * ux, cy + hl * uy)
    return dict(c=np.array([cx, cy]), u=np.array([ux, uy]), n=np.array([-uy, ux]), hl=hl, hw=hw, seg=seg)


def _inside(rect, pts):
    r = pts - rect["c"]
    return (np.abs(r @ rect["u"]) <= rect["hl"]) & (np.abs(r @ rect["n"]) <= rect["hw"])


def _corners(rect):
    c, u, n, hl, hw = rect["c"], rect["u"], rect["n"], rect["hl"], rect["hw"]
    return [c - hl * u - hw * n, c + hl * u - hw * n, c + hl * u + hw * n, c - hl * u + hw * n]


def _boundary_samples(rect, per_edge=20001):
    k = _corners(rect)
    s = np.linspace(0.0, 1.0, per_edge)[:, None]
    return np.concatenate([k[i] + s * (k[(i + 1) % 4] - k[i]) for i in range(4)])


def _march(rects, p, d, max_range, step=1e-2):
    """First t in [0, max_range] where p + t d is inside any rectangle (brute force + bisection)."""
    p, d = np.asarray(p, float), np.asarray(d, float)
    ts = np.arange(0.0, max_range + step, step)
    pts = p + ts[:, None] * d
    hit = np.zeros(len(ts), bool)
    for r in rects:
        hit |= _inside(r, pts)
    if not hit.any():
        return max_range
    i = int(np.argmax(hit))
    if i == 0:
        return 0.0
    lo, hi = ts[i - 1], ts[i]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        q = p + mid * d
        if any(_inside(r, q[None])[0] for r in rects):
            hi = mid
        else:
            lo = mid
    return min(hi, max_range)


def _walls(*rects):
    return walls_from_segments([r["seg"] for r in rects], [r["hw"] for r in rects])


def _ray(walls, x, y, angle, max_range):
    x, y, a = (jnp.asarray(np.asarray(v, np.float32)) for v in (x, y, angle))
    return np.asarray(ray_distance(walls, x, y, jnp.cos(a), jnp.sin(a), max_range))


# --------------------------------------------------------------------------------------------
# read_pbm


def test_read_pbm_maze_shape_and_border(bitmap):
    assert bitmap.shape == (200, 200)
    assert bitmap.dtype == np.bool_
    border = np.ones((200, 200), bool)
    border[3:-3, 3:-3] = False
    assert bitmap[border].all(), "the 3-px frame of maze_hard.pbm must be all wall"
    # the frame is exactly 3 px: the 4th column/row from the left/top/right is not all wall
    assert not bitmap[3:-3, 3].all() and not bitmap[3, 3:-3].all() and not bitmap[3:-3, -4].all()
    assert 0.05 < bitmap.mean() < 0.3  # mostly free space


def test_read_pbm_small_files(tmp_path):
    """P4 with a width that is not a multiple of 8 and a comment, and P1, against a known pattern."""
    pattern = np.array(
        [[1, 0, 0, 0, 0, 0, 0, 0, 0, 1],
         [0, 1, 1, 0, 0, 0, 0, 0, 1, 0],
         [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]], bool)
    rows = np.packbits(pattern, axis=1)  # pads each row to 2 bytes
    p4 = tmp_path / "a.pbm"
    p4.write_bytes(b"P4\n# a comment\n10 3\n" + rows.tobytes())
    got = read_pbm(p4)
    assert got.dtype == np.bool_ and got.shape == (3, 10)
    np.testing.assert_array_equal(got, pattern)

    p1 = tmp_path / "b.pbm"
    body = "\n".join(" ".join(str(int(v)) for v in row) for row in pattern)
    p1.write_text(f"P1\n# c\n10 3\n{body}\n")
    np.testing.assert_array_equal(read_pbm(p1), pattern)

    bad = tmp_path / "c.pbm"
    bad.write_bytes(b"P5\n2 2\n255\n\0\0\0\0")
    with pytest.raises(ValueError):
        read_pbm(bad)


# --------------------------------------------------------------------------------------------
# The fitted maze against the bitmap


def _iou(a, b):
    return float((a & b).sum() / (a | b).sum())


def test_maze_walls_match_bitmap(bitmap):
    from envs.hardmaze import MAZE_WALLS, maze_walls

    raster = rasterize(maze_walls(), 200, 600.0) > 0.5
    iou = _iou(raster, bitmap)
    assert iou >= 0.9, f"IoU(maze_walls, bitmap) = {iou:.4f} < 0.9"

    # Interior walls alone, compared on the interior (the 3-px frame removed from both).
    interior = np.zeros((200, 200), bool)
    interior[3:-3, 3:-3] = True
    inner = rasterize(walls_from_segments(MAZE_WALLS[:, :4], MAZE_WALLS[:, 4]), 200, 600.0) > 0.5
    iou_inner = _iou(inner & interior, bitmap & interior)
    assert iou_inner >= 0.85, f"IoU(interior walls, bitmap interior) = {iou_inner:.4f} < 0.85"
    print(f"IoU full = {iou:.4f}, interior = {iou_inner:.4f}")


def test_rasterize_hand_rectangle():
    """An axis-aligned rectangle x in [30, 60], y in [90, 120] on a 10x10 grid of 10-unit pixels:
    rows are y, columns x; pixel centres at 5, 15, ..."""
    w = walls_from_segments([(30.0, 105.0, 60.0, 105.0)], 15.0)
    img = rasterize(w, 10, 100.0)
    assert img.shape == (10, 10)
    # y in [90, 120] is beyond the 100-unit world except row 9 (centre 95)
    expected = np.zeros((10, 10))
    expected[9, 3:6] = 1.0
    np.testing.assert_array_equal(img, expected)
    # supersampling gives fractional coverage: x in [32, 58] covers 0.8, 1, 0.8 of columns 3..5
    w2 = walls_from_segments([(32.0, 50.0, 58.0, 50.0)], 50.0)
    img2 = rasterize(w2, 10, 100.0, supersample=10)
    np.testing.assert_allclose(img2[:, 3:6], np.tile([0.8, 1.0, 0.8], (10, 1)), atol=1e-12)
    assert img2[:, :3].sum() == 0 and img2[:, 6:].sum() == 0


# --------------------------------------------------------------------------------------------
# ray_distance

AXIS = _rect(5.0, 0.0, 0.0, 5.0, 2.0)  # x in [0, 10], y in [-2, 2]
ROT = _rect(50.0, 40.0, 30.0, 12.0, 3.0)  # rotated 30 degrees


def test_ray_axis_aligned_hand_values():
    w = _walls(AXIS)
    cases = [
        # (x, y, angle_deg, max_range, expected)
        (-5.0, 0.0, 0.0, 100.0, 5.0),  # from the left onto the x=0 face
        (-5.0, 1.5, 0.0, 100.0, 5.0),  # parallel to the y=+-2 faces, inside the slab: hits x=0
        (15.0, -1.0, 180.0, 100.0, 5.0),  # from the right onto x=10
        (5.0, 10.0, -90.0, 100.0, 8.0),  # from below (y-down picture) onto y=2
        (3.0, -7.0, 90.0, 100.0, 5.0),  # onto y=-2
        (-3.0, -5.0, 45.0, 100.0, 3.0 * math.sqrt(2)),  # diagonal to the corner region: hits (0,-2)
        (-2.0, 5.0, -45.0, 100.0, 3.0 * math.sqrt(2)),  # hits the y=2 face at (1, 2)
        (5.0, 0.0, 0.0, 100.0, 0.0),  # starts inside: reads 0
        (0.0, 0.0, 123.0, 100.0, 0.0),  # starts on the boundary: reads 0
        (-5.0, 3.0, 0.0, 100.0, 100.0),  # parallel to a face, outside the slab: miss
        (12.0, 3.0, 180.0, 100.0, 100.0),  # parallel above the face, pointing back: miss
        (-5.0, 0.0, 180.0, 100.0, 100.0),  # pointing away: miss
        (-50.0, 0.0, 0.0, 20.0, 20.0),  # a hit beyond max_range reads max_range
        (-5.0, 0.0, 0.0, 3.0, 3.0),
    ]
    x, y, a, m, e = (np.array(v, float) for v in zip(*cases))
    for mr in np.unique(m):
        sel = m == mr
        got = _ray(w, x[sel], y[sel], np.radians(a[sel]), float(mr))
        np.testing.assert_allclose(got, e[sel], atol=1e-4, err_msg=f"max_range={mr}: {np.array(cases, dtype=object)[sel]}")


def test_ray_rotated_rectangle_hand_values():
    """Rays perpendicular to the faces of the 30-degree rectangle: the distance is the gap."""
    r = ROT
    w = _walls(r)
    c, u, n = r["c"], r["u"], r["n"]
    pts, angs, exp = [], [], []
    for off, dirv, gap in [
        (+(r["hw"] + 5.0) * n, -n, 5.0),  # onto the +n face
        (-(r["hw"] + 7.5) * n + 4.0 * u, n, 7.5),  # onto the -n face, off centre
        (+(r["hl"] + 6.0) * u + 1.0 * n, -u, 6.0),  # onto the +u end
        (-(r["hl"] + 2.5) * u - 2.0 * n, u, 2.5),  # onto the -u end
    ]:
        p = c + off
        pts.append(p)
        angs.append(math.atan2(dirv[1], dirv[0]))
        exp.append(gap)
    pts = np.array(pts)
    got = _ray(w, pts[:, 0], pts[:, 1], np.array(angs), 100.0)
    np.testing.assert_allclose(got, exp, atol=1e-4)
    # parallel to the long faces, just outside: miss; just inside: hits the end face
    p_out = c - (r["hl"] + 5.0) * u + (r["hw"] + 0.5) * n
    p_in = c - (r["hl"] + 5.0) * u + (r["hw"] - 0.5) * n
    a = math.atan2(u[1], u[0])
    got = _ray(w, [p_out[0], p_in[0]], [p_out[1], p_in[1]], [a, a], 100.0)
    np.testing.assert_allclose(got, [100.0, 5.0], atol=1e-4)


def test_ray_brute_force_random():
    """Random rays against two rectangles (axis-aligned + rotated), first hit vs ray marching."""
    rng = np.random.default_rng(0)
    rects = [AXIS, ROT, _rect(20.0, 60.0, -60.0, 15.0, 1.5)]
    w = _walls(*rects)
    n = 60
    pts = rng.uniform([-20.0, -30.0], [80.0, 90.0], size=(n, 2))
    angs = rng.uniform(-math.pi, math.pi, size=n)
    # aim half of the rays at a random point of a random rectangle so that many of them hit
    for i in range(0, n, 2):
        r = rects[i % 3]
        target = r["c"] + rng.uniform(-1, 1) * r["hl"] * r["u"] + rng.uniform(-1, 1) * r["hw"] * r["n"]
        angs[i] = math.atan2(target[1] - pts[i, 1], target[0] - pts[i, 0])
    max_range = 60.0
    got = _ray(w, pts[:, 0], pts[:, 1], angs, max_range)
    exp = np.array([_march(rects, p, (math.cos(a), math.sin(a)), max_range) for p, a in zip(pts, angs)])
    assert (exp < max_range).sum() >= 10 and (exp == max_range).sum() >= 5, "test rays should both hit and miss"
    np.testing.assert_allclose(got, exp, atol=2e-3)


# --------------------------------------------------------------------------------------------
# wall_offsets


def _offsets(walls, pts):
    x = jnp.asarray(pts[:, 0].astype(np.float32))
    y = jnp.asarray(pts[:, 1].astype(np.float32))
    dxs, dys, ds = wall_offsets(walls, x, y)
    return (np.stack([np.asarray(v) for v in dxs]), np.stack([np.asarray(v) for v in dys]),
            np.stack([np.asarray(v) for v in ds]))


def test_wall_offsets_axis_aligned_hand_values():
    w = _walls(AXIS)
    pts = np.array([[-3.0, 0.5], [5.0, 6.0], [13.0, -6.0], [4.0, 1.0], [-3.0, -6.0], [10.0, 2.0]])
    # closest points: (0, .5), (5, 2), (10, -2) corner, inside, (0, -2) corner, on the corner
    exp_dx = np.array([3.0, 0.0, -3.0, 0.0, 3.0, 0.0])
    exp_dy = np.array([0.0, -4.0, 4.0, 0.0, 4.0, 0.0])
    dx, dy, d = _offsets(w, pts)
    np.testing.assert_allclose(dx[0], exp_dx, atol=1e-5)
    np.testing.assert_allclose(dy[0], exp_dy, atol=1e-5)
    np.testing.assert_allclose(d[0], np.hypot(exp_dx, exp_dy), atol=1e-5)


def test_wall_offsets_brute_force_rotated():
    """Distance and offset to the closest point of two rectangles vs dense boundary sampling."""
    rng = np.random.default_rng(1)
    rects = [ROT, AXIS]
    w = _walls(*rects)
    pts = rng.uniform([-20.0, -20.0], [80.0, 70.0], size=(40, 2))
    pts = np.concatenate([pts, [ROT["c"] + 1.0 * ROT["u"], [5.0, 0.0]]])  # two points inside
    dx, dy, d = _offsets(w, pts)
    for k, r in enumerate(rects):
        samples = _boundary_samples(r)
        inside = _inside(r, pts)
        for i, p in enumerate(pts):
            if inside[i]:
                assert d[k, i] == 0.0 and dx[k, i] == 0.0 and dy[k, i] == 0.0, (k, p)
                continue
            dist = np.linalg.norm(samples - p, axis=1)
            j = int(np.argmin(dist))
            assert abs(d[k, i] - dist[j]) < 1e-3, (k, p, d[k, i], dist[j])
            # the offset points to the closest boundary point and has the length of the distance
            np.testing.assert_allclose([dx[k, i], dy[k, i]], samples[j] - p, atol=2e-3)
            np.testing.assert_allclose(math.hypot(dx[k, i], dy[k, i]), d[k, i], rtol=1e-5, atol=1e-5)
    assert (d[0] > 0).sum() > 30


# --------------------------------------------------------------------------------------------
# walls_from_segments


def test_walls_from_segments_fields():
    w = walls_from_segments([(0.0, 0.0, 6.0, 8.0), (1.0, 1.0, 1.0, -3.0)], [2.0, 0.5])
    np.testing.assert_allclose(w.center, [[3.0, 4.0], [1.0, -1.0]])
    np.testing.assert_allclose(w.axis, [[0.6, 0.8], [0.0, -1.0]])
    np.testing.assert_allclose(w.half_length, [5.0, 2.0])
    np.testing.assert_allclose(w.half_width, [2.0, 0.5])
    assert len(w) == 2 and len(w + w) == 4


def test_walls_from_segments_rejects_zero_length():
    with pytest.raises(ValueError):
        walls_from_segments([(3.0, 4.0, 3.0, 4.0)], 1.0)
    with pytest.raises(ValueError):
        walls_from_segments([(0.0, 0.0, 1.0, 0.0), (2.0, 2.0, 2.0, 2.0)], [1.0, 1.0])
