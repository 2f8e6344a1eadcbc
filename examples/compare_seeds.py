"""Compare two algorithms over several seeds, as the thesis does: every seed of an algorithm in
one compiled call (`qdjax.run.run_search`), then a two-sided Mann-Whitney U test on the final
coverage (scipy), with the median and quartiles of each, and a figure: coverage against
evaluations (median and quartiles over seeds) beside the final coverage per seed.

  python examples/compare_seeds.py ns rns --env point2d --budget 2000 --seeds 5 --plot compare.png
"""
from __future__ import annotations

import argparse

import numpy as np
from scipy import stats

import envs
import qdjax
from qdjax.run import run_search


def coverage_curves(algo_name: str, env, budget: int, seeds: int) -> tuple[np.ndarray, np.ndarray]:
    """(evaluations, coverage), each (seeds, steps + 1)."""
    algo = qdjax.make(algo_name, env, budget)
    _, history, _ = run_search(algo, range(seeds))
    return history.arrays["evaluations"], history.arrays["coverage"]


def plot(curves: dict, path: str, p_value: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, box) = plt.subplots(1, 2, figsize=(9, 3.5), gridspec_kw={"width_ratios": [2, 1]})
    for name, (evals, cov) in curves.items():
        q1, med, q3 = np.percentile(cov, [25, 50, 75], axis=0)
        ax.plot(evals.mean(0), med, label=name)
        ax.fill_between(evals.mean(0), q1, q3, alpha=0.3)
    ax.set(xlabel="evaluations", ylabel="coverage (%)", title="median and quartiles over seeds")
    ax.legend()
    box.boxplot([cov[:, -1] for _, cov in curves.values()])
    box.set_xticks(range(1, len(curves) + 1), list(curves))
    box.set(ylabel="final coverage (%)", title=f"Mann-Whitney p = {p_value:.3g}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--env", default="point2d")
    p.add_argument("--budget", type=int, default=2000)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--plot", default=None, help="write the figure to this PNG")
    args = p.parse_args(argv)
    env = envs.make_env(args.env)
    curves = {name: coverage_curves(name, env, args.budget, args.seeds) for name in (args.a, args.b)}
    cov = {name: c[:, -1] for name, (_, c) in curves.items()}
    for name, c in cov.items():
        q1, med, q3 = np.percentile(c, [25, 50, 75])
        print(f"{name:<10} coverage median {med:5.1f}%  (quartiles {q1:.1f} .. {q3:.1f}) over {len(c)} seeds")
    test = stats.mannwhitneyu(cov[args.a], cov[args.b], alternative="two-sided")
    print(f"Mann-Whitney U = {test.statistic:.1f}, p = {test.pvalue:.4f}")
    if args.plot:
        plot(curves, args.plot, float(test.pvalue))
    return {"coverage": cov, "p": float(test.pvalue)}


if __name__ == "__main__":
    main()
