"""Fused rollout kernels: an env's whole episode in one Pallas call (issue #16).

This module owns the fused rollouts' shared machinery, the HardMaze kernel and the rule that
picks a kernel. On a GPU the jnp rollout (`envs.base.rollout`, a scan over `env.step`) launches
several small kernels per time step, so at small batches it is launch-bound; a fused rollout
instead runs every step of the episode (controller, lasers, bumpers, collision, movement, the K
sampled positions) for a block of genomes inside one Pallas program written for the Triton
backend: a grid over blocks of genomes, per-robot state as [block] vectors, a `fori_loop` over
time steps, the weights loaded once before it, and a model's tables (for the mazes, the pixel
world's, `envs.fastsim.PixelWorld`) read by integer index arrays from flat int32 refs. `launch`
runs any env's `Model` (its start state, step and final outputs) that way; `contacts`, `lasers`
and `mlp` are the senses and the controller the models share. They follow fastsim's formulas
(calling `fastsim.drive` itself and mirroring `pixel_contacts` and `pixel_lasers` step for step,
in float32), so the kernels agree with the jnp path to float rounding; the jnp rollout stays the
reference and the CPU path. Only the default models are fused: HardMaze with collision="pixel",
lasers="pixel" and an `MLPController` ("serene") here, the default CollectBall in
`envs.kernels_collectball`, Curling and Billiard on the kinematic arm in `envs.kernels_table`; `evaluate`
falls back to the jnp rollout for anything else (`use_fused`).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, ClassVar, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from envs import fastsim
from envs.base import Rollout
from envs.controllers import MLPController

#: The range of `default_block` (genomes per program; Triton tensors have power-of-two sizes).
_MIN_BLOCK, _MAX_BLOCK = 16, 128


def _pow2(n: int) -> int:
    """The smallest power of two >= n (and >= 1)."""
    return 1 << max(0, int(n) - 1).bit_length()


def _supported_maze(env) -> bool:
    """A HardMaze with the default pixel world model (collision="pixel", lasers="pixel"), a
    `MLPController` (controller_kind="serene") and HardMaze's own step."""
    from envs.hardmaze import HardMaze  # envs.hardmaze imports envs.base, which imports this lazily

    if not (isinstance(env, HardMaze) and env.collision == "pixel" and env.lasers == "pixel"
            and isinstance(env.controller, MLPController) and not env.can_terminate
            and type(env).step is HardMaze.step and type(env).observe is HardMaze.observe):
        return False
    sizes = env.controller.layer_sizes  # the kernel feeds lasers then bumpers, drives two wheels
    return sizes[0] == len(env.robot.laser_angles_deg) + 2 and sizes[-1] == 2


def supported(env) -> bool:
    """Whether a fused kernel implements `env`: a HardMaze with the default pixel world model and
    a `MLPController` (`hardmaze_rollout_pallas`), a CollectBall with all its default settings
    (`envs.kernels_collectball.collectball_rollout_pallas`), or a Curling or Billiard on the
    kinematic arm (`envs.kernels_table.table_rollout_pallas`)."""
    from envs import kernels_collectball, kernels_table

    return _supported_maze(env) or kernels_collectball.supported(env) or kernels_table.supported(env)


def use_fused(env, fused: bool | None = None, with_render: bool = False, signature=None) -> bool:
    """Whether `envs.base.evaluate` runs the fused kernel. `fused=None` (the default): on a GPU
    backend, for a supported env whose `fused` setting is true (the default) and no signature;
    `fused=False`: never; `fused=True`: whenever the env is supported and no signature is asked
    for (off a GPU the kernel then runs in Pallas interpret mode, slow: for tests). Render states
    (`with_render`) come out of every kernel. The choice never changes the algorithm: the kernels
    follow the jnp rollout bitwise in interpret mode, and to float rounding on a GPU."""
    if fused is False or signature is not None or not supported(env):
        return False
    if fused is True:
        return True
    return bool(getattr(env, "fused", True)) and jax.default_backend() == "gpu"


class FusedKernelError(RuntimeError):
    """A fused kernel that does not lower on this jax and GPU; the message names the env and the
    setting that runs the jnp rollout instead."""


@functools.lru_cache(maxsize=64)
def check_lowers(env, batch: int, indices: tuple[int, ...], with_render: bool, platform: str | None = None) -> None:
    """Lower `env`'s fused rollout for this batch on the default backend once (cached per env and
    shape): a Triton lowering rule that fails raises `FusedKernelError` naming the env and the
    opt-out, instead of a traceback from deep inside Pallas, and never falls back silently. It
    catches what fails while lowering (an operation without a rule, jax 0.11's `neg` of a
    constant), not a failure of the Triton compiler itself, which surfaces when the step compiles.
    `platform` lowers for another platform than the default backend's ("cuda" on a CPU: tests)."""
    spec = jax.ShapeDtypeStruct((batch, env.controller.genome_size), jnp.float32)
    platforms = {"lowering_platforms": (platform,)} if platform else {}
    try:
        jax.jit(lambda g: fused_rollout(env, g, indices, with_render=with_render)).trace(spec).lower(**platforms)
    except Exception as e:  # any lowering failure: reported with the way out
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise FusedKernelError(
            f"the fused {env.name} rollout does not lower on this GPU with jax {jax.__version__} "
            f"({type(e).__name__}: {first[:300]}); set env.fused=false (--set env.fused=false, or "
            f"make_env({env.name!r}, fused=False)) to run the jnp rollout") from e


def default_block(batch: int) -> int:
    """Genomes per program: small blocks for small batches, so that a batch of 200 still spreads
    over a dozen programs (streaming multiprocessors), and 128 from 16,384 genomes on."""
    return int(min(_MAX_BLOCK, max(_MIN_BLOCK, _pow2(math.ceil(batch / 256)))))


# --------------------------------------------------------------------------------------------
# The pixel world's tables, flat int32 (Triton loads them by pointer + index; int8 and bool
# loads are no cheaper there and complicate the lowering), each padded to a power-of-two length.


@dataclasses.dataclass(frozen=True, eq=False)
class Tables:
    """`PixelWorld`'s collision and laser tables as flat int32 arrays (numpy), and the sizes
    that index them.

    obstacle  padded_obstacle (1 = obstacle), row-major with `width` columns.
    disk_mask disk_mask, row-major with `size` columns.
    index     laser_index, row-major with 2 * reach + 1 columns.
    checks    per laser row its `n_checks` (power of two) checks, each packed as
              flat offset * 256 + step (steps fit 8 bits, offsets are signed: `>> 8` recovers
              them), padded with offset 0 and step _NO_HIT as PixelWorld pads its lists.
    line      per row and step the line pixel packed as (dx + 128) * 256 + (dy + 128).
    """

    obstacle: np.ndarray
    disk_mask: np.ndarray
    index: np.ndarray
    checks: np.ndarray
    line: np.ndarray
    n_checks: int
    line_len: int

    def arrays(self) -> dict[str, np.ndarray]:
        """The tables by the names the models' steps read them (`launch` passes them as refs)."""
        return {"obstacle": self.obstacle, "disk_mask": self.disk_mask, "index": self.index, "checks": self.checks,
                "line": self.line}

    @staticmethod
    @functools.lru_cache(maxsize=8)  # PixelWorld hashes by identity: one build per env
    def of(world: fastsim.PixelWorld) -> Tables:
        rows, n = world.laser_offsets.shape
        n_checks = _pow2(n)
        offsets = np.zeros((rows, n_checks), np.int64)
        steps = np.full((rows, n_checks), fastsim._NO_HIT, np.int64)
        offsets[:, :n] = world.laser_offsets
        steps[:, :n] = world.laser_steps
        if np.abs(world.laser_line).max(initial=0) >= 128:
            raise ValueError("laser lines longer than 127 pixels do not fit the packed table")
        pixel = world.laser_line.astype(np.int64)
        line = (pixel[..., 0] + 128) * 256 + (pixel[..., 1] + 128)

        def flat(a):
            a = np.asarray(a, np.int64).reshape(-1)
            if np.abs(a).max(initial=0) >= 2**31:
                raise ValueError("a pixel table entry does not fit int32")
            return np.pad(a, (0, _pow2(a.size) - a.size)).astype(np.int32)

        return Tables(obstacle=flat(world.padded_obstacle), disk_mask=flat(world.disk_mask),
                      index=flat(world.laser_index), checks=flat(offsets * 256 + steps), line=flat(line),
                      n_checks=n_checks, line_len=int(world.laser_line.shape[1]))


def _take(table, index, length: int):
    """table[index] for a flat table (a Pallas ref or an array), index clipped to the table as
    jnp's gathers clip it (and so that a Triton load never leaves the buffer)."""
    return table[jnp.clip(index, 0, length - 1)]


def contacts(world: fastsim.PixelWorld, disk_mask, x, y, theta):
    """`fastsim.pixel_contacts` for vectors of poses: (collides, left, right), each shaped as x.
    `disk_mask` is `Tables.disk_mask` (ref or array). The disk's offsets are unrolled as scalar
    constants (29 for HardMaze), so every value stays a vector of the block's size."""
    n = world.size
    px, py = fastsim.to_pixel(world, x), fastsim.to_pixel(world, y)
    inside = (px >= 0) & (px < n) & (py >= 0) & (py < n)
    mask = _take(disk_mask, jnp.clip(py, 0, n - 1) * n + jnp.clip(px, 0, n - 1), n * n)
    mask = jnp.where(inside, mask, 0)
    c, s = jnp.cos(theta), jnp.sin(theta)
    left = right = jnp.zeros(jnp.shape(x), bool)
    for k, (i, j) in enumerate(np.asarray(world.disk_offsets).tolist()):
        di = np.float32(1.0 if (i == 0 and j == 0) else i)  # atan2(0, 0) = 0: direction (1, 0)
        dj = np.float32(j)
        bit = ((mask >> k) & 1) != 0
        sin_a = dj * c - di * s
        cos_a = di * c + dj * s
        right = right | (bit & (sin_a > 0) & (cos_a > 0))
        left = left | (bit & (sin_a < 0) & (cos_a > 0))
    return mask != 0, left, right


def lasers(robot: fastsim.Robot, world: fastsim.PixelWorld, tables: Tables, refs, x, y, theta):
    """`fastsim.pixel_lasers` for vectors of poses (x, y, theta of shape (N,)): one reading (N,)
    per laser. `refs` maps "obstacle", "index", "checks", "line" to the tables (refs or arrays);
    each laser is one (n_checks, N) tile of checks, reduced over its first axis. The genomes
    run along the tile's last axis because Triton spreads that axis over a warp's threads and
    gives the per-genome vectors the tile's layout: with the genomes first, every thread held
    all N genomes' values (for HardMaze at N = 16: 255 registers and 5.6 KB of spills per
    thread, `benchmarks/kernels.py resources`)."""
    r, pad = world.laser_reach, world.laser_pad
    width = world.size + 2 * pad
    rng = jnp.float32(robot.laser_range)
    x1, y1 = fastsim.to_pixel(world, x), fastsim.to_pixel(world, y)
    lanes = jnp.shape(x)[0]
    column = jax.lax.broadcasted_iota(jnp.int32, (tables.n_checks, lanes), 0)
    readings = []
    for angle in np.radians(np.asarray(robot.laser_angles_deg, np.float64)).astype(np.float32).tolist():
        a = theta + np.float32(angle)
        dx = fastsim.to_pixel(world, jnp.cos(a) * rng + x) - x1
        dy = fastsim.to_pixel(world, jnp.sin(a) * rng + y) - y1
        valid = (jnp.abs(dx) <= r) & (jnp.abs(dy) <= r)
        cell = jnp.clip(dy + r, 0, 2 * r) * (2 * r + 1) + jnp.clip(dx + r, 0, 2 * r)
        row = jnp.where(valid, _take(refs["index"], cell, tables.index.size), 0)
        packed = _take(refs["checks"], row[None, :] * tables.n_checks + column, tables.checks.size)
        offset, step = packed >> 8, packed & 255
        flat = ((y1 + pad) * width + (x1 + pad))[None, :] + offset
        blocked = _take(refs["obstacle"], flat, tables.obstacle.size) != 0
        step = jnp.min(jnp.where(blocked, step, fastsim._NO_HIT), axis=0)
        hit = step < fastsim._NO_HIT
        pixel = _take(refs["line"], row * tables.line_len + jnp.where(hit, step, 0), tables.line.size)
        ex = x - (x1 + ((pixel >> 8) - 128)).astype(jnp.float32) / jnp.float32(world.scale)
        ey = y - (y1 + ((pixel & 255) - 128)).astype(jnp.float32) / jnp.float32(world.scale)
        readings.append(jnp.where(hit, jnp.clip(jnp.sqrt(ex * ex + ey * ey), 0.0, rng), rng))
    return readings


def mlp(controller: MLPController, weights, obs):
    """`MLPController.__call__` on lists of vectors: `weights` the genome as a list of (N,)
    vectors (gene-major), `obs` a list of (N,) inputs; the same sums in the same order."""
    x, g = list(obs), 0
    for a, b in zip(controller.layer_sizes[:-1], controller.layer_sizes[1:]):
        bias = weights[g + a * b]
        out = []
        for j in range(b):
            acc = bias + x[0] * weights[g + j]
            for i in range(1, a):
                acc = acc + x[i] * weights[g + i * b + j]
            out.append(jnp.tanh(0.5 * acc))  # controllers.squash
        x, g = out, g + a * b + 1
    return x


# --------------------------------------------------------------------------------------------
# The shared launcher: one program per block of genomes runs a model's whole episode.


class Model(Protocol):
    """What one env's fused episode supplies to `launch`: its env (for `env.controller` and
    `env.episode_length`), `final_rows` (how many int32 [block] vectors `final` returns: written
    out once at the end), the flat tables its step reads (`arrays`: name -> int32 or float32
    numpy array of power-of-two length, passed whole to every program and handed to `step` as
    refs of the same names), and the per-robot state as a pytree of [block] vectors. `step`
    also gets the time step t (an int32 scalar). `record` is what a sample step stores: float32
    [block] vectors, the position (`position`) first, then whatever else the rollout asked for
    (the values its render states are made of)."""

    env: Any
    final_rows: int

    def arrays(self) -> dict[str, np.ndarray]: ...

    def init(self, block: int) -> Any: ...

    def step(self, carry: Any, weights: list, refs: dict, t: jax.Array) -> Any: ...

    def position(self, carry: Any) -> tuple[jax.Array, jax.Array]: ...

    def record(self, carry: Any) -> list[jax.Array]: ...

    def final(self, carry: Any) -> list[jax.Array]: ...


def start_vector(value, block: int) -> jax.Array:
    """A [block] vector of a start-state scalar (float32, or int32 for an integer value)."""
    value = np.asarray(value)
    dtype = jnp.int32 if np.issubdtype(value.dtype, np.integer) else jnp.float32
    return jnp.full((block,), value.item(), dtype)


def start_state(env):
    """env.reset() as numpy values, computed while tracing (the kernel's constants). Jitted:
    op by op, CollectBall's reset (lights against every wall) took 6 s of eager dispatches."""
    with jax.ensure_compile_time_eval():
        return jax.tree.map(np.asarray, jax.jit(env.reset)())


def _rollout_kernel(genome_ref, slot_ref, *refs, names: tuple[str, ...], model: Model, block: int,
                    batch_pad: int):
    """One program: the whole episode of `block` genomes. genome_ref (genes_pad, block) is this
    block's genomes gene-major; slot_ref (T_pad,) the sample slot of each step (the trash slot K
    where nothing is sampled); then the model's whole flat tables (`names`) and the outputs.
    Writes the final x, y (block,), at each step the model's R `record` values into
    points_out[(slot * R + c) * batch_pad + genome], and at the end the model's `final` rows into
    final_out[row * batch_pad + genome]."""
    from jax.experimental import pallas as pl

    tables, (x_out, y_out, points_out, *final_out) = dict(zip(names, refs)), refs[len(names):]
    weights = [genome_ref[k, :] for k in range(model.env.controller.genome_size)]  # once, before the loop
    lane = pl.program_id(0) * block + jax.lax.broadcasted_iota(jnp.int32, (block,), 0)

    def step(t, carry):
        carry = model.step(carry, weights, tables, t)
        values = model.record(carry)
        slot = slot_ref[t]
        for c, value in enumerate(values):
            points_out[(slot * len(values) + c) * batch_pad + lane] = value
        return carry

    carry = jax.lax.fori_loop(0, int(model.env.episode_length), step, model.init(block))
    x, y = model.position(carry)
    x_out[...] = x
    y_out[...] = y
    for row, value in enumerate(model.final(carry)):
        final_out[0][row * batch_pad + lane] = value


def launch(model: Model, genomes, indices: tuple[int, ...], name: str, interpret: bool = False,
           block: int | None = None, num_warps: int | None = None, debug: bool = False):
    """Runs `model`'s episode for a batch of genomes (B, genome_size) in one Pallas call.
    Returns (x (B,), y (B,), the model's `record` at the sample steps `indices` (B, K, R), the
    model's final int32 rows (rows, B) or None). `block` genomes per program (a power of two; default
    `default_block(B)`); `interpret` runs Pallas' interpreter (any backend, slow); `num_warps`
    is passed to Triton; `debug` prints the kernel's jaxpr and Triton module while lowering."""
    from jax.experimental import pallas as pl

    env = model.env
    genomes = jnp.asarray(genomes, jnp.float32)
    size = env.controller.genome_size
    if genomes.ndim != 2 or genomes.shape[1] != size:
        raise ValueError(f"genomes of shape {genomes.shape}: expected (B, {size})")
    steps_total = int(env.episode_length)
    indices = tuple(int(i) for i in indices)
    if not indices or min(indices) < 0 or max(indices) >= steps_total:
        raise ValueError(f"sample indices {indices}: need at least one, each in [0, {steps_total - 1}]")
    batch = genomes.shape[0]
    block = default_block(batch) if block is None else int(block)
    if block < 1 or block & (block - 1):
        raise ValueError(f"block={block}: must be a power of two")
    n_blocks = max(1, math.ceil(batch / block))
    batch_pad = n_blocks * block
    genes_pad = _pow2(size)
    # gene-major, so that a program's load of one gene is one contiguous [block] vector
    g = jnp.zeros((genes_pad, batch_pad), jnp.float32).at[:size, :batch].set(genomes.T)
    # A slot per distinct sample step; every other step writes into the trash slot K.
    unique, inverse = np.unique(np.asarray(indices), return_inverse=True)
    n_slots = len(unique)
    slots = np.full(_pow2(steps_total), n_slots, np.int32)
    slots[unique] = np.arange(n_slots, dtype=np.int32)
    n_record = len(model.record(model.init(1)))
    points_size = _pow2((n_slots + 1) * n_record * batch_pad)

    arrays = model.arrays()
    table_arrays = [slots, *arrays.values()]
    whole = lambda shape: pl.BlockSpec(shape, lambda i: (0,))
    lanes = pl.BlockSpec((block,), lambda i: (i,))
    out_specs = [lanes, lanes, whole((points_size,))]
    out_shape = [jax.ShapeDtypeStruct((batch_pad,), jnp.float32), jax.ShapeDtypeStruct((batch_pad,), jnp.float32),
                 jax.ShapeDtypeStruct((points_size,), jnp.float32)]
    rows = int(model.final_rows)
    if rows:  # written flat by every program at its own lanes, as the points are
        final_size = _pow2(rows * batch_pad)
        out_specs.append(whole((final_size,)))
        out_shape.append(jax.ShapeDtypeStruct((final_size,), jnp.int32))
    kernel = lambda *refs: _rollout_kernel(*refs, names=tuple(arrays), model=model, block=block, batch_pad=batch_pad)
    params = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        # Triton's parameters also pick the Triton backend: without them jax >= 0.10 lowers a
        # GPU pallas_call to Mosaic GPU (jax_pallas_use_mosaic_gpu defaults to True).
        warps = {} if num_warps is None else {"num_warps": int(num_warps)}
        params["compiler_params"] = plgpu.CompilerParams(**warps)
    x, y, points, *final = pl.pallas_call(
        kernel,
        grid=(n_blocks,),
        in_specs=[pl.BlockSpec((genes_pad, block), lambda i: (0, i))] + [whole(a.shape) for a in table_arrays],
        out_specs=out_specs,
        out_shape=out_shape,
        interpret=interpret,
        debug=debug,
        name=name,
        **params,
    )(g, *(jnp.asarray(a) for a in table_arrays))

    sampled = points[: n_slots * n_record * batch_pad].reshape(n_slots, n_record, batch_pad)[:, :, :batch]
    sampled = jnp.transpose(sampled, (2, 0, 1))[:, jnp.asarray(inverse.reshape(-1))]  # (B, K, 2)
    final_rows = final[0][: rows * batch_pad].reshape(rows, batch_pad)[:, :batch] if rows else None
    return x[:batch], y[:batch], sampled, final_rows


def triton_module(fn, *args) -> tuple[str, dict]:
    """For inspection: the Triton module (text) of the one Pallas kernel in the jitted `fn`
    (e.g. of `fused_rollout` with interpret=False), lowered for CUDA on any host backend, and
    its launch parameters (num_warps, num_stages, grid_x). `benchmarks/kernels.py resources`
    compiles it for a GPU to read its registers and spills."""
    from jax._src.lib.mlir import ir
    from jax._src.lib.triton import dialect

    module = fn.trace(*args).lower(lowering_platforms=("cuda",)).compiler_ir("stablehlo")
    calls = []

    def walk(op):
        for region in op.regions:
            for block in region.blocks:
                for inner in block.operations:
                    if inner.name == "stablehlo.custom_call" and "triton" in str(inner.attributes["call_target_name"]):
                        calls.append(inner)
                    walk(inner)

    walk(module.operation)
    if len(calls) != 1:
        raise RuntimeError(f"expected one Triton kernel, found {len(calls)}")
    config = calls[0].attributes["mhlo.backend_config"]
    params = {config[i].name: ir.IntegerAttr(config[i].attr).value for i in range(len(config))
              if config[i].name in ("num_warps", "num_stages", "grid_x")}
    context = ir.Context()
    dialect.register_dialect(context)
    with context:  # the module travels serialised (MLIR bytecode); printed, another Triton parses it
        text = str(ir.Module.parse(ir.StringAttr(config["ir"]).value_bytes))
    return text, params


#: The jax.numpy functions a kernel may call. jax.numpy's functions are jitted sub-programs whose
#: operations change between jax releases, and Pallas lowers each to Triton anew: these two lowered
#: and ran on the GPU machine's jax 0.11.2 (Curling's kernel, 2026-12-22), while jnp.sinc did not
#: (its 0.11 form negates a constant). Anything else is written in lax operations.
LOWERED_JNP = frozenset({"clip", "_where"})
#: Primitives whose Triton rules accept a constant operand: the others read its MLIR type.
_TAKES_CONSTANTS = frozenset({"broadcast_in_dim", "convert_element_type"})


def lowering_hazards(fn, *args) -> list[str]:
    """What in the Pallas kernel(s) of `fn(*args)` is known to break Triton lowering on some jax
    release while lowering on this one: a jax.numpy function outside `LOWERED_JNP`, or an
    operation of one operand applied to a constant (jax 0.11's `neg` rule fails on one). Empty
    when none. `lower(lowering_platforms=("cuda",))` checks the rules of the jax installed; this
    check stands in for the releases that are not."""
    from jax._src import core as jcore

    found: list[str] = []

    def walk(jaxpr, in_kernel: bool, where: str):
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            inner = in_kernel or name == "pallas_call"
            if in_kernel and name in ("pjit", "jit"):
                fun = str(eqn.params.get("name", "?"))
                if fun not in LOWERED_JNP:
                    found.append(f"jax.numpy's {fun} in {where} (not known to lower on every jax release)")
            if (in_kernel and len(eqn.invars) == 1 and isinstance(eqn.invars[0], jcore.Literal)
                    and name not in _TAKES_CONSTANTS):
                found.append(f"{name} of the constant {eqn.invars[0].val} in {where}")
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else (value,):
                    if isinstance(sub, jcore.ClosedJaxpr):
                        sub = sub.jaxpr
                    if isinstance(sub, jcore.Jaxpr):
                        walk(sub, inner, f"{where}/{name}" if in_kernel else name)

    walk(jax.make_jaxpr(fn)(*args).jaxpr, False, "")
    return sorted(set(found))


def fused_rollout(env, genomes, indices: tuple[int, ...], **kwargs) -> Rollout:
    """The fused rollout of whichever supported env this is (`supported`); `with_render=True`
    also fills the Rollout's render states."""
    from envs import kernels_collectball, kernels_table

    if kernels_collectball.supported(env):
        return kernels_collectball.collectball_rollout_pallas(env, genomes, indices, **kwargs)
    if kernels_table.supported(env):
        return kernels_table.table_rollout_pallas(env, genomes, indices, **kwargs)
    return hardmaze_rollout_pallas(env, genomes, indices, **kwargs)


# --------------------------------------------------------------------------------------------
# HardMaze


@dataclasses.dataclass(frozen=True, eq=False)
class MazeModel:
    """HardMaze's episode: the carry is (x, y, theta, lasers..., left, right bumpers)."""

    env: Any
    final_rows: ClassVar[int] = 0

    def arrays(self) -> dict[str, np.ndarray]:
        return Tables.of(self.env.pixels).arrays()

    def record(self, carry: tuple) -> list[jax.Array]:
        return list(carry[:2])  # the position, which is also HardMaze's render state

    def init(self, block: int) -> tuple:
        start = start_state(self.env)
        return tuple(start_vector(v, block) for v in (start.pose.x, start.pose.y, start.pose.theta,
                                                       *start.lasers, *start.bumpers))

    def position(self, carry: tuple) -> tuple[jax.Array, jax.Array]:
        return carry[0], carry[1]

    def step(self, carry: tuple, weights: list[jax.Array], refs: dict, t: jax.Array) -> tuple:
        env = self.env
        robot, world = env.robot, env.pixels
        x, y, theta = carry[:3]
        action = mlp(env.controller, weights, carry[3:])
        new = fastsim.drive(robot, fastsim.Pose(x, y, theta), action[0], action[1])  # fastsim.move
        hit, left, right = contacts(world, refs["disk_mask"], new.x, new.y, new.theta)
        x, y, theta = jnp.where(hit, x, new.x), jnp.where(hit, y, new.y), new.theta
        readings = lasers(robot, world, Tables.of(world), refs, x, y, theta)
        return (x, y, theta, *readings, left.astype(jnp.float32), right.astype(jnp.float32))

    def final(self, carry: tuple) -> list[jax.Array]:
        return []


def hardmaze_rollout_pallas(env, genomes, indices: tuple[int, ...], with_render: bool = False,
                            interpret: bool = False, block: int | None = None, num_warps: int | None = None,
                            debug: bool = False) -> Rollout:
    """The fused rollout of a batch of genomes (B, genome_size) on a supported HardMaze
    (`supported`): the Rollout `envs.base.evaluate(env, genomes, indices=indices,
    with_render=with_render)` returns (signature None), from one Pallas call (`launch`, which
    documents the other arguments)."""
    if not _supported_maze(env):
        raise ValueError(f"the fused rollout supports HardMaze(collision='pixel', lasers='pixel', "
                         f"controller_kind='serene') only, not {env!r}")
    x, y, sampled, _ = launch(MazeModel(env), genomes, indices, "hardmaze_rollout", interpret=interpret,
                              block=block, num_warps=num_warps, debug=debug)
    # Outcomes through the env's own functions, on states that carry only the position.
    state = lambda px, py: _position_state(env, px, py)
    at_samples = jax.vmap(jax.vmap(lambda p: state(p[0], p[1])))(sampled)
    return rollout_of(env, jax.vmap(state)(x, y), at_samples, with_render)


def rollout_of(env, final, at_samples, with_render: bool, steps: jax.Array | None = None) -> Rollout:
    """A fused rollout's Rollout through the env's own descriptor, reward and render state:
    `final` the (B,) final states and `at_samples` the (B, K) sample states, each carrying what
    those functions read; `steps` (B,) the steps taken (None: every episode ran to the end)."""
    batch, k = jax.tree.leaves(at_samples)[0].shape[:2]
    reward, area = jax.vmap(env.reward)(final)
    if with_render:
        render_states = jax.vmap(jax.vmap(env.render_state))(at_samples)
    else:
        render_states = jnp.zeros((batch, k, 0), jnp.float32)
    return Rollout(
        descriptor=jax.vmap(env.descriptor)(final),
        reward=reward,
        area=area,
        points=jax.vmap(jax.vmap(env.descriptor))(at_samples),
        render_states=render_states,
        steps=jnp.full((batch,), int(env.episode_length), jnp.int32) if steps is None else steps,
        signature=None,
    )


def _position_state(env, x, y):
    """A HardMaze state with this position (heading and senses zero): what env.descriptor and
    env.reward read."""
    from envs.hardmaze import MazeState

    zero = jnp.zeros((), jnp.float32)
    return MazeState(fastsim.Pose(x, y, zero), jnp.zeros(len(env.robot.laser_angles_deg), jnp.float32),
                     jnp.zeros(2, jnp.float32))
