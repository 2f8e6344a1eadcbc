"""The table's Box2D facts (AUDIT #16-#19, #30), each against a value worked out by hand from
Box2D's rules: mixed wall material, link 1's span, the polygon skin, Billiard's joint limits, a
ball pinned between a link and a wall. Both arms (`TableParams.arm`) where the fact holds for
both; the dynamic arm with few solver iterations where the answer does not depend on them."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_file

from envs import evaluate, make_env, table
from qdjax.stats import energy_distance

DT = 1.0 / 60.0
R, SKIN = 0.15, 0.01
ARM_AWAY = (0.4 * math.pi, 0.0)  # lying low on the right, clear of the ball's path
# A few iterations are exact for one contact or an arm at rest; they keep compiles short.
FAST = {"velocity_iterations": 4, "position_iterations": 4, "toi_velocity_iterations": 4}
ARMS = {"kinematic": {"arm": "kinematic"}, "dynamic": dict(arm="dynamic", **FAST)}


def stepper(**kw):
    p = table.TableParams(**kw)
    return p, jax.jit(lambda s, a: table.table_step(p, s, a))


@pytest.fixture(scope="module", params=sorted(ARMS))
def arm(request):
    return request.param


@pytest.fixture(scope="module")
def step(arm):
    return stepper(**ARMS[arm])


def test_defaults_are_the_authors_and_the_old_ones_stay_reachable():
    p = table.TableParams()
    assert (p.wall_restitution, p.wall_friction, p.skin_radius, p.link1_start) == (0.0, 0.2, 0.01, -0.1)
    assert (p.arm, p.link_impacts, p.velocity_iterations, p.position_iterations) == ("kinematic", "free_link", 100, 100)
    old = table.TableParams(wall_material="wall_constants", link_geometry="segment", skin="none", link_impacts="rigid_arm")
    assert (old.wall_restitution, old.wall_friction, old.skin_radius, old.link1_start) == (0.95, 0.9, 0.0, 0.0)
    bad_values = [("wall_material", "rubber"), ("link_geometry", "long"), ("skin", "thick"), ("arm", "soft"), ("link_impacts", "x")]
    for field, bad in bad_values:
        with pytest.raises(ValueError, match=f"TableParams.{field}='{bad}': valid choices are"):
            table.TableParams(**{field: bad})


@pytest.mark.parametrize("material, e, mu", [("default_fixture", 0.9, math.sqrt(0.9 * 0.2)), ("wall_constants", 0.95, 0.9)])
def test_wall_bounce_mixes_restitution_max_and_friction_geometric_mean(arm, step, material, e, mu):
    """Ball (m = pi r^2) hits the right wall at (3, 8) m/s, no spin, just touching it (0.002 deep
    in the skin). Box2D: the normal impulse jn = (1 + e) m vn; friction needs m vt / 3 to stop
    the rim sliding, m vt / k with k = 1 + m rc^2 / I = 1 + 2 (rc / r)^2 (rc: centre to contact
    point; Box2D puts the point midway between the two surfaces, rc = r - 0.001 here; the
    kinematic arm's solver takes rc = r), capped at mu jn. Default material: e = max(0.9, 0) =
    0.9, mu = sqrt(0.9 * 0.2) = 0.424: 8 m / 3 > mu jn = 0.424 * 1.9 * 3 m, so the ball slides,
    vy' = 8 - 2.418. The WALL_* constants: e = 0.95, mu = 0.9: it sticks, vy' = 8 (1 - 1/k)."""
    if arm == "dynamic" and material != "default_fixture":
        pytest.skip("one compile of the dynamic arm is enough: the rule is the same")
    p, f = step if material == "default_fixture" else stepper(wall_material=material, **ARMS[arm])
    d = 1.0 / (1.0 + DT * 1.1)  # damping comes first
    x0 = 1.45 - SKIN - R + 0.002
    s1 = f(table.table_state(p, (x0, 0.0), velocity=(3.0, 8.0), joints=ARM_AWAY), jnp.zeros(2))
    rc = R - 0.001 if arm == "dynamic" else R
    k = 1 + 2 * (rc / R) ** 2
    jn = (1 + e) * 3.0 * d  # per unit mass
    vt_stick = 8.0 * d * (1 - 1 / k)
    vt_slide = 8.0 * d - mu * jn
    assert float(s1.velocity[0]) == pytest.approx(-e * 3.0 * d, rel=1e-4)
    assert float(s1.velocity[1]) == pytest.approx(max(vt_stick, vt_slide), rel=1e-4)
    # the friction impulse also spins the ball: |w| = rc * jt / I with I = m r^2 / 2
    jt = 8.0 * d - float(s1.velocity[1])
    assert abs(float(s1.spin)) == pytest.approx(2 * rc * jt / R**2, rel=1e-3)


def test_link1_box_spans_from_01_behind_the_elbow_to_09_beyond():
    """Box2D: link 1's box is centred at elbow + 0.4 along the link, 1.0 long: it spans
    -0.1 ... +0.9 from the elbow, and the arm reaches 1.9 from its base."""
    p = table.TableParams()
    q = (0.3, -0.5)
    u0 = np.array([-math.sin(0.3), math.cos(0.3)])
    u1 = np.array([-math.sin(-0.2), math.cos(-0.2)])
    elbow = np.array([0.0, -1.5]) + u0
    _, start, end = map(np.asarray, table.link_boxes(p, jnp.asarray(q)))
    np.testing.assert_allclose(start[1], elbow - 0.1 * u1, atol=1e-6)
    np.testing.assert_allclose(end[1], elbow + 0.9 * u1, atol=1e-6)
    assert float(table.link_distance(p, q, elbow - 0.05 * u1, 1)) < 0  # inside
    assert float(table.link_distance(p, q, elbow + 0.95 * u1, 1)) == pytest.approx(0.05, abs=1e-5)
    old = table.TableParams(link_geometry="segment")
    assert float(table.link_distance(old, q, elbow - 0.05 * u1, 1)) == pytest.approx(0.05, abs=1e-5)
    assert float(table.link_distance(old, q, elbow + 0.95 * u1, 1)) < 0
    tip = np.asarray(table.arm_points(p, jnp.zeros(2)))[2]
    np.testing.assert_allclose(tip, [0.0, 0.4], atol=1e-6)  # reach 1.9


def test_ball_resting_on_a_wall_keeps_the_skin_between(arm, step):
    """A slow ball (0.6 m/s < Box2D's 1 m/s restitution threshold: an inelastic stop) coasts into
    the right wall. Every polygon has Box2D's 0.01 skin, so contact begins with the centre at
    1.45 - 0.01 - 0.15 = 1.29 (not 1.30). The kinematic arm's projection rests it there; Box2D's
    position solver corrects only overlaps beyond b2_linearSlop = 0.005: the centre rests in
    [1.29, 1.295] (1.295 after a deeper push: the original's balls on a wall end at 1.290-1.295)."""
    p, f = step
    s = table.table_state(p, (1.2, 0.0), velocity=(0.6, 0.0), joints=ARM_AWAY)
    for _ in range(150):
        s = f(s, jnp.zeros(2))
    if arm == "kinematic":
        assert float(s.ball[0]) == pytest.approx(1.29, abs=1e-5)
    else:  # in contact (within the skin), overlapping by no more than the slop
        assert 1.29 - 1e-5 <= float(s.ball[0]) <= 1.295 + 1e-5
    assert abs(float(s.velocity[0])) < 1e-3


def test_billiard_joints_stop_at_04_pi_and_09_pi():
    """TAXONS' gym_billiard: joint limits +-0.4 pi and +-0.9 pi, both enabled (it was pi/2 and
    free), motor torques 1e5 / 1e4. Driven at full speed, the dynamic arm's joints stop at the
    limits (Box2D's limit constraint; the kinematic arm clips to them: test_table.py)."""
    env = make_env("billiard")
    assert env.params.joint_limits == pytest.approx((0.4 * math.pi, 0.9 * math.pi))
    assert env.params.motor_torques == (1e5, 1e4)
    p = dataclasses.replace(env.params, arm="dynamic", **FAST)
    f = jax.jit(lambda s, a: table.table_step(p, s, a))
    s = table.table_state(p, (1.0, 1.0))
    for _ in range(240):  # 4 s at 1 rad/s: past both limits
        s = f(s, jnp.array([1.0, -1.0]))
    np.testing.assert_allclose(np.asarray(s.joints), [0.4 * math.pi, -0.9 * math.pi], atol=2.5 * table.ANGULAR_SLOP)
    assert np.all(np.abs(np.asarray(s.joint_speeds)) < 0.05)


def test_ball_pinned_between_link_and_wall_is_held_by_friction():
    """The arm sweeps counter-clockwise (joint 0 at 1 rad/s) into a ball at rest at (-1, 0) and
    wedges it against the left wall. Box2D (pybox2d 2.3.10 on the authors' bodies) holds it at
    (-1.294, -0.218) with joint 0 stopped at 0.702 rad. By hand, at the final pose: the link
    pushes the ball along its normal n_l = (-cos a, -sin a) (a = link 1's angle), the wall along
    +x with N_w = |n_l.x| N_l; the push along the wall, |n_l.y| N_l, is held (to first order) iff
    |n_l.y| <= (mu_wall + mu_link) |n_l.x|, mu_wall = sqrt(0.9 * 0.2), mu_link = 0.9: here
    0.60 <= 1.32 * 0.80. The kinematic arm (qdjax before #18) pushes the ball out of the wedge
    instead, and it slides down the wall."""
    p = table.TableParams(arm="dynamic")
    body = lambda s, _: (table.table_step(p, s, jnp.array([1.0, 0.0])), None)
    run = jax.jit(lambda s, n: jax.lax.fori_loop(0, n, lambda i, s: body(s, None)[0], s), static_argnums=1)
    s = run(table.table_state(p, (-1.0, 0.0)), 90)
    held = run(s, 60)
    assert float(held.ball[0]) == pytest.approx(-1.295, abs=2e-3)  # against the left wall
    assert abs(float(held.ball[1] - s.ball[1])) < 1e-3  # and not sliding
    assert abs(float(held.joint_speeds[0])) < 1e-2  # the motor (torque 100) is stalled
    # the hand condition at the pose reached: the link's normal towards the ball
    a1 = float(held.joints[0] + held.joints[1])
    n_l = np.array([-math.cos(a1), -math.sin(a1)])  # perpendicular to the link, towards the wall
    slide, press = abs(n_l[1]), abs(n_l[0])
    assert slide <= (math.sqrt(0.9 * 0.2) + 0.9) * press
    assert float(held.ball[1]) == pytest.approx(-0.218, abs=0.02)
    assert float(held.joints[0]) == pytest.approx(0.702, abs=0.01)
    kin = table.TableParams(arm="kinematic", link_impacts="rigid_arm")
    kbody = lambda i, s: table.table_step(kin, s, jnp.array([1.0, 0.0]))
    slid = jax.jit(lambda s: jax.lax.fori_loop(0, 150, kbody, s))(table.table_state(kin, (-1.0, 0.0)))
    assert float(slid.ball[1]) < -0.5




def test_curling_outcomes_against_the_authors_box2d():
    """The 1,000 fixed genomes of ../shared/data/original_outcomes/curling.npz (the authors'
    Curling, pybox2d 2.3.10) through the default Curling, one jitted batch.

    Per-wall occupancy (balls within 0.02 of resting on the left / bottom wall; none reach the
    others) must agree with the original's in a two-proportion z-test at 1 % (|z| < 2.58, with
    n = 1,000 each: about 5 points on the left wall's 34 %). The energy distance of the final
    positions is not yet within the noise of the reference: its permutation distribution (1,000
    against 1,000, pooled) has a 99th percentile of 0.007, and the default arm gives 0.018
    (AUDIT #18: the kinematic arm emulates only the bullet's impacts with the links; the dynamic
    arm gives 0.0007, p = 0.63, but costs minutes here). The bound 0.022 catches a return of any
    of the fixed rules: the table before #16/#17/#30 gave 0.038, without the free-link impacts
    0.025. Balls that no link touched stay at the start in both (51.7 % of the genomes)."""
    ref = np.load(shared_file("original_outcomes/curling.npz"))
    env = make_env("curling")
    f = jax.jit(lambda g: evaluate(env, g).descriptor)
    ours = np.asarray(f(jnp.asarray(ref["genomes"])))
    theirs = ref["final"]
    assert np.all(np.abs(ours) <= 1.45 - SKIN - R + 1e-5)
    lim = 1.29 - 0.02
    for name, pick in [("left", lambda f: f[:, 0] < -lim), ("bottom", lambda f: f[:, 1] < -lim)]:
        a, b = pick(ours).mean(), pick(theirs).mean()
        pooled = (a + b) / 2
        z = (a - b) / math.sqrt(2 * pooled * (1 - pooled) / len(ours))
        assert abs(z) < 2.58, (name, a, b, z)
    at_start = lambda f: (np.linalg.norm(f - [-0.5, 0.2], axis=1) < 1e-3).mean()
    assert abs(at_start(ours) - at_start(theirs)) < 0.01
    assert energy_distance(ours, theirs) < 0.022
