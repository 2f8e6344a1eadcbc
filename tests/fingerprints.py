"""Fingerprints of every registry algorithm: the archives and coverage of a short run on the
toy Point2D task (two seeds under vmap), so that a refactoring can prove it changed no result.

`python tests/fingerprints.py` writes tests/data/fingerprints.npz; tests/test_fingerprints.py
reruns the same runs (`--out PATH NAME ...`, in a child process) and compares. Both compile with
XLA's default flags, which users get, not the test session's (tests/xla_flags.py). Regenerate
only when a change is meant to alter results, and say which algorithms changed and why in the
commit.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
import qdjax  # noqa: E402
from qdjax.run import run_search  # noqa: E402

OUT = ROOT / "tests" / "data" / "fingerprints.npz"
SEEDS = (0, 1)
NS_SMALL = {"generation.population": 20, "variation.sigma": 0.3}  # 20 + 10 generations of 40
SERENE_SMALL = {"generation.population": 20, "scheduler.chunk_size": 120, "exploitation.max_emitters": 16,
                "exploitation.max_candidates": 32, "variation.sigma": 0.3}
LEARNED = {"descriptor.epochs": 2}
TAXONS = {**NS_SMALL, **LEARNED, "descriptor.interval": 3}

#: name -> (budget, settings)
RUNS = {
    "ns": (420, NS_SMALL), "ns_multi": (420, NS_SMALL), "pns": (420, NS_SMALL), "rns": (420, NS_SMALL),
    "rs": (420, {"generation.population": 20}), "moo_nr": (420, NS_SMALL),  # (random search has no sigma)
    "me": (2550, {}), "cma_me": (2000, {"generation.population": 4}),
    "taxons": (420, TAXONS), "taxo_n": (420, TAXONS), "taxo_s": (420, TAXONS), "nt": (420, TAXONS),
    "ns_icra": (420, NS_SMALL), "pns_icra": (420, NS_SMALL), "rns_icra": (420, NS_SMALL), "rs_icra": (420, {}),
    "serene": (2000, SERENE_SMALL),
    "taxons_stax": (1000, {**NS_SMALL, **LEARNED, "scheduler.chunk_size": 120}),
    **{name: (1000, {**SERENE_SMALL, **LEARNED}) for name in
       ("stax", "stax_single", "stax_alt_multi", "stax_alt_single", "stax_nt", "stax_nt_reset", "stax_reset")},
}


def nested(settings: dict) -> dict:
    """{'a.b': v} -> {'a': {'b': v}}: make()'s keyword form."""
    out: dict = {}
    for key, value in settings.items():
        part, field = key.split(".")
        out.setdefault(part, {})[field] = value
    return out


def fingerprint(name: str) -> dict[str, np.ndarray]:
    budget, settings = RUNS[name]
    algo = qdjax.make(name, envs.make_env("point2d"), budget, **nested(settings))
    state, history, _ = run_search(algo, SEEDS)
    out = {f"{name}/{k}": history.final(k) for k in ("evaluations", "coverage", "coverage_all", "max_reward")}
    for archive_name, archive in algo.archives(state).items():
        counts = np.asarray(archive.count)
        out[f"{name}/{archive_name}/count"] = counts
        for field in ("genome", "descriptor", "point", "reward"):
            values = np.asarray(getattr(archive.data, field))
            out[f"{name}/{archive_name}/{field}"] = np.concatenate([values[i, :c] for i, c in enumerate(counts)])
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Record the fingerprints of the named algorithms (all by default).")
    parser.add_argument("names", nargs="*", metavar="NAME", help=f"one of: {', '.join(sorted(RUNS))}")
    parser.add_argument("--out", type=Path, default=OUT, help="the npz to update (default: the recorded one)")
    args = parser.parse_args()
    if unknown := sorted(set(args.names) - set(RUNS)):
        parser.error(f"unknown algorithm(s) {unknown}; known: {sorted(RUNS)}")
    out, names = args.out, args.names or sorted(RUNS)
    data = dict(np.load(out)) if out.exists() else {}
    for name in names:
        data = {k: v for k, v in data.items() if not k.startswith(f"{name}/")}
        data.update(fingerprint(name))
        out.parent.mkdir(exist_ok=True)
        np.savez_compressed(out, **data)  # after each entry: a long regeneration keeps what it did
        print(name, "done", flush=True)
