"""Tests of RedundantArm's defaults, the authors' code (GPaolo/SERENE gym_redarm arm_env.py; AUDIT.md
#20-#24), and of the settings that select the other rules.

Each rule is checked against a reference worked out here from the code's formula (numpy, float64,
not the env's output): one sub-step of q += w dt + a dt^2 / 2, w += a dt / 2; the speed rule
|ee' - ee| / 2 + w_19 > 1 on cases made by hand; L1 self-collision on postures where L1 and
Euclidean distances disagree; the unwrapped observation; the two reward rules. Then the env is run
on the 1,000 genomes of shared/data/original_outcomes/redundant_arm.npz, the authors' ArmEnv's
outcomes (skipped where ../shared is absent). The legacy settings (qdjax up to b8ffdbd) are tested
in depth in test_redundant_arm.py."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_file

import envs
from envs.base import evaluate, sample_indices
from envs.redundant_arm import CHOICES, RULES, ArmState, RedundantArm, integrate

N = 20
SEG = 0.05
DT = 0.01
BASE = np.array([0.5, 0.5])
WALLS = [(0.49, 0.0, 0.02, 0.2), (0.49, 0.8, 0.02, 0.2), (0.0, 0.49, 0.2, 0.02), (0.8, 0.49, 0.2, 0.02)]
RADIUS = 0.95 * SEG  # the code's segLen * 0.95
START = np.linspace(4 * np.pi / 20, np.pi / 20, N)
LEGACY = dict(integration="euler", speed_rule="ee_speed", self_collision="euclidean", observation="wrapped")


# --------------------------------------------------------------------------------------------
# The code's rules, written out in numpy (float64)


def fk(q):
    """(21, 2) joint points by walking the chain one segment at a time (the code's getCoordinates)."""
    pts = [BASE.copy()]
    angle = math.pi / 2
    for qi in np.asarray(q, np.float64):
        angle += qi
        pts.append(pts[-1] + SEG * np.array([math.cos(angle), math.sin(angle)]))
    return np.array(pts)


def code_substep(q, w, a):
    """The code's sub-step: angle_next = a/2 dt^2 + w dt + q; w = (angle_next - q) / dt."""
    q_next = np.asarray(a) / 2 * DT**2 + np.asarray(w) * DT + np.asarray(q)
    return q_next, (q_next - q) / DT


def code_rules(pts, ee_old, w19) -> set[str]:
    """The code's isLegal tests, all of them (the code returns at the first)."""
    fired = set()
    if np.linalg.norm(pts[-1] - ee_old) / 2 + w19 > 1.0:
        fired.add("speed")
    if pts.min() < 0 or pts.max() >= 1:
        fired.add("arena")
    if any(wx < x < wx + w and wy < y < wy + h for x, y in pts for wx, wy, w, h in WALLS):
        fired.add("wall")
    if close_pairs(pts, "l1"):
        fired.add("self_collision")
    return fired


def close_pairs(pts, metric):
    """Pairs (i < j) closer than 0.95 L: "l1" over every pair (the code), "euclidean" |i - j| >= 2."""
    out = []
    for i in range(21):
        for j in range(i + 1, 21):
            d = pts[i] - pts[j]
            if metric == "l1" and np.abs(d).sum() < RADIUS:
                out.append((i, j))
            if metric == "euclidean" and j >= i + 2 and np.linalg.norm(d) < RADIUS:
                out.append((i, j))
    return out


def code_step(q, w, a):
    """One env step of the code: (q, w, stopped, rules fired by the illegal sub-step, its index)."""
    q, w = np.asarray(q, np.float64), np.asarray(w, np.float64)
    for sub in range(2):
        q_next, w_next = code_substep(q, w, a)
        fired = code_rules(fk(q_next), fk(q)[-1], w[-1])
        if fired:
            return q, w, True, fired, sub
        q, w = q_next, w_next
    return q, w, False, set(), None


# --------------------------------------------------------------------------------------------
# Fixtures and helpers


@pytest.fixture(scope="module")
def env():
    return RedundantArm()


@pytest.fixture(scope="module")
def legacy():
    return RedundantArm(**LEGACY)


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


_JITTED: dict = {}


def jitted(env, method: str):
    """env.<method>, jitted once per env (the envs here are module-level)."""
    key = (id(env), method)
    if key not in _JITTED:
        _JITTED[key] = (env, jax.jit(getattr(env, method)))
    return _JITTED[key][1]


END_ENV = RedundantArm()
EARLY_ENV = RedundantArm(reward_rule="early_stop")
EE_SPEED_ENV = RedundantArm(speed_rule="ee_speed")


def _state(env, q, qdot=None):
    return env.make_state(np.asarray(q, np.float32), None if qdot is None else np.asarray(qdot, np.float32))


def _verdict(env, pts, ee_old=None, w19=0.0):
    """Rules env says hand-given points (21, 2) break (speed measured from ee_old, default: itself)."""
    pts = jnp.asarray(np.asarray(pts, np.float32))
    ee_old = pts[-1] if ee_old is None else jnp.asarray(np.asarray(ee_old, np.float32))
    v = np.asarray(jitted(env, "violations")(pts, ee_old, jnp.float32(w19)))
    return {name for name, on in zip(RULES, v) if on}


def _check_step(env, step, q, w, a, expect_rules, expect_sub):
    """The env's step from (q, w) under action a against code_step, which must stop at sub-step
    `expect_sub` (None: no stop) for exactly `expect_rules`."""
    rq, rw, stopped, fired, sub = code_step(q, w, a)
    assert sub == expect_sub and fired == set(expect_rules), (sub, fired)
    s = step(_state(env, q, w), jnp.asarray(np.asarray(a, np.float32)))
    assert bool(s.done) == stopped and int(s.t) == 1
    np.testing.assert_allclose(np.asarray(s.q), rq, atol=1e-6)
    if not stopped:  # (a stopped arm is left at rest)
        np.testing.assert_allclose(np.asarray(s.qdot), rw, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.ee), fk(rq)[-1], atol=2e-6)
    return s


def e(i, v=1.0):
    """v on joint i, 0 elsewhere."""
    x = np.zeros(N)
    x[i] = v
    return x


# --------------------------------------------------------------------------------------------
# Settings


def test_defaults_are_the_code():
    env = RedundantArm()
    assert (env.integration, env.speed_rule, env.self_collision, env.observation, env.reward_rule) == (
        "code", "code", "l1", "angle", "end")
    assert {k: v[0] for k, v in CHOICES.items()} == dict(
        integration="code", speed_rule="code", self_collision="l1", observation="angle", reward_rule="end")
    assert env.code_max_steps == 250 and env.episode_length == 100
    # every setting through the registry (a config's env.* keys)
    for field, allowed in CHOICES.items():
        for value in allowed:
            assert getattr(envs.make_env("redundant_arm", **{field: value}), field) == value


@pytest.mark.parametrize("field", sorted(CHOICES))
def test_settings_validated(field):
    for bad in ("nonsense", "", None, 1):
        with pytest.raises(ValueError) as err:
            RedundantArm(**{field: bad})
        msg = str(err.value)
        assert f"RedundantArm.{field}={bad!r}" in msg
        assert all(repr(c) in msg for c in CHOICES[field])


# --------------------------------------------------------------------------------------------
# #20 integration


def test_code_integration_one_step(env, step):
    """Two sub-steps of the code's formula, by hand: half the acceleration reaches the velocity."""
    rng = np.random.default_rng(3)
    w0 = rng.uniform(-0.1, 0.1, N)
    a = rng.uniform(-1.0, 1.0, N)
    q1 = START + w0 * DT + a * DT**2 / 2
    w1 = w0 + a * DT / 2
    q2 = q1 + w1 * DT + a * DT**2 / 2
    w2 = w1 + a * DT / 2
    # the code's own arithmetic (w from the difference of angles) says the same
    cq, cw = code_substep(*code_substep(START, w0, a), a)
    np.testing.assert_allclose(cq, q2, atol=1e-15)
    np.testing.assert_allclose(cw, w2, atol=1e-12)
    assert code_step(START, w0, a)[2] is False
    s = step(_state(env, START, w0), jnp.asarray(a, jnp.float32))
    assert not bool(s.done) and int(s.t) == 1
    np.testing.assert_allclose(np.asarray(s.q), q2, atol=1e-7)
    np.testing.assert_allclose(np.asarray(s.qdot), w2, atol=1e-7)
    np.testing.assert_allclose(np.asarray(s.ee), fk(q2)[-1], atol=2e-6)
    # the module function, both schemes, one sub-step
    qa, wa = (np.asarray(v) for v in integrate(jnp.asarray(START, jnp.float32), jnp.asarray(w0, jnp.float32),
                                              jnp.asarray(a, jnp.float32), "code"))
    np.testing.assert_allclose(qa, q1, atol=1e-7)
    np.testing.assert_allclose(wa, w1, atol=1e-8)
    qe, we = (np.asarray(v) for v in integrate(jnp.asarray(START, jnp.float32), jnp.asarray(w0, jnp.float32),
                                              jnp.asarray(a, jnp.float32), "euler"))
    np.testing.assert_allclose(we, w0 + a * DT, atol=1e-8)
    np.testing.assert_allclose(qe, START + (w0 + a * DT) * DT, atol=1e-7)


def test_code_integration_constant_action(env, legacy, step):
    """From rest under a constant a, after n sub-steps the code gives w = n a dt / 2 and
    q = q0 + a dt^2 n (n + 1) / 4: half of semi-implicit Euler's w = n a dt, q = q0 + a dt^2 n (n + 1) / 2."""
    a = np.full(N, 0.5)
    legacy_step = jax.jit(legacy.step)
    s, sl = env.reset(), legacy.reset()
    for _ in range(10):
        s = step(s, jnp.asarray(a, jnp.float32))
        sl = legacy_step(sl, jnp.asarray(a, jnp.float32))
    n = 20
    assert int(s.t) == 10 and not bool(s.done) and not bool(sl.done)
    np.testing.assert_allclose(np.asarray(s.qdot), a * n * DT / 2, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.q), START + a * DT**2 * n * (n + 1) / 4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sl.qdot), a * n * DT, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sl.q), START + a * DT**2 * n * (n + 1) / 2, atol=1e-6)


# --------------------------------------------------------------------------------------------
# #21 speed rule


def test_speed_rule_last_joint_velocity(env, step):
    """Joint 19 alone at w_19 = 0.9995 rad/s, accelerating at +1: the first sub-step turns it by
    0.9995 dt + dt^2 / 2 = 0.010045 rad, moving the end effector by ~L 0.010045 = 5.02e-4, so
    |dee| / 2 + w_19 = 0.999751 (legal); the second starts at w_19 = 0.9995 + dt / 2 = 1.0045 > 1
    (illegal): the arm stops after one sub-step. The velocity is the one before the sub-step (with
    the one after, 1.0045, the first would already be illegal), and signed: at w_19 = -3 every
    sub-step is legal. Under "ee_speed" (|dee| / dt ~ 0.05) nothing fires."""
    w = e(19, 0.9995)
    dee = np.linalg.norm(fk(START + e(19, 0.9995 * DT + DT**2 / 2))[-1] - fk(START)[-1])
    assert dee == pytest.approx(SEG * 0.010045, rel=1e-4)
    assert dee / 2 + 0.9995 == pytest.approx(0.999751, abs=1e-6)
    s = _check_step(env, step, START, w, e(19), ["speed"], 1)
    np.testing.assert_allclose(float(s.q[19]), START[19] + 0.010045, atol=1e-7)
    assert bool(env.done(s))
    # stepping a stopped arm changes nothing
    again = step(s, jnp.ones(N))
    for x, y in zip(jax.tree.leaves(again), jax.tree.leaves(s)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    _check_step(env, step, START, e(19, -3.0), np.zeros(N), [], None)
    _check_step(env, step, START, e(19, 0.9945), e(19), [], None)  # 0.9945 + 0.005 + 2.5e-4 < 1
    ee_speed = jitted(EE_SPEED_ENV, "step")
    assert not bool(ee_speed(_state(env, START, w), jnp.asarray(e(19), jnp.float32)).done)
    # the verdict on given points: the same threshold
    pts = fk(START)
    moved = pts.copy()
    moved[-1] = pts[-1] + [0.0006, 0.0008]  # |dee| = 0.001: speed 0.0005 + w_19
    assert _verdict(env, moved, pts[-1], 0.9994) == set() and code_rules(moved, pts[-1], 0.9994) == set()
    assert _verdict(env, moved, pts[-1], 0.9996) == {"speed"} == code_rules(moved, pts[-1], 0.9996)


def test_speed_rule_end_effector_term(env, step):
    """The end-effector term is the displacement of one sub-step, halved: with w_19 = 0.99 the
    rule fires once the end effector moves more than 2 (1 - 0.99) = 0.02 in a sub-step. Turning the
    whole spiral on joint 0 (end effector 0.285 from the base) it does at w_0 above ~7.2 rad/s,
    not below; the speed of the end effector alone (~2 /s) is not a violation (the "ee_speed"
    rule stops at w_0 ~ 3.5)."""
    w19 = 0.99

    def excess(w0):
        q, w = START, e(0, w0) + e(19, w19)
        q1, _ = code_substep(q, w, np.zeros(N))
        return np.linalg.norm(fk(q1)[-1] - fk(q)[-1]) / 2 + w19 - 1.0

    w_star = bisect(excess, 5.0, 9.0)
    assert 7.1 < w_star < 7.3
    for w0, rules, sub in [(w_star - 0.2, [], None), (w_star + 0.2, ["speed"], 0)]:
        _check_step(env, step, START, e(0, w0) + e(19, w19), np.zeros(N), rules, sub)
    # a fast end effector with a still last joint is legal in the code, illegal under "ee_speed"
    _check_step(env, step, START, e(0, 5.0), np.zeros(N), [], None)
    ee_speed = jitted(EE_SPEED_ENV, "step")
    assert bool(ee_speed(_state(env, START, e(0, 5.0)), jnp.zeros(N)).done)


def bisect(f, lo, hi, iters=60):
    flo = f(lo)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if (f(mid) < 0) == (flo < 0):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------------------------
# #22 self-collision


def test_self_collision_l1_on_given_points(env, legacy):
    """The start posture with its end effector moved by hand (the speed rule is not asked)."""
    pts = fk(START)
    assert code_rules(pts, pts[-1], 0.0) == set()
    cases = [
        # 0.03, 0.03 from point 18: Euclidean 0.042 < 0.0475 < L1 0.06: only Euclidean collides
        (pts[18] + [0.03, 0.03], [], [(18, 20)]),
        # 0.045 straight up from point 18: both collide
        (pts[18] + [0.0, 0.045], [(18, 20)], [(18, 20)]),
        # 0.02, 0.025 from 18: L1 0.045, both
        (pts[18] + [0.02, 0.025], [(18, 20)], [(18, 20)]),
        # 0.01 from point 19 towards the old end effector: adjacent points, which the code tests
        # (the legacy rule skips them; the arm's own adjacent points are always L apart)
        (pts[19] + 0.2 * (pts[20] - pts[19]), [(19, 20)], []),
    ]
    for ee, l1, euclid in cases:
        moved = pts.copy()
        moved[20] = ee
        assert close_pairs(moved, "l1") == l1 and close_pairs(moved, "euclidean") == euclid
        assert _verdict(env, moved) == ({"self_collision"} if l1 else set())
        assert _verdict(legacy, moved) == ({"self_collision"} if euclid else set())


def test_self_collision_l1_fold(env, legacy, step):
    """Folding the last joint to -2.3 rad (132 degrees) brings points 18 and 20 to
    2 L cos(1.15) = 0.0408 < 0.0475 apart: a Euclidean collision whichever way the arm points,
    an L1 one only when the chord 18 -> 20 lies along an axis (L1 = 0.0408), not along a diagonal
    (L1 = 0.0408 sqrt 2 = 0.0578). The spiral is turned on joint 0 to aim the chord."""
    v = -2.3
    assert 2 * SEG * math.cos(v / 2) == pytest.approx(0.040849, abs=1e-6)
    for chord_angle, l1_hit in [(math.pi / 4, False), (3 * math.pi / 4, False), (0.0, True), (math.pi / 2, True)]:
        q = START.copy()
        q[19] = v
        a18 = math.pi / 2 + q[:19].sum()  # absolute angle of segment 18; the chord is at a18 + v / 2
        q[0] = (q[0] + chord_angle - (a18 + v / 2) + math.pi) % (2 * math.pi) - math.pi
        pts = fk(q)
        chord = pts[20] - pts[18]
        assert math.atan2(chord[1], chord[0]) == pytest.approx(chord_angle, abs=1e-9)
        assert close_pairs(pts, "l1") == ([(18, 20)] if l1_hit else [])
        assert close_pairs(pts, "euclidean") == [(18, 20)]
        assert code_rules(pts, pts[-1], 0.0) == ({"self_collision"} if l1_hit else set())
        assert _verdict(env, pts) == ({"self_collision"} if l1_hit else set())
        assert _verdict(legacy, pts) == {"self_collision"}
        if not l1_hit:  # the code's arm folds on to -2.45 (140 degrees) in one step and carries on
            q0 = q.copy()
            q0[19] = -2.3
            _check_step(env, step, q0, e(19, -7.5), np.zeros(N), [], None)


# --------------------------------------------------------------------------------------------
# #24 observation


def test_observation_unwrapped(env, legacy):
    """The code observes 2 (q / (2 pi) + 1/2) - 1 = q / pi, q unwrapped: beyond +-1 past +-pi."""
    q = np.array([0.0, 0.5, -0.5, np.pi - 1e-3, -np.pi + 1e-3, 1.5 * np.pi, -1.5 * np.pi, 4.0, -4.0, 7.0]
                 + list(np.linspace(-2.0, 2.0, 10)), np.float32)
    s = ArmState(jnp.asarray(q), jnp.zeros(N), jnp.zeros(2), jnp.bool_(False), jnp.int32(0))
    obs = np.asarray(env.observe(s))
    code = 2.0 * (q.astype(np.float64) / (2 * np.pi) + 0.5) - 1.0
    np.testing.assert_allclose(obs, code, atol=2e-6)
    np.testing.assert_allclose(obs[5:10], [1.5, -1.5, 4 / np.pi, -4 / np.pi, 7 / np.pi], atol=2e-6)  # by hand
    # the legacy observation wraps first: 1.5 pi -> -0.5 pi, 4 -> 4 - 2 pi, 7 -> 7 - 2 pi
    np.testing.assert_allclose(np.asarray(legacy.observe(s))[5:10],
                               [-0.5, 0.5, 4 / np.pi - 2, 2 - 4 / np.pi, 7 / np.pi - 2], atol=2e-6)
    np.testing.assert_allclose(np.asarray(env.observe(env.reset())), np.linspace(0.2, 0.05, N), atol=1e-6)


# --------------------------------------------------------------------------------------------
# #23 reward rule


def test_reward_rules():
    """(R - d) / R in the first area holding the end effector: under "end" (the text) at every
    end, under "early_stop" (the code: `done = stopped or ts >= max_Steps`, reward only if done)
    only after an illegal sub-step or at step 250."""
    end, early = jitted(END_ENV, "reward"), jitted(EARLY_ENV, "reward")
    for done, t, paid_early_stop in [
        (False, 100, False),  # a whole 100-step episode: the code pays nothing
        (True, 37, True),  # ended on an illegal sub-step
        (True, 100, True),  # the 100th step was illegal
        (False, 249, False),
        (False, 250, True),  # the code's max_Steps
    ]:
        for (x, y), reward, area in [((0.25, 0.275), 0.5, 0), ((0.85 + 0.006, 0.85 - 0.008), 0.8, 1),
                                     ((0.25, 0.93), 0.4, 2), ((0.5, 0.3), 0.0, -1)]:
            s = ArmState(jnp.zeros(N), jnp.zeros(N), jnp.asarray([x, y], jnp.float32), jnp.bool_(done), jnp.int32(t))
            r, a = end(s)
            assert float(r) == pytest.approx(reward, abs=1e-5) and int(a) == area, (done, t, x, y)
            r, a = early(s)
            if paid_early_stop:
                assert float(r) == pytest.approx(reward, abs=1e-5) and int(a) == area, (done, t, x, y)
            else:
                assert float(r) == 0.0 and int(a) == -1, (done, t, x, y)


# --------------------------------------------------------------------------------------------
# The authors' outcomes


def _outcomes(env, genomes):
    """evaluate's Rollout, plus per genome done and the rule (RULES index; -1 none) of the illegal
    sub-step that ended the episode, found by replaying the last step from the state before it."""
    T = env.episode_length

    def episode(g):
        params = env.controller.decode(g)

        def body(carry, t):
            s, before, action = carry
            a = env.controller(params, env.observe(s), t)
            running = ~s.done
            before = jax.tree.map(lambda x, y: jnp.where(running, x, y), s, before)
            action = jnp.where(running, a, action)
            return (env.step(s, a, t), before, action), None

        s0 = env.reset()
        (s, before, action), _ = jax.lax.scan(body, (s0, s0, jnp.zeros(N)), jnp.arange(T))
        a = jnp.clip(action, -1.0, 1.0)
        q, w, ee = before.q, before.qdot, before.ee
        rule, found = jnp.int32(-1), jnp.bool_(False)
        for _ in range(env.n_substeps):
            q1, w1 = integrate(q, w, a, env.integration)
            pts = env.joint_points(q1)
            v = env.violations(pts, ee, w[-1])
            rule = jnp.where(found | ~jnp.any(v), rule, jnp.argmax(v).astype(jnp.int32))
            found = found | jnp.any(v)
            q, w, ee = q1, w1, pts[-1]
        return s.done, jnp.where(s.done, rule, -1)

    run = jax.jit(lambda g: (evaluate(env, g, n_samples=10), jax.vmap(episode)(g)))
    rollout, (done, rule) = jax.tree.map(np.asarray, run(jnp.asarray(genomes)))
    return rollout, done, rule


@pytest.fixture(scope="module")
def original():
    return np.load(shared_file("original_outcomes/redundant_arm.npz"))


def test_matches_original_outcomes(original):
    """All 1,000 genomes as the authors' ArmEnv (float64 numpy) ran them: the same number of steps,
    the same early flag and the same rule ending each early episode, exactly; final positions
    and the 10 sampled points within 1e-5 (measured: 1.5e-6, float32 against float64 over <= 200
    sub-steps; a trajectory passing that close to a threshold could flip, none does). The env paid
    nothing to any of them, nor does the code's reward rule here."""
    env = RedundantArm(reward_rule="early_stop")
    assert sample_indices(100, 10) == tuple(int(s) - 1 for s in original["sample_steps"])
    r, done, rule = _outcomes(env, original["genomes"])
    np.testing.assert_array_equal(r.steps, original["steps"])
    np.testing.assert_array_equal(done, original["early"])
    np.testing.assert_array_equal(rule, original["rule"])
    np.testing.assert_allclose(r.descriptor, original["final"], atol=1e-5, rtol=0)
    np.testing.assert_allclose(r.points, original["points"], atol=1e-5, rtol=0)
    np.testing.assert_array_equal(r.reward, original["env_reward"])
    # what the data holds: 946 early ends (one on the 100th step), none by the speed rule
    assert done.sum() == 946 and ((r.steps == 100) & done).sum() == 1
    assert np.bincount(rule + 1, minlength=5).tolist() == [54, 0, 2, 419, 525]
