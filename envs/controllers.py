"""Policies decoded from flat genomes.

The thesis' controller (SERENE/STAX, `MLPController`) is a small fully connected network with one
scalar bias per layer (not one per neuron) and the activation 2*sigmoid(x) - 1 on every layer,
the output included. The genome layout is that of the authors' implementation: for each layer
its weight matrix (inputs x outputs, row-major) followed by its bias. A controller is a pair of
pure functions: `decode` once per rollout, `__call__` once per time step.

TAXONS' agents (GPaolo/taxons core/evolution/agents.py and genome.py, commit a2c7a102 /
8d00ac5d, the ICRA 2020 code) are different controllers with their own genes:
- `TaxonsMLP` (the Maze's FFNeuralAgent): layers with one bias per neuron, sigmoid on the hidden
  layers and tanh on the output, the output times `output_scale` (5: utils.action_formatting
  for Fastsim), and an action-length gene L: once t / T > L (t the step, T the horizon) the
  output is 0.
- `TaxonsDMP` (Billiard's DMPAgent with DMPPoly): per joint a(t) = sum_i w_i cos(t' / s)^i of
  the normalised time t' = t / T with a `scale` gene s, and the action-length gene L, which
  zeroes the output once t' / 500 > L (the code's test, with t' already normalised: in
  practice never).
Besides decoding, a controller may declare its `genes` (`Genes`): how each gene is drawn
initially, whether TAXONS' mutation draws it with the per-gene probability or always, and where
it is clipped after a mutation. `qdjax.genome` reads them (`genes="controller"`).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def squash(x):
    """2*sigmoid(x) - 1, computed as the identical and cheaper tanh(x / 2)."""
    return jnp.tanh(0.5 * x)


class _Layered:
    """What every layered network shares: layer sizes (inputs, hidden..., outputs), checked."""

    layer_sizes: tuple[int, ...]

    def __post_init__(self):
        if len(self.layer_sizes) < 2 or any(int(s) < 1 for s in self.layer_sizes):
            raise ValueError(f"layer_sizes={self.layer_sizes}: need at least two sizes >= 1")

    @property
    def input_size(self) -> int:
        return self.layer_sizes[0]

    @property
    def output_size(self) -> int:
        return self.layer_sizes[-1]


@dataclasses.dataclass(frozen=True)
class MLPController(_Layered):
    """Fully connected network with layer sizes (inputs, hidden..., outputs)."""

    layer_sizes: tuple[int, ...]

    @property
    def genome_size(self) -> int:
        s = self.layer_sizes
        return sum(a * b + 1 for a, b in zip(s[:-1], s[1:]))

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


@dataclasses.dataclass(frozen=True, eq=False)
class Genes:
    """Per-gene rules of a genome (arrays of length genome_size):
    normal      initial value N(0, 1), unclipped (else uniform in [init_low, init_high); a
                constant where the two are equal);
    per_gene    TAXONS' mutation draws the gene with the per-gene probability (else every time
                the agent is mutated);
    low, high   clipped to [low, high] after a mutation of its agent (NaN: the search's genome
                bounds; +-inf: unclipped)."""

    normal: np.ndarray
    init_low: np.ndarray
    init_high: np.ndarray
    per_gene: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @property
    def size(self) -> int:
        return int(self.normal.shape[0])

    @staticmethod
    def group(n: int, init="normal", per_gene: bool = True, clip="bounds") -> Genes:
        """n genes alike: init "normal", ("uniform", a, b) or ("constant", c); clip "bounds"
        (the search's), None (unclipped) or (low, high)."""
        if init == "normal":
            normal, a, b = True, 0.0, 0.0
        elif init[0] == "uniform":
            normal, a, b = False, float(init[1]), float(init[2])
        else:
            normal, a, b = False, float(init[1]), float(init[1])
        lo, hi = (np.nan, np.nan) if clip == "bounds" else (-np.inf, np.inf) if clip is None else clip
        full = lambda v, dtype=np.float32: np.full((n,), v, dtype)
        return Genes(full(normal, bool), full(a), full(b), full(per_gene, bool), full(lo), full(hi))

    @staticmethod
    def concat(groups) -> Genes:
        return Genes(*(np.concatenate([getattr(g, f.name) for g in groups]) for f in dataclasses.fields(Genes)))


@dataclasses.dataclass(frozen=True)
class TaxonsMLP(_Layered):
    """TAXONS' neural agent: layer sizes (inputs, hidden..., outputs), one bias per neuron,
    sigmoid hidden layers, tanh output times `output_scale`, zero after the action length.
    Genome: per layer its weights (inputs x outputs, row-major) then its biases; the action
    length last (the order of the code's `genome` list). Genes: weights and biases N(0, 1),
    each mutated with the per-gene probability; weights clipped to the genome bounds after a
    mutation, biases not; the action length U(0.5, 1), mutated whenever its agent is, clipped
    to [0.5, 1]."""

    layer_sizes: tuple[int, ...]
    horizon: int
    output_scale: float = 5.0

    def __post_init__(self):
        super().__post_init__()
        if int(self.horizon) < 1:
            raise ValueError(f"horizon={self.horizon}: must be >= 1")

    @property
    def genome_size(self) -> int:
        s = self.layer_sizes
        return sum(a * b + b for a, b in zip(s[:-1], s[1:])) + 1

    @property
    def genes(self) -> Genes:
        groups = []
        for a, b in zip(self.layer_sizes[:-1], self.layer_sizes[1:]):
            groups += [Genes.group(a * b, "normal", True, "bounds"), Genes.group(b, "normal", True, None)]
        groups.append(Genes.group(1, ("uniform", 0.5, 1.0), False, (0.5, 1.0)))
        return Genes.concat(groups)

    def decode(self, genome):
        """([(weights (in, out), biases (out,)), ...], action length)."""
        layers, i = [], 0
        for a, b in zip(self.layer_sizes[:-1], self.layer_sizes[1:]):
            layers.append((genome[i : i + a * b].reshape(a, b), genome[i + a * b : i + a * b + b]))
            i += a * b + b
        return layers, genome[i]

    def __call__(self, params, obs, t):
        layers, action_len = params
        x = obs
        for k, (w, b) in enumerate(layers):
            acc = b + x[..., 0, None] * w[0]  # elementwise, as MLPController (fuses under vmap)
            for i in range(1, w.shape[0]):
                acc = acc + x[..., i, None] * w[i]
            x = jnp.tanh(acc) if k == len(layers) - 1 else jax.nn.sigmoid(acc)
        active = jnp.asarray(t, jnp.float32) / self.horizon <= action_len
        return jnp.where(active, self.output_scale * x, 0.0)


@dataclasses.dataclass(frozen=True)
class TaxonsDMP:
    """TAXONS' polynomial DMP agent: per joint a(t) = sum_i w_i x^i, x = cos((t / T) / scale),
    zero once (t / T) / 500 > the action length. Genome: per joint its degree + 1 coefficients
    then its scale; the action length last. Genes (every one mutated whenever its agent is,
    none clipped but the action length): coefficients N(0, 1), scale 1, action length
    U(0.5, 1) clipped to [0, 1] (the agent's setter)."""

    n_joints: int
    horizon: int
    degree: int = 5

    @property
    def genome_size(self) -> int:
        return self.n_joints * (self.degree + 2) + 1

    @property
    def output_size(self) -> int:
        return self.n_joints

    @property
    def genes(self) -> Genes:
        joint = [Genes.group(self.degree + 1, "normal", False, None), Genes.group(1, ("constant", 1.0), False, None)]
        return Genes.concat(joint * self.n_joints + [Genes.group(1, ("uniform", 0.5, 1.0), False, (0.0, 1.0))])

    def decode(self, genome):
        """(coefficients (joints, degree + 1), scales (joints,), action length)."""
        per_joint = genome[:-1].reshape(self.n_joints, self.degree + 2)
        return per_joint[:, :-1], per_joint[:, -1], genome[-1]

    def __call__(self, params, obs, t):
        w, scale, action_len = params
        tn = jnp.asarray(t, jnp.float32) / self.horizon
        x = jnp.cos(tn / scale)
        powers = x[:, None] ** jnp.arange(self.degree + 1, dtype=jnp.float32)
        return jnp.where(tn / 500.0 <= action_len, (w * powers).sum(-1), 0.0)
