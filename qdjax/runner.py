"""Running a search for many seeds at once: the compiled program, its history, interruptions.

The search is compiled once: `vmap` over seeds of a `lax.scan` over a chunk of steps; the host
only loops over chunks to collect metrics (`History`), report progress and checkpoint.
Compilation runs in a worker thread so that the main thread can report it ("compiling stax for
curling... 41 s") and react to SIGINT / SIGTERM at once (`Interrupts`): during compilation there
is nothing to save and the process exits; during the run the current chunk finishes, the caller
checkpoints, and `Stopped` tells it why.
"""
from __future__ import annotations

import dataclasses
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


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
    return f"cpu: {model} ({os.cpu_count()} cores)"


@dataclasses.dataclass
class History:
    """Per-seed metrics after init (step 0) and after every step: {name: (S, steps + 1, ...)}."""

    arrays: dict[str, np.ndarray]

    @classmethod
    def from_metrics(cls, metrics) -> History:
        return cls({k: np.asarray(v)[:, None] for k, v in metrics.items()})

    def extend(self, metrics, n: int) -> History:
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


class Stopped(Exception):
    """A run stopped by a signal at a chunk boundary (the caller has checkpointed)."""

    def __init__(self, signum: int, evaluations: int):
        self.signum, self.evaluations = signum, evaluations
        super().__init__(f"stopped by {signal.Signals(signum).name} at {evaluations} evaluations")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class Interrupts:
    """SIGINT and SIGTERM while a run is on: while `compiling`, print `compile_message` and exit
    at once (nothing to save yet); otherwise remember the signal (`received`) for the run loop
    to stop at the next chunk boundary. A second signal exits at once. Installed only in the
    main thread (signals are delivered there)."""

    def __init__(self, compile_message: str = "interrupted while compiling: nothing was run"):
        self.compile_message, self.compiling, self.received = compile_message, False, None
        self._previous = {}

    def _handle(self, signum, frame):
        if self.compiling or self.received is not None:
            print(f"\nqdjax: {self.compile_message if self.compiling else 'interrupted again: exiting now'}",
                  file=sys.stderr, flush=True)
            os._exit(128 + signum)
        self.received = signum
        print(f"\nqdjax: {signal.Signals(signum).name} received: stopping after the current chunk "
              "(a checkpoint will be saved)", file=sys.stderr, flush=True)

    def __enter__(self) -> Interrupts:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _in_thread(work: Callable, on_wait: Callable[[float], None] | None = None, tick: float = 0.25):
    """Run `work()` in a worker thread while the main thread waits (and can take signals)."""
    box = {}

    def target():
        try:
            box["value"] = work()
        except BaseException as e:  # re-raised in the main thread
            box["error"] = e

    thread = threading.Thread(target=target, daemon=True)
    start = time.perf_counter()
    thread.start()
    while thread.is_alive():
        thread.join(tick)
        if on_wait is not None:
            on_wait(time.perf_counter() - start)
    if "error" in box:
        raise box["error"]
    return box["value"]


class Runner:
    """Compiled init / metrics / chunk functions for one algorithm over a fixed set of seeds."""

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

    def state_shapes(self):
        """The shapes and dtypes of the state `init` returns (nothing is computed)."""
        return jax.eval_shape(self._init, self.keys())

    def compile(self, on_wait: Callable[[float], None] | None = None) -> None:
        """Compile init, metrics and the chunk (in a worker thread: see `Interrupts`)."""
        if self._compiled is not None:
            return

        def work():
            keys = self.keys()
            state = jax.eval_shape(self._init, keys)
            return (self._init.lower(keys).compile(), self._metrics.lower(state).compile(),
                    self._chunk.lower(state, jnp.int32(0)).compile())

        t = time.perf_counter()
        self._compiled = _in_thread(work, on_wait)
        self.compile_seconds += time.perf_counter() - t

    def init(self):
        self.compile()
        init, metrics, _ = self._compiled
        state = init(self.keys())
        return state, History.from_metrics(metrics(state))

    def advance(self, state, history: History, progress=None, on_chunk=None, should_stop=None):
        """Run the remaining steps; `on_chunk(state, history)` after each chunk; stops early
        (at a chunk boundary) once `should_stop()` is true."""
        self.compile()
        chunk = self._compiled[2]
        self.latest = (state, history)
        budget = self.algo.budget
        while history.steps < self.algo.n_steps and history.final("evaluations").min() < budget:
            if should_stop is not None and should_stop():
                break
            n = min(self.chunk_steps, self.algo.n_steps - history.steps)
            new_state, metrics = chunk(state, jnp.int32(n))
            history = history.extend(jax.tree.map(np.asarray, metrics), n)
            state = new_state
            self.latest = (state, history)
            if progress is not None:
                cov = history.final("coverage")
                progress.update(int(history.final("evaluations").min()), f"coverage {cov.mean():5.1f}%")
            if on_chunk is not None:
                on_chunk(state, history)
        return state, history

    def finished(self, history: History) -> bool:
        return history.steps >= self.algo.n_steps or bool(history.final("evaluations").min() >= self.algo.budget)


def run_search(algo, seeds: Sequence[int], chunk_steps: int | None = None, progress: bool = False):
    """Run `algo` to its budget for every seed; returns (final states, History, Runner)."""
    from qdjax.progressbar import ProgressBar

    runner = Runner(algo, seeds, chunk_steps)
    state, history = runner.init()
    bar = ProgressBar(algo.budget, f"{len(runner.seeds)} seed(s)", enabled=progress)
    state, history = runner.advance(state, history, bar)
    bar.close()
    return state, history, runner
