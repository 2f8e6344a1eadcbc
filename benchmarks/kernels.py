"""The fused rollouts (envs/kernels*.py: HardMaze, CollectBall, Curling, Billiard) against the jnp rollout, on the current backend.

Default mode, `time`: for each env of --envs (default curling,hardmaze,collectball,billiard) and each
batch, the median of --repeats calls (after compiling) of the jnp rollout (unroll = the env's
accelerator_unroll on an accelerator, 1 on the CPU) and of the fused Pallas kernel; their
agreement: the energy distance of the final positions of 1,000 genomes (fused against jnp) beside
the noise floor of two independent sets of genomes, and bitwise equality in interpret mode; the fraction of final positions within 1 world unit (the table's: 0.01 of its 3
units) over the whole episode (chaos makes long trajectories drift apart under different float
rounding), and the largest position difference (final and sampled, world units) and the
fraction of equal rewards and areas over a short episode (rewards: CollectBall's balls
collected); then a sweep of the kernel's block and num_warps at the first batch. A kernel that fails to lower or
run is recorded (its error message) and the script goes on. Mode `count`: kernels per time step
of the jnp rollout of several envs, counted in the compiled HLO (the ops of the innermost while
body: fusions, custom calls and the rest, divided by the unroll). Mode `resources`, on any
machine: each fused kernel lowered for CUDA, its Triton module compiled for an sm_90 GPU by the
`triton` package (an optional install, `pip install triton`; its bundled ptxas needs no GPU),
and the kernel's registers per thread, stack bytes per thread (register spills) and shared
memory read from the cubin; XLA compiles the same module with its own copy of Triton on a
GPU, so the figures are a close estimate, not XLA's. JSON goes to --out, rewritten after every
row, so that a run cut off by a time limit keeps what it measured.

  python benchmarks/kernels.py --out $OUT/kernels.json              # on a GPU
  python benchmarks/kernels.py count --out $OUT/kernel_counts.json  # on a GPU
  python benchmarks/kernels.py --interpret --batches 8,20 --episode-length 100 --out /tmp/k.json  # CPU check
  python benchmarks/kernels.py --envs collectball --batches 200 --out $OUT/k.json  # one env
  python benchmarks/kernels.py resources --batches 200,32768 --episode-length 20  # any machine
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from throughput import timed_output as timed  # noqa: E402  (this script's folder is on sys.path)

import envs  # noqa: E402
from envs import kernels  # noqa: E402
from envs.base import accelerator_unroll, evaluate  # noqa: E402
from qdjax.genome import random_genomes  # noqa: E402
from qdjax.run import device_name  # noqa: E402
from qdjax.stats import energy_distance  # noqa: E402

#: Per env, world units per descriptor unit (HardMaze's and CollectBall's descriptors are
#: positions / 600; Curling's is the ball's position) and the final distance that counts as agreeing.
UNITS = {"hardmaze": 600.0, "collectball": 600.0}
AGREE = {"curling": 0.01, "billiard": 0.01}


def error_text(e: BaseException, limit: int = 4000) -> str:
    """The exception's type and message, the end of it if long (Triton errors are long)."""
    text = f"{type(e).__name__}: {e}"
    return text if len(text) <= limit else text[:1000] + "\n...\n" + text[-(limit - 1000):]


class Writer:
    """Rows and errors written to `path` after each change."""

    def __init__(self, path: Path, header: dict):
        self.path, self.doc = path, {**header, "rows": [], "errors": []}
        path.parent.mkdir(parents=True, exist_ok=True)
        self.save()

    def save(self):
        self.path.write_text(json.dumps(self.doc, indent=1) + "\n")

    def row(self, row: dict):
        print(json.dumps(row), flush=True)
        self.doc["rows"].append(row)
        self.save()

    def error(self, where: str, e: BaseException):
        print(f"ERROR in {where}: {error_text(e, 1500)}", flush=True)
        traceback.print_exc(limit=3)
        self.doc["errors"].append({"where": where, "error": error_text(e)})
        self.save()


def header(mode: str, a) -> dict:
    return {"mode": mode, "platform": jax.default_backend(), "device": device_name(), "jax": jax.__version__,
            "args": vars(a)}


def fused_fn(env, indices, interpret: bool, **kw):
    return jax.jit(lambda g: kernels.fused_rollout(env, g, indices, interpret=interpret, **kw))


def distribution_row(a, env, name: str, jnp_fn, final, world: float) -> dict:
    """The kernel's contract off the interpreter: its final positions of --dist-genomes genomes
    against the jnp rollout's, as an energy distance (world units), beside the noise floor (the
    same distance between the jnp rollout's outcomes of two independent sets of genomes). In
    interpret mode (the CPU) the contract is bitwise: `bitwise` says whether every final position
    is equal."""
    n = a.dist_genomes
    row = {"env": name, "distribution": True, "genomes": n, "episode_length": env.episode_length}
    g1 = random_genomes(jax.random.key(1), n, env.controller.genome_size)
    g2 = random_genomes(jax.random.key(2), n, env.controller.genome_size)
    try:
        ref1 = np.asarray(jnp_fn(g1).descriptor) * world
        ref2 = np.asarray(jnp_fn(g2).descriptor) * world
        got = np.asarray(fused_fn(env, final, a.interpret)(g1).descriptor) * world
        row.update(energy_distance=energy_distance(got, ref1), noise_floor=energy_distance(ref2, ref1),
                   bitwise=bool(np.array_equal(got.view(np.uint32) if got.dtype == np.float32 else got,
                                               ref1.view(np.uint32) if ref1.dtype == np.float32 else ref1)))
        row["within_floor"] = bool(row["energy_distance"] <= row["noise_floor"])
    except Exception as e:  # noqa: BLE001 - recorded, as a failed lowering is
        row["fused_error"] = error_text(e, 600)
        print(f"distribution {name}: {row['fused_error']}", file=sys.stderr)
    return row


def time_mode(a):
    out = Path(a.out or Path(__file__).parent / "results" / f"kernels_{jax.default_backend()}.json")
    w = Writer(out, header("time", a))
    for name in (a.envs or "curling,hardmaze,collectball,billiard").split(","):
        try:
            time_env(a, w, name)
        except Exception as e:  # noqa: BLE001 - one env's failure (e.g. unsupported) does not stop the others
            w.error(f"env {name}", e)


def time_env(a, w: Writer, name: str):
    """The rows of one env: each batch, then the sweep (see the module's docstring)."""
    env = envs.make_env(name, **({"episode_length": a.episode_length} if a.episode_length else {}))
    short = envs.make_env(name, episode_length=a.short_length)
    if not kernels.supported(env):
        raise ValueError(f"{name}: no fused kernel for {env!r}")
    world = UNITS.get(name, 1.0)
    on_accelerator = jax.default_backend() != "cpu"
    unroll = accelerator_unroll(env) if on_accelerator else 1
    final = (env.episode_length - 1,)
    jnp_fn = jax.jit(lambda g: evaluate(env, g, indices=final, unroll=unroll, fused=False))
    short_indices = tuple(range(9, a.short_length, 10)) or (a.short_length - 1,)
    batches = [int(b) for b in a.batches.split(",")]
    for b in batches:
        genomes = random_genomes(jax.random.PRNGKey(b), b, env.controller.genome_size)
        ref, first, dt = timed(jnp_fn, genomes, repeats=a.repeats)
        row = {"env": name, "batch": b, "episode_length": env.episode_length, "jnp_ms": dt * 1e3,
               "jnp_compile_s": first - dt, "jnp_unroll": unroll, "jnp_us_per_step": dt * 1e6 / env.episode_length,
               "block": kernels.default_block(b)}
        try:
            got, first, dt = timed(fused_fn(env, final, a.interpret), genomes, repeats=a.repeats)
            d = np.linalg.norm((np.asarray(got.descriptor) - np.asarray(ref.descriptor)) * world, axis=-1)
            row.update(fused_ms=dt * 1e3, fused_compile_s=first - dt, fused_us_per_step=dt * 1e6 / env.episode_length,
                       speedup=row["jnp_ms"] / (dt * 1e3), final_within=float((d <= AGREE.get(name, 1.0)).mean()),
                       final_median_diff=float(np.median(d)), reward_mean_jnp=float(np.mean(ref.reward)),
                       reward_mean_fused=float(np.mean(got.reward)),
                       reward_equal=float((np.asarray(got.reward) == np.asarray(ref.reward)).mean()))
            # A short episode, where float rounding has not yet been amplified by chaos.
            s_ref = jax.jit(lambda g: evaluate(short, g, indices=short_indices, fused=False))(genomes)
            s_got = fused_fn(short, short_indices, a.interpret)(genomes)
            row.update(short_length=a.short_length,
                       short_max_abs_diff=float(np.abs(np.asarray(s_got.points) - np.asarray(s_ref.points)).max() * world),
                       short_final_max_abs_diff=float(
                           np.abs(np.asarray(s_got.descriptor) - np.asarray(s_ref.descriptor)).max() * world),
                       short_reward_equal=float((np.asarray(s_got.reward) == np.asarray(s_ref.reward)).mean()),
                       short_area_equal=float((np.asarray(s_got.area) == np.asarray(s_ref.area)).mean()))
        except Exception as e:  # noqa: BLE001 - a failed lowering is a result: record it and go on
            row["fused_error"] = error_text(e, 600)
            w.error(f"fused {name} batch {b}", e)
        w.row(row)
    w.row(distribution_row(a, env, name, jnp_fn, final, world))
    if a.interpret or not a.sweep:
        return
    # block and num_warps at the first batch (compiles are the cost: stop at --budget-s per env)
    b = batches[0]
    genomes = random_genomes(jax.random.PRNGKey(b), b, env.controller.genome_size)
    start = time.perf_counter()
    configs = [(blk, None) for blk in (16, 32, 64, 128)] + [(kernels.default_block(b), nw) for nw in (1, 2, 8)]
    for blk, nw in configs:
        if time.perf_counter() - start > a.budget_s:
            w.doc.setdefault("sweep_stopped", {})[name] = f"after {a.budget_s} s"
            w.save()
            break
        row = {"env": name, "sweep": True, "batch": b, "block": blk, "num_warps": nw}
        try:
            _, first, dt = timed(fused_fn(env, final, False, block=blk, num_warps=nw), genomes, repeats=a.repeats)
            row.update(fused_ms=dt * 1e3, fused_compile_s=first - dt)
        except Exception as e:  # noqa: BLE001
            row["fused_error"] = error_text(e, 600)
            w.error(f"sweep {name} block={blk} num_warps={nw}", e)
        w.row(row)


# --------------------------------------------------------------------------------------------
# count: kernels per time step of the jnp rollout, from the compiled HLO text

_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_WHILE = re.compile(r"\bwhile\(.*?condition=%?([\w.\-]+), body=%?([\w.\-]+)")
_TRIPS = re.compile(r'known_trip_count"\s*:\s*\{\s*"n"\s*:\s*"(\d+)"')
_OP = re.compile(r"=\s*(?:\([^=]*\)|[\w\[\]{},:.\-]+(?:\{[^}]*\})?)\s+([\w\-]+)\(")
#: HLO instructions that launch nothing: bookkeeping of the loop's tuple and buffers.
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id", "replica-id"}


def computations(hlo: str) -> tuple[dict[str, list[str]], str | None]:
    """HLO module text -> ({computation name: its instruction lines}, the entry's name)."""
    comps, name, entry = {}, None, None
    for line in hlo.splitlines():
        m = _COMPUTATION.match(line)
        if m and not line.startswith(" "):
            name = m.group(1)
            comps[name] = []
            entry = name if line.startswith("ENTRY") else entry
        elif line.strip() == "}":
            name = None
        elif name is not None and "=" in line:
            comps[name].append(line.strip())
    return comps, entry


def _whiles(lines: list[str]) -> list[tuple[str, str, int | None]]:
    """(condition, body, known trip count or None) of each while instruction among `lines`."""
    found = []
    for line in lines:
        m = _WHILE.search(line)
        if m:
            trips = _TRIPS.search(line)
            found.append((m.group(1), m.group(2), int(trips.group(1)) if trips else None))
    return found


def loop_ops(comps: dict[str, list[str]], body: str) -> Counter:
    """The ops one iteration of the loop `body` runs: its own, plus those of loops nested in it
    times their trip counts (once where unknown)."""
    ops = Counter()
    for line in comps.get(body, []):
        m = _OP.search(line)
        if m and m.group(1) != "while":
            ops[m.group(1)] += 1
    for cond, inner, trips in _whiles(comps.get(body, [])):
        n = trips or 1
        for op, k in (loop_ops(comps, inner) + loop_ops(comps, cond)).items():
            ops[op] += n * k
    return ops


def step_loop(hlo: str) -> dict:
    """The loop over time steps (the entry's while with the largest known trip count: with one
    sample the rollout is a single scan over the episode) and the ops of one iteration."""
    comps, entry = computations(hlo)
    candidates = _whiles(comps.get(entry, [])) or [w for lines in comps.values() for w in _whiles(lines)]
    if not candidates:
        raise ValueError(f"no while loop found among {len(comps)} computations")
    cond, body, trips = max(candidates, key=lambda w: (w[2] or 0, len(comps.get(w[1], []))))
    return {"body": body, "trips": trips, "nested_loops": len(_whiles(comps.get(body, []))),
            "ops": loop_ops(comps, body), "condition_ops": loop_ops(comps, cond)}


def count_mode(a):
    out = Path(a.out or Path(__file__).parent / "results" / f"kernel_counts_{jax.default_backend()}.json")
    w = Writer(out, header("count", a))
    for name in (a.envs or "hardmaze,curling,collectball,redundant_arm").split(","):
        try:
            env = envs.make_env(name)
            for unroll in sorted({1, accelerator_unroll(env)}):
                genomes = random_genomes(jax.random.PRNGKey(0), a.batch, env.controller.genome_size)
                f = jax.jit(lambda g, u=unroll: evaluate(env, g, unroll=u, fused=False).descriptor)
                loop = step_loop(f.lower(genomes).compile().as_text())
                ops = loop["ops"]
                launching = {k: v for k, v in ops.items() if k not in _FREE}
                cond = sum(v for k, v in loop["condition_ops"].items() if k not in _FREE)
                # One iteration runs `unroll` steps; the condition (evaluated once per iteration)
                # is reported apart: XLA:GPU runs it as a kernel too, plus a copy to the host.
                w.row({"env": name, "batch": a.batch, "episode_length": env.episode_length, "unroll": unroll,
                       "body": loop["body"], "trips": loop["trips"], "nested_loops": loop["nested_loops"],
                       "fusions_per_step": ops["fusion"] / unroll, "custom_calls_per_step": ops["custom-call"] / unroll,
                       "ops_per_step": sum(launching.values()) / unroll, "condition_ops_per_iteration": cond,
                       "ops": dict(sorted(launching.items()))})
        except Exception as e:  # noqa: BLE001
            w.error(f"count {name}", e)
    if jax.default_backend() == "gpu":
        # The fused rollouts, for comparison: the kernels of one whole call (no loop left outside it).
        for name in ("hardmaze", "collectball"):
            try:
                env = envs.make_env(name)
                genomes = random_genomes(jax.random.PRNGKey(0), a.batch, env.controller.genome_size)
                f = jax.jit(lambda g, env=env: evaluate(env, g, fused=True).descriptor)
                comps, entry = computations(f.lower(genomes).compile().as_text())
                ops = Counter(m.group(1) for line in comps[entry] if (m := _OP.search(line)))
                w.row({"env": name, "fused": True, "batch": a.batch, "ops_per_episode": {
                    k: v for k, v in sorted(ops.items()) if k not in _FREE}})
            except Exception as e:  # noqa: BLE001
                w.error(f"count fused {name}", e)


_USAGE = re.compile(r"REG:(\d+) STACK:(\d+) SHARED:(\d+) LOCAL:(\d+)")


def compile_for_sm(text: str, params: dict, capability: int) -> dict:
    """Compile a Triton module to a cubin for compute capability `capability` with the triton
    package (no GPU needed: its bundled ptxas does the last step), and read the kernel's resource
    usage from cuobjdump: registers per thread, stack bytes per thread (register spills), shared
    memory bytes."""
    import triton
    from triton.backends.compiler import GPUTarget

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "kernel.ttir"
        src.write_text(text)
        t0 = time.perf_counter()
        compiled = triton.compile(str(src), target=GPUTarget("cuda", capability, 32),
                                  options={"num_warps": params["num_warps"], "num_stages": params["num_stages"]})
        seconds = time.perf_counter() - t0
        cubin = Path(tmp) / "kernel.cubin"
        cubin.write_bytes(compiled.asm["cubin"])
        tool = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "cuobjdump"
        usage = subprocess.run([str(tool), "--dump-resource-usage", str(cubin)], capture_output=True, text=True,
                               check=True).stdout
    m = _USAGE.search(usage)
    if m is None:
        raise RuntimeError(f"no resource usage in cuobjdump's output: {usage[-500:]}")
    regs, stack, shared, local = (int(v) for v in m.groups())
    return {"registers": regs, "stack_bytes": stack, "shared_bytes": shared, "local_bytes": local,
            "ptx_lines": compiled.asm["ptx"].count("\n"), "compile_s": round(seconds, 1)}


def resources_mode(a):
    """Per env, batch, block and num_warps: the kernel's registers, spills and shared memory for
    an sm_90 GPU (H100, H200), compiled on this machine by the triton package."""
    os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")  # Triton 3.9's default, said aloud (it warns)
    import triton

    out = Path(a.out or Path(__file__).parent / "results" / "kernel_resources.json")
    w = Writer(out, {**header("resources", a), "triton": triton.__version__, "capability": a.capability})
    warps = [int(v) for v in a.warps.split(",")] if a.warps else [None]
    blocks = [int(v) for v in a.blocks.split(",")] if a.blocks else [None]
    for name in (a.envs or "hardmaze,collectball,curling,billiard").split(","):
        try:
            env = envs.make_env(name, **({"episode_length": a.episode_length} if a.episode_length else {}))
        except Exception as e:  # noqa: BLE001 - one env's failure does not stop the others
            w.error(f"resources {name}", e)
            continue
        for batch in (int(b) for b in a.batches.split(",")):
            genomes = random_genomes(jax.random.key(0), batch, env.controller.genome_size)
            for block in blocks:
                for num_warps in warps:
                    try:
                        fn = fused_fn(env, (env.episode_length - 1,), False, block=block, num_warps=num_warps,
                                      with_render=a.render)
                        text, params = kernels.triton_module(fn, genomes)
                        w.row({"env": name, "batch": batch, "block": block or kernels.default_block(batch),
                               "with_render": a.render, **params, **compile_for_sm(text, params, a.capability)})
                    except Exception as e:  # noqa: BLE001 - one configuration's failure does not stop the others
                        w.error(f"resources {name} batch {batch} block {block} warps {num_warps}", e)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", nargs="?", default="time", choices=("time", "count", "resources"))
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/kernels_<platform>.json)")
    p.add_argument("--batches", default="200,3000,32768", help="time: comma-separated batch sizes")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--episode-length", type=int, default=0, help="time: the envs' horizon (0: each env's own)")
    p.add_argument("--short-length", type=int, default=100, help="time: the short episode of the max-diff check")
    p.add_argument("--interpret", action="store_true", help="time: Pallas interpret mode (any backend; slow)")
    p.add_argument("--dist-genomes", type=int, default=1000,
                   help="time: genomes of the distribution check (fused against jnp, energy distance)")
    p.add_argument("--no-sweep", dest="sweep", action="store_false", help="time: skip the block/num_warps sweep")
    p.add_argument("--budget-s", type=float, default=240.0, help="time: per env, the sweep starts no config after this")
    p.add_argument("--envs", default=None, help="comma-separated env names (time: those with a fused kernel, default "
                   "curling,hardmaze,collectball,billiard; count: default hardmaze,curling,collectball,redundant_arm)")
    p.add_argument("--batch", type=int, default=200, help="count: batch size")
    p.add_argument("--blocks", default="", help="resources: comma-separated blocks (default: default_block(batch))")
    p.add_argument("--warps", default="", help="resources: comma-separated num_warps (default: Triton's)")
    p.add_argument("--capability", type=int, default=90, help="resources: the GPU's compute capability (H100: 90)")
    p.add_argument("--render", action="store_true", help="resources: the kernels that also record render states")
    a = p.parse_args(argv)
    print(f"{a.mode}: {device_name()}, jax {jax.__version__}", flush=True)
    {"time": time_mode, "count": count_mode, "resources": resources_mode}[a.mode](a)


if __name__ == "__main__":
    main()
