"""Statistics for comparing runs: the thesis's tests and a distance between outcome samples.

`mann_whitney` is the two-sided Mann–Whitney U test (scipy's, exact where scipy chooses it) on
two samples of a final metric, one value per seed; `holm` is the Holm–Bonferroni step-down
correction of a family of p-values, as the thesis applies it across the methods it compares;
`compare` runs a family of comparisons and corrects them together. `energy_distance` measures
how far apart two samples of points are in distribution (0 for the same distribution; used to
check a fused kernel against the jnp rollout, and an env against the authors' outcomes).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np


def energy_distance(x, y) -> float:
    """The (squared) energy distance 2 E|X - Y| - E|X - X'| - E|Y - Y'| of two samples of points
    (n, d) and (m, d), in float64; the V-statistic, so not exactly 0 for two finite samples."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    x, y = x.reshape(len(x), -1), y.reshape(len(y), -1)
    mean_dist = lambda a, b: np.linalg.norm(a[:, None] - b[None], axis=-1).mean()  # noqa: E731
    return float(2 * mean_dist(x, y) - mean_dist(x, x) - mean_dist(y, y))


def mann_whitney(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """(U of a, two-sided p-value) of the Mann–Whitney U test of a against b (scipy). With fewer
    than 2 values on a side there is no test: (nan, nan)."""
    from scipy import stats

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) < 2 or len(b) < 2:
        return float("nan"), float("nan")
    result = stats.mannwhitneyu(a, b, alternative="two-sided")
    return float(result.statistic), float(result.pvalue)


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm–Bonferroni adjusted p-values, in the input's order: sorted ascending, the i-th
    (from 0) of m is multiplied by m - i, made non-decreasing, capped at 1. NaNs stay NaN and do
    not count towards m."""
    p = np.asarray(p_values, np.float64)
    out = np.full(p.shape, np.nan)
    valid = np.flatnonzero(~np.isnan(p))
    m = len(valid)
    running = 0.0
    for rank, i in enumerate(valid[np.argsort(p[valid], kind="stable")]):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out.tolist()


@dataclasses.dataclass(frozen=True)
class Comparison:
    """One test of a family: a against b on one metric, with its raw and Holm-adjusted p-values."""

    a: str
    b: str
    median_a: float
    median_b: float
    u: float
    p: float
    p_holm: float

    def significant(self, alpha: float = 0.05) -> bool:
        return bool(self.p_holm < alpha)


def compare(samples: dict[str, Sequence[float]], pairs: Sequence[tuple[str, str]]) -> list[Comparison]:
    """Mann–Whitney U for each (a, b) of `pairs` over `samples` (name -> one value per seed), the
    family corrected together by Holm–Bonferroni."""
    raw = [(a, b, *mann_whitney(samples[a], samples[b])) for a, b in pairs]
    adjusted = holm([p for *_, p in raw])
    return [Comparison(a, b, float(np.median(samples[a])), float(np.median(samples[b])), u, p, q)
            for (a, b, u, p), q in zip(raw, adjusted)]
