"""The files of a finished run: metrics.csv, the archives, the plots, the analyses, summary.json.

`write_results` writes them from the final state and the metrics history: one archive npz per
seed and archive, metrics.csv in long format (per-area fields spread over `_area<i>` columns),
the PNG plots, the learned-space analysis (learned vs ground-truth distance correlation,
reconstructions), coverage along the trajectory (the Signatures chapter) and, last,
summary.json. Every file is written atomically (`qdjax.io`).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from qdjax import analysis
from qdjax import io as qio
from qdjax.runner import History, device_name

CHECKPOINT = "checkpoint.npz"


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


def time_coverage_analysis(out: Path, env, algo, archive, history: History, seeds, plots: bool) -> list[str]:
    """time_coverage.csv (and .png): coverage of the novelty archive along the trajectory at the
    chosen generations (the Signatures chapter), for append-only archives of an environment."""
    if archive is None or algo.archive_policy.kind not in ("random", "best") or not hasattr(env, "episode_length"):
        return []
    h = history.arrays
    rows, curves = [], {}
    for i, seed in enumerate(seeds):
        counts = analysis.archive_counts(h["evaluations"][i], h["archive_size"][i], algo.pop_size, algo.offspring_size)
        genomes = np.asarray(archive.data.genome)[i]
        for g, cov in analysis.time_coverage(env, genomes, counts).items():
            curves.setdefault(g, []).append(cov)
            ts = np.linspace(0.0, 1.0, len(cov))
            rows += [[seed, g, algo.pop_size + g * algo.offspring_size, f"{t:.4f}", f"{c:.4f}"] for t, c in zip(ts, cov)]
    qio.write_csv(out / "time_coverage.csv", ["seed", "generation", "evaluations", "t", "coverage"], rows)
    files = ["time_coverage.csv"]
    if plots:
        from qdjax import plots as qplots

        qplots.save_time_coverage(out / "time_coverage.png", {g: np.stack(c) for g, c in curves.items()},
                                  f"{algo.name} on {env.name}: coverage along the trajectory")
        files.append("time_coverage.png")
    return files


def source_version() -> str:
    """The code that ran: the git commit of qdjax's checkout (with "+dirty" for uncommitted
    changes to tracked files), else the installed package's version."""
    import subprocess

    import qdjax

    root = Path(qdjax.__file__).resolve().parent.parent
    if (root / ".git").exists():
        try:
            git = lambda *a: subprocess.run(["git", "-C", str(root), *a], capture_output=True, text=True,  # noqa: E731
                                            timeout=10, check=True).stdout.strip()
            commit = git("rev-parse", "--short", "HEAD")
            return commit + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")
        except (OSError, subprocess.SubprocessError):
            pass
    return f"qdjax {qdjax.__version__}"


def write_results(out: Path, env, algo, config, state, history: History, wall: float, compile_seconds: float,
                  plots: bool, devices: Sequence[jax.Device] | None = None):
    """Write the run's files from the real seeds' state and history; `devices` (default: the
    first device) are recorded in summary.json."""
    seeds = config["seeds"]
    devices = list(devices) if devices else jax.devices()[:1]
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
    files += time_coverage_analysis(out, env, algo, archives.get("archive"), history, seeds, plots)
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
        "max_reward_archived": {str(a): [round(float(r), 6) for r in h["max_reward_archived"][:, -1, a]]
                                for a in range(n_areas)},
        "dropped": {f.name: [int(x) for x in h[f.name][:, -1]] for f in algo.fields if f.drop},
        "budget_split": split,
        # Non-finite outcomes stop a run (qdjax.runner.NonFiniteOutcomes): a finished run has none.
        **({"non_finite": [int(x) for x in h["non_finite"][:, -1]]} if "non_finite" in h else {}),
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
        "device": device_name(devices[0]),
        "commit": source_version(),
        "devices": [str(d) for d in devices],
        "n_devices": len(devices),
        # Which process of a multi-process `qdjax experiment` ran it (0 of 1 for `qdjax run`).
        "process_index": jax.process_index(),
        "process_count": jax.process_count(),
        "files": files + ["summary.json"],
    }
    qio.write_json(out / "summary.json", summary)
    return summary
