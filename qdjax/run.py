"""The host-side driver: runs an algorithm for many seeds at once and writes a run folder.

The search itself is compiled once: `vmap` over seeds of a `lax.scan` over a chunk of steps. The
host only loops over chunks, to update the progress bar, collect metrics and checkpoint. A run
folder holds config.json (written first), metrics.csv, one archive npz per seed, PNG plots,
checkpoint.npz (for --resume) and, written last, summary.json: a folder without a summary is an
unfinished run.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import envs
from qdjax import algorithms
from qdjax import analysis
from qdjax import config as config_lib
from qdjax import io as qio
from qdjax.progressbar import ProgressBar

CHECKPOINT = "checkpoint.npz"


def use_compile_cache(folder: str | Path) -> None:
    """Keep compiled programs in `folder` (JAX's persistent cache): a rerun or resume of the same
    run loads them instead of compiling again."""
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def device_name() -> str:
    """The accelerator's name, or the CPU's model and core count."""
    d = jax.devices()[0]
    if d.platform != "cpu":
        return f"{d.platform}: {d.device_kind}"
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return f"cpu: {model} ({os.cpu_count()} cores)"


@dataclasses.dataclass
class History:
    """Per-seed metrics after init (step 0) and after every step: {name: (S, steps + 1, ...)}."""

    arrays: dict[str, np.ndarray]

    @classmethod
    def from_metrics(cls, metrics) -> "History":
        return cls({k: np.asarray(v)[:, None] for k, v in metrics.items()})

    def extend(self, metrics, n: int) -> "History":
        """A new History with the first n steps of `metrics` (S, chunk, ...) appended."""
        new = {k: np.concatenate([self.arrays[k], np.asarray(v)[:, :n]], axis=1) for k, v in metrics.items()}
        return History(new)

    @property
    def steps(self) -> int:
        return next(iter(self.arrays.values())).shape[1] - 1

    def final(self, name: str) -> np.ndarray:
        return self.arrays[name][:, -1]


def seed_map(fn, n_seeds: int, in_axes=0):
    """`jax.vmap` over seeds; with one seed, squeeze the axis instead: a size-1 batch axis made
    XLA:CPU run the rollout 4x slower, and is pure overhead anyway."""
    if n_seeds > 1:
        return jax.vmap(fn, in_axes=in_axes)
    axes = in_axes if isinstance(in_axes, tuple) else None

    def single(*args):
        squeezed = [a if (axes is not None and axes[i] is None) else jax.tree.map(lambda x: x[0], a)
                    for i, a in enumerate(args)]
        return jax.tree.map(lambda x: x[None], fn(*squeezed))

    return single


class Runner:
    """Compiled init / chunk functions for one algorithm over a fixed set of seeds."""

    def __init__(self, algo, seeds: Sequence[int], chunk_steps: int | None = None):
        self.algo, self.seeds = algo, [int(s) for s in seeds]
        n = algo.n_steps
        self.chunk_steps = int(chunk_steps or max(1, min(n, math.ceil(n / 50))))
        self.compile_seconds = 0.0

        def chunk(state, n_active):
            def body(s, i):
                # The predicate is the same for every seed (unbatched), so this stays a real
                # branch under vmap: steps past the end of the run cost nothing.
                return jax.lax.cond(i < n_active, algo.step, lambda s: (s, algo.metrics(s)), s)

            return jax.lax.scan(body, state, jnp.arange(self.chunk_steps))

        n_seeds = len(self.seeds)
        self._init = jax.jit(seed_map(algo.init, n_seeds))
        self._metrics = jax.jit(seed_map(algo.metrics, n_seeds))
        # No buffer donation: the previous state must stay valid until the next chunk's metrics
        # are in, so that an interruption at any point can checkpoint a consistent pair.
        self._chunk = jax.jit(seed_map(chunk, n_seeds, in_axes=(0, None)))
        self._compiled = None
        self.latest = None  # (state, history) after the last completed chunk

    def keys(self):
        return jax.vmap(jax.random.key)(jnp.asarray(self.seeds, jnp.uint32))

    def init(self):
        state = self._init(self.keys())
        return state, History.from_metrics(self._metrics(state))

    def _compile(self, state):
        if self._compiled is None:
            t = time.perf_counter()
            self._compiled = self._chunk.lower(state, jnp.int32(0)).compile()
            self.compile_seconds += time.perf_counter() - t
        return self._compiled

    def advance(self, state, history: History, progress: ProgressBar | None = None, on_chunk=None):
        """Run the remaining steps; `on_chunk(state, history)` is called after each chunk."""
        compiled = self._compile(state)
        self.latest = (state, history)
        budget = self.algo.budget
        while history.steps < self.algo.n_steps and history.final("evaluations").min() < budget:
            n = min(self.chunk_steps, self.algo.n_steps - history.steps)
            new_state, metrics = compiled(state, jnp.int32(n))
            history = history.extend(jax.tree.map(np.asarray, metrics), n)
            state = new_state
            self.latest = (state, history)
            if progress is not None:
                cov = history.final("coverage")
                progress.update(int(history.final("evaluations").min()), f"coverage {cov.mean():5.1f}%")
            if on_chunk is not None:
                on_chunk(state, history)
        return state, history


def run_search(algo, seeds: Sequence[int], chunk_steps: int | None = None, progress: bool = False):
    """Run `algo` to its budget for every seed; returns (final states, History, Runner)."""
    runner = Runner(algo, seeds, chunk_steps)
    state, history = runner.init()
    bar = ProgressBar(algo.budget, f"{len(runner.seeds)} seed(s)", enabled=progress)
    state, history = runner.advance(state, history, bar)
    bar.close()
    return state, history, runner


def prepare_out_dir(out: Path, overwrite: bool, resume: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not (overwrite or resume):
        raise ValueError(f"--out {out} exists and is not empty; pass --overwrite to replace it or --resume to continue it")
    if out.exists() and overwrite and not resume:
        for name in ("summary.json", CHECKPOINT):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


def run_to_dir(
    algo_name: str,
    env_name: str,
    budget: int,
    seeds: Sequence[int],
    out: str | Path,
    settings: dict[str, Any] | None = None,
    env_params: dict[str, Any] | None = None,
    overwrite: bool = False,
    resume: bool = False,
    progress: bool = True,
    chunk_steps: int | None = None,
    checkpoint_seconds: float = 60.0,
    plots: bool = True,
    from_text: bool = False,
) -> dict[str, Any]:
    """The CLI's `run`: validate everything, search, write the run folder; returns the summary.
    `settings` are dotted ({'generation.population': 20}), as text when `from_text`."""
    env_params = algorithms.env_params(algo_name, env_name, env_params)  # the entry's env defaults, then the user's
    env = envs.make_env(env_name, **env_params)
    algo = algorithms.build(algo_name, env, budget, settings, from_text=from_text)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds: need at least one seed")
    out = Path(out)
    config = {
        "algo": algo.name,
        "env": env_name,
        "env_params": dict(env_params or {}),
        "budget": int(budget),
        "seeds": seeds,
        "settings": config_lib.to_dict(algo.config),
    }
    if resume and (out / "config.json").exists():
        previous = json.loads((out / "config.json").read_text())
        if previous != json.loads(json.dumps(config, default=qio.jsonable)):
            raise ValueError(f"--resume: {out}/config.json describes another run; use a new --out")
    prepare_out_dir(out, overwrite, resume)
    qio.write_json(out / "config.json", config)

    start = time.perf_counter()
    runner = Runner(algo, seeds, chunk_steps)
    state, history = runner.init()
    elapsed_before = 0.0
    if resume and (out / CHECKPOINT).exists():
        state, history, elapsed_before = load_checkpoint(out / CHECKPOINT, state)
    runner.latest = (state, history)
    last_save = [time.perf_counter()]

    def on_chunk(state, history):
        if time.perf_counter() - last_save[0] >= checkpoint_seconds:
            save_checkpoint(out / CHECKPOINT, state, history, elapsed_before + time.perf_counter() - start)
            last_save[0] = time.perf_counter()

    bar = ProgressBar(budget, f"{config['algo']} {env_name} x{len(seeds)} seeds", enabled=progress)
    try:
        state, history = runner.advance(state, history, bar, on_chunk)
    except KeyboardInterrupt:
        if runner.latest is not None:
            save_checkpoint(out / CHECKPOINT, *runner.latest, elapsed_before + time.perf_counter() - start)
        raise
    finally:
        bar.close()
    jax.block_until_ready(state)
    wall = elapsed_before + time.perf_counter() - start
    save_checkpoint(out / CHECKPOINT, state, history, wall)
    return write_results(out, env, algo, config, state, history, wall, runner.compile_seconds, plots)


def save_checkpoint(path: Path, state, history: History, wall: float) -> None:
    arrays = qio.state_to_arrays(state)
    arrays.update({f"history_{k}": v for k, v in history.arrays.items()})
    arrays["wall_seconds"] = np.float64(wall)
    qio.write_npz(path, **arrays)


def load_checkpoint(path: Path, template):
    with np.load(path) as f:
        arrays = dict(f)
    state = qio.arrays_to_state(template, arrays)
    history = History({k[len("history_"):]: v for k, v in arrays.items() if k.startswith("history_")})
    return state, history, float(arrays["wall_seconds"])


def archive_arrays(archive, seed_index: int) -> dict[str, np.ndarray]:
    """The valid entries of one seed's archive as numpy arrays."""
    n = int(np.asarray(archive.count)[seed_index])
    fields = dataclasses.asdict(archive.data) if dataclasses.is_dataclass(archive.data) else archive.data
    return {k: np.asarray(v)[seed_index, :n] for k, v in fields.items() if v is not None}


def metrics_table(history: History, seeds, fields) -> tuple[list[str], list[list]]:
    """Long-format rows (seed, step, every metric; vectors spread over columns, one per reward
    area for the fields that declare it)."""
    per_area = {f.name for f in fields if f.per_area}
    header, columns = ["seed", "step"], []
    for name in history.arrays:
        a = history.arrays[name]
        if a.ndim == 2:
            header.append(name)
            columns.append((name, None))
        else:
            for i in range(a.shape[2]):
                header.append(f"{name}_area{i}" if name in per_area else f"{name}_{i}")
                columns.append((name, i))
    rows = []
    for s_idx, seed in enumerate(seeds):
        for t in range(history.steps + 1):
            row = [seed, t]
            for name, i in columns:
                v = history.arrays[name][s_idx, t] if i is None else history.arrays[name][s_idx, t, i]
                row.append(int(v) if np.issubdtype(np.asarray(v).dtype, np.integer) else f"{float(v):.6g}")
            rows.append(row)
    return header, rows


def learned_analysis(out: Path, algo, state, archive, seeds, plots: bool) -> dict:
    """For learned spaces: the learned-vs-ground-truth distance correlation of each seed's
    archive, and (with plots) reconstructions of the first seed's archived frames."""
    if not algo.descriptor.learned or archive is None:
        return {}
    space = algo.descriptor.space(algo.task)
    per_seed = [archive_arrays(archive, i) for i in range(len(seeds))]
    result = {"learned_gt_correlation": [round(analysis.distance_correlation(a["descriptor"], a["point"]), 4)
                                         for a in per_seed]}
    if plots and len(per_seed[0]["descriptor"]):
        from qdjax import plots as qplots

        ae = jax.tree.map(lambda x: x[0], state.descriptor.ae)
        frames, recs = analysis.reconstructions(space, ae, per_seed[0]["render_states"])
        qplots.save_reconstructions(out / "reconstructions.png", frames, recs, f"seed {seeds[0]}: archived final frames")
        result["files"] = ["reconstructions.png"]
    return result


def write_results(out: Path, env, algo, config, state, history: History, wall: float, compile_seconds: float, plots: bool):
    seeds = config["seeds"]
    n_areas = len(env.reward_radii)
    h = history.arrays
    qio.write_csv(out / "metrics.csv", *metrics_table(history, seeds, algo.fields))

    files = ["config.json", "metrics.csv", CHECKPOINT]
    archives = algo.archives(state)
    for name, archive in archives.items():
        for i, seed in enumerate(seeds):
            fname = f"{name}_seed{seed}.npz"
            qio.write_npz(out / fname, **archive_arrays(archive, i))
            files.append(fname)
    if plots:
        from qdjax import plots as qplots

        files += qplots.write_run_plots(out, env, config, history, {n: [archive_arrays(a, i) for i in range(len(seeds))]
                                                                   for n, a in archives.items()})
    learned = learned_analysis(out, algo, state, archives.get("archive"), seeds, plots)
    files += learned.pop("files", [])
    evaluations = h["evaluations"][:, -1]
    rewarded = h["rewarded"][:, -1]  # (S, A)
    split = {"none": [round(float(1 - r.sum() / e), 6) for r, e in zip(rewarded, evaluations)]}
    split.update({str(a): [round(float(r[a] / e), 6) for r, e in zip(rewarded, evaluations)] for a in range(n_areas)})
    summary = {
        "algo": config["algo"],
        "env": config["env"],
        "budget": config["budget"],
        "seeds": seeds,
        "coverage": [round(float(c), 4) for c in h["coverage"][:, -1]],
        "coverage_mean": round(float(h["coverage"][:, -1].mean()), 4),
        "coverage_all": [round(float(c), 4) for c in h["coverage_all"][:, -1]],
        "evaluations": [int(e) for e in evaluations],
        "archive_size": [int(a) for a in h["archive_size"][:, -1]],
        "max_reward": {str(a): [round(float(r), 6) for r in h["max_reward"][:, -1, a]] for a in range(n_areas)},
        "budget_split": split,
        **({"exploitation_split": {
            "exploration": [round(float(1 - a.sum() / e), 6) for a, e in zip(h["exploit_assigned"][:, -1], evaluations)],
            **{str(i): [round(float(a[i] / e), 6) for a, e in zip(h["exploit_assigned"][:, -1], evaluations)]
               for i in range(n_areas)}},
            "emitters_created": [int(x) for x in h["emitters_created"][:, -1]],
            "emitters_terminated": [int(x) for x in h["emitters_terminated"][:, -1]]}
           if "exploit_assigned" in h else {}),
        **learned,
        "wall_seconds": round(wall, 3),
        "compile_seconds": round(compile_seconds, 3),
        "evals_per_second": round(float(evaluations.sum()) / wall, 2),
        "device": device_name(),
        "files": files + ["summary.json"],
    }
    qio.write_json(out / "summary.json", summary)
    return summary
