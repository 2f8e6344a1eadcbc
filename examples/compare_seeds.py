"""Compare two algorithms over several seeds, as the thesis does: every seed of an algorithm in
one compiled call (`qdjax.run.run_search`), then a two-sided Mann-Whitney U test on the final
coverage (scipy), with the median and quartiles of each.

  python examples/compare_seeds.py ns rns --env point2d --budget 2000 --seeds 5
"""
from __future__ import annotations

import argparse

import numpy as np
from scipy import stats

import envs
import qdjax
from qdjax.run import run_search


def final_coverage(algo_name: str, env, budget: int, seeds: int) -> np.ndarray:
    algo = qdjax.make(algo_name, env, budget)
    _, history, _ = run_search(algo, range(seeds))
    return history.final("coverage")


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--env", default="point2d")
    p.add_argument("--budget", type=int, default=2000)
    p.add_argument("--seeds", type=int, default=5)
    args = p.parse_args(argv)
    env = envs.make_env(args.env)
    cov = {name: final_coverage(name, env, args.budget, args.seeds) for name in (args.a, args.b)}
    for name, c in cov.items():
        q1, med, q3 = np.percentile(c, [25, 50, 75])
        print(f"{name:<10} coverage median {med:5.1f}%  (quartiles {q1:.1f} .. {q3:.1f}) over {len(c)} seeds")
    test = stats.mannwhitneyu(cov[args.a], cov[args.b], alternative="two-sided")
    print(f"Mann-Whitney U = {test.statistic:.1f}, p = {test.pvalue:.4f}")
    return {"coverage": cov, "p": float(test.pvalue)}


if __name__ == "__main__":
    main()
