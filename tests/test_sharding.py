"""Seeds across devices: 4 forced CPU devices in a child process (tests/sharding_check.py) give
bitwise the same results as 1 device, a 4-device checkpoint resumes on 1 device, padding seeds reach no
output; and --devices is checked before anything is written."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import qdjax.run
from qdjax import cli
from qdjax.runner import padded_seeds, select_devices

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharding")
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()}
    if os.environ.get("QDJAX_TEST_CACHE", "1") != "0":
        env["QDJAX_CHECK_CACHE"] = str(REPO / ".jax_cache")
    done = subprocess.run([sys.executable, str(REPO / "tests" / "sharding_check.py"), str(out)], env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads((out / "report.json").read_text())


@pytest.mark.parametrize("algo", ["ns", "serene"])
def test_four_devices_equal_one_device_bitwise_for_the_same_per_device_batch(report, algo):
    r = report[algo]
    assert len(report["devices"]) == 4 and r["n_devices"] == 4
    # 6 seeds on 4 devices run as pairs; a pair on one device is the same program: bitwise equal.
    assert [p["differ"] for p in r["pairs"]] == [[], [], []]
    if algo == "serene":
        assert sum(r["emitters_created"]) > 0  # the emitters ran


@pytest.mark.parametrize("algo", ["ns", "serene"])
def test_four_devices_equal_separate_single_seed_runs_bitwise(report, algo):
    # A seed's program under vmap over 2 seeds and alone: every state and history array equal.
    # (This needs `novelty.ordered_sum`: XLA:CPU's `x.sum(-1)` over a short axis adds in an order
    # that depends on the batch shape, and SERENE's emitters then differed in the last bits.)
    assert [s["differ"] for s in report[algo]["singles"]] == [[]] * 6


def test_padding_seeds_never_reach_an_output(report):
    for algo, per_seed_archives in (("ns", 1), ("serene", 2)):
        r = report[algo]
        assert r["summary_seeds"] == [0, 1, 2, 3, 4, 5]
        assert len(r["archive_files"]) == 6 * per_seed_archives
        assert not [f for f in r["archive_files"] if not f.endswith(tuple(f"_seed{i}.npz" for i in range(6)))]
        assert r["metrics_rows"] == 6 * (r["steps"] + 1)
        assert r["checkpoint_seeds"] == [6]  # every state and history array has 6 rows, not 8


@pytest.mark.parametrize("case,devices", [("resume", 1), ("resume_on_4", 4)])
def test_a_checkpoint_resumes_on_another_device_count_identically(report, case, devices):
    # 4 devices -> 1 (gathered, then plain vmap) and 1 -> 4 (padded and sharded again).
    r = report[case]
    assert 0 < r["checkpointed_steps"] < r["steps"] and r["n_devices"] == devices
    assert r["differ"] == [] and r["same_files"]


def test_padded_slots():
    assert [padded_seeds(s, 4) for s in (1, 4, 5, 6, 8)] == [4, 4, 8, 8, 8]
    assert padded_seeds(7, 1) == 7


def test_devices_are_checked_before_anything_is_written(capsys, tmp_path):
    n = len(select_devices())
    assert select_devices(1) == select_devices()[:1]
    for bad in (0, n + 1):
        code = cli.main(["run", "ns", "point2d", "--budget", "140", "--set", "generation.population=20", "--devices", str(bad), "--out", str(tmp_path / "r"),
                         "--no-progress"])
        err = capsys.readouterr().err
        assert code == 2 and f"--devices={bad} is invalid: must be an integer >= 1 and <= {n}" in err
        assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()
    with pytest.raises(ValueError, match="--devices"):
        qdjax.run.run_to_dir("ns", "point2d", 140, [0], tmp_path / "r", settings={"generation.population": 20},
                             devices=n + 1, progress=False)
    assert not (tmp_path / "r").exists()


def test_one_device_summary_records_it(tmp_path):
    summary = qdjax.run.run_to_dir("ns", "point2d", 140, [0, 1], tmp_path / "r", settings={"generation.population": 20},
                                   progress=False, plots=False, devices=1)
    assert summary["n_devices"] == 1 and summary["devices"] == [str(select_devices()[0])]
