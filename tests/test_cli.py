"""The command line and the run folder: listing, bad input caught before compilation, refusal
to clobber results, atomic writes, the files of a finished run, and resume."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import envs
import qdjax
import qdjax.run
from qdjax import cli
from qdjax import io as qio

TINY = ["--budget", "140", "--set", "generation.population=20", "--set", "env.episode_length=60", "--no-progress"]


@pytest.fixture
def no_compile(monkeypatch):
    """Fail loudly if anything reaches the compiled search."""
    def boom(*a, **k):
        raise AssertionError("the search was built before the input was validated")

    monkeypatch.setattr(qdjax.run, "Runner", boom)


def run_cli(capsys, *argv):
    code = cli.main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_list_names_algorithms_and_envs(capsys):
    code, out, _ = run_cli(capsys, "list")
    assert code == 0
    for name in ("ns", "pns", "rns", "rs", "rnd", "hardmaze"):
        assert name in out
    lines = {line.split()[0]: line for line in out.splitlines() if line.startswith("  ")}
    assert "STAX-ALT_multi:" in lines["stax_alt_multi"]
    for env in envs.ENVIRONMENTS:  # one described line each, never a dataclass signature
        assert "(" not in lines[env].split(None, 1)[1].split(":")[0] or "=" not in lines[env], lines[env]
        assert len(lines[env].split()) > 3


def test_show_prints_the_composition_and_every_setting(capsys):
    code, out, _ = run_cli(capsys, "show", "stax")
    assert code == 0
    assert "descriptor = learned" in out and "selection = nsga2" in out and "exploitation = elitist" in out
    assert "descriptor.frames = 5" in out and "selection.objectives = novelty,surprise" in out
    assert "scheduler.chunk_size = 1000   K_Bud" in out and "generation.k = 15" in out
    code, _, err = run_cli(capsys, "show", "nope")
    assert code == 2 and "unknown algorithm 'nope'" in err


@pytest.mark.parametrize(
    "argv,message",
    [
        (["run", "nope", "hardmaze"], "unknown algorithm 'nope'; valid: cma_me, log_sign, me, moo_nr, ns, ns_icra, ns_multi, nt, pns, pns_icra, rns, rns_icra, rs, rs_icra, serene, sign,"),
        (["run", "ns", "mars"], "unknown environment 'mars'; valid: ant, antmaze, billiard, collectball, curling, hardmaze, kuka_push, point2d, redundant_arm"),
        (["run", "ns", "hardmaze", "--set", "bogus=1"], "unknown setting 'bogus'"),
        (["run", "ns", "hardmaze", "--set", "k=10"], "unknown setting 'k'; did you mean generation.k?"),
        (["run", "ns", "hardmaze", "--set", "env.gravity=1"], "unknown setting 'env.gravity'"),
        (["run", "ns", "hardmaze", "--set", "variation.sigma=-0.1"],
         "variation.sigma=-0.1 is invalid: must be a finite number > 0"),
        (["run", "ns", "hardmaze", "--set", "generation.k=300"],
         "generation.k=300 is invalid: must be < the smallest reference set"),
        (["run", "ns", "hardmaze", "--set", "generation.k=abc"], "generation.k='abc' is invalid: must be an integer"),
        (["run", "ns", "hardmaze", "--set", "descriptor.epochs=5"],
         "unknown setting 'descriptor.epochs': descriptor is 'ground_truth' and it has no settings"),
        (["run", "serene", "hardmaze", "--set", "scheduler=bandit"], "scheduler='bandit' is invalid: must be one of"),
        (["run", "ns", "hardmaze", "--set", "descriptor=pixels"], "descriptor='pixels' is invalid: must be one of"),
        (["run", "ns", "hardmaze", "--seeds", "0"], "--seeds=0 is invalid"),
        (["run", "ns", "hardmaze", "--set", "env.episode_length=0"], "episode_length=0: must be >= 1"),
    ],
)
def test_bad_input_is_rejected_before_compilation(capsys, tmp_path, no_compile, argv, message):
    budget = [] if "--budget" in argv else ["--budget", "1000"]
    code, _, err = run_cli(capsys, *argv, *budget, "--out", str(tmp_path / "run"))
    assert code == 2
    assert message in err
    assert not (tmp_path / "run").exists()


def test_budget_below_one_generation(capsys, tmp_path, no_compile):
    code, _, err = run_cli(capsys, "run", "ns", "hardmaze", "--budget", "250", "--out", str(tmp_path / "r"))
    assert code == 2 and "budget=250 is invalid: must cover the initial population and one generation (>= 300)" in err


def test_non_empty_out_is_refused_without_overwrite(capsys, tmp_path, no_compile):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    code, _, err = run_cli(capsys, "run", "ns", "hardmaze", "--budget", "1000", "--out", str(out))
    assert code == 2 and "is not empty: it holds files that are not a qdjax run's; --overwrite replaces the run files only" in err
    assert (out / "notes.txt").read_text() == "precious"


def test_atomic_write_leaves_no_partial_file(tmp_path):
    target = tmp_path / "summary.json"
    qio.write_json(target, {"old": 1})

    class Unserialisable:
        pass

    with pytest.raises(TypeError):
        qio.write_json(target, {"a": 1, "b": Unserialisable()})
    assert json.loads(target.read_text()) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]  # no temporary left behind


def test_interrupted_run_leaves_no_summary(tmp_path, monkeypatch):
    out = tmp_path / "run"

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(qdjax.run.Runner, "advance", interrupted)
    with pytest.raises(KeyboardInterrupt):
        qdjax.run.run_to_dir("ns", "hardmaze", 140, [0], out, settings={"generation.population": 20},
                             env_params={"episode_length": 60}, progress=False)
    assert (out / "config.json").exists()
    assert (out / "checkpoint.npz").exists()
    assert not (out / "summary.json").exists()


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    code = cli.main(["run", "ns", "hardmaze", "--seeds", "2", "--out", str(out), *TINY])
    assert code == 0
    return out


def test_run_folder_contents(finished_run):
    summary = json.loads((finished_run / "summary.json").read_text())
    for key in ("algo", "env", "budget", "seeds", "coverage", "evaluations", "wall_seconds", "evals_per_second"):
        assert key in summary
    assert summary["algo"] == "ns" and summary["env"] == "hardmaze" and summary["seeds"] == [0, 1]
    assert summary["evaluations"] == [140, 140]
    assert len(summary["coverage"]) == 2 and all(0 < c <= 100 for c in summary["coverage"])
    config = json.loads((finished_run / "config.json").read_text())
    assert config["settings"]["generation"]["population"] == 20 and config["env_params"] == {"episode_length": 60}
    assert config["settings"]["selection"]["kind"] == "novelty"
    rows = (finished_run / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("seed,step,evaluations,coverage")
    assert len(rows) == 1 + 2 * (1 + 3)  # header + 2 seeds x (init + 3 generations)
    last = rows[-1].split(",")
    assert int(last[2]) == 140 and float(last[3]) == pytest.approx(summary["coverage"][1], abs=1e-3)
    with np.load(finished_run / "archive_seed1.npz") as a:
        assert a["genome"].shape == (15, 63) and a["point"].shape == (15, 2)
        assert np.all((a["point"] >= 0) & (a["point"] <= 1))
    for png in ("archive.png", "coverage.png"):
        assert (finished_run / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_resume_continues_a_checkpointed_run(tmp_path, monkeypatch):
    out = tmp_path / "run"
    calls = {"n": 0}
    real_extend = qdjax.run.History.extend

    def stop_after_first_chunk(self, metrics, n):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # in the middle of the second chunk
        return real_extend(self, metrics, n)

    monkeypatch.setattr(qdjax.run.History, "extend", stop_after_first_chunk)
    args = dict(settings={"generation.population": 20}, env_params={"episode_length": 60}, progress=False, chunk_steps=1,
                checkpoint_seconds=0.0)
    with pytest.raises(KeyboardInterrupt):
        qdjax.run.run_to_dir("ns", "hardmaze", 140, [0], out, **args)
    monkeypatch.setattr(qdjax.run.History, "extend", real_extend)
    with np.load(out / "checkpoint.npz") as c:
        assert c["history/evaluations"].tolist() == [[20, 60]]  # init + the one finished chunk
    assert not (out / "summary.json").exists()
    resumed = qdjax.run.run_to_dir("ns", "hardmaze", 140, [0], out, resume=True, **args)
    fresh = qdjax.run.run_to_dir("ns", "hardmaze", 140, [0], tmp_path / "fresh", **args)
    assert resumed["evaluations"] == [140]
    assert resumed["coverage"] == fresh["coverage"]
    with np.load(out / "archive_seed0.npz") as a, np.load(tmp_path / "fresh" / "archive_seed0.npz") as b:
        np.testing.assert_array_equal(a["genome"], b["genome"])


# The table envs compile for about a minute each on 2 cores (their rollouts are tested in
# tests/test_table*.py): through the CLI they are slow tests.
@pytest.mark.parametrize("env_name", [pytest.param("curling", marks=pytest.mark.slow),
                                      pytest.param("billiard", marks=pytest.mark.slow), "redundant_arm", "collectball"])
def test_every_algorithm_family_runs_on_every_env_through_the_cli(capsys, tmp_path, env_name):
    for algo in ("ns", "rs"):
        out = tmp_path / f"{algo}_{env_name}"
        code, stdout, err = run_cli(capsys, "run", algo, env_name, "--out", str(out), "--no-plots", "--budget", "60",
                                    "--set", "generation.population=10", "--set", "env.episode_length=20", "--no-progress")
        assert code == 0, err
        summary = json.loads((out / "summary.json").read_text())
        assert summary["evaluations"] == [60] and 0 < summary["coverage"][0] <= 100


@pytest.mark.parametrize("algo", ["serene", "me", "cma_me", "moo_nr"])
def test_reward_aware_algorithms_write_their_plots_and_summary(capsys, tmp_path, algo):
    out = tmp_path / algo
    code, _, err = run_cli(capsys, "run", algo, "point2d", "--budget", "1300", "--seeds", "2", "--out", str(out),
                           "--no-progress", *(["--set", "scheduler.chunk_size=200"] if algo == "serene" else []))
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["evaluations"] == [1300, 1300]
    assert set(summary["max_reward"]) == {"0", "1"} and len(summary["max_reward"]["0"]) == 2
    split = summary["budget_split"]
    assert all(abs(split["none"][i] + split["0"][i] + split["1"][i] - 1) < 1e-5 for i in range(2))
    if algo == "serene":
        assert "exploitation_split" in summary and "emitters_created" in summary
        with np.load(out / "reward_archive_seed0.npz") as r:
            assert np.all(r["reward"] > 0)
    for png in ("archive.png", "coverage.png", "rewards.png", "budget_split.png"):
        assert (out / png).exists()


@pytest.mark.parametrize("algo", ["ns", "serene", "me", "cma_me", "taxons", "stax"])
def test_states_have_no_weak_types_so_a_resumed_run_reuses_its_compiled_program(algo):
    # A checkpoint stores plain dtypes; a weak-typed leaf would come back strong, change the
    # program's signature and miss the compilation cache (a STAX compile is minutes).
    env = envs.make_env("point2d", episode_length=10)
    settings = {} if algo in ("me", "cma_me") else {"generation": {"population": 20}}
    shapes = jax.eval_shape(qdjax.make(algo, env, 2000, **settings).init, jax.random.key(0))
    weak = [jax.tree_util.keystr(p) for p, x in jax.tree_util.tree_leaves_with_path(shapes) if x.weak_type]
    assert weak == []


def test_compile_cache_keeps_the_compiled_programs(tmp_path):
    # In a child process: the cache is JAX-global configuration, not to leak into other tests.
    cache = tmp_path / "cache"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    argv = [sys.executable, "-m", "qdjax.cli", "run", "ns", "hardmaze", *TINY, "--no-plots", "--out", str(tmp_path / "run"),
            "--compile-cache", str(cache)]
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert any(cache.iterdir())
