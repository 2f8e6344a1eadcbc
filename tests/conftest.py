"""Shared fixtures: short-horizon environments and compiled functions, built once per session;
compiled programs kept between sessions in .jax_cache/ (QDJAX_TEST_CACHE=0 turns that off)."""
from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest

import envs

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

if os.environ.get("QDJAX_TEST_CACHE", "1") != "0":
    # JAX's persistent cache: a second `make test` loads most programs instead of compiling them
    # (the suite spends most of its time compiling). Keyed by the program, so never stale.
    jax.config.update("jax_compilation_cache_dir", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def shared_file(name: str) -> Path:
    """A file of ../shared/data, or skip the test (a user's clone has no ../shared)."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"{path} not available (../shared is not part of the repository)")
    return path


@pytest.fixture(scope="session")
def short_maze():
    """HardMaze with a 200-step horizon: the same physics, a tenth of the cost."""
    return envs.make_env("hardmaze", episode_length=200)


@pytest.fixture(scope="session", autouse=True)
def _cpu_only():
    # Tests are CPU-sized; keep accidental GPU runs deterministic in the same way.
    jax.config.update("jax_default_matmul_precision", "highest")
    yield
