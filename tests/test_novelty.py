import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdjax.novelty import knn_novelty, pairwise_distances


def brute_force_novelty(queries, reference, mask, k, skip_self):
    """The authors' rule: sort the distances to the valid references, drop the nearest (the
    query itself) and average the next k (fewer if there are fewer)."""
    valid_ref = reference[mask]
    out = []
    for q in queries:
        d = np.sort(np.sqrt(((valid_ref - q) ** 2).sum(-1)))
        d = d[1 : k + 1] if skip_self else d[:k]
        out.append(d.mean() if len(d) else 0.0)
    return np.array(out)


@pytest.mark.parametrize("dim", [2, 10, 40])
def test_knn_novelty_matches_brute_force_with_masked_entries(dim):
    rng = np.random.default_rng(dim)
    reference = rng.normal(size=(300, dim)).astype(np.float32)
    mask = rng.random(300) < 0.6
    mask[:50] = True  # the queries are members of the reference set
    queries = reference[:50]
    # Garbage in padding rows must not matter.
    reference[~mask] = 1e6 * rng.normal(size=((~mask).sum(), dim))
    got = knn_novelty(jnp.asarray(queries), jnp.asarray(reference), jnp.asarray(mask), 15)
    want = brute_force_novelty(queries, reference, mask, 15, skip_self=True)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5)


def test_knn_novelty_of_outside_queries_does_not_skip():
    rng = np.random.default_rng(0)
    reference = rng.uniform(size=(40, 2)).astype(np.float32)
    mask = np.ones(40, bool)
    queries = rng.uniform(size=(7, 2)).astype(np.float32)
    got = knn_novelty(jnp.asarray(queries), jnp.asarray(reference), jnp.asarray(mask), 5, queries_in_reference=False)
    np.testing.assert_allclose(np.asarray(got), brute_force_novelty(queries, reference, mask, 5, False), rtol=1e-5)


def test_fewer_valid_neighbours_than_k_averages_those_that_exist():
    reference = np.array([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0], [100.0, 100.0]], np.float32)
    mask = np.array([True, True, True, False])
    got = knn_novelty(jnp.asarray(reference[:1]), jnp.asarray(reference), jnp.asarray(mask), 15)
    assert float(got[0]) == pytest.approx((5.0 + 10.0) / 2)


def test_pairwise_distances_both_paths_agree():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(20, 30)), rng.normal(size=(25, 30))
    want = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1))
    np.testing.assert_allclose(np.asarray(pairwise_distances(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))),
                               want, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(pairwise_distances(jnp.asarray(a[:, :3], jnp.float32), jnp.asarray(b[:, :3], jnp.float32))),
                               np.sqrt(((a[:, None, :3] - b[None, :, :3]) ** 2).sum(-1)), rtol=1e-5)


def test_knn_novelty_jits_and_vmaps():
    key = jax.random.key(0)
    ref = jax.random.uniform(key, (3, 60, 2))
    mask = jnp.ones((3, 60), bool)
    f = jax.jit(jax.vmap(lambda r, m: knn_novelty(r[:10], r, m, 5)))
    out = f(ref, mask)
    assert out.shape == (3, 10)
    np.testing.assert_allclose(np.asarray(out[1]), np.asarray(knn_novelty(ref[1, :10], ref[1], mask[1], 5)), rtol=1e-6)
