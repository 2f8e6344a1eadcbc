"""What SERENE's (or STAX's) fixed capacities hold in a thesis-sized run (AUDIT #2, #3).

  python benchmarks/capacities.py --envs redundant_arm,hardmaze --budget 500000 --seeds 1

The authors' emitter set, candidate buffer and reward archive are unbounded lists; ours are
padded arrays (`exploitation.max_emitters`, `max_candidates`, `reward_archive_capacity`) with a
counted overflow policy. For each env this runs the algorithm with its default settings (and any
--set) to --budget evaluations and records what was dropped (`candidates_dropped`,
`reward_archive_dropped`, `emitters_evicted`: a default is large enough when these stay 0) and
the peaks over the run of the sizes read at the end of each step (`candidates`, `emitters`,
`reward_archive_size`; the candidate buffer is fullest just after an exploration chunk, between
two reads, so its drop counter is the test, not its peak). The JSON (--out, default
benchmarks/results/capacities_<platform>.json) is rewritten after each env and names the device.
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
from qdjax.run import Runner, device_name  # noqa: E402

PEAKS = ("candidates", "emitters", "reward_archive_size")
DROPS = ("candidates_dropped", "reward_archive_dropped", "emitters_evicted")


def measure(algo_name: str, env_name: str, budget: int, seeds: int, settings: dict) -> dict:
    env = envs.make_env(env_name)
    algo = qdjax.algorithms.build(algo_name, env, budget, settings, from_text=True)
    t = time.perf_counter()
    runner = Runner(algo, list(range(seeds)))
    state, history = runner.init()
    bar = ProgressBar(budget, f"{algo_name} on {env_name}")
    state, history = runner.advance(state, history, bar)
    bar.close()
    h = history.arrays
    row = {"env": env_name, "wall_s": round(time.perf_counter() - t, 1), "compile_s": round(runner.compile_seconds, 1),
           "evaluations": h["evaluations"][:, -1].tolist()}
    ex = algo.config.exploitation
    row["capacities"] = {"max_candidates": ex.max_candidates, "max_emitters": ex.max_emitters,
                         # (the state is batched over seeds: the capacity is the second axis)
                         "reward_archive_capacity": jax.tree.leaves(state.exploitation.reward_archive.data)[0].shape[1]}
    for name in PEAKS:
        row[f"peak_{name}"] = np.asarray(h[name]).max(axis=1).tolist()
    for name in DROPS:
        row[name] = np.asarray(h[name])[:, -1].tolist()
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", default="serene")
    p.add_argument("--envs", default="redundant_arm,hardmaze,curling,billiard,collectball")
    p.add_argument("--budget", type=int, default=500_000)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    settings = config_lib.parse_items(a.settings)
    platform = jax.devices()[0].platform
    out = Path(a.out) if a.out else Path(__file__).parent / "results" / f"capacities_{platform}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"device": device_name(), "jax": jax.__version__, "algo": a.algo, "budget": a.budget,
              "seeds": a.seeds, "settings": settings, "envs": []}
    for name in a.envs.split(","):
        row = measure(a.algo, name, a.budget, a.seeds, settings)
        result["envs"].append(row)
        out.write_text(json.dumps(result, indent=1))
        print(f"{name}: peaks " + ", ".join(f"{k} {max(row['peak_' + k])}" for k in PEAKS)
              + "; dropped " + ", ".join(f"{k} {max(row[k])}" for k in DROPS), flush=True)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
