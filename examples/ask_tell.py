"""A simulator outside JAX drives the search through ask/tell: here numpy computes the Arm2D task
of `arm2d.py`, and the run gives exactly what `step` gives. Run: `python examples/ask_tell.py`.
"""
from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from arm2d import Arm2D  # noqa: E402

import qdjax  # noqa: E402
from qdjax import Outcome  # noqa: E402


def simulate(genomes: np.ndarray) -> Outcome:
    """The Arm2D task in numpy: any simulator would do (one row per genome, finite values)."""
    a, b = genomes[:, 0], genomes[:, 0] + genomes[:, 1]
    tip = np.stack([np.cos(a) + np.cos(b), np.sin(a) + np.sin(b)], -1)
    d = np.linalg.norm(tip - [0.0, 1.5], axis=-1)
    return Outcome(descriptor=tip, reward=np.where(d < 0.3, 1 - d / 0.3, 0.0), area=np.where(d < 0.3, 0, -1))


def main(budget: int = 5000) -> tuple[float, float, int]:
    serene = qdjax.make("serene", Arm2D(), budget=budget, scheduler={"chunk_size": 500})
    state = serene.start(jax.random.key(0))  # nothing evaluated yet
    batches = 0
    while not serene.done(state):
        genomes, state = serene.ask(state)
        state, metrics = serene.tell(state, simulate(np.asarray(genomes)))
        batches += 1
    coverage, best = float(metrics.coverage), float(metrics.max_reward[0])
    print(f"{batches} batches asked: coverage {coverage:.1f}%, best reward {best:.3f}")
    return coverage, best, batches


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5000)
