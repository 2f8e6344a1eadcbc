"""Non-dominated sorting, crowding distance and NSGA-II selection against brute-force numpy."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from qdjax.selection import authors_crowding_distance, crowding_distance, nsga2_select, pareto_fronts, pareto_ranks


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
    idx, ok = nsga2_select(jnp.asarray(pts), jnp.asarray(mask), n, crowding="deb")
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


def authors_sort(v1, v2):
    """The authors' fast non-dominated sort (STAX core/evolvers/utils.py), as written."""
    n = len(v1)
    S, fronts, count = [[] for _ in range(n)], [[]], [0] * n
    for p in range(n):
        for q in range(n):
            if (v1[p] > v1[q] and v2[p] > v2[q]) or (v1[p] >= v1[q] and v2[p] > v2[q]) or (v1[p] > v1[q] and v2[p] >= v2[q]):
                S[p].append(q)
            elif (v1[q] > v1[p] and v2[q] > v2[p]) or (v1[q] >= v1[p] and v2[q] > v2[p]) or (v1[q] > v1[p] and v2[q] >= v2[p]):
                count[p] += 1
        if count[p] == 0:
            fronts[0].append(p)
    i = 0
    while fronts[i]:
        nxt = []
        for p in fronts[i]:
            for q in S[p]:
                count[q] -= 1
                if count[q] == 0:
                    nxt.append(q)
        i += 1
        fronts.append(nxt)
    return fronts[:-1]


def authors_crowding(v1, v2, front):
    """Their crowding distance: distance[k] from the k-th element in *sorted* order."""
    def sort_by_value(values):
        vals, out = list(values), []
        while len(out) != len(front):
            m = vals.index(min(vals))
            if m in front:
                out.append(m)
            vals[m] = math.inf
        return out

    d = [0.0] * len(front)
    s1, s2 = sort_by_value(v1), sort_by_value(v2)
    d[0] = d[-1] = math.inf
    for values, srt in ((v1, s1), (v2, s2)):
        for k in range(1, len(front) - 1):
            span = max(values) - min(values)
            d[k] = math.inf if span == 0 else d[k] + (values[srt[k + 1]] - values[srt[k - 1]]) / span
    return d


def authors_select(v1, v2, n):
    used, last = [], None
    total = 0
    for front in authors_sort(v1, v2):
        total += len(front)
        if total > n:
            last = front
            break
        used += front
    missing = n - len(used)
    if missing > 0:
        d = np.asarray(authors_crowding(v1, v2, last))
        used += [last[i] for i in np.argsort(d, kind="stable")[::-1][:missing]]
    return used


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_authors_fronts_and_crowding_as_their_code_computes_them(seed):
    rng = np.random.default_rng(seed)
    # Rounded values: ties within and across fronts, like many zero rewards.
    pts = np.round(rng.normal(size=(36, 2)), 1).astype(np.float32)
    v1, v2 = pts[:, 0].tolist(), pts[:, 1].tolist()
    ranks, positions = (np.asarray(a) for a in pareto_fronts(jnp.asarray(pts), jnp.ones(36, bool)))
    for r, front in enumerate(authors_sort(v1, v2)):
        assert [int(np.flatnonzero((ranks == r) & (positions == k))[0]) for k in range(len(front))] == front
        got = np.asarray(authors_crowding_distance(jnp.asarray(pts), jnp.asarray(ranks), jnp.asarray(positions),
                                                   jnp.ones(36, bool)))[front]
        np.testing.assert_allclose(got, authors_crowding(v1, v2, front), rtol=1e-5)
    for n in (5, 17, 30):
        idx, ok = nsga2_select(jnp.asarray(pts), jnp.ones(36, bool), n)
        assert np.asarray(idx).tolist() == authors_select(v1, v2, n) and bool(ok.all())


def test_authors_crowding_hand_case():
    """One front of four points on a line: their code gives the k-th point (in index order)
    the gap around the k-th in sorted order; the ends of the index order get inf."""
    pts = jnp.array([[0.3, 0.7], [0.0, 1.0], [0.9, 0.1], [0.6, 0.4]])  # one front, sorted by x: 1, 0, 3, 2
    ranks, positions = pareto_fronts(pts, jnp.ones(4, bool))
    assert np.asarray(ranks).tolist() == [0, 0, 0, 0] and np.asarray(positions).tolist() == [0, 1, 2, 3]
    d = np.asarray(authors_crowding_distance(pts, ranks, positions, jnp.ones(4, bool)))
    # position 1 (point 1): sorted neighbours of sorted slot 1 are points 1 and 3 in x: (0.6 - 0.0) / 0.9;
    # in y sorted ascending (2, 3, 0, 1): slot 1's neighbours 2 and 0: (0.7 - 0.1) / 0.9.
    np.testing.assert_allclose(d, [np.inf, 0.6 / 0.9 + 0.6 / 0.9, (0.9 - 0.3) / 0.9 + (1.0 - 0.4) / 0.9, np.inf],
                               rtol=1e-5)
