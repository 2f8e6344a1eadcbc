import jax.numpy as jnp
import numpy as np
import pytest

from qdjax import grid


def test_cells_match_numpy_histogram2d():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.2, 1.2, size=(5000, 2)).astype(np.float32)
    # Cells are computed in float32: keep random points off the bin edges by more than rounding.
    scaled = pts * 50
    pts = pts[np.all(np.abs(scaled - np.round(scaled)) > 1e-3, axis=1)]
    # The edges that matter: bounds are inclusive, the upper bound falls in the last bin.
    pts[:8] = [[1.0, 1.0], [0.0, 0.0], [1.0, 0.5], [0.5, 1.0], [0.999, 0.0], [1.001, 0.5], [-1e-3, 0.5], [0.5, 0.51]]
    hist, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=50, range=[[0, 1], [0, 1]])
    g = grid.mark(grid.empty_grid(), jnp.asarray(pts), jnp.ones(len(pts), bool), (0.0, 0.0), (1.0, 1.0))
    np.testing.assert_array_equal(np.asarray(g).reshape(50, 50), hist > 0)
    assert float(grid.coverage(g)) == pytest.approx(100.0 * (hist > 0).mean(), abs=1e-4)
    assert grid.coverage_of_points(pts, (0.0, 0.0), (1.0, 1.0)) == 100.0 * (hist > 0).mean()


def test_masked_points_mark_nothing_and_bounds_are_used():
    pts = jnp.array([[-1.3, -1.3], [1.3, 1.3]])
    g = grid.mark(grid.empty_grid(), pts, jnp.array([True, False]), (-1.35, -1.35), (1.35, 1.35))
    cells = np.flatnonzero(np.asarray(g))
    assert cells.tolist() == [0]  # (-1.3, -1.3) is in the first cell of both axes
