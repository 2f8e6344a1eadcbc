"""Every registry algorithm still gives the results recorded in tests/data/fingerprints.npz
(archives and coverage of a short two-seed run on Point2D): a refactoring that changes any
result fails here. Regenerate with `python tests/fingerprints.py NAME ...` only for a change
meant to alter results, and say why in the commit.

The runs are made in one child process with XLA's default flags: the test session compiles
without LLVM optimisation (tests/xla_flags.py), which reorders a few float sums, and CMA-ME and
the learned spaces amplify that last bit; a fingerprint must be what a user's run gives.

The learned entries (slow tests) are also machine-dependent: on one and the same commit, the
TAXONS family's archives changed with the CPU devices XLA was given (measured with
--xla_force_host_platform_device_count=4), and its recorded entries did not reproduce on a later
machine from the commit that recorded them. So a learned mismatch is first checked by running
the recording commit (`git log tests/data/fingerprints.npz`) on the same machine: if it gives
what HEAD gives, the machine changed, not the code, and the entries are regenerated."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xla_flags
from fingerprints import OUT, RUNS

LEARNED = {"taxons", "taxo_n", "taxo_s", "nt", "taxons_stax"} | {n for n in RUNS if n.startswith("stax")}
SCRIPT = Path(__file__).with_name("fingerprints.py")
LEARNED_HINT = " (a learned space: if the recording commit gives this too on this machine, the machine changed; see the module docstring)"


@pytest.fixture(scope="module")
def recorded():
    with np.load(OUT) as f:
        return dict(f)


@pytest.fixture(scope="module")
def now(request, tmp_path_factory) -> dict:
    """The fingerprints of the algorithms this session selected, made by one child process."""
    names = sorted({item.callspec.params["name"] for item in request.session.items
                    if item.module is request.module and hasattr(item, "callspec")})
    out = tmp_path_factory.mktemp("fingerprints") / "now.npz"
    done = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), *names], env=xla_flags.default_env(),
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    with np.load(out) as f:
        return dict(f)


PARAMS = [pytest.param(name, marks=[pytest.mark.slow] if name in LEARNED else [], id=name) for name in sorted(RUNS)]


@pytest.mark.parametrize("name", PARAMS)
def test_fingerprint_unchanged(recorded, now, name):
    got = {k: v for k, v in now.items() if k.startswith(f"{name}/")}
    want = {k: v for k, v in recorded.items() if k.startswith(f"{name}/")}
    assert sorted(got) == sorted(want)
    hint = LEARNED_HINT if name in LEARNED else ""
    for key, value in want.items():
        if np.issubdtype(value.dtype, np.integer):
            np.testing.assert_array_equal(got[key], value, err_msg=key + hint)
        else:
            np.testing.assert_allclose(got[key], value, rtol=1e-5, atol=1e-5, err_msg=key + hint)


def test_the_child_compiles_with_xla_defaults():
    # The session's flags must not reach the child, or the fingerprints above would be O0 ones;
    # a user's own flags do. (An explicit environment: the session may run with QDJAX_TEST_OPT=1.)
    session = {"XLA_FLAGS": f"--xla_cpu_enable_fast_math=false {xla_flags.FLAGS}", "HOME": "/h"}
    env = xla_flags.default_env(session)
    assert env == {"XLA_FLAGS": "--xla_cpu_enable_fast_math=false", "HOME": "/h"}
    assert "XLA_FLAGS" not in xla_flags.default_env({"XLA_FLAGS": xla_flags.FLAGS})
