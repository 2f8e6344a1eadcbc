"""Curling and Billiard (envs/table.py physics) against hand-computed Box2D rules and an
independent numpy model of the arm's geometry."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import evaluate, make_env, table

DT = 1.0 / 60.0


@pytest.fixture(scope="module")
def curling():
    return make_env("curling")


@pytest.fixture(scope="module")
def billiard():
    return make_env("billiard")


@pytest.fixture(scope="module")
def curling_step(curling):
    return jax.jit(curling.step)


CURLING_TABLE = table.TableParams()


def state(ball, velocity=(0.0, 0.0), joints=(0.0, 0.0), spin=0.0):
    return table.table_state(CURLING_TABLE, ball, velocity=velocity, spin=spin, joints=joints)


ARM_AWAY = (0.4 * math.pi, 0.0)  # arm rotated clockwise against its limit, lying low on the right


def arm_points_np(joints, base=(0.0, -1.5), lengths=(1.0, 1.0), start1=-0.1):
    """Base, elbow, and link 1's box ends (it starts 0.1 behind the elbow: AUDIT #17)."""
    a0, a1 = joints[0], joints[0] + joints[1]
    b = np.array(base)
    u1 = np.array([-np.sin(a1), np.cos(a1)])
    e = b + lengths[0] * np.array([-np.sin(a0), np.cos(a0)])
    return b, e, e + start1 * u1, e + (start1 + lengths[1]) * u1


def dist_to_link(p, a, b, half_width):
    """Distance from p to the rectangle around segment a-b (numpy, brute-force frame change)."""
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-u[1], u[0]])
    rel = p - (a + b) / 2
    du = max(abs(rel @ u) - np.linalg.norm(b - a) / 2, 0.0)
    dv = max(abs(rel @ n) - half_width, 0.0)
    return math.hypot(du, dv)


def test_genome_sizes(curling, billiard):
    assert curling.controller.genome_size == 94
    assert billiard.controller.genome_size == 12


def test_free_ball_decays_exactly_by_the_damping_law(curling, curling_step):
    s = state((-0.5, 0.2), velocity=(0.3, 0.2), joints=ARM_AWAY)
    speeds = []
    for _ in range(40):
        s = curling_step(s, jnp.zeros(2))
        speeds.append(float(jnp.linalg.norm(s.velocity)))
    v0 = math.hypot(0.3, 0.2)
    want = [v0 / (1 + DT * 1.1) ** (i + 1) for i in range(40)]
    np.testing.assert_allclose(speeds, want, rtol=1e-5)
    # and the position integrates the damped velocity (semi-implicit Euler, Box2D's order)
    x = -0.5 + sum(0.3 / (1 + DT * 1.1) ** (i + 1) * DT for i in range(40))
    assert float(s.ball[0]) == pytest.approx(x, abs=1e-5)


INNER = 1.45 - 0.01 - 0.15  # the walls' faces, their 0.01 skin, the ball's radius


def test_wall_bounce_keeps_09_of_the_normal_speed(curling, curling_step):
    """Ball restitution 0.9, wall 0 (pybox2d's default fixture): Box2D's max is 0.9."""
    inner = INNER
    s = state((inner - 0.02, 0.0), velocity=(3.0, 0.0), joints=ARM_AWAY)
    s1 = curling_step(s, jnp.zeros(2))
    incoming = 3.0 / (1 + DT * 1.1)
    assert float(s1.velocity[0]) == pytest.approx(-0.9 * incoming, rel=1e-5)
    assert float(s1.ball[0]) <= inner + 1e-6  # projected out of the wall
    assert abs(float(s1.velocity[1])) < 1e-6 and abs(float(s1.spin)) < 1e-4


def test_slow_impacts_do_not_bounce(curling, curling_step):
    inner = INNER
    s = state((inner - 0.005, 0.0), velocity=(0.5, 0.0), joints=ARM_AWAY)
    s1 = curling_step(s, jnp.zeros(2))
    assert abs(float(s1.velocity[0])) < 1e-6  # Box2D: below 1 m/s the contact is inelastic


def test_oblique_bounce_obeys_coulomb_friction_and_spins_the_ball(curling, curling_step):
    inner = INNER
    s = state((0.0, inner - 0.02), velocity=(2.0, 3.0), joints=ARM_AWAY)
    s1 = curling_step(s, jnp.zeros(2))
    damp = 1 / (1 + DT * 1.1)
    dvn = float(s1.velocity[1]) - 3.0 * damp
    dvt = float(s1.velocity[0]) - 2.0 * damp
    assert float(s1.velocity[1]) == pytest.approx(-0.9 * 3.0 * damp, rel=1e-4)
    mu = math.sqrt(0.9 * 0.2)  # ball 0.9, wall 0.2 (Box2D's default fixture)
    assert dvt < 0 and abs(dvt) <= mu * abs(dvn) + 1e-6  # friction opposes sliding, bounded by mu
    assert float(s1.spin) != 0.0
    # rolling at the rim cannot exceed sticking: tangential contact speed keeps its sign or stops
    vt_contact = float(s1.velocity[0]) + float(s1.spin) * 0.15
    assert vt_contact >= -1e-5


@pytest.fixture(scope="module")
def random_rollouts(curling):
    rng = np.random.default_rng(0)
    genomes = rng.normal(size=(24, 94)).astype(np.float32) * 2
    f = jax.jit(lambda g: evaluate(curling, g, n_samples=curling.episode_length, with_render=True))
    return jax.tree.map(np.asarray, f(jnp.asarray(genomes)))


def test_ball_never_overlaps_a_wall_or_a_link_and_joint_limits_hold(random_rollouts):
    rs = random_rollouts.render_states.reshape(-1, 4)
    ball, joints = rs[:, :2], rs[:, 2:]
    assert np.all(np.abs(ball) <= INNER + 1e-5)
    assert np.all(np.abs(joints[:, 0]) <= 0.4 * math.pi + 1e-5)
    assert np.all(np.abs(joints[:, 1]) <= 0.9 * math.pi + 1e-5)
    worst = np.inf
    for p, q in zip(ball, joints):
        b, e, s1, t1 = arm_points_np(q)
        worst = min(worst, dist_to_link(p, b, e, 0.05), dist_to_link(p, s1, t1, 0.05))
    assert worst >= 0.16 - 1e-3, worst  # ball radius and the links' skin
    # the arm itself stays on the table: every link corner inside the walls' inner faces
    # (link 0's base end is jointed to the bottom wall)
    for q in joints[::7]:
        b, e, s1, t1 = arm_points_np(q)
        for i, (a, c) in enumerate([(b, e), (s1, t1)]):
            u = (c - a) / np.linalg.norm(c - a)
            n = 0.05 * np.array([-u[1], u[0]])
            corners = [c + n, c - n] + ([] if i == 0 else [a + n, a - n])
            assert np.all(np.abs(np.array(corners)) <= 1.45 + 1e-5)
    # the arm really did touch the ball in these rollouts (the check is not vacuous)
    moved = np.linalg.norm(random_rollouts.descriptor - np.array([-0.5, 0.2]), axis=1) > 0.05
    assert moved.sum() >= 3


def test_scripted_sweep_moves_the_ball_without_tunnelling(curling, curling_step):
    """The link tip at the arm's top speed (both joints at 1 rad/s, about 3 m/s at the tip)
    meets the ball: the ball is pushed, and stays on the same side of the link throughout."""
    s = state((-0.9, 0.05), joints=(0.0, 0.0))
    side0 = None
    for _ in range(90):
        s = curling_step(s, jnp.array([1.0, 1.0]))  # counter-clockwise sweep, towards the ball
        b, e, s1, t = arm_points_np(np.asarray(s.joints))
        p = np.asarray(s.ball)
        cross2 = lambda u, v: u[0] * v[1] - u[1] * v[0]
        cross = cross2(t - e, p - e) if np.linalg.norm(p - e) < np.linalg.norm(p - b) else cross2(e - b, p - b)
        side0 = np.sign(cross) if side0 is None else side0
        assert np.sign(cross) == side0
        assert dist_to_link(p, b, e, 0.05) >= 0.16 - 1e-3 and dist_to_link(p, s1, t, 0.05) >= 0.16 - 1e-3
    assert np.linalg.norm(np.asarray(s.ball) - np.array([-0.9, 0.05])) > 0.2


def test_final_point_reward(curling):
    for point, want_area in [((0.8, 0.8), 0), ((0.8, 1.0), 0), ((0.8, -0.8), 1), ((0.85, -0.9), 1), ((0.0, 0.0), -1)]:
        r, a = curling.reward(state(point))
        centre, radius = ([0.8, 0.8], 0.4) if want_area == 0 else ([0.8, -0.8], 0.2)
        d = math.dist(point, centre)
        assert int(a) == want_area
        assert float(r) == pytest.approx((radius - d) / radius if want_area >= 0 else 0.0, abs=1e-6)


def test_observation_layout(curling):
    s = state((0.1, -0.2), joints=(0.3, -0.4))
    np.testing.assert_allclose(np.asarray(curling.observe(s)), [0.1, -0.2, 0.3, -0.4, 0.0, 0.0], atol=1e-7)


def test_velocity_control_and_limits():
    p = table.TableParams()
    q, speed = table.move_arm(p, jnp.array([0.0, 0.0]), jnp.array([0.5, -3.0]))
    np.testing.assert_allclose(np.asarray(q), [0.5 * DT, -1.0 * DT], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(speed), [0.5, -1.0], rtol=1e-5)
    q, speed = table.move_arm(p, jnp.array([0.4 * math.pi, 0.0]), jnp.array([1.0, 0.0]))
    assert float(q[0]) == pytest.approx(0.4 * math.pi) and abs(float(speed[0])) < 1e-4


def test_determinism(curling):
    g = jax.random.normal(jax.random.key(3), (4, 94)) * 2
    f = jax.jit(lambda g: evaluate(curling, g).descriptor)
    np.testing.assert_array_equal(np.asarray(f(g)), np.asarray(f(g)))
    np.testing.assert_array_equal(np.asarray(f(g))[2], np.asarray(f(g[2:3]))[0])


def test_curling_render_shows_arm_ball_goals_and_walls(curling):
    img = np.asarray(curling.render(jnp.array([-0.5, 0.2, 0.0, 0.0])))
    assert img.shape == (64, 64, 3) and img.min() >= 0 and img.max() <= 1
    px = lambda x, y: img[int((1.5 - y) / 3 * 64), int((x + 1.5) / 3 * 64)]
    np.testing.assert_allclose(px(-0.5, 0.2), [0, 0, 1], atol=0.02)  # ball
    np.testing.assert_allclose(px(0.8, 0.8), [1, 0, 0], atol=0.02)  # goal
    np.testing.assert_allclose(px(0.0, -0.3), [100 / 255] * 3, atol=0.1)  # arm (link 0)
    np.testing.assert_allclose(img[0, 32], [150 / 255] * 3, atol=0.02)  # top wall
    np.testing.assert_allclose(px(-1.0, -1.0), [1, 1, 1], atol=0.02)  # free table


def test_billiard_dmp_matches_formula_and_frames_hide_the_arm(billiard):
    ctrl = billiard.controller
    g = np.random.default_rng(1).normal(size=12).astype(np.float32)
    for t in (0, 10, 150, 299):
        x = math.cos(t / 300)
        want = [sum(g[j * 6 + i] * x**i for i in range(6)) for j in range(2)]
        np.testing.assert_allclose(np.asarray(ctrl(ctrl.decode(jnp.asarray(g)), None, t)), want, rtol=1e-5)
    img = np.asarray(billiard.render(jnp.array([-0.5, 0.2, 0.0, 0.0])))
    grey_arm = np.all(np.abs(img - 100 / 255) < 0.05, axis=-1)
    assert not grey_arm.any()


def test_billiard_episode_ends_in_a_hole(billiard):
    inside = state((-1.25, 1.2))
    assert bool(billiard.done(inside)) and not bool(billiard.done(state((-0.5, 0.2))))
    r, a = billiard.reward(inside)
    assert int(a) == 0 and float(r) == pytest.approx((0.4 - math.dist((-1.25, 1.2), (-1.5, 1.5))) / 0.4, rel=1e-5)


def test_descriptors_inside_bounds(random_rollouts, billiard):
    assert np.all(np.abs(random_rollouts.descriptor) <= 1.35)
    g = jax.random.normal(jax.random.key(0), (32, 12)) * 3
    r = jax.jit(lambda g: evaluate(billiard, g))(g)
    assert np.all(np.abs(np.asarray(r.descriptor)) <= 1.35)
    ended = np.asarray(r.steps) < 300
    assert np.all(np.asarray(r.area)[ended] >= 0)  # an early end is a ball in a hole
