"""Our HardMaze rollouts beside a peer's maze, Kheperax, in the same process and the same call.

Kheperax (github.com/adaptive-intelligent-robotics/Kheperax) is the JAX maze of the QDax
ecosystem: a Khepera robot with lasers and bumpers among segment walls. Its default task
(`KheperaxConfig.get_default()`: the "standard" map, an MLP with one hidden layer of 8) is
timed here with 2,000-step episodes (its config's `episode_length`, 1,000 by default, set to our
HardMaze's horizon so that both sides do the same number of env steps). For each batch, the
median of --repeats calls (after compiling) of

- `kheperax`: its jitted scoring function on a batch of random policy parameters;
- `qdjax_jnp`: our HardMaze rollout (`envs.base.evaluate`, the env's accelerator unroll on an
  accelerator, 1 on the CPU), final position only;
- `qdjax_fused`: the fused Pallas rollout (`envs.kernels`), with --fused (a GPU, or interpret
  mode elsewhere, which is only a check).

The sides alternate call by call, so that a clock or thermal drift falls on both. The two envs
are not the same task (Kheperax: 3 lasers and 2 bumpers, segment walls in a unit square; HardMaze: the
thesis's Fastsim robot, 3 lasers and 2 bumpers, 600 units, a bitmap of walls): the figure
compares what each library pays for a batch of 2,000-step maze episodes, not equal physics.
JSON goes to --out, rewritten after every batch.

  python benchmarks/peers.py --out $OUT/peers.json                          # on a GPU
  python benchmarks/peers.py --batches 8,16 --episode-length 50 --out /tmp/peers.json  # CPU check

Kheperax is an optional install (`pip install kheperax`; it imports qdax, which it brings)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from throughput import median_alternating  # noqa: E402  (this script's folder is on sys.path)

import envs  # noqa: E402
from envs import kernels  # noqa: E402
from envs.base import accelerator_unroll, evaluate  # noqa: E402
from qdjax.genome import random_genomes  # noqa: E402
from qdjax.run import device_name  # noqa: E402


def kheperax_scoring(episode_length: int, batch: int, seed: int = 0):
    """(jitted call: params -> descriptors, the batch's params, the genome size) of Kheperax's default task."""
    try:
        from kheperax.tasks.config import KheperaxConfig
        from kheperax.tasks.main import KheperaxTask
    except ImportError as e:
        raise SystemExit(f"benchmarks/peers.py needs Kheperax: pip install kheperax ({e})") from None
    # Kheperax 0.2.0 (the latest release) calls jax.tree_leaves and jax.tree_map, which JAX has
    # since removed; alias them to their successors (same behaviour) so that it runs on our JAX.
    for old, new in (("tree_leaves", jax.tree.leaves), ("tree_map", jax.tree.map)):
        if not hasattr(jax, old):
            setattr(jax, old, new)
    config = KheperaxConfig.get_default()
    config.episode_length = episode_length
    key = jax.random.key(seed)
    env, policy, scoring_fn = KheperaxTask.create_default_task(config, random_key=key)
    keys = jax.random.split(jax.random.fold_in(key, batch), batch)
    obs = jax.numpy.zeros((env.observation_size,))
    params = jax.vmap(policy.init, in_axes=(0, None))(keys, obs)
    size = sum(int(np.prod(p.shape[1:])) for p in jax.tree.leaves(params))
    # scoring_fn(params, key) -> (fitness, descriptors, extra, ...): keep the descriptors only, as
    # our side keeps the final positions, so that neither returns its transitions to the host.
    fn = jax.jit(lambda p, k: scoring_fn(p, k)[1])
    return (lambda p: fn(p, key)), params, size


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="200,3000,32768,65536")
    p.add_argument("--episode-length", type=int, default=2000, help="both sides' horizon")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--fused", action="store_true", help="also time the fused Pallas HardMaze rollout")
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/peers_<platform>.json)")
    a = p.parse_args(argv)
    batches = [int(b) for b in a.batches.split(",")]
    if any(b < 1 for b in batches) or a.episode_length < 1 or a.repeats < 1:
        p.error(f"--batches, --episode-length and --repeats must be positive; got {a.batches!r}, "
                f"{a.episode_length}, {a.repeats}")
    out = Path(a.out or Path(__file__).parent / "results" / f"peers_{jax.default_backend()}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"platform": jax.default_backend(), "device": device_name(), "jax": jax.__version__, "args": vars(a),
           "rows": []}
    env = envs.make_env("hardmaze", episode_length=a.episode_length)
    on_accelerator = jax.default_backend() != "cpu"
    unroll = accelerator_unroll(env) if on_accelerator else 1
    final = (env.episode_length - 1,)
    ours = jax.jit(lambda g: evaluate(env, g, indices=final, unroll=unroll, fused=False).descriptor)
    fused = jax.jit(lambda g: kernels.fused_rollout(env, g, final, interpret=not on_accelerator).descriptor)
    for b in batches:
        peer, params, peer_size = kheperax_scoring(a.episode_length, b)
        fns = {"kheperax": peer, "qdjax_jnp": ours} | ({"qdjax_fused": fused} if a.fused else {})
        genomes = random_genomes(jax.random.key(b), b, env.controller.genome_size)
        args = {"kheperax": params, "qdjax_jnp": genomes, "qdjax_fused": genomes}
        first, median = median_alternating(fns, args, a.repeats)
        row = {"batch": b, "episode_length": a.episode_length, "kheperax_genome_size": peer_size,
               "qdjax_genome_size": env.controller.genome_size, "qdjax_unroll": unroll}
        for n in fns:
            row |= {f"{n}_ms": median[n] * 1e3, f"{n}_compile_s": first[n] - median[n],
                    f"{n}_steps_per_s": b * a.episode_length / median[n]}
        for n in fns.keys() - {"kheperax"}:
            row[f"ratio_{n}"] = median["kheperax"] / median[n]  # > 1: ours is faster
        print(json.dumps(row), flush=True)
        doc["rows"].append(row)
        out.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
