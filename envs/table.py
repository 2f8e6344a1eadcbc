"""The Box2D-style table shared by Curling and Billiard: one ball, four walls, a two-link arm.

A top-down table [-h, h]^2 (y up) with walls whose inner faces are at +-(h - wall thickness / 2),
a ball (a rigid disc with linear and angular velocity) and a kinematic two-link arm based at the
middle of the bottom wall, under velocity control with joint limits; the arm is far heavier
than the ball (motor torque 100 against a ball of a few hundred grams), so contacts never slow
it. One step of dt = 1/60 follows Box2D's order and rules: velocities are damped
(v <- v / (1 + dt c)), positions integrated, then every contact is solved with sequential
impulses: restitution on the normal speed (none below Box2D's 1 m/s threshold), Coulomb friction
on the tangential speed at the contact point (which also spins the ball), and the ball is
projected out of the shape so that it never overlaps a wall or a link. The arm is stopped for a
step whenever its move would push a link into a wall or wedge the ball against one, as the
contacts of Box2D's rigid walls would stop it.
Restitution and friction are the Box2D mixtures: max and geometric mean of the two materials.
"""
from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs import render2d

VELOCITY_THRESHOLD = 1.0  # Box2D's b2_velocityThreshold: slower impacts are inelastic
POLYGON_RADIUS = 0.01  # Box2D's b2_polygonRadius: the skin of every polygon

#: (restitution, friction) of the walls' material.
WALL_MATERIALS = {"default_fixture": (0.0, 0.2), "wall_constants": (0.95, 0.9)}
#: Start of link 1's box along the link, from the elbow.
LINK_GEOMETRIES = {"box2d": -0.1, "segment": 0.0}
SKINS = {"box2d": POLYGON_RADIUS, "none": 0.0}


@dataclasses.dataclass(frozen=True)
class TableParams:
    half_size: float = 1.5
    wall_thickness: float = 0.1
    #: "default_fixture": the authors' walls are built with pybox2d's default fixture (friction
    #: 0.2, restitution 0; their WALL_* constants are never used). "wall_constants": the
    #: WALL_ELASTICITY 0.95 / WALL_FRICTION 0.9 that the code defines (qdjax before AUDIT #16).
    wall_material: str = "default_fixture"
    ball_radius: float = 0.15
    ball_density: float = 1.0
    ball_restitution: float = 0.9
    ball_friction: float = 0.9
    linear_damping: float = 1.1
    angular_damping: float = 2.0
    ball_start: tuple[float, float] = (-0.5, 0.2)
    link_lengths: tuple[float, float] = (1.0, 1.0)
    link_width: float = 0.1
    #: "box2d": link 1's box starts 0.1 behind the elbow (centred at elbow + 0.4, spanning
    #: -0.1 ... +0.9; reach 1.9), as the authors build it. "segment": both links run joint to
    #: joint + length (reach 2.0; qdjax before AUDIT #17).
    link_geometry: str = "box2d"
    #: "box2d": every polygon (walls, links) carries Box2D's b2_polygonRadius = 0.01 skin, so a
    #: ball touches a wall with its centre 0.16 from the wall's face. "none": bare shapes.
    skin: str = "box2d"
    link_restitution: float = 0.0
    link_friction: float = 0.9
    link_densities: tuple[float, float] = (5.0, 1.0)
    #: Joint limits (None: free), and the joint motors' maximum torques (the dynamic arm's).
    joint_limits: tuple[float | None, float | None] = (0.4 * math.pi, 0.9 * math.pi)
    motor_torques: tuple[float, float] = (100.0, 100.0)
    max_joint_speed: float = 1.0
    dt: float = 1.0 / 60.0
    solver_iterations: int = 3

    def __post_init__(self):
        for name, choices in (("wall_material", WALL_MATERIALS), ("link_geometry", LINK_GEOMETRIES), ("skin", SKINS)):
            value = getattr(self, name)
            if value not in choices:
                raise ValueError(f"TableParams.{name}={value!r}: valid choices are {', '.join(map(repr, choices))}")

    @property
    def wall_restitution(self) -> float:
        return WALL_MATERIALS[self.wall_material][0]

    @property
    def wall_friction(self) -> float:
        return WALL_MATERIALS[self.wall_material][1]

    @property
    def skin_radius(self) -> float:
        return SKINS[self.skin]

    @property
    def link1_start(self) -> float:
        """Where link 1's box starts, along the link from the elbow."""
        return LINK_GEOMETRIES[self.link_geometry]

    @property
    def inner(self) -> float:
        """Coordinate of the walls' inner faces."""
        return self.half_size - self.wall_thickness / 2

    @property
    def base(self) -> tuple[float, float]:
        return (0.0, -self.half_size)

    @property
    def ball_mass(self) -> float:
        return self.ball_density * math.pi * self.ball_radius**2


@flax.struct.dataclass
class TableState:
    ball: jax.Array  # (2,) position
    velocity: jax.Array  # (2,)
    spin: jax.Array  # () angular velocity
    joints: jax.Array  # (2,) joint angles, 0 = pointing up, positive = counter-clockwise
    joint_speeds: jax.Array  # (2,)


def table_reset(p: TableParams) -> TableState:
    return TableState(
        ball=jnp.asarray(p.ball_start, jnp.float32),
        velocity=jnp.zeros(2, jnp.float32),
        spin=jnp.float32(0.0),
        joints=jnp.zeros(2, jnp.float32),
        joint_speeds=jnp.zeros(2, jnp.float32),
    )


def _direction(angle):
    """Unit vector of a link at absolute angle `angle` (0 = up, counter-clockwise)."""
    return jnp.stack([-jnp.sin(angle), jnp.cos(angle)])


def link_boxes(p: TableParams, joints):
    """Each link's box as its joint (the point it turns about), and the two ends of its axis:
    three (2, 2) arrays (link 0, link 1) stacked to (2, 2)."""
    base = jnp.asarray(p.base, jnp.float32)
    u0, u1 = _direction(joints[0]), _direction(joints[0] + joints[1])
    elbow = base + p.link_lengths[0] * u0
    s1 = p.link1_start
    joint = jnp.stack([base, elbow])
    start = jnp.stack([base, elbow + s1 * u1])
    end = jnp.stack([elbow, elbow + (s1 + p.link_lengths[1]) * u1])
    return joint, start, end


def arm_points(p: TableParams, joints):
    """Base, elbow and tip (3, 2) of the arm for joint angles (2,); the tip is the far end of
    link 1's box."""
    joint, _, end = link_boxes(p, joints)
    return jnp.stack([joint[0], joint[1], end[1]])


def arm_in_walls(p: TableParams, joints):
    """Whether a link's box (with its skin) crosses a wall's face (with its skin); the base end
    of link 0 is jointed to the bottom wall and does not count."""
    _, start, end = link_boxes(p, joints)
    corners = []
    for i in range(2):
        a, b = start[i], end[i]
        axis = (b - a) / p.link_lengths[i]
        across = 0.5 * p.link_width * jnp.stack([-axis[1], axis[0]])
        ends = [b] if i == 0 else [a, b]
        corners += [e + sign * across for e in ends for sign in (1.0, -1.0)]
    c = jnp.stack(corners)
    return jnp.any(jnp.abs(c) > p.inner - 2 * p.skin_radius)


def move_arm(p: TableParams, joints, action):
    """Velocity control: joint speed = clip(action) * max speed, stopped at the joint limits
    and by the walls (a move that would push a link into a wall is not made, as a rigid wall
    stops Box2D's arm). Returns the new angles and the speeds actually achieved."""
    cmd = jnp.clip(action, -1.0, 1.0) * p.max_joint_speed
    new = joints + cmd * p.dt
    limits = [math.inf if lim is None else lim for lim in p.joint_limits]
    lim = jnp.asarray(limits, jnp.float32)
    new = jnp.clip(new, -lim, lim)
    new = jnp.where(arm_in_walls(p, new), joints, new)
    return new, (new - joints) / p.dt


def _cross(w, r):
    """Velocity w x r of a rotation w about the z axis at offset r (2,)."""
    return w * jnp.stack([-r[1], r[0]])


@flax.struct.dataclass
class ArmPose:
    """What contacts need of the arm in one step: joint points, link axes, angular speeds."""

    joint: jax.Array  # (2, 2) the point each link turns about (base, elbow)
    start: jax.Array  # (2, 2) near end of each link's box axis
    end: jax.Array  # (2, 2) far end
    omega: jax.Array  # (2,) angular speed of each link
    elbow_velocity: jax.Array  # (2,)


def arm_pose(p: TableParams, joints, joint_speeds) -> ArmPose:
    joint, start, end = link_boxes(p, joints)
    omega = jnp.stack([joint_speeds[0], joint_speeds[0] + joint_speeds[1]])
    return ArmPose(joint=joint, start=start, end=end, omega=omega,
                   elbow_velocity=_cross(omega[0], joint[1] - joint[0]))


WALL_NORMALS = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))  # left, right, bottom, top


def shape_contact(p: TableParams, k: int, ball, arm: ArmPose):
    """Shape k (0-3: walls, 4-5: links) seen from the ball's centre: outward normal (2,),
    distance from the centre to the shape, and the shape's velocity at its closest point."""
    if k < 4:
        n = jnp.asarray(WALL_NORMALS[k], jnp.float32)
        return n, p.inner + ball @ n, jnp.zeros(2, jnp.float32)
    i = k - 4
    a, b = arm.start[i], arm.end[i]
    axis = (b - a) / p.link_lengths[i]
    across = jnp.stack([-axis[1], axis[0]])
    centre = 0.5 * (a + b)
    rel = ball - centre
    u, v = rel @ axis, rel @ across
    cu = jnp.clip(u, -0.5 * p.link_lengths[i], 0.5 * p.link_lengths[i])
    cv = jnp.clip(v, -0.5 * p.link_width, 0.5 * p.link_width)
    closest = centre + cu * axis + cv * across
    off = ball - closest
    d = jnp.sqrt(jnp.maximum(off @ off, 1e-12))
    # A centre inside the link (prevented by the projection, kept well defined) is pushed across.
    n = jnp.where(d > 1e-6, off / d, across * jnp.where(v >= 0, 1.0, -1.0))
    origin_velocity = jnp.zeros(2, jnp.float32) if i == 0 else arm.elbow_velocity
    return n, d, origin_velocity + _cross(arm.omega[i], closest - arm.joint[i])


def shape_distances(p: TableParams, ball, arm: ArmPose):
    """Distance (6,) from the ball's centre to every shape."""
    return jnp.stack([shape_contact(p, k, ball, arm)[1] for k in range(6)])


def _contacts(p: TableParams, ball, arm: ArmPose):
    """All six contacts at once: normals (6, 2), distances (6,), shape velocities (6, 2)."""
    parts = [shape_contact(p, k, ball, arm) for k in range(6)]
    return tuple(jnp.stack([c[i] for c in parts]) for i in range(3))


def _project(p: TableParams, ball, arm: ArmPose):
    """Move the ball out of every shape it overlaps. The two deepest overlaps are removed
    together by solving for the displacement that satisfies both (exact for a wedge between two
    faces, where one-at-a-time projections would zig-zag)."""
    for _ in range(p.solver_iterations):
        normals, dists, _ = _contacts(p, ball, arm)
        depth = p.ball_radius + p.skin_radius - dists
        i = jnp.argmax(depth)
        j = jnp.argmax(jnp.where(jnp.arange(6) == i, -jnp.inf, depth))
        ni, nj, di, dj = normals[i], normals[j], depth[i], depth[j]
        det = ni[0] * nj[1] - ni[1] * nj[0]
        # Solve [ni; nj] delta = [di; dj] (Cramer); nearly parallel faces fall back to ni alone.
        both = (dj > 0) & (jnp.abs(det) > 1e-3)
        safe = jnp.where(both, det, 1.0)
        delta2 = jnp.stack([di * nj[1] - dj * ni[1], ni[0] * dj - nj[0] * di]) / safe
        delta = jnp.where(both, delta2, jnp.maximum(di, 0.0) * ni)
        ball = ball + jnp.where(di > 0, delta, 0.0)
    return ball


def _solve_contacts(p: TableParams, ball, velocity, spin, arm: ArmPose):
    """Sequential impulses (restitution, friction) on every touching shape, then projection."""
    r, m = p.ball_radius, p.ball_mass
    inertia = 0.5 * m * r * r
    normals, dists, shape_velocities = _contacts(p, ball, arm)
    for _ in range(p.solver_iterations):
        for k in range(6):
            other = p.wall_restitution if k < 4 else p.link_restitution
            restitution = max(p.ball_restitution, other)
            friction = math.sqrt(p.ball_friction * (p.wall_friction if k < 4 else p.link_friction))
            n, touching = normals[k], dists[k] < r + p.skin_radius
            r_c = -r * n  # centre -> contact point
            v_rel = velocity + _cross(spin, r_c) - shape_velocities[k]
            vn = v_rel @ n
            e = jnp.where(-vn > VELOCITY_THRESHOLD, restitution, 0.0)
            jn = jnp.where(touching & (vn < 0), -(1.0 + e) * vn * m, 0.0)
            t = jnp.stack([-n[1], n[0]])
            vt = v_rel @ t
            # Tangential effective mass of a disc at its rim: 1/m + r^2/I = 3/m.
            jt = jnp.clip(-vt * m / 3.0, -friction * jn, friction * jn)
            velocity = velocity + (jn * n + jt * t) / m
            spin = spin - r * jt / inertia
    return _project(p, ball, arm), velocity, spin


def table_step(p: TableParams, s: TableState, action) -> TableState:
    velocity = s.velocity / (1.0 + p.dt * p.linear_damping)
    spin = s.spin / (1.0 + p.dt * p.angular_damping)
    joints, joint_speeds = move_arm(p, s.joints, action)
    ball = s.ball + p.dt * velocity

    def clear(b, arm):
        return jnp.all(shape_distances(p, b, arm) >= p.ball_radius + p.skin_radius - 1e-4)

    moving, resting = arm_pose(p, joints, joint_speeds), arm_pose(p, s.joints, jnp.zeros(2, jnp.float32))
    moved = _solve_contacts(p, ball, velocity, spin, moving)
    # A ball wedged between the arm and a wall stops the arm (a heavy motor still cannot push
    # through a rigid wall): resolve the ball again against the arm at rest. If even that leaves
    # it caught in a pocket (wall and both links), it keeps its last position, which was clear.
    held = _solve_contacts(p, ball, velocity, spin, resting)
    arm_free = clear(moved[0], moving)
    ball_free = clear(held[0], resting)
    stuck = (s.ball, held[1], held[2])
    pick = lambda a, b, c: jnp.where(arm_free, a, jnp.where(ball_free, b, c))
    ball, velocity, spin = jax.tree.map(pick, moved, held, stuck)
    return TableState(
        ball=ball,
        velocity=velocity,
        spin=spin,
        joints=jnp.where(arm_free, joints, s.joints),
        joint_speeds=jnp.where(arm_free, joint_speeds, 0.0),
    )


def table_observation(s: TableState):
    """Ball x, y, the two joint angles and the two joint speeds (6,)."""
    return jnp.concatenate([s.ball, s.joints, s.joint_speeds])


GREY_ARM = (100 / 255, 100 / 255, 100 / 255)
GREY_WALL = (150 / 255, 150 / 255, 150 / 255)


def table_background(p: TableParams, holes, size: int = render2d.RENDER_SIZE) -> np.ndarray:
    """White table, red reward disks (centre, radius) and grey walls, y up (row 0 is y = h)."""
    h = p.half_size
    grid = render2d.pixel_centers((-h, -h), (h, h), size, y_down=False)
    pixel = 2 * h / size
    img = np.ones((size, size, 3), np.float32)
    for centre, radius in holes:
        cov = np.clip(0.5 - (np.linalg.norm(grid - np.asarray(centre), axis=-1) - radius) / pixel, 0, 1)
        img = img * (1 - cov[..., None]) + np.asarray(render2d.RED) * cov[..., None]
    inner = p.inner
    wall = np.clip(0.5 + (np.abs(grid).max(-1) - inner) / pixel, 0, 1)
    img = img * (1 - wall[..., None]) + np.asarray(GREY_WALL) * wall[..., None]
    return img.astype(np.float32)


def table_render(p: TableParams, background, render_state, with_arm: bool):
    """Frame from (ball x, ball y, joint 0, joint 1)."""
    h = p.half_size
    size = background.shape[0]
    grid = jnp.asarray(render2d.pixel_centers((-h, -h), (h, h), size, y_down=False))
    pixel = 2 * h / size
    img = jnp.asarray(background)
    if with_arm:
        _, start, end = link_boxes(p, render_state[2:4])
        cov = jnp.maximum(render2d.capsule(grid, start[0], end[0], 0.5 * p.link_width, pixel),
                          render2d.capsule(grid, start[1], end[1], 0.5 * p.link_width, pixel))
        img = render2d.paint(img, cov, GREY_ARM)
    ball = render2d.disk(grid, render_state[:2], p.ball_radius, pixel)
    return render2d.paint(img, ball, render2d.BLUE)
