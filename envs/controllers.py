"""Policies decoded from flat genomes.

The thesis' controller is a small fully connected network with one scalar bias per layer (not one
per neuron) and the activation 2*sigmoid(x) - 1 on every layer, the output included. The genome
layout is that of the authors' implementation: for each layer its weight matrix (inputs x
outputs, row-major) followed by its bias. A controller is a pair of pure functions: `decode` once
per rollout, `__call__` once per time step.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp


def squash(x):
    """2*sigmoid(x) - 1, computed as the identical and cheaper tanh(x / 2)."""
    return jnp.tanh(0.5 * x)


@dataclasses.dataclass(frozen=True)
class MLPController:
    """Fully connected network with layer sizes (inputs, hidden..., outputs)."""

    layer_sizes: tuple[int, ...]

    def __post_init__(self):
        if len(self.layer_sizes) < 2 or any(int(s) < 1 for s in self.layer_sizes):
            raise ValueError(f"layer_sizes={self.layer_sizes}: need at least two sizes >= 1")

    @property
    def genome_size(self) -> int:
        s = self.layer_sizes
        return sum(a * b + 1 for a, b in zip(s[:-1], s[1:]))

    @property
    def input_size(self) -> int:
        return self.layer_sizes[0]

    @property
    def output_size(self) -> int:
        return self.layer_sizes[-1]

    def decode(self, genome) -> list[tuple[Any, Any]]:
        """[(weights (in, out), scalar bias), ...] from a flat genome."""
        params, i = [], 0
        for a, b in zip(self.layer_sizes[:-1], self.layer_sizes[1:]):
            w = genome[i : i + a * b].reshape(a, b)
            params.append((w, genome[i + a * b]))
            i += a * b + 1
        return params

    def __call__(self, params, obs, t=None):
        x = obs
        for w, b in params:
            # The products are added one input at a time: under vmap over genomes a matmul
            # becomes tiny batched GEMMs and a .sum() a reduction, each its own GPU kernel per
            # layer and time step, while this stays elementwise and fuses with the env's step.
            acc = b + x[..., 0, None] * w[0]
            for i in range(1, w.shape[0]):
                acc = acc + x[..., i, None] * w[i]
            x = squash(acc)
        return x


@dataclasses.dataclass(frozen=True)
class PolynomialDMP:
    """TAXONS' open-loop policy: per joint a polynomial of degree `degree` in x = cos(t / T),
    a(t) = sum_i w_i x^i, with T the episode length (time is normalised as in the original).
    The genome is the (joints, degree + 1) coefficients, row-major."""

    n_joints: int
    horizon: int
    degree: int = 5

    @property
    def genome_size(self) -> int:
        return self.n_joints * (self.degree + 1)

    @property
    def output_size(self) -> int:
        return self.n_joints

    def decode(self, genome):
        return genome.reshape(self.n_joints, self.degree + 1)

    def __call__(self, params, obs, t):
        x = jnp.cos(jnp.asarray(t, jnp.float32) / self.horizon)
        powers = x ** jnp.arange(self.degree + 1, dtype=jnp.float32)
        return (params * powers).sum(-1)
