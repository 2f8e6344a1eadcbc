"""Running a search for many seeds at once: the compiled program, its devices, its history,
interruptions.

The search is compiled once: `vmap` over seeds of a `lax.scan` over a chunk of steps; the host
only loops over chunks to collect metrics (`History`), report progress and checkpoint. A chunk
runs as many of its steps as its `n_active` argument says (the rest are skipped branches), so
the host also bounds each chunk's wall time (`CHUNK_SECONDS`) from the last chunk's seconds per
step, without compiling again: a slow run still reports, checkpoints and answers a signal every
few seconds (a cluster's SIGTERM comes with a short grace period), and its results are the
same for any chunking.
Compilation runs in a worker thread so that the main thread can report it ("compiling stax for
curling... 41 s") and react to SIGINT / SIGTERM at once (`Interrupts`): during compilation there
is nothing to save and the process exits; during the run the current chunk finishes, the caller
checkpoints, and `Stopped` tells it why.

Seeds across devices: with several devices the seed axis lies on a 1-D mesh (axis "seeds") and
each device runs the same per-device program, `vmap` over its own seeds, under `jax.shard_map`:
nothing crosses devices inside a step. (Under plain GSPMD sharding, a `vmap` of a while loop with
a per-seed predicate would all-reduce the predicate across devices at every iteration.) S seeds
on D devices fill ceil(S / D) * D slots; the extra slots run copies of the last seed and are
dropped on the host (`Runner.gather`, `Runner.history_of`), so no output ever holds them. With
one device the program is today's plain `vmap` (or a squeeze for one seed), with no mesh at all.

A seed's results do not depend on the device count: a device running k seeds runs the program
of one device running k seeds, and a seed's arithmetic does not depend on k either (tested on
the CPU for NS and SERENE: the short sums that XLA:CPU ordered by batch shape are written out
left to right, `novelty.ordered_sum`).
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
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from qdjax import io as qio
from qdjax import task as task_lib

AXIS = "seeds"  # the mesh axis that the seeds lie on
CHUNK_SECONDS = 10.0  # the wall time a chunk aims at (None in `Runner`: chunk_steps steps each)
CHUNK_GROWTH = 8  # at most this many times the previous chunk's steps (its step time was a guess)


def device_name(d: jax.Device | None = None) -> str:
    """The accelerator's name, or the CPU's model and core count (of `d`, default the first)."""
    d = d if d is not None else jax.devices()[0]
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


def select_devices(devices: int | Sequence[jax.Device] | None = None) -> list[jax.Device]:
    """The devices of a run: all local devices of the default backend (None), the first N of
    them (an int), or the given ones. Raises a one-line ValueError naming --devices."""
    local = jax.local_devices()
    if devices is None:
        return list(local)
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= int(devices) <= len(local):
            raise ValueError(f"--devices={devices} is invalid: must be an integer >= 1 and <= {len(local)} "
                             f"(the local {local[0].platform} devices)")
        return list(local[: int(devices)])
    chosen = list(devices)
    if not chosen or not all(isinstance(d, jax.Device) for d in chosen) or len(set(chosen)) != len(chosen):
        raise ValueError(f"--devices={devices!r} is invalid: must be a number of devices or distinct jax devices")
    return chosen


def padded_seeds(n_seeds: int, n_devices: int) -> int:
    """Slots for n_seeds on n_devices: the seed count rounded up to a multiple of the devices."""
    return math.ceil(n_seeds / n_devices) * n_devices


def _real_rows(x, n: int):
    """Rows 0 .. n-1 of an array split over devices along axis 0, copied from the shards that
    hold them (padding rows stay on the devices)."""
    is_key = jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
    data = jax.random.key_data(x) if is_key else x
    parts, seen = [], set()
    for shard in sorted(data.addressable_shards, key=lambda sh: sh.index[0].start or 0):
        start = shard.index[0].start or 0
        if start in seen or start >= n:  # (a replica of rows already taken, or only padding)
            continue
        seen.add(start)
        parts.append(np.asarray(shard.data)[: n - start])
    rows = np.concatenate(parts, axis=0)
    return jax.random.wrap_key_data(rows, impl=jax.random.key_impl(x)) if is_key else rows


#: After a signal, how long a chunk in flight may go on before the run leaves it: a chunk that
#: trains an autoencoder can last minutes, longer than a cluster's grace period.
ABANDON_SECONDS = 30.0


class ChunkAbandoned(Exception):
    """A signal arrived and the chunk in flight did not end within ABANDON_SECONDS."""


class Stopped(Exception):
    """A run stopped by a signal at a chunk boundary (the caller has checkpointed), or leaving a
    chunk in flight (`abandoned`: the last checkpoint on disk is what a resume continues from)."""

    def __init__(self, signum: int, evaluations: int, abandoned: bool = False):
        self.signum, self.evaluations, self.abandoned = signum, evaluations, abandoned
        how = (f"the chunk in flight did not end within {ABANDON_SECONDS:g} s of the signal and was left; the last "
               f"checkpoint ({evaluations} evaluations) is kept" if abandoned else f"at {evaluations} evaluations")
        super().__init__(f"stopped by {signal.Signals(signum).name}: {how}" if abandoned
                         else f"stopped by {signal.Signals(signum).name} {how}")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def run_watched(work: Callable, should_stop: Callable[[], bool], grace: float = ABANDON_SECONDS):
    """`work()` (a chunk, run to completion) in a worker thread while the main thread takes
    signals: raise `ChunkAbandoned` once `should_stop()` has been true for `grace` seconds before
    it ends. (A CPU backend may run a computation inside the dispatching call, so the wait cannot
    rely on asynchronous dispatch.)"""
    since = [None]

    def on_wait(_):
        if should_stop():
            since[0] = time.monotonic() if since[0] is None else since[0]
            if time.monotonic() - since[0] > grace:
                raise ChunkAbandoned()

    return _in_thread(work, on_wait, tick=0.05)


class NonFiniteOutcomes(RuntimeError):
    """The task returned NaN or infinite outcomes: qdjax refuses them on every path (ask/tell
    at `tell`, compiled runs after the chunk that met them), since an archive holding them and
    the coverage counted from it would be wrong without a sign."""


def check_finite(history) -> None:
    """Raise `NonFiniteOutcomes` when the history counts non-finite outcomes."""
    if "non_finite" not in history.arrays:
        return
    bad = np.asarray(history.final("non_finite"))
    if bad.max() > 0:
        first = int(np.argmax(bad > 0))
        raise NonFiniteOutcomes(
            f"the task returned {int(bad.sum())} non-finite outcome(s) (a NaN or infinite descriptor or reward; "
            f"seed slot {first} first) within the {int(history.final('evaluations').max())} evaluations run: qdjax "
            "refuses them, as ask/tell's tell does; make the task's evaluate return finite values (e.g. clip or "
            "replace them) and run again")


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
            qio.discard_pending()  # an atomic write cut short leaves no temporary file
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
    """Compiled init / metrics / chunk functions for one algorithm over a fixed set of seeds.

    `devices`: see `select_devices` (default: all local devices). A run never uses more devices
    than it has seeds. On one device the state lives there as today; on several, states passed
    to and returned by `init` / `advance` are padded and sharded ("device states"): `gather`
    makes the host copy of the real seeds, `place` the device state of such a copy. `sharded`
    forces the mesh path on one device (a benchmark's comparison), or plain vmap on several
    (False: then only the first device is used)."""

    def __init__(self, algo, seeds: Sequence[int], chunk_steps: int | None = None,
                 devices: int | Sequence[jax.Device] | None = None, sharded: bool | None = None,
                 chunk_seconds: float | None = CHUNK_SECONDS):
        self.algo, self.seeds = algo, [int(s) for s in seeds]
        n = algo.n_steps
        self.chunk_steps = int(chunk_steps or max(1, min(n, math.ceil(n / 50))))
        if chunk_seconds is not None and not chunk_seconds > 0:
            raise ValueError(f"chunk_seconds={chunk_seconds!r} is invalid: must be > 0 seconds, or None")
        self.chunk_seconds = chunk_seconds
        self.compile_seconds = 0.0
        n_seeds = len(self.seeds)
        chosen = select_devices(devices)
        if sharded is None:  # (one device that is not the default one: a 1-device mesh pins it)
            sharded = (len(chosen) > 1 and n_seeds > 1) or chosen[0] != jax.devices()[0]
        self.sharded = bool(sharded)
        # More devices than seeds would only run padding.
        self.devices = chosen[: min(len(chosen), n_seeds)] if self.sharded else chosen[:1]
        self.slots = padded_seeds(n_seeds, len(self.devices)) if self.sharded else n_seeds
        per_device = self.slots // len(self.devices)

        def chunk(state, n_active):
            skipped = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(algo.metrics, state))

            def body(s, i):
                # The predicate is the same for every seed (unbatched), so this stays a real
                # branch under vmap: steps past n_active cost nothing (their metrics rows are
                # zeros, never read: `History.extend` keeps the first n).
                return jax.lax.cond(i < n_active, algo.step, lambda s: (s, skipped), s)

            return jax.lax.scan(body, state, jnp.arange(self.chunk_steps))

        options = task_lib.compiler_options(algo.task)
        if not self.sharded:
            self.mesh = self.sharding = None
            self._init = jax.jit(seed_map(algo.init, n_seeds), compiler_options=options)
            self._metrics = jax.jit(seed_map(algo.metrics, n_seeds), compiler_options=options)
            # No buffer donation: the previous state must stay valid until the next chunk's metrics
            # are in, so that an interruption at any point can checkpoint a consistent pair.
            self._chunk = jax.jit(seed_map(chunk, n_seeds, in_axes=(0, None)), compiler_options=options)
        else:
            self.mesh = Mesh(np.asarray(self.devices), (AXIS,))
            self.sharding = NamedSharding(self.mesh, P(AXIS))
            whole = NamedSharding(self.mesh, P())

            def on_mesh(fn, in_specs, in_shardings):
                # Each device runs `fn` for its own `per_device` seeds (the same program as one
                # device's plain vmap); the outputs stay split over the devices. check_vma off: the
                # algorithms' code is not written for varying-axis types (a scan's carry made from
                # constants would need a pcast), and nothing in it talks across devices.
                local = jax.shard_map(fn, mesh=self.mesh, in_specs=in_specs, out_specs=P(AXIS), check_vma=False)
                return jax.jit(local, in_shardings=in_shardings, out_shardings=self.sharding, compiler_options=options)

            self._init = on_mesh(seed_map(algo.init, per_device), P(AXIS), self.sharding)
            self._metrics = on_mesh(seed_map(algo.metrics, per_device), P(AXIS), self.sharding)
            self._chunk = on_mesh(seed_map(chunk, per_device, in_axes=(0, None)), (P(AXIS), P()),
                                  (self.sharding, whole))
            self._n_active_sharding = whole
        self._compiled = None
        self.latest = None  # (device state, history) after the last completed chunk

    def keys(self):
        """The PRNG keys of the seeds; on a mesh padded with copies of the last one, and sharded."""
        seeds = self.seeds + self.seeds[-1:] * (self.slots - len(self.seeds))
        keys = jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))
        return keys if self.sharding is None else jax.device_put(keys, self.sharding)

    def state_shapes(self):
        """The shapes and dtypes of the real seeds' state (a checkpoint's; nothing is computed)."""
        keys = jax.vmap(jax.random.key)(jnp.asarray(self.seeds, jnp.uint32))
        return jax.eval_shape(seed_map(self.algo.init, len(self.seeds)), keys)

    def _device_shapes(self):
        shapes = jax.eval_shape(self._init, self.keys())
        if self.sharding is None:
            return shapes
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=self.sharding), shapes)

    def _n_active(self, n: int):
        n = jnp.int32(n)
        return n if self.sharding is None else jax.device_put(n, self._n_active_sharding)

    def gather(self, tree):
        """The real seeds of a device state (or metrics) on the host. On one device: unchanged.
        On a mesh: numpy arrays (typed PRNG keys stay keys) of the first S slots, read shard by
        shard so that the padding slots are never copied."""
        if self.sharding is None:
            return tree
        return jax.tree.map(lambda x: _real_rows(x, len(self.seeds)), tree)

    def place(self, tree):
        """The device state of a host state of the real seeds (a checkpoint's): padded with
        copies of the last seed and sharded. On one device: unchanged."""
        if self.sharding is None:
            return tree
        extra = self.slots - len(self.seeds)

        def pad(x):
            if extra == 0:
                return x
            return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)], axis=0)

        return jax.device_put(jax.tree.map(pad, tree), self.sharding)

    def history_of(self, metrics) -> dict[str, np.ndarray]:
        """Metrics of the device state as numpy arrays of the real seeds."""
        return jax.tree.map(np.asarray, self.gather(metrics))

    def compile(self, on_wait: Callable[[float], None] | None = None) -> None:
        """Compile init, metrics and the chunk (in a worker thread: see `Interrupts`)."""
        if self._compiled is not None:
            return

        def work():
            keys, state = self.keys(), self._device_shapes()
            return (self._init.lower(keys).compile(), self._metrics.lower(state).compile(),
                    self._chunk.lower(state, self._n_active(0)).compile())

        t = time.perf_counter()
        self._compiled = _in_thread(work, on_wait)
        self.compile_seconds += time.perf_counter() - t

    def init(self):
        self.compile()
        init, metrics, _ = self._compiled
        state = init(self.keys())
        history = History.from_metrics(self.history_of(metrics(state)))
        check_finite(history)
        return state, history

    def next_chunk(self, remaining: int, last: tuple[int, float] | None) -> int:
        """Steps of the next chunk: chunk_steps, or fewer so that it lasts about chunk_seconds at
        the last chunk's (steps, wall seconds) rate; the first chunk (no rate yet) runs 1 step."""
        n = min(self.chunk_steps, remaining)
        if self.chunk_seconds is None:
            return n
        if last is None:
            return 1
        steps, seconds = last
        return max(1, min(n, CHUNK_GROWTH * steps, int(self.chunk_seconds * steps / max(seconds, 1e-9))))

    def advance(self, state, history: History, progress=None, on_chunk=None, should_stop=None):
        """Run the remaining steps; `on_chunk(state, history)` after each chunk; stops early
        (at a chunk boundary) once `should_stop()` is true."""
        self.compile()
        chunk = self._compiled[2]
        self.latest = (state, history)
        budget = self.algo.budget
        last = None  # (steps, wall seconds) of the last chunk
        while history.steps < self.algo.n_steps and history.final("evaluations").min() < budget:
            if should_stop is not None and should_stop():
                break
            n = self.next_chunk(self.algo.n_steps - history.steps, last)
            t = time.perf_counter()
            if should_stop is None:
                new_state, metrics = chunk(state, self._n_active(n))
            else:  # a signal need not wait for a long chunk's end
                new_state, metrics = run_watched(lambda: jax.block_until_ready(chunk(state, self._n_active(n))),
                                                 should_stop)
            history = history.extend(self.history_of(metrics), n)  # (on the host: the chunk has ended)
            check_finite(history)
            last = (n, time.perf_counter() - t)
            state = new_state
            self.latest = (state, history)
            if progress is not None:
                cov = history.final("coverage")
                progress.update(int(history.final("evaluations").min()), f"coverage {cov.mean():5.1f}%")
            if on_chunk is not None:
                on_chunk(state, history)
        return state, history

    def run_chunk(self, state, n: int):
        """(state, metrics (seeds, chunk_steps, ...)) after `n` <= chunk_steps more steps, through the
        compiled chunk: what `advance` does per chunk, for benchmarks that time chunks one by one.
        Metrics rows from n on are zeros."""
        self.compile()
        return self._compiled[2](state, self._n_active(n))

    def finished(self, history: History) -> bool:
        return history.steps >= self.algo.n_steps or bool(history.final("evaluations").min() >= self.algo.budget)


def run_search(algo, seeds: Sequence[int], chunk_steps: int | None = None, progress: bool = False,
               devices: int | Sequence[jax.Device] | None = None):
    """Run `algo` to its budget for every seed; returns (final states of the real seeds, History,
    Runner). `devices` as `Runner`'s."""
    from qdjax.progressbar import ProgressBar

    runner = Runner(algo, seeds, chunk_steps, devices)
    state, history = runner.init()
    bar = ProgressBar(algo.budget, f"{len(runner.seeds)} seed(s)", enabled=progress)
    state, history = runner.advance(state, history, bar)
    bar.close()
    return runner.gather(state), history, runner
