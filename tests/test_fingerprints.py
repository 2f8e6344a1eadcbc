"""Every registry algorithm still gives the results recorded in tests/data/fingerprints.npz
(archives and coverage of a short two-seed run on Point2D): a refactoring that changes any
result fails here. Regenerate with `python tests/fingerprints.py NAME ...` only for a change
meant to alter results, and say why in the commit."""
from __future__ import annotations

import numpy as np
import pytest
from fingerprints import OUT, RUNS, fingerprint

LEARNED = {"taxons", "taxo_n", "taxo_s", "nt", "taxons_stax"} | {n for n in RUNS if n.startswith("stax")}


@pytest.fixture(scope="module")
def recorded():
    with np.load(OUT) as f:
        return dict(f)


PARAMS = [pytest.param(name, marks=[pytest.mark.slow] if name in LEARNED else [], id=name) for name in sorted(RUNS)]


@pytest.mark.parametrize("name", PARAMS)
def test_fingerprint_unchanged(recorded, name):
    now = fingerprint(name)
    want = {k: v for k, v in recorded.items() if k.startswith(f"{name}/")}
    assert sorted(now) == sorted(want)
    for key, value in want.items():
        if np.issubdtype(value.dtype, np.integer):
            np.testing.assert_array_equal(now[key], value, err_msg=key)
        else:
            np.testing.assert_allclose(now[key], value, rtol=1e-5, atol=1e-5, err_msg=key)
