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
