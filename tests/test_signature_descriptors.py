"""The Signatures chapter's descriptors: the signature accumulated inside the rollout equals the
signature of the recorded path (the authors' path: descriptors after each step, the initial
state dropped; TIME-SIGN's time channel as their code builds it), the sizes of the thesis, zero
increments after an early end, and coverage along the trajectory on a hand-built archive."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import qdjax
from envs.base import PathSignature, evaluate
from qdjax import analysis, signatures


@pytest.fixture(scope="module")
def ball():
    return envs.make_env("collectball", episode_length=60)


@pytest.fixture(scope="module")
def genomes(ball):
    return jax.random.normal(jax.random.key(0), (4, ball.controller.genome_size))


@pytest.mark.parametrize("depth,time,size", [(5, False, 62), (5, True, 363), (2, False, 6), (2, True, 12)])
def test_online_signature_equals_the_recorded_paths(ball, genomes, depth, time, size):
    T = ball.episode_length
    every_step = tuple(range(T))  # the descriptor after steps 1 .. T: the authors' observations
    r = jax.jit(lambda g: evaluate(ball, g, indices=every_step, signature=PathSignature(depth, time)))(genomes)
    path = np.asarray(r.points, np.float64)  # (B, T, 2)
    if time:  # np.linspace(0, len(traj), num=len(obs)) / traj_max_len, len(traj) = T + 1
        channel = np.linspace(0, T + 1, T) / T
        path = np.concatenate([path, np.broadcast_to(channel[None, :, None], (len(path), T, 1))], -1)
    want = np.asarray(signatures.signature(jnp.asarray(path, jnp.float32), depth))
    assert r.signature.shape == (4, size) == want.shape
    np.testing.assert_allclose(np.asarray(r.signature), want, rtol=2e-4, atol=2e-6)
    # Level 1 is the total increment: from the first observation (after step 1) to the last.
    np.testing.assert_allclose(np.asarray(r.signature)[:, :2], path[:, -1, :2] - path[:, 0, :2], atol=1e-5)


def test_log_signature_online_equals_the_batch_one(ball, genomes):
    r = jax.jit(lambda g: evaluate(ball, g, indices=tuple(range(60)), signature=PathSignature(5, log=True)))(genomes)
    want = signatures.log_signature(r.points, 5)
    assert r.signature.shape == (4, 14)
    np.testing.assert_allclose(np.asarray(r.signature), np.asarray(want), rtol=2e-4, atol=2e-6)


def test_increments_stop_after_an_early_end():
    """The redundant arm ends early for most random genomes: the signature of the whole 100-step
    episode equals the signature of its path up to the end, the time channel included."""
    arm = envs.make_env("redundant_arm")
    g = jax.random.normal(jax.random.key(3), (16, arm.controller.genome_size))
    spec = PathSignature(3, time=True)
    r = jax.jit(lambda g: evaluate(arm, g, indices=tuple(range(100)), signature=spec))(g)
    steps = np.asarray(r.steps)
    assert (steps < 100).any()
    dt = 101 / (99 * 100)
    for i in np.flatnonzero(steps < 100)[:4]:
        n = max(int(steps[i]), 1)
        pts = np.asarray(r.points[i, :n], np.float64)
        path = np.concatenate([pts, (np.arange(n) * dt)[:, None]], -1)
        want = np.asarray(signatures.signature(jnp.asarray(path, jnp.float32), 3))
        np.testing.assert_allclose(np.asarray(r.signature[i]), want, rtol=2e-4, atol=2e-6)


def test_signature_searches_run_with_the_thesis_sizes(ball):
    for name, size in (("sign", 62), ("time_sign", 363), ("sign_k2", 6), ("time_sign_k2", 12)):
        algo = qdjax.make(name, ball, 140, generation={"population": 20})
        s = jax.jit(algo.init)(jax.random.key(0))
        s, m = jax.jit(algo.step)(s)
        assert s.population.descriptor.shape == (20, size) and int(m.evaluations) == 60


def test_time_coverage_of_a_hand_built_archive():
    """Point2D's one step reaches the final point at once: whatever the time, an archive's
    coverage is that of its final points; the archive at an earlier generation is its first
    members."""
    env = envs.make_env("point2d")
    genomes = np.zeros((6, 3), np.float32)
    genomes[:, 2] = np.array([-4.0, -2.0, 0.0, 2.0, 4.0, 4.0])  # the bias moves the point along the diagonal
    cov = analysis.time_coverage(env, genomes, {1: 2, 3: 6}, n_times=5)
    assert set(cov) == {1, 3}
    np.testing.assert_allclose(cov[1], np.full(5, 100 * 2 / 2500))  # 2 distinct cells
    np.testing.assert_allclose(cov[3], np.full(5, 100 * 5 / 2500))  # 5 distinct cells (the last twice)
    assert analysis.trajectory_indices(2000, 5) == (0, 500, 1000, 1500, 1999)
    counts = analysis.archive_counts(np.array([100, 300, 500, 700]), np.array([0, 5, 10, 15]), 100, 200,
                                     generations=(1, 2, 9))
    assert counts == {1: 5, 2: 10, 3: 15}
