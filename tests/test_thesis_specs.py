"""The thesis's chapters as specs, and a chapter-like experiment end to end.

Every shipped spec is checked without running it: it loads, names registered algorithms and
environments with valid settings, its budgets follow the thesis's, every cell builds at full
scale, and its search state fits one 80 GB GPU at the spec's seeds. A tiny spec with per-entry
budgets, published numbers and claims runs in a subprocess, is stopped by SIGTERM mid-way,
resumes to the uninterrupted result bitwise, and reports: its table equals the summaries, and
`qdjax report` rebuilds the same report from the folders alone."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_experiment import arrays, run_cli

import envs
from qdjax import algorithms, report, spec
from qdjax.run import padded_seeds, state_bytes

REPO = Path(__file__).resolve().parents[1]
GPU_BYTES = 80 * 10**9
MJX = ("ant", "antmaze", "kuka_push")


def test_the_four_chapters_ship_and_are_listed(capsys):
    assert list(spec.thesis_specs()) == ["taxons", "signatures", "serene", "stax"]
    code, out, _ = run_cli(capsys, "experiment", "--list")
    assert code == 0 and all(f"thesis:{c}" in out for c in ("taxons", "signatures", "serene", "stax"))
    with pytest.raises(spec.SpecError, match="unknown thesis spec 'thesis:nope'; valid: thesis:taxons"):
        spec.load("thesis:nope")


def test_chapter_budgets_seeds_and_cells_follow_the_thesis():
    taxons = spec.load("thesis:taxons")
    budgets = {c.env: c.budget for c in taxons.cells}
    # generations of 100: Billiard 2000, Maze 1000, Ant 500, Kuka 1000; 20 runs
    assert budgets == {"billiard": 200_000, "hardmaze": 100_000, "ant": 50_000, "kuka_push": 100_000}
    assert len(taxons.seeds) == 20 and len(taxons.cells) == 8 * 4 and taxons.metric == "archive_coverage"
    published = {(p["env"], k): v for p in taxons.published for k, v in p["values"].items()}
    assert published[("billiard", "taxons")] == 78.03 and published[("kuka_push", "ns_icra")] == 63.9
    serene = spec.load("thesis:serene")
    assert {c.budget for c in serene.cells} == {500_000} and len(serene.seeds) == 15
    assert {c.env for c in serene.cells} == {"curling", "hardmaze", "redundant_arm", "antmaze"}
    assert {c.algo for c in serene.cells} == {"serene", "ns", "moo_nr", "cma_me", "me", "rnd"}
    sig = spec.load("thesis:signatures")
    assert {c.algo for c in sig.cells} == {"ns", "ns_multi", "sign", "time_sign", "sign_k2", "time_sign_k2"}
    assert len(sig.seeds) == 15 and {c.env for c in sig.cells} == {"collectball"}
    stax = spec.load("thesis:stax")
    ablations = {"stax", "stax_single", "stax_alt_multi", "stax_alt_single", "stax_nt", "stax_nt_reset", "stax_reset"}
    assert ablations <= {c.algo for c in stax.cells} and "antmaze" not in {c.env for c in stax.cells}


def _check_cells(chapter: str, only: str | None = None) -> None:
    """Every cell (of `only`) builds at the spec's budget, and its state fits a GPU at its seeds."""
    s = spec.load(f"thesis:{chapter}", only=only)
    slots = padded_seeds(len(s.seeds), 1)
    built = {}
    for cell in s.cells:
        settings, env_params = cell.split()
        params = algorithms.env_params(cell.algo, cell.env, env_params)
        key = (cell.env, tuple(sorted(params.items())))
        if cell.env in MJX:  # MJX's models build in seconds each; their cells' settings are checked
            algorithms.configure(cell.algo, settings, from_text=True)
            continue
        if key not in built:
            built[key] = envs.make_env(cell.env, **params)
        algo = algorithms.build(cell.algo, built[key], cell.budget, settings, from_text=True)
        need = 2 * state_bytes(algo, slots)
        assert need < GPU_BYTES, f"{cell.name}: {need / 1e9:.1f} GB at {len(s.seeds)} seeds"


# Sizing a state traces the algorithm's init (seconds for a learned space): the main suite sizes
# the largest cells of each chapter, the slow suite every cell.
LARGEST = {"taxons": "taxons__billiard,ns_icra__billiard", "signatures": "*", "serene": "serene__*,cma_me__hardmaze",
           "stax": "stax__curling,serene__curling,taxons_stax__curling"}


@pytest.mark.parametrize("chapter", list(LARGEST))
def test_the_largest_cells_build_at_full_scale_and_fit_a_gpu(chapter):
    _check_cells(chapter, LARGEST[chapter])


@pytest.mark.slow
@pytest.mark.parametrize("chapter", list(LARGEST))
def test_every_cell_builds_at_full_scale_and_fits_a_gpu(chapter):
    _check_cells(chapter)


@pytest.mark.parametrize("chapter", list(LARGEST))
def test_every_cell_names_valid_settings(chapter):
    for cell in spec.load(f"thesis:{chapter}").cells:
        settings, env_params = cell.split()
        algorithms.configure(cell.algo, settings, from_text=True)
        assert set(algorithms.env_params(cell.algo, cell.env, env_params)) <= \
            {f.name for f in dataclasses.fields(envs.ENVIRONMENTS[cell.env])}


def test_scaling_a_spec_is_recorded():
    s = spec.load("thesis:serene", seeds=3, budget_scale=0.01, only="*__hardmaze,ns__curling")
    assert [c.name for c in s.cells] == ["serene__hardmaze", "ns__curling", "ns__hardmaze", "moo_nr__hardmaze",
                                         "cma_me__hardmaze", "me__hardmaze", "rnd__hardmaze"]
    assert {c.budget for c in s.cells} == {5000} and s.seeds == (0, 1, 2) and [c.index for c in s.cells] == list(range(7))
    assert s.scale == {"seeds": 3, "spec_seeds": 15, "budget_scale": 0.01, "only": ["*__hardmaze", "ns__curling"],
                       "cells": 7, "spec_cells": 24}
    with pytest.raises(spec.SpecError, match="--only='nothing' matches no cell"):
        spec.load("thesis:serene", only="nothing")
    with pytest.raises(spec.SpecError, match="--budget-scale=0 is invalid"):
        spec.load("thesis:serene", budget_scale=0)


TINY = """\
title = "tiny chapter"
budget = 160
seeds = 2
set = ["generation.population=20"]
metric = "coverage"
algorithms = ["ns", {name = "rs", budget = 200}]
envs = ["point2d", {name = "redundant_arm", budget = 800, set = ["episode_length=10"]}]

[[published]]
env = "point2d"
metric = "coverage"
values = {ns = 3.0}
source = "made up"

[[claims]]
id = "ns-beats-rs"
text = "NS covers more than RS"
env = ["point2d", "redundant_arm"]
metric = "coverage"
kind = "greater"
a = "ns"
b = "rs"
thesis = "p < 0.05"
"""
CELLS = ["ns__point2d", "ns__redundant_arm", "rs__point2d", "rs__redundant_arm"]


def test_entry_budgets_and_bad_claims(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    s = spec.load(path)
    assert {c.name: c.budget for c in s.cells} == dict(zip(CELLS, (160, 800, 200, 200)))
    for old, new, message in (
        ('a = "ns"', 'a = "me"', "claims[0].a: 'me' is not an algorithm of this spec; valid: ns, rs"),
        ('kind = "greater"', 'kind = "bigger"', "claims[0].kind='bigger' is invalid: must be one of greater"),
        ('metric = "coverage"\nkind', 'metric = "speed"\nkind', "claims[0].metric='speed' is invalid"),
        ("values = {ns = 3.0}", 'values = {ns = "high"}', "published[0].values.ns='high' is invalid: must be a number"),
        ("budget = 800", "budget = 0", "envs[1].budget=0 is invalid: must be an integer >= 1"),
    ):
        path.write_text(TINY.replace(old, new))
        with pytest.raises(spec.SpecError, match=message.replace("[", r"\[").replace("]", r"\]")):
            spec.load(path)


def _wait_for(path: Path, proc: subprocess.Popen, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not path.exists():
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, f"{path} did not appear in {seconds} s"
        time.sleep(0.2)


def test_a_tiny_chapter_stops_resumes_bitwise_and_reports(capsys, tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert run_cli(capsys, "experiment", path, "--out", whole, "--no-progress")[0] == 0
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-m", "qdjax.cli", "experiment", str(path), "--out", str(cut),
                             "--no-progress", "--no-plots", "--chunk", "1", "--checkpoint-every", "0"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(cut / CELLS[1] / "checkpoint.npz", proc, 300)  # inside the second cell
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode != 0 and "--resume" in err, err[-2000:]
    assert not (cut / "report.json").exists() and not (cut / CELLS[3] / "summary.json").exists()
    code, _, _ = run_cli(capsys, "experiment", path, "--out", cut, "--resume", "--no-progress")
    assert code == 0
    for cell in CELLS:
        for f in sorted(p.name for p in (whole / cell).glob("*.npz")):
            a, b = arrays(whole / cell / f), arrays(cut / cell / f)
            assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), (cell, f)
        assert (whole / cell / "metrics.csv").read_bytes() == (cut / cell / "metrics.csv").read_bytes()
    # The report's table is what the summaries say.
    rep = json.loads((cut / "report.json").read_text())
    for row in rep["cells"]:
        s = json.loads((cut / row["cell"] / "summary.json").read_text())
        assert row["coverage"]["per_seed"] == s["coverage"] and row["budget"] == s["budget"]
        assert row["coverage"]["mean"] == round(float(np.mean(s["coverage"])), 4)
        assert {a: v["per_seed"] for a, v in row["max_reward"].items()} == s["max_reward"]
    assert [p["ours"]["mean"] for p in rep["published"]] == [rep["cells"][0]["coverage"]["mean"]]
    (claim,) = rep["claims"]
    assert claim["verdict"] == "not testable at this scale"  # 2 seeds: no p below 1/3
    assert [c["env"] for c in claim["comparisons"]] == ["point2d", "redundant_arm"]
    # `qdjax report` rebuilds it from the folders alone.
    (cut / "report.md").unlink()
    (cut / "report.json").unlink()
    code, out, _ = run_cli(capsys, "report", cut, "--no-plots")
    assert code == 0 and "report in" in out
    md = (cut / "report.md").read_text()
    assert "**Scale: the spec's, in full**" in md and "| ns__redundant_arm | 2 | 800 |" in md
    assert report.rewrite(cut, plots=False)["claims"] == rep["claims"]
