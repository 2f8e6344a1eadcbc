"""Hardening: the failures a new user met (bad input, data loss with --overwrite, tracebacks,
signals, checkpoints) each as a test. Runs use point2d, whose program compiles in seconds."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

import envs
import qdjax.run
from qdjax import algorithms, checkpoint, cli

POINT = ["--budget", "140", "--set", "generation.population=20", "--no-progress", "--no-plots"]
REPO = Path(__file__).resolve().parents[1]


def run_cli(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished two-seed run; tests copy it before changing anything."""
    out = tmp_path_factory.mktemp("hard") / "run"
    assert cli.main(["run", "ns", "point2d", "--seeds", "2", "--out", str(out), *POINT]) == 0
    return out


@pytest.fixture
def run_copy(finished, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    for name, data in snapshot(finished).items():
        (out / name).write_bytes(data)
    return out


def one_line_error(code: int, err: str) -> None:
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("qdjax: error: "), err
    assert "Traceback" not in err


@pytest.mark.parametrize("bad,message", [
    (["--set", "env.episode_length=0"], "episode_length=0: must be >= 1"),
    (["--first-seed", "-1"], "--first-seed=-1 is invalid"),
    (["--first-seed", str(2**32)], "--first-seed=4294967296 is invalid"),
    (["--set", "budget=5"], "budget is not a setting; use --budget"),
    (["--set", "generation.genome_low=-inf"], "generation.genome_low=-inf is invalid: must be a finite number"),
    (["--set", "variation.sigma=nan"], "variation.sigma=nan is invalid"),
    (["--set", "descriptor.ae_kind=foo"], "unknown setting 'descriptor.ae_kind'"),
])
def test_overwrite_with_bad_input_changes_nothing(capsys, run_copy, bad, message):
    before = snapshot(run_copy)
    code, _, err = run_cli(capsys, "run", "ns", "point2d", "--seeds", "2", "--out", run_copy, *POINT, "--overwrite",
                           *bad)
    one_line_error(code, err)
    assert message in err
    assert snapshot(run_copy) == before


def test_overwrite_with_fewer_seeds_leaves_no_old_seed_files(capsys, run_copy):
    assert (run_copy / "archive_seed1.npz").exists()
    code, _, err = run_cli(capsys, "run", "ns", "point2d", "--seeds", "1", "--out", run_copy, *POINT, "--overwrite")
    assert code == 0, err
    assert sorted(p.name for p in run_copy.glob("*_seed*")) == ["archive_seed0.npz"]
    assert json.loads((run_copy / "summary.json").read_text())["seeds"] == [0]


def test_out_under_a_file_and_a_file_as_out_are_one_line_errors(capsys, tmp_path):
    (tmp_path / "file").write_text("x")
    for out in (tmp_path / "file", tmp_path / "file" / "run"):
        code, _, err = run_cli(capsys, "run", "ns", "point2d", "--out", out, *POINT)
        one_line_error(code, err)
        assert "not a folder" in err
    assert (tmp_path / "file").read_text() == "x"


def test_budgets_beyond_int32_or_memory_are_refused_before_anything_is_written(capsys, tmp_path, monkeypatch):
    code, _, err = run_cli(capsys, "run", "ns", "point2d", "--out", tmp_path / "a", "--budget", 10**20)
    one_line_error(code, err)
    assert "budget=100000000000000000000 is invalid" in err
    monkeypatch.setattr(qdjax.run, "available_memory", lambda: (2**20, "available host memory"))
    code, _, err = run_cli(capsys, "run", "ns", "point2d", "--out", tmp_path / "b", "--budget", 10**6)
    one_line_error(code, err)
    assert "needs about" in err and "lower --budget or --seeds" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def _corrupt(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "random":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif how == "keyless":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("something.npy", b"")
    elif how == "other_run":  # a checkpoint of another configuration, renamed into place
        with np.load(path) as c:
            arrays = dict(c)
        arrays["meta/config"] = np.asarray(json.dumps({"algo": "ns", "budget": 1}))
        np.savez(path.with_suffix(".tmp.npz"), **arrays)
        path.with_suffix(".tmp.npz").replace(path)


@pytest.mark.parametrize("how", ["truncated", "empty", "random", "keyless", "other_run"])
def test_a_damaged_checkpoint_is_a_one_line_error_and_is_kept(capsys, run_copy, how):
    (run_copy / "summary.json").unlink()  # an unfinished run
    _corrupt(run_copy / "checkpoint.npz", how)
    before = snapshot(run_copy)
    code, _, err = run_cli(capsys, "run", "ns", "point2d", "--seeds", "2", "--out", run_copy, *POINT, "--resume")
    one_line_error(code, err)
    assert "checkpoint" in err
    assert snapshot(run_copy) == before


def test_resume_with_another_setting_is_refused(capsys, run_copy):
    (run_copy / "summary.json").unlink()
    code, _, err = run_cli(capsys, "run", "ns", "point2d", "--seeds", "2", "--out", run_copy, *POINT, "--resume",
                           "--set", "generation.k=10")
    one_line_error(code, err)
    assert "describes another run (settings.generation.k: 15 there, 10 asked now)" in err


@pytest.mark.parametrize("name", ["config.json", "summary.json"])
def test_a_truncated_json_file_is_named(capsys, run_copy, name):
    """Issue #33 item 5: a cut config.json or summary.json names the file, not a parser position."""
    text = (run_copy / name).read_text()
    (run_copy / name).write_text(text[: len(text) // 2])
    code, _, err = run_cli(capsys, "run", "ns", "point2d", "--seeds", "2", "--out", run_copy, *POINT, "--resume")
    one_line_error(code, err)
    assert f"{run_copy / name} is not valid JSON" in err


def test_checkpoints_are_keyed_by_field_and_refuse_what_does_not_fit(tmp_path):
    import jax.numpy as jnp

    state = {"archive": {"count": jnp.int32(3), "data": jnp.arange(6.0).reshape(3, 2)}, "k": jnp.ones(2)}
    path = tmp_path / "c.npz"
    checkpoint.save(path, state, {"evaluations": np.zeros((1, 1))}, 1.5, {"a": 1}, "v")
    with np.load(path) as c:
        assert {"state/['archive']['count']", "state/['archive']['data']", "state/['k']"} <= set(c.files)
    restored, history, wall = checkpoint.load(path, state, {"a": 1}, "v")
    np.testing.assert_array_equal(restored["archive"]["data"], state["archive"]["data"])
    assert wall == 1.5 and history["evaluations"].shape == (1, 1)
    renamed = {"archive": {"count": state["archive"]["count"], "elites": state["archive"]["data"]}, "k": state["k"]}
    with pytest.raises(ValueError, match="elites"):
        checkpoint.load(path, renamed, {"a": 1}, "v")
    reshaped = {**state, "k": jnp.ones(3)}
    with pytest.raises(ValueError, match="k"):
        checkpoint.load(path, reshaped, {"a": 1}, "v")
    with pytest.raises(ValueError, match="another run"):
        checkpoint.load(path, state, {"a": 2}, "v")


def test_resuming_a_finished_run_recomputes_nothing(capsys, run_copy):
    before = snapshot(run_copy)
    code, out, err = run_cli(capsys, "run", "ns", "point2d", "--seeds", "2", "--out", run_copy, *POINT, "--resume")
    assert code == 0, err
    assert "is a finished run" in out and "nothing to resume" in out
    assert snapshot(run_copy) == before  # wall time and files unchanged


def test_resume_of_an_empty_folder_says_so(capsys, tmp_path):
    (tmp_path / "run").mkdir()
    code, _, err = run_cli(capsys, "run", "ns", "point2d", "--out", tmp_path / "run", *POINT, "--resume")
    one_line_error(code, err)
    assert "nothing to resume" in err


@pytest.mark.parametrize("params,message", [
    ({"episode_length": 0}, "must be >= 1"),
    ({"episode_length": 2.5}, "env.episode_length=2.5 is invalid: must be an integer"),
    ({"episode_length": True}, "must be an integer"),
])
def test_environment_parameters_are_checked(params, message):
    with pytest.raises(ValueError, match=message):
        envs.make_env("point2d", **params)


def test_environment_tuples_must_be_finite_and_of_the_right_length():
    with pytest.raises(ValueError, match=r"env.start\[1\]=nan is invalid: must be a finite number"):
        envs.make_env("hardmaze", start=(60.0, float("nan"), 45.0))
    with pytest.raises(ValueError, match="env.start=.* must have 3 values"):
        envs.make_env("hardmaze", start=(1.0, 2.0))
    assert envs.make_env("hardmaze", start=(np.float32(70), 450, 45.0)).start == (70.0, 450.0, 45.0)


def test_numpy_scalars_are_settings_like_python_numbers():
    env = envs.make_env("point2d", episode_length=np.int64(3))
    assert env.episode_length == 3 and type(env.episode_length) is int
    algo = algorithms.build("ns", env, 1000, {"variation.sigma": np.float32(0.25), "generation.k": np.int32(5)})
    assert algo.config.variation.sigma == pytest.approx(0.25) and algo.config.generation.k == 5


# -- signals, in a real process --------------------------------------------------------------

def _start(args: list, log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, "-m", "qdjax.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=log.open("w"), env=env, cwd=REPO)


def _wait_for(condition, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.05)
    return False


def test_sigterm_during_a_run_checkpoints_and_resume_continues(tmp_path):
    out, log = tmp_path / "run", tmp_path / "stderr.txt"
    args = ["run", "ns", "point2d", "--budget", 400_000, "--set", "generation.population=20", "--chunk", 20,
            "--checkpoint-every", 0, "--no-plots", "--out", out]
    proc = _start([*args, "--no-progress"], log)
    assert _wait_for(lambda: (out / "checkpoint.npz").exists(), 120), log.read_text()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 128 + signal.SIGTERM, log.read_text()
    assert "checkpoint saved" in log.read_text() and "--resume" in log.read_text()
    assert not (out / "summary.json").exists()
    with np.load(out / "checkpoint.npz") as c:
        done = int(c["history/evaluations"][0, -1])
    assert 0 < done < 400_000
    proc = _start([*args, "--resume"], log)  # progress on: it says where it resumes
    assert _wait_for(lambda: "resuming" in log.read_text(), 120), log.read_text()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 128 + signal.SIGTERM, log.read_text()
    assert f"resuming {out}: {done} of 400000" in log.read_text()
    with np.load(out / "checkpoint.npz") as c:
        assert int(c["history/evaluations"][0, -1]) >= done


def test_sigint_while_compiling_exits_at_once(tmp_path):
    log = tmp_path / "stderr.txt"
    proc = _start(["run", "stax", "point2d", "--budget", 2000, "--out", tmp_path / "run"], log)
    assert _wait_for(lambda: "compiling stax for point2d..." in log.read_text(), 120), log.read_text()
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    assert proc.wait(30) == 128 + signal.SIGINT
    assert time.monotonic() - sent < 5.0
    assert "interrupted while compiling" in log.read_text() and "Traceback" not in log.read_text()


def test_a_task_without_n_areas_has_none_and_a_bad_task_is_named():
    """Issue #33 item 7: n_areas is optional (0 reward areas); every Task attribute is checked
    when the search is made, with one error naming the task, the field and the rule."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    import qdjax
    from qdjax import Outcome

    @dataclasses.dataclass(frozen=True)
    class Plane:
        genome_size: int = 2
        descriptor_low: tuple = (-5.0, -5.0)
        descriptor_high: tuple = (5.0, 5.0)

        def evaluate(self, genomes, key=None):
            n = genomes.shape[0]
            return Outcome(descriptor=genomes, reward=jnp.zeros(n), area=-jnp.ones(n, jnp.int32))

    ns = qdjax.make("ns", Plane(), 400, generation={"population": 20})
    state, metrics = jax.jit(ns.step)(jax.jit(ns.init)(jax.random.key(0)))
    assert metrics.max_reward.shape == (0,) and float(metrics.coverage) > 0
    for field, value, rule in (("genome_size", 0, "must be an integer >= 1"), ("genome_size", 2.5, "integer"),
                               ("n_areas", -1, "must be an integer >= 0"), ("evaluate", 3, "is not callable")):
        bad = dataclasses.make_dataclass("Bad", [(field, object, dataclasses.field(default=value))], bases=(Plane,),
                                         frozen=True)()
        with pytest.raises(ValueError, match=f"task Bad.{field}.*{rule}"):
            qdjax.make("ns", bad, 400)


def test_a_run_folder_has_one_owner_and_a_killed_owner_frees_it(tmp_path):
    """Issue #33 item 1, with real processes: while a run writes its folder, a second --overwrite
    (or --resume) on it is refused in one line naming the owner, and changes nothing; kill -9 of
    the owner frees the folder, and --resume then finishes the run."""
    out = tmp_path / "x"
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    args = [sys.executable, "-m", "qdjax.cli", "run", "ns", "hardmaze", "--budget", "10000", "--set",
            "env.episode_length=50", "--out", str(out), "--no-progress", "--no-plots", "--checkpoint-every", "0",
            "--chunk", "1"]
    first = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not (out / "checkpoint.npz").exists():
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()[1][-2000:]
        time.sleep(0.05)
    first.send_signal(signal.SIGSTOP)  # still the owner, and still unfinished, whatever the machine's speed
    config = (out / "config.json").read_bytes()
    for extra in (["--overwrite", "--set", "generation.k=10"], ["--resume"]):
        second = subprocess.run(args + extra, env=env, capture_output=True, text=True, timeout=300)
        assert second.returncode == 2 and "is in use by another qdjax process (pid" in second.stderr, second.stderr
        assert len(second.stderr.strip().splitlines()) == 1
    assert (out / "config.json").read_bytes() == config and first.poll() is None
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=60)
    resumed = subprocess.run(args + ["--resume"], env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert json.loads((out / "summary.json").read_text())["evaluations"] == [10000]
    assert not (out / qdjax.run.LOCK_FILE).exists()


@pytest.mark.parametrize("delay", [0.3, 0.6, 1.0, 2.0, 3.5])
def test_ctrl_c_in_the_first_seconds_is_one_clean_line(tmp_path, delay):
    """Issue #33 item 3: SIGINT while the command starts (imports: about 0.1-3 s), plans or writes
    config.json exits with 130 and one line that says what the folder holds; no traceback, no
    temporary file left. (Python's own start-up, its first ~0.1 s, runs no code of ours.)"""
    out = tmp_path / "x"
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-m", "qdjax._entry", "run", "ns", "hardmaze", "--budget", "4000",
                             "--set", "env.episode_length=50", "--out", str(out), "--no-progress"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode in (0, 128 + signal.SIGINT), err
    assert "Traceback" not in err and "Exception ignored" not in err and "KeyboardInterrupt" not in err, err
    leftovers = list(out.glob(".*.tmp")) if out.exists() else []
    assert leftovers == []
    if "nothing was written" in err:
        assert not out.exists() or not [p for p in out.iterdir() if p.name != qdjax.run.LOCK_FILE]


def _nan_plane(bad_from: int):
    """A 2-D task: genomes whose first gene exceeds `bad_from` return NaN descriptors, second gene an infinite reward."""
    import dataclasses

    import jax.numpy as jnp

    from qdjax import Outcome

    @dataclasses.dataclass(frozen=True)
    class NaNPlane:
        genome_size: int = 2
        descriptor_low: tuple = (-5.0, -5.0)
        descriptor_high: tuple = (5.0, 5.0)
        n_areas: int = 1

        def evaluate(self, genomes, key=None):
            n = genomes.shape[0]
            bad = genomes[:, 0] > bad_from
            d = jnp.where(bad[:, None], jnp.nan, genomes)
            return Outcome(descriptor=d, reward=jnp.where(genomes[:, 1] > bad_from, jnp.inf, 0.0),
                           area=-jnp.ones(n, jnp.int32))

    return NaNPlane()


def test_non_finite_outcomes_are_counted_and_refused_on_every_path():
    """Issue #33 item 2: the policy is refuse, on every path. The pure step counts them in its
    metrics (`non_finite`); run_search (hence qdjax run and experiment) stops with one error
    naming them; a finite task counts 0."""
    import jax

    import qdjax
    from qdjax.runner import NonFiniteOutcomes

    ns = qdjax.make("ns", _nan_plane(1.5), 400, generation={"population": 20})
    _, metrics = jax.jit(ns.step)(jax.jit(ns.init)(jax.random.key(0)))
    assert int(metrics.non_finite) > 0  # N(0, 1) genes above 1.5: a few per generation
    fine = qdjax.make("ns", _nan_plane(100.0), 400, generation={"population": 20})
    _, metrics = jax.jit(fine.step)(jax.jit(fine.init)(jax.random.key(0)))
    assert int(metrics.non_finite) == 0
    with pytest.raises(NonFiniteOutcomes, match=r"returned \d+ non-finite outcome\(s\).*refuses them"):
        qdjax.run.run_search(ns, [0, 1])


def test_after_a_kill_before_the_first_checkpoint_both_answers_agree(capsys, tmp_path):
    """Issue #33 item 4: a folder holding config.json only (a run killed before its first
    checkpoint) gets the same advice with and without --resume: what it holds, and --overwrite."""
    out = tmp_path / "run"
    code, _, _ = run_cli(capsys, "run", "ns", "point2d", "--out", out, *POINT, "--no-plots")
    assert code == 0
    for f in out.iterdir():  # what a kill before the first checkpoint leaves
        if f.name != "config.json":
            f.unlink()
    answers = []
    for extra in ([], ["--resume"]):
        code, _, err = run_cli(capsys, "run", "ns", "point2d", "--out", out, *POINT, *extra)
        one_line_error(code, err)
        assert "a run stopped before its first checkpoint (config.json only)" in err and "--overwrite" in err
        answers.append(err)
    assert "--resume continues" not in answers[0] and "start the run with --overwrite" in answers[1]


def test_a_truncated_metrics_file_of_a_finished_run_is_named(capsys, run_copy):
    """Issue #33 item 5: --resume of a finished run whose metrics.csv was cut short says so."""
    lines = (run_copy / "metrics.csv").read_text().splitlines(keepends=True)
    (run_copy / "metrics.csv").write_text("".join(lines[: len(lines) // 2]))
    code, _, err = run_cli(capsys, "run", "ns", "point2d", "--seeds", "2", "--out", run_copy, *POINT, "--resume")
    one_line_error(code, err)
    assert "metrics.csv is truncated: seed" in err


def test_a_write_that_fails_mid_run_is_exit_code_1(capsys, tmp_path, monkeypatch):
    """Issue #33 item 5: a run that loses its folder's write permission (here: the summary's
    write fails) ends with rc 1 and one line, not rc 2, which means bad arguments."""
    from qdjax import io as qio

    real = qio.write_json

    def failing(path, obj):
        if Path(path).name == "summary.json":
            raise PermissionError(13, "Permission denied", str(path))
        real(path, obj)

    monkeypatch.setattr(qio, "write_json", failing)
    code, _, err = run_cli(capsys, "run", "ns", "point2d", "--out", tmp_path / "run", *POINT)
    assert code == 1 and "could not write its files" in err and "Permission denied" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.slow  # a STAX compile (about a minute on 2 cores) and the 30 s bound
def test_sigterm_during_an_autoencoder_training_exits_within_the_bound(tmp_path):
    """Issue #33 item 8, with a learned-space algorithm: STAX's chunk (exploration, then an
    autoencoder training of 3,000 epochs here) outlasts any cluster's grace period. SIGTERM in
    the middle of it exits within ABANDON_SECONDS (plus a margin), in one line saying what was
    kept, instead of waiting for the chunk's end."""
    from qdjax import runner

    out, log = tmp_path / "run", tmp_path / "stderr.txt"
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    args = ["run", "stax", "point2d", "--budget", "4000", "--out", out, "--set", "descriptor.epochs=3000",
            "--set", "descriptor.validation=0", "--chunk", "1", "--no-plots"]
    proc = subprocess.Popen([sys.executable, "-m", "qdjax._entry", *map(str, args)], env=env,
                            stderr=open(log, "w"), stdout=subprocess.DEVNULL)
    assert _wait_for(lambda: ": done in" in log.read_text(), 600), log.read_text()  # compiled: running
    time.sleep(20.0)  # past the init, inside the first chunk, which trains for 3000 epochs
    sent = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(runner.ABANDON_SECONDS + 60)
    assert code == 128 + signal.SIGTERM, log.read_text()
    assert time.monotonic() - sent < runner.ABANDON_SECONDS + 30
    text = log.read_text()
    assert "Traceback" not in text and "did not end within" in text and "start again with --overwrite" in text, text
