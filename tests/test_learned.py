"""Learned behaviour spaces: the autoencoders, their training, and TAXONS / STAX inside the search.

References are independent of the code under test: parameter counts derived by hand from the
architectures of SPEC §2, convolutions checked against `lax.conv` and a numpy scatter of
PyTorch's ConvTranspose2d formula, and descriptors checked against a fresh encode.
"""
from __future__ import annotations

import dataclasses
import gc
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import qdjax
from envs.point2d import Point2D
from qdjax import autoencoder as ae_lib
from qdjax import learned


@pytest.fixture(autouse=True)
def _release_compiled():
    # Each test compiles its own autoencoder programs; dropping them between tests keeps the
    # process's peak memory to one test's (the CI machine has 24 GiB).
    yield
    jax.clear_caches()
    gc.collect()


def conv_params(cin, cout, k=4):
    return k * k * cin * cout + cout


def dense_params(n_in, n_out):
    return n_in * n_out + n_out


def test_parameter_counts_match_the_architectures():
    # taxons_text (the text's reading; the ICRA code's bias-free "taxons" is counted in
    # tests/test_autoencoder_fidelity.py)
    taxons = (conv_params(3, 32) + conv_params(32, 128) + conv_params(128, 128) + conv_params(128, 64)
              + 2 * (32 + 128 + 128 + 64)  # encoder BatchNorm scale and bias
              + dense_params(4 * 4 * 64, 1024) + dense_params(1024, 256) + dense_params(256, 10)
              + dense_params(10, 256) + dense_params(256, 512)
              + conv_params(32, 64) + conv_params(64, 32) + conv_params(32, 32) + conv_params(32, 3)
              + 2 * (64 + 32 + 32))  # decoder BatchNorm
    stax = (conv_params(3, 32) + conv_params(32, 64) + conv_params(64, 32) + conv_params(32, 16)
            + dense_params(4 * 4 * 16, 10) + dense_params(10, 256)
            + conv_params(16, 32) + conv_params(32, 64) + conv_params(64, 32) + conv_params(32, 3))
    assert (taxons, stax) == (1_994_157, 156_189)
    for kind, expected in (("taxons_text", taxons), ("stax", stax)):
        s = ae_lib.init_ae(kind, jax.random.key(0))
        assert ae_lib.count_params(s.params) == expected
        frames = jax.random.uniform(jax.random.key(1), (3, 64, 64, 3))
        codes, errors = ae_lib.encode(kind, s, frames)
        rec = ae_lib.reconstruct(kind, s, frames)
        assert codes.shape == (3, 10) and errors.shape == (3,) and rec.shape == (3, 64, 64, 3)
        assert float(rec.min()) >= 0.0  # ReLU output
        np.testing.assert_allclose(errors, np.square(np.asarray(frames) - np.asarray(rec)).mean(axis=(1, 2, 3)),
                                   rtol=1e-5)


def transposed_conv_reference(x, w, b):
    """PyTorch ConvTranspose2d(k=4, s=2, p=1) by its definition: each input pixel scatters the
    kernel into the output at 2i - 1 + k."""
    n, h, wd, _ = x.shape
    out = np.zeros((n, 2 * h + 2, 2 * wd + 2, w.shape[-1]))
    for i in range(h):
        for j in range(wd):
            for ky in range(4):
                for kx in range(4):
                    out[:, 2 * i + ky, 2 * j + kx] += x[:, i, j] @ w[ky, kx]
    return out[:, 1:2 * h + 1, 1:2 * wd + 1] + b


@pytest.mark.parametrize("backend", ["cpu", "accelerator"])
def test_convolutions_match_references(backend, monkeypatch):
    if backend == "accelerator":  # the native-convolution path that GPUs take
        monkeypatch.setattr(ae_lib.jax, "default_backend", lambda: "gpu")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 6, 4, 3)).astype(np.float32)
    w = rng.normal(size=(4, 4, 3, 5)).astype(np.float32)
    b = rng.normal(size=(5,)).astype(np.float32)
    params = {"params": {"kernel": w, "bias": b}}
    conv = ae_lib.Conv(5).apply(params, x)
    ref = jax.lax.conv_general_dilated(x, w, (2, 2), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                       precision="highest") + b
    assert conv.shape == (2, 3, 2, 5)
    np.testing.assert_allclose(conv, ref, atol=1e-4)
    deconv = ae_lib.Deconv(5).apply(params, x)
    assert deconv.shape == (2, 12, 8, 5)
    np.testing.assert_allclose(deconv, transposed_conv_reference(x, w, b), atol=1e-4)


@pytest.fixture(scope="module")
def point():
    return envs.make_env("point2d")


def point_frames(env, n, seed=0):
    positions = jax.random.uniform(jax.random.key(seed), (n, 2), minval=-0.9, maxval=0.9)
    return jax.vmap(env.render)(positions), positions


def test_one_epoch_lowers_the_reconstruction_loss(point):
    frames, positions = point_frames(point, 64)
    s = ae_lib.init_ae("stax", jax.random.key(0))
    before = float(ae_lib.encode("stax", s, frames)[1].mean())
    cfg = ae_lib.TrainConfig(max_epochs=1, batch_size=32)
    s, epochs, loss, _ = ae_lib.train("stax", s, jax.random.key(1), positions, jnp.ones((64,), bool),
                                      jax.vmap(point.render), cfg)
    after = float(ae_lib.encode("stax", s, frames)[1].mean())
    assert int(epochs) == 1 and after < before


def test_padding_changes_nothing():
    """Masked-out samples reach neither the loss, the gradients nor the BatchNorm statistics."""
    rng = np.random.default_rng(0)
    real = rng.uniform(size=(4, 64, 64, 3)).astype(np.float32)
    mask = jnp.array([True] * 4 + [False] * 4)
    s = ae_lib.init_ae("taxons", jax.random.key(0))
    train_step = jax.jit(lambda s, frames, mask: ae_lib.train_step("taxons", s, frames, mask))
    outs = []
    for garbage in (np.zeros((4, 64, 64, 3), np.float32), rng.uniform(size=(4, 64, 64, 3)).astype(np.float32) * 5):
        new, loss = train_step(s, jnp.asarray(np.concatenate([real, garbage])), mask)
        outs.append((new, loss))
    (a, la), (b, lb) = outs
    assert float(la) == pytest.approx(float(lb), rel=1e-6)
    for x, y in zip(jax.tree.leaves((a.params, a.batch_stats)), jax.tree.leaves((b.params, b.batch_stats))):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    # ...and an all-padding batch leaves the state untouched.
    same, _ = train_step(s, jnp.asarray(np.concatenate([real, real])), jnp.zeros((8,), bool))
    for x, y in zip(jax.tree.leaves(same), jax.tree.leaves(s)):
        np.testing.assert_array_equal(x, y)


def test_early_stopping_stops_on_the_fourth_consecutive_rise():
    def run(errors):
        e = ae_lib.early_stop_init()
        for i, v in enumerate(errors):
            e, stop = ae_lib.early_stop_update(e, jnp.float32(v), patience=3)
            if bool(stop):
                return i
        return None

    assert run([5, 4, 4.1, 4.2, 4.3, 4.4, 4.5]) == 5  # rises at 2, 3, 4 tolerated; the 4th stops
    assert run([5, 4, 4.1, 4.2, 4.3, 3.9, 4.0, 4.1, 4.2]) is None  # a new best resets the count
    assert run([5, 4, 4.1, 4.2, 4.3, 3.9, 4.0, 4.1, 4.2, 4.0]) == 9  # rises are against the best


def test_training_schedule_is_triangular():
    assert ae_lib.training_chunks(30) == [1, 3, 6, 10, 15, 21, 28]


def stored_matches_fresh_encode(space, ae, ind, mask):
    mask = np.asarray(mask).astype(bool)
    d, s = space.describe(ae, ind.render_states)
    np.testing.assert_allclose(np.asarray(ind.descriptor)[mask], np.asarray(d)[mask], atol=2e-5)
    np.testing.assert_allclose(np.asarray(ind.surprise)[mask], np.asarray(s)[mask], atol=2e-5)


TINY_NS = dict(generation={"population": 10, "k": 5}, descriptor={"interval": 2, "epochs": 1})
TINY_STAX = dict(generation={"population": 10, "k": 5}, scheduler={"chunk_size": 80})


def test_taxons_descriptors_equal_a_fresh_encode_after_training(point):
    algo = qdjax.make("taxons", point, 200, **TINY_NS)
    s = algo.init(jax.random.key(0))
    step = jax.jit(algo.step)
    init_params = s.descriptor.ae.params
    s, m = step(s)
    assert int(m.ae_trainings) == 0
    s, m = step(s)  # the second generation trains
    assert int(m.ae_trainings) == 1 and int(m.ae_epochs) == 1
    assert any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(init_params), jax.tree.leaves(s.descriptor.ae.params)))
    space = algo.descriptor.space(algo.task)
    stored_matches_fresh_encode(space, s.descriptor.ae, s.archive.data, s.archive.mask)
    stored_matches_fresh_encode(space, s.descriptor.ae, s.population, np.ones(10, bool))


def test_nt_never_changes_its_autoencoder(point):
    algo = qdjax.make("nt", point, 200, **TINY_NS)
    s = algo.init(jax.random.key(0))
    before = jax.tree.leaves(s.descriptor.ae)
    step = jax.jit(algo.step)
    for _ in range(4):
        s, m = step(s)
    assert int(m.ae_trainings) == 2  # the schedule ran ...
    for x, y in zip(before, jax.tree.leaves(s.descriptor.ae)):  # ... and the AE never moved
        np.testing.assert_array_equal(x, y)


def test_reset_reinitialises_the_autoencoder(point):
    algo = qdjax.make("stax_nt_reset", point, 400, **TINY_STAX)
    part = algo.descriptor
    space = part.space(algo.task)
    lr = part.init(jax.random.key(3), algo.task, algo)
    rs = jnp.zeros((4, 5, point.render_state_size))
    mask = jnp.ones((4,), bool)
    key = jax.random.key(9)
    new, changed = learned.update(space, part, lr, key, rs, mask)  # due: the first training time
    assert bool(changed)
    fresh = ae_lib.init_ae("stax", jax.random.split(key)[0])
    for x, y in zip(jax.tree.leaves(new.ae), jax.tree.leaves(fresh)):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(new.ae.params), jax.tree.leaves(lr.ae.params)))
    later, changed = learned.update(space, part, new, key, rs, mask)  # interval 2: not due yet
    assert not bool(changed)
    for x, y in zip(jax.tree.leaves(later.ae), jax.tree.leaves(new.ae)):
        np.testing.assert_array_equal(x, y)


@dataclasses.dataclass(frozen=True, eq=False)
class GenerousPoint(Point2D):
    """Point2D with wide reward areas, so that a tiny STAX run has emitters to re-encode."""

    reward_radii: ClassVar[np.ndarray] = np.array([0.8, 0.6], np.float32)


@pytest.fixture(scope="module")
def stax_run():
    """STAX steps on Point2D (two reward areas) until its emitters have run: the first step and
    the third (exploration chunks 1 and 3) train."""
    algo = qdjax.make("stax", GenerousPoint(), 2000, generation={"population": 10, "k": 5}, scheduler={"chunk_size": 200},
                      descriptor={"epochs": 2})
    s = algo.init(jax.random.key(1))
    step = jax.jit(algo.step)
    s, m1 = step(s)
    for _ in range(5):
        s, m = step(s)
        if int(m.emitters_created) > 0:
            break
    return algo, s, m1, m


def test_stax_reencodes_everything_stored(stax_run):
    algo, s, m1, m2 = stax_run
    assert int(m1.ae_trainings) == 1 and int(m2.ae_trainings) == ae_lib.training_chunks(int(m2.explore_chunks)).__len__()
    assert int(m2.emitters_created) > 0 and int(m2.exploit_chunks) > 0
    space, ae, x = algo.descriptor.space(algo.task), s.descriptor.ae, s.exploitation
    # Stored before the last training time and re-encoded then, or described since with the same AE:
    stored_matches_fresh_encode(space, ae, s.archive.data, s.archive.mask)
    stored_matches_fresh_encode(space, ae, x.reward_archive.data, x.reward_archive.mask)
    stored_matches_fresh_encode(space, ae, s.population, np.ones(10, bool))
    stored_matches_fresh_encode(space, ae, x.candidates.ancestor, x.candidates.valid)
    stored_matches_fresh_encode(space, ae, x.emitters.pop, np.repeat(np.asarray(x.emitters.active)[:, None], 6, 1))
    assert s.population.descriptor.shape == (10, 50)  # 5 frames x 10 codes


def test_stax_right_after_training_matches_fresh_encode(point):
    algo = qdjax.make("stax", point, 600, **TINY_STAX, descriptor={"epochs": 2})
    s = algo.init(jax.random.key(1))
    s = jax.jit(algo.explore_chunk)(s)  # exploration chunk 1 ends with a training and a re-encode
    assert int(s.descriptor.status.trainings) == 1
    ae, space = s.descriptor.ae, algo.descriptor.space(algo.task)
    stored_matches_fresh_encode(space, ae, s.offspring, s.offspring_valid)
    stored_matches_fresh_encode(space, ae, s.exploitation.candidates.ancestor, s.exploitation.candidates.valid)


def test_stax_with_an_untrained_ae_and_no_reward_runs():
    env = envs.make_env("hardmaze", episode_length=20)  # no reward area is reachable in 20 steps
    algo = qdjax.make("stax_nt", env, 400, **TINY_STAX)
    s = algo.init(jax.random.key(0))
    step = jax.jit(algo.step)
    for _ in range(algo.n_steps):
        s, m = step(s)
    assert int(m.evaluations) == 400 and int(m.emitters_created) == 0 and int(m.reward_archive_size) == 0
    assert np.isfinite(float(m.mean_surprise)) and float(m.mean_surprise) > 0


def test_public_api_jit_and_vmap_over_seeds(point):
    """`stax_init, stax_step = qdjax.functions(...)`: vmap over seeds equals separate runs."""
    init, step = qdjax.functions("stax", point, 300, **TINY_STAX, descriptor={"epochs": 1})
    keys = jax.random.split(jax.random.key(5), 2)
    batched, bm = jax.jit(jax.vmap(step))(jax.vmap(init)(keys))
    assert bm.ae_trainings.tolist() == [1, 1]
    for i in range(2):
        single, sm = jax.jit(step)(init(keys[i]))
        assert int(sm.evaluations) == int(bm.evaluations[i])
        np.testing.assert_allclose(bm.ae_loss[i], sm.ae_loss, rtol=1e-3)
        np.testing.assert_allclose(batched.population.genome[i], single.population.genome, atol=1e-5)


@pytest.mark.slow
def test_taxons_explores_more_than_random_baselines():
    """HardMaze, 4,000 evaluations, 3 seeds: TAXONS (trained every 5 generations) covers more of
    the maze than RNS and RS."""
    from qdjax.run import run_search

    env = envs.make_env("hardmaze")
    coverage = {}
    for name, kw in (("rs", {}), ("rns", {}), ("taxons", dict(descriptor={"interval": 5, "epochs": 1}))):
        _, history, _ = run_search(qdjax.make(name, env, 4000, **kw), [0, 1, 2])
        coverage[name] = history.final("coverage")
    assert coverage["taxons"].mean() > coverage["rns"].mean() + 1.0
    assert coverage["taxons"].mean() > coverage["rs"].mean() + 1.0


def test_distance_correlation_against_hand_cases():
    from qdjax.analysis import distance_correlation

    rng = np.random.default_rng(0)
    pts = rng.uniform(size=(200, 2))
    rot = np.array([[0.6, -0.8], [0.8, 0.6]])
    assert distance_correlation(3.0 * pts @ rot.T + 1.0, pts) == pytest.approx(1.0)  # a similarity: 1
    assert abs(distance_correlation(rng.uniform(size=(200, 10)), pts)) < 0.1  # unrelated: ~0
    # A 1-D embedding of 2-D points keeps part of the geometry.
    assert 0.3 < distance_correlation(pts[:, :1], pts) < 0.95
    assert np.isnan(distance_correlation(pts[:2], pts[:2]))


def test_cli_writes_learned_analysis(tmp_path):
    import json

    from qdjax.cli import main

    out = tmp_path / "taxons"
    main(["run", "taxons", "point2d", "--budget", "200", "--seeds", "1", "--out", str(out), "--no-progress",
          "--set", "generation.population=10", "--set", "generation.k=5", "--set", "descriptor.interval=2",
          "--set", "descriptor.epochs=1"])
    summary = json.loads((out / "summary.json").read_text())
    (corr,) = summary["learned_gt_correlation"]
    assert -1.0 <= corr <= 1.0
    assert (out / "reconstructions.png").stat().st_size > 1000
    assert "reconstructions.png" in summary["files"]
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"ae_trainings", "ae_loss", "mean_surprise"} <= set(header)
