"""The Signatures chapter at a glance, and what the online signature costs.

  python benchmarks/signatures.py overhead [--batches 200,4096]
  python benchmarks/signatures.py experiment --budget 500000 --seeds 15 [--algos ns,sign]
  python benchmarks/signatures.py plot part1.json part2.json --out merged.json

`overhead` times a CollectBall rollout (2000 steps) with and without the depth-5 signature of
SIGN (62 terms) and TIME-SIGN (363) accumulated inside it, per batch size (median of repeats,
after compilation, the three rollouts' calls alternating). `experiment` runs NS, NS_multi, SIGN, TIME-SIGN, SIGN_K2 and TIME-SIGN_K2 on
CollectBall with all seeds under `vmap` and writes, per algorithm, the final coverage, the
coverage along the trajectory of the novelty archive at the chapter's generations (125, 250,
500, 1000, 2500 and the last) and the balls collected against evaluations; then one figure with
the time-coverage curves side by side. JSON and PNG in benchmarks/results/ (or --out); the JSON
is rewritten after each algorithm, so a run cut short keeps the algorithms it finished. `plot`
merges the algorithms of several such files (runs of the same budget and seeds, e.g. split over
two device calls) into one JSON and figure.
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
from throughput import median_alternating  # noqa: E402  (this script's folder is on sys.path)

import envs  # noqa: E402
import qdjax  # noqa: E402
from envs.base import PathSignature, evaluate  # noqa: E402
from qdjax import analysis  # noqa: E402
from qdjax.progressbar import ProgressBar  # noqa: E402
from qdjax.run import Runner, device_name  # noqa: E402

ALGOS = ("ns", "ns_multi", "sign", "time_sign", "sign_k2", "time_sign_k2")


def overhead(batches, repeats: int) -> dict:
    """Per batch, the median times of the plain rollout and of the two signature rollouts, their
    calls alternating (a shared machine's drift falls on all three)."""
    env = envs.make_env("collectball")
    rows = []
    fns = {"plain": jax.jit(lambda g: evaluate(env, g).descriptor)}
    for name, spec in (("sign", PathSignature(5)), ("time_sign", PathSignature(5, time=True))):
        fns[name] = jax.jit(lambda g, spec=spec: evaluate(env, g, signature=spec).signature)
    for b in batches:
        g = jax.random.normal(jax.random.key(b), (b, env.controller.genome_size))
        _, median = median_alternating(fns, dict.fromkeys(fns, g), repeats)
        base = median["plain"]
        row = {"batch": b, "plain_ms": base * 1e3}
        for name in ("sign", "time_sign"):
            row[f"{name}_ms"] = median[name] * 1e3
            row[f"{name}_overhead"] = median[name] / base - 1
        print(f"batch {b}: plain {row['plain_ms']:.1f} ms, SIGN +{100 * row['sign_overhead']:.1f} %, "
              f"TIME-SIGN +{100 * row['time_sign_overhead']:.1f} %", flush=True)
        rows.append(row)
    return {"rows": rows}


def experiment(budget: int, seeds: int, algos, on_algo=None) -> dict:
    """Each algorithm's results by name; `on_algo(results so far)` after each one."""
    env = envs.make_env("collectball")
    out = {}
    for name in algos:
        t = time.perf_counter()
        algo = qdjax.make(name, env, budget)
        runner = Runner(algo, list(range(seeds)))
        state, history = runner.init()
        bar = ProgressBar(budget, f"{name}, {seeds} seeds")
        state, history = runner.advance(state, history, bar)
        bar.close()
        h = history.arrays
        archive = algo.archives(state)["archive"]
        curves = {}
        for i in range(seeds):
            counts = analysis.archive_counts(h["evaluations"][i], h["archive_size"][i], algo.pop_size,
                                             algo.offspring_size)
            for g, cov in analysis.time_coverage(env, np.asarray(archive.data.genome)[i], counts).items():
                curves.setdefault(g, []).append(cov)
        every = max(1, history.steps // 200)
        out[name] = {
            "wall_s": time.perf_counter() - t, "compile_s": runner.compile_seconds,
            "coverage": h["coverage"][:, -1].round(3).tolist(),
            "time_coverage": {str(g): {"mean": np.mean(c, 0).round(3).tolist(), "std": np.std(c, 0).round(3).tolist()}
                              for g, c in curves.items()},
            "balls": {"evaluations": h["evaluations"].mean(0)[::every].tolist(),
                      "mean": h["max_reward"][:, ::every, 0].mean(0).round(3).tolist(),
                      "std": h["max_reward"][:, ::every, 0].std(0).round(3).tolist()},
        }
        print(f"{name}: {out[name]['wall_s']:.0f} s, coverage {np.mean(out[name]['coverage']):.1f} %, "
              f"balls {out[name]['balls']['mean'][-1]:.2f}", flush=True)
        if on_algo is not None:
            on_algo(out)
    return out


def merge(paths) -> dict:
    """One result from several `experiment` files of the same budget and seeds."""
    parts = [json.loads(Path(p).read_text()) for p in paths]
    first = parts[0]
    for p, part in zip(paths, parts):
        if (part["budget"], part["seeds"]) != (first["budget"], first["seeds"]):
            raise SystemExit(f"{p}: budget {part['budget']} and {part['seeds']} seeds differ from "
                             f"{paths[0]}'s ({first['budget']}, {first['seeds']})")
    merged = dict(first, algos={})
    for part in parts:
        merged["algos"].update(part["algos"])
    merged["device"] = " / ".join(sorted({part["device"] for part in parts}))
    return merged


def plot(result: dict, path: Path) -> None:
    """One panel per generation (the thesis's figure: every algorithm's archive coverage along
    the trajectory, mean +- std over seeds), and the balls collected against evaluations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    algos = list(result["algos"])
    gens = sorted({int(g) for name in algos for g in result["algos"][name]["time_coverage"]})
    fig, axes = plt.subplots(1, len(gens) + 1, figsize=(3.3 * (len(gens) + 1), 3.2), squeeze=False)
    colors = {name: f"C{i}" for i, name in enumerate(algos)}
    for ax, g in zip(axes[0], gens):
        for name in algos:
            c = result["algos"][name]["time_coverage"].get(str(g))
            if c is None:
                continue
            m, s = np.asarray(c["mean"]), np.asarray(c["std"])
            t = np.linspace(0, 1, len(m))
            ax.plot(t, m, label=name, color=colors[name])
            ax.fill_between(t, m - s, m + s, alpha=0.15, color=colors[name])
        ax.set_title(f"generation {g}", fontsize=9)
        ax.set_xlabel("fraction of the trajectory")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("novelty archive coverage (%)")
    axes[0, 0].legend(fontsize=6)
    ax = axes[0, -1]
    for name in algos:
        b = result["algos"][name]["balls"]
        m, s = np.asarray(b["mean"]), np.asarray(b["std"])
        ax.plot(b["evaluations"], m, label=name, color=colors[name])
        ax.fill_between(b["evaluations"], m - s, m + s, alpha=0.12, color=colors[name])
    ax.set_title("max balls collected", fontsize=9)
    ax.set_xlabel("evaluations")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    fig.suptitle(f"CollectBall, {result['seeds']} seeds, budget {result['budget']} ({result['device']})", fontsize=9)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=("overhead", "experiment", "plot"))
    p.add_argument("files", nargs="*", help="plot: the experiment JSON files to merge")
    p.add_argument("--batches", default="200,4096")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--budget", type=int, default=500_000)
    p.add_argument("--seeds", type=int, default=15)
    p.add_argument("--algos", default=",".join(ALGOS))
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    platform = jax.devices()[0].platform
    out = Path(a.out) if a.out else Path(__file__).parent / "results" / f"signatures_{a.mode}_{platform}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"device": device_name(), "jax": jax.__version__}
    if a.mode == "overhead":
        result.update(overhead([int(b) for b in a.batches.split(",")], a.repeats))
    elif a.mode == "plot":
        if not a.files:
            p.error("plot needs the experiment JSON files to merge")
        result = merge(a.files)
        plot(result, out.with_suffix(".png"))
    else:
        result.update(budget=a.budget, seeds=a.seeds, algos={})

        def save(algos):
            result["algos"] = algos
            out.write_text(json.dumps(result, indent=1))
            plot(result, out.with_suffix(".png"))

        experiment(a.budget, a.seeds, a.algos.split(","), on_algo=save)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
