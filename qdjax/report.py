"""The report of an experiment: report.json, report.md and PNG figures, from its cells' folders.

Everything is read back from disk (each cell's summary.json, metrics.csv, archives and
time_coverage.csv, written by whichever process ran it, and experiment.json, the spec and scale
the experiment was started with), so the report is the same whoever ran the cells and `qdjax
report DIR` rewrites it from the folders alone. Per cell: its seeds, budget, final metrics (mean
and population standard deviation over the seeds), wall and compile time, device and commit. Per
environment: a table, curves against evaluations (coverage, running and archived maximum reward
per area: mean +- std), the budget split, the final archives side by side and, where recorded,
coverage along the trajectory. Then the spec's `published` numbers of the thesis beside ours, and
each of its `claims` tested: Mann–Whitney U per comparison, Holm–Bonferroni over the claim's
comparisons (`qdjax.stats`), and a verdict — holds, does not hold, or not testable at this scale
(too few seeds for any p-value below the level after the correction, or a cell not run).
"""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from qdjax import io as qio
from qdjax import stats

ALPHA = 0.05  # the level of the claims' tests, after Holm's correction
SIMILAR_TOLERANCE = 0.1  # a "similar" claim's default: means within 10 % of each other
EXPERIMENT_FILE = "experiment.json"  # the spec and scale, written when the experiment starts


def _mean_std(values: list[float], digits: int) -> dict[str, float]:
    a = np.asarray(values, np.float64)
    return {"mean": round(float(a.mean()), digits), "std": round(float(a.std()), digits)}


def _final_rows(folder: Path) -> dict[str, dict[str, str]]:
    """metrics.csv's last row per seed."""
    last: dict[str, dict[str, str]] = {}
    with open(folder / "metrics.csv", newline="") as f:
        for row in csv.DictReader(f):
            last[row["seed"]] = row
    return last


def metric_values(folder: Path, metric: str) -> list[float] | None:
    """One value per seed of a spec metric (`qdjax.spec.FORMAT`) from a cell's folder, in the
    summary's seed order; None where the run does not record it."""
    s = qio.read_json(folder / "summary.json")
    name, _, arg = metric.partition(":")
    if name in ("coverage", "coverage_all", "learned_gt_correlation"):
        v = s.get(name)
    elif name in ("max_reward", "max_reward_archived", "budget_split"):
        v = s.get(name, {}).get(arg)
    elif name == "archive_coverage":
        rows = _final_rows(folder)
        v = [float(rows[str(seed)]["archive_coverage"]) for seed in s["seeds"]] if rows and "archive_coverage" in \
            next(iter(rows.values())) else None
    elif name == "time_coverage":
        v = _time_coverage_at(folder, s["seeds"], float(arg))
    else:
        raise ValueError(f"unknown metric {metric!r}")
    return None if v is None else [float(x) for x in v]


def _time_coverage_at(folder: Path, seeds, t: float) -> list[float] | None:
    """Coverage (%) of the novelty archive at trajectory fraction t, at the last recorded
    generation, per seed."""
    path = folder / "time_coverage.csv"
    if not path.exists():
        return None
    rows = list(csv.DictReader(open(path, newline="")))
    if not rows:
        return None
    out = []
    for seed in seeds:
        mine = [r for r in rows if r["seed"] == str(seed)]
        if not mine:
            return None
        last = max(int(r["generation"]) for r in mine)
        at = min((r for r in mine if int(r["generation"]) == last), key=lambda r: abs(float(r["t"]) - t))
        out.append(float(at["coverage"]))
    return out


def cell_row(folder: Path, name: str, algo: str, env: str, key: str | None = None) -> dict[str, Any]:
    """One cell's line of the report, from its summary.json (and metrics.csv)."""
    s = qio.read_json(folder / "summary.json")
    row = {
        "cell": name, "algo": algo, "key": key or algo, "env": env, "folder": folder.name, "seeds": s["seeds"],
        "budget": s.get("budget"),
        "coverage": {**_mean_std(s["coverage"], 4), "per_seed": s["coverage"]},
        "max_reward": {area: {**_mean_std(v, 6), "per_seed": v} for area, v in s["max_reward"].items()},
        "max_reward_archived": {area: {**_mean_std(v, 6), "per_seed": v}
                                for area, v in s.get("max_reward_archived", {}).items()},
        # SERENE's split (exploration, exploitation of each area) where it has one, else the
        # share of the evaluations rewarded in each area.
        "budget_split": {part: _mean_std(v, 4) for part, v in
                         (s.get("exploitation_split") or s.get("budget_split", {})).items()},
        "evaluations": s["evaluations"],
        "wall_seconds": s["wall_seconds"], "compile_seconds": s["compile_seconds"],
        "device": s["device"], "n_devices": s["n_devices"], "process_index": s.get("process_index", 0),
        "commit": s.get("commit"),
    }
    archive_cov = metric_values(folder, "archive_coverage")
    if archive_cov is not None:
        row["archive_coverage"] = {**_mean_std(archive_cov, 4), "per_seed": archive_cov}
    if "learned_gt_correlation" in s:
        row["learned_gt_correlation"] = {**_mean_std(s["learned_gt_correlation"], 4),
                                         "per_seed": s["learned_gt_correlation"]}
    return row


def curves(folder: Path) -> dict[str, np.ndarray]:
    """A cell's metrics along the run, from metrics.csv: {"evaluations": (T,) mean over seeds,
    column: (seeds, T)} for coverage, archive_coverage and the max reward columns."""
    per_seed: dict[str, list[dict[str, str]]] = {}
    with open(folder / "metrics.csv", newline="") as f:
        for row in csv.DictReader(f):
            per_seed.setdefault(row["seed"], []).append(row)
    seeds = list(per_seed.values())
    length = min(len(r) for r in seeds)
    cols = [c for c in seeds[0][0] if c == "coverage" or c == "archive_coverage" or c.startswith("max_reward")]
    out = {"evaluations": np.asarray([[float(r["evaluations"]) for r in rows[:length]] for rows in seeds]).mean(0)}
    for c in cols:
        out[c] = np.asarray([[float(r[c]) for r in rows[:length]] for rows in seeds])
    return out


def _pm(x: dict[str, float] | None, digits: int) -> str:
    return "–" if x is None else f"{x['mean']:.{digits}f} ± {x['std']:.{digits}f}"


# --------------------------------------------------------------------------------------------
# Claims and published numbers


def _min_p(n_a: int, n_b: int) -> float:
    """The smallest two-sided p-value a Mann–Whitney U test of samples of these sizes can give
    (no ties: every a above every b)."""
    return 2.0 / math.comb(n_a + n_b, n_a) if n_a and n_b else 1.0


def test_claim(claim: dict[str, Any], samples: dict[tuple[str, str], list[float] | None]) -> dict[str, Any]:
    """A claim's comparisons and verdict from per-seed samples {(env, key): values or None}.
    "greater"/"less": every comparison significant (Holm over the claim's comparisons) in the
    claimed direction; "similar": every mean within `tolerance` (relative) of the other's.
    Not testable: a cell missing, or too few seeds for the corrected test to reach ALPHA."""
    env_list = [claim["env"]] if isinstance(claim["env"], str) else list(claim["env"])
    b_list = [claim["b"]] if isinstance(claim["b"], str) else list(claim["b"])
    result: dict[str, Any] = {"id": claim["id"], "text": claim["text"], "kind": claim["kind"],
                              "metric": claim["metric"], "thesis": claim.get("thesis", ""), "comparisons": []}
    # The claim is tested on the environments whose cells all ran; the others are named.
    ran = [env for env in env_list if all(samples.get((env, k)) is not None for k in [claim["a"], *b_list])]
    skipped = [env for env in env_list if env not in ran]
    result["envs_tested"], result["envs_not_run"] = ran, skipped
    note = f" (not run: {', '.join(skipped)})" if skipped and ran else ""
    if not ran:
        result.update(verdict="not testable at this scale", why=f"no cell run on {', '.join(skipped)}")
        return result
    pairs = [(env, claim["a"], b) for env in ran for b in b_list]
    flat = [(samples[(env, a)], samples[(env, b)]) for env, a, b in pairs]
    if all(len(set(va) | set(vb)) == 1 for va, vb in flat):
        result.update(verdict="not testable at this scale",
                      why=f"every seed of every cell gives {flat[0][0][0]:g}: nothing to compare{note}")
        return result
    raw = [stats.mann_whitney(samples[(env, a)], samples[(env, b)]) for env, a, b in pairs]
    adjusted = stats.holm([p for _, p in raw])
    for (env, a, b), (u, p), q in zip(pairs, raw, adjusted):
        va, vb = samples[(env, a)], samples[(env, b)]
        result["comparisons"].append({"env": env, "a": a, "b": b, "mean_a": float(np.mean(va)),
                                      "mean_b": float(np.mean(vb)), "n_a": len(va), "n_b": len(vb),
                                      "u": u, "p": p, "p_holm": q})
    comps = result["comparisons"]
    if claim["kind"] == "similar":
        tol = float(claim.get("tolerance", SIMILAR_TOLERANCE))
        rel = [abs(c["mean_a"] - c["mean_b"]) / max(abs(c["mean_b"]), 1e-12) for c in comps]
        ok = all(r <= tol for r in rel)
        result.update(verdict="holds" if ok else "does not hold",
                      why=f"relative difference of the means {', '.join(f'{r:.1%}' for r in rel)} "
                          f"({'all' if ok else 'not all'} within {tol:.0%}){note}")
        return result
    m = len(comps)
    reachable = max(m * _min_p(c["n_a"], c["n_b"]) for c in comps)
    sign = 1 if claim["kind"] == "greater" else -1
    right = [sign * (c["mean_a"] - c["mean_b"]) > 0 for c in comps]
    significant = [c["p_holm"] < ALPHA for c in comps]
    if all(r and s for r, s in zip(right, significant)):
        result.update(verdict="holds", why=f"every comparison in the claimed direction, Holm p < {ALPHA}")
    elif any(s and not r for r, s in zip(right, significant)):
        result.update(verdict="does not hold", why="a significant difference in the opposite direction")
    elif reachable >= ALPHA:
        direction = "all" if all(right) else f"{sum(right)} of {m}"
        result.update(verdict="not testable at this scale",
                      why=f"with these seeds the smallest reachable Holm p is {reachable:.3g} >= {ALPHA} "
                          f"(means in the claimed direction: {direction})")
    else:
        result.update(verdict="does not hold",
                      why=f"{sum(r and s for r, s in zip(right, significant))} of {m} comparisons significant "
                          f"in the claimed direction, {sum(right)} of {m} means in it")
    result["why"] += note
    return result


def _samples(rows: list[dict], out: Path, metrics: set[str]) -> dict[str, dict[tuple[str, str], list[float] | None]]:
    found: dict[str, dict[tuple[str, str], list[float] | None]] = {}
    for metric in metrics:
        found[metric] = {(r["env"], r["key"]): metric_values(out / r["folder"], metric) for r in rows}
    return found


def published_rows(spec_raw: dict, rows: list[dict], samples) -> list[dict[str, Any]]:
    """The thesis's numbers beside ours: one row per published value."""
    out = []
    for pub in spec_raw.get("published", []):
        envs_ = [pub["env"]] if isinstance(pub["env"], str) else pub["env"]
        for env in envs_:
            for key, value in pub["values"].items():
                ours = samples[pub["metric"]].get((env, key))
                out.append({"env": env, "algo": key, "metric": pub["metric"], "thesis": value,
                            "source": pub.get("source", ""),
                            "ours": None if ours is None else _mean_std(ours, 4), "n": 0 if ours is None else len(ours)})
    return out


# --------------------------------------------------------------------------------------------
# Markdown and figures


def _scale_line(report: dict) -> str:
    sc = report.get("scale") or {}
    if not sc:
        return f"Budget {report['budget']} evaluations per seed, seeds {report['seeds']}."
    parts = [f"{sc['seeds']} seed(s) per cell (the spec: {sc['spec_seeds']})",
             f"budgets x {sc['budget_scale']:g} of the spec's"]
    if sc.get("only"):
        parts.append(f"{sc['cells']} of the spec's {sc['spec_cells']} cells (--only {','.join(sc['only'])})")
    full = sc["seeds"] >= sc["spec_seeds"] and sc["budget_scale"] >= 1 and not sc.get("only")
    return ("**Scale: the spec's, in full** — " if full else "**Scale: reduced** — ") + "; ".join(parts) + "."


def markdown(report: dict[str, Any]) -> str:
    """report.md: scale, published numbers, claims, then a section per environment."""
    rows = report["cells"]
    devices = sorted({f"{r['n_devices']} x {r['device']}" for r in rows})
    commits = sorted({str(r.get("commit")) for r in rows})
    lines = [f"# {report.get('title') or 'Experiment ' + report['spec']}", "",
             _scale_line(report), "",
             f"Spec `{report['spec']}`; {len(rows)} cells on {', '.join(devices)}; commit(s) {', '.join(commits)}; "
             f"{report['process_count']} process(es). Values are mean ± std over the seeds (population std); "
             f"tests are two-sided Mann–Whitney U with Holm–Bonferroni correction over each claim's comparisons, "
             f"at level {ALPHA}.", ""]
    notes = (report.get("spec_fields") or {}).get("notes", [])
    if notes:
        lines += ["## Read first", ""] + [f"- {n}" for n in notes] + [""]
    if report.get("published"):
        lines += ["## The thesis's numbers beside ours", "",
                  "| env | algorithm | metric | thesis | ours | seeds | source |", "|---|---|---|---|---|---|---|"]
        for p in report["published"]:
            lines.append(f"| {p['env']} | {p['algo']} | {p['metric']} | {p['thesis']:g} | {_pm(p['ours'], 2)} | "
                         f"{p['n']} | {p['source']} |")
        lines.append("")
    if report.get("claims"):
        lines += ["## Claims of the thesis, tested", "",
                  "Verdicts: **holds** — every comparison significant in the claimed direction; **does not "
                  "hold** — the test could reach the level, but our data do not show the claimed difference "
                  "(or show the opposite; at a reduced scale that is a missing confirmation, not a refutation); "
                  "**not testable at this scale** — too few seeds for any p-value below the level after the "
                  "correction, no cell run, or every seed giving the same value. A claim over several "
                  "environments is tested on those that ran. \"similar\": the means within the tolerance.", "",
                  "| claim | metric | thesis | verdict | why |", "|---|---|---|---|---|"]
        for c in report["claims"]:
            lines.append(f"| {c['text']} (`{c['id']}`) | {c['metric']} | {c['thesis']} | **{c['verdict']}** | "
                         f"{c['why']} |")
        lines += ["", "Comparisons:", "", "| claim | env | a | b | mean a | mean b | U | p | p (Holm) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for c in report["claims"]:
            for k in c["comparisons"]:
                lines.append(f"| `{c['id']}` | {k['env']} | {k['a']} | {k['b']} | {k['mean_a']:.3g} | "
                             f"{k['mean_b']:.3g} | {k['u']:g} | {k['p']:.3g} | {k['p_holm']:.3g} |")
        lines.append("")
    for env in dict.fromkeys(r["env"] for r in rows):
        mine = [r for r in rows if r["env"] == env]
        areas = sorted({a for r in mine for a in r["max_reward"]})
        has_archive = any("archive_coverage" in r for r in mine)
        has_corr = any("learned_gt_correlation" in r for r in mine)
        head = ["cell", "seeds", "budget", "coverage (%)"] + (["archive coverage (%)"] if has_archive else []) + \
               [f"max reward {a} (all / archived)" for a in areas] + ["budget split"] + \
               (["learned–GT corr."] if has_corr else []) + ["wall (s)", "device", "commit"]
        lines += [f"## {env}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in mine:
            cells = [r["cell"], str(len(r["seeds"])), str(r["budget"]), _pm(r["coverage"], 2)]
            if has_archive:
                cells.append(_pm(r.get("archive_coverage"), 2))
            for a in areas:
                cells.append(f"{_pm(r['max_reward'].get(a), 3)} / {_pm(r['max_reward_archived'].get(a), 3)}")
            split = r.get("budget_split", {})
            cells.append(" / ".join(f"{k}: {v['mean']:.3f}" for k, v in split.items() if k != "none") or "–")
            if has_corr:
                cells.append(_pm(r.get("learned_gt_correlation"), 3))
            cells += [f"{r['wall_seconds']:.0f}", f"{r['n_devices']} x {r['device']}", str(r.get("commit"))]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        for fig in report.get("figures", {}).get(env, []):
            lines += [f"![{env}: {fig}]({fig})", ""]
    return "\n".join(lines)


def _figures(out: Path, report: dict[str, Any], cell_envs: dict[str, Any]) -> dict[str, list[str]]:
    """The per-environment PNGs: curves, budget split, archives, time coverage."""
    from qdjax import plots as qplots

    figures: dict[str, list[str]] = {}
    for env in dict.fromkeys(r["env"] for r in report["cells"]):
        mine = [r for r in report["cells"] if r["env"] == env]
        stem = env.replace("/", "_")
        cell_curves = {r["cell"]: curves(out / r["folder"]) for r in mine}
        qplots.save_experiment_curves(out / f"{stem}_curves.png", cell_curves,
                                      {r["cell"]: r["budget_split"] for r in mine}, f"{env}: {_short_scale(report)}")
        names = [f"{stem}_curves.png"]
        archives = {}
        for r in mine:
            path = out / r["folder"] / f"archive_seed{r['seeds'][0]}.npz"
            if path.exists():
                with np.load(path) as a:
                    archives[r["cell"]] = (np.asarray(a["point"]), np.asarray(a["reward"]))
        if archives and cell_envs.get(env) is not None:
            qplots.save_archives_side_by_side(out / f"{stem}_archives.png", cell_envs[env], archives,
                                              f"{env}: final archive of each cell's first seed")
            names.append(f"{stem}_archives.png")
        tc = {r["cell"]: out / r["folder"] / "time_coverage.csv" for r in mine}
        tc = {k: v for k, v in tc.items() if v.exists() and v.stat().st_size > 40}
        if tc:
            qplots.save_time_coverage_cells(out / f"{stem}_time_coverage.png", tc,
                                            f"{env}: coverage along the trajectory, last recorded generation")
            names.append(f"{stem}_time_coverage.png")
        figures[env] = names
    return figures


def _short_scale(report: dict) -> str:
    sc = report.get("scale") or {}
    if not sc:
        return f"{len(report['seeds'])} seed(s)"
    return f"{sc['seeds']} of {sc['spec_seeds']} seeds, budgets x {sc['budget_scale']:g}"


def spec_name(path: Path) -> str:
    """How a report names its spec: thesis:<chapter> for a shipped one, else its path."""
    from qdjax import spec as spec_lib

    shipped = {p.resolve(): name for name, p in spec_lib.thesis_specs().items()}
    name = shipped.get(Path(path).resolve())
    return f"{spec_lib.THESIS_PREFIX}{name}" if name else str(path)


def write_report(out: Path, spec, process_count: int, plots: bool = True) -> dict[str, Any]:
    """Write out/report.json, report.md and (with plots) the PNGs for every cell of `spec` (a
    `qdjax.spec.Spec`); returns the report."""
    out = Path(out)
    rows = [cell_row(out / c.name, c.name, c.algo, c.env, c.key) for c in spec.cells]
    raw = spec.raw
    metrics = {spec.metric} | {c["metric"] for c in raw.get("claims", [])} | \
              {p["metric"] for p in raw.get("published", [])}
    samples = _samples(rows, out, metrics)
    report = {
        "spec": spec_name(spec.path), "title": raw.get("title", ""), "chapter": raw.get("chapter", ""),
        "spec_fields": raw, "budget": spec.budget, "seeds": list(spec.seeds), "scale": spec.scale,
        "metric": spec.metric, "process_count": process_count, "cells": rows,
        "published": published_rows(raw, rows, samples),
        "claims": [test_claim(c, samples[c["metric"]]) for c in raw.get("claims", [])],
    }
    files = ["report.json", "report.md"]
    if plots:
        import envs

        cell_envs = {}
        for c in spec.cells:
            if c.env not in cell_envs:
                try:
                    _, env_params = c.split()
                    cell_envs[c.env] = envs.make_env(c.env, **env_params)
                except Exception:  # noqa: BLE001 - an env that cannot be built here (no mujoco) gets no background
                    cell_envs[c.env] = None
        report["figures"] = _figures(out, report, cell_envs)
        files += [f for names in report["figures"].values() for f in names]
    report["files"] = files
    qio.write_bytes(out / "report.md", markdown(report).encode())
    qio.write_json(out / "report.json", report)  # last: its presence means the report is complete
    return report


def record_experiment(out: Path, spec, process_count: int) -> None:
    """out/experiment.json: what `rewrite` needs to rebuild the report from the folders alone."""
    qio.write_json(Path(out) / EXPERIMENT_FILE, {"spec": str(spec.path), "raw": spec.raw, "scale": spec.scale,
                                                 "seeds": list(spec.seeds), "cells": [c.name for c in spec.cells],
                                                 "process_count": process_count})


def rewrite(out: str | Path, plots: bool = True, spec_path: str | Path | None = None) -> dict[str, Any]:
    """Rebuild the report of the experiment in `out` from experiment.json and the cells' folders.
    With `spec_path`, the claims, published numbers, notes and title come from that spec (a newer
    version of the one the cells ran, e.g. `thesis:serene`), which must give the same cells at
    the recorded scale: same folders, algorithms, environments, settings and budgets."""
    from qdjax import spec as spec_lib

    out = Path(out)
    path = out / EXPERIMENT_FILE
    if not path.exists():
        raise ValueError(f"{out} holds no {EXPERIMENT_FILE}: not an experiment folder (written by qdjax experiment)")
    rec = qio.read_json(path)
    spec = spec_lib.from_record(rec)
    if spec_path is not None:
        newer = spec_lib.from_record({**rec, "spec": str(spec_lib.resolve_path(spec_path)),
                                      "raw": spec_lib.read(spec_path)})
        same = lambda s: [(c.name, c.algo, c.env, c.settings, c.budget) for c in s.cells]  # noqa: E731
        if same(newer) != same(spec):
            raise ValueError(f"{spec_path} does not give the cells that ran in {out} (at the recorded scale): "
                             "its report would not describe these runs")
        spec = newer
    missing = [c.name for c in spec.cells if not (out / c.name / "summary.json").exists()]
    if missing:
        raise ValueError(f"{len(missing)} cell(s) of {out} have no summary.json yet: {', '.join(missing)} "
                         "(unfinished: rerun the experiment with --resume)")
    return write_report(out, spec, int(rec.get("process_count", 1)), plots=plots)
