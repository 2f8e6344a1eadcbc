"""The fused rollout kernels lower to Triton for a CUDA GPU, checked on the CPU.

JAX lowers a program for another platform than the one it runs on (`lower(lowering_platforms=
("cuda",))`), which for a `pallas_call` runs Pallas' Triton lowering rules: every operation of
the kernel must have one, and the block shapes must suit Triton. This is what fails first when a
kernel uses an operation the GPU backend lacks, and the interpret-mode tests cannot see it.
Compiling the Triton module to GPU code takes the `triton` package (`benchmarks/kernels.py
resources`, which reads the registers and spills); timing it takes a GPU."""
from __future__ import annotations

import jax
import pytest

from envs import kernels, make_env
from qdjax.genome import random_genomes

ENVS = {"hardmaze": {}, "collectball": {}, "curling": {}, "billiard": {}, "billiard_taxons": {"controller_kind": "taxons"}}


@pytest.mark.parametrize("with_render", [False, True], ids=["plain", "render"])
@pytest.mark.parametrize("name", list(ENVS))
def test_kernel_lowers_to_triton_for_cuda(name, with_render):
    env = make_env(name.split("_")[0], episode_length=20, **ENVS[name])
    genomes = random_genomes(jax.random.PRNGKey(0), 200, env.controller.genome_size)
    fn = jax.jit(lambda g: kernels.fused_rollout(env, g, (9, 19), with_render=with_render, interpret=False))
    text = fn.trace(genomes).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("__gpu$xla.gpu.triton") == 1  # one kernel for the whole episode
    assert "grid_x = 13" in text  # 200 genomes in blocks of 16


def test_the_lowering_check_sees_an_operation_triton_lacks(monkeypatch):
    """Negative control: the projection's first-maximum scan written as jnp.argmax over the six
    depths stacked into one array does not lower (Pallas' Triton rules stack two arrays only)."""
    from envs import kernels_table

    monkeypatch.setattr(kernels_table, "_first_max", lambda values: jax.numpy.argmax(jax.numpy.stack(values), 0))
    env = make_env("curling", episode_length=20)
    genomes = random_genomes(jax.random.PRNGKey(0), 200, env.controller.genome_size)
    fn = jax.jit(lambda g: kernels.fused_rollout(env, g, (19,), interpret=False).descriptor)
    with pytest.raises(Exception, match="supported in Triton"):
        fn.trace(genomes).lower(lowering_platforms=("cuda",))


def test_laser_tiles_put_the_genomes_last():
    """The lasers' tiles of checks are (n_checks, block): Triton spreads a tile's last axis over
    a warp's threads and gives the per-genome vectors the tile's layout, so with the genomes
    first every thread held every genome's weights and state (255 registers and 5.6 KB of
    spills per thread for HardMaze; 149 and 32 B since, compiled for sm_90 by triton 3.9)."""
    env = make_env("hardmaze", episode_length=4)
    genomes = random_genomes(jax.random.key(0), 16, env.controller.genome_size)
    fn = jax.jit(lambda g: kernels.fused_rollout(env, g, (3,), interpret=False, num_warps=2))
    text, params = kernels.triton_module(fn, genomes)
    assert params == {"grid_x": 1, "num_stages": 3, "num_warps": 2}
    n_checks = kernels.Tables.of(env.pixels).n_checks
    assert f"tensor<{n_checks}x16xi32>" in text and f"tensor<16x{n_checks}xi32>" not in text


@pytest.mark.parametrize("name", list(ENVS))
def test_kernels_avoid_what_other_jax_releases_cannot_lower(name):
    """The lowering above runs this jax's Triton rules only. jax 0.11.2 (the GPU machine's) failed
    on HardMaze's kernel, which lowered here: its jnp.sinc negates a constant. No kernel calls a
    jax.numpy function outside the ones seen lowering there, nor a one-operand operation on a
    constant. What this cannot see: a Triton rule of another release that fails on operations
    that lower here (only a GPU run of that release shows it: benchmarks/kernels.py)."""
    env = make_env(name.split("_")[0], episode_length=20, **ENVS[name])
    genomes = random_genomes(jax.random.key(0), 32, env.controller.genome_size)
    fn = lambda g: kernels.fused_rollout(env, g, (9, 19), with_render=True, interpret=False)
    assert kernels.lowering_hazards(fn, genomes) == []


def test_the_hazard_check_sees_jnp_sinc_and_a_negated_constant(monkeypatch):
    """Negative controls: the drive's arc through jnp.sinc again (what failed on jax 0.11.2), and
    a kernel negating a constant (the rule that failed there)."""
    import numpy as np
    from jax.experimental import pallas as pl

    from envs import fastsim

    monkeypatch.setattr(fastsim, "sinc", jax.numpy.sinc)
    env = make_env("hardmaze", episode_length=4)
    genomes = random_genomes(jax.random.key(0), 16, env.controller.genome_size)
    hazards = kernels.lowering_hazards(lambda g: kernels.fused_rollout(env, g, (3,), interpret=False), genomes)
    assert hazards and all("sinc" in h for h in hazards)

    def kernel(x_ref, o_ref):
        o_ref[...] = x_ref[...] + jax.lax.neg(np.float32(2.0))

    fn = lambda x: pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((16,), np.float32), interpret=True)(x)
    assert any(h.startswith("neg of the constant") for h in kernels.lowering_hazards(fn, np.zeros(16, np.float32)))


def test_fused_by_default_on_a_gpu_only_and_env_fused_false_opts_out(monkeypatch):
    hardmaze, off = make_env("hardmaze", episode_length=4), make_env("hardmaze", episode_length=4, fused=False)
    assert not kernels.use_fused(hardmaze)  # this CPU: the jnp rollout
    assert not kernels.use_fused(make_env("redundant_arm"))  # no kernel
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert kernels.use_fused(hardmaze) and kernels.use_fused(hardmaze, with_render=True)
    assert not kernels.use_fused(off) and not kernels.use_fused(hardmaze, fused=False)
    assert not kernels.use_fused(make_env("hardmaze", episode_length=4, lasers="exact"))  # no kernel for it
    assert kernels.use_fused(off, fused=True)  # an explicit True wins


def test_a_kernel_that_does_not_lower_is_an_error_naming_the_env_and_the_opt_out(monkeypatch):
    from envs import kernels_table

    env = make_env("curling", episode_length=20)
    kernels.check_lowers(env, 200, (19,), False, "cuda")  # lowers: no error
    monkeypatch.setattr(kernels_table, "_first_max", lambda values: jax.numpy.argmax(jax.numpy.stack(values), 0))
    other = make_env("curling", episode_length=20)  # another env object: not in the check's cache
    with pytest.raises(kernels.FusedKernelError, match=r"fused curling rollout does not lower.*env\.fused=false"):
        kernels.check_lowers(other, 200, (19,), False, "cuda")
