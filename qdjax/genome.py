"""Genomes: flat float32 vectors, their random initialisation, and the variation parts that make
offspring from parents.

Initial genomes are N(0, 1) clipped to the bounds ([-5, 5] by default). `Gaussian` adds
N(0, sigma^2) noise and clips: on every gene of every genome by default (SERENE/STAX, sigma =
0.05, the authors' value; the SERENE/STAX text says 0.5), or, as in TAXONS, on each gene with
probability `gene_prob` of each genome selected with probability `agent_prob`. `Resample`
ignores the parents and draws fresh random genomes (random search).

`genes` says whose rules apply gene by gene. `uniform`: every gene alike, as above. `controller`:
the controller's own (`envs.controllers.Genes`; without them, uniform): its initial values (TAXONS'
agents draw weights N(0, 1) unclipped, an action length U(0.5, 1), a DMP scale of 1), which
genes the per-gene probability applies to (the rest are mutated whenever their genome is) and
where each is clipped after a mutation (TAXONS: weights to the bounds, biases and DMP
parameters not at all, the action length to its own range; all genes of a mutated genome are
clipped, unmutated genomes are left alone). These are the ICRA code's agents
(GPaolo/taxons core/evolution/agents.py, commit a2c7a102): `FFNeuralAgent._mutate_layer` draws
each weight and bias with p = 0.2 and clips the weights, `DMPAgent.mutate` perturbs every
parameter, and both perturb the action length each time. A search binds its variation to its
task (`bind`), which is how a variation part reads the controller's genes.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from qdjax.config import Part, check_choice, check_number, setting

DEFAULT_BOUNDS = (-5.0, 5.0)
GENES = ("uniform", "controller")


def random_genomes(key, n: int, size: int, bounds=DEFAULT_BOUNDS):
    """(n, size) genomes drawn from N(0, 1), clipped to the bounds."""
    return jnp.clip(jax.random.normal(key, (n, size), jnp.float32), bounds[0], bounds[1])


def mutate(key, genomes, sigma: float, gene_prob: float = 1.0, agent_prob: float = 1.0, bounds=DEFAULT_BOUNDS):
    """Gaussian mutation of a batch (n, size), clipped to the bounds."""
    k_noise, k_gene, k_agent = jax.random.split(key, 3)
    noise = sigma * jax.random.normal(k_noise, genomes.shape, genomes.dtype)
    if gene_prob < 1.0:
        noise = jnp.where(jax.random.uniform(k_gene, genomes.shape) < gene_prob, noise, 0.0)
    if agent_prob < 1.0:
        chosen = jax.random.uniform(k_agent, genomes.shape[:1]) < agent_prob
        noise = jnp.where(chosen[:, None], noise, 0.0)
    return jnp.clip(genomes + noise, bounds[0], bounds[1])


def controller_genes(task):
    """The per-gene rules (`envs.controllers.Genes`) of a task's controller, or None: read from
    the task itself, a built-in environment's controller or a ResetStepTask's policy."""
    for owner in (task, getattr(getattr(task, "env", None), "controller", None), getattr(task, "policy", None)):
        genes = getattr(owner, "genes", None)
        if genes is not None:
            if genes.size != task.genome_size:
                raise ValueError(f"the controller declares {genes.size} genes for a genome of {task.genome_size}")
            return genes
    return None


def _clip_bounds(genes, bounds):
    """(low, high) arrays of the genes' clip ranges, NaN replaced by the search's bounds."""
    low = np.where(np.isnan(genes.low), bounds[0], genes.low).astype(np.float32)
    high = np.where(np.isnan(genes.high), bounds[1], genes.high).astype(np.float32)
    return jnp.asarray(low), jnp.asarray(high)


def initial_genomes(key, n: int, genes, bounds=DEFAULT_BOUNDS):
    """(n, size) genomes drawn by the genes' rules: N(0, 1) (unclipped) or uniform / constant."""
    k_normal, k_uniform = jax.random.split(key)
    shape = (n, genes.size)
    normal = jax.random.normal(k_normal, shape, jnp.float32)
    lo, hi = jnp.asarray(genes.init_low), jnp.asarray(genes.init_high)
    uniform = lo + (hi - lo) * jax.random.uniform(k_uniform, shape, jnp.float32)
    return jnp.where(jnp.asarray(genes.normal), normal, uniform)


def mutate_genes(key, genomes, sigma: float, gene_prob: float, agent_prob: float, genes, bounds=DEFAULT_BOUNDS):
    """TAXONS' agent mutation by the genes' rules: a genome is mutated with `agent_prob`; then its
    per-gene genes each with `gene_prob`, its other genes always, and all its genes are clipped
    to their ranges."""
    k_noise, k_gene, k_agent = jax.random.split(key, 3)
    noise = sigma * jax.random.normal(k_noise, genomes.shape, genomes.dtype)
    drawn = (jax.random.uniform(k_gene, genomes.shape) < gene_prob) | ~jnp.asarray(genes.per_gene)
    low, high = _clip_bounds(genes, bounds)
    mutated = jnp.clip(genomes + jnp.where(drawn, noise, 0.0), low, high)
    chosen = jax.random.uniform(k_agent, genomes.shape[:1]) < agent_prob
    return jnp.where(chosen[:, None], mutated, genomes)


class Variation(Part):
    """How offspring genomes are made from parent genomes: `self(key, parents, bounds)`, and the
    initial genomes: `initial(key, n, size, bounds)`."""

    KINDS = {}

    def __call__(self, key, parents, bounds):
        raise NotImplementedError

    def initial(self, key, n: int, size: int, bounds):
        return random_genomes(key, n, size, bounds)

    def bind(self, task) -> Any:
        """The variation a search on `task` calls (itself, unless it reads the task's genes)."""
        return self


@dataclasses.dataclass(frozen=True)
class Bound:
    """A variation part bound to a controller's genes (what `bind` returns for genes=controller)."""

    part: Variation
    genes: Any

    def __call__(self, key, parents, bounds):
        return self.part.apply_genes(key, parents, bounds, self.genes)

    def initial(self, key, n: int, size: int, bounds):
        return initial_genomes(key, n, self.genes, bounds)


class _WithGenes(Variation):
    def _validate_genes(self, name: str) -> None:
        check_choice(f"{name}.genes", self.genes, GENES)

    def bind(self, task):
        genes = controller_genes(task) if self.genes == "controller" else None
        return self if genes is None else Bound(self, genes)


@dataclasses.dataclass(frozen=True)
class Gaussian(_WithGenes):
    kind = "gaussian"
    summary = "Gaussian mutation clipped to the genome bounds"
    sigma: float = setting(0.05, "mutation standard deviation (the authors' code; the SERENE/STAX text says 0.5)")
    gene_prob: float = setting(1.0, "probability that a gene is mutated (TAXONS: 0.2)")
    agent_prob: float = setting(1.0, "probability that a genome is mutated at all (TAXONS: 0.9)")
    genes: str = setting("uniform", "uniform: every gene alike; controller: the controller's rules per gene "
                                    "(TAXONS' agents: initial values, which genes gene_prob applies to, clipping)")

    def validate(self, name: str) -> None:
        check_number(f"{name}.sigma", self.sigma, 0.0, low_open=True)
        for p in ("gene_prob", "agent_prob"):
            check_number(f"{name}.{p}", getattr(self, p), 0.0, 1.0, low_open=True)
        self._validate_genes(name)

    def __call__(self, key, parents, bounds):
        return mutate(key, parents, self.sigma, self.gene_prob, self.agent_prob, bounds)

    def apply_genes(self, key, parents, bounds, genes):
        return mutate_genes(key, parents, self.sigma, self.gene_prob, self.agent_prob, genes, bounds)


@dataclasses.dataclass(frozen=True)
class Resample(_WithGenes):
    kind = "resample"
    summary = "fresh random genomes, whatever the parents (random search)"
    genes: str = setting("uniform", "uniform: N(0, 1) clipped; controller: the controller's initial values per gene")

    def validate(self, name: str) -> None:
        self._validate_genes(name)

    def __call__(self, key, parents, bounds):
        return random_genomes(key, parents.shape[0], parents.shape[-1], bounds)

    def apply_genes(self, key, parents, bounds, genes):
        return initial_genomes(key, parents.shape[0], genes, bounds)
