"""`qdjax experiment`: a bad spec or launch is one `qdjax: error:` line before anything is written;
a 2-cell x 2-seed experiment writes run folders equal to `qdjax run`'s (archives, metrics,
checkpoint arrays bitwise) and the report; two real processes (jax.distributed on the CPU,
explicit --coordinator) split the cells, each writing only its own, and process 0's report has
the single process's numbers."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qdjax import cli, experiment, spec

REPO = Path(__file__).resolve().parents[1]
SPEC = """\
budget = 140
seeds = 2
set = ["generation.population=20"]
algorithms = ["ns", "rs"]
envs = ["point2d"]
"""
CELLS = ["ns__point2d", "rs__point2d"]
REPORT_FILES = ["experiment.json", "report.json", "report.md", "point2d_curves.png", "point2d_archives.png",
                "point2d_time_coverage.png"]
# Per cell: what differs between two runs of the same seeds (time, and where it ran).
PLACE = ("wall_seconds", "compile_seconds", "device", "n_devices", "process_index", "commit")


def write_spec(folder: Path, text: str = SPEC, name: str = "spec.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


def run_cli(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:  # a checkpoint's meta/ entries hold the config text: compared separately
        return {k: f[k] for k in f.files if not k.startswith("meta/")}


def same_folders(a: Path, b: Path) -> list[str]:
    """The result files of two run folders that differ (archives, checkpoint arrays, metrics.csv,
    config.json); [] when they are bitwise equal."""
    differ = []
    for f in sorted(p.name for p in a.glob("*.npz")):
        x, y = arrays(a / f), arrays(b / f)
        if x.keys() != y.keys() or not all(np.array_equal(x[k], y[k]) for k in x):
            differ.append(f)
    for f in ("metrics.csv", "config.json"):
        if (a / f).read_bytes() != (b / f).read_bytes():
            differ.append(f)
    return differ


BAD_SPECS = [
    (SPEC.replace('"ns"', '"nope"'), "spec.toml: algorithms[0]: unknown algorithm 'nope'; valid: cma_me,"),
    (SPEC.replace('"point2d"', '"mars"'), "spec.toml: envs[0]: unknown environment 'mars'; valid: ant, antmaze, billiard,"),
    (SPEC.replace('"generation.population=20"', '"generation.k=abc"'),
     "spec.toml: cell ns__point2d (algorithms[0] x envs[0]): generation.k='abc' is invalid: must be an integer"),
    (SPEC.replace('envs = ["point2d"]', 'envs = [{name = "point2d", set = ["gravity=1"]}]'),
     "cell ns__point2d (algorithms[0] x envs[0]): unknown setting 'env.gravity'; valid: env.episode_length"),
    (SPEC.replace("budget = 140", "budget = 0"), "spec.toml: budget=0 is invalid: must be an integer >= 1"),
    (SPEC.replace("budget = 140", 'budget = "many"'), "spec.toml: budget='many' is invalid: must be an integer >= 1"),
    (SPEC.replace("budget = 140", "budget = 30"), "spec.toml: cell ns__point2d (algorithms[0] x envs[0]): budget=30 is "
                                                  "invalid: must cover the initial population and one generation"),
    (SPEC.replace("budget = 140\n", ""), "spec.toml: budget is missing"),
    (SPEC + "budgets = 3\n", "spec.toml: unknown field 'budgets'; valid: algorithms, budget, chapter, claims, envs, first_seed,"),
    (SPEC.replace('"rs"', '"ns"'), "cells algorithms[0] x envs[0] and algorithms[1] x envs[0] are both 'ns__point2d': "
                                   "give one a tag"),
    (SPEC.replace('"rs"', '{name = "rs", tag = "a b"}'), "algorithms[1].tag='a b' is invalid"),
    (SPEC.replace("seeds = 2", "seeds = 0"), "spec.toml: seeds=0 is invalid: must be an integer >= 1"),
    (SPEC.replace("budget = 140", "budget = 140 140"), "spec.toml is not valid TOML"),
]


@pytest.mark.parametrize("text,message", BAD_SPECS, ids=[m.split(":")[-1].split("=")[0].strip()[:24] for _, m in BAD_SPECS])
def test_a_bad_spec_is_one_error_line_and_writes_nothing(capsys, tmp_path, text, message):
    code, out, err = run_cli(capsys, "experiment", write_spec(tmp_path, text), "--out", tmp_path / "x", "--no-progress")
    assert code == 2 and err.startswith("qdjax: error: ") and message in err, err
    assert len(err.strip().splitlines()) == 1 and not out
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("argv,message", [
    (["--coordinator", "localhost:1234"], "--coordinator, --num-processes and --process-id go together"),
    (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], "--coordinator='localhost' is invalid"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "--process-id=2 is invalid: must be >= 0 and < "),
    (["--devices", "0"], "cell ns__point2d (algorithms[0] x envs[0]): --devices=0 is invalid"),
    (["--resume", "--overwrite"], "--overwrite and --resume exclude each other"),
])
def test_a_bad_launch_is_one_error_line_and_writes_nothing(capsys, tmp_path, argv, message):
    code, _, err = run_cli(capsys, "experiment", write_spec(tmp_path), "--out", tmp_path / "x", "--no-progress", *argv)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x").exists()


def test_spec_cells_tags_tables_json_and_owners(tmp_path):
    text = json.dumps({"budget": 140, "seeds": 3, "first_seed": 5, "set": {"generation": {"population": 20}},
                       "algorithms": ["ns", {"name": "ns", "tag": "k5", "set": ["generation.k=5"]}],
                       "envs": [{"name": "point2d", "tag": "short", "set": {"episode_length": 30}}, "hardmaze"]})
    s = spec.load(write_spec(tmp_path, text, "spec.json"))
    assert [c.name for c in s.cells] == ["ns__point2d__short", "ns__hardmaze", "ns__point2d__k5-short",
                                         "ns__hardmaze__k5"]
    assert s.seeds == (5, 6, 7) and s.budget == 140
    assert s.cells[2].settings == ("generation.population=20", "generation.k=5", "env.episode_length=30")
    assert s.cells[2].split() == ({"generation.population": "20", "generation.k": "5"}, {"episode_length": 30})
    assert [experiment.owner(c.index, 3) for c in s.cells] == [0, 1, 2, 0]


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """The 2-cell experiment in this process, and `qdjax run` of each cell."""
    root = tmp_path_factory.mktemp("experiment")
    path = write_spec(root)
    assert cli.main(["experiment", str(path), "--out", str(root / "one"), "--no-progress"]) == 0
    for algo, cell in zip(("ns", "rs"), CELLS):
        assert cli.main(["run", algo, "point2d", "--budget", "140", "--seeds", "2", "--set", "generation.population=20",
                         "--out", str(root / "run" / cell), "--no-progress", "--no-plots"]) == 0
    return root


def test_one_process_writes_every_cell_as_qdjax_run_does_and_the_report(single):
    one = single / "one"
    assert sorted(p.name for p in one.iterdir()) == sorted(CELLS + REPORT_FILES)
    for cell in CELLS:
        assert same_folders(one / cell, single / "run" / cell) == []
        a, b = (json.loads((f / cell / "summary.json").read_text()) for f in (one, single / "run"))
        assert a["process_index"] == 0 and a["process_count"] == 1
        assert {k: v for k, v in a.items() if k not in PLACE + ("files", "evals_per_second")} == \
               {k: v for k, v in b.items() if k not in PLACE + ("files", "evals_per_second")}
    report = json.loads((one / "report.json").read_text())
    assert [r["cell"] for r in report["cells"]] == CELLS and report["process_count"] == 1
    ns = json.loads((one / CELLS[0] / "summary.json").read_text())
    assert report["cells"][0]["coverage"]["per_seed"] == ns["coverage"]
    assert report["cells"][0]["coverage"]["mean"] == round(float(np.mean(ns["coverage"])), 4)
    md = (one / "report.md").read_text()
    assert "## point2d" in md and "| ns__point2d | 2 | 140 |" in md and " ± " in md
    for png in (f for f in REPORT_FILES if f.endswith(".png")):
        assert (one / png).read_bytes()[:4] == b"\x89PNG" and f"]({png})" in md


def test_resume_keeps_finished_cells_and_starts_the_unstarted_ones(capsys, single, tmp_path):
    again = tmp_path / "again"
    shutil.copytree(single / "one", again)
    shutil.rmtree(again / CELLS[1])  # an experiment cut short before its second cell
    (again / "report.json").unlink()
    before = (again / CELLS[0] / "summary.json").read_bytes()
    code, out, err = run_cli(capsys, "experiment", single / "spec.toml", "--out", again, "--resume", "--no-progress",
                             "--no-plots")
    assert code == 0 and "ns__point2d done (already finished" in err and "rs__point2d: coverage" in out
    assert (again / CELLS[0] / "summary.json").read_bytes() == before
    assert same_folders(again / CELLS[1], single / "one" / CELLS[1]) == []
    assert json.loads((again / "report.json").read_text())["cells"][1]["coverage"] == \
        json.loads((single / "one" / "report.json").read_text())["cells"][1]["coverage"]
    code, _, err = run_cli(capsys, "experiment", single / "spec.toml", "--out", single / "one", "--no-progress")
    assert code == 2 and "exists and is not empty" in err


def test_a_cell_without_summary_is_named_and_no_report_is_written(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(experiment.run_lib, "execute", lambda plan, *a: {"wall_seconds": 0.0, "coverage_mean": 0.0})
    code, _, err = run_cli(capsys, "experiment", write_spec(tmp_path), "--out", tmp_path / "x", "--no-progress")
    assert code == 1 and "2 cell(s) have no summary.json: ns__point2d (process 0), rs__point2d (process 0)" in err
    assert not (tmp_path / "x" / "report.json").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_split_the_cells_and_report_the_same_numbers(single, tmp_path):
    out = tmp_path / "two"
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    cache = ["--compile-cache", str(REPO / ".jax_cache")] if os.environ.get("QDJAX_TEST_CACHE", "1") != "0" else []
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, "-m", "qdjax.cli", "experiment", str(single / "spec.toml"), "--out",
                               str(out), "--no-progress", "--coordinator", f"localhost:{port}", "--num-processes", "2",
                               "--process-id", str(i), "--wait", "300", *cache],
                              env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    done = [p.communicate(timeout=600) for p in procs]
    for p, (_, e) in zip(procs, done):
        assert p.returncode == 0, e[-3000:]
    (out0, err0), (out1, err1) = done
    assert "process 0 of 2: 1 of 2 cells (ns__point2d)" in err0 and "process 1 of 2: 1 of 2 cells (rs__point2d)" in err1
    assert "report in" in out0 and "process 0 writes the report" in out1  # only process 0 wrote it
    for i, cell in enumerate(CELLS):
        summary = json.loads((out / cell / "summary.json").read_text())
        assert (summary["process_index"], summary["process_count"]) == (i, 2)
        assert same_folders(out / cell, single / "one" / cell) == []
    two, one = (json.loads((f / "report.json").read_text()) for f in (out, single / "one"))
    assert two["process_count"] == 2 and [r["process_index"] for r in two["cells"]] == [0, 1]
    strip = lambda rows: [{k: v for k, v in r.items() if k not in PLACE} for r in rows]
    assert strip(two["cells"]) == strip(one["cells"])
    assert sorted(p.name for p in out.iterdir()) == sorted(CELLS + REPORT_FILES)


SLURM = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n[1-2]", "SLURM_PROCID": "0", "SLURM_LOCALID": "0"}


@pytest.mark.parametrize("env,detected,visible", [
    ({}, None, None),
    ({**SLURM, "SLURM_NTASKS": "1"}, None, None),  # one task: a plain run inside an allocation
    ({**SLURM, "SLURM_NTASKS": "2", "SLURM_STEP_NUM_TASKS": "2", "SLURM_STEP_NUM_NODES": "2"}, "slurm", "all"),
    ({**SLURM, "SLURM_NTASKS": "8", "SLURM_STEP_NUM_TASKS": "8", "SLURM_STEP_NUM_NODES": "2"}, "slurm", None),
    ({"OMPI_MCA_orte_hnp_uri": "1.0;tcp://h:1", "OMPI_COMM_WORLD_SIZE": "4"}, "ompi", None),
])
def test_cluster_launches_start_jax_distributed(monkeypatch, env, detected, visible):
    for k in [k for k in os.environ if k.startswith(("SLURM_", "OMPI_", "JAX_LOCAL"))]:
        monkeypatch.delenv(k)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    calls, updates = [], {}
    monkeypatch.setattr(experiment.jax.distributed, "initialize", lambda *a, **k: calls.append((a, k)))
    monkeypatch.setattr(experiment.jax.config, "update", lambda name, value: updates.setdefault(name, value))
    assert experiment.detected_cluster() == detected
    assert experiment.initialize() == (detected is not None) and len(calls) == (detected is not None)
    assert updates.get("jax_cuda_visible_devices") == visible  # one task per node: all its GPUs
    calls.clear()
    assert experiment.initialize(coordinator="h:1", num_processes=2, process_id=1)
    assert calls == [(("h:1", 2, 1), {"initialization_timeout": 300})]
