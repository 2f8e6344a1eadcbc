"""A whole STAX run, timed step by step, and where its time goes.

Every step (one SERENE scheduler decision: an exploration chunk, maybe an exploitation chunk,
and the autoencoder's training when due) runs as its own compiled call and is timed on the
host. The time of AE training and re-encoding is the excess of the steps that trained over the
median of their untrained neighbours (same kind of step, +-5 steps); re-encoding alone is timed
on the final state and scaled to each training by the stored individuals then. Rollouts and the
encoding of new genomes are timed per call (an NS generation of 200, an emitter batch of E x 12)
and multiplied by the number of such calls. Peak device memory comes from the allocator.

The run checkpoints (state, history, step times) every minute and on --time-limit, so that a run
longer than one call can go on with --resume (a stopped run still reports its time so far, unless
--no-partial-report); the compiled program can be kept between calls with --compile-cache DIR (a
second call on the same machine then loads it instead of compiling again; on another machine of
the same kind it was seen to miss).

  python benchmarks/stax_run.py --budget 500000 --work runs/stax500k --time-limit 540
  python benchmarks/stax_run.py --budget 500000 --work runs/stax500k --time-limit 540 --resume
  python benchmarks/stax_run.py --budget 4000 --set env.episode_length=100 --work /tmp/s   # CPU smoke
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from throughput import timed  # noqa: E402  (this script's folder is on sys.path)

import envs  # noqa: E402
import qdjax  # noqa: E402
from qdjax import checkpoint  # noqa: E402
from qdjax import io as qio  # noqa: E402
from qdjax.cli import split_settings  # noqa: E402
from qdjax.run import History, Runner, device_name, use_compile_cache  # noqa: E402

STEP_FIELDS = ("seconds", "evaluations", "explored", "exploited", "trained", "epochs", "stored")


def peak_memory_mib() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def step_row(prev: dict, metrics: dict, seconds: float, population: int) -> list:
    """One step's row (STEP_FIELDS) from the metrics before and after it (seed 0)."""
    m = {k: np.asarray(v)[0, -1] for k, v in metrics.items()}
    return [seconds, int(m["evaluations"]), int(m["explore_chunks"] - prev["explore_chunks"]),
            int(m["exploit_chunks"] - prev["exploit_chunks"]), int(m["ae_trainings"] - prev["ae_trainings"]),
            int(m["ae_epochs"]), int(m["archive_size"] + m["reward_archive_size"] + population)]


def training_excess(steps: np.ndarray) -> np.ndarray:
    """Per step that trained: its time minus the median of untrained steps of the same kind
    within +-5 steps (the time of the training and re-encoding)."""
    secs, exploited, trained = steps[:, 0], steps[:, 3] > 0, steps[:, 4] > 0
    out = []
    for i in np.flatnonzero(trained):
        lo, hi = max(0, i - 5), min(len(steps), i + 6)
        near = [j for j in range(lo, hi) if not trained[j] and exploited[j] == exploited[i]]
        base = np.median(secs[near]) if near else np.median(secs[~trained])
        out.append(max(0.0, secs[i] - base))
    return np.asarray(out)


def component_times(algo, state) -> dict:
    """Seconds per call of the parts of a step, on the final state of seed 0."""
    s = jax.tree.map(lambda x: x[0], state)
    space, x = algo.descriptor.space(algo.task), algo.exploitation
    reencode = jax.jit(lambda s: algo.map_individuals(s, lambda ind, m: space.reencode(s.descriptor.ae, ind, m, True)))
    counted = []
    algo.map_individuals(s, lambda ind, m: counted.append(int(np.asarray(jnp.broadcast_to(
        m, ind.render_states.shape[:-2])).sum())) or ind)
    out = {"reencode_s": timed(reencode, s, repeats=3)[1], "reencode_stored": sum(counted)}
    for name, batch in [("generation", algo.offspring_size), ("emitters", x.parallel * x.per_emitter)]:
        genomes = jax.random.uniform(jax.random.key(batch), (batch, algo.task.genome_size), minval=algo.bounds[0],
                                     maxval=algo.bounds[1])
        roll = jax.jit(lambda g: algo.task.evaluate(g))
        render_states = roll(genomes).render_states
        describe = jax.jit(lambda rs: space.describe(s.descriptor.ae, rs))
        out[f"{name}_batch"] = batch
        out[f"{name}_rollout_s"] = timed(roll, genomes)[1]
        out[f"{name}_encode_s"] = timed(describe, render_states)[1]
    return out


def shares(steps: np.ndarray, parts: dict, generations: int, exploit_evaluations: int, loop_s: float) -> dict:
    """Seconds in rollouts, encoding new genomes, AE training, re-encoding and the rest."""
    excess = training_excess(steps)
    stored_at = steps[steps[:, 4] > 0, 6]
    # Re-encoding cost grows with what is stored; scaled from the final state's timing.
    reencode = float(np.sum(parts["reencode_s"] * stored_at / max(1, steps[-1, 6])))
    emitter_calls = int(np.ceil(exploit_evaluations / parts["emitters_batch"]))
    seconds = {
        "rollouts": generations * parts["generation_rollout_s"] + emitter_calls * parts["emitters_rollout_s"],
        "encoding_new_genomes": generations * parts["generation_encode_s"] + emitter_calls * parts["emitters_encode_s"],
        "ae_training": max(0.0, float(excess.sum()) - reencode),
        "reencoding": reencode,
    }
    # Novelty, selection, archives and host overhead; negative if the estimates above overshoot.
    seconds["other"] = loop_s - sum(seconds.values())
    return {"seconds": seconds, "share": {k: v / loop_s for k, v in seconds.items()},
            "ns_generations": generations, "emitter_calls": emitter_calls}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", default="stax")
    p.add_argument("--env", default="curling")
    p.add_argument("--budget", type=int, default=500_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                   help="algorithm setting, or env.KEY=VALUE (repeatable)")
    p.add_argument("--work", required=True, help="folder for the checkpoint")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--time-limit", type=float, default=float("inf"), help="checkpoint and stop after this many seconds")
    p.add_argument("--compile-cache", default=None, help="JAX persistent compilation cache folder")
    p.add_argument("--no-partial-report", action="store_true",
                   help="on --time-limit, only checkpoint (skip timing the parts of a step for the run so far)")
    p.add_argument("--out", default=None, help="JSON (default benchmarks/results/stax_run_<env>_<platform>.json)")
    a = p.parse_args(argv)
    if a.compile_cache:
        use_compile_cache(a.compile_cache)
    start = time.perf_counter()
    settings, env_params = split_settings(a.algo, a.env, a.settings)
    env = envs.make_env(a.env, **env_params)
    algo = qdjax.algorithms.build(a.algo, env, a.budget, settings, from_text=True)
    if not algo.descriptor.learned:
        raise SystemExit(f"{a.algo} has no learned space; this benchmark times AE training")
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    out = Path(a.out) if a.out else Path(__file__).parent / "results" / f"stax_run_{a.env}_{jax.devices()[0].platform}.json"

    run_config = {"algo": a.algo, "env": a.env, "budget": a.budget, "seed": a.seed, "settings": a.settings}
    runner = Runner(algo, [a.seed], chunk_steps=1)
    state, history = runner.init()
    segments, steps, before = [], [], 0.0
    if a.resume:
        state, arrays, before = checkpoint.load(work / "checkpoint.npz", state, run_config, qdjax.__version__)
        history = History(arrays)
        saved = json.loads((work / "steps.json").read_text())
        segments, steps = saved["segments"], saved["steps"]
    runner.compile()
    segment = {"compile_s": runner.compile_seconds, "setup_s": time.perf_counter() - start, "loop_s": 0.0}
    segments.append(segment)
    print(f"{device_name()}  jax {jax.__version__}: {a.algo} {a.env} budget {a.budget}, "
          f"setup {segment['setup_s']:.1f} s (compile {segment['compile_s']:.1f} s), from step {len(steps)}", flush=True)
    population = algo.pop_size + algo.offspring_size

    def save():
        segment["peak_memory_mib"] = peak_memory_mib()
        checkpoint.save(work / "checkpoint.npz", state, history.arrays, before + time.perf_counter() - start, run_config,
                        qdjax.__version__)
        qio.write_json(work / "steps.json", {"segments": segments, "steps": steps})

    last_save = time.perf_counter()
    done = lambda: history.final("evaluations").min() >= a.budget or history.steps >= algo.n_steps
    while not done() and time.perf_counter() - start < a.time_limit:
        prev = {k: np.asarray(v)[0, -1] for k, v in history.arrays.items()}
        t = time.perf_counter()
        state, metrics = runner.run_chunk(state, 1)
        jax.block_until_ready(state)
        dt = time.perf_counter() - t
        segment["loop_s"] += dt
        history = history.extend(jax.tree.map(np.asarray, metrics), 1)
        steps.append(step_row(prev, history.arrays, dt, population))
        if len(steps) % 20 == 0:
            r = steps[-1]
            print(f"step {len(steps)}: {r[1]} evaluations, {segment['loop_s']:.0f} s in this call, "
                  f"coverage {history.final('coverage')[0]:.1f} %, trainings {int(history.final('ae_trainings')[0])}", flush=True)
        if time.perf_counter() - last_save > 60:
            save()
            last_save = time.perf_counter()
    save()
    if not steps:
        print("stopped before the first step (time limit); continue with --resume", flush=True)
        return 1
    if not done():
        print(f"stopped at {steps[-1][1]} evaluations (time limit); continue with --resume.", flush=True)
        if a.no_partial_report:
            return 1
        print("Timing the parts of a step for the run so far.", flush=True)

    arr = np.asarray(steps, dtype=np.float64)
    parts = component_times(algo, state)
    generations = int(np.asarray(state.generation)[0])
    evaluations = int(history.final("evaluations")[0])
    exploit = evaluations - int(history.final("explore_evaluations")[0])
    loop_s = float(arr[:, 0].sum())
    split = shares(arr, parts, generations, exploit, loop_s)
    first = segments[0]
    result = {
        "device": device_name(), "jax": jax.__version__, "algo": a.algo, "env": a.env, "budget": a.budget,
        "complete": bool(done()),
        "settings": a.settings, "unroll": algo.config.unroll, "parallel_emitters": algo.exploitation.parallel,
        "calls": len(segments),
        # One uninterrupted run: the first call's setup (compilation included) and every step.
        "wall_s_one_run": first["setup_s"] + loop_s,
        "compile_s": first["compile_s"], "loop_s": loop_s, "segments": segments,
        "peak_device_memory_mib": max((s.get("peak_memory_mib") or 0) for s in segments) or None,
        "evaluations": evaluations, "coverage": float(history.final("coverage")[0]),
        "archive_size": int(history.final("archive_size")[0]),
        "reward_archive_size": int(history.final("reward_archive_size")[0]),
        "max_reward": np.asarray(history.final("max_reward")[0]).tolist(),
        "trainings": int(history.final("ae_trainings")[0]),
        "training_epochs": [int(r[5]) for r in steps if r[4] > 0],
        "components": parts, "time": split,
        "step_fields": STEP_FIELDS, "steps": steps,
    }
    qio.write_json(out, result)
    print(f"{'whole run' if done() else 'run so far'} {result['wall_s_one_run']:.1f} s (compile {first['compile_s']:.1f} s) over {len(segments)} call(s); "
          f"coverage {result['coverage']:.1f} %, peak device memory {result['peak_device_memory_mib']} MiB")
    for k, v in split["seconds"].items():
        print(f"  {k:<22} {v:8.1f} s  {100 * split['share'][k]:5.1f} %")
    print(f"wrote {out}")
    return 0 if done() else 1


if __name__ == "__main__":
    sys.exit(main())
