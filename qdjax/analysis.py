"""Analysis of learned behaviour spaces (TAXONS, STAX): how well the autoencoder's space mirrors
the ground truth, and what it reconstructs.

`distance_correlation` is SPEC §4's metric: the Pearson correlation between the pairwise
distances of archive members in the learned descriptor space and in the ground-truth space
(final positions), over at most `max_points` members drawn at random. `reconstructions` renders
some archived genomes' final frames and the autoencoder's reconstructions of them, for the
CLI's `reconstructions.png`.
"""
from __future__ import annotations

import jax
import numpy as np

from qdjax import autoencoder as ae_lib


def pairwise_distances(x: np.ndarray) -> np.ndarray:
    """The upper-triangle Euclidean distances of the rows of x, in float64."""
    x = np.asarray(x, np.float64)
    d = np.sqrt(np.maximum(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1), 0.0))
    return d[np.triu_indices(len(x), 1)]


def distance_correlation(descriptors: np.ndarray, points: np.ndarray, max_points: int = 1000, seed: int = 0) -> float:
    """Pearson correlation of pairwise distances, learned vs ground truth (nan below 3 points
    or when either set of distances is constant)."""
    n = len(descriptors)
    if n < 3:
        return float("nan")
    idx = np.random.default_rng(seed).permutation(n)[:max_points]
    a, b = pairwise_distances(descriptors[idx]), pairwise_distances(points[idx])
    if a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def reconstructions(space, ae: ae_lib.AEState, render_states: np.ndarray, n: int = 8):
    """(frames, reconstructions) (n, 64, 64, 3) of the final frames of the first n render states
    (N, K, R)."""
    rs = np.asarray(render_states)[:n, -1]
    frames = space.render(jax.numpy.asarray(rs))
    return np.asarray(frames), np.asarray(ae_lib.reconstruct(space.kind, ae, frames))
