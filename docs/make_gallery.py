"""Render docs/envs.png: every registered environment's 64x64 frame at the start and after a
random policy, as the autoencoders of TAXONS/STAX see them.  The genome is drawn as a search
draws its first population: by the controller's declared gene rules where it has them (the
Ant's periods in U(10, 50) steps, Kuka's via-points in U(-1, 1): an N(0, 1) draw moves
neither), else N(0, 1) clipped to the default bounds.

  python docs/make_gallery.py
"""
from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
from envs.base import evaluate  # noqa: E402
from qdjax.genome import initial_genomes, random_genomes  # noqa: E402


def main(out: str = "docs/envs.png", seed: int = 3) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted(envs.ENVIRONMENTS)
    fig, axes = plt.subplots(2, len(names), figsize=(2.4 * len(names), 5.0), squeeze=False)
    for col, name in enumerate(names):
        env = envs.make_env(name)
        start = env.render(env.render_state(env.reset()))
        key, genes = jax.random.key(seed), getattr(env.controller, "genes", None)
        genome = initial_genomes(key, 1, genes) if genes is not None else random_genomes(key, 1, env.controller.genome_size)
        final = env.render(evaluate(env, genome, with_render=True).render_states[0, -1])
        for row, (img, label) in enumerate([(start, "start"), (final, "random policy, final")]):
            ax = axes[row, col]
            ax.imshow(np.asarray(img), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{name}: {label}" if row == 0 else label, fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
