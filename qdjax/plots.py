"""PNG plots of a run: the final archives over the environment and coverage against evaluations.

matplotlib runs headless (Agg); figures are written atomically like every other result file.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from qdjax import io as qio


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    qio.write_bytes(path, buf.getvalue())


def draw_background(ax, env) -> None:
    """The static scene in descriptor coordinates, when the environment can draw one."""
    lo, hi = getattr(env, "background_bounds", (env.descriptor_low, env.descriptor_high))
    if hasattr(env, "background_image"):
        y_down = getattr(env, "y_down", False)
        extent = (lo[0], hi[0], hi[1], lo[1]) if y_down else (lo[0], hi[0], lo[1], hi[1])
        ax.imshow(env.background_image(), extent=extent, origin="upper", interpolation="nearest")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim((hi[1], lo[1]) if getattr(env, "y_down", False) else (lo[1], hi[1]))
    ax.set_aspect("equal")


def archive_figure(env, archives: dict[str, list[dict]], seeds, title: str, max_panels: int = 6):
    """One panel per seed: the final ground-truth points of each named archive."""
    plt = _pyplot()
    n = min(len(seeds), max_panels)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 3.8), squeeze=False)
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:purple"]
    for i in range(n):
        ax = axes[0, i]
        draw_background(ax, env)
        for (name, per_seed), color in zip(archives.items(), colors):
            pts = per_seed[i]["point"]
            ax.scatter(pts[:, 0], pts[:, 1], s=4, c=color, label=f"{name} ({len(pts)})", alpha=0.8, linewidths=0)
        ax.set_title(f"seed {seeds[i]}", fontsize=9)
        ax.legend(loc="lower right", fontsize=7, markerscale=2)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    return fig


def coverage_figure(history_arrays: dict[str, np.ndarray], seeds, title: str):
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ev, cov = history_arrays["evaluations"], history_arrays["coverage"]
    for i, seed in enumerate(seeds):
        ax.plot(ev[i], cov[i], lw=0.8, alpha=0.5, label=f"seed {seed}" if len(seeds) <= 5 else None)
    mean, std = cov.mean(0), cov.std(0)
    ax.plot(ev[0], mean, color="k", lw=1.8, label="mean")
    ax.fill_between(ev[0], mean - std, mean + std, color="k", alpha=0.12)
    _label(ax, "evaluations", "coverage (%)", title, 10)
    return fig


def _label(ax, xlabel: str, ylabel: str, title: str, title_size: int) -> None:
    """The axes' labels, title, grid and legend, alike in every curve figure."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=title_size)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _mean_std_curve(ax, x, y, label, color=None):
    mean, std = y.mean(0), y.std(0)
    line, = ax.plot(x, mean, lw=1.6, label=label, color=color)
    ax.fill_between(x, mean - std, mean + std, alpha=0.15, color=line.get_color())


def reward_figure(history_arrays: dict[str, np.ndarray], title: str, reward_name: str = "max reward"):
    """Best reward per area against evaluations, mean +- std over seeds: among the archived
    genomes (the thesis' definition) and over all evaluations (the running maximum)."""
    plt = _pyplot()
    ev, best = history_arrays["evaluations"], history_arrays["max_reward"]
    archived = history_arrays.get("max_reward_archived")
    n_areas = best.shape[2]
    fig, axes = plt.subplots(1, n_areas, figsize=(4 * n_areas, 3.2), squeeze=False)
    for a in range(n_areas):
        ax = axes[0, a]
        if archived is not None:
            _mean_std_curve(ax, ev.mean(0), archived[:, :, a], "archived (thesis)")
        _mean_std_curve(ax, ev.mean(0), best[:, :, a], "all evaluations")
        ax.legend(fontsize=7, loc="lower right")
        if best.max() <= 1.0:
            ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("evaluations")
        ax.set_ylabel(reward_name)
        ax.set_title(f"reward area {a}", fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return fig


def budget_split_figure(history_arrays: dict[str, np.ndarray], seeds, title: str):
    """Per seed, the share of the budget spent exploring and exploiting each reward area (or,
    for algorithms without exploitation, rewarded in each area)."""
    plt = _pyplot()
    ev = history_arrays["evaluations"][:, -1].astype(float)
    if "exploit_assigned" in history_arrays:
        parts = history_arrays["exploit_assigned"][:, -1].astype(float)
        first, label = ev - parts.sum(1), "exploitation of area"
        first_name = "exploration"
    else:
        parts = history_arrays["rewarded"][:, -1].astype(float)
        first, label = ev - parts.sum(1), "reward in area"
        first_name = "no reward"
    fig, ax = plt.subplots(figsize=(1.2 + 0.6 * len(seeds), 3.2))
    x = np.arange(len(seeds))
    bottom = first / ev
    ax.bar(x, bottom, color="lightgrey", label=first_name)
    for a in range(parts.shape[1]):
        share = parts[:, a] / ev
        ax.bar(x, share, bottom=bottom, label=f"{label} {a}")
        bottom = bottom + share
    ax.set_xticks(x, [str(s) for s in seeds])
    ax.set_xlabel("seed")
    ax.set_ylabel("share of the budget")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    return fig


def time_coverage_figure(curves: dict[int, np.ndarray], title: str):
    """Coverage against the fraction of the trajectory, one line per generation (mean +- std
    over seeds: curves {generation: (seeds, times)})."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for g, c in sorted(curves.items()):
        _mean_std_curve(ax, np.linspace(0.0, 1.0, c.shape[1]), c, f"generation {g}")
    _label(ax, "fraction of the trajectory", "archive coverage (%)", title, 9)
    return fig


def save_time_coverage(path: Path, curves: dict[int, np.ndarray], title: str) -> None:
    plt = _pyplot()
    fig = time_coverage_figure(curves, title)
    _save(fig, path)
    plt.close(fig)


def save_reconstructions(path: Path, frames, reconstructions, title: str) -> None:
    """Frames (top row) above the autoencoder's reconstructions (bottom row)."""
    plt = _pyplot()
    n = len(frames)
    fig, axes = plt.subplots(2, n, figsize=(1.6 * n, 3.6), squeeze=False)
    for i in range(n):
        for row, img in enumerate((frames[i], reconstructions[i])):
            axes[row, i].imshow(np.clip(img, 0.0, 1.0), interpolation="nearest")
            axes[row, i].set_xticks([])
            axes[row, i].set_yticks([])
    axes[0, 0].set_ylabel("frame")
    axes[1, 0].set_ylabel("reconstruction")
    fig.suptitle(title)
    _save(fig, path)
    plt.close(fig)


def write_run_plots(out: Path, env, config: dict, history, archives: dict[str, list[dict]]) -> list[str]:
    plt = _pyplot()
    title = f"{config['algo']} on {config['env']}, budget {config['budget']}"
    written = []
    reward_name = "max " + getattr(env, "reward_name", "reward")
    figures = []
    if history.arrays["max_reward"].shape[2]:  # an env without reward areas (ant, kuka_push) has neither
        figures = [("rewards.png", reward_figure(history.arrays, title, reward_name)),
                   ("budget_split.png", budget_split_figure(history.arrays, config["seeds"], title))]
    for name, fig in figures:
        _save(fig, out / name)
        plt.close(fig)
        written.append(name)
    fig = archive_figure(env, archives, config["seeds"], title)
    _save(fig, out / "archive.png")
    plt.close(fig)
    written.append("archive.png")
    fig = coverage_figure(history.arrays, config["seeds"], title)
    _save(fig, out / "coverage.png")
    plt.close(fig)
    written.append("coverage.png")
    return written


def experiment_figure(panels: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]], title: str):
    """Coverage against evaluations, one panel per environment and a mean +- std band per cell:
    panels {env: {cell: (evaluations (T,), coverage (seeds, T))}}."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6), squeeze=False)
    for ax, (env, cells) in zip(axes[0], panels.items()):
        for cell, (x, y) in cells.items():
            _mean_std_curve(ax, x, y, cell)
        _label(ax, "evaluations", "coverage (%)", env, 10)
    fig.suptitle(title, fontsize=10)
    return fig


def save_experiment_figure(path: Path, panels: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]], title: str) -> None:
    plt = _pyplot()
    fig = experiment_figure(panels, title)
    _save(fig, path)
    plt.close(fig)


def experiment_curves_figure(cell_curves: dict[str, dict[str, np.ndarray]], splits: dict[str, dict], title: str):
    """One environment's cells together: coverage against evaluations and the budget split (top
    row), the running maximum reward of each area (middle) and the archived one (bottom), each
    curve a mean +- std band over the seeds."""
    plt = _pyplot()
    first = next(iter(cell_curves.values()))
    areas = sorted(int(c.rsplit("area", 1)[1]) for c in first if c.startswith("max_reward_area"))
    cols = max(2, len(areas))
    fig, axes = plt.subplots(3 if areas else 1, cols, figsize=(4.2 * cols, 3.2 * (3 if areas else 1)), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for cell, c in cell_curves.items():
        _mean_std_curve(axes[0, 0], c["evaluations"], c["coverage"], cell)
        for i, a in enumerate(areas):
            for row, col in ((1, f"max_reward_area{a}"), (2, f"max_reward_archived_area{a}")):
                if col in c:
                    _mean_std_curve(axes[row, i], c["evaluations"], c[col], cell)
    axes[0, 0].axis("on")
    _label(axes[0, 0], "evaluations", "coverage (%)", "coverage", 9)
    for i, a in enumerate(areas):
        for row, what in ((1, "all evaluations"), (2, "archived genomes (the thesis's)")):
            axes[row, i].axis("on")
            _label(axes[row, i], "evaluations", "max reward", f"area {a}: {what}", 9)
    ax = axes[0, 1]
    ax.axis("on")
    names = list(splits)
    parts = list(dict.fromkeys(k for s in splits.values() for k in s))
    bottom = np.zeros(len(names))
    for part in parts:
        share = np.array([splits[c].get(part, {"mean": 0.0})["mean"] for c in names])
        ax.bar(np.arange(len(names)), share, bottom=bottom, label=part)
        bottom += share
    ax.set_xticks(np.arange(len(names)), names, rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("share of the budget")
    ax.set_title("budget split (mean over seeds)", fontsize=9)
    ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def archives_side_by_side_figure(env, archives: dict[str, tuple[np.ndarray, np.ndarray]], title: str, cols: int = 6):
    """Each cell's final archive over the environment: ground-truth points, rewarded ones red."""
    plt = _pyplot()
    n = len(archives)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, min(n, cols), figsize=(2.8 * min(n, cols), 2.9 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (cell, (points, rewards)) in zip(axes.flat, archives.items()):
        ax.axis("on")
        draw_background(ax, env)
        hit = np.asarray(rewards) > 0
        ax.scatter(points[~hit, 0], points[~hit, 1], s=3, c="tab:blue", linewidths=0, alpha=0.8)
        ax.scatter(points[hit, 0], points[hit, 1], s=5, c="tab:red", linewidths=0)
        ax.set_title(f"{cell} ({len(points)})", fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    return fig


def time_coverage_cells_figure(csv_paths: dict[str, Path], title: str):
    """Coverage along the trajectory at each cell's last recorded generation (mean +- std over
    seeds), from the cells' time_coverage.csv."""
    import csv

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for cell, path in csv_paths.items():
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        last = max(int(r["generation"]) for r in rows)
        per_seed: dict[str, list[tuple[float, float]]] = {}
        for r in rows:
            if int(r["generation"]) == last:
                per_seed.setdefault(r["seed"], []).append((float(r["t"]), float(r["coverage"])))
        t = np.array([p[0] for p in next(iter(per_seed.values()))])
        y = np.array([[p[1] for p in v] for v in per_seed.values()])
        _mean_std_curve(ax, t, y, f"{cell} (gen {last})")
    _label(ax, "fraction of the trajectory", "coverage (%)", title, 9)
    return fig


def _save_closed(path: Path, fig) -> None:
    plt = _pyplot()
    _save(fig, path)
    plt.close(fig)


def save_experiment_curves(path: Path, cell_curves, splits, title: str) -> None:
    _save_closed(path, experiment_curves_figure(cell_curves, splits, title))


def save_archives_side_by_side(path: Path, env, archives, title: str) -> None:
    _save_closed(path, archives_side_by_side_figure(env, archives, title))


def save_time_coverage_cells(path: Path, csv_paths, title: str) -> None:
    _save_closed(path, time_coverage_cells_figure(csv_paths, title))
