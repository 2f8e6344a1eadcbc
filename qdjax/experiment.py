"""Experiments: the cells of a spec (`qdjax.spec`) run as ordinary run folders, by one process or
by many (`jax.distributed`), and the report of all of them.

Launch. With `--coordinator HOST:PORT --num-processes N --process-id I`, or `--distributed`, or
when a multi-process launcher is detected (an `srun` step of several SLURM tasks, an Open MPI
job of several ranks), `initialize` calls `jax.distributed.initialize` before anything starts
JAX's backend (JAX then reads the coordinator and ranks from SLURM / Open MPI itself). Under
SLURM JAX gives each process only the GPU of its local task id; with one task per node qdjax
hands it all the node's GPUs instead (unless JAX_LOCAL_DEVICE_IDS says otherwise).

Work. Cell i (in the spec's order) belongs to process i % process_count: deterministic, the
same on every process without talking, and each process runs its cells one after the other
with the spec's seeds sharded over its own `jax.local_devices()` (`qdjax.run`, exactly as
`qdjax run` does, so a cell resumes with the same rules, on any process or device count). No
array ever crosses processes; each process writes only its own cells' folders. Every process
checks every cell's algorithm, settings and budget before any writes, so a bad spec fails the
same way everywhere; each plans (folder, checkpoint) only its own cells, which no other process
touches.

Barrier. When its cells are done, a process waits at a barrier of JAX's coordination service
(the distributed client's `wait_at_barrier` and key-value store, which JAX's own array
serialization waits with; checked here with jax 0.10.2), not at
`multihost_utils.sync_global_devices`: that one is a psum compiled over every device of every
process, so it would set up cross-process collectives (Gloo on CPUs, NCCL on GPUs) for one
call, and a process that failed could not say which cell. The service's barrier is a message to
process 0's coordinator: it runs on CPUs and GPUs alike, needs no polling, knows a finished
process from a slow one, and `--wait` bounds it. A process whose cell failed still reaches the
barrier (then fails), having put the cell's name in the key-value store, so process 0 is never
left waiting for it and names it at once; one stopped by a signal checkpoints and exits, and the
coordination service then fails the others' wait. After the barrier process 0 waits up to
`VISIBLE_SECONDS` for each cell's summary.json to appear on the shared file system (NFS caches
directory listings), names the cells that have none (unfinished: rerun with --resume), and
otherwise writes the report (`qdjax.report`) from the folders on disk. Without a usable client
(one process, or a JAX without it) the wait is that file check alone, for up to `--wait` seconds.
"""
from __future__ import annotations

import os
import re
import sys
import time
from pathlib import Path
from typing import Any

import jax

import envs
from qdjax import algorithms
from qdjax import report as report_lib
from qdjax import run as run_lib
from qdjax.runner import Stopped
from qdjax.spec import Cell, Spec

BARRIER = "qdjax_experiment_cells_done"
VISIBLE_SECONDS = 120.0  # a shared file system's delay in showing another host's files
DEFAULT_WAIT = 7 * 24 * 3600.0  # the longest a process waits for the others (a week of cells)


class ExperimentError(RuntimeError):
    """The experiment ran but could not finish (a process failed, cells are unfinished)."""


def owner(index: int, process_count: int) -> int:
    """The process that runs cell `index`."""
    return index % process_count


def detected_cluster() -> str | None:
    """The multi-process launcher JAX would read ranks from, if it started several processes."""
    env = os.environ
    slurm = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")
    if all(v in env for v in slurm) and int(env["SLURM_NTASKS"]) > 1:
        return "slurm"
    if "OMPI_MCA_orte_hnp_uri" in env and int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
        return "ompi"
    return None


def check_launch(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """The explicit launch flags: all three or none, and consistent (plain Python, before JAX)."""
    given = [x is not None for x in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise ValueError("--coordinator, --num-processes and --process-id go together: give all three (or none, "
                         "to let JAX read them from SLURM / Open MPI with --distributed)")
    if not any(given):
        return
    if not re.fullmatch(r"[^\s:]+:\d{1,5}", coordinator):
        raise ValueError(f"--coordinator={coordinator!r} is invalid: must be HOST:PORT (process 0's host)")
    if num_processes < 1:
        raise ValueError(f"--num-processes={num_processes} is invalid: must be >= 1")
    if not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id={process_id} is invalid: must be >= 0 and < --num-processes={num_processes}")


def initialize(distributed: bool = False, coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, timeout_seconds: int = 300) -> bool:
    """Start `jax.distributed` if asked to (explicit flags, `distributed`) or launched by a
    detected cluster; returns whether it did. Must run before anything starts JAX's backend."""
    check_launch(coordinator, num_processes, process_id)
    if coordinator is not None:
        jax.distributed.initialize(coordinator, num_processes, process_id, initialization_timeout=timeout_seconds)
        return True
    cluster = detected_cluster()
    if not (distributed or cluster):
        return False
    env = os.environ
    one_task_per_node = (cluster == "slurm" and "JAX_LOCAL_DEVICE_IDS" not in env
                         and env.get("SLURM_STEP_NUM_TASKS", env["SLURM_NTASKS"])
                         == env.get("SLURM_STEP_NUM_NODES", env.get("SLURM_JOB_NUM_NODES")))
    # (A hang here means a process of the launch never started: say what is being waited for.)
    print(f"qdjax: starting jax.distributed from the {cluster or 'detected'} environment (up to {timeout_seconds} s)",
          file=sys.stderr, flush=True)
    jax.distributed.initialize(initialization_timeout=timeout_seconds)
    if one_task_per_node:
        # JAX restricted this process to the GPU of SLURM_LOCALID (0): with one process per node
        # it should drive all of them. (The backend has not started: the setting still applies.)
        jax.config.update("jax_cuda_visible_devices", "all")
        jax.config.update("jax_rocm_visible_devices", "all")
    return True


def _client():
    """JAX's distributed client (None with one process or where JAX has moved it)."""
    try:
        from jax._src import distributed
    except ImportError:
        return None
    client = getattr(distributed.global_state, "client", None)
    return client if hasattr(client, "wait_at_barrier") else None


def barrier(seconds: float, failed: str = "") -> dict[int, str] | None:
    """Wait until every process is here (see the module docstring), each telling the others which
    of its cells failed (`failed`: their names, or ""); returns {process: its failed cells} on
    process 0, {} on the others, None where there is no coordination service (one process)."""
    client = _client() if jax.process_count() > 1 else None
    if client is None:
        return None
    pid = jax.process_index()
    try:
        client.key_value_set(f"{BARRIER}/{pid}", failed or "-")
        client.wait_at_barrier(BARRIER, int(min(seconds, 2**31 / 1000 - 1) * 1000))  # (key, ms): as jax passes them
        if pid != 0:
            return {}
        told = {i: client.blocking_key_value_get(f"{BARRIER}/{i}", 60_000) for i in range(jax.process_count())}
    except Exception as e:  # jax's runtime error: a process died, or the time ran out
        raise ExperimentError(f"process {pid} gave up waiting for the other processes "
                              f"({type(e).__name__}: {str(e).strip().splitlines()[0]}); the cells without a "
                              "summary.json are unfinished: rerun the same command with --resume") from None
    return {i: "" if v == "-" else v for i, v in told.items()}


def unfinished(out: Path, cells: list[Cell], seconds: float, poll: float = 1.0) -> list[Cell]:
    """The cells still without summary.json after up to `seconds` of waiting."""
    deadline = time.monotonic() + seconds
    while True:
        missing = [c for c in cells if not (out / c.name / "summary.json").exists()]
        if not missing or time.monotonic() >= deadline:
            return missing
        time.sleep(poll)


def _plan(spec: Spec, cell: Cell, out: Path, *, overwrite: bool, resume: bool, devices, chunk_steps,
          checkpoint_seconds: float) -> run_lib.Plan:
    settings, env_params = cell.split()
    folder = out / cell.name
    if resume and not any((folder / f).exists() for f in (run_lib.CHECKPOINT, "summary.json")):
        # Never started, or stopped before its first checkpoint (an experiment cut short before
        # this cell): there is nothing to continue, so --resume starts it (`qdjax run` refuses).
        resume, overwrite = False, True
    return run_lib.plan_run(cell.algo, cell.env, cell.budget, spec.seeds, folder, settings=settings,
                            env_params=env_params, overwrite=overwrite, resume=resume, chunk_steps=chunk_steps,
                            checkpoint_seconds=checkpoint_seconds, from_text=True, devices=devices)


def check_cell(spec: Spec, cell: Cell) -> None:
    """What `plan_run` checks of another process's cell apart from its folder and memory (that
    process's to check, on its devices): the algorithm, its settings, the environment, the budget."""
    settings, env_params = cell.split()
    env = envs.make_env(cell.env, **algorithms.env_params(cell.algo, cell.env, env_params))
    algorithms.build(cell.algo, env, cell.budget, settings, from_text=True)


def run_experiment(spec: Spec, out: str | Path, *, overwrite: bool = False, resume: bool = False,
                   devices: int | None = None, progress: bool = True, plots: bool = True,
                   chunk_steps: int | None = None, checkpoint_seconds: float = 60.0,
                   wait_seconds: float = DEFAULT_WAIT) -> dict[str, Any] | None:
    """Run this process's cells of `spec` into `out`/<cell>/, wait for the others, and (process 0)
    write the report; returns the report on process 0, None on the others. Raises ValueError
    (nothing written) for bad input, `Stopped` after a signal, `ExperimentError` when a process
    or cell did not finish."""
    out = Path(out)
    pid, count = jax.process_index(), jax.process_count()
    mine = [c for c in spec.cells if owner(c.index, count) == pid]
    plans = {}
    for cell in spec.cells:
        try:
            if cell in mine:
                plans[cell.name] = _plan(spec, cell, out, overwrite=overwrite, resume=resume, devices=devices,
                                         chunk_steps=chunk_steps, checkpoint_seconds=checkpoint_seconds)
            else:
                check_cell(spec, cell)
        except ValueError as e:
            raise ValueError(f"{spec.path}: cell {cell.name} ({cell.where}): {e}") from None
    if pid == 0:
        out.mkdir(parents=True, exist_ok=True)
        report_lib.record_experiment(out, spec, count)
    n_devices = len(run_lib.select_devices(devices))
    print(f"qdjax: process {pid} of {count}: {len(mine)} of {len(spec.cells)} cells "
          f"({', '.join(c.name for c in mine) or 'none'}) on {n_devices} local device(s)", file=sys.stderr, flush=True)
    failure, failed = None, ""
    for cell in mine:
        try:
            summary = run_lib.execute(plans.pop(cell.name), progress, checkpoint_seconds, plots)
        except Stopped:
            raise  # checkpointed: the others' barrier fails when this process leaves
        except Exception as e:  # reach the barrier anyway, so that no process waits for this one
            failure, failed = e, cell.name
            break
        state = "already finished" if summary.get("already_finished") else f"{summary['wall_seconds']:.1f} s"
        print(f"qdjax: process {pid}: {cell.name} done ({state}; coverage {summary['coverage_mean']:.2f} %)",
              file=sys.stderr, flush=True)
    told = barrier(wait_seconds, failed)
    if failure is not None:
        raise failure
    if pid != 0:
        return None
    failures = [f"{name} (process {i})" for i, name in (told or {}).items() if name]
    if failures:  # known at once: no need to wait for their files
        raise ExperimentError(f"cell(s) failed: {', '.join(failures)} (see that process's output); the cells "
                              "without summary.json are unfinished: rerun with --resume")
    # One process: its own cells are on disk or failed. Several: after the barrier only the file
    # system's delay is left; without a barrier, the file check is the wait.
    missing = unfinished(out, list(spec.cells), 0.0 if count == 1 else VISIBLE_SECONDS if told is not None
                         else wait_seconds)
    if missing:
        raise ExperimentError(f"{len(missing)} cell(s) have no summary.json: "
                              + ", ".join(f"{c.name} (process {owner(c.index, count)})" for c in missing)
                              + "; they did not finish (see that process's output): rerun with --resume")
    return report_lib.write_report(out, spec, count, plots=plots)
