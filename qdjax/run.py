"""Run folders: what `qdjax run` does, from checking its input to the last file.

Everything a user can get wrong is checked before anything is deleted, written or compiled: the
algorithm, its settings and the environment's parameters (built and validated), the seeds, the
memory the budget implies, the output folder (a folder, writable, empty unless --overwrite or
--resume), and for --resume the checkpoint (readable, of this run and version). Only then does
--overwrite remove the old run's files, and config.json is written first. The search is compiled
with a progress line and runs under `Interrupts`: SIGINT / SIGTERM stop it at the next chunk
(chunks last about `runner.CHUNK_SECONDS` at most) with a checkpoint (`Stopped`), checkpoints
are also written every `checkpoint_seconds`, and a finished run is reported as finished rather
than recomputed. A folder without summary.json is an unfinished run.

Devices: the seeds are spread over `devices` (default all local devices; see `qdjax.runner`).
Checkpoints hold the real seeds only, gathered on the host, and are padded and re-sharded when
loaded: a run checkpointed on 4 devices resumes on 1 (or 3), and the device count is not part
of config.json (it does not change the results, only where they are computed).
"""
from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

import envs
import qdjax
from qdjax import algorithms, checkpoint
from qdjax import config as config_lib
from qdjax import io as qio
from qdjax.config import fail
from qdjax.progressbar import CompileReport, ProgressBar
from qdjax.results import CHECKPOINT, write_results
from qdjax.runner import (  # noqa: F401
    ChunkAbandoned,
    History,
    Interrupts,
    Runner,
    Stopped,
    device_name,
    padded_seeds,
    run_search,
    seed_map,
    select_devices,
)

#: What a run writes: --overwrite removes these (and nothing else) from the folder.
RUN_FILES = ("config.json", "metrics.csv", "summary.json", CHECKPOINT, "time_coverage.csv")
RUN_PATTERNS = ("*_seed*.npz", "*.png", ".*.tmp")
MAX_SEED = 2**32 - 1


def use_compile_cache(folder: str | Path) -> None:
    """Keep compiled programs in `folder` (JAX's persistent cache): a rerun or resume of the same
    run loads them instead of compiling again."""
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def check_seeds(seeds: Sequence[int]) -> list[int]:
    seeds = [int(s) for s in seeds]
    if not seeds:
        fail("--seeds", 0, "must be >= 1")
    if min(seeds) < 0 or max(seeds) > MAX_SEED:
        fail("--first-seed", seeds[0], f"seeds must lie in 0 .. {MAX_SEED} (they are the PRNG seeds)")
    return seeds


FOLDER_STATES = {
    "finished": "a finished run (summary.json)",
    "resumable": f"an unfinished run with its checkpoint ({CHECKPOINT})",
    "unstarted": "a run stopped before its first checkpoint (config.json only)",
    "other": "files that are not a qdjax run's",
    "empty": "nothing",
}


def check_metrics_file(out: Path, summary: dict[str, Any]) -> None:
    """A finished run's metrics.csv ends, for every seed, at the evaluations its summary.json
    gives: a file cut short (a copy interrupted, a disk full elsewhere) is a ValueError naming it."""
    import csv

    path = out / "metrics.csv"
    last: dict[str, str] = {}
    try:
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                last[row.get("seed")] = row.get("evaluations")
    except (OSError, csv.Error, UnicodeDecodeError) as e:
        raise ValueError(f"{path} cannot be read ({e}); the run's other files are intact: restore it, or run "
                         "again with --overwrite") from None
    for seed, evaluations in zip(summary.get("seeds", []), summary.get("evaluations", [])):
        got = last.get(str(seed))
        if got is None or not got.isdigit() or int(got) != int(evaluations):
            raise ValueError(f"{path} is truncated: seed {seed}'s rows end at {got or 'no row'} evaluations, "
                             f"summary.json says {evaluations}; restore it, or run again with --overwrite")


def folder_state(out: Path) -> str:
    """What a non-empty run folder holds: a key of FOLDER_STATES."""
    if (out / "summary.json").exists():
        return "finished"
    if (out / CHECKPOINT).exists():
        return "resumable"
    if (out / "config.json").exists():
        return "unstarted"
    return "other" if any(p.name != LOCK_FILE for p in out.iterdir()) else "empty"


def check_out_dir(out: Path, overwrite: bool, resume: bool) -> None:
    """The folder can take this run; nothing on disk changes."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if out.exists() and any(p.name != LOCK_FILE for p in out.iterdir()) and not (overwrite or resume):
        held = folder_state(out)
        choice = {"finished": "--overwrite replaces it (--resume would recompute nothing)",
                  "resumable": "--resume continues it bitwise, --overwrite starts it again",
                  "unstarted": "--overwrite starts it again (--resume has nothing to continue)",
                  "other": "--overwrite replaces the run files only, keeping the others"}[held]
        raise ValueError(f"--out {out} exists and is not empty: it holds {FOLDER_STATES[held]}; {choice}")
    existing = out
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"--out {out}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out}: cannot write in {existing} (permission denied); choose another folder")


#: The run folder's owner: a file locked (flock) by the process writing the folder. The kernel
#: releases the lock when that process ends, however it ends, so a crash never leaves it held.
LOCK_FILE = ".qdjax.lock"


def _in_use(out: Path, path: Path) -> ValueError:
    try:
        owner = path.read_text().strip() or "unknown"
    except OSError:
        owner = "unknown"
    return ValueError(f"--out {out} is in use by another qdjax process ({owner}): wait for it to finish, or stop it "
                      "(SIGINT or SIGTERM checkpoints it; then --resume)")


def lock_folder(out: Path) -> int:
    """Own `out` (an existing folder) until `unlock_folder`: returns the lock's file descriptor,
    or raises a ValueError naming the process that owns it."""
    path = out / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _in_use(out, path) from None
        try:  # the owner before us may have removed the file between our open and our lock
            if os.fstat(fd).st_ino == os.stat(path).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    os.ftruncate(fd, 0)
    os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}, since {time.strftime('%Y-%m-%d %H:%M:%S')}".encode())
    return fd


def unlock_folder(out: Path, fd: int) -> None:
    (out / LOCK_FILE).unlink(missing_ok=True)  # while still held: no other process owns this file
    os.close(fd)


def check_not_in_use(out: Path) -> None:
    """Refuse at planning time a folder that another process is writing (nothing changes)."""
    path = out / LOCK_FILE
    if not path.exists():
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        raise _in_use(out, path) from None
    finally:
        os.close(fd)


def clear_old_run(out: Path) -> None:
    """Remove a previous run's files from `out` (--overwrite), and only those."""
    for name in RUN_FILES:
        (out / name).unlink(missing_ok=True)
    for pattern in RUN_PATTERNS:
        for p in out.glob(pattern):
            p.unlink()


def state_bytes(algo, n_seeds: int) -> int:
    """Bytes of the search state for n seeds (from its shapes: nothing is allocated)."""
    shapes = jax.eval_shape(algo.init, jax.random.key(0))
    return n_seeds * sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(shapes)
                         if hasattr(x, "shape") and not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key))


def available_memory() -> tuple[int, str]:
    """(bytes the run may use, what limits it): the accelerator's memory, or the host's."""
    device = jax.local_devices()[0]  # (with several processes, jax.devices()[0] may be another host's)
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"]), f"{device.device_kind} memory"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024, "available host memory"
    except OSError:
        pass
    return 2**63 - 1, "unknown"


def check_memory(algo, n_seeds: int, n_devices: int = 1) -> None:
    """Refuse a run whose state alone (twice: the step keeps the previous one) exceeds memory:
    an accelerator's for its share of the (padded) seeds, the host's for all of them."""
    slots = padded_seeds(n_seeds, n_devices)
    on_host = jax.devices()[0].platform == "cpu"
    need, (have, what) = 2 * state_bytes(algo, slots if on_host else slots // n_devices), available_memory()
    if need > have:
        gib = lambda b: f"{b / 2**30:.1f} GiB"
        raise ValueError(f"budget={algo.budget} with {n_seeds} seed(s) needs about {gib(need)} for the search state "
                         f"(its archives are sized from the budget); the limit is {gib(have)} of {what}: "
                         "lower --budget or --seeds")


def checkpoint_evaluations(path: Path) -> int:
    """The evaluations per seed a checkpoint holds (0 when there is none)."""
    if not path.exists():
        return 0
    with np.load(path) as c:
        return int(c["history/evaluations"][:, -1].min()) if "history/evaluations" in c.files else 0


def first_difference(a: Any, b: Any, where: str = "") -> tuple[str, Any, Any]:
    """(dotted path, a's value, b's value) of the first place two JSON values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k, "<absent>") != b.get(k, "<absent>"):
                return first_difference(a.get(k, "<absent>"), b.get(k, "<absent>"), f"{where}.{k}" if where else k)
    return where or "(the whole file)", a, b


@dataclasses.dataclass
class Plan:
    """A run checked by `plan_run`: what `execute` needs, nothing written yet. `resumed` is the
    loaded checkpoint (state, history arrays, wall seconds) for --resume; `finished` the summary
    of a run that is already finished (then there is nothing to execute)."""

    out: Path
    env: Any
    algo: Any
    config: dict[str, Any]
    runner: Runner
    overwrite: bool
    resume: bool
    resumed: tuple | None = None
    finished: dict[str, Any] | None = None


def plan_run(
    algo_name: str,
    env_name: str,
    budget: int,
    seeds: Sequence[int],
    out: str | Path,
    settings: dict[str, Any] | None = None,
    env_params: dict[str, Any] | None = None,
    overwrite: bool = False,
    resume: bool = False,
    chunk_steps: int | None = None,
    checkpoint_seconds: float = 60.0,
    from_text: bool = False,
    devices: int | Sequence[jax.Device] | None = None,
) -> Plan:
    """Every check of `run_to_dir` (see the module docstring), with nothing written or compiled:
    raises a one-line ValueError for bad input. `qdjax experiment` plans all its cells first."""
    env_params = algorithms.env_params(algo_name, env_name, env_params)  # the entry's env defaults, then the user's
    env = envs.make_env(env_name, **env_params)
    algo = algorithms.build(algo_name, env, budget, settings, from_text=from_text)
    seeds = check_seeds(seeds)
    chosen = select_devices(devices)
    if chunk_steps is not None:
        config_lib.check_int("--chunk", chunk_steps, 1)
    config_lib.check_number("--checkpoint-every", checkpoint_seconds, 0.0)
    out = Path(out)
    config = {
        "algo": algo.name,
        "env": env_name,
        "env_params": dict(env_params or {}),
        "budget": int(budget),
        "seeds": seeds,
        "settings": config_lib.to_dict(algo.config),
    }
    check_memory(algo, len(seeds), min(len(chosen), len(seeds)))
    check_out_dir(out, overwrite, resume)
    check_not_in_use(out)
    plan = Plan(out, env, algo, config, Runner(algo, seeds, chunk_steps, chosen), overwrite, resume)
    if resume:
        previous = out / "config.json"
        if previous.exists():
            recorded, asked = qio.read_json(previous), json.loads(json.dumps(config, default=qio.jsonable))
            if recorded != asked:
                where, was, now = first_difference(recorded, asked)
                raise ValueError(f"--resume: {previous} describes another run ({where}: {was!r} there, {now!r} "
                                 "asked now); resume with the same settings, use a new --out, or --overwrite")
        if (out / "summary.json").exists() and previous.exists():
            plan.finished = {**qio.read_json(out / "summary.json"), "already_finished": True}
            check_metrics_file(out, plan.finished)
            return plan
        if not (out / CHECKPOINT).exists():
            what = FOLDER_STATES[folder_state(out)]
            raise ValueError(f"--resume: nothing to resume in {out}: it holds {what}, and no {CHECKPOINT}; "
                             "start the run with --overwrite instead (or a new --out)")
        plan.resumed = checkpoint.load(out / CHECKPOINT, plan.runner.state_shapes(), config, qdjax.__version__)
    return plan


def run_to_dir(
    algo_name: str,
    env_name: str,
    budget: int,
    seeds: Sequence[int],
    out: str | Path,
    settings: dict[str, Any] | None = None,
    env_params: dict[str, Any] | None = None,
    overwrite: bool = False,
    resume: bool = False,
    progress: bool = True,
    chunk_steps: int | None = None,
    checkpoint_seconds: float = 60.0,
    plots: bool = True,
    from_text: bool = False,
    devices: int | Sequence[jax.Device] | None = None,
) -> dict[str, Any]:
    """The CLI's `run`: validate everything, search, write the run folder; returns the summary.
    `settings` are dotted ({'generation.population': 20}), as text when `from_text`. `devices`:
    a number of local devices, the devices themselves, or None for all local devices. Raises
    ValueError for bad input (nothing on disk changed) and `Stopped` after a signal."""
    plan = plan_run(algo_name, env_name, budget, seeds, out, settings, env_params, overwrite, resume, chunk_steps,
                    checkpoint_seconds, from_text, devices)
    return execute(plan, progress, checkpoint_seconds, plots)


def execute(plan: Plan, progress: bool = True, checkpoint_seconds: float = 60.0, plots: bool = True) -> dict[str, Any]:
    """Run a checked `Plan` and write its folder (config.json first, summary.json last); returns
    the summary (a finished run's, marked `already_finished`, without running anything)."""
    if plan.finished is not None:
        return plan.finished
    out = plan.out
    out.mkdir(parents=True, exist_ok=True)
    fd = lock_folder(out)
    try:
        return _execute(plan, progress, checkpoint_seconds, plots)
    finally:
        unlock_folder(out, fd)


def _execute(plan: Plan, progress: bool, checkpoint_seconds: float, plots: bool) -> dict[str, Any]:
    out, env, algo, config, runner, budget = plan.out, plan.env, plan.algo, plan.config, plan.runner, plan.algo.budget
    start = time.perf_counter()
    label = f"{algo.name} {config['env']} x{len(runner.seeds)} seeds"
    fresh = plan.resumed is None
    # From here a signal exits at once with what the folder then holds; the old run's files are
    # cleared and config.json written under the same guard (an interrupted write leaves no file).
    message = (f"interrupted while compiling, before the run started: {out} holds its config.json at most; "
               f"start again with --overwrite --out {out}" if fresh else
               f"interrupted while compiling: the checkpoint in {out} is unchanged; continue with --resume")
    with Interrupts(message) as stop:
        stop.compiling = True
        if plan.overwrite and not plan.resume:
            clear_old_run(out)
        qio.write_json(out / "config.json", config)
        report = CompileReport(f"compiling {algo.name} for {config['env']}", enabled=progress)
        stop.compiling = True
        runner.compile(report)
        stop.compiling = False
        report.done(runner.compile_seconds)
        if plan.resumed is None:
            state, history = runner.init()
            elapsed_before = 0.0
        else:
            state, arrays, elapsed_before = plan.resumed
            state, history = runner.place(state), History(arrays)
            done = int(history.final("evaluations").min())
            if progress:
                print(f"resuming {out}: {done} of {budget} evaluations per seed done", file=sys.stderr, flush=True)
        last_save = [time.perf_counter()]

        def save(state, history):
            checkpoint.save(out / CHECKPOINT, runner.gather(state), history.arrays, elapsed_before + time.perf_counter() - start,
                            config, qdjax.__version__)
            last_save[0] = time.perf_counter()

        def on_chunk(state, history):
            if time.perf_counter() - last_save[0] >= checkpoint_seconds:
                save(state, history)

        bar = ProgressBar(budget, label, enabled=progress, initial=int(history.final("evaluations").min()))
        runner.latest = (state, history)
        try:
            state, history = runner.advance(state, history, bar, on_chunk, should_stop=lambda: stop.received is not None)
        except KeyboardInterrupt:  # a handler of the caller's raised it: keep what is done
            save(*runner.latest)
            raise
        except ChunkAbandoned:  # the checkpoint on disk (if any) stays what a resume continues from
            saved = checkpoint_evaluations(out / CHECKPOINT)
            raise Stopped(stop.received, saved, abandoned=True) from None
        finally:
            bar.close()
        if stop.received is not None and not runner.finished(history):
            save(state, history)
            raise Stopped(stop.received, int(history.final("evaluations").min()))
    jax.block_until_ready(state)
    wall = elapsed_before + time.perf_counter() - start
    state = runner.gather(state)  # the real seeds: padding never reaches a file
    checkpoint.save(out / CHECKPOINT, state, history.arrays, wall, config, qdjax.__version__)
    return write_results(out, env, algo, config, state, history, wall, runner.compile_seconds, plots,
                         devices=runner.devices)
