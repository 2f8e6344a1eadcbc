"""The fused Curling and Billiard rollouts: the table's whole episode in one Pallas call (issue #16).

This module owns the table's `Model` for `envs.kernels.launch` (one Triton program per block of
genomes, a `fori_loop` over the steps, as for HardMaze) and the vector form of the kinematic
arm's step. On a GPU the jnp rollout of Curling is many tiny kernels per time step (the contact
solver's passes over six shapes, twice, and the projections); here every quantity of one robot
is a [block] vector and every 2-vector a pair of them (`V`), so the step is plain elementwise
arithmetic that Triton keeps in registers. `step` follows `envs.table._kinematic_step` operation
for operation (the same sums in the same order, the argmax of the projection as a first-maximum
scan), so the kernel agrees with the jnp rollout to float rounding; the jnp rollout stays the
reference and the CPU path. Supported: Curling with its 6-...-2 `MLPController` and Billiard with
either of its open-loop DMPs (`PolynomialDMP`, `TaxonsDMP`: the same sums of powers of the
cosine of the time) and its end when the ball enters a hole (a finished episode stands still and
stops counting steps, as `envs.base.rollout` does), each on the kinematic arm with either
`link_impacts` and any wall material, link geometry and skin, with or without render states (the
ball and the joints at the sample steps). The dynamic arm, other controllers and subclasses that
change the step, senses or end fall back to the jnp rollout (`supported`).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import table
from envs.base import Rollout
from envs.controllers import MLPController, PolynomialDMP, TaxonsDMP
from envs.kernels import launch, mlp, rollout_of, start_state, start_vector


def supported(env) -> bool:
    """Whether the fused kernel implements `env`: on the kinematic arm with the table's own step
    and observation, a Curling (no early end) with an `MLPController` from the 6 table inputs to
    the 2 joint speeds, or a Billiard (its hole ending) with a 2-joint `PolynomialDMP` or
    `TaxonsDMP`."""
    from envs.billiard import Billiard
    from envs.curling import Curling

    if not isinstance(env, Curling) or env.params.arm != "kinematic":
        return False
    if not all(getattr(type(env), f) is getattr(Curling, f) for f in ("step", "observe", "reset")):
        return False
    ctrl = env.controller
    if isinstance(env, Billiard):
        return (type(env).done is Billiard.done and env.can_terminate and isinstance(ctrl, (PolynomialDMP, TaxonsDMP))
                and ctrl.n_joints == 2 and ctrl.horizon == env.episode_length)
    return (type(env).done is Curling.done and not env.can_terminate and isinstance(ctrl, MLPController)
            and ctrl.layer_sizes[0] == 6 and ctrl.layer_sizes[-1] == 2)


def dmp(controller: PolynomialDMP | TaxonsDMP, weights: list, t) -> list:
    """The DMP's joint speeds at step t (an int32 scalar) from the genome as a list of [block]
    vectors: `PolynomialDMP.__call__` and `TaxonsDMP.__call__`, each sum of w_i x^i added from
    i = 0 up."""
    tn = jnp.asarray(t, jnp.float32) / controller.horizon
    n = controller.degree + 1
    out = []
    for j in range(controller.n_joints):
        if isinstance(controller, TaxonsDMP):
            first, x = j * (n + 1), jnp.cos(tn / weights[j * (n + 1) + n])
        else:
            first, x = j * n, jnp.cos(tn)
        acc = weights[first] * x ** np.float32(0.0)
        for i in range(1, n):
            acc = acc + weights[first + i] * x ** np.float32(i)
        if isinstance(controller, TaxonsDMP):
            acc = jnp.where(tn / 500.0 <= weights[-1], acc, 0.0)
        out.append(acc)
    return out


class V(NamedTuple):
    """A 2-vector of [block] vectors (or scalars), with what the step needs of vector algebra."""

    x: Any
    y: Any

    def __add__(self, o: V) -> V:
        return V(self.x + o.x, self.y + o.y)

    def __sub__(self, o: V) -> V:
        return V(self.x - o.x, self.y - o.y)

    def scale(self, a) -> V:
        """a * self (a on the left, as the jnp code writes it)."""
        return V(a * self.x, a * self.y)

    def div(self, a) -> V:
        return V(self.x / a, self.y / a)

    def dot(self, o: V):
        return self.x * o.x + self.y * o.y

    def perp(self) -> V:
        """(-y, x): the vector turned a quarter counter-clockwise."""
        return V(-self.y, self.x)


def _where(c, a: V, b: V) -> V:
    return V(jnp.where(c, a.x, b.x), jnp.where(c, a.y, b.y))


def _direction(angle) -> V:
    return V(-jnp.sin(angle), jnp.cos(angle))


class Arm(NamedTuple):
    """`table.ArmPose` as vectors: per link its joint, the ends of its box axis, its unit axis
    and angular speed, and the elbow's velocity."""

    joint: tuple[V, V]
    start: tuple[V, V]
    end: tuple[V, V]
    axis: tuple[V, V]
    omega: tuple[Any, Any]
    elbow_velocity: V


def _boxes(p: table.TableParams, q0, q1) -> tuple[tuple[V, V], tuple[V, V], tuple[V, V]]:
    """`table.link_boxes`: each link's joint and the two ends of its box axis."""
    base = V(np.float32(p.base[0]), np.float32(p.base[1]))
    u0, u1 = _direction(q0), _direction(q0 + q1)
    elbow = base + u0.scale(p.link_lengths[0])
    s1 = p.link1_start
    return (base, elbow), (base, elbow + u1.scale(s1)), (elbow, elbow + u1.scale(s1 + p.link_lengths[1]))


def _arm(p: table.TableParams, q0, q1, qd0, qd1) -> Arm:
    """`table.arm_pose` (plus each link's axis, which `shape_contact` recomputes the same way)."""
    joint, start, end = _boxes(p, q0, q1)
    axis = tuple((end[i] - start[i]).div(p.link_lengths[i]) for i in range(2))
    omega = (qd0, qd0 + qd1)
    return Arm(joint, start, end, axis, omega, (joint[1] - joint[0]).perp().scale(omega[0]))


def _in_walls(p: table.TableParams, q0, q1):
    """`table.arm_in_walls`: whether a link's box (and skin) crosses a wall's face."""
    _, start, end = _boxes(p, q0, q1)
    limit = p.inner - 2 * p.skin_radius
    out = jnp.zeros(jnp.shape(q0), bool)
    for i in range(2):
        a, b = start[i], end[i]
        axis = (b - a).div(p.link_lengths[i])
        across = axis.perp().scale(0.5 * p.link_width)
        for e in ([b] if i == 0 else [a, b]):
            for corner in (e + across, e + across.scale(-1.0)):
                out = out | (jnp.abs(corner.x) > limit) | (jnp.abs(corner.y) > limit)
    return out


WALL_NORMALS = tuple(V(np.float32(n[0]), np.float32(n[1])) for n in table.WALL_NORMALS)


def _contacts(p: table.TableParams, ball: V, arm: Arm) -> tuple[list[V], list, list[V]]:
    """`table._contacts`: the six shapes' outward normals, distances and velocities at the
    closest point. A wall's distance is inner + ball . n, which for an axis normal is exactly
    inner +- the coordinate (the dot's other term is +-0)."""
    zero = V(np.float32(0.0), np.float32(0.0))
    normals, dists, velocities = [], [], []
    for n in WALL_NORMALS:
        normals.append(n)
        dists.append(p.inner + ball.dot(n))
        velocities.append(zero)
    for i in range(2):
        a, b, axis = arm.start[i], arm.end[i], arm.axis[i]
        across = axis.perp()
        centre = (a + b).scale(0.5)
        rel = ball - centre
        u, v = rel.dot(axis), rel.dot(across)
        half_l, half_w = 0.5 * p.link_lengths[i], 0.5 * p.link_width
        cu, cv = jnp.clip(u, -half_l, half_l), jnp.clip(v, -half_w, half_w)
        closest = centre + axis.scale(cu) + across.scale(cv)
        off = ball - closest
        d = jnp.sqrt(jnp.maximum(off.dot(off), 1e-12))
        side = jnp.where(v >= 0, 1.0, -1.0)
        normals.append(_where(d > 1e-6, off.div(d), across.scale(side)))
        dists.append(d)
        spin = (closest - arm.joint[i]).perp().scale(arm.omega[i])
        velocities.append(spin if i == 0 else arm.elbow_velocity + spin)
    return normals, dists, velocities


def _first_max(values: list) -> Any:
    """jnp.argmax over a list of [block] vectors: the index of the first largest."""
    best, index = values[0], jnp.zeros(jnp.shape(values[0]), jnp.int32)
    for k in range(1, len(values)):
        take = values[k] > best
        best, index = jnp.where(take, values[k], best), jnp.where(take, k, index)
    return index


def _pick(index, items: list) -> Any:
    """items[index] per lane (items: vectors or `V`s)."""
    out = items[0]
    for k in range(1, len(items)):
        hit = index == k
        out = _where(hit, items[k], out) if isinstance(out, V) else jnp.where(hit, items[k], out)
    return out


def _project(p: table.TableParams, ball: V, arm: Arm) -> V:
    """`table._project`: the ball moved out of the two deepest overlaps at once (Cramer's rule),
    `solver_iterations` times."""
    for _ in range(p.solver_iterations):
        normals, dists, _ = _contacts(p, ball, arm)
        depth = [p.ball_radius + p.skin_radius - d for d in dists]
        i = _first_max(depth)
        j = _first_max([jnp.where(i == k, -jnp.inf, depth[k]) for k in range(6)])
        ni, nj, di, dj = _pick(i, normals), _pick(j, normals), _pick(i, depth), _pick(j, depth)
        det = ni.x * nj.y - ni.y * nj.x
        both = (dj > 0) & (jnp.abs(det) > 1e-3)
        safe = jnp.where(both, det, 1.0)
        delta2 = V(di * nj.y - dj * ni.y, ni.x * dj - nj.x * di).div(safe)
        delta = _where(both, delta2, ni.scale(jnp.maximum(di, 0.0)))
        zero = jnp.zeros(jnp.shape(di), jnp.float32)
        ball = ball + _where(di > 0, delta, V(zero, zero))
    return ball


def _impact_masses(p: table.TableParams, ball: V, arm: Arm, fresh: tuple) -> list:
    """`table._impact_masses` for the two links: (normal, tangent) effective masses, inf unless
    the link strikes afresh (then its free-body mass at the contact point)."""
    normals, _, _ = _contacts(p, ball, arm)
    inv_m, inv_i = table._masses(p)
    offsets = table._link_centre_offsets(p)
    out = []
    for i in range(2):
        n = normals[4 + i]
        t = n.perp()
        centre = arm.joint[i] + arm.axis[i].scale(offsets[i])
        rc = ball - n.scale(p.ball_radius) - centre
        cross = lambda d: rc.x * d.y - rc.y * d.x
        inv = [inv_m[1 + i] + inv_i[1 + i] * cross(d) ** 2 for d in (n, t)]
        out.append([jnp.where(fresh[i], 1.0 / v, jnp.inf) for v in inv])
    return out


def _solve(p: table.TableParams, ball: V, velocity: V, spin, arm: Arm, link_masses=None):
    """`table._solve_contacts`: sequential impulses (restitution, friction) on every touching
    shape, `solver_iterations` passes, then the projection. `link_masses`: the links'
    `_impact_masses` (None: all shapes immovable)."""
    r, m = p.ball_radius, p.ball_mass
    inertia = 0.5 * m * r * r
    normals, dists, shape_velocities = _contacts(p, ball, arm)
    inf = jnp.float32(jnp.inf)  # the walls' masses, as in table._impact_masses
    m_n, m_t = table.reduced_masses(p, None if link_masses is None else [[inf, inf]] * 4 + link_masses)
    for _ in range(p.solver_iterations):
        for k in range(6):
            friction, restitution = table._materials(p, "wall" if k < 4 else "link")
            n, touching = normals[k], dists[k] < r + p.skin_radius
            r_c = n.scale(-r)
            v_rel = velocity + r_c.perp().scale(spin) - shape_velocities[k]
            vn = v_rel.dot(n)
            e = jnp.where(-vn > table.VELOCITY_THRESHOLD, restitution, 0.0)
            jn = jnp.where(touching & (vn < 0), -(1.0 + e) * vn * m_n[k], 0.0)
            t = n.perp()
            vt = v_rel.dot(t)
            jt = jnp.clip(-vt * m_t[k], -friction * jn, friction * jn)
            velocity = velocity + (n.scale(jn) + t.scale(jt)).div(m)
            spin = spin - r * jt / inertia
    return _project(p, ball, arm), velocity, spin


def _clear(p: table.TableParams, ball: V, arm: Arm):
    """Whether the ball overlaps no shape (`_kinematic_step`'s `clear`)."""
    _, dists, _ = _contacts(p, ball, arm)
    ok = dists[0] >= p.ball_radius + p.skin_radius - 1e-4
    for d in dists[1:]:
        ok = ok & (d >= p.ball_radius + p.skin_radius - 1e-4)
    return ok


def kinematic_step(p: table.TableParams, c: dict, a0, a1) -> dict:
    """`table._kinematic_step` on a carry of [block] vectors (`TableModel.init`'s keys) for the
    actions (a0, a1)."""
    velocity = V(c["vx"], c["vy"]).div(1.0 + p.dt * p.linear_damping)
    spin = c["spin"] / (1.0 + p.dt * p.angular_damping)
    # table.move_arm
    q = (c["q0"], c["q1"])
    new = []
    for i, action in enumerate((a0, a1)):
        lim = math.inf if p.joint_limits[i] is None else p.joint_limits[i]
        v = q[i] + jnp.clip(action, -1.0, 1.0) * p.max_joint_speed * p.dt
        new.append(jnp.clip(v, np.float32(-lim), np.float32(lim)))
    blocked = _in_walls(p, *new)
    q0, q1 = (jnp.where(blocked, q[i], new[i]) for i in range(2))
    qd0, qd1 = (q0 - q[0]) / p.dt, (q1 - q[1]) / p.dt
    old_ball = V(c["bx"], c["by"])
    ball = old_ball + velocity.scale(p.dt)

    zero = jnp.zeros(jnp.shape(q0), jnp.float32)
    moving, resting = _arm(p, q0, q1, qd0, qd1), _arm(p, q[0], q[1], zero, zero)
    link_masses = None
    if p.link_impacts == "free_link":
        start = _arm(p, q[0], q[1], c["qd0"], c["qd1"])
        reach = p.ball_radius + p.skin_radius
        was, now = _contacts(p, old_ball, start)[1][4:], _contacts(p, ball, moving)[1][4:]
        fresh = [(was[i] >= reach) & (now[i] < reach - 3.0 * table.LINEAR_SLOP) for i in range(2)]
        link_masses = _impact_masses(p, ball, moving, fresh)
    moved = _solve(p, ball, velocity, spin, moving, link_masses)
    held = _solve(p, ball, velocity, spin, resting)
    arm_free, ball_free = _clear(p, moved[0], moving), _clear(p, held[0], resting)
    pick = lambda a, b, s: jnp.where(arm_free, a, jnp.where(ball_free, b, s))
    (mb, mv, ms), (hb, hv, hs) = moved, held
    return {"bx": pick(mb.x, hb.x, c["bx"]), "by": pick(mb.y, hb.y, c["by"]),
            "vx": pick(mv.x, hv.x, hv.x), "vy": pick(mv.y, hv.y, hv.y), "spin": pick(ms, hs, hs),
            "q0": jnp.where(arm_free, q0, q[0]), "q1": jnp.where(arm_free, q1, q[1]),
            "qd0": jnp.where(arm_free, qd0, 0.0), "qd1": jnp.where(arm_free, qd1, 0.0)}


_FIELDS = ("bx", "by", "vx", "vy", "spin", "q0", "q1", "qd0", "qd1")


@dataclasses.dataclass(frozen=True, eq=False)
class TableModel:
    """Curling's or Billiard's episode; the carry is a dict of [block] vectors: the ball's
    position, velocity and spin, the joint angles and speeds (`_FIELDS`), and the steps taken
    (int32; the one final row)."""

    env: Any
    #: Whether a sample step also records the joint angles (with the ball: the render state).
    with_render: bool = False
    final_rows: ClassVar[int] = 1

    def arrays(self) -> dict[str, np.ndarray]:
        return {}  # the table's walls and arm are constants of the step

    def init(self, block: int) -> dict:
        s = start_state(self.env)
        values = (s.ball[0], s.ball[1], s.velocity[0], s.velocity[1], s.spin, s.joints[0], s.joints[1],
                  s.joint_speeds[0], s.joint_speeds[1])
        return {k: start_vector(v, block) for k, v in zip(_FIELDS, values)} | {"steps": start_vector(0, block)}

    def position(self, carry: dict) -> tuple[jax.Array, jax.Array]:
        return carry["bx"], carry["by"]

    def step(self, c: dict, weights: list[jax.Array], refs: dict, t: jax.Array) -> dict:
        env, ctrl = self.env, self.env.controller
        if isinstance(ctrl, MLPController):
            a0, a1 = mlp(ctrl, weights, [c[k] for k in ("bx", "by", "q0", "q1", "qd0", "qd1")])  # table_observation
        else:
            a0, a1 = dmp(ctrl, weights, t)
        new = kinematic_step(env.params, c, a0, a1)
        if not env.can_terminate:
            return new | {"steps": c["steps"] + 1}
        # Billiard.done on the state before the step: the ball's centre in a hole
        finished = jnp.zeros(jnp.shape(c["bx"]), bool)
        for (hx, hy), radius in zip(np.asarray(env.reward_centers).tolist(), np.asarray(env.reward_radii).tolist()):
            dx, dy = c["bx"] - np.float32(hx), c["by"] - np.float32(hy)
            finished = finished | (jnp.sqrt(dx * dx + dy * dy) <= np.float32(radius))
        new = {k: jnp.where(finished, c[k], new[k]) for k in _FIELDS}
        return new | {"steps": c["steps"] + jnp.where(finished, 0, 1)}

    def record(self, carry: dict) -> list[jax.Array]:
        return [carry[k] for k in (("bx", "by", "q0", "q1") if self.with_render else ("bx", "by"))]

    def final(self, carry: dict) -> list[jax.Array]:
        return [carry["steps"]]


def table_rollout_pallas(env, genomes, indices: tuple[int, ...], with_render: bool = False,
                           interpret: bool = False, block: int | None = None, num_warps: int | None = None,
                           debug: bool = False) -> Rollout:
    """The fused rollout of a batch of genomes (B, genome_size) on a supported Curling or Billiard
    (`supported`): the Rollout `envs.base.evaluate(env, genomes, indices=indices,
    with_render=with_render)` returns (signature None), from one Pallas call
    (`envs.kernels.launch` documents the other arguments)."""
    if not supported(env):
        raise ValueError(f"the fused table rollout supports Curling (its MLP controller) and Billiard (its DMPs) "
                         f"with arm='kinematic' only, not {env!r}")
    x, y, sampled, final_rows = launch(TableModel(env, with_render), genomes, indices, f"{env.name}_rollout",
                              interpret=interpret, block=block, num_warps=num_warps, debug=debug)
    # Outcomes through the env's own functions, on states that carry the ball (and the joints).
    state = lambda r: table.table_state(env.params, r[:2], joints=r[2:4] if r.shape[0] >= 4 else (0.0, 0.0))
    final = jax.vmap(state)(jnp.stack([x, y], -1))
    return rollout_of(env, final, jax.vmap(jax.vmap(state))(sampled), with_render, steps=final_rows[0])
