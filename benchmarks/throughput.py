"""Throughput of environment rollouts and of whole search generations.

Rows: rollouts of random genomes at several batch sizes (evaluations/s and env steps/s), one NS
generation inside a compiled chunk (200 genomes x 2000 steps, novelty against an archive sized
for 500,000 evaluations, selection and archive update included), and optionally a whole NS run.
Prints a table and writes JSON (default benchmarks/results/throughput_<device>.json).

  python benchmarks/throughput.py                       # CPU-sized defaults, HardMaze
  python benchmarks/throughput.py --env all --generation-steps 0   # rollouts of every env
  python benchmarks/throughput.py --batches 200,32768,65536 --full-run 500000   # on a GPU
  python benchmarks/throughput.py --generation-steps 10 --set unroll=4 --full-run 500000 --full-run-algos serene

`--set key=value` applies to the generation and whole-run rows, `--env-set key=value` to the
env of every row (`--env-set fused=false`: the jnp rollout on a GPU); XLA_FLAGS is recorded. `--seeds S` runs each rollout row's batch under
vmap over S seeds, as a search's seeds are (`--batches ""` skips the rollout rows).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
import qdjax  # noqa: E402
from envs.base import evaluate  # noqa: E402
from qdjax import config as config_lib  # noqa: E402
from qdjax.run import Runner, device_name  # noqa: E402


def timed_output(fn, *args, repeats: int = 5):
    """(output, compile + first call seconds, median seconds of the following calls)."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return out, first, float(np.median(times))


def median_alternating(fns: dict, args: dict, repeats: int) -> tuple[dict, dict]:
    """(compile + first call s, median call s) per name of `fns`, each called on args[name]; the
    calls alternate between the names, so that a drift of the machine's speed (a shared CPU, a
    GPU's clocks) falls on all of them alike."""
    first, times = {}, {n: [] for n in fns}
    for n, f in fns.items():
        t = time.perf_counter()
        jax.block_until_ready(f(args[n]))
        first[n] = time.perf_counter() - t
    for _ in range(repeats):
        for n, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f(args[n]))
            times[n].append(time.perf_counter() - t)
    return first, {n: float(np.median(v)) for n, v in times.items()}


def timed(fn, *args, repeats: int = 5):
    """(compile+first call seconds, median seconds of the following calls)."""
    return timed_output(fn, *args, repeats=repeats)[1:]


def report(row):
    """Print a row as soon as it is measured (a long GPU call may be cut off)."""
    if row["kind"] == "full_run":
        print(f"{row['algo'] + ' run':<14} {row['env']:<10} budget {row['budget']} x{row['seeds']} seeds: {row['wall_s']:.1f} s "
              f"(compile {row['compile_s']:.1f} s), {row['evals_per_s']:.0f} evals/s, coverage {row['coverage']}", flush=True)
    else:
        print(f"{row['kind']:<14} {row['env']:<10} {row['batch']:>7} {row.get('unroll', ''):>6} {row['ms']:>10.2f} "
              f"{row['evals_per_s']:>12.4g} {row['steps_per_s']:>12.3e}  compile {row.get('compile_s', 0):.1f} s", flush=True)
    return row


ENV_PARAMS: dict = {}  # --env-set, for every row's env


def _value(text: str):
    """An --env-set value: a bool, an int, a float, else the text."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def make_env(env_name: str):
    """The env of a row, with --env-set's parameters (those the env has)."""
    cls = envs.ENVIRONMENTS[env_name]
    names = {f.name for f in dataclasses.fields(cls)}
    return envs.make_env(env_name, **{k: v for k, v in ENV_PARAMS.items() if k in names})


def rollout_rows(env_name: str, batches, unrolls, repeats: int, seeds: int = 1):
    """One row per unroll and batch, yielded as measured. With seeds > 1 the rollout of `batch`
    genomes runs under vmap over `seeds` (a search's seeds), and the rates count every seed."""
    env = make_env(env_name)
    for unroll in unrolls:
        f = jax.jit(lambda g, u=unroll: evaluate(env, g, unroll=u).descriptor)
        if seeds > 1:
            f = jax.jit(jax.vmap(f))
        for b in batches:
            shape = (b, env.controller.genome_size) if seeds == 1 else (seeds, b, env.controller.genome_size)
            genomes = jax.random.normal(jax.random.key(b), shape)
            first, dt = timed(f, genomes, repeats=repeats)
            n = b * seeds
            yield report({"kind": "rollout", "env": env_name, "batch": b, "seeds": seeds, "unroll": unroll,
                          "ms": dt * 1e3, "evals_per_s": n / dt, "steps_per_s": n * env.episode_length / dt,
                          "compile_s": first - dt})


def generation_row(env_name: str, budget: int, steps: int, repeats: int, settings: dict):
    """Mean time of one NS generation inside a compiled chunk of `steps` generations."""
    env = make_env(env_name)
    algo = qdjax.algorithms.build("ns", env, budget, settings, from_text=True)
    runner = Runner(algo, [0], chunk_steps=steps)
    state, _ = runner.init()  # compiles the chunk too
    jax.block_until_ready(runner.run_chunk(state, steps))  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        state, m = runner.run_chunk(state, steps)
        jax.block_until_ready(state)
        times.append((time.perf_counter() - t) / steps)
    dt = float(np.median(times))
    lam = algo.offspring_size
    return {"kind": "ns_generation", "env": env_name, "batch": lam, "archive_capacity": algo.archive_capacity,
            "unroll": algo.config.unroll, "settings": settings,
            "ms": dt * 1e3, "evals_per_s": lam / dt, "steps_per_s": lam * env.episode_length / dt}


def full_run_row(algo_name: str, env_name: str, budget: int, seeds: int, settings: dict):
    env = make_env(env_name)
    t = time.perf_counter()
    algo = qdjax.algorithms.build(algo_name, env, budget, settings, from_text=True)
    runner = Runner(algo, list(range(seeds)))
    state, history = runner.init()
    state, history = runner.advance(state, history)
    jax.block_until_ready(state)
    wall = time.perf_counter() - t
    return {"kind": "full_run", "algo": algo_name, "env": env_name, "budget": budget, "seeds": seeds, "wall_s": wall,
            "settings": settings, "unroll": algo.config.unroll,
            "parallel_emitters": getattr(algo.config.exploitation, "parallel", None),
            "compile_s": runner.compile_seconds, "evals_per_s": budget * seeds / wall,
            "coverage": [float(c) for c in history.final("coverage")]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="hardmaze", help="comma-separated environments, or 'all' (rollout rows)")
    p.add_argument("--batches", default="200,1024,4096")
    p.add_argument("--unroll", default="1", help="comma-separated scan unrolls (rollout and generation rows)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seeds", type=int, default=1, help="rollout rows: each batch under vmap over this many seeds")
    p.add_argument("--generation-steps", type=int, default=10, help="generations per timed chunk (0: skip)")
    p.add_argument("--generation-budget", type=int, default=500_000, help="sizes the archive of the timed generation")
    p.add_argument("--full-run", type=int, default=0, help="also time whole runs of this budget (0: skip)")
    p.add_argument("--full-run-algos", default="ns", help="comma-separated algorithms for the whole runs")
    p.add_argument("--full-run-seeds", default="1", help="comma-separated seed counts (seeds run under vmap)")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                   help="algorithm setting for the generation and whole-run rows (repeatable)")
    p.add_argument("--env-set", dest="env_settings", action="append", default=[], metavar="KEY=VALUE",
                   help="environment parameter for every row, where the env has it (repeatable), e.g. fused=false")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    ENV_PARAMS.update({k: _value(v) for k, v in (item.split("=", 1) for item in a.env_settings)})

    device = device_name()
    xla_flags = os.environ.get("XLA_FLAGS", "")
    print(f"device: {device}  jax {jax.__version__}  XLA_FLAGS={xla_flags!r}  (fused kernels by default on a GPU; "
          f"--set env.fused=false for the jnp rollout)")
    print(f"{'kind':<14} {'env':<10} {'batch':>7} {'unroll':>6} {'ms/call':>10} {'evals/s':>12} {'env steps/s':>12}")
    env_names = sorted(envs.ENVIRONMENTS) if a.env == "all" else a.env.split(",")
    out = Path(a.out) if a.out else Path(__file__).parent / "results" / f"throughput_{jax.devices()[0].platform}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []

    def keep(new_rows):
        # Rewritten after every row so that a run cut off by a time limit keeps what it measured.
        rows.extend(new_rows)
        out.write_text(json.dumps({"device": device, "jax": jax.__version__, "xla_flags": xla_flags,
                                   "env_params": ENV_PARAMS, "rows": rows}, indent=2))

    if a.seeds < 1:
        p.error(f"--seeds={a.seeds}: must be >= 1")
    batches = [int(b) for b in a.batches.split(",")] if a.batches else []
    for name in env_names:
        for row in rollout_rows(name, batches, [int(u) for u in a.unroll.split(",")], a.repeats, a.seeds):
            keep([row])
    # Whole-search rows are for HardMaze when it is among them, else the first environment named.
    search_env = "hardmaze" if "hardmaze" in env_names else env_names[0]
    if a.generation_steps:
        settings = config_lib.parse_items(a.settings)
        # One generation row per --unroll value, unless --set fixes it.
        for unroll in [settings["unroll"]] if "unroll" in settings else [int(u) for u in a.unroll.split(",")]:
            keep([report(generation_row(search_env, a.generation_budget, a.generation_steps, a.repeats,
                                        {**settings, "unroll": str(unroll)}))])
    if a.full_run:
        for algo_name in a.full_run_algos.split(","):
            for seeds in (int(s) for s in a.full_run_seeds.split(",")):
                keep([report(full_run_row(algo_name, search_env, a.full_run, seeds, config_lib.parse_items(a.settings)))])
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
