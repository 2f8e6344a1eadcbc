"""Tests of the fused HardMaze rollout (envs/kernels.py) against the jnp rollout (envs.base.evaluate),
the reference: the kernel runs in Pallas interpret mode on the CPU, over short episodes (a long one
would still agree here, bitwise on the CPU, but costs interpret time; on a GPU float rounding differs
and chaotic trajectories drift apart over 2000 steps). The senses are also compared one by one
with envs.fastsim on random poses, walls included."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import evaluate, fastsim, kernels, make_env, sample_indices
from qdjax.genome import random_genomes

GENES = 63  # MLPController (5, 5, 5, 2): layer 1 at 0..25, layer 2 at 26..51, layer 3 at 52..62


def _steered(left: float, right: float) -> np.ndarray:
    """A genome whose wheels turn at about (left, right) whatever it senses: layer 2 saturates at
    squash(5) on its bias and layer 3 weighs that constant input."""
    g = np.zeros(GENES, np.float32)
    g[51] = 5.0  # layer 2 bias
    for i in range(5):
        g[52 + 2 * i], g[53 + 2 * i] = left, right
    return g


def _genomes(seed: int, n: int):
    """n genomes as the searches draw them (N(0, 1) clipped to the bounds), then a straight
    driver, a fast curve and a spin in place."""
    drawn = np.asarray(random_genomes(jax.random.PRNGKey(seed), n, GENES))
    return jnp.asarray(np.concatenate([drawn, [_steered(1.0, 1.0), _steered(1.0, 0.3), _steered(1.0, -1.0)]]))


def _compare(env, genomes, indices, **kwargs):
    ref = jax.jit(lambda g: evaluate(env, g, indices=indices, fused=False))(genomes)
    out = jax.jit(lambda g: kernels.hardmaze_rollout_pallas(env, g, indices, interpret=True, **kwargs))(genomes)
    return ref, out


def _assert_same(ref, out):
    size = 600.0  # descriptors are positions / 600: compare positions, in world units
    np.testing.assert_allclose(np.asarray(out.descriptor) * size, np.asarray(ref.descriptor) * size, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.points) * size, np.asarray(ref.points) * size, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.reward), np.asarray(ref.reward), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(out.area), np.asarray(ref.area))
    np.testing.assert_array_equal(np.asarray(out.steps), np.asarray(ref.steps))
    assert out.render_states.shape == ref.render_states.shape and out.signature is None
    np.testing.assert_allclose(np.asarray(out.render_states), np.asarray(ref.render_states), atol=1e-4)


def test_senses_match_fastsim_on_random_poses():
    """kernels.lasers and kernels.contacts (the kernel's code, on arrays instead of refs) equal
    fastsim.pixel_lasers and pixel_contacts exactly, on poses anywhere in the maze (in walls too)."""
    env = make_env("hardmaze")
    world, robot = env.pixels, env.robot
    tables = kernels.Tables.of(world)
    refs = {k: jnp.asarray(getattr(tables, k)) for k in ("obstacle", "index", "checks", "line")}
    rng = np.random.default_rng(0)
    n = 4096
    x, y = (jnp.asarray(rng.uniform(0.0, 600.0, n).astype(np.float32)) for _ in range(2))
    theta = jnp.asarray(rng.uniform(-np.pi, np.pi, n).astype(np.float32))

    got = jax.jit(lambda x, y, t: jnp.stack(kernels.lasers(robot, world, tables, refs, x, y, t), -1))(x, y, theta)
    want = jax.jit(jax.vmap(lambda x, y, t: fastsim.pixel_lasers(robot, world, fastsim.Pose(x, y, t))))(x, y, theta)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert (np.asarray(want) < robot.laser_range).mean() > 0.3  # the walls are seen

    got = jax.jit(lambda x, y, t: jnp.stack(kernels.contacts(world, jnp.asarray(tables.disk_mask), x, y, t), -1))(x, y, theta)
    want = jax.jit(jax.vmap(lambda x, y, t: jnp.stack(fastsim.pixel_contacts(world, fastsim.Pose(x, y, t)))))(x, y, theta)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    hit, left, right = np.asarray(want).T
    assert hit.mean() > 0.05 and left.sum() > 50 and right.sum() > 50 and (left & right).sum() > 10


def test_fused_rollout_matches_evaluate():
    """16 random genomes and 3 steered ones (19 over two programs of 16: padding included) from
    the usual start, 60 steps, 6 samples (one repeated, one before the end)."""
    env = make_env("hardmaze", episode_length=60)
    indices = (4, 19, 19, 30, 45, 59)
    ref, out = _compare(env, _genomes(0, 16), indices, block=16)
    _assert_same(ref, out)
    assert out.points.shape == (19, 6, 2)


def _bumper_steps(env, genomes):
    """(B, 2) steps at which each robot's left and right bumpers fired, in the jnp rollout."""
    def one(g):
        params = env.controller.decode(g)
        step = lambda s, _: (s := env.step(s, env.controller(params, env.observe(s))), s.bumpers)
        return jax.lax.scan(step, env.reset(), None, length=env.episode_length)[1].sum(0)
    return np.asarray(jax.jit(jax.vmap(one))(genomes))


def test_fused_rollout_matches_evaluate_against_walls():
    """Robots started 16 units from two walls, heading down and a little to the left (into the
    corner): collisions, both bumpers and short laser readings from the first steps on."""
    env = make_env("hardmaze", episode_length=40, start=(25.0, 575.0, 100.0))
    genomes = _genomes(1, 13)
    ref, out = _compare(env, genomes, sample_indices(40, 4))
    _assert_same(ref, out)
    final = np.asarray(ref.descriptor) * 600.0
    assert np.hypot(*(final[13] - (25.0, 575.0))) < 10.0  # the straight driver was stopped by the wall
    assert np.ptp(final[:13], axis=0).min() > 1.0  # the random genomes did not all do the same
    bumped = _bumper_steps(env, genomes) > 0
    assert bumped[:, 0].sum() >= 3 and bumped[:, 1].sum() >= 2  # left and right bumpers were read


def test_the_comparison_sees_a_laser_error(monkeypatch):
    """The rollout comparison fails when the kernel's lasers read one unit short."""
    env = make_env("hardmaze", episode_length=40, start=(25.0, 575.0, 100.0))
    genomes = _genomes(1, 5)
    exact = kernels.lasers

    def short(*args):
        return [jnp.where(r < 100.0, r - 1.0, r) for r in exact(*args)]

    monkeypatch.setattr(kernels, "lasers", short)
    ref, out = _compare(env, genomes, (39,))
    with pytest.raises(AssertionError):
        _assert_same(ref, out)


def test_fused_rollout_under_vmap():
    """Under vmap (seeds of a search run vmapped) the kernel's grid gains an axis: each instance
    keeps its own genomes and samples."""
    env = make_env("hardmaze", episode_length=20)
    genomes = jnp.stack([_genomes(3, 4), _genomes(4, 4)])
    ref = jax.jit(jax.vmap(lambda g: evaluate(env, g, indices=(9, 19), fused=False)))(genomes)
    out = jax.jit(jax.vmap(lambda g: kernels.hardmaze_rollout_pallas(env, g, (9, 19), interpret=True)))(genomes)
    _assert_same(ref, out)


def test_evaluate_runs_the_kernel_when_asked():
    """evaluate(..., fused=True) goes through the kernel (interpreted here) with its samples
    from n_samples and rounding, and its render states (the positions) when asked."""
    env = make_env("hardmaze", episode_length=12)
    genomes = _genomes(2, 2)
    run = lambda fused: jax.jit(lambda g: evaluate(env, g, n_samples=3, rounding="floor", with_render=True,
                                                   fused=fused))(genomes)
    ref, out = run(False), run(True)
    _assert_same(ref, out)
    assert out.render_states.shape == (5, 3, 2)


def test_evaluate_picks_the_kernel_only_where_it_applies(monkeypatch):
    maze = make_env("hardmaze")
    on_gpu = jax.default_backend() == "gpu"
    assert kernels.use_fused(maze) == on_gpu  # by default on a GPU only
    assert not kernels.use_fused(make_env("hardmaze", fused=False))
    assert kernels.use_fused(maze, fused=True) and not kernels.use_fused(maze, fused=False)
    assert kernels.use_fused(maze, fused=True, with_render=True)
    assert not kernels.use_fused(maze, fused=True, signature=object())
    for other in (make_env("hardmaze", collision="disk"), make_env("hardmaze", lasers="exact"),
                  make_env("hardmaze", controller_kind="taxons"), make_env("redundant_arm")):
        assert not kernels.use_fused(other, fused=True)
    with pytest.raises(ValueError, match="supports HardMaze"):
        kernels.hardmaze_rollout_pallas(make_env("hardmaze", collision="disk"), jnp.zeros((2, GENES)), (0,))


def test_default_block_spreads_small_batches():
    assert kernels.default_block(200) == 16 and kernels.default_block(3000) == 16
    assert kernels.default_block(32768) == 128 and kernels.default_block(1) == 16
