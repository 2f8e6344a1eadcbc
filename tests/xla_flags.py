"""The XLA flags every test process compiles with, set before JAX starts its CPU backend.

The suite spends most of its time compiling small programs that then run for milliseconds, so
the tests ask LLVM for no optimisation (`--xla_backend_optimization_level=0`): on the 2-core
machine the main suite took 432 s instead of 615 s from a cold cache (2026-12-20; 461 s with
the fingerprints below, and a fresh clone's whole `.ci/run` 9 min 44 s), and every test passed
either way except CMA-ME's fingerprint, whose covariance updates amplify the last
bit of a reordered sum (as do the learned spaces' fingerprints, slow tests): the fingerprints
are made in a child process with `default_env()`. Other child processes (the CLI tests) inherit
the flags through the environment. QDJAX_TEST_OPT=1 keeps XLA's default optimisation throughout;
`make test-slow` sets it, since under these flags SERENE-on-Curling's 4-seed comparisons at 12,000
evaluations failed (SERENE's best reward below NS's in an area; one seed's exploitation share 0.21).
"""
from __future__ import annotations

import os

FLAGS = "--xla_backend_optimization_level=0"


def apply() -> None:
    """Add FLAGS to XLA_FLAGS (once), unless QDJAX_TEST_OPT=1."""
    if os.environ.get("QDJAX_TEST_OPT", "0") == "1":
        return
    current = os.environ.get("XLA_FLAGS", "")
    if FLAGS not in current:
        os.environ["XLA_FLAGS"] = f"{current} {FLAGS}".strip()


def default_env(environ: dict[str, str] | None = None) -> dict[str, str]:
    """An environment (this process's by default) without FLAGS: a child that compiles as a
    user's run does."""
    env = dict(os.environ if environ is None else environ)
    rest = env.get("XLA_FLAGS", "").replace(FLAGS, "").strip()
    env.pop("XLA_FLAGS", None)
    if rest:
        env["XLA_FLAGS"] = rest
    return env
