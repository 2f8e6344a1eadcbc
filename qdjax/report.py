"""The report of an experiment: report.json, report.md and report.png, from its cells' folders.

Everything is read back from disk (each cell's summary.json and metrics.csv, written by whichever
process ran it), so the report is the same whoever ran the cells, and can be rewritten from the
folders alone (`write_report`). Per cell: its seeds, final coverage and max reward per reward
area (over all evaluations, summary.json's `max_reward`) as mean and population standard
deviation over the seeds, wall and compile time, the devices and the process that ran it.
report.md has one table per environment; report.png one panel per environment with coverage
against evaluations, a mean +- std band per cell.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from qdjax import io as qio


def _mean_std(values: list[float], digits: int) -> dict[str, float]:
    a = np.asarray(values, np.float64)
    return {"mean": round(float(a.mean()), digits), "std": round(float(a.std()), digits)}


def cell_row(folder: Path, name: str, algo: str, env: str) -> dict[str, Any]:
    """One cell's line of the report, from its summary.json."""
    s = json.loads((folder / "summary.json").read_text())
    return {
        "cell": name, "algo": algo, "env": env, "folder": folder.name, "seeds": s["seeds"],
        "coverage": {**_mean_std(s["coverage"], 4), "per_seed": s["coverage"]},
        "max_reward": {area: {**_mean_std(v, 6), "per_seed": v} for area, v in s["max_reward"].items()},
        "evaluations": s["evaluations"],
        "wall_seconds": s["wall_seconds"], "compile_seconds": s["compile_seconds"],
        "device": s["device"], "n_devices": s["n_devices"], "process_index": s.get("process_index", 0),
    }


def coverage_curves(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """(mean evaluations (T,), coverage (seeds, T)) along the run, from metrics.csv."""
    per_seed: dict[str, tuple[list, list]] = {}
    with open(folder / "metrics.csv", newline="") as f:
        for row in csv.DictReader(f):
            ev, cov = per_seed.setdefault(row["seed"], ([], []))
            ev.append(float(row["evaluations"]))
            cov.append(float(row["coverage"]))
    ev = np.asarray([v[0] for v in per_seed.values()])
    return ev.mean(0), np.asarray([v[1] for v in per_seed.values()])


def _pm(x: dict[str, float], digits: int) -> str:
    return f"{x['mean']:.{digits}f} ± {x['std']:.{digits}f}"


def markdown(report: dict[str, Any]) -> str:
    """report.md: a title, then a table per environment."""
    lines = [f"# Experiment {report['spec']}", "",
             f"Budget {report['budget']} evaluations per seed, seeds {report['seeds']}, "
             f"{report['process_count']} process(es). Mean ± std over the seeds (population std).", ""]
    for env in dict.fromkeys(r["env"] for r in report["cells"]):
        lines += [f"## {env}", "", "| cell | seeds | coverage (%) | max reward | wall (s) | devices | process |",
                  "|---|---|---|---|---|---|---|"]
        for r in (r for r in report["cells"] if r["env"] == env):
            reward = " / ".join(f"{a}: {_pm(v, 3)}" for a, v in r["max_reward"].items())
            lines.append(f"| {r['cell']} | {len(r['seeds'])} | {_pm(r['coverage'], 2)} | {reward} | "
                         f"{r['wall_seconds']:.1f} | {r['n_devices']} x {r['device']} | {r['process_index']} |")
        lines.append("")
    return "\n".join(lines)


def write_report(out: Path, spec, process_count: int, plots: bool = True) -> dict[str, Any]:
    """Write out/report.json, report.md and (with plots) report.png for every cell of `spec`
    (a `qdjax.spec.Spec`); returns the report."""
    out = Path(out)
    report = {
        "spec": str(spec.path), "spec_fields": spec.raw, "budget": spec.budget, "seeds": list(spec.seeds),
        "process_count": process_count,
        "cells": [cell_row(out / c.name, c.name, c.algo, c.env) for c in spec.cells],
    }
    files = ["report.json", "report.md"]
    if plots:
        from qdjax import plots as qplots

        panels: dict[str, dict] = {}
        for c in spec.cells:
            panels.setdefault(c.env, {})[c.name] = coverage_curves(out / c.name)
        qplots.save_experiment_figure(out / "report.png", panels, f"{spec.path.name}: coverage, mean ± std over "
                                      f"{len(spec.seeds)} seed(s)")
        files.append("report.png")
    report["files"] = files
    qio.write_bytes(out / "report.md", markdown(report).encode())
    qio.write_json(out / "report.json", report)  # last: its presence means the report is complete
    return report
