"""qdjax.stats against scipy's own results and a Holm case worked by hand; the report's claim
verdicts on samples whose answer is known."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sp

from qdjax import report, stats

A = [83.1, 84.0, 82.7, 85.2, 83.9, 84.4]
B = [78.0, 79.4, 77.2, 80.1, 78.8, 76.9]
C = [83.0, 84.1, 82.5, 85.0, 84.0, 84.6]


def test_mann_whitney_is_scipys_two_sided_test():
    for a, b in ((A, B), (A, C), (B, C), ([1.0, 2.0, 2.0, 3.0], [2.0, 3.0, 3.0, 4.0, 5.0])):
        ref = sp.mannwhitneyu(a, b, alternative="two-sided")
        assert stats.mann_whitney(a, b) == (pytest.approx(ref.statistic), pytest.approx(ref.pvalue))
    # Every A above every B: U = 36, and the exact two-sided p is 2 / C(12, 6).
    u, p = stats.mann_whitney(A, B)
    assert u == 36 and p == pytest.approx(2 / 924)
    assert all(np.isnan(stats.mann_whitney([1.0], B)))


def test_holm_by_hand():
    # m = 4: sorted 0.01, 0.02, 0.03, 0.04 -> 0.04, 0.06, 0.06 (kept monotone), 0.04 -> 0.06.
    assert stats.holm([0.03, 0.01, 0.04, 0.02]) == pytest.approx([0.06, 0.04, 0.06, 0.06])
    assert stats.holm([0.5, 0.001]) == pytest.approx([0.5, 0.002])
    assert stats.holm([0.6, 0.4]) == pytest.approx([0.8, 0.8])  # 2 x 0.4, then max(0.8, 0.6)
    out = stats.holm([0.01, float("nan"), 0.02])  # NaN: not counted, kept
    assert out[0] == pytest.approx(0.02) and np.isnan(out[1]) and out[2] == pytest.approx(0.02)


def test_energy_distance():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 2))
    assert stats.energy_distance(x, x) == pytest.approx(0.0, abs=1e-12)
    near, far = stats.energy_distance(x, rng.normal(size=(300, 2))), stats.energy_distance(x, x + 1.0)
    assert near < 0.05 < far
    # 1-D: scipy's energy_distance is the square root of this statistic (its V-statistic form).
    y = rng.normal(0.5, 1.0, size=200)
    assert np.sqrt(stats.energy_distance(x[:200, :1], y[:, None])) == pytest.approx(
        sp.energy_distance(x[:200, 0], y), rel=1e-9)


def claim(kind, b=("b",), env=("e",), **kw):
    return {"id": "c", "text": "t", "kind": kind, "metric": "coverage", "a": "a", "b": list(b), "env": list(env), **kw}


def test_claim_verdicts():
    samples = {("e", "a"): A, ("e", "b"): B, ("e", "c"): C}
    assert report.test_claim(claim("greater"), samples)["verdict"] == "holds"
    assert report.test_claim(claim("less"), samples)["verdict"] == "does not hold"  # significant, other way
    assert report.test_claim(claim("greater", b=("c",)), samples)["verdict"] == "does not hold"  # testable, not significant
    assert report.test_claim(claim("similar", b=("c",)), samples)["verdict"] == "holds"
    assert report.test_claim(claim("similar", b=("b",), tolerance=0.01), samples)["verdict"] == "does not hold"
    few = {("e", "a"): A[:3], ("e", "b"): B[:3]}  # 3 vs 3: the smallest p is 0.1
    r = report.test_claim(claim("greater"), few)
    assert r["verdict"] == "not testable at this scale" and "0.1" in r["why"]
    assert report.test_claim(claim("greater", b=("x",)), samples)["verdict"] == "not testable at this scale"
    # Holm over the claim's comparisons: two envs with 4 seeds each reach p = 2/70 x 2 > 0.05.
    four = {(e, k): v[:4] for e in ("e", "f") for k, v in (("a", A), ("b", B))}
    assert report.test_claim(claim("greater", env=("e", "f")), four)["verdict"] == "not testable at this scale"
    assert report.test_claim(claim("greater", env=("e",)), four)["verdict"] == "holds"


def test_a_claim_is_tested_on_the_envs_that_ran_and_constant_samples_say_nothing():
    samples = {("e", "a"): A, ("e", "b"): B, ("f", "a"): None, ("f", "b"): B}
    r = report.test_claim(claim("greater", env=("e", "f")), samples)
    assert r["verdict"] == "holds" and r["envs_not_run"] == ["f"] and "(not run: f)" in r["why"]
    zeros = {("e", "a"): [0.0] * 6, ("e", "b"): [0.0] * 6}
    r = report.test_claim(claim("greater"), zeros)
    assert r["verdict"] == "not testable at this scale" and "every seed of every cell gives 0" in r["why"]
