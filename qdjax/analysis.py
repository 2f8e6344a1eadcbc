"""Analyses of finished runs: how well a learned space mirrors the ground truth, what its
autoencoder reconstructs, and coverage along the trajectory (the Signatures chapter).

`distance_correlation` is SPEC §4's metric: the Pearson correlation between the pairwise
distances of archive members in the learned descriptor space and in the ground-truth space
(final positions), over at most `max_points` members drawn at random. `reconstructions` renders
some archived genomes' final frames and the autoencoder's reconstructions of them, for the
CLI's `reconstructions.png`. `time_coverage` is the chapter's coverage of the novelty archive at
chosen generations, measured at 100 equidistant times of each member's trajectory.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from qdjax import autoencoder as ae_lib
from qdjax.grid import coverage_of_points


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


#: Generations the Signatures chapter reads coverage along the trajectory at.
TIME_COVERAGE_GENERATIONS = (125, 250, 500, 1000, 2500)


def trajectory_indices(episode_length: int, n_times: int) -> tuple[int, ...]:
    """Observation indices (state after i + 1 steps) at n equidistant fractions t of the episode,
    `obs[int(T t)]`, the last observation at t = 1 (the authors' gt_bd(traj[1:], T, ts=t))."""
    t = np.linspace(0.0, 1.0, n_times)
    return tuple(int(min(int(episode_length * f), episode_length - 1)) for f in t)


def time_coverage(env, genomes: np.ndarray, counts: dict[int, int], n_times: int = 100) -> dict[int, np.ndarray]:
    """Coverage (%) of the 50x50 grid at n equidistant times along the trajectory, for the
    archive as it stood at each chosen generation: {generation: (n_times,)}. The archive only
    grows, so the archive at a generation is the first `counts[generation]` entries of the final
    one: one evaluation of the final archive at n sample times gives every generation."""
    from envs.base import evaluate

    n = max(counts.values(), default=0)
    if n == 0:
        return {g: np.zeros(n_times) for g in counts}
    idx = trajectory_indices(env.episode_length, n_times)
    points = np.asarray(jax.jit(lambda g: evaluate(env, g, indices=idx).points)(jnp.asarray(genomes[:n])))
    lo, hi = env.descriptor_low, env.descriptor_high
    return {g: np.array([coverage_of_points(points[:c, t], lo, hi) for t in range(n_times)])
            for g, c in counts.items()}


def archive_counts(evaluations: np.ndarray, archive_size: np.ndarray, pop_size: int, offspring: int,
                   generations=TIME_COVERAGE_GENERATIONS) -> dict[int, int]:
    """{generation: archive size then} for the chosen generations a run reached (generation g
    ends at pop_size + g x offspring evaluations, the NS count), and the run's last step."""
    out = {}
    for g in generations:
        reached = np.flatnonzero(evaluations >= pop_size + g * offspring)
        if len(reached):
            out[int(g)] = int(archive_size[reached[0]])
    last = int(round((evaluations[-1] - pop_size) / offspring))
    out.setdefault(last, int(archive_size[-1]))
    return dict(sorted(out.items()))
