"""Non-dominated sorting, crowding distance and NSGA-II selection against brute-force numpy."""
import jax.numpy as jnp
import numpy as np
import pytest

from qdjax.selection import crowding_distance, nsga2_select, pareto_ranks


def brute_fronts(points):
    """Fronts by repeatedly removing the points no remaining point dominates."""
    remaining = set(range(len(points)))
    ranks = np.zeros(len(points), int)
    r = 0
    while remaining:
        front = {i for i in remaining
                 if not any(np.all(points[j] >= points[i]) and np.any(points[j] > points[i]) for j in remaining)}
        for i in front:
            ranks[i] = r
        remaining -= front
        r += 1
    return ranks


def brute_crowding(points, ranks):
    dist = np.zeros(len(points))
    for r in np.unique(ranks):
        idx = np.flatnonzero(ranks == r)
        for d in range(points.shape[1]):
            order = idx[np.argsort(points[idx, d], kind="stable")]
            vals = points[order, d]
            span = vals[-1] - vals[0]
            dist[order[0]] = dist[order[-1]] = np.inf
            for pos in range(1, len(order) - 1):
                if span > 0:
                    dist[order[pos]] += (vals[pos + 1] - vals[pos - 1]) / span
    return dist


@pytest.mark.parametrize("seed", range(5))
def test_pareto_ranks_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    pts = rng.integers(0, 8, size=(60, 2)).astype(np.float32)  # many ties and duplicates
    mask = rng.random(60) < 0.8
    ranks = np.asarray(pareto_ranks(jnp.asarray(pts), jnp.asarray(mask)))
    np.testing.assert_array_equal(ranks[mask], brute_fronts(pts[mask]))
    assert np.all(ranks[~mask] == 60)


@pytest.mark.parametrize("seed", range(5))
def test_crowding_distance_matches_brute_force(seed):
    rng = np.random.default_rng(100 + seed)
    pts = rng.normal(size=(50, 2)).astype(np.float32)  # continuous: no ties in the sort
    mask = np.ones(50, bool)
    mask[rng.choice(50, 8, replace=False)] = False
    ranks = pareto_ranks(jnp.asarray(pts), jnp.asarray(mask))
    got = np.asarray(crowding_distance(jnp.asarray(pts), ranks, jnp.asarray(mask)))
    want = brute_crowding(pts[mask], brute_fronts(pts[mask]))
    np.testing.assert_allclose(got[mask], want, rtol=1e-5)
    assert np.all(got[~mask] == 0)


def test_nsga2_select_takes_whole_fronts_then_the_least_crowded():
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(40, 2)).astype(np.float32)
    mask = np.ones(40, bool)
    ranks = brute_fronts(pts)
    crowd = brute_crowding(pts, ranks)
    n = 17
    idx, ok = nsga2_select(jnp.asarray(pts), jnp.asarray(mask), n)
    idx = np.asarray(idx)
    assert ok.all() and len(set(idx.tolist())) == n
    # Brute force: sort by (rank, -crowding).
    want = sorted(range(40), key=lambda i: (ranks[i], -crowd[i]))[:n]
    assert set(idx.tolist()) == set(want)


def test_masked_points_are_selected_last():
    pts = jnp.array([[10.0, 10.0], [0.0, 0.0], [1.0, 2.0], [2.0, 1.0]])
    mask = jnp.array([False, True, True, True])
    idx, ok = nsga2_select(pts, mask, 4)
    assert int(idx[-1]) == 0 and not bool(ok[-1]) and bool(ok[:3].all())
    assert set(np.asarray(idx[:2]).tolist()) == {2, 3}
