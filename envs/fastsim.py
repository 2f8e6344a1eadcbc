"""The fastsim two-wheeled robot: differential drive, lasers, bumpers and light sensors
against `Walls`.

Shared by HardMaze and CollectBall. Kinematics follow libfastsim's `Posture::move` (wheel
displacements d_l, d_r, rotation about the instantaneous centre), written without its branch on
tiny turns so it is exact and smooth in float32. Collision is tested on the new pose; walls are
not sticky: on contact the position reverts and the new heading stays. Angles are in the world
frame with y pointing down, so a positive angle turns clockwise on screen (to the robot's right).
"""
from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp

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


def normalize_angle(a):
    return jnp.mod(a + math.pi, 2 * math.pi) - math.pi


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
    local_x = -s_half * dl * jnp.sinc(alpha / (2 * math.pi)) - w * s_half * s_half
    local_y = dl * jnp.sinc(alpha / math.pi) + 0.5 * w * jnp.sin(alpha)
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


def move(robot: Robot, walls: Walls, pose: Pose, action):
    """One control step: drive, then revert the position (keeping the heading) on collision.

    Returns the new pose and the (left, right) bumpers of the attempted pose as floats."""
    new = drive(robot, pose, action[0], action[1])
    hit, left, right = contacts(robot, walls, new)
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
