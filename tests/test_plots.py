"""The run folder's plots: which figures a run writes, by what the environment has."""
from __future__ import annotations

import numpy as np
import pytest

import envs
from qdjax import plots
from qdjax.runner import History


def history(n_areas: int, seeds: int = 2, steps: int = 4) -> History:
    ev = np.tile(np.arange(steps + 1) * 100, (seeds, 1))
    rng = np.random.default_rng(0)
    return History({"evaluations": ev, "coverage": rng.uniform(0, 10, ev.shape),
                    "max_reward": rng.uniform(0, 1, ev.shape + (n_areas,)),
                    "max_reward_archived": rng.uniform(0, 1, ev.shape + (n_areas,)),
                    "rewarded": rng.integers(0, 50, ev.shape + (n_areas,))})


@pytest.mark.parametrize("n_areas, expected", [
    (2, ["rewards.png", "budget_split.png", "archive.png", "coverage.png"]),
    (0, ["archive.png", "coverage.png"]),  # the ant and kuka_push pay no reward: no reward figures
])
def test_run_plots_by_reward_areas(tmp_path, n_areas, expected):
    config = {"algo": "ns", "env": "point2d", "budget": 400, "seeds": [0, 1]}
    archives = {"archive": [{"point": np.zeros((3, 2), np.float32)} for _ in range(2)]}
    written = plots.write_run_plots(tmp_path, envs.make_env("point2d"), config, history(n_areas), archives)
    assert written == expected
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(expected)
