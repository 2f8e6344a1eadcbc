"""Tests of the fused CollectBall rollout (envs/kernels_collectball.py) against the jnp rollout
(envs.base.evaluate), the reference. The kernel's step runs on plain arrays against
`CollectBall.step` on random states (every field, bitwise), its light sensors against
fastsim.light_activated, and the whole kernel in Pallas interpret mode on the CPU over short
episodes: random genomes, and hand-steered genomes in an arena whose balls and basket lie on
the straight path from the start, so that grabbing, carrying, collecting at the basket and
dropping elsewhere certainly happen. Each comparison has a negative control."""
from __future__ import annotations

import functools
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import evaluate, fastsim, kernels, make_env
from envs import kernels_collectball as kc
from envs.collectball import COLLECTED, HELD, ON_FLOOR, BallState, CollectBall
from qdjax.genome import random_genomes

GENES = 93  # MLPController (10, 5, 5, 3): layer 1 at 0..50, layer 2 at 51..76, layer 3 at 77..92
HEADING = 45.0 - 14 * math.pi  # the start heading, 45 rad normalised
START = np.array([100.0, 500.0])


def _on_path(t: float, side: float = 0.0) -> tuple[float, float]:
    """The point t units along the straight path from the start (side units to its right)."""
    c, s = math.cos(HEADING), math.sin(HEADING)
    return (float(START[0] + t * c - side * s), float(START[1] + t * s + side * c))


class PathArena(CollectBall):
    """CollectBall with the basket 45 units along the straight path from the start and three
    balls on it (5 and 20 units along, one 24 along and 5 to the side): a straight driver
    reaches them all within 20 steps and hits the bottom wall after about 45."""

    ball_positions: ClassVar[np.ndarray] = np.array(
        [_on_path(5), _on_path(20), _on_path(24, 5), (450, 450), (450, 75), (225, 225)], np.float32)
    reward_centers: ClassVar[np.ndarray] = np.array([_on_path(45)], np.float32)


def _steered(grab: str, left: float = 1.0, right: float = 1.0) -> np.ndarray:
    """A genome whose wheels turn at about 2 * (left, right) whatever it senses (layer 2
    saturates on its bias, layer 3 weighs it), with the grab output
    "on": always; "toggle": on unless holding (so it grabs, releases the next step, grabs again);
    "bumper": on unless a bumper fired (it carries a ball into a wall and drops it there)."""
    g = np.zeros(GENES, np.float32)
    g[76] = 5.0  # layer 2 bias: its units read squash(5) = 0.99 unless driven
    if grab == "toggle":
        g[9 * 5] = 10.0  # layer 1 unit 0 = the holding flag
    elif grab == "bumper":
        g[3 * 5] = g[4 * 5] = 10.0  # layer 1 unit 0 = a bumper fired
    g[51 + 4] = -10.0  # layer 2 unit 4 = -0.99 when layer 1 unit 0 is on, else +0.99
    for i in range(4):
        g[77 + 3 * i], g[78 + 3 * i] = left, right
        g[79 + 3 * i] = 1.0 if grab == "on" else 0.0
    g[77 + 3 * 4 + 2] = 1.0  # the grab follows layer 2 unit 4
    return g


def _genomes(seed: int, n: int, steered=()) -> jax.Array:
    """n genomes as the searches draw them (N(0, 1) clipped to the bounds), then the steered ones."""
    drawn = np.asarray(random_genomes(jax.random.PRNGKey(seed), n, GENES))
    return jnp.asarray(np.concatenate([drawn, *([_steered(*s)] for s in steered)]))


def _assert_same(ref, out):
    size = 600.0  # descriptors are positions / 600: compare positions, in world units
    np.testing.assert_allclose(np.asarray(out.descriptor) * size, np.asarray(ref.descriptor) * size, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.points) * size, np.asarray(ref.points) * size, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(out.reward), np.asarray(ref.reward))
    np.testing.assert_array_equal(np.asarray(out.area), np.asarray(ref.area))
    np.testing.assert_array_equal(np.asarray(out.steps), np.asarray(ref.steps))
    assert out.render_states.shape == ref.render_states.shape and out.signature is None
    np.testing.assert_allclose(np.asarray(out.render_states), np.asarray(ref.render_states), atol=1e-4)


@functools.lru_cache(maxsize=4)
def _reference(env, indices: tuple[int, ...], with_render: bool = False):
    """The jitted jnp rollout (cached: the negative control reuses its compile)."""
    return jax.jit(lambda g: evaluate(env, g, indices=indices, with_render=with_render, fused=False))


def _compare(env, genomes, indices, **kwargs):
    ref = _reference(env, indices)(genomes)
    out = jax.jit(lambda g: kc.collectball_rollout_pallas(env, g, indices, interpret=True, **kwargs))(genomes)
    return ref, out


#: The default arena over a short episode, shared by the rollout test and its negative control.
SHORT = make_env("collectball", episode_length=100)
SHORT_INDICES = (9, 40, 40, 77, 99)


# --------------------------------------------------------------------------------------------
# The senses and the step, on arrays


def test_lights_match_fastsim_on_random_poses():
    """kc.lights equals fastsim.light_activated exactly (ball sensors in the code's order over 6
    balls on or off the floor, some at the robot's centre; the basket sensors), and the walls
    hide targets that lie inside an aperture."""
    env = make_env("collectball")
    rng = np.random.default_rng(0)
    n = 4096
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))
    x, y = f32(rng.uniform(0, 600, n)), f32(rng.uniform(0, 600, n))
    theta = f32(rng.uniform(-np.pi, np.pi, n))
    bx, by = rng.uniform(0, 600, (n, 6)), rng.uniform(0, 600, (n, 6))
    at_robot = rng.random((n, 6)) < 0.05  # d = 0: the bearing atan2(0, 0) = 0
    bx, by = f32(np.where(at_robot, np.asarray(x)[:, None], bx)), f32(np.where(at_robot, np.asarray(y)[:, None], by))
    on = jnp.asarray(rng.random((n, 6)) < 0.7)
    (ball_axes, basket_axes), aperture = env.light_angles, env.light_aperture_deg
    basket = env.basket.astype(np.float32)

    @jax.jit
    def got(x, y, theta, bx, by, on):
        frames = kc._wall_frames(env.walls, x, y)
        balls = kc.lights(frames, x, y, theta, list(zip(bx.T, by.T, on.T)), ball_axes, aperture)
        bask = kc.lights(frames, x, y, theta, [(basket[0], basket[1], True)], basket_axes, aperture)
        return jnp.stack(balls + bask, -1)

    @jax.jit
    def want(x, y, theta, bx, by, on):
        def one(x, y, t, bx, by, on):
            pose = fastsim.Pose(x, y, t)
            return jnp.concatenate([
                fastsim.light_activated(env.walls, pose, bx, by, on, ball_axes, aperture),
                fastsim.light_activated(env.walls, pose, basket[:1], basket[1:], jnp.ones(1, bool), basket_axes,
                                        aperture)])
        return jax.vmap(one)(x, y, theta, bx, by, on)

    args = (x, y, theta, bx, by, on)
    g, w = np.asarray(got(*args)), np.asarray(want(*args))
    np.testing.assert_array_equal(g, w)
    assert (w.mean(0) > 0.05).all() and (w.mean(0) < 0.8).all()  # every sensor reads both
    # Without walls (line of sight ignored) more sensors would fire: the walls were tested.
    bearing = np.arctan2(np.asarray(by) - np.asarray(y)[:, None], np.asarray(bx) - np.asarray(x)[:, None])
    rel = np.angle(np.exp(1j * (bearing - np.asarray(theta)[:, None])))
    inside = [(np.abs(np.degrees(rel) - a) < aperture / 2 - 0.1) & np.asarray(on) for a in ball_axes]
    hidden = [(ins.any(1) & (w[:, k] == 0)).sum() for k, ins in enumerate(inside)]
    assert min(hidden) > 100


def _random_states(env, n: int, seed: int):
    """n CollectBall states (as numpy fields): anywhere in the arena, a third near the basket;
    each ball within 12 of the robot with probability 1/2; at most one held; random distinct
    dict orders; random stale senses."""
    rng = np.random.default_rng(seed)
    near = rng.random(n) < 1 / 3
    x = np.where(near, env.basket[0] + rng.uniform(-12, 12, n), rng.uniform(20, 580, n))
    y = np.where(near, env.basket[1] + rng.uniform(-12, 12, n), rng.uniform(20, 580, n))
    close = rng.random((n, 6)) < 0.5
    r, a = 12 * np.sqrt(rng.random((n, 6))), rng.uniform(-np.pi, np.pi, (n, 6))
    bx = np.where(close, x[:, None] + r * np.cos(a), rng.uniform(20, 580, (n, 6)))
    by = np.where(close, y[:, None] + r * np.sin(a), rng.uniform(20, 580, (n, 6)))
    status = np.where(rng.random((n, 6)) < 0.2, COLLECTED, ON_FLOOR)
    held = rng.integers(0, 10, n)  # >= 6: none held
    status[np.arange(n)[held < 6], held[held < 6]] = HELD
    order = np.stack([rng.choice(40, 6, replace=False) for _ in range(n)])
    f32 = lambda v: np.asarray(v, np.float32)
    return dict(x=f32(x), y=f32(y), theta=f32(rng.uniform(-np.pi, np.pi, n)), lasers=f32(rng.uniform(0, 100, (n, 3))),
                bumpers=f32(rng.random((n, 2)) < 0.3), lights=f32(rng.random((n, 4)) < 0.5), bx=f32(bx), by=f32(by),
                status=status.astype(np.int32), order=order.astype(np.int32))


@functools.lru_cache(maxsize=2)
def _reference_step(env):
    """CollectBall.step after the controller, vmapped and jitted, on `_random_states`' fields
    (cached: the negative control reuses its compile)."""
    def one(s, g):
        state = BallState(fastsim.Pose(s["x"], s["y"], s["theta"]), s["lasers"], s["bumpers"], s["lights"],
                          jnp.stack([s["bx"], s["by"]], -1), s["status"], s["order"])
        params = env.controller.decode(g)
        new = env.step(state, env.controller(params, env.observe(state)))
        return dict(x=new.pose.x, y=new.pose.y, theta=new.pose.theta, lasers=new.lasers, bumpers=new.bumpers,
                    lights=new.lights, bx=new.balls[:, 0], by=new.balls[:, 1], status=new.status, order=new.order)
    return jax.jit(jax.vmap(one))


def _steps(env, s, genomes):
    """(the env's step, the kernel model's step) from states `s` under `genomes`, as dicts of
    numpy arrays shaped as `_random_states`' fields."""
    refs = {k: jnp.asarray(v) for k, v in kernels.Tables.of(env.pixels).arrays().items()}

    def model(s, g):
        carry = {k: (v if k in ("x", "y", "theta") else list(v.T)) for k, v in s.items()}
        new = kc.BallModel(env).step(carry, list(g.T), refs, jnp.int32(0))
        return {k: (v if k in ("x", "y", "theta") else jnp.stack(v, -1)) for k, v in new.items()}

    s = {k: jnp.asarray(v) for k, v in s.items()}
    ref = _reference_step(env)(s, genomes)
    got = jax.jit(model)(s, genomes)
    return {k: np.asarray(v) for k, v in ref.items()}, {k: np.asarray(v) for k, v in got.items()}


def test_step_matches_env_step_on_random_states():
    """BallModel.step (the kernel's step, on arrays) equals CollectBall.step in every field, on
    random states that grab, collect and drop balls, with several balls within reach."""
    n = 4096
    s = _random_states(SHORT, n, 0)
    ref, got = _steps(SHORT, s, random_genomes(jax.random.PRNGKey(0), n, GENES))
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
    was, now = s["status"], ref["status"]
    taken = ((now == HELD) & (was != HELD)).any(1)
    collected = ((now == COLLECTED) & (was == HELD)).any(1)
    dropped = ((now == ON_FLOOR) & (was == HELD)).any(1)
    assert taken.sum() > 200 and collected.sum() > 50 and dropped.sum() > 200
    assert (ref["order"] != s["order"]).any(1).sum() == dropped.sum()  # a dropped ball is re-inserted last


def test_the_step_comparison_sees_the_dict_order(monkeypatch):
    """The step comparison fails when the kernel grabs the reachable ball of least index instead
    of least dict order."""
    n = 4096  # as above: the same shapes reuse the reference's compile
    s = _random_states(SHORT, n, 1)

    def by_index(reach, order):
        return [r & ~kc._any(reach[:k]) if k else r for k, r in enumerate(reach)]

    monkeypatch.setattr(kc, "first_in_order", by_index)
    ref, got = _steps(SHORT, s, random_genomes(jax.random.PRNGKey(1), n, GENES))
    assert (got["status"] != ref["status"]).any()


# --------------------------------------------------------------------------------------------
# The kernel, interpreted


def test_fused_rollout_matches_evaluate():
    """16 random genomes and 3 steered ones (19 over two programs of 16: padding included) in
    the default arena, 100 steps, 5 samples (one repeated, one before the end)."""
    genomes = _genomes(0, 16, [("on",), ("toggle", 1.0, 0.4), ("bumper", 1.0, -0.2)])
    ref, out = _compare(SHORT, genomes, SHORT_INDICES, block=16)
    _assert_same(ref, out)
    assert out.points.shape == (19, 5, 2)
    assert np.ptp(np.asarray(ref.descriptor)[:16] * 600, axis=0).min() > 10.0  # the random genomes differ


def test_the_rollout_comparison_sees_a_light_error(monkeypatch):
    """The rollout comparison fails when the kernel's light sensors all read 0."""
    genomes = _genomes(0, 16, [("on",), ("toggle", 1.0, 0.4), ("bumper", 1.0, -0.2)])
    monkeypatch.setattr(kc, "lights", lambda frames, x, *args: [jnp.zeros_like(x)] * len(args[-2]))
    ref, out = _compare(SHORT, genomes, SHORT_INDICES, block=16)
    with pytest.raises(AssertionError):
        _assert_same(ref, out)


def _final_states(env, genomes):
    """The final BallState of each genome's jnp rollout (numpy fields)."""
    def one(g):
        params = env.controller.decode(g)
        step = lambda s, _: (env.step(s, env.controller(params, env.observe(s))), None)
        return jax.lax.scan(step, env.reset(), None, length=env.episode_length)[0]
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(genomes))


def test_fused_rollout_grabs_carries_collects_and_drops():
    """In PathArena over 70 steps: "toggle" hops all three path balls to the basket (reward 3),
    "on" carries the first ball to the end, "bumper" carries it into the bottom wall and drops
    it there (reward 0, area -1); a random genome beside them. The kernel's final ball statuses
    (`launch`'s final rows) equal the jnp rollout's, and its Rollout evaluate's, render states
    (the balls where they lie or ride, their statuses) included."""
    env = PathArena(episode_length=70)
    assert kernels.supported(env)
    genomes = _genomes(5, 1, [("toggle",), ("on",), ("bumper",)])
    indices = (19, 44, 69)
    model = kc.BallModel(env, with_render=True)
    launched = jax.jit(lambda g: kernels.launch(model, g, indices, "test", interpret=True))(genomes)
    out = kc.outcomes(env, *launched, with_render=True)
    ref = _reference(env, indices, True)(genomes)
    _assert_same(ref, out)
    assert out.render_states.shape == (4, 3, 20)
    assert len(set(np.asarray(ref.render_states)[:, :, 14:].ravel().tolist())) == 3  # every status shows
    np.testing.assert_array_equal(np.asarray(ref.reward)[1:], [3.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(ref.area)[1:], [0, -1, -1])

    final = _final_states(env, genomes)
    np.testing.assert_array_equal(np.asarray(launched[3]).T, final.status)
    np.testing.assert_array_equal(final.status[1:, :3], [[COLLECTED] * 3, [HELD, ON_FLOOR, ON_FLOOR], [ON_FLOOR] * 3])
    # "bumper" dropped its ball at the wall, 40 units down the path, and pushed on beside it
    assert np.hypot(*(final.balls[3, 0] - env.ball_positions[0])) > 30
    assert np.hypot(*(final.balls[3, 0] - (final.pose.x[3], final.pose.y[3]))) < 5
    assert final.order[3, 0] == 6  # re-inserted last


def test_evaluate_dispatches_collectball_to_its_kernel(monkeypatch):
    """evaluate(fused=True) on a CollectBall calls collectball_rollout_pallas with its samples."""
    calls = []
    monkeypatch.setattr(kc, "collectball_rollout_pallas", lambda env, g, indices, **kw: calls.append((indices, kw)))
    evaluate(SHORT, jnp.zeros((2, GENES)), n_samples=3, rounding="floor", fused=True)
    assert calls == [((33, 66, 99), {"with_render": False, "interpret": jax.default_backend() != "gpu"})]


def test_evaluate_picks_the_kernel_only_where_it_applies(monkeypatch):
    ball = make_env("collectball")
    assert kernels.supported(ball) and kernels.use_fused(ball) == (jax.default_backend() == "gpu")
    assert not kernels.use_fused(make_env("collectball", fused=False))
    assert kernels.use_fused(ball, fused=True) and not kernels.use_fused(ball, fused=False)
    assert kernels.use_fused(ball, fused=True, with_render=True)
    assert not kernels.use_fused(ball, fused=True, signature=object())
    others = [make_env("collectball", **{k: v}) for k, v in (
        ("light_sensors", "distance"), ("light_order", "symmetric"), ("heading_units", "degrees"),
        ("grab_rule", "nearest"), ("collision", "disk"), ("lasers", "exact"))]

    class OwnStep(CollectBall):
        def step(self, state, action, t=None):
            return super().step(state, action, t)

    for other in [*others, OwnStep()]:
        assert not kernels.use_fused(other, fused=True)
    with pytest.raises(ValueError, match="supports CollectBall"):
        kc.collectball_rollout_pallas(others[0], jnp.zeros((2, GENES)), (0,))
