"""Your own task in 15 lines of jnp: a 2-joint planar arm whose tip should reach an area.

Any object with `genome_size`, descriptor bounds and `evaluate(genomes, key) -> Outcome` is a
task (`qdjax/task.py`); `n_areas` is optional. Run: `python examples/arm2d.py [BUDGET]`.
"""
from __future__ import annotations

import dataclasses
import sys

import jax
import jax.numpy as jnp

import qdjax
from qdjax import Outcome


@dataclasses.dataclass(frozen=True)
class Arm2D:
    genome_size: int = 2                      # the two joint angles (genomes live in [-5, 5])
    descriptor_low: tuple = (-2.0, -2.0)      # bounds of the descriptor: the 50x50 coverage grid
    descriptor_high: tuple = (2.0, 2.0)
    n_areas: int = 1                          # one reward area, around (0, 1.5)

    def evaluate(self, genomes, key):         # (B, 2) -> Outcome, pure jnp: jit-able
        a, b = genomes[:, 0], genomes[:, 0] + genomes[:, 1]
        tip = jnp.stack([jnp.cos(a) + jnp.cos(b), jnp.sin(a) + jnp.sin(b)], -1)
        d = jnp.linalg.norm(tip - jnp.array([0.0, 1.5]), axis=-1)
        reward = jnp.where(d < 0.3, 1.0 - d / 0.3, 0.0)
        return Outcome(descriptor=tip, reward=reward, area=jnp.where(d < 0.3, 0, -1))


def main(budget: int = 5000) -> tuple[float, float]:
    serene = qdjax.make("serene", Arm2D(), budget=budget, scheduler={"chunk_size": 500})
    state = jax.jit(serene.init)(jax.random.key(0))
    step = jax.jit(serene.step)
    for _ in range(serene.n_steps):
        state, metrics = step(state)
    coverage, best = float(metrics.coverage), float(metrics.max_reward[0])
    print(f"coverage {coverage:.1f}%, best reward {best:.3f} after {int(metrics.evaluations)} evaluations")
    return coverage, best


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5000)
