"""The examples run and say what the README says: the own-task SERENE run and its ask/tell twin
give the same numbers, and the seed comparison prints its test."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))

import arm2d  # noqa: E402
import ask_tell  # noqa: E402
import compare_seeds  # noqa: E402


def test_own_task_and_ask_tell_give_the_readme_numbers(capsys):
    coverage, best = arm2d.main(5000)
    assert (round(coverage, 1), round(best, 3)) == (27.8, 0.996)  # the README's figures
    coverage2, best2, batches = ask_tell.main(5000)
    assert (coverage2, best2) == pytest.approx((coverage, best), abs=1e-6)
    assert batches > 5000 // 200  # emitter batches of 12 are asked too


def test_compare_seeds_prints_medians_a_p_value_and_a_figure(capsys, tmp_path):
    figure = tmp_path / "compare.png"
    result = compare_seeds.main(["ns", "rs", "--budget", "600", "--seeds", "3", "--plot", str(figure)])
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert "ns " in out and "rs " in out and "Mann-Whitney U" in out
    assert result["coverage"]["ns"].shape == (3,) and 0.0 <= result["p"] <= 1.0
