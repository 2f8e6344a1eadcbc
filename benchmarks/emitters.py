"""SERENE's emitter schedule on one device: E = 1 (the thesis) against E emitters in lockstep.

  python benchmarks/emitters.py --env hardmaze --budget 500000 --seeds 15 --parallel 1,16

Runs SERENE (or any algorithm with elitist emitters: --algo) for every value of `--parallel`
with all seeds under `vmap`, and writes for each: wall time, compile time, per-seed coverage
and best rewards, the curves over evaluations (coverage, running and archived best reward per
area, mean and std over seeds), and the peak sizes of the fixed-capacity buffers with what they
dropped (so capacities can be sized from measurements). `--set` takes any setting, e.g.
`--set exploitation.reward_archive_capacity=30000`. The JSON is rewritten after every run, and a
plot of the curves of all runs is written beside it.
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

PEAKS = ("emitters", "candidates", "reward_archive_size", "archive_size")


def curves(h: dict, every: int = 1) -> dict:
    """Mean and std over seeds of the curves, on the seeds' mean evaluation count."""
    out = {"evaluations": h["evaluations"].mean(0)[::every].round(1).tolist()}
    for name in ("coverage", "max_reward", "max_reward_archived"):
        a = h[name][:, ::every]
        out[name] = {"mean": a.mean(0).round(5).tolist(), "std": a.std(0).round(5).tolist()}
    return out


def one_run(algo_name: str, env, budget: int, seeds: int, settings: dict, progress: bool) -> dict:
    t0 = time.perf_counter()
    algo = qdjax.algorithms.build(algo_name, env, budget, settings, from_text=True)
    runner = Runner(algo, list(range(seeds)))
    state, history = runner.init()
    bar = ProgressBar(budget, f"{algo_name} E={algo.exploitation.parallel}", enabled=progress)
    state, history = runner.advance(state, history, bar)
    bar.close()
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    h = history.arrays
    return {
        "algo": algo_name, "parallel": algo.exploitation.parallel, "settings": settings, "seeds": seeds,
        "budget": budget, "wall_s": wall, "compile_s": runner.compile_seconds, "steps": history.steps,
        "evals_per_s": budget * seeds / wall,
        "coverage": h["coverage"][:, -1].round(3).tolist(),
        "max_reward": h["max_reward"][:, -1].round(5).tolist(),
        "max_reward_archived": h["max_reward_archived"][:, -1].round(5).tolist(),
        "exploit_share": (1 - h["explore_evaluations"][:, -1] / h["evaluations"][:, -1]).round(4).tolist(),
        "peaks": {k: int(h[k].max()) for k in PEAKS if k in h},
        "capacities": {"max_emitters": algo.exploitation.max_emitters, "max_candidates": algo.exploitation.max_candidates,
                       "reward_archive_capacity": algo.exploitation.reward_archive_capacity,
                       "archive": algo.archive_capacity},
        "dropped": {f.name: np.asarray(h[f.name][:, -1]).tolist() for f in algo.fields if f.drop},
        "curves": curves(h, every=max(1, history.steps // 200)),
    }


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = result["runs"]
    n_areas = len(runs[0]["curves"]["max_reward"]["mean"][0])
    fig, axes = plt.subplots(1, 1 + n_areas, figsize=(4.2 * (1 + n_areas), 3.4), squeeze=False)
    for run in runs:
        c, label = run["curves"], f"E = {run['parallel']} ({run['wall_s']:.0f} s)"
        ev = np.asarray(c["evaluations"])
        for ax, name, idx in [(axes[0, 0], "coverage", None)] + [(axes[0, 1 + a], "max_reward_archived", a)
                                                                  for a in range(n_areas)]:
            m, s = np.asarray(c[name]["mean"]), np.asarray(c[name]["std"])
            if idx is not None:
                m, s = m[:, idx], s[:, idx]
            line, = ax.plot(ev, m, label=label)
            ax.fill_between(ev, m - s, m + s, alpha=0.15, color=line.get_color())
    axes[0, 0].set_ylabel("coverage (%)")
    for a in range(n_areas):
        axes[0, 1 + a].set_ylabel(f"best archived reward, area {a}")
        axes[0, 1 + a].set_ylim(-0.02, 1.02)
    for ax in axes[0]:
        ax.set_xlabel("evaluations")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{runs[0]['algo']} on {result['env']}, {runs[0]['seeds']} seeds (mean ± std), {result['device']}",
                 fontsize=9)
    fig.savefig(path, dpi=110, bbox_inches="tight")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", default="serene")
    p.add_argument("--env", default="hardmaze")
    p.add_argument("--budget", type=int, default=500_000)
    p.add_argument("--seeds", type=int, default=15)
    p.add_argument("--parallel", default="1,16", help="comma-separated numbers of emitters in lockstep")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--compile-cache", default=None)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    if a.compile_cache:
        use_compile_cache(a.compile_cache)
    pairs = config_lib.parse_items(a.settings)
    env = envs.make_env(a.env, **config_lib.typed_fields(envs.ENVIRONMENTS[a.env],
                                                         {k[4:]: v for k, v in pairs.items() if k.startswith("env.")}))
    settings = {k: v for k, v in pairs.items() if not k.startswith("env.")}
    out = Path(a.out) if a.out else Path(__file__).parent / "results" / f"emitters_{a.env}_{jax.devices()[0].platform}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"device": device_name(), "jax": jax.__version__, "env": a.env, "runs": []}
    for e in (int(x) for x in a.parallel.split(",")):
        run = one_run(a.algo, env, a.budget, a.seeds, {**settings, "exploitation.parallel": str(e)}, not a.no_progress)
        result["runs"].append(run)
        print(f"E={e}: {run['wall_s']:.1f} s (compile {run['compile_s']:.1f} s), coverage "
              f"{np.mean(run['coverage']):.1f} ± {np.std(run['coverage']):.1f} %, archived best "
              f"{np.round(np.mean(run['max_reward_archived'], 0), 3).tolist()}, peaks {run['peaks']}, "
              f"dropped {run['dropped']}", flush=True)
        out.write_text(json.dumps(result, indent=1))
        plot(result, out.with_suffix(".png"))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
