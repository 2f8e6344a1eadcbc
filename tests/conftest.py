"""Shared fixtures: short-horizon environments and compiled functions, built once per session."""
from __future__ import annotations

from pathlib import Path

import jax
import pytest

import envs

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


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
