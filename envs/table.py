"""The Box2D table shared by Curling and Billiard: one ball, four walls, a two-link arm.

What this module owns: the table's physics and its drawing, for the parameters in `TableParams`
(the envs in `envs/curling.py` and `envs/billiard.py` choose them, the controller and the
episode). A top-down table [-h, h]^2 (y up), walls 0.1 thick (inner faces at +-1.45), a ball
(a disc with linear and angular velocity) and a two-link arm jointed to the middle of the bottom
wall, velocity-controlled (motor speed = clip(action) rad/s) within joint limits.

Rules that are the authors' code (pybox2d 2.3.10, gym_billiard) rather than the text, all
defaults (each older qdjax behaviour is a named setting; see the fields):
- walls are built with pybox2d's default fixture (friction 0.2, restitution 0; the WALL_*
  constants are unused), mixed Box2D's way (restitution max, friction sqrt of the product): ball
  and wall 0.9 / 0.42 in Curling, 0.7 / 0.42 in Billiard (AUDIT #16);
- link 1's box is centred at elbow + 0.4: it spans -0.1 ... +0.9 from the elbow (reach 1.9;
  #17); the boxes are 0.1 wide (LINK_THICKNESS 0.05 is a half-width);
- every polygon carries Box2D's 0.01 skin (b2_polygonRadius): a ball touches a wall with its
  centre at 1.29, not 1.30 (#30);
- Billiard's joints are limited to +-0.4 pi and +-0.9 pi with torques 1e5 / 1e4 (#19, in
  `envs/billiard.py`);
- the ball is a Box2D bullet: continuous collision (time of impact) against walls and links. A
  link that strikes the ball between two steps is solved at the time of impact without its
  joints, as a free body (a TOI island holds no joints), so the ball takes the blow of a light
  link rather than of a motor-driven arm, and the link is knocked back. This, more than the
  discrete solver, is what leaves many balls against the left wall in the original (#18: with
  continuous collision turned off, pybox2d ends 22.5 % of the 1,000 reference genomes' balls on
  that wall instead of 34.0 %).

Two arms (`TableParams.arm`):
- "kinematic" (default, fast): the arm moves at the commanded speed unless a link or a ball
  wedged against a wall would go into a wall (then it stops for the step); contacts are
  sequential impulses (restitution above Box2D's 1 m/s threshold, Coulomb friction at the
  contact point, which spins the ball) with the ball projected out of every shape. With
  `link_impacts="free_link"` a fresh strike by a link uses that link's free-body mass, the
  effect of the bullet's time-of-impact solve.
- "dynamic" (Box2D's solver): the links are bodies (density 5 / 1, box inertia) held by revolute
  joints with limits and torque-limited motors, solved as Box2D v2.3 does (warm-started sequential
  impulses, velocity iterations joints first, then position iterations with Box2D's stopping
  rule per island, then the ball's time of impact). Measured on the 1,000 reference genomes
  (the authors' outcomes of fixed genomes), with the authors' 100 / 100 iterations: energy
  distance 0.0010 (permutation p = 0.51; the kinematic default 0.018, p = 0.005), 76 % of the
  genomes within 0.05 of the original (67 %); but 19 % of the balls end on the left wall against
  the original's 34 % (the kinematic default 31 %): many leave it slowly after a late knock. It
  costs about a thousand times the kinematic arm on a CPU.
Not modelled: link-wall continuous collision, TOI sub-steps after the first in a step, sleeping
(Billiard's bodies may sleep in Box2D), Box2D's contact ordering within an island.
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
LINEAR_SLOP = 0.005  # b2_linearSlop
ANGULAR_SLOP = 2.0 / 180.0 * math.pi  # b2_angularSlop
BAUMGARTE = 0.2  # b2_baumgarte
TOI_BAUMGARTE = 0.75  # b2_toiBaugarte
MAX_LINEAR_CORRECTION = 0.2  # b2_maxLinearCorrection
MAX_ANGULAR_CORRECTION = 8.0 / 180.0 * math.pi  # b2_maxAngularCorrection

#: (restitution, friction) of the walls' material.
WALL_MATERIALS = {"default_fixture": (0.0, 0.2), "wall_constants": (0.95, 0.9)}
#: Start of link 1's box along the link, from the elbow.
LINK_GEOMETRIES = {"box2d": -0.1, "segment": 0.0}
SKINS = {"box2d": POLYGON_RADIUS, "none": 0.0}
ARMS = ("dynamic", "kinematic")
LINK_IMPACTS = ("free_link", "rigid_arm")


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
    #: "kinematic" (default, fast): the arm moves at the commanded speed unless a link or a
    #: wedged ball would go into a wall; contacts in `solver_iterations` passes. "dynamic":
    #: Box2D's solver, the links bodies driven by torque-limited joint motors (closest to the
    #: original, about a thousand times slower on a CPU; see the module docstring).
    arm: str = "kinematic"
    solver_iterations: int = 3  # kinematic arm
    #: Kinematic arm: "free_link": a link striking the ball afresh hits it with that link's
    #: free-body mass (the effect of the bullet ball's time-of-impact solve in Box2D);
    #: "rigid_arm": as an immovable arm (qdjax before AUDIT #18).
    link_impacts: str = "free_link"
    #: Dynamic arm: Box2D's velocity / position iterations (the authors set 100 / 100; Box2D
    #: stops the position iterations of an island once it is within its slops, and so does this,
    #: by masking the remaining ones).
    velocity_iterations: int = 100
    position_iterations: int = 100
    #: Dynamic arm: the ball's continuous collision (it is a Box2D bullet), its bisection steps
    #: for the time of impact, and the TOI solve's iterations (Box2D: at most 20 position
    #: iterations, stopping at -1.5 slops, and the step's velocity iterations).
    ball_toi: bool = True
    toi_bisections: int = 12
    toi_position_iterations: int = 6
    toi_velocity_iterations: int = 100
    #: Unroll factor of the dynamic solver's loops (`lax.fori_loop`); 1 keeps compiles short.
    solver_unroll: int | bool = 1

    def __post_init__(self):
        for name, choices in (("wall_material", WALL_MATERIALS), ("link_geometry", LINK_GEOMETRIES), ("skin", SKINS), ("arm", ARMS), ("link_impacts", LINK_IMPACTS)):
            value = getattr(self, name)
            if value not in choices:
                raise ValueError(f"TableParams.{name}={value!r}: valid choices are {', '.join(map(repr, choices))}")
        for name in ("solver_iterations", "velocity_iterations", "position_iterations", "toi_bisections",
                     "toi_position_iterations", "toi_velocity_iterations"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TableParams.{name}={getattr(self, name)!r}: must be >= 1")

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
    # The dynamic arm's bodies and solver memory (the kinematic arm leaves them at rest):
    link_pos: jax.Array  # (2, 2) centres of the links' boxes
    link_angle: jax.Array  # (2,) absolute angles of the links
    link_vel: jax.Array  # (2, 2)
    link_spin: jax.Array  # (2,)
    impulses: jax.Array  # (N_SLOTS, 2) accumulated normal and tangent impulses (warm start)
    touching: jax.Array  # (N_SLOTS,) bool: which contacts touched in the last step
    joint_impulse: jax.Array  # (2, 3) point (x, y) and limit impulses of each joint
    motor_impulse: jax.Array  # (2,)
    limit_state: jax.Array  # (2,) int: 0 free, 1 at the lower limit, 2 at the upper one


def table_state(p: TableParams, ball, velocity=(0.0, 0.0), spin=0.0, joints=(0.0, 0.0)) -> TableState:
    """A state at rest-arm (joint speeds 0) with the links' bodies where the joint angles put
    them and no solver memory."""
    f = lambda v: jnp.asarray(v, jnp.float32)
    joints = f(joints)
    a = jnp.stack([joints[0], joints[0] + joints[1]])
    joint, _, _ = link_boxes(p, joints)
    offsets = _link_centre_offsets(p)
    centres = jnp.stack([joint[i] + offsets[i] * _direction(a[i]) for i in range(2)])
    z2 = jnp.zeros(2, jnp.float32)
    return TableState(
        ball=f(ball), velocity=f(velocity), spin=f(spin), joints=joints, joint_speeds=z2,
        link_pos=centres, link_angle=a, link_vel=jnp.zeros((2, 2), jnp.float32), link_spin=z2,
        impulses=jnp.zeros((N_SLOTS, 2), jnp.float32), touching=jnp.zeros(N_SLOTS, bool),
        joint_impulse=jnp.zeros((2, 3), jnp.float32), motor_impulse=z2, limit_state=jnp.zeros(2, jnp.int32),
    )


def table_reset(p: TableParams) -> TableState:
    return table_state(p, p.ball_start)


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


def _impact_masses(p: TableParams, ball, arm: ArmPose, fresh):
    """Effective masses (6, 2) (normal, tangent) of each shape at its contact with the ball:
    walls and a motor-driven arm are immovable (inf); a link struck afresh (`fresh`, (2,)) is a
    free body, as in Box2D's time-of-impact solve of a bullet, 1/M = 1/m + (r x d)^2 / I."""
    normals, _, _ = _contacts(p, ball, arm)
    inv_m, inv_i = _masses(p)
    out = [jnp.full(2, jnp.inf, jnp.float32)] * 4
    offsets = _link_centre_offsets(p)
    for i in range(2):
        n = normals[4 + i]
        t = jnp.stack([-n[1], n[0]])
        axis = (arm.end[i] - arm.start[i]) / p.link_lengths[i]
        centre = arm.joint[i] + offsets[i] * axis
        rc = ball - p.ball_radius * n - centre
        inv = jnp.stack([inv_m[1 + i] + inv_i[1 + i] * _crossv(rc, d) ** 2 for d in (n, t)])
        out.append(jnp.where(fresh[i], 1.0 / inv, jnp.inf))
    return jnp.stack(out)


def reduced_masses(p: TableParams, masses=None) -> tuple[list, list]:
    """The ball's reduced masses against each of the six shapes along the normal and the tangent
    (a disc at its rim: 1/m + r^2/I = 3/m). `masses[k][0]`, `masses[k][1]`: shape k's effective
    masses (`_impact_masses`; None: all immovable)."""
    m = p.ball_mass
    if masses is None:
        return [m] * 6, [m / 3.0] * 6
    return ([1.0 / (1.0 / m + 1.0 / masses[k][0]) for k in range(6)],
            [1.0 / (3.0 / m + 1.0 / masses[k][1]) for k in range(6)])


def _solve_contacts(p: TableParams, ball, velocity, spin, arm: ArmPose, masses=None):
    """Sequential impulses (restitution, friction) on every touching shape, then projection.
    `masses` (6, 2): the shapes' effective masses (`_impact_masses`; None: all immovable)."""
    r, m = p.ball_radius, p.ball_mass
    inertia = 0.5 * m * r * r
    normals, dists, shape_velocities = _contacts(p, ball, arm)
    m_n, m_t = reduced_masses(p, masses)
    for _ in range(p.solver_iterations):
        for k in range(6):
            friction, restitution = _materials(p, "wall" if k < 4 else "link")
            n, touching = normals[k], dists[k] < r + p.skin_radius
            r_c = -r * n  # centre -> contact point
            v_rel = velocity + _cross(spin, r_c) - shape_velocities[k]
            vn = v_rel @ n
            e = jnp.where(-vn > VELOCITY_THRESHOLD, restitution, 0.0)
            jn = jnp.where(touching & (vn < 0), -(1.0 + e) * vn * m_n[k], 0.0)
            t = jnp.stack([-n[1], n[0]])
            vt = v_rel @ t
            jt = jnp.clip(-vt * m_t[k], -friction * jn, friction * jn)
            velocity = velocity + (jn * n + jt * t) / m
            spin = spin - r * jt / inertia
    return _project(p, ball, arm), velocity, spin


def table_step(p: TableParams, s: TableState, action) -> TableState:
    if p.arm == "dynamic":
        return _dynamic_step(p, s, action)
    return _kinematic_step(p, s, action)


def _kinematic_step(p: TableParams, s: TableState, action) -> TableState:
    velocity = s.velocity / (1.0 + p.dt * p.linear_damping)
    spin = s.spin / (1.0 + p.dt * p.angular_damping)
    joints, joint_speeds = move_arm(p, s.joints, action)
    ball = s.ball + p.dt * velocity

    def clear(b, arm):
        return jnp.all(shape_distances(p, b, arm) >= p.ball_radius + p.skin_radius - 1e-4)

    moving, resting = arm_pose(p, joints, joint_speeds), arm_pose(p, s.joints, jnp.zeros(2, jnp.float32))
    masses = None
    if p.link_impacts == "free_link":
        # Box2D's ball is a bullet: a link that strikes it between two steps (not touching at
        # the start, more than 3 slops deep at the end) is solved at the time of impact without
        # its joints, as a free body; the motors only bring it back in the next steps.
        start = arm_pose(p, s.joints, s.joint_speeds)
        was = shape_distances(p, s.ball, start)[4:]
        now = shape_distances(p, ball, moving)[4:]
        reach = p.ball_radius + p.skin_radius
        fresh = (was >= reach) & (now < reach - 3.0 * LINEAR_SLOP)
        masses = _impact_masses(p, ball, moving, fresh)
    moved = _solve_contacts(p, ball, velocity, spin, moving, masses)
    # A ball wedged between the arm and a wall stops the arm (a heavy motor still cannot push
    # through a rigid wall): resolve the ball again against the arm at rest. If even that leaves
    # it caught in a pocket (wall and both links), it keeps its last position, which was clear.
    held = _solve_contacts(p, ball, velocity, spin, resting)
    arm_free = clear(moved[0], moving)
    ball_free = clear(held[0], resting)
    stuck = (s.ball, held[1], held[2])
    pick = lambda a, b, c: jnp.where(arm_free, a, jnp.where(ball_free, b, c))
    ball, velocity, spin = jax.tree.map(pick, moved, held, stuck)
    return s.replace(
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


# ---------------------------------------------------------------------------------------------
# The dynamic arm: a small Box2D (v2.3) in jnp for one ball and two jointed links.
# ---------------------------------------------------------------------------------------------
N_CORNER_WALLS = 3  # link 1 can reach the left, right and bottom walls (never the top one)


def _dot(a, b):
    """a . b of short vectors, written out: under vmap a `@` becomes a batched matmul kernel."""
    return sum(a[k] * b[k] for k in range(a.shape[0]))


def _rot(a, v):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _crossv(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _masses(p: TableParams):
    """Inverse masses and inverse inertias (3,) of ball, link 0, link 1 (Box2D's ComputeMass:
    a disc m r^2 / 2; a box m (w^2 + l^2) / 12; the skin does not count)."""
    mb = p.ball_mass
    inv_m, inv_i = [1.0 / mb], [1.0 / (0.5 * mb * p.ball_radius**2)]
    for i in range(2):
        m = p.link_densities[i] * p.link_width * p.link_lengths[i]
        inv_m.append(1.0 / m)
        inv_i.append(1.0 / (m * (p.link_width**2 + p.link_lengths[i] ** 2) / 12.0))
    return inv_m, inv_i


def _link_centre_offsets(p: TableParams):
    """Distance along each link from its joint to its box centre."""
    return (0.5 * p.link_lengths[0], p.link1_start + 0.5 * p.link_lengths[1])


def _anchors(p: TableParams):
    """Joint anchors in body frames: (A's, B's) for joint 0 (ground - link 0) and joint 1."""
    c0, c1 = _link_centre_offsets(p)
    return (((0.0, 0.0), (0.0, -c0)), ((0.0, p.link_lengths[0] - c0), (0.0, -c1)))


def _corner_locals(p: TableParams):
    hx, hy = 0.5 * p.link_width, 0.5 * p.link_lengths[1]
    return ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))


def _ball_link_manifold(p: TableParams, ball, centre, angle, i):
    """Circle against link i's box (Box2D's b2CollidePolygonAndCircle): separation, local normal
    and local plane point in the link's frame (kept for the position solver)."""
    hx, hy = 0.5 * p.link_width, 0.5 * p.link_lengths[i]
    c = _rot(-angle, ball - centre)
    h = jnp.asarray([hx, hy], jnp.float32)
    q = jnp.clip(c, -h, h)
    outside = jnp.abs(c) > h
    corner = outside[0] & outside[1]
    off = c - q
    dist = jnp.sqrt(jnp.maximum(_dot(off, off), 1e-12))
    sx, sy = jnp.abs(c[0]) - hx, jnp.abs(c[1]) - hy
    face_x = sx >= sy
    sgn = jnp.where(c >= 0, 1.0, -1.0)
    face_n = jnp.where(face_x, jnp.stack([sgn[0], 0.0]), jnp.stack([0.0, sgn[1]]))
    face_p = jnp.where(face_x, jnp.stack([sgn[0] * hx, 0.0]), jnp.stack([0.0, sgn[1] * hy]))
    n = jnp.where(corner, off / dist, face_n)
    pl = jnp.where(corner, q, face_p)
    s = jnp.where(corner, dist, jnp.maximum(sx, sy))
    return s - (p.ball_radius + p.skin_radius), n, pl


def _ball_link_distance(p, ball, centre, angle, i):
    return _ball_link_manifold(p, ball, centre, angle, i)[0]


def link_distance(p: TableParams, joints, point, i: int):
    """Distance from `point` to link i's box (its core, without the skin) for joint angles
    `joints`; negative inside (minus the depth to the nearest face)."""
    joints = jnp.asarray(joints, jnp.float32)
    a = joints[0] if i == 0 else joints[0] + joints[1]
    joint, _, _ = link_boxes(p, joints)
    centre = joint[i] + _link_centre_offsets(p)[i] * _direction(a)
    sep = _ball_link_manifold(p, jnp.asarray(point, jnp.float32), centre, a, i)[0]
    return sep + p.ball_radius + p.skin_radius


def _solve22(K, b):
    det = K[0][0] * K[1][1] - K[0][1] * K[1][0]
    det = jnp.where(det != 0, 1.0 / det, 0.0)
    return jnp.stack([det * (K[1][1] * b[0] - K[0][1] * b[1]), det * (K[0][0] * b[1] - K[1][0] * b[0])])


def _solve33(K, b):
    """Box2D's b2Mat33::Solve33 (Cramer's rule); K symmetric, rows as lists of scalars."""
    ex = jnp.stack([K[0][0], K[1][0], K[2][0]])
    ey = jnp.stack([K[0][1], K[1][1], K[2][1]])
    ez = jnp.stack([K[0][2], K[1][2], K[2][2]])
    c = lambda u, v: jnp.stack([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])
    det = _dot(ex, c(ey, ez))
    det = jnp.where(det != 0, 1.0 / det, 0.0)
    return jnp.stack([det * _dot(b, c(ey, ez)), det * _dot(ex, c(b, ez)), det * _dot(ex, c(ey, b))])


def _joint_mass(rA, rB, mA, iA, mB, iB):
    exx = mA + mB + rA[1] ** 2 * iA + rB[1] ** 2 * iB
    exy = -rA[1] * rA[0] * iA - rB[1] * rB[0] * iB
    exz = -rA[1] * iA - rB[1] * iB
    eyy = mA + mB + rA[0] ** 2 * iA + rB[0] ** 2 * iB
    eyz = rA[0] * iA + rB[0] * iB
    return [[exx, exy, exz], [exy, eyy, eyz], [exz, eyz, iA + iB]]


def _solve_joint_velocity(state, K, rA, rB, mA, iA, mB, iB, vA, wA, vB, wB, imp, motor_imp, speed, max_imp, limited):
    """One Box2D revolute-joint velocity step: the motor (impulse clamped to torque * dt), then
    the limit and point constraints together (3x3, clamped to the limit's sign by Box2D's
    reduced 2x2 solve) when the limit is active, else the point constraint alone."""
    motor_mass = 1.0 / (iA + iB)
    cdot = wB - wA - speed
    new_motor = jnp.clip(motor_imp - motor_mass * cdot, -max_imp, max_imp)
    dm = new_motor - motor_imp
    wA, wB = wA - iA * dm, wB + iB * dm
    cdot1 = vB + _cross(wB, rB) - vA - _cross(wA, rA)
    cdot2 = wB - wA
    K2 = [K[0][:2], K[1][:2]]
    pt = _solve22(K2, -cdot1)
    d_point = jnp.stack([pt[0], pt[1], 0.0])
    if limited:
        sol3 = _solve33(K, -jnp.stack([cdot1[0], cdot1[1], cdot2]))
        new_z = imp[2] + sol3[2]
        clamp = ((state == 1) & (new_z < 0)) | ((state == 2) & (new_z > 0))
        red = _solve22(K2, -cdot1 + imp[2] * jnp.stack([K[0][2], K[1][2]]))
        d_lim = jnp.where(clamp, jnp.stack([red[0], red[1], -imp[2]]), sol3)
        d = jnp.where(state > 0, d_lim, d_point)
    else:
        d = d_point
    P = d[:2]
    vA, wA = vA - mA * P, wA - iA * (_crossv(rA, P) + d[2])
    vB, wB = vB + mB * P, wB + iB * (_crossv(rB, P) + d[2])
    return vA, wA, vB, wB, imp + d, new_motor


N_SLOTS = 6 + 4 * N_CORNER_WALLS  # ball-walls (4), ball-links (2), link 1 corners x walls


def _slot_list(p: TableParams):
    """The contacts' fixed slots: (kind, index) with kind "wall" (ball - wall k), "link"
    (link i - ball) or "corner" (wall k - corner j of link 1)."""
    slots = [("wall", k) for k in range(4)] + [("link", i) for i in range(2)]
    slots += [("corner", (k, j)) for k in (0, 1, 2) for j in range(4)]
    return slots


def _materials(p: TableParams, kind):
    """(friction, restitution) of a contact: Box2D's sqrt(product) and max."""
    if kind == "wall":
        return math.sqrt(p.ball_friction * p.wall_friction), max(p.ball_restitution, p.wall_restitution)
    if kind == "link":
        return math.sqrt(p.ball_friction * p.link_friction), max(p.ball_restitution, p.link_restitution)
    return math.sqrt(p.link_friction * p.wall_friction), max(p.link_restitution, p.wall_restitution)


def _collide(p: TableParams, pos, ang):
    """Manifolds at the poses given: per slot (bodies A, B; touching; world normal and point;
    and what the position solver needs). Body indices: 0 ball, 1 link 0, 2 link 1, None static."""
    r, skin = p.ball_radius, p.skin_radius
    out = []
    for kind, idx in _slot_list(p):
        if kind == "wall":
            n = jnp.asarray(WALL_NORMALS[idx], jnp.float32)
            d = _dot(n, pos[0]) + p.inner
            sep = d - r - skin
            point = pos[0] + 0.5 * ((skin - d) - r) * n
            out.append({"A": None, "B": 0, "n": n, "point": point, "sep": sep, "local": None})
        elif kind == "link":
            b = 1 + idx
            sep, nl, pl = _ball_link_manifold(p, pos[0], pos[b], ang[b], idx)
            n = _rot(ang[b], nl)
            plane = pos[b] + _rot(ang[b], pl)
            d = _dot(pos[0] - plane, n)
            point = pos[0] + 0.5 * ((skin - d) - r) * n
            out.append({"A": b, "B": 0, "n": n, "point": point, "sep": sep, "local": (nl, pl)})
        else:
            k, j = idx
            n = jnp.asarray(WALL_NORMALS[k], jnp.float32)
            corner = pos[2] + _rot(ang[2], jnp.asarray(_corner_locals(p)[j], jnp.float32))
            d = _dot(n, corner) + p.inner
            out.append({"A": None, "B": 2, "n": n, "point": corner - 0.5 * d * n, "sep": d - 2 * skin, "local": None})
    return out


def _slot_separation(p: TableParams, kind, idx, c, pos, ang, link1_rotation=None):
    """Separation and the position solver's contact point for slot c at the current poses
    (Box2D's b2PositionSolverManifold: the normal is the one found by the collision).
    `link1_rotation` (cos, sin): link 1's rotation for its corners, if already computed."""
    r, skin = p.ball_radius, p.skin_radius
    if kind == "wall":
        return c["n"], _dot(c["n"], pos[0]) + p.inner - r - skin, pos[0]
    if kind == "link":
        b = 1 + idx
        nl, pl = c["local"]
        n = _rot(ang[b], nl)
        plane = pos[b] + _rot(ang[b], pl)
        return n, _dot(pos[0] - plane, n) - r - skin, pos[0]
    _k, j = idx
    cs, sn = link1_rotation if link1_rotation is not None else (jnp.cos(ang[2]), jnp.sin(ang[2]))
    lx, ly = _corner_locals(p)[j]
    corner = pos[2] + jnp.stack([cs * lx - sn * ly, sn * lx + cs * ly])
    return c["n"], _dot(c["n"], corner) + p.inner - 2 * skin, corner


def _apply(vel, w, A, B, P, rA, rB, inv_m, inv_i):
    if A is not None:
        vel[A] = vel[A] - inv_m[A] * P
        w[A] = w[A] - inv_i[A] * _crossv(rA, P)
    vel[B] = vel[B] + inv_m[B] * P
    w[B] = w[B] + inv_i[B] * _crossv(rB, P)


def _rel_velocity(vel, w, A, B, rA, rB):
    dv = vel[B] + _cross(w[B], rB)
    if A is not None:
        dv = dv - vel[A] - _cross(w[A], rA)
    return dv


def _contact_setup(p, contacts, slots, pos, vel, w, inv_m, inv_i):
    """Box2D's InitializeVelocityConstraints: lever arms, normal / tangent masses (zero for a
    slot that is not touching) and the restitution bias (only above the 1 m/s threshold)."""
    setup = []
    for (kind, _idx), c in zip(slots, contacts):
        A, B, n = c["A"], c["B"], c["n"]
        rA = c["point"] - pos[A] if A is not None else jnp.zeros(2, jnp.float32)
        rB = c["point"] - pos[B]
        t = jnp.stack([n[1], -n[0]])
        mA, iA = (inv_m[A], inv_i[A]) if A is not None else (0.0, 0.0)
        kn = mA + inv_m[B] + iA * _crossv(rA, n) ** 2 + inv_i[B] * _crossv(rB, n) ** 2
        kt = mA + inv_m[B] + iA * _crossv(rA, t) ** 2 + inv_i[B] * _crossv(rB, t) ** 2
        on = c["touching"]
        vrel = _dot(_rel_velocity(vel, w, A, B, rA, rB), n)
        mu, e = _materials(p, kind)
        bias = jnp.where(vrel < -VELOCITY_THRESHOLD, -e * vrel, 0.0)
        setup.append({"A": A, "B": B, "n": n, "t": t, "rA": rA, "rB": rB, "mu": mu, "bias": bias,
                          "nm": jnp.where(on, 1.0 / kn, 0.0), "tm": jnp.where(on, 1.0 / kt, 0.0)})
    return setup


def _contact_velocity_pass(setup, vel, w, imps, inv_m, inv_i):
    """One sequential-impulse pass over the contacts: friction (bounded by mu times the
    accumulated normal impulse), then the non-negative normal impulse."""
    new = []
    for c, (jn, jt) in zip(setup, imps):
        A, B, rA, rB = c["A"], c["B"], c["rA"], c["rB"]
        vt = _dot(_rel_velocity(vel, w, A, B, rA, rB), c["t"])
        max_f = c["mu"] * jn
        jt_new = jnp.clip(jt - c["tm"] * vt, -max_f, max_f)
        _apply(vel, w, A, B, (jt_new - jt) * c["t"], rA, rB, inv_m, inv_i)
        vn = _dot(_rel_velocity(vel, w, A, B, rA, rB), c["n"])
        jn_new = jnp.maximum(jn - c["nm"] * (vn - c["bias"]), 0.0)
        _apply(vel, w, A, B, (jn_new - jn) * c["n"], rA, rB, inv_m, inv_i)
        new.append((jn_new, jt_new))
    return new


def _contact_position_pass(p, slots, contacts, pos, ang, inv_m, inv_i, baumgarte, active=None):
    """One Box2D position pass (non-linear Gauss-Seidel) over the touching contacts: push each
    to a separation of -linear slop, at most `baumgarte` of the way per pass. `active[k]` False
    leaves slot k alone (its island has converged). Returns each slot's separation before its
    correction (+inf where it does not take part), from which Box2D decides to stop."""
    seps = []
    # Link 1's corners see the rotation of the pass's start: Box2D recomputes it per contact,
    # but the corrections within one pass are tiny and each sine is a kernel on a CPU.
    link1_rotation = (jnp.cos(ang[2]), jnp.sin(ang[2]))
    for k, ((kind, idx), c) in enumerate(zip(slots, contacts)):
        A, B = c["A"], c["B"]
        n, sep, point = _slot_separation(p, kind, idx, c, pos, ang, link1_rotation)
        mA, iA = (inv_m[A], inv_i[A]) if A is not None else (0.0, 0.0)
        mB, iB = inv_m[B], inv_i[B]
        rA = point - pos[A] if A is not None else jnp.zeros(2, jnp.float32)
        rB = point - pos[B]
        C = jnp.clip(baumgarte * (sep + LINEAR_SLOP), -MAX_LINEAR_CORRECTION, 0.0)
        K = mA + mB + iA * _crossv(rA, n) ** 2 + iB * _crossv(rB, n) ** 2
        on = c["touching"] if active is None else c["touching"] & active[k]
        seps.append(jnp.where(on, sep, jnp.inf))
        imp = jnp.where(on & (K > 0), -C / jnp.where(K > 0, K, 1.0), 0.0)
        P = imp * n
        if A is not None:
            pos[A] = pos[A] - mA * P
            ang[A] = ang[A] - iA * _crossv(rA, P)
        pos[B] = pos[B] + mB * P
        ang[B] = ang[B] + iB * _crossv(rB, P)
    return seps


def _joint_position_pass(p, pos, ang, states, inv_m, inv_i, active=True):
    """One Box2D revolute-joint position pass: the angular limit, then the point constraint.
    Returns whether both joints were within Box2D's slops before their corrections."""
    base = jnp.asarray(p.base, jnp.float32)
    anchors = _anchors(p)
    ok = jnp.bool_(True)
    for j in range(2):
        A, B = (None, 1) if j == 0 else (1, 2)
        mA, iA = (inv_m[A], inv_i[A]) if A is not None else (0.0, 0.0)
        mB, iB = inv_m[B], inv_i[B]
        aA = ang[A] if A is not None else 0.0
        lim = p.joint_limits[j]
        if lim is not None:
            angle = ang[B] - aA
            c_lo = jnp.clip(angle + lim + ANGULAR_SLOP, -MAX_ANGULAR_CORRECTION, 0.0)
            c_hi = jnp.clip(angle - lim - ANGULAR_SLOP, 0.0, MAX_ANGULAR_CORRECTION)
            C = jnp.where(states[j] == 1, c_lo, jnp.where(states[j] == 2, c_hi, 0.0))
            err = jnp.where(states[j] == 1, -(angle + lim), jnp.where(states[j] == 2, angle - lim, 0.0))
            ok = ok & (err <= ANGULAR_SLOP)
            C = jnp.where(active, C, 0.0)
            limit_imp = -C / (iA + iB)
            if A is not None:
                ang[A] = ang[A] - iA * limit_imp
                aA = ang[A]
            ang[B] = ang[B] + iB * limit_imp
        cA = pos[A] if A is not None else base
        rA = _rot(aA, jnp.asarray(anchors[j][0], jnp.float32)) if A is not None else jnp.zeros(2, jnp.float32)
        rB = _rot(ang[B], jnp.asarray(anchors[j][1], jnp.float32))
        C = pos[B] + rB - cA - rA
        ok = ok & (jnp.sqrt(_dot(C, C)) <= LINEAR_SLOP)
        C = jnp.where(active, C, 0.0)
        K = [[mA + mB + iA * rA[1] ** 2 + iB * rB[1] ** 2, -iA * rA[0] * rA[1] - iB * rB[0] * rB[1]],
             [-iA * rA[0] * rA[1] - iB * rB[0] * rB[1], mA + mB + iA * rA[0] ** 2 + iB * rB[0] ** 2]]
        imp = -_solve22(K, C)
        if A is not None:
            pos[A] = pos[A] - mA * imp
            ang[A] = ang[A] - iA * _crossv(rA, imp)
        pos[B] = pos[B] + mB * imp
        ang[B] = ang[B] + iB * _crossv(rB, imp)
    return ok


def _dynamic_step(p: TableParams, s: TableState, action) -> TableState:
    """One Box2D world step (v2.3 order): damping, contact and joint set-up with warm starting,
    velocity iterations (joints, then contacts), position integration, position iterations
    (contacts, then joints), then the ball's continuous collision (`_ball_toi`)."""
    inv_m, inv_i = _masses(p)
    dt = p.dt
    slots = _slot_list(p)
    pos = [s.ball, s.link_pos[0], s.link_pos[1]]
    ang = [jnp.float32(0.0), s.link_angle[0], s.link_angle[1]]
    vel = [s.velocity / (1.0 + dt * p.linear_damping), s.link_vel[0], s.link_vel[1]]
    w = [s.spin / (1.0 + dt * p.angular_damping), s.link_spin[0], s.link_spin[1]]
    start = (list(pos), list(ang))

    contacts = _collide(p, pos, ang)
    for c in contacts:
        c["touching"] = c["sep"] < 0.0
    touching = jnp.stack([c["touching"] for c in contacts])
    setup = _contact_setup(p, contacts, slots, pos, vel, w, inv_m, inv_i)
    # Warm start: a contact touching in the last step and in this one keeps its impulses.
    keep = touching & s.touching
    imps = [(jnp.where(keep[k], s.impulses[k, 0], 0.0), jnp.where(keep[k], s.impulses[k, 1], 0.0)) for k in range(N_SLOTS)]
    for c, (jn, jt) in zip(setup, imps):
        _apply(vel, w, c["A"], c["B"], jn * c["n"] + jt * c["t"], c["rA"], c["rB"], inv_m, inv_i)

    # Joints: lever arms, mass matrices, limit states (from the angles at the step's start).
    anchors = _anchors(p)
    speeds = jnp.clip(action, -1.0, 1.0) * p.max_joint_speed
    joints = []
    for j in range(2):
        A, B = (None, 1) if j == 0 else (1, 2)
        mA, iA = (inv_m[A], inv_i[A]) if A is not None else (0.0, 0.0)
        rA = _rot(ang[A], jnp.asarray(anchors[j][0], jnp.float32)) if A is not None else jnp.zeros(2, jnp.float32)
        rB = _rot(ang[B], jnp.asarray(anchors[j][1], jnp.float32))
        lim = p.joint_limits[j]
        imp = s.joint_impulse[j]
        if lim is None:
            state = jnp.int32(0)
        else:
            angle = ang[B] - (ang[A] if A is not None else 0.0)
            state = jnp.where(angle <= -lim, 1, jnp.where(angle >= lim, 2, 0)).astype(jnp.int32)
        imp = imp.at[2].set(jnp.where((state == 0) | (state != s.limit_state[j]), 0.0, imp[2]))
        motor = s.motor_impulse[j]
        P = imp[:2]
        if A is not None:
            vel[A] = vel[A] - mA * P
            w[A] = w[A] - iA * (_crossv(rA, P) + motor + imp[2])
        vel[B] = vel[B] + inv_m[B] * P
        w[B] = w[B] + inv_i[B] * (_crossv(rB, P) + motor + imp[2])
        joints.append({"A": A, "B": B, "rA": rA, "rB": rB, "mA": mA, "iA": iA, "state": state, "lim": lim,
                           "K": _joint_mass(rA, rB, mA, iA, inv_m[B], inv_i[B]), "max_imp": dt * p.motor_torques[j]})
    jimp = [s.joint_impulse[j].at[2].set(jnp.where((joints[j]["state"] == 0) | (joints[j]["state"] != s.limit_state[j]), 0.0, s.joint_impulse[j][2])) for j in range(2)]
    jmot = [s.motor_impulse[0], s.motor_impulse[1]]

    def velocity_iteration(_, carry):
        vel, w, imps, jimp, jmot = carry
        vel, w, imps, jimp, jmot = list(vel), list(w), list(imps), list(jimp), list(jmot)
        zero = jnp.zeros(2, jnp.float32)
        for j, jd in enumerate(joints):
            A, B = jd["A"], jd["B"]
            vA, wA = (vel[A], w[A]) if A is not None else (zero, jnp.float32(0.0))
            vA, wA, vB, wB, jimp[j], jmot[j] = _solve_joint_velocity(
                jd["state"], jd["K"], jd["rA"], jd["rB"], jd["mA"], jd["iA"], inv_m[B], inv_i[B],
                vA, wA, vel[B], w[B], jimp[j], jmot[j], speeds[j], jd["max_imp"], jd["lim"] is not None)
            if A is not None:
                vel[A], w[A] = vA, wA
            vel[B], w[B] = vB, wB
        imps = _contact_velocity_pass(setup, vel, w, imps, inv_m, inv_i)
        return vel, w, imps, jimp, jmot

    vel, w, imps, jimp, jmot = jax.lax.fori_loop(0, p.velocity_iterations, velocity_iteration, (vel, w, imps, jimp, jmot), unroll=p.solver_unroll)
    vel, w = list(vel), list(w)
    pos = [pos[k] + dt * vel[k] for k in range(3)]
    ang = [ang[k] + dt * w[k] for k in range(3)]
    states = [jd["state"] for jd in joints]

    # Box2D stops an island's position iterations once its contacts are within 3 slops and its
    # joints within their slops. Islands: the arm (joints, link-wall contacts), the ball (its
    # wall contacts), one island when the ball touches a link.
    merged = touching[4] | touching[5]
    kind_of = [kind for kind, _ in slots]

    def position_iteration(_, carry):
        pos, ang, ball_done, arm_done = list(carry[0]), list(carry[1]), carry[2], carry[3]
        active = [~ball_done if kd == "wall" else ~arm_done if kd == "corner" else ~(ball_done | arm_done) for kd in kind_of]
        seps = _contact_position_pass(p, slots, contacts, pos, ang, inv_m, inv_i, BAUMGARTE, active)
        joints_ok = _joint_position_pass(p, pos, ang, states, inv_m, inv_i, ~arm_done)
        min_sep = lambda kd: jnp.min(jnp.stack([sp for sp, k in zip(seps, kind_of) if k == kd]))
        ball_ok, link_ok, corner_ok = (min_sep(kd) >= -3.0 * LINEAR_SLOP for kd in ("wall", "link", "corner"))
        arm_ok = corner_ok & joints_ok
        all_ok = ball_ok & link_ok & arm_ok
        ball_done = ball_done | jnp.where(merged, all_ok, ball_ok)
        arm_done = arm_done | jnp.where(merged, all_ok, arm_ok)
        return pos, ang, ball_done, arm_done

    pos, ang, _, _ = jax.lax.fori_loop(0, p.position_iterations, position_iteration, (pos, ang, jnp.bool_(False), jnp.bool_(False)), unroll=p.solver_unroll)
    pos, ang = list(pos), list(ang)
    if p.ball_toi:
        pos, ang, vel, w = _ball_toi(p, start, pos, ang, vel, w, inv_m, inv_i)
    return TableState(
        ball=pos[0], velocity=vel[0], spin=w[0],
        joints=jnp.stack([ang[1], ang[2] - ang[1]]),
        joint_speeds=jnp.stack([w[1], w[2] - w[1]]),
        link_pos=jnp.stack([pos[1], pos[2]]), link_angle=jnp.stack([ang[1], ang[2]]),
        link_vel=jnp.stack([vel[1], vel[2]]), link_spin=jnp.stack([w[1], w[2]]),
        impulses=jnp.stack([jnp.stack(i) for i in imps]), touching=touching,
        joint_impulse=jnp.stack(jimp), motor_impulse=jnp.stack(jmot), limit_state=jnp.stack(states),
    )


def _ball_toi(p: TableParams, start, pos, ang, vel, w, inv_m, inv_i):
    """The ball's continuous collision (Box2D's SolveTOI for a bullet), one event per step.

    Over the step's sweep (linear in centre and angle, start to end) find the first time the
    ball's core distance to a wall or a link falls to the TOI target (total radius - 3 slops);
    move the ball (and that link) back to it, push them apart (TOI Baumgarte 0.75), solve the
    ball's contacts with restitution and friction, the link as a free body (a TOI island holds no
    joints: the joint pulls the link back in the next step), and integrate the rest of the step.
    """
    r_tot = p.ball_radius + p.skin_radius
    target = max(LINEAR_SLOP, r_tot - 3.0 * LINEAR_SLOP)
    tol = 0.25 * LINEAR_SLOP
    lerp = lambda a, b, t: a + t * (b - a)
    (pos0, ang0) = start

    def core_distance(k, t):
        ball = lerp(pos0[0], pos[0], t)
        if k < 4:
            return _dot(jnp.asarray(WALL_NORMALS[k], jnp.float32), ball) + p.inner
        b = k - 3
        return _ball_link_distance(p, ball, lerp(pos0[b], pos[b], t), lerp(ang0[b], ang[b], t), k - 4) + r_tot

    alphas = []
    for k in range(6):
        d0, d1 = core_distance(k, 0.0), core_distance(k, 1.0)
        if k < 4:  # a static wall: the distance is linear in time
            a = jnp.clip((d0 - target) / jnp.where(d0 - d1 > 1e-9, d0 - d1, 1.0), 0.0, 1.0)
        else:
            def bisect(_, bounds, k=k):
                lo, hi = bounds
                mid = 0.5 * (lo + hi)
                below = core_distance(k, mid) < target
                return jnp.where(below, lo, mid), jnp.where(below, mid, hi)

            a = jax.lax.fori_loop(0, p.toi_bisections, bisect, (jnp.float32(0.0), jnp.float32(1.0)))[1]
        a = jnp.where(d0 < target + tol, 0.0, a)
        alphas.append(jnp.where(d1 < target + tol, a, 1.0))
    alphas = jnp.stack(alphas)
    k_min = jnp.argmin(alphas)
    alpha = alphas[k_min]
    event = alpha < 1.0 - 1e-6
    # The TOI pair (the ball and, for a link event, that link) moves back to the time of
    # impact. A link that the ball touches there joins the island too (the ball is a bullet):
    # it is moved back as well and takes part, free, in the velocity solve.
    partner = [jnp.bool_(False), k_min == 4, k_min == 5]
    tpos, tang = [lerp(pos0[0], pos[0], alpha)], [ang[0]]
    island = [jnp.bool_(True)]
    for b in (1, 2):
        bp, ba = lerp(pos0[b], pos[b], alpha), lerp(ang0[b], ang[b], alpha)
        touches = _ball_link_distance(p, tpos[0], bp, ba, b - 1) < 0.0
        island.append(partner[b] | touches)
        tpos.append(jnp.where(island[b], bp, pos[b]))
        tang.append(jnp.where(island[b], ba, ang[b]))
    free = [jnp.float32(1.0)] + [island[b].astype(jnp.float32) for b in (1, 2)]
    toi = [jnp.float32(1.0)] + [partner[b].astype(jnp.float32) for b in (1, 2)]
    m = [inv_m[b] * free[b] for b in range(3)]
    i_ = [inv_i[b] * free[b] for b in range(3)]
    pm = [inv_m[b] * toi[b] for b in range(3)]
    pi = [inv_i[b] * toi[b] for b in range(3)]
    slots = _slot_list(p)[:6]
    contacts = _collide(p, tpos, tang)[:6]
    for c in contacts:
        c["touching"] = c["sep"] < 0.0

    def position_iteration(_, carry):
        tp, ta, done = list(carry[0]), list(carry[1]), carry[2]
        # Only the TOI pair moves here (Box2D's SolveTOIPositionConstraints), and it stops at a
        # separation of -1.5 slops.
        seps = _contact_position_pass(p, slots, contacts, tp, ta, pm, pi, TOI_BAUMGARTE, [~done] * 6)
        return tp, ta, done | (jnp.min(jnp.stack(seps)) >= -1.5 * LINEAR_SLOP)

    tpos, tang, _ = jax.lax.fori_loop(0, p.toi_position_iterations, position_iteration, (tpos, tang, jnp.bool_(False)), unroll=p.solver_unroll)
    tpos, tang = list(tpos), list(tang)
    tvel, tw = list(vel), list(w)
    setup = _contact_setup(p, contacts, slots, tpos, tvel, tw, m, i_)

    def velocity_iteration(_, carry):
        tv, tw_, imps = list(carry[0]), list(carry[1]), list(carry[2])
        imps = _contact_velocity_pass(setup, tv, tw_, imps, m, i_)
        return tv, tw_, imps

    zero = jnp.float32(0.0)
    tvel, tw, _ = jax.lax.fori_loop(0, p.toi_velocity_iterations, velocity_iteration, (tvel, tw, [(zero, zero)] * 6), unroll=p.solver_unroll)
    h = (1.0 - alpha) * p.dt
    tpos = [tpos[b] + h * free[b] * tvel[b] for b in range(3)]
    tang = [tang[b] + h * free[b] * tw[b] for b in range(3)]
    pick = lambda a, b: [jnp.where(event, x, y) for x, y in zip(a, b)]
    return pick(tpos, pos), pick(tang, ang), pick(tvel, vel), pick(tw, w)


#: The TableParams an environment exposes as its own parameters (`--set env.arm=dynamic`).
CHOICES = ("wall_material", "link_geometry", "skin", "arm", "link_impacts")


def with_choices(base: TableParams, env) -> TableParams:
    """`base` with the environment's choices of CHOICES (validated by TableParams)."""
    return dataclasses.replace(base, **{name: getattr(env, name) for name in CHOICES})
