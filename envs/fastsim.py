"""The fastsim two-wheeled robot: differential drive, collisions, lasers, bumpers and light sensors.

Shared by HardMaze and CollectBall, whose authors ran libfastsim (sferes2/libfastsim through
pyfastsim and their gym envs). This module owns the robot's physics and senses; the environments
own their maps, settings and rules. Where each rule comes from:

- Kinematics: libfastsim's `Posture::move` (wheel displacements d_l, d_r, rotation about the
  instantaneous centre), written without its branch on tiny turns so that it is exact and smooth
  in float32. Collision is tested on the new pose; walls are not sticky (the gym envs pass
  sticky_walls=False): on contact the position reverts and the new heading stays. Angles are in
  the world frame with y pointing down, so a positive angle turns clockwise on screen (to the
  robot's right).
- The code's pixel world (`PixelWorld`, `pixel_contacts`, `pixel_lasers`): libfastsim reads its
  map as a bitmap through `real_to_pixel(v) = roundf(v * pixels / world_size)`, so pixel i is
  centred on world i / scale. The robot collides when an obstacle pixel lies within
  round(radius * scale) pixels of its own pixel; the bumpers come from those pixels' angles
  (open quadrants); a laser is a Bresenham line (with its side squares) to the pixel of the
  range's end and reads the distance to the hit pixel. The environments rasterise their fitted
  walls for it (no bitmap ships), so it is libfastsim's rule on a map that differs from the
  original only where the fit does. Tables built once in numpy make each test a few gathers.
- The geometric variants (`contacts`, `lasers`): the exact disk and exact rays against `Walls`.
- Light sensors: `light_activated` is libfastsim's `LightSensor::update` read through
  `get_activated` (binary, strict aperture), as the CollectBall env reads it; `light_sensors` is
  the distance-valued variant. Line of sight is tested for both against `Walls` (libfastsim
  traces a pixel line from the target to the robot; its pixel tests make that line slightly
  thicker): a deviation at wall ends only.
"""
from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs.geometry import Walls, ray_distance, wall_offsets


@flax.struct.dataclass
class Pose:
    x: jax.Array
    y: jax.Array
    theta: jax.Array


@dataclasses.dataclass(frozen=True)
class Robot:
    radius: float = 10.0
    wheel_distance: float = 20.0
    max_displacement: float = 4.0
    laser_angles_deg: tuple[float, ...] = (45.0, 0.0, -45.0)
    laser_range: float = 100.0


def check_choices(env, choices: dict[str, tuple[str, ...]]) -> None:
    """A ValueError naming the field, its value and the choices, for the first named setting of
    `env` that is not among its choices."""
    for field, valid in choices.items():
        value = getattr(env, field)
        if value not in valid:
            names = ", ".join(repr(v) for v in valid)
            raise ValueError(f"{type(env).__name__}.{field}={value!r}: must be one of {names}")


def normalize_angle(a):
    """a wrapped into [-pi, pi): jnp.mod's floored remainder, written in lax operations (see `sinc`)."""
    trunc = jax.lax.rem(a + math.pi, 2 * math.pi)
    return jnp.where(trunc < 0, trunc + 2 * math.pi, trunc) - math.pi


def sinc(x):
    """sin(pi x) / (pi x), 1 at x = 0: jnp.sinc's formula (bitwise its value on jax 0.10) in lax
    operations. The fused kernels share this code, and jax.numpy's own functions change between
    releases: jax 0.11's jnp.sinc negates a constant, which Pallas' Triton lowering cannot do."""
    pi_x = x * math.pi
    zero = x == 0
    safe = jnp.where(zero, 1.0, pi_x)
    return jnp.where(zero, 1.0, jnp.sin(safe) / safe)


def drive(robot: Robot, pose: Pose, d_left, d_right) -> Pose:
    """Pose after the wheels move by d_left, d_right (clipped to +-max_displacement)."""
    m = robot.max_displacement
    dl = jnp.clip(d_left, -m, m)
    dr = jnp.clip(d_right, -m, m)
    w = robot.wheel_distance
    alpha = (dr - dl) / w
    # libfastsim: r = dl/alpha + w/2, local step ((cos a - 1) r, sin a r), rotated by theta - pi/2.
    # With sin^2 and sinc the same expression has no 0/0 at alpha = 0 (straight line).
    s_half = jnp.sin(0.5 * alpha)
    local_x = -s_half * dl * sinc(alpha / (2 * math.pi)) - w * s_half * s_half
    local_y = dl * sinc(alpha / math.pi) + 0.5 * w * jnp.sin(alpha)
    c, s = jnp.cos(pose.theta), jnp.sin(pose.theta)
    return Pose(
        x=pose.x + s * local_x + c * local_y,
        y=pose.y + s * local_y - c * local_x,
        theta=normalize_angle(pose.theta + alpha),
    )


def contacts(robot: Robot, walls: Walls, pose: Pose):
    """(collides, left bumper, right bumper) for the robot's disc at `pose`.

    Each wall closer than the radius touches an arc of the robot's rim centred on the direction
    of its closest point, of half-width acos(d / r) (exact for a straight face). A bumper fires
    when that arc overlaps its quadrant: left for relative angles in (-90, 0) degrees, right for
    (0, 90), as in libfastsim. The overlap test compares cosines, so no trigonometry is needed.
    """
    dx, dy, dist = wall_offsets(walls, pose.x, pose.y)
    c, s = jnp.cos(pose.theta), jnp.sin(pose.theta)
    touching = dist < robot.radius
    fwd = dx * c + dy * s
    side = dy * c - dx * s
    cos_half = jnp.clip(dist / robot.radius, 0.0, 1.0)
    sin_half = jnp.sqrt(1.0 - cos_half * cos_half)
    # Arc centred at angle a0 overlaps the quadrant centred at +-45 deg (half-width 45 deg) iff
    # cos(a0 -+ 45) > cos(half + 45) = (cos_half - sin_half) / sqrt(2).
    limit = (cos_half - sin_half) * jnp.maximum(dist, 1e-6)
    right = touching & (fwd + side > limit)
    left = touching & (fwd - side > limit)
    return jnp.any(touching, axis=0), jnp.any(left, axis=0), jnp.any(right, axis=0)


def move(robot: Robot, walls: Walls, pose: Pose, action, pixels: PixelWorld | None = None):
    """One control step: drive, then revert the position (keeping the heading) on collision.
    Collisions are tested against `walls` (the exact disk of `contacts`) or, given `pixels`, as
    libfastsim does on its bitmap (`pixel_contacts`).

    Returns the new pose and the (left, right) bumpers of the attempted pose as floats."""
    new = drive(robot, pose, action[0], action[1])
    if pixels is None:
        hit, left, right = contacts(robot, walls, new)
    else:
        hit, left, right = pixel_contacts(pixels, new)
    pose = Pose(x=jnp.where(hit, pose.x, new.x), y=jnp.where(hit, pose.y, new.y), theta=new.theta)
    return pose, jnp.stack([left, right]).astype(jnp.float32)


def lasers(robot: Robot, walls: Walls, pose: Pose):
    """Distances from the robot's centre along each laser (relative angles in degrees), capped
    at the range; a miss reads the range."""
    readings = []
    for angle in robot.laser_angles_deg:
        a = pose.theta + math.radians(angle)
        readings.append(ray_distance(walls, pose.x, pose.y, jnp.cos(a), jnp.sin(a), robot.laser_range))
    return jnp.stack(readings)


def light_sensors(walls: Walls, pose: Pose, target_x, target_y, target_on, angles_deg=(20.0, -20.0),
                  aperture_deg: float = 50.0):
    """fastsim's light sensors: for each sensor (axis at a relative angle in degrees, the order
    of `angles_deg`), the distance from the robot's centre to the nearest target that is on, lies
    within +-aperture/2 of the axis and is in line of sight (no wall crosses the segment from the
    centre to it), or +inf where no target qualifies. Targets (M,) are points; the aperture test
    compares the cosine of the bearing with cos(aperture / 2) (bounds included), so a target at
    the centre itself is seen by every sensor. There is no range limit."""
    x = jnp.broadcast_to(pose.x, jnp.shape(target_x))
    y = jnp.broadcast_to(pose.y, jnp.shape(target_x))
    dx, dy = target_x - x, target_y - y
    d = jnp.sqrt(dx * dx + dy * dy)
    inv = 1.0 / jnp.maximum(d, 1e-6)
    # ray_distance stops at its range: it reads exactly d when no wall is nearer than the target
    visible = target_on & (ray_distance(walls, x, y, dx * inv, dy * inv, d) >= d)
    cos_half = math.cos(math.radians(aperture_deg) / 2)
    readings = []
    for angle in angles_deg:
        a = pose.theta + math.radians(angle)
        inside = dx * jnp.cos(a) + dy * jnp.sin(a) >= d * cos_half
        readings.append(jnp.min(jnp.where(visible & inside, d, jnp.inf)))
    return jnp.stack(readings)


def light_activated(walls: Walls, pose: Pose, target_x, target_y, target_on, angles_deg=(20.0, -20.0),
                    aperture_deg: float = 50.0):
    """libfastsim's `LightSensor::update` read through `get_activated`: for each sensor (axis at
    a relative angle in degrees, the order of `angles_deg`) 1.0 if some target (M,) that is on
    lies strictly inside the aperture, normalize(atan2(dy, dx) - theta) in
    (lo, hi) = (normalize(axis - aperture / 2), normalize(axis + aperture / 2)), and in line of
    sight (no wall crosses the segment from the robot's centre to it), else 0.0. There is no
    range limit. A target at the centre itself has bearing atan2(0, 0) = 0; an aperture whose
    bounds wrap (lo >= hi) sees nothing, as in libfastsim. The bearing test compares the cosine
    of the angle to the interval's middle with cos((hi - lo) / 2), which needs no atan2."""
    x = jnp.broadcast_to(pose.x, jnp.shape(target_x))
    y = jnp.broadcast_to(pose.y, jnp.shape(target_x))
    dx, dy = target_x - x, target_y - y
    d = jnp.sqrt(dx * dx + dy * dy)
    inv = 1.0 / jnp.maximum(d, 1e-6)
    visible = target_on & (ray_distance(walls, x, y, dx * inv, dy * inv, d) >= d)
    centre = d == 0
    ux, uy, d = jnp.where(centre, 1.0, dx), jnp.where(centre, 0.0, dy), jnp.where(centre, 1.0, d)
    readings = []
    for angle in angles_deg:
        lo = math.remainder(math.radians(angle - aperture_deg / 2), 2 * math.pi)
        hi = math.remainder(math.radians(angle + aperture_deg / 2), 2 * math.pi)
        if lo >= hi:
            readings.append(jnp.zeros((), bool))
            continue
        a = pose.theta + (lo + hi) / 2
        inside = ux * jnp.cos(a) + uy * jnp.sin(a) > d * math.cos((hi - lo) / 2)
        readings.append(jnp.any(visible & inside))
    return jnp.stack(readings).astype(jnp.float32)


# --------------------------------------------------------------------------------------------
# libfastsim's pixel world: collisions and lasers read an obstacle bitmap through
# `Map::real_to_pixel(v) = (unsigned) roundf(v * pixels / world_size)`.

_NO_HIT = 127  # the step of an unused entry of a laser's check list (steps are int8: cheaper)


def bresenham_checks(dx: int, dy: int):
    """The pixels libfastsim's `Map::check_inter_pixel` tests on its way from (0, 0) to
    (dx, dy), in numpy: (offsets (E, 2) as (x, y), step (E,)), the step at which each test is
    made; the line is reported hit at the smallest step whose pixel is an obstacle, and the hit
    pixel is the line's pixel at that step (the first n offsets after the start, one per step).

    Bresenham along the major axis (y on ties) of length n, minor length m: after i steps the
    minor axis moved k_i = floor((n + 2 i m - 1) / 2n) times and the error is
    e_i = n + 2 i m - 2 n k_i. Step i tests the line pixel; when the minor axis moved at step i it
    also tests (major_i, minor_{i-1}) if e_i + e_{i-1} <= 2n and (major_{i-1}, minor_i) if >= 2n.
    The start pixel is tested too and, if an obstacle, reported at step 1. A zero-length line
    tests nothing."""
    y_major = abs(dy) >= abs(dx)
    n, m = (abs(dy), abs(dx)) if y_major else (abs(dx), abs(dy))
    if n == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.int32)
    s_major = -1 if (dy if y_major else dx) < 0 else 1
    s_minor = -1 if (dx if y_major else dy) < 0 else 1
    i = np.arange(n + 1)
    k = (n + 2 * i * m - 1) // (2 * n)  # k_0 = 0
    e = n + 2 * i * m - 2 * n * k
    major, minor = s_major * i, s_minor * k
    stepped = k[1:] > k[:-1]
    total = e[1:] + e[:-1]
    cand = [(major[1:], minor[1:], np.ones(n, bool)),
            (major[1:], minor[:-1], stepped & (total <= 2 * n)),
            (major[:-1], minor[1:], stepped & (total >= 2 * n))]
    offsets, steps = [np.zeros((1, 2), np.int64)], [np.ones(1, np.int64)]
    for mj, mn, use in cand:
        xy = np.stack([mn, mj], -1) if y_major else np.stack([mj, mn], -1)
        offsets.append(xy[use])
        steps.append(i[1:][use])
    return np.concatenate(offsets).astype(np.int32), np.concatenate(steps).astype(np.int32)


@dataclasses.dataclass(frozen=True, eq=False)
class PixelWorld:
    """A square obstacle bitmap (row = y pixel, True = obstacle) as libfastsim reads it, with the
    tables that make its collision test and lasers a few gathers per step.

    World point v maps to pixel round(v * scale), scale = pixels / world_size in float32, so
    pixel i is centred on world i / scale. `disk_mask` packs, for every pixel p, which of the
    robot's disk offsets (di^2 + dj^2 <= rp^2, rp = round(radius * scale)) are obstacles at
    p + (di, dj), one bit per offset. Each laser line from pixel p to p + (dx, dy) tests a
    fixed list of offsets (`bresenham_checks`); the lists of every (dx, dy) a laser of the
    robot's range can produce (|(dx, dy)| within sqrt(2) of range * scale) are tabled as flat
    offsets into the bitmap padded with obstacles (off the map is an obstacle for a line)."""

    obstacle: np.ndarray
    world_size: float
    robot: Robot

    def __post_init__(self):
        obstacle = np.asarray(self.obstacle, bool)
        if obstacle.ndim != 2 or obstacle.shape[0] != obstacle.shape[1]:
            raise ValueError(f"obstacle bitmap of shape {obstacle.shape}: must be square")
        size = obstacle.shape[0]
        scale = np.float32(size) / np.float32(self.world_size)
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("obstacle", obstacle)
        set_("size", size)
        set_("scale", float(scale))
        # collisions
        rp = int(np.floor(np.float32(self.robot.radius) * scale + np.float32(0.5)))
        offsets = np.array([(di, dj) for di in range(-rp, rp + 1) for dj in range(-rp, rp + 1)
                            if di * di + dj * dj <= rp * rp], np.int32).reshape(-1, 2)
        if len(offsets) > 31:
            raise ValueError(f"robot radius {self.robot.radius}: {len(offsets)} pixel offsets do not fit a 31-bit mask")
        mask = np.zeros((size, size), np.int64)
        padded = np.pad(obstacle, rp)  # off the map reads free: libfastsim's get_pixel falls on its last pixel, free
        for k, (di, dj) in enumerate(offsets):
            mask |= padded[rp + dj : rp + dj + size, rp + di : rp + di + size].astype(np.int64) << k
        set_("pixel_radius", rp)
        set_("disk_offsets", offsets)
        set_("disk_mask", mask.astype(np.int32))
        # lasers
        reach = float(np.float32(self.robot.laser_range) * scale)
        r = int(math.floor(reach + 0.5)) + 1
        pad = r + 1
        width = size + 2 * pad
        if r >= _NO_HIT:
            raise ValueError(f"laser range {self.robot.laser_range}: {r} pixels, more than {_NO_HIT - 1}")
        ends = [(0, 0)] + [(dx, dy) for dy in range(-r, r + 1) for dx in range(-r, r + 1)
                           if abs(math.hypot(dx, dy) - reach) <= math.sqrt(2.0) + 1e-3]
        index = np.zeros((2 * r + 1, 2 * r + 1), np.int32)  # row 0 (tests nothing): where no laser ends
        rows = []
        for j, (dx, dy) in enumerate(ends):
            if j:
                index[dy + r, dx + r] = j
            rows.append(bresenham_checks(dx, dy))
        n_checks = max(len(st) for _, st in rows)
        flat = np.zeros((len(rows), n_checks), np.int32)
        steps = np.full((len(rows), n_checks), _NO_HIT, np.int8)
        line = np.zeros((len(rows), r + 1, 2), np.int8)  # the line pixel after each step
        for j, (off, st) in enumerate(rows):
            flat[j, : len(st)] = off[:, 1] * width + off[:, 0]
            steps[j, : len(st)] = st
            main = off[1 : 1 + int(st.max(initial=0))]  # the line pixels come first, one per step
            line[j, 1 : 1 + len(main)] = main
        set_("laser_reach", r)
        set_("laser_pad", pad)
        set_("laser_index", index)
        set_("laser_offsets", flat)
        set_("laser_steps", steps)
        set_("laser_line", line)
        set_("padded_obstacle", np.pad(obstacle, pad, constant_values=True).reshape(-1))


def to_pixel(world: PixelWorld, v):
    """libfastsim's real_to_pixel, roundf(v * scale), for v >= 0 (int32)."""
    return jnp.floor(jnp.asarray(v, jnp.float32) * jnp.float32(world.scale) + 0.5).astype(jnp.int32)


def pixel_contacts(world: PixelWorld, pose: Pose):
    """(collides, left bumper, right bumper) as libfastsim's `Robot::_check_collision`: the robot
    collides when an obstacle pixel (i, j) lies within pixel_radius of its pixel (x, y)
    ((i - x)^2 + (j - y)^2 <= rp^2); each such pixel at relative angle
    a = atan2(j - y, i - x) - theta fires the right bumper for a in (0, 90) degrees, the left one
    for (-90, 0) (a pixel at the centre itself counts as angle 0 - theta)."""
    n = world.size
    px, py = to_pixel(world, pose.x), to_pixel(world, pose.y)
    inside = (px >= 0) & (px < n) & (py >= 0) & (py < n)
    mask = jnp.asarray(world.disk_mask.reshape(-1))[jnp.clip(py, 0, n - 1) * n + jnp.clip(px, 0, n - 1)]
    mask = jnp.where(inside, mask, 0)
    bits = ((mask >> jnp.arange(len(world.disk_offsets), dtype=jnp.int32)) & 1).astype(bool)
    di = world.disk_offsets[:, 0].astype(np.float32)
    dj = world.disk_offsets[:, 1].astype(np.float32)
    di = np.where((di == 0) & (dj == 0), 1.0, di).astype(np.float32)  # atan2(0, 0) = 0: direction (1, 0)
    c, s = jnp.cos(pose.theta), jnp.sin(pose.theta)
    sin_a = dj * c - di * s  # |d| sin(a), |d| cos(a) for a = atan2(dj, di) - theta
    cos_a = di * c + dj * s
    right = bits & (sin_a > 0) & (cos_a > 0)
    left = bits & (sin_a < 0) & (cos_a > 0)
    return mask != 0, jnp.any(left), jnp.any(right)


def pixel_lasers(robot: Robot, world: PixelWorld, pose: Pose):
    """libfastsim's `Laser::update` with the gym env's reading: the pixel line
    (`bresenham_checks`) from the robot's pixel to the pixel of the point at the laser's range;
    a hit reads the distance from the robot's centre to the hit pixel's world position
    (pixel / scale) clipped to [0, range], a miss the range. `world` must be built for `robot`."""
    r, pad, width = world.laser_reach, world.laser_pad, world.size + 2 * world.laser_pad
    rng = jnp.float32(robot.laser_range)
    a = pose.theta + jnp.asarray(np.radians(np.asarray(robot.laser_angles_deg, np.float64)), jnp.float32)
    x1, y1 = to_pixel(world, pose.x), to_pixel(world, pose.y)
    dx = to_pixel(world, jnp.cos(a) * rng + pose.x) - x1
    dy = to_pixel(world, jnp.sin(a) * rng + pose.y) - y1
    valid = (jnp.abs(dx) <= r) & (jnp.abs(dy) <= r)
    row = jnp.where(valid, jnp.asarray(world.laser_index)[jnp.clip(dy + r, 0, 2 * r), jnp.clip(dx + r, 0, 2 * r)], 0)
    flat = (y1 + pad) * width + (x1 + pad) + jnp.asarray(world.laser_offsets)[row]  # (L, E); in range on the map
    blocked = jnp.asarray(world.padded_obstacle)[flat]
    step = jnp.min(jnp.where(blocked, jnp.asarray(world.laser_steps)[row], jnp.int8(_NO_HIT)), axis=-1)
    hit = step < _NO_HIT
    pixel = jnp.asarray(world.laser_line)[row, jnp.where(hit, step, 0).astype(jnp.int32)].astype(jnp.int32)
    ex = pose.x - (x1 + pixel[:, 0]).astype(jnp.float32) / jnp.float32(world.scale)
    ey = pose.y - (y1 + pixel[:, 1]).astype(jnp.float32) / jnp.float32(world.scale)
    return jnp.where(hit, jnp.clip(jnp.sqrt(ex * ex + ey * ey), 0.0, rng), rng)
