"""Seeds across devices, checked on 4 forced CPU devices (run by tests/test_sharding.py).

  XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu python tests/sharding_check.py OUT

Runs NS and SERENE on Point2D for 6 seeds on 4 devices (2 per device, 2 padding slots) through
`run_to_dir`, and compares every array of the final checkpoint (the whole search state and the
metrics history, per seed) with runs on 1 device: the same seeds in pairs (the per-device batch
of the 4-device run) and each seed alone. Then interrupts a 4-device run mid-way, resumes it on 1
device (and a 1-device run on 4 devices) and compares it with the uninterrupted one. Writes OUT/report.json: per comparison, the
arrays that differ (none means bitwise equal) and the largest difference; the test asserts.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
import qdjax  # noqa: E402
import qdjax.run  # noqa: E402
from qdjax import checkpoint  # noqa: E402

SEEDS = list(range(6))
RUNS = {  # name -> (budget, settings): tiny, and SERENE's chunks small enough that emitters run
    "ns": (200, {"generation.population": 10}),
    "serene": (1000, {"generation.population": 10, "scheduler.chunk_size": 100}),
}


def state_arrays(state) -> dict[str, np.ndarray]:
    """{path: array} as a checkpoint stores the state (keys as their data)."""
    return {p: np.asarray(jax.random.key_data(x) if checkpoint._is_key(x) else x) for p, x in checkpoint._paths(state)}


def saved(out: Path) -> tuple[dict, dict]:
    with np.load(out / "checkpoint.npz") as c:
        return ({k[len("state/"):]: c[k] for k in c.files if k.startswith("state/")},
                {k[len("history/"):]: c[k] for k in c.files if k.startswith("history/")})


def compare(big_state, big_hist, rows, small_state, small_hist) -> dict:
    """Seeds `rows` of a run against a run of just those seeds: every state array, and the
    history (the shorter run stops earlier: its steps are a prefix, and the longer run's later
    rows repeat its final values, since a seed's steps after its budget change nothing)."""
    differ, worst = [], 0.0
    for name, small in small_state.items():
        big = big_state[name][rows]
        if not np.array_equal(big, small):
            differ.append(f"state{name}")
            if np.issubdtype(small.dtype, np.floating):
                both = np.isfinite(big) & np.isfinite(small)
                worst = max(worst, float(np.abs(big[both] - small[both]).max(initial=0.0)))
    n = next(iter(small_hist.values())).shape[1]
    for name, small in small_hist.items():
        big = big_hist[name][rows]
        same = np.array_equal(big[:, :n], small) and np.array_equal(big[:, n:], np.repeat(small[:, -1:], big.shape[1] - n, 1))
        if not same:
            differ.append(f"history/{name}")
            if np.issubdtype(small.dtype, np.floating):
                worst = max(worst, float(np.abs(big[:, :n] - small).max()))
    return {"differ": differ, "max_abs_difference": worst}


def one_device_run(algo, seeds) -> tuple[dict, dict]:
    state, history, _ = qdjax.run.run_search(algo, seeds, devices=1)
    return state_arrays(state), history.arrays


def main(out: Path) -> dict:
    assert len(jax.devices()) == 4, jax.devices()
    env = envs.make_env("point2d")
    report: dict = {"devices": [str(d) for d in jax.devices()]}
    for name, (budget, settings) in RUNS.items():
        folder = out / f"{name}_4"
        summary = qdjax.run.run_to_dir(name, "point2d", budget, SEEDS, folder, settings=settings, progress=False,
                                       plots=False, devices=4)
        big_state, big_hist = saved(folder)
        algo = qdjax.algorithms.build(name, env, budget, settings)
        r = report[name] = {
            "summary_seeds": summary["seeds"], "n_devices": summary["n_devices"],
            "archive_files": sorted(p.name for p in folder.glob("*_seed*.npz")),
            "metrics_rows": len((folder / "metrics.csv").read_text().strip().splitlines()) - 1,
            "steps": int(big_hist["evaluations"].shape[1] - 1),
            "checkpoint_seeds": sorted({int(v.shape[0]) for v in (*big_state.values(), *big_hist.values())}),
            "emitters_created": big_hist.get("emitters_created", np.zeros((6, 1)))[:, -1].tolist(),
        }
        r["pairs"] = [compare(big_state, big_hist, [i, i + 1], *one_device_run(algo, [i, i + 1]))
                      for i in range(0, len(SEEDS), 2)]
        r["singles"] = [compare(big_state, big_hist, [i], *one_device_run(algo, [i])) for i in SEEDS]

    # A 4-device run stopped in its third chunk (its checkpoint has two), resumed on 1 device,
    # and a 1-device one resumed on 4, against an uninterrupted 4-device run.
    budget, settings = RUNS["ns"]
    args = dict(settings=settings, progress=False, plots=False, chunk_steps=1, checkpoint_seconds=0.0)
    calls, real_extend = {"n": 0}, qdjax.run.History.extend

    def stop_in_third_chunk(self, metrics, n):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real_extend(self, metrics, n)

    def interrupted_then_resumed(folder: Path, first: int, then: int) -> dict:
        calls["n"] = 0
        qdjax.run.History.extend = stop_in_third_chunk
        try:
            qdjax.run.run_to_dir("ns", "point2d", budget, SEEDS, folder, devices=first, **args)
        except KeyboardInterrupt:
            pass
        finally:
            qdjax.run.History.extend = real_extend
        _, partial = saved(folder)
        summary = qdjax.run.run_to_dir("ns", "point2d", budget, SEEDS, folder, resume=True, devices=then, **args)
        (rs, rh), (ws, wh) = saved(folder), saved(out / "whole")
        r = {"checkpointed_steps": int(partial["evaluations"].shape[1] - 1), "n_devices": summary["n_devices"],
             "steps": int(wh["evaluations"].shape[1] - 1), **compare(ws, wh, SEEDS, rs, rh),
             "same_files": sorted(p.name for p in folder.glob("*_seed*.npz"))
             == sorted(p.name for p in (out / "whole").glob("*_seed*.npz"))}
        for f in (out / "whole").glob("*_seed*.npz"):
            with np.load(f) as a, np.load(folder / f.name) as b:
                if sorted(a.files) != sorted(b.files) or not all(np.array_equal(a[k], b[k]) for k in a.files):
                    r["differ"].append(f.name)
        return r

    qdjax.run.run_to_dir("ns", "point2d", budget, SEEDS, out / "whole", devices=4, **args)
    report["resume"] = interrupted_then_resumed(out / "resumed", 4, 1)
    # The other way: a 1-device checkpoint padded and sharded again on 4 devices.
    report["resume_on_4"] = interrupted_then_resumed(out / "resumed_on_4", 1, 4)
    return report


if __name__ == "__main__":
    target = Path(sys.argv[1])
    cache = os.environ.get("QDJAX_CHECK_CACHE")
    if cache:  # the test suite's persistent compilation cache: a rerun loads the programs
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    target.mkdir(parents=True, exist_ok=True)
    result = main(target)
    (target / "report.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
