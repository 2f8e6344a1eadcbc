"""Weak scaling of seeds across devices: 15 x G seeds on G devices, and sharding against vmap.

  python benchmarks/scaling.py                      # G = 1 and all local devices
  python benchmarks/scaling.py --devices 1,2,4 --compare-vmap

Runs SERENE (--algo) on HardMaze (--env) to --budget evaluations per seed with
--seeds-per-device x G seeds on G devices, once for every G of --devices (default 1 and all local
devices), and records wall time, compile time, seeds per second (of the run, compilation
excluded, and of the whole wall time) and the weak-scaling efficiency against G = 1 (run time at
G = 1 over run time at G: 1.0 when G devices finish G times the seeds in the same time).
`--compare-vmap` adds, on one device, the same seeds under plain vmap (the path every
single-device run takes) and under the sharded path on a 1-device mesh, with whether their
results are bitwise equal: sharding itself should cost nothing. The JSON
(benchmarks/results/scaling_<platform>.json, or --out) is rewritten after every run and names
the devices.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

import envs  # noqa: E402
import qdjax  # noqa: E402
from qdjax import config as config_lib  # noqa: E402
from qdjax.progressbar import ProgressBar  # noqa: E402
from qdjax.run import Runner, device_name, use_compile_cache  # noqa: E402


def one_run(algo, n_seeds: int, devices: int, sharded: bool | None, progress: bool, label: str):
    """(row, final state of the real seeds)."""
    t0 = time.perf_counter()
    runner = Runner(algo, list(range(n_seeds)), devices=devices, sharded=sharded)
    runner.compile()
    t1 = time.perf_counter()
    state, history = runner.init()
    bar = ProgressBar(algo.budget, label, enabled=progress)
    state, history = runner.advance(state, history, bar)
    bar.close()
    jax.block_until_ready(state)
    t2 = time.perf_counter()
    run_s, wall_s = t2 - t1, t2 - t0
    cov = history.final("coverage")
    row = {
        "path": "sharded" if runner.sharded else "vmap", "n_devices": len(runner.devices),
        "devices": [str(d) for d in runner.devices], "seeds": n_seeds, "slots": runner.slots,
        "wall_s": round(wall_s, 3), "compile_s": round(runner.compile_seconds, 3), "run_s": round(run_s, 3),
        "seeds_per_s": round(n_seeds / run_s, 5), "seeds_per_wall_s": round(n_seeds / wall_s, 5),
        "evals_per_s": round(float(history.final("evaluations").sum()) / run_s, 1), "steps": history.steps,
        "coverage_mean": round(float(cov.mean()), 3),
    }
    return row, runner.gather(state)


def same_results(a, b) -> bool:
    key = lambda x: jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    return all(np.array_equal(np.asarray(key(x)), np.asarray(key(y))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", default="serene")
    p.add_argument("--env", default="hardmaze")
    p.add_argument("--budget", type=int, default=500_000)
    p.add_argument("--seeds-per-device", type=int, default=15)
    p.add_argument("--devices", default=None, help="comma-separated device counts (default: 1 and all local devices)")
    p.add_argument("--compare-vmap", action="store_true", help="also plain vmap vs a 1-device mesh, on one device")
    p.add_argument("--no-scaling", action="store_true", help="only the --compare-vmap rows")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--compile-cache", default=None)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--out", default=None)
    p.add_argument("--label", default=None, help="a note stored in the JSON (e.g. 'CPU smoke run')")
    a = p.parse_args(argv)
    if a.compile_cache:
        use_compile_cache(a.compile_cache)
    local = jax.local_devices()
    counts = [int(x) for x in a.devices.split(",")] if a.devices else sorted({1, len(local)})
    for g in counts:
        if not 1 <= g <= len(local):
            p.error(f"--devices: {g} is not in 1 .. {len(local)} (the local {local[0].platform} devices)")
    pairs = config_lib.parse_items(a.settings)
    env = envs.make_env(a.env, **config_lib.typed_fields(envs.ENVIRONMENTS[a.env],
                                                         {k[4:]: v for k, v in pairs.items() if k.startswith("env.")}))
    settings = {k: v for k, v in pairs.items() if not k.startswith("env.")}
    algo = qdjax.algorithms.build(a.algo, env, a.budget, settings, from_text=True)
    out = Path(a.out) if a.out else Path(__file__).parent / "results" / f"scaling_{local[0].platform}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"device": device_name(), "local_devices": [str(d) for d in local], "jax": jax.__version__,
              "algo": a.algo, "env": a.env, "budget": a.budget, "settings": pairs, "seeds_per_device": a.seeds_per_device,
              **({"label": a.label} if a.label else {}), "scaling": [], "compare_vmap": []}
    write = lambda: out.write_text(json.dumps(result, indent=1))
    for g in [] if a.no_scaling else counts:
        row, _ = one_run(algo, a.seeds_per_device * g, g, None, not a.no_progress, f"G={g}")
        base = next((r for r in result["scaling"] if r["n_devices"] == 1), None)
        if base is not None:
            row["efficiency"] = round(base["run_s"] / row["run_s"], 4)
        result["scaling"].append(row)
        write()
        print(f"G={g}: {row['seeds']} seeds in {row['run_s']:.1f} s + compile {row['compile_s']:.1f} s: "
              f"{row['seeds_per_s']:.3f} seeds/s, efficiency {row.get('efficiency', 1.0):.3f}", flush=True)
    if a.compare_vmap:
        states = {}
        for path, sharded in (("vmap", False), ("sharded", True)):
            row, states[path] = one_run(algo, a.seeds_per_device, 1, sharded, not a.no_progress, f"1 device, {path}")
            result["compare_vmap"].append(row)
            write()
            print(f"1 device, {path}: {row['run_s']:.1f} s + compile {row['compile_s']:.1f} s", flush=True)
        result["compare_vmap_identical"] = same_results(states["vmap"], states["sharded"])
        vmap, sharded = result["compare_vmap"]
        result["compare_vmap_ratio"] = round(sharded["run_s"] / vmap["run_s"], 4)
        write()
        print(f"sharded / vmap run time {result['compare_vmap_ratio']:.3f}, identical results: "
              f"{result['compare_vmap_identical']}", flush=True)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
