"""Tests of RedundantArm (envs/redundant_arm.py) under its qdjax settings up to b8ffdbd, which stay
reachable (LEGACY: integration "euler", speed_rule "ee_speed", self_collision "euclidean",
observation "wrapped"), and of what every setting shares (kinematics, arena and wall rules, the
reward areas, rollouts, rendering), against references written here: a float64 numpy model
(forward kinematics by a loop over segments, the four early-stop rules, semi-implicit Euler, the
20-5-5-20 network), hand formulas, and configurations built by hand (arcs of constant curvature,
folds, a closing circle) whose verdicts the numpy model confirms before the env is asked. The
defaults (the authors' code) are tested in test_redundant_arm_original.py."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.base import evaluate, sample_indices
from envs.redundant_arm import ArmState, RedundantArm

N = 20
SEG = 0.05
DT = 0.01
BASE = np.array([0.5, 0.5])
WALLS = [(0.49, 0.0, 0.02, 0.2), (0.49, 0.8, 0.02, 0.2), (0.0, 0.49, 0.2, 0.02), (0.8, 0.49, 0.2, 0.02)]
MIN_GAP = 0.95 * SEG
GOALS = [((0.25, 0.25), 0.05), ((0.85, 0.85), 0.05), ((0.25, 0.90), 0.05)]
START = np.linspace(4 * np.pi / 20, np.pi / 20, N)
FOLD_LIMIT = 2 * math.acos(0.475)  # |q_i| beyond which points i-1 and i+1 are closer than 0.95 L
T = 100
K = 100
IDX = np.array(sample_indices(T, K))  # sample j is the state after IDX[j] + 1 steps
LEGACY = dict(integration="euler", speed_rule="ee_speed", self_collision="euclidean", observation="wrapped")


# --------------------------------------------------------------------------------------------
# The numpy reference


def fk(q):
    """(21, 2) joint points by walking the chain one segment at a time."""
    pts = [BASE.copy()]
    angle = math.pi / 2
    for qi in np.asarray(q, np.float64):
        angle += qi
        pts.append(pts[-1] + SEG * np.array([math.cos(angle), math.sin(angle)]))
    return np.array(pts)


def ref_rules(pts, ee_old) -> set[str]:
    fired = set()
    if np.linalg.norm(pts[-1] - ee_old) / DT > 1.0:
        fired.add("speed")
    if any(not (0.0 <= x < 1.0 and 0.0 <= y < 1.0) for x, y in pts):
        fired.add("arena")
    if any(wx < x < wx + w and wy < y < wy + h for x, y in pts for wx, wy, w, h in WALLS):
        fired.add("wall")
    if any(np.linalg.norm(pts[i] - pts[j]) < MIN_GAP for i in range(21) for j in range(i + 2, 21)):
        fired.add("self_collision")
    return fired


def ref_margin(pts, ee_old) -> float:
    """Distance (world units) of a configuration from flipping any rule's verdict."""
    m = [abs(np.linalg.norm(pts[-1] - ee_old) - DT), np.abs(pts).min(), np.abs(pts - 1.0).min()]
    for wx, wy, w, h in WALLS:
        dx = np.maximum(wx - pts[:, 0], pts[:, 0] - (wx + w))
        dy = np.maximum(wy - pts[:, 1], pts[:, 1] - (wy + h))
        outside = np.hypot(np.maximum(dx, 0), np.maximum(dy, 0))
        m.append(np.where((dx <= 0) & (dy <= 0), -np.maximum(dx, dy), outside).min())
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    m.append(np.abs(d[np.triu_indices(21, 2)] - MIN_GAP).min())
    return float(min(m))


def ref_step(q, qdot, action):
    """One env step: (q, qdot, done, fired rules, index of the illegal sub-step or None, margin)."""
    q, qdot = np.asarray(q, np.float64), np.asarray(qdot, np.float64)
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    ee = fk(q)[-1]
    margin = np.inf
    for sub in range(2):
        qdot_new = qdot + a * DT
        q_new = q + qdot_new * DT
        pts = fk(q_new)
        margin = min(margin, ref_margin(pts, ee))
        fired = ref_rules(pts, ee)
        if fired:
            return q, np.zeros_like(qdot), True, fired, sub, margin
        q, qdot, ee = q_new, qdot_new, pts[-1]
    return q, qdot, False, set(), None, margin


def ref_policy(genome, obs, sizes=(20, 5, 5, 20)):
    g, x, i = np.asarray(genome, np.float64), np.asarray(obs, np.float64), 0
    for a, b in zip(sizes[:-1], sizes[1:]):
        w, bias = g[i : i + a * b].reshape(a, b), g[i + a * b]
        i += a * b + 1
        with np.errstate(over="ignore"):
            x = 2.0 / (1.0 + np.exp(-(x @ w + bias))) - 1.0
    assert i == len(g)
    return x


def wrap(q):
    return (np.asarray(q, np.float64) + np.pi) % (2 * np.pi) - np.pi


def ref_episode(genome, steps=T):
    """(ee after each step (steps, 2), steps simulated, smallest rule margin met)."""
    q, qdot = START.copy(), np.zeros(N)
    ees, margin, n = [], np.inf, 0
    done = False
    for _ in range(steps):
        if not done:
            q, qdot, done, _, _, m = ref_step(q, qdot, ref_policy(genome, wrap(q) / np.pi))
            margin = min(margin, m)
            n += 1
        ees.append(fk(q)[-1])
    return np.array(ees), n, margin


def zigzag(psi, theta, n=N):
    """Joints 1..n-1 alternately +theta, -theta (the rest 0), the first segment at psi - theta / 2:
    segments alternate between psi -+ theta / 2, so the first n run straight along psi."""
    q = np.zeros(N)
    q[0] = psi - theta / 2 - np.pi / 2
    q[1:n] = theta * (-1.0) ** np.arange(n - 1)
    return q


def arc(c, q0):
    """Constant curvature: joint 0 at q0, every other joint at c (the points lie on a circle)."""
    return np.r_[q0, np.full(N - 1, c)]


def bisect(f, lo, hi, iters=60):
    """Root of a continuous f with f(lo) < 0 < f(hi) (or the reverse)."""
    flo = f(lo)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if (f(mid) < 0) == (flo < 0):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------------------------
# Fixtures


@pytest.fixture(scope="module")
def env():
    return RedundantArm(**LEGACY)


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def violations(env):
    return jax.jit(env.violations)


@pytest.fixture(scope="module")
def genomes():
    rng = np.random.default_rng(7)
    # small genomes move gently and mostly last the whole episode, N(0, 1) ones mostly stop early
    return np.concatenate([s * rng.normal(size=(8, 228)) for s in (0.1, 0.3, 1.0, 3.0)]).astype(np.float32)


@pytest.fixture(scope="module")
def run_batch(env):
    return jax.jit(lambda g: evaluate(env, g, n_samples=K, with_render=True))


@pytest.fixture(scope="module")
def rollouts(run_batch, genomes):
    return jax.tree.map(np.asarray, run_batch(jnp.asarray(genomes)))


def _state(env, q, qdot=None):
    return env.make_state(np.asarray(q, np.float32), None if qdot is None else np.asarray(qdot, np.float32))


def _verdict(env, violations, q, ee_old=None):
    """Rules the env says configuration q breaks (speed measured from ee_old, default: itself)."""
    pts = env.joint_points(jnp.asarray(np.asarray(q, np.float32)))
    ee_old = pts[-1] if ee_old is None else jnp.asarray(np.asarray(ee_old, np.float32))
    v = np.asarray(violations(pts, ee_old))
    return {name for name, on in zip(("speed", "arena", "wall", "self_collision"), v) if on}


def _check_step(env, step, q, qdot, action, expect_rule, expect_sub):
    """The env's step from (q, qdot) against the reference, which must stop at sub-step
    `expect_sub` (None: no stop) for exactly the rule `expect_rule`."""
    rq, rqd, rdone, fired, sub, margin = ref_step(q, qdot, action)
    assert margin > 5e-6, f"constructed case too close to a threshold ({margin})"
    assert sub == expect_sub and fired == ({expect_rule} if expect_rule else set()), (sub, fired)
    s = step(_state(env, q, qdot), jnp.asarray(np.asarray(action, np.float32)))
    assert bool(s.done) == rdone
    assert int(s.t) == 1
    np.testing.assert_allclose(np.asarray(s.q), rq, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.qdot), rqd, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.ee), fk(rq)[-1], atol=2e-6)
    if rdone:  # the last legal configuration at rest; stepping again changes nothing
        assert np.all(np.asarray(s.qdot) == 0.0)
        again = step(s, jnp.ones(N))
        for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(s)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    return s


# --------------------------------------------------------------------------------------------
# Kinematics, observation, integration


def test_genome_size(env):
    assert env.controller.genome_size == 228 == (20 * 5 + 1) + (5 * 5 + 1) + (5 * 20 + 1)
    assert env.controller.layer_sizes == (20, 5, 5, 20)


def test_start_posture(env, violations):
    s = env.reset()
    np.testing.assert_allclose(np.asarray(s.q), START, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(s.qdot), np.zeros(N))
    assert not bool(s.done) and int(s.t) == 0 and not bool(env.done(s))
    np.testing.assert_allclose(fk(START)[-1], [0.30647, 0.69174], atol=1e-5)  # the spec's number
    np.testing.assert_allclose(np.asarray(s.ee), [0.30647, 0.69174], atol=1e-5)
    np.testing.assert_allclose(np.asarray(env.descriptor(s)), [0.30647, 0.69174], atol=1e-5)
    assert ref_rules(fk(START), fk(START)[-1]) == set()
    assert _verdict(env, violations, START) == set()
    assert env.episode_length == 100 and env.can_terminate


def test_forward_kinematics(env):
    # by hand: q = 0 points the arm straight up; q_0 = -pi/2 straight right; a right angle at
    # joint 10 turns the second half to the left (-x)
    k = np.arange(21)
    up = np.stack([np.full(21, 0.5), 0.5 + SEG * k], 1)
    right = np.stack([0.5 + SEG * k, np.full(21, 0.5)], 1)
    bent = np.concatenate([up[:11], np.stack([0.5 - SEG * np.arange(1, 11), np.full(10, 1.0)], 1)])
    q_bent = np.zeros(N)
    q_bent[10] = np.pi / 2
    for q, exp in ((np.zeros(N), up), (np.r_[-np.pi / 2, np.zeros(N - 1)], right), (q_bent, bent)):
        np.testing.assert_allclose(fk(q), exp, atol=1e-12)
        np.testing.assert_allclose(np.asarray(env.joint_points(jnp.asarray(q, jnp.float32))), exp, atol=2e-6)
    # random angles, batched, against the reference walk
    rng = np.random.default_rng(0)
    qs = rng.uniform(-np.pi, np.pi, size=(50, N)).astype(np.float32)
    got = np.asarray(jax.jit(env.joint_points)(jnp.asarray(qs)))
    assert got.shape == (50, 21, 2)
    np.testing.assert_allclose(got, np.stack([fk(q) for q in qs]), atol=5e-6)
    np.testing.assert_allclose(np.linalg.norm(np.diff(got, axis=1), axis=-1), SEG, atol=1e-6)


def test_observation_is_wrapped_angle_over_pi(env):
    q = np.array([0.0, 0.5, -0.5, np.pi - 1e-3, -np.pi + 1e-3, 1.5 * np.pi, -1.5 * np.pi, 7.0, -7.0, 13.0]
                 + list(np.linspace(-2.0, 2.0, 10)), np.float32)
    obs = np.asarray(env.observe(ArmState(jnp.asarray(q), jnp.zeros(N), jnp.zeros(2), jnp.bool_(False), jnp.int32(0))))
    assert obs.shape == (N,)
    np.testing.assert_allclose(obs, wrap(q) / np.pi, atol=2e-6)
    np.testing.assert_allclose(obs[5:9], [-0.5, 0.5, 7 / np.pi - 2, 2 - 7 / np.pi], atol=2e-6)  # by hand
    assert obs.min() >= -1.0 and obs.max() <= 1.0
    np.testing.assert_allclose(np.asarray(env.observe(env.reset())), np.linspace(0.2, 0.05, N), atol=1e-6)


def test_integration_one_step(env, step):
    rng = np.random.default_rng(3)
    qdot0 = rng.uniform(-0.1, 0.1, N)
    a = rng.uniform(-3.0, 3.0, N)  # beyond +-1 on many joints: clipped
    assert (np.abs(a) > 1).sum() >= 5
    s = step(_state(env, START, qdot0), jnp.asarray(a, jnp.float32))
    ac = np.clip(a, -1, 1)
    # two sub-steps of qdot += a dt; q += qdot dt, by hand
    qdot_exp = qdot0 + 2 * ac * DT
    q_exp = START + (qdot0 + ac * DT) * DT + (qdot0 + 2 * ac * DT) * DT
    assert not bool(s.done) and int(s.t) == 1
    np.testing.assert_allclose(np.asarray(s.qdot), qdot_exp, atol=1e-7)
    np.testing.assert_allclose(np.asarray(s.q), q_exp, atol=1e-7)
    np.testing.assert_allclose(np.asarray(s.ee), fk(q_exp)[-1], atol=2e-6)
    # ten steps of a constant action from rest: after n sub-steps qdot = n a dt and
    # q = q0 + a dt^2 n (n + 1) / 2
    a = np.full(N, 0.5)
    s = env.reset()
    for _ in range(10):
        s = step(s, jnp.asarray(a, jnp.float32))
    n = 20
    np.testing.assert_allclose(np.asarray(s.qdot), a * n * DT, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.q), START + a * DT**2 * n * (n + 1) / 2, atol=1e-6)
    assert int(s.t) == 10 and not bool(s.done)


# --------------------------------------------------------------------------------------------
# Early-stop rules


def test_speed_rule(env, step, violations):
    r_ee = np.linalg.norm(fk(START)[-1] - BASE)  # ~0.285: joint 0 alone moves the ee at w * r
    # 5 rad/s on joint 0: the ee moves at ~1.42 > 1 -> the first sub-step is illegal, nothing moves
    qdot = np.r_[5.0, np.zeros(N - 1)]
    assert 5.0 * r_ee > 1.05
    s = _check_step(env, step, START, qdot, np.zeros(N), "speed", 0)
    np.testing.assert_allclose(np.asarray(s.q), START, atol=1e-7)
    assert bool(env.done(s))
    assert _verdict(env, violations, START + qdot * DT, fk(START)[-1]) == {"speed"}
    # 3 rad/s: ~0.85, legal
    _check_step(env, step, START, np.r_[3.0, np.zeros(N - 1)], np.zeros(N), None, None)
    assert _verdict(env, violations, START + np.r_[3.0, np.zeros(N - 1)] * DT, fk(START)[-1]) == set()
    # accelerating through the limit: legal at w0 + 0.01, illegal at w0 + 0.02 -> the arm stays
    # where the first sub-step left it
    speed = lambda w: np.linalg.norm(fk(START + np.r_[w * DT, np.zeros(N - 1)])[-1] - fk(START)[-1]) / DT - 1.0
    w_star = bisect(speed, 3.0, 4.0)
    w0 = w_star - 0.015
    a = np.r_[1.0, np.zeros(N - 1)]
    s = _check_step(env, step, START, np.r_[w0, np.zeros(N - 1)], a, "speed", 1)
    np.testing.assert_allclose(float(s.q[0]), START[0] + (w0 + 0.01) * DT, atol=1e-7)


def test_arena_rule_end_effector(env, step, violations):
    """A zig-zag (joints alternately +theta, -theta) runs straight along its mean direction psi:
    20 segments reach cos(theta / 2) along it. Aimed at psi = 60 degrees it puts the end effector
    at y = 0.999, every other point below 0.96."""
    psi = np.pi / 3
    theta = 2 * math.acos(0.499 / math.sin(psi))
    q = zigzag(psi, theta)
    pts = fk(q)
    np.testing.assert_allclose(pts[-1], [0.5 + 0.499 / math.tan(psi), 0.999], atol=1e-12)
    assert pts[:-1, 1].max() < 0.96 and ref_rules(pts, pts[-1]) == set()
    assert _verdict(env, violations, q) == set()
    # turned counter-clockwise at 1 rad/s the ee rises by ~0.0029 per sub-step (moving at ~0.58):
    # out in the first sub-step, so nothing moves; clockwise it stays in
    s = _check_step(env, step, q, np.r_[1.0, np.zeros(N - 1)], np.zeros(N), "arena", 0)
    np.testing.assert_allclose(np.asarray(s.q), q, atol=1e-7)
    _check_step(env, step, q, np.r_[-1.0, np.zeros(N - 1)], np.zeros(N), None, None)
    assert _verdict(env, violations, q + np.r_[0.01, np.zeros(N - 1)]) == {"arena"}


def test_arena_rule_any_joint(env, step, violations):
    """Every joint point is tested, not only the end effector: a zig-zag of 12 segments puts joint
    12 at y = 0.999, then the arm turns down and away; its end effector is 0.13 from any edge."""
    psi = np.pi / 3
    theta = 2 * math.acos(0.499 / (12 * SEG * math.sin(psi)))
    q = zigzag(psi, theta, 12)
    q[12], q[13] = -1.8, -1.0
    pts = fk(q)
    assert pts[12, 1] == pytest.approx(0.999, abs=1e-12) and np.delete(pts[:, 1], 12).max() < 0.98
    assert np.minimum(pts[-1], 1 - pts[-1]).min() > 0.12 and ref_rules(pts, pts[-1]) == set()
    _check_step(env, step, q, np.r_[1.0, np.zeros(N - 1)], np.zeros(N), "arena", 0)
    moved = fk(q + np.r_[0.01, np.zeros(N - 1)])
    assert np.nonzero(moved[:, 1] >= 1.0)[0].tolist() == [12]  # only joint 12 left
    _check_step(env, step, q, np.r_[-1.0, np.zeros(N - 1)], np.zeros(N), None, None)
    assert _verdict(env, violations, q + np.r_[0.01, np.zeros(N - 1)]) == {"arena"}
    # the arena is [0, 1): hand-built points (speed 0; no other rule) just in or out
    base_pts = np.asarray(env.joint_points(jnp.asarray(START, jnp.float32)))
    for k, xy, out in [(20, (0.3, 1.0), True), (20, (0.3, 0.9999), False), (7, (-1e-4, 0.3), True),
                       (7, (0.0, 0.3), False), (12, (1.0001, 0.7), True), (12, (0.7, -0.001), True)]:
        pts = base_pts.copy()
        pts[k] = xy
        got = np.asarray(violations(jnp.asarray(pts), jnp.asarray(pts[-1])))
        assert got.tolist() == [False, out, False, False], (k, xy)


@pytest.mark.parametrize("wall", [1, 2, 0, 3])
def test_wall_rule(env, step, violations, wall):
    """An arc (c = 0.2) with chord 0.455 points its end effector at the middle of a wall; the
    four walls are the quarter turns of one another about the base. Turned by 0.02 rad the ee
    (0.0091 off the wall's axis) is still in; by 0.03 (0.0137 off) it is out."""
    k = {1: 0, 2: 1, 0: 2, 3: 3}[wall]  # top, left, bottom, right: ee direction 90 + 90 k degrees
    q0 = -9.5 * 0.2 + k * np.pi / 2  # the chord of the arc is at q0 + pi/2 + 9.5 c
    wx, wy, w, h = WALLS[wall]
    for d, inside in [(0.0, True), (0.02, True), (-0.02, True), (0.03, False), (-0.03, False)]:
        pts = fk(arc(0.2, q0 + d))
        assert (wx < pts[-1, 0] < wx + w and wy < pts[-1, 1] < wy + h) == inside
        exp = {"wall"} if inside else set()
        assert ref_rules(pts, pts[-1]) == exp
        assert _verdict(env, violations, arc(0.2, q0 + d)) == exp
    # swinging in at 1.2 rad/s from 0.04 off: legal at 0.028, in the wall at 0.016 -> the arm
    # stops after the first sub-step
    s = _check_step(env, step, arc(0.2, q0 + 0.04), np.r_[-1.2, np.zeros(N - 1)], np.zeros(N), "wall", 1)
    np.testing.assert_allclose(float(s.q[0]), q0 + 0.028, atol=1e-6)
    # hand-built points (speed 0, no other rule): a point at the wall's centre is in, 1e-4 past
    # a face is out
    base_pts = np.asarray(env.joint_points(jnp.asarray(START, jnp.float32)))
    cx, cy = wx + w / 2, wy + h / 2
    past_x = wx + w + 1e-4 if wx + w < 1 else wx - 1e-4  # a face inside the arena
    past_y = wy + h + 1e-4 if wy + h < 1 else wy - 1e-4
    for xy, inside in [((cx, cy), True), ((past_x, cy), False), ((cx, past_y), False)]:
        pts = base_pts.copy()
        pts[9] = xy
        got = np.asarray(violations(jnp.asarray(pts), jnp.asarray(pts[-1])))
        assert got.tolist() == [False, False, inside, False], xy


def test_self_collision_fold(env, step, violations):
    """Points two apart collide when a joint folds beyond 2 acos(0.475) ~ 123 degrees: then
    |p_(i-1) - p_(i+1)| = 2 L cos(q_i / 2) < 0.95 L."""
    assert 2 * SEG * math.cos(FOLD_LIMIT / 2) == pytest.approx(MIN_GAP)
    for v, exp in [(-2.10, set()), (-(FOLD_LIMIT - 0.002), set()), (-(FOLD_LIMIT + 0.002), {"self_collision"}),
                   (-2.16, {"self_collision"})]:
        q = START.copy()
        q[18] = v
        pts = fk(q)
        assert ref_rules(pts, pts[-1]) == exp
        assert _verdict(env, violations, q) == exp, v
        if exp:  # the only close pair is (17, 19)
            d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
            close = [(i, j) for i in range(21) for j in range(i + 2, 21) if d[i, j] < MIN_GAP]
            assert close == [(17, 19)]
    q = START.copy()
    q[18] = -2.13
    # folding at 1.5 rad/s: -2.145 after the first sub-step (legal), -2.16 after the second
    s = _check_step(env, step, q, np.r_[np.zeros(18), -1.5, 0.0], np.zeros(N), "self_collision", 1)
    np.testing.assert_allclose(float(s.q[18]), -2.145, atol=1e-6)


def test_self_collision_closing_circle(env, step, violations):
    """An arc of 20 segments closes into a circle as c -> 2 pi / 20: the end effector comes back
    to the base, |p_20 - p_0| = L |sin(10 c) / sin(c / 2)|, while every other pair stays apart."""
    q0 = -3 * np.pi / 4  # the circle's centre lies up-right of the base, away from every wall
    gap = lambda c: SEG * abs(math.sin(10 * c) / math.sin(c / 2))
    c_star = bisect(lambda c: gap(c) - MIN_GAP, 0.28, 0.31)
    cases = [(0.28, set()), (c_star - 1e-3, set()), (c_star + 1e-3, {"self_collision"}), (0.31, {"self_collision"})]
    for c, exp in cases:
        pts = fk(arc(c, q0))
        assert np.linalg.norm(pts[20] - pts[0]) == pytest.approx(gap(c), abs=1e-12)
        assert ref_rules(pts, pts[-1]) == exp
        assert _verdict(env, violations, arc(c, q0)) == exp, c
    # curling every joint but the first at 0.2 rad/s from just open: illegal in a sub-step or two
    q = arc(c_star - 0.003, q0)
    qdot = np.r_[0.0, np.full(N - 1, 0.2)]
    s = _check_step(env, step, q, qdot, np.zeros(N), "self_collision", 1)
    np.testing.assert_allclose(np.asarray(s.q), q + qdot * DT, atol=1e-6)
    _check_step(env, step, q, -qdot, np.zeros(N), None, None)


def test_self_collision_skips_adjacent_points(violations, env):
    """Pairs adjacent along the chain are not tested (they are always one segment apart): hand-built
    points where one segment is shrunk to 0.01 do not collide, a pair two apart at 0.01 does."""
    pts = np.asarray(env.joint_points(jnp.asarray(START, jnp.float32))).copy()
    moved = pts.copy()
    moved[10] = pts[9] + 0.2 * (pts[10] - pts[9])
    d = np.linalg.norm(moved[:, None] - moved[None], axis=-1)
    assert d[9, 10] == pytest.approx(0.01, abs=1e-6) and d[np.triu_indices(21, 2)].min() > MIN_GAP
    assert np.asarray(violations(jnp.asarray(moved), jnp.asarray(moved[-1]))).tolist() == [False] * 4
    moved = pts.copy()
    moved[11] = pts[9] + 0.2 * (pts[10] - pts[9])
    assert np.asarray(violations(jnp.asarray(moved), jnp.asarray(moved[-1]))).tolist() == [False, False, False, True]


# --------------------------------------------------------------------------------------------
# Reward and descriptor


@pytest.mark.parametrize(
    "x, y, reward, area",
    [
        (0.25, 0.25, 1.0, 0),
        (0.275, 0.25, 0.5, 0),
        (0.25 - 0.024, 0.25 + 0.032, 0.2, 0),  # d = 0.04
        (0.85, 0.85, 1.0, 1),
        (0.85 + 0.006, 0.85 - 0.008, 0.8, 1),  # d = 0.01
        (0.25, 0.93, 0.4, 2),
        (0.25, 0.86, 0.2, 2),
        (0.25, 0.30 + 0.001, 0.0, -1),  # d = 0.051 from area 0
        (0.5, 0.5, 0.0, -1),
        (0.30647, 0.69174, 0.0, -1),  # the start
        (0.25, 0.575, 0.0, -1),
    ],
)
def test_reward(env, x, y, reward, area):
    d = [math.hypot(x - cx, y - cy) for (cx, cy), _ in GOALS]
    inside = [i for i, di in enumerate(d) if di <= 0.05]
    hand = (0.05 - d[inside[0]]) / 0.05 if inside else 0.0
    assert hand == pytest.approx(reward, abs=1e-9) and (inside[0] if inside else -1) == area
    for done in (True, False):  # paid whether the episode stopped early or not
        s = ArmState(jnp.zeros(N), jnp.zeros(N), jnp.asarray([x, y], jnp.float32), jnp.bool_(done), jnp.int32(3))
        r, a = env.reward(s)
        assert float(r) == pytest.approx(reward, abs=1e-5) and int(a) == area
    np.testing.assert_allclose(np.asarray(env.descriptor(s)), [x, y], atol=1e-7)
    np.testing.assert_allclose(env.reward_centers, [c for c, _ in GOALS])
    np.testing.assert_allclose(env.reward_radii, [0.05] * 3)


# --------------------------------------------------------------------------------------------
# Rollouts


def test_rollouts_match_reference_episodes(rollouts, genomes):
    """Whole episodes of the network against the float64 reference: the same end-effector path
    (float32 stays within ~1e-6 of it) and the same step of the early stop (an episode passing
    within 5e-6 of a threshold, where float32 may decide otherwise, is left out)."""
    compared = ended = 0
    for i in range(len(genomes)):
        ees, n, margin = ref_episode(genomes[i])
        if margin < 5e-6:
            continue
        compared += 1
        ended += n < T
        assert rollouts.steps[i] == n, i
        np.testing.assert_allclose(rollouts.points[i], ees[IDX], atol=1e-5, err_msg=str(i))
    assert compared >= 24 and 8 <= ended <= compared - 4, (compared, ended)


def test_rollouts_freeze_after_early_stop(rollouts):
    steps = rollouts.steps
    assert (steps < T).sum() >= 8 and (steps == T).sum() >= 4  # both kinds are present
    assert steps.min() >= 1 and steps.max() <= T
    for i, n in enumerate(steps):
        # from the stopping step on nothing moves
        after = IDX + 1 >= n
        assert after.sum() >= 1
        for j in np.nonzero(after)[0]:
            np.testing.assert_array_equal(rollouts.points[i, j], rollouts.descriptor[i])
            np.testing.assert_array_equal(rollouts.render_states[i, j], rollouts.render_states[i, -1])
    # the cached end effector is the last point of the final posture
    np.testing.assert_allclose(rollouts.render_states[:, -1, -2:], rollouts.descriptor, atol=1e-6)
    np.testing.assert_allclose(rollouts.render_states[:, -1, :2], np.broadcast_to(BASE, (len(steps), 2)), atol=1e-7)


def test_rollout_reward_from_final_point(rollouts):
    """Paid at the end whether the episode stopped early or not."""
    for p, r, a in zip(rollouts.descriptor, rollouts.reward, rollouts.area):
        d = np.array([np.hypot(*(p - np.array(c))) for c, _ in GOALS])
        inside = np.nonzero(d <= 0.05)[0]
        if len(inside):
            assert a == inside[0] and r == pytest.approx((0.05 - d[inside[0]]) / 0.05, abs=1e-5)
        else:
            assert a == -1 and r == 0.0


def test_descriptors_in_unit_square(env, rollouts):
    assert env.descriptor_low == (0.0, 0.0) and env.descriptor_high == (1.0, 1.0)
    for arr in (rollouts.descriptor, rollouts.points.reshape(-1, 2)):
        assert np.isfinite(arr).all() and (arr >= 0.0).all() and (arr < 1.0).all()
    np.testing.assert_array_equal(rollouts.descriptor, rollouts.points[:, -1])
    # and every joint point of every sampled posture stays legal: in the arena, out of the walls
    pts = rollouts.render_states.reshape(-1, 21, 2).astype(np.float64)
    assert (pts >= 0).all() and (pts < 1).all()
    for wx, wy, w, h in WALLS:
        assert not ((pts[..., 0] > wx) & (pts[..., 0] < wx + w) & (pts[..., 1] > wy) & (pts[..., 1] < wy + h)).any()
    assert np.ptp(rollouts.descriptor, axis=0).min() > 0.2  # they spread out


def test_rollouts_deterministic(run_batch, genomes, rollouts):
    again = jax.tree.map(np.asarray, run_batch(jnp.asarray(genomes)))
    for name in ("descriptor", "reward", "area", "points", "render_states", "steps"):
        np.testing.assert_array_equal(getattr(again, name), getattr(rollouts, name), err_msg=name)
    perm = np.random.default_rng(5).permutation(len(genomes))
    shuffled = jax.tree.map(np.asarray, run_batch(jnp.asarray(genomes[perm])))
    for name in ("descriptor", "points", "steps"):
        np.testing.assert_array_equal(getattr(shuffled, name), getattr(rollouts, name)[perm], err_msg=name)


# --------------------------------------------------------------------------------------------
# Render


@pytest.fixture(scope="module")
def render(env):
    return jax.jit(env.render)


def _centres():
    """World coordinates of pixel centres (64, 64, 2); row 0 is y = 1."""
    c = (np.arange(64) + 0.5) / 64
    gx, gy = np.meshgrid(c, c[::-1])
    return np.stack([gx, gy], -1)


def _seg_distance(grid, pts):
    """Distance from each pixel centre to the polyline pts (21, 2)."""
    a, b = pts[:-1], pts[1:]
    ab = b - a
    rel = grid[:, :, None, :] - a
    t = np.clip((rel * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    return np.linalg.norm(rel - t[..., None] * ab, axis=-1).min(-1)


def _frame(env, render, q):
    rs = env.render_state(_state(env, q))
    assert rs.shape == (env.render_state_size,) == (42,)
    return np.asarray(render(rs))


def test_render_scene(env, render):
    img = _frame(env, render, START)
    assert img.shape == (64, 64, 3) and img.dtype == np.float32
    assert img.min() >= 0.0 and img.max() <= 1.0
    grid = _centres()
    far_from_arm = _seg_distance(grid, fk(START)) > 3 / 64
    x, y = grid[..., 0], grid[..., 1]
    in_wall = np.zeros((64, 64), bool)
    for wx, wy, w, h in WALLS:
        in_wall |= (x >= wx) & (x <= wx + w) & (y >= wy) & (y <= wy + h)
    # each wall is 2 pixel columns (or rows) of 13 pixels, all black
    assert in_wall.sum() == 4 * 2 * 13
    np.testing.assert_allclose(img[in_wall], 0.0, atol=1e-6)
    # y points up: the top wall is in the top rows
    assert in_wall[:13, 31:33].all() and in_wall[-13:, 31:33].all() and in_wall[31:33, :13].all()
    # goals: pixels well inside are red; (0.25, 0.9) is near the top
    for (cx, cy), r in GOALS:
        inner = np.hypot(x - cx, y - cy) < r - 1 / 64
        assert inner.sum() >= 12
        np.testing.assert_allclose(img[inner], np.broadcast_to([1.0, 0.0, 0.0], (inner.sum(), 3)), atol=1e-6)
    assert img[6, 16].tolist() == [1.0, 0.0, 0.0] and img[48, 16].tolist() == [1.0, 0.0, 0.0]
    # elsewhere, away from the arm, white
    near_goal = np.zeros((64, 64), bool)
    for (cx, cy), r in GOALS:
        near_goal |= np.hypot(x - cx, y - cy) < r + 1 / 64
    free = far_from_arm & ~near_goal & ~in_wall
    np.testing.assert_allclose(img[free], 1.0, atol=1e-6)
    # the static part is the background image
    np.testing.assert_array_equal(img[far_from_arm], env.background_image(64)[far_from_arm])
    assert env.background_image(200).shape == (200, 200, 3)


def test_render_arm(env, render):
    grid = _centres()
    for q in (START, arc(0.2, -9.5 * 0.2 + np.pi / 4 + 0.1), np.r_[-np.pi / 2 + 0.3, np.full(N - 1, -0.1)]):
        img = _frame(env, render, q)
        d = _seg_distance(grid, fk(q))
        # black within one pixel of the polyline, untouched beyond 2 (the arm is 3 px wide)
        np.testing.assert_allclose(img[d < 0.95 / 64], 0.0, atol=1e-6)
        bg = env.background_image(64)
        np.testing.assert_array_equal(img[d > 2.05 / 64], bg[d > 2.05 / 64])
    # width: a horizontal arm along y = 0.5 (a pixel boundary) covers 2 rows fully and half of
    # the next on each side: 3 px of ink across
    img = _frame(env, render, np.r_[-np.pi / 2, np.zeros(N - 1)])
    col = 1.0 - img[:, 40].mean(-1)  # x = 0.63
    np.testing.assert_allclose(col[31:33], 1.0, atol=1e-6)
    np.testing.assert_allclose(col[[30, 33]], 0.5, atol=1e-6)
    assert col.sum() == pytest.approx(3.0, abs=1e-5)


def test_render_arm_moves(env, render):
    qa, qb = START, START + np.r_[1.0, np.zeros(N - 1)]  # the whole spiral turned by 1 rad
    img_a, img_b = _frame(env, render, qa), _frame(env, render, qb)
    grid = _centres()
    da, db = _seg_distance(grid, fk(qa)), _seg_distance(grid, fk(qb))
    only_a = (da < 0.95 / 64) & (db > 3 / 64)
    assert only_a.sum() >= 20
    np.testing.assert_allclose(img_a[only_a], 0.0, atol=1e-6)
    np.testing.assert_array_equal(img_b[only_a], env.background_image(64)[only_a])
    # outside both arms' neighbourhoods the frames are the same
    far = (da > 2.05 / 64) & (db > 2.05 / 64)
    np.testing.assert_array_equal(img_a[far], img_b[far])
    assert np.abs(img_a - img_b).max() == 1.0
