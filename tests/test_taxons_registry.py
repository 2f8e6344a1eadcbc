"""The TAXONS family's registry entries as compositions (what the ICRA code ran), the command
line's environment defaults, and RNS's per-evaluation draw under the ICRA loop."""
from __future__ import annotations

import json

import jax
import numpy as np

import envs
import qdjax
from qdjax import algorithms
from qdjax.archive import Best, Random
from qdjax.descriptors import GenomeDescriptor, GroundTruth, RandomDescriptor
from qdjax.genome import Gaussian, Resample
from qdjax.scheduler import EveryGeneration
from qdjax.selection import Offspring, ReplaceWorst

ICRA_NAMES = ("taxons", "taxo_n", "taxo_s", "nt", "ns_icra", "pns_icra", "rns_icra", "rs_icra")


def test_icra_compositions():
    for name in ICRA_NAMES[:-1]:
        c = algorithms.resolve(name).config
        assert c.generation.population == 100 and c.generation.offspring_per_parent == 1 and c.generation.k == 15
        assert isinstance(c.selection, ReplaceWorst) and c.selection.copies == 5
        assert c.archive == Best(per_generation=5, once=True)
        assert c.variation == Gaussian(sigma=0.05, gene_prob=0.2, agent_prob=0.9, genes="controller")
        assert isinstance(c.scheduler, EveryGeneration)
    crit = {n: algorithms.resolve(n).config.selection.criterion_kind for n in ICRA_NAMES[:-1]}
    assert crit == {"taxons": "alternate", "taxo_n": "novelty", "taxo_s": "surprise", "nt": "novelty",
                    "ns_icra": "novelty", "pns_icra": "novelty", "rns_icra": "novelty"}
    assert algorithms.resolve("taxons").config.selection.warmup == 30
    d = algorithms.resolve("taxons").config.descriptor
    assert (d.autoencoder, d.frames, d.schedule, d.interval, d.unit, d.epochs, d.validation, d.data) == (
        "taxons", 1, "every", 30, "generation", 5, 0.0, ("recent", "archive"))
    assert d.train and not algorithms.resolve("nt").config.descriptor.train
    assert isinstance(algorithms.resolve("ns_icra").config.descriptor, GroundTruth)
    assert isinstance(algorithms.resolve("pns_icra").config.descriptor, GenomeDescriptor)
    assert algorithms.resolve("rns_icra").config.descriptor == RandomDescriptor(dim=10)
    rs = algorithms.resolve("rs_icra").config
    assert isinstance(rs.selection, Offspring) and rs.variation == Resample(genes="controller")
    assert rs.archive == Random(per_generation=5) and rs.generation.population == 5


def test_env_defaults():
    for name in ICRA_NAMES:
        assert algorithms.env_params(name, "hardmaze") == {"controller_kind": "taxons"}
        assert algorithms.env_params(name, "billiard") == {"controller_kind": "taxons"}
        assert algorithms.env_params(name, "curling") == {}  # no such setting there
    assert algorithms.env_params("taxons", "hardmaze", {"controller_kind": "serene"}) == {"controller_kind": "serene"}
    for name in ("ns", "stax", "serene"):
        assert algorithms.env_params(name, "hardmaze") == {}


def test_icra_sizes_on_the_maze():
    algo = qdjax.make("taxons", envs.make_env("hardmaze", controller_kind="taxons"), 100_000)
    assert algo.task.genome_size == 43 and algo.offspring_size == 100
    assert algo.n_steps == 999  # 1000 generations of 100, the first being the initial population
    assert algo.archive_capacity == 5 * 1000


def test_cli_applies_and_records_the_env_defaults(tmp_path):
    from qdjax.cli import main

    common = ["--budget", "30", "--no-progress", "--no-plots", "--set", "generation.population=10",
              "--set", "generation.k=5", "--set", "env.episode_length=20"]
    main(["run", "ns_icra", "hardmaze", "--out", str(tmp_path / "a"), *common])
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["env_params"] == {"controller_kind": "taxons", "episode_length": 20}
    with np.load(tmp_path / "a" / "archive_seed0.npz") as f:
        assert f["genome"].shape[1] == 43 and f["genome"].shape[0] == 15  # generations 0, 1, 2 archive 5
    main(["run", "ns_icra", "hardmaze", "--out", str(tmp_path / "b"), *common, "--set", "env.controller_kind=serene"])
    assert json.loads((tmp_path / "b" / "config.json").read_text())["env_params"]["controller_kind"] == "serene"


def test_rns_redraws_at_every_evaluation():
    """The ICRA code draws the random vector in evaluate_agent, and every agent is re-evaluated
    each generation: an unmutated agent gets a new descriptor."""
    algo = qdjax.make("rns_icra", envs.make_env("point2d"), 60, generation={"population": 20, "k": 5})
    s = jax.jit(algo.init)(jax.random.key(0))
    parents = s.population
    s, _ = jax.jit(algo.step)(s)
    same = np.all(np.asarray(s.offspring.genome) == np.asarray(parents.genome), axis=1)
    assert same.any()
    d0, d1 = np.asarray(parents.descriptor)[same], np.asarray(s.offspring.descriptor)[same]
    assert np.all(np.abs(d0 - d1).max(axis=1) > 0)
    assert d1.min() >= 0 and d1.max() < 1 and d1.shape[1] == 10


def test_taxons_stax_composition_and_show(capsys):
    """The STAX chapter's TAXONS (STAX code: searcher.py exp_type TAXONS, evolvers/taxons.py,
    parameters.py): NS's loop and sizes, random archive of 5, sigma 0.05 on all genes, novelty
    or surprise drawn every generation, the STAX AE of the final frame on STAX's chunk schedule,
    <= 101 epochs, 20% validation, archive + population + offspring."""
    from qdjax.cli import main
    from qdjax.exploitation import NoExploitation
    from qdjax.scheduler import Alternating
    from qdjax.selection import Alternate

    c = algorithms.resolve("taxons_stax").config
    assert (c.generation.population, c.generation.offspring_per_parent, c.generation.k) == (100, 2, 15)
    assert c.archive == Random(per_generation=5)
    assert c.variation == Gaussian(sigma=0.05, gene_prob=1.0, agent_prob=1.0)
    assert c.selection == Alternate(warmup=0, p_surprise=0.5)
    assert c.scheduler == Alternating(chunk_size=1000) and isinstance(c.exploitation, NoExploitation)
    d = c.descriptor
    assert (d.autoencoder, d.ae_init, d.frames, d.schedule, d.unit, d.epochs, d.validation, d.data, d.train) == (
        "stax", "torch", 1, "growing", "chunk", 101, 0.2, ("archive", "population", "offspring"), True)
    assert algorithms.resolve("taxons_stax").env_defaults == ()
    main(["show", "taxons_stax"])
    out = capsys.readouterr().out
    assert out.startswith("taxons_stax (TAXONS (STAX chapter)):")
    for line in ("descriptor.autoencoder = stax", "descriptor.epochs = 101", "descriptor.unit = chunk",
                 "selection = alternate", "selection.warmup = 0", "archive = random", "scheduler.chunk_size = 1000"):
        assert line in out, line


def test_stax_family_trains_at_most_101_epochs():
    """The STAX code's training loop (`while epoch <= max_training_epochs = 100`, the increment
    first) runs up to 101 epochs, for every STAX variant that trains."""
    for name in ("stax", "stax_single", "stax_alt_multi", "stax_alt_single", "stax_reset", "taxons_stax"):
        assert algorithms.resolve(name).config.descriptor.epochs == 101, name


def test_taxons_stax_tiny_run_trains_after_chunks_1_and_3():
    """Chunks of 60 evaluations with 10 agents and 20 offspring: the initial 10 count in chunk 1
    (the STAX code's budget_chunk -= pop_size), so the chunks end at 70, 130, 190, 250
    evaluations; the autoencoder trains after chunks 1 and 3."""
    algo = qdjax.make("taxons_stax", envs.make_env("point2d"), 250, generation={"population": 10, "k": 5},
                      scheduler={"chunk_size": 60}, descriptor={"epochs": 2})
    assert algo.n_steps == 4
    s = jax.jit(algo.init)(jax.random.key(0))
    step = jax.jit(algo.step)
    evaluations, trainings = [], []
    for _ in range(algo.n_steps):
        s, m = step(s)
        evaluations.append(int(m["evaluations"]))
        trainings.append(int(m["ae_trainings"]))
    assert evaluations == [70, 130, 190, 250]
    assert trainings == [1, 1, 2, 2]
    assert int(s.archive.count) == 5 * 12  # 12 generations, 5 random offspring each
    assert np.isfinite(np.asarray(s.population.surprise)).all()
