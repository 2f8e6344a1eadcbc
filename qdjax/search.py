"""The one search: a composition of parts, its state, and the loop every algorithm shares.

`SearchConfig` is a frozen composition of parts — a descriptor space, an exploration selection,
an archive policy, an exploitation, a scheduler, a variation and the generation's sizes — and
`Search(config, task, budget)` runs it: `init(key) -> SearchState` and
`step(SearchState) -> (SearchState, Metrics)` are pure, `jax.jit(step)` compiles one step and
`jax.vmap` runs many seeds. One step is what the scheduler makes of it: a generation (NS), an
exploration chunk and an exploitation chunk (SERENE), one exploitation iteration (CMA-ME).

The exploration generation is the same for every algorithm: parents breed offspring
(`Selection.parents`-like breeding, `Variation`), the offspring are evaluated and described,
the exploitation part watches them (SERENE's candidates), novelty is measured against parents,
offspring, the archive and the exploitation's reference (SERENE's reward archive), the
selection picks the survivors and the archive policy what is archived. Budgets are exact: the
last generation of a chunk evaluates only what is left, the rest of it masked out. Two flags of
the selection change this for the ICRA TAXONS loop (`selection.ReplaceWorst`): without
`parents_in_reference` the parents are left out of the novelty reference (the re-evaluated
offspring are the population), and with `selects_initial` the evaluated initial population is
selected and archived as generation 0. The variation is bound to the task (`Variation.bind`),
so that it can follow the controller's per-gene rules, and it also draws the initial genomes.

Every batch of evaluations is a `request` and an `absorb`, so the same search runs in two ways:
`step` (evaluation inside the compiled program, `task.evaluate`) and `ask`/`tell` (a simulator
outside JAX evaluates the genomes `ask` returns): `ask` and `tell` walk the phases one batch at
a time, and `tell` also runs the transitions that evaluate nothing (chunk ends, trainings, the
scheduler's decisions) up to the next batch.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs.base import accelerator_unroll
from qdjax import archive as archive_lib
from qdjax import descriptors, genome, learned, novelty
from qdjax import exploitation as exploitation_lib
from qdjax import scheduler as scheduler_lib
from qdjax import selection as selection_lib
from qdjax.config import Part, check_int, check_number, fail, per_backend, setting
from qdjax.exploitation import Request
from qdjax.individuals import Individuals, concat, take, zeros_like_batch
from qdjax.metrics import ARCHIVED_REWARD, PROGRESS_FIELDS, Field, Metrics, Progress, best_per_area, empty_progress
from qdjax.scheduler import EXPLOIT, EXPLORE, NONE
from qdjax.task import Outcome, as_task, check_outcome, is_env, n_areas, outcome_shapes, pad_outcome


class Generation(Part):
    KINDS = {}


@dataclasses.dataclass(frozen=True)
class Sizes(Generation):
    kind = "sizes"
    summary = "the exploration's population, offspring and novelty neighbourhood, and the genome bounds"
    population: int = setting(100, "M, genomes in the population (and the initial random batch)")
    offspring_per_parent: int = setting(2, "m, offspring per parent: lambda = M m evaluations per generation")
    k: int = setting(15, "nearest neighbours for novelty")
    genome_low: float = setting(genome.DEFAULT_BOUNDS[0], "lower genome bound")
    genome_high: float = setting(genome.DEFAULT_BOUNDS[1], "upper genome bound")

    def validate(self, name: str) -> None:
        check_int(f"{name}.population", self.population, 1)
        check_int(f"{name}.offspring_per_parent", self.offspring_per_parent, 1)
        check_int(f"{name}.k", self.k, 1)
        check_number(f"{name}.genome_low", self.genome_low, -math.inf)
        check_number(f"{name}.genome_high", self.genome_high, -math.inf)
        if not self.genome_low < self.genome_high:
            fail(f"{name}.genome_low", self.genome_low, f"must be < genome_high ({self.genome_high})")


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """An algorithm: one value per part (`qdjax show ALGO` prints them with their settings)."""

    descriptor: descriptors.DescriptorSpace = descriptors.GroundTruth()
    selection: selection_lib.Selection = selection_lib.Novelty()
    archive: archive_lib.ArchivePolicy = archive_lib.Random()
    exploitation: exploitation_lib.Exploitation = exploitation_lib.NoExploitation()
    scheduler: scheduler_lib.Scheduler = scheduler_lib.EveryGeneration()
    variation: genome.Variation = genome.Gaussian()
    generation: Generation = Sizes()
    unroll: int = setting(0, "env steps per iteration of the compiled rollout loop; 0 = automatic: 1 on a CPU, "
                             "the env's accelerator_unroll elsewhere")


# Phases of the ask/tell walk. Exploitation phases follow, numbered from EXPLOIT_PHASES.
INIT, EXPLORE_PHASE, EXPLORE_END, EXPLOIT_END, CHUNK_END, STEP_START, DONE = range(7)
EXPLOIT_PHASES = 7


@flax.struct.dataclass
class Control:
    phase: jax.Array  # where the search stands (one of the phases above)
    left: jax.Array  # evaluations left in the current chunk
    generations_left: jax.Array  # generations left in the current exploration chunk
    position: jax.Array  # the chunk's position in the step (the scheduler's plan)


@flax.struct.dataclass
class SearchState:
    key: jax.Array
    population: Individuals  # (M,)
    novelty: jax.Array  # (M,) novelty of the population when it was selected
    offspring: Individuals  # (lambda,) the last generation's
    offspring_valid: jax.Array  # (lambda,)
    archive: Any  # the archive policy's archive
    descriptor: Any  # the descriptor space's state (the learner), or None
    exploitation: Any  # the exploitation part's state, or None
    scheduler: scheduler_lib.SchedulerState
    progress: Progress
    generation: jax.Array  # exploration generations run
    control: Control


class Search:
    """A configured search on one task and budget: `init`/`step` (compiled), `ask`/`tell` (a
    simulator outside JAX), `metrics`, `archives`, and `n_steps` (steps that spend the budget)."""

    def __init__(self, config: SearchConfig, task, budget: int, name: str = "search"):
        check_int("budget", budget, 1, 2**31 - 1)  # evaluations are counted in int32
        self.name, self.budget = name, int(budget)
        for f in dataclasses.fields(config):
            value = getattr(config, f.name)
            if isinstance(value, Part):
                value.validate(f.name)
        check_int("unroll", config.unroll, 0)
        if is_env(task):
            unroll = config.unroll or per_backend(1, accelerator_unroll(task))
        else:
            unroll = config.unroll or 1
        x = config.exploitation
        if hasattr(x, "resolved"):  # automatic settings made explicit, then checked again
            x = x.resolved(self.budget)
            x.validate("exploitation")
        self.config = c = dataclasses.replace(config, exploitation=x, unroll=unroll)
        self.task = as_task(task, c.descriptor.needs(), unroll)
        self.descriptor, self.selection, self.archive_policy = c.descriptor, c.selection, c.archive
        self.exploitation, self.scheduler = c.exploitation, c.scheduler
        self.variation = c.variation.bind(self.task)  # a variation may read the controller's genes
        self._validate()
        generations = self.scheduler.max_generations(self) if self.scheduler.explores else 0
        if self.selects_initial:
            generations += 1  # the initial population is selected and archived as generation 0
        self.archive_capacity = self.archive_policy.capacity(generations, self.exploitation.archive_additions(self))
        self._ask_tell = None

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def pop_size(self) -> int:
        return self.config.generation.population

    @property
    def offspring_size(self) -> int:
        return self.pop_size * self.config.generation.offspring_per_parent

    @property
    def k(self) -> int:
        return self.config.generation.k

    @property
    def bounds(self) -> tuple[float, float]:
        return (self.config.generation.genome_low, self.config.generation.genome_high)

    @property
    def n_areas(self) -> int:
        return n_areas(self.task)

    @property
    def n_steps(self) -> int:
        return self.scheduler.n_steps(self)

    @property
    def scheduler_chunk(self) -> int:
        return self.scheduler.chunk_size

    @property
    def archive_policy_per_generation(self) -> int:
        """N_Q, entries archived per generation; also the size of an emitter's novelty feedback
        (5 with an archive that has no N_Q, the grid)."""
        return self.archive_policy.per_generation or 5

    @property
    def reference_size(self) -> int:
        """Rows of the exploration's novelty reference set (population, offspring, archive, and
        the exploitation's sets)."""
        archive_rows = self.archive_policy.rows(self.archive_capacity, self.task)
        return self.pop_size + self.offspring_size + archive_rows + self.exploitation.reference_rows()

    @property
    def selects_initial(self) -> bool:
        return self.scheduler.explores and self.selection.selects_initial

    @property
    def needs_novelty(self) -> bool:
        return self.scheduler.explores and (self.selection.needs_novelty or self.archive_policy.needs_criterion)

    def _validate(self) -> None:
        """The rules that involve several parts: the generation's here, each part's own
        `check(search)` for what it needs of the others (its settings were validated alone)."""
        m, lam = self.pop_size, self.offspring_size
        if self.selection.needs_surprise and not self.descriptor.learned:
            fail("selection", self.selection.kind, "selects on surprise, which needs descriptor=learned")
        per_gen = self.archive_policy.per_generation
        if self.scheduler.explores and per_gen > lam:
            fail("archive.per_generation", per_gen, f"must be <= the offspring per generation ({lam})")
        if self.needs_novelty and self.k >= m + lam:
            fail("generation.k", self.k, f"must be < the smallest reference set, population + offspring = {m + lam}")
        has_exploitation = bool(self.exploitation.phases)
        if not has_exploitation and not self.scheduler.explores:
            fail("scheduler", self.scheduler.kind, "explores nothing and there is no exploitation")
        if has_exploitation and not self.scheduler.exploits:
            fail("exploitation", self.exploitation.kind,
                 f"needs a scheduler with exploitation chunks (scheduler={self.scheduler.kind} has none): "
                 "e.g. --set scheduler=alternating")
        for part in (self.descriptor, self.selection, self.archive_policy, self.exploitation, self.scheduler):
            part.check(self)
        first = m + (lam if self.scheduler.explores else self.exploitation.chunk_evaluations(self))
        if self.budget < first:
            fail("budget", self.budget, f"must cover the initial population and one generation (>= {first})")

    # -- evaluation -------------------------------------------------------------------------------
    def individuals(self, descriptor_state, key, genomes, outcome: Outcome) -> Individuals:
        """Describe a batch (B, G) of evaluated genomes in the search's descriptor space."""
        desc, surprise = self.descriptor.describe(self.task, descriptor_state, key, genomes, outcome)
        return Individuals(genome=genomes, descriptor=desc, point=outcome.descriptor, reward=outcome.reward,
                           area=outcome.area, render_states=outcome.render_states if self.descriptor.learned else None,
                           surprise=surprise)

    def evaluate(self, key, genomes, descriptor_state=None) -> Individuals:
        """Evaluate and describe genomes of any batch shape (..., G) into Individuals of that shape."""
        shape = genomes.shape[:-1]
        flat = genomes.reshape(-1, genomes.shape[-1])
        outcome = self.task.evaluate(flat, jax.random.fold_in(key, 1))
        ind = self.individuals(descriptor_state, key, flat, outcome)
        return jax.tree.map(lambda x: x.reshape(shape + x.shape[1:]), ind)

    def evaluate_request(self, s: SearchState, req: Request) -> Individuals:
        return self.evaluate(req.key, req.genomes, s.descriptor)

    # -- state --------------------------------------------------------------------------------------
    def _example(self) -> Individuals:
        """One unbatched entry of the Individuals this search stores, zero-filled."""
        shapes = outcome_shapes(self.task, self.descriptor.needs())
        learned = self.descriptor.learned
        return Individuals(
            genome=jnp.zeros((self.task.genome_size,), jnp.float32),
            descriptor=jnp.zeros((self.descriptor.size(self.task),), jnp.float32),
            point=shapes.descriptor, reward=shapes.reward, area=shapes.area,
            render_states=shapes.render_states if learned else None, surprise=jnp.float32(0) if learned else None)

    def start(self, key) -> SearchState:
        """A search with nothing evaluated yet, at the INIT phase of ask/tell."""
        key0 = jax.random.split(key, 3)[0]
        example = self._example()
        state = self.descriptor.init(jax.random.fold_in(key0, 1), self.task, self)
        return SearchState(
            key=key,
            population=zeros_like_batch(example, self.pop_size),
            novelty=jnp.zeros((self.pop_size,), jnp.float32),
            offspring=zeros_like_batch(example, self.offspring_size),
            offspring_valid=jnp.zeros((self.offspring_size,), bool),
            archive=self.archive_policy.init(example, self.archive_capacity, self.task, slots=self.offspring_size),
            descriptor=state,
            exploitation=self.exploitation.init(self, example),
            scheduler=scheduler_lib.init_scheduler(),
            progress=empty_progress(self.task),
            generation=jnp.int32(0),
            control=Control(phase=jnp.int32(INIT), left=jnp.int32(0), generations_left=jnp.int32(0),
                            position=jnp.int32(0)),
        )

    def _request_init(self, s: SearchState) -> Request:
        _, k_genomes, k_desc = jax.random.split(s.key, 3)
        genomes = self.variation.initial(k_genomes, self.pop_size, self.task.genome_size, self.bounds)
        return Request(genomes, jnp.ones((self.pop_size,), bool), k_desc)

    def _absorb_init(self, s: SearchState, req: Request, population: Individuals) -> SearchState:
        k_initial = jax.random.fold_in(s.key, 5)
        if self.exploitation.records_initial:
            progress = s.progress.record(self.task, population, req.valid)
        else:  # CMA-ME's initial genomes only seed its emitters: spent, not counted as found
            progress = s.progress.count(req.valid)
        s = s.replace(key=jax.random.split(s.key, 3)[0], population=population, progress=progress,
                      archive=self.archive_policy.add_initial(self.task, s.archive, population),
                      control=s.control.replace(phase=jnp.int32(STEP_START)))
        if self.selects_initial:
            s = self._select_initial(s, k_initial, population)
        return self.exploitation.after_init(self, s, req.key)

    def _select_initial(self, s: SearchState, key, population: Individuals) -> SearchState:
        """Generation 0 of a selection that `selects_initial` (the ICRA TAXONS loop): the evaluated
        initial population is judged, selected and archived as if it were the offspring of a
        generation without parents (its offspring count equals the population's)."""
        m = self.pop_size
        union = concat(population, population)
        mask = jnp.concatenate([jnp.zeros((m,), bool), jnp.ones((m,), bool)])
        survivors, nov, archive = self._select(s, key, union, mask, population, jnp.ones((m,), bool))
        return s.replace(population=take(union, survivors), novelty=nov[survivors], archive=archive,
                         generation=s.generation + 1)

    def init(self, key) -> SearchState:
        """The search after evaluating its initial random population, ready for `step`."""
        s = self.start(key)
        req = self._request_init(s)
        return self._absorb_init(s, req, self.evaluate_request(s, req))

    # -- the exploration generation -----------------------------------------------------------------
    def _request_generation(self, s: SearchState) -> Request:
        _, k_breed, k_desc, _ = jax.random.split(s.key, 4)
        valid = jnp.arange(self.offspring_size) < s.control.left
        if self.selection.keeps_population:
            parents = jnp.repeat(s.population.genome, self.config.generation.offspring_per_parent, axis=0)
            return Request(self.variation(k_breed, parents, self.bounds), valid, k_desc)
        # Parents from the archive (MAP-Elites): drawn with the breeding key and mutated with the
        # next one, as the previous releases did (the descriptor's key is then derived).
        parents = self.archive_policy.sample(k_breed, s.archive, self.offspring_size)
        return Request(self.variation(k_desc, parents, self.bounds), valid, jax.random.fold_in(k_desc, 1))

    def exploration_reference(self, s: SearchState, union=None, union_mask=None):
        """The novelty reference set: population and offspring (or the given union of parents
        and offspring), the archive, and the exploitation's sets (SERENE's reward archive)."""
        if union is None:
            union = concat(s.population, s.offspring)
            union_mask = jnp.concatenate([jnp.ones((self.pop_size,), bool), s.offspring_valid])
        sets = [(union.descriptor, union_mask), self.archive_policy.reference(s.archive),
                *self.exploitation.reference(s.exploitation)]
        return jnp.concatenate([d for d, _ in sets]), jnp.concatenate([m for _, m in sets])

    def _select(self, s: SearchState, k_sel, union: Individuals, mask, offspring: Individuals, valid):
        """Novelty, criterion, survivors (indices into union = parents ++ offspring) and the
        updated archive of one generation."""
        m = self.pop_size
        if self.needs_novelty:
            in_reference = mask if self.selection.parents_in_reference else mask & (jnp.arange(mask.shape[0]) >= m)
            ref, ref_mask = self.exploration_reference(s, union, in_reference)
            nov = novelty.knn_novelty(union.descriptor, ref, ref_mask, self.k)
        else:
            nov = jnp.zeros(mask.shape, jnp.float32)
        scores = selection_lib.Scores(novelty=nov, surprise=union.surprise, reward=union.reward)
        # The archive draws with the selection key itself, so runs without a learned criterion
        # reproduce the releases before it.
        criterion = self.selection.criterion(jax.random.fold_in(k_sel, 1), scores, s.generation)
        survivors = self.selection.survivors(scores, criterion, mask, m)
        archive = self.archive_policy.update(self.task, k_sel, s.archive, offspring, valid, criterion[m:])
        return survivors, nov, archive

    def _absorb_generation(self, s: SearchState, req: Request, offspring: Individuals) -> SearchState:
        key, _, _, k_sel = jax.random.split(s.key, 4)
        valid, m = req.valid, self.pop_size
        union = concat(s.population, offspring)
        mask = jnp.concatenate([jnp.ones((m,), bool), valid])
        xs = self.exploitation.observe(self, s.exploitation, union, mask, s.generation == 0)
        s = s.replace(exploitation=xs)
        survivors, nov, archive = self._select(s, k_sel, union, mask, offspring, valid)
        used = valid.sum(dtype=jnp.int32)
        left = s.control.generations_left - 1
        s = s.replace(
            key=key,
            population=take(union, survivors),
            novelty=nov[survivors] if self.needs_novelty else s.novelty,
            offspring=offspring,
            offspring_valid=valid,
            archive=archive,
            progress=s.progress.record(self.task, offspring, valid),
            generation=s.generation + 1,
            control=s.control.replace(left=s.control.left - used, generations_left=left,
                                      phase=jnp.where(left > 0, EXPLORE_PHASE, EXPLORE_END).astype(jnp.int32)),
        )
        if self.descriptor.learned:
            if "recent" in self.descriptor.data:
                s = s.replace(descriptor=learned.remember(s.descriptor, offspring.render_states, valid))
            if self.descriptor.unit == "generation":
                s = self._learn(s, jax.random.fold_in(key, 7))
        return s

    def _generation(self, s: SearchState) -> SearchState:
        req = self._request_generation(s)
        return self._absorb_generation(s, req, self.evaluate_request(s, req))

    # -- learned spaces -----------------------------------------------------------------------------
    def training_sets(self, s: SearchState) -> dict[str, tuple[Individuals, jax.Array]]:
        lr = s.descriptor
        archive_data, archive_mask = self.archive_policy.stored(s.archive)
        sets = {"population": (s.population.render_states, jnp.ones((self.pop_size,), bool)),
                "offspring": (s.offspring.render_states, s.offspring_valid),
                "archive": (archive_data.render_states, archive_mask),
                "recent": (lr.frames, lr.frames_mask)}
        sets.update({n: (ind.render_states, mask) for n, (ind, mask) in
                     self.exploitation.training_sets(s.exploitation).items()})
        return sets

    def _learn(self, s: SearchState, key) -> SearchState:
        """One unit of the learned space's schedule: when due, train on its training set, then
        re-encode everything stored."""
        sets = self.training_sets(s)
        rs = jnp.concatenate([sets[n][0] for n in self.descriptor.data])
        mask = jnp.concatenate([sets[n][1] for n in self.descriptor.data])
        space = self.descriptor.space(self.task)
        lr, changed = learned.update(space, self.descriptor, s.descriptor, key, rs, mask)
        s = s.replace(descriptor=lr)
        return self.map_individuals(s, lambda ind, m: space.reencode(lr.ae, ind, m, changed))

    def map_individuals(self, s: SearchState, fn) -> SearchState:
        """Every stored batch of Individuals replaced by fn(individuals, mask)."""
        return s.replace(
            population=fn(s.population, jnp.ones((self.pop_size,), bool)),
            offspring=fn(s.offspring, s.offspring_valid),
            archive=self.archive_policy.map_individuals(s.archive, fn),
            exploitation=self.exploitation.map_individuals(s.exploitation, fn))

    # -- chunks -------------------------------------------------------------------------------------
    def budget_left(self, s: SearchState):
        return s.progress.evaluations < self.budget

    def _chunk_left(self, s: SearchState, size: int | None):
        left = self.budget - s.progress.evaluations
        return left if size is None else jnp.minimum(size, left)

    def _begin_explore(self, s: SearchState) -> SearchState:
        n = self.scheduler.generations_per_chunk(self)
        size = self.scheduler.chunk_evaluations(self)
        return s.replace(control=s.control.replace(phase=jnp.int32(EXPLORE_PHASE), left=self._chunk_left(s, size),
                                                   generations_left=jnp.int32(n)))

    def _end_explore(self, s: SearchState) -> SearchState:
        s = s.replace(scheduler=s.scheduler.replace(explore_chunks=s.scheduler.explore_chunks + 1),
                      control=s.control.replace(phase=jnp.int32(CHUNK_END)))
        if self.descriptor.learned and self.descriptor.unit == "chunk":
            key, k = jax.random.split(s.key)
            s = self._learn(s.replace(key=key), k)
        return s

    def explore_chunk(self, s: SearchState) -> SearchState:
        s = self._begin_explore(s)
        n = self.scheduler.generations_per_chunk(self)
        # One generation needs no loop (a loop of one would keep XLA from fusing across it).
        s = self._generation(s) if n == 1 else jax.lax.fori_loop(0, n, lambda _, s: self._generation(s), s)
        return self._end_explore(s)

    def set_exploit_phase(self, s: SearchState, phase) -> SearchState:
        """Set the exploitation's phase index (its DONE, -1, ends the chunk)."""
        code = jnp.where(phase < 0, EXPLOIT_END, EXPLOIT_PHASES + phase).astype(jnp.int32)
        return s.replace(control=s.control.replace(phase=code))

    def exploit_phase(self, s: SearchState):
        """The exploitation's phase index (-1 when its chunk is over)."""
        return jnp.where(s.control.phase >= EXPLOIT_PHASES, s.control.phase - EXPLOIT_PHASES, -1)

    def evaluate_phase(self, s: SearchState, phase: int) -> SearchState:
        """One exploitation batch: request, evaluate, absorb."""
        req = self.exploitation.request(self, s, phase)
        return self.exploitation.absorb(self, s, phase, req, self.evaluate_request(s, req))

    def _begin_exploit(self, s: SearchState) -> SearchState:
        s = s.replace(control=s.control.replace(left=self._chunk_left(s, self.scheduler.chunk_size)))
        return self.exploitation.begin(self, s)

    def _end_exploit(self, s: SearchState) -> SearchState:
        s = self.exploitation.end(self, s)
        return s.replace(scheduler=s.scheduler.replace(exploit_chunks=s.scheduler.exploit_chunks + 1),
                         control=s.control.replace(phase=jnp.int32(CHUNK_END)))

    def exploit_chunk(self, s: SearchState) -> SearchState:
        s = self._begin_exploit(s)
        return self._end_exploit(self.exploitation.run_chunk(self, s))

    def _run_chunk(self, s: SearchState, arm, options) -> SearchState:
        """The chunk `arm` says, compiled without a branch where the plan allows only one arm."""
        options = set(options)
        if options == {EXPLORE}:
            return self.explore_chunk(s)
        if options == {EXPLOIT}:
            return self.exploit_chunk(s)
        chunk = self.explore_chunk if EXPLORE in options else self.exploit_chunk
        if options - {NONE} == {EXPLORE, EXPLOIT}:
            def chunk(st):
                return jax.lax.cond(arm == EXPLOIT, self.exploit_chunk, self.explore_chunk, st)
        return jax.lax.cond(arm != NONE, chunk, lambda st: st, s)

    # -- the step -------------------------------------------------------------------------------------
    def step(self, s: SearchState) -> tuple[SearchState, Metrics]:
        """One scheduler step: its chunks (`scheduler.plan`), from a step boundary to the next."""
        s, arm = self.scheduler.start(self, s)
        for position, options in enumerate(self.scheduler.plan):
            s = self._run_chunk(s, arm, options)
            s, arm = self.scheduler.after(self, s, position)
        return s.replace(control=s.control.replace(phase=jnp.int32(STEP_START))), self.metrics(s)

    # -- metrics and archives -----------------------------------------------------------------------
    @property
    def fields(self) -> tuple[Field, ...]:
        """What `metrics` holds, in order: assembled from the parts."""
        novelty_field = (Field("mean_novelty", "mean novelty of the population when selected"),) if self.needs_novelty else ()
        return (PROGRESS_FIELDS + (ARCHIVED_REWARD,) + self.archive_policy.fields() + novelty_field
                + self.descriptor.fields() + self.exploitation.fields() + self.scheduler.fields())

    def metrics(self, s: SearchState) -> Metrics:
        values = dict(s.progress.metrics())
        archived = [self.archive_policy.stored(s.archive)] + [(a.data, a.mask) for a in
                                                               self.exploitation.archives(s.exploitation).values()]
        values["max_reward_archived"] = best_per_area(archived, self.n_areas)
        values.update(self.archive_policy.metrics(self.task, s.archive))
        if self.needs_novelty:
            values["mean_novelty"] = s.novelty.mean()
        values.update(self.descriptor.metrics(s.descriptor, s.population))
        values.update(self.exploitation.metrics(s.exploitation, s.progress))
        values.update(self.scheduler.metrics(s.scheduler))
        return Metrics({f.name: values[f.name] for f in self.fields})

    def archives(self, s: SearchState) -> dict[str, archive_lib.Archive]:
        """Named archives to save: {name: Archive of Individuals}."""
        return {self.archive_policy.name: self.archive_policy.saved(s.archive),
                **self.exploitation.archives(s.exploitation)}

    # -- ask / tell -------------------------------------------------------------------------------------
    def _phase_request(self, s: SearchState, phase: int) -> Request:
        if phase == INIT:
            return self._request_init(s)
        if phase == EXPLORE_PHASE:
            return self._request_generation(s)
        return self.exploitation.request(self, s, phase - EXPLOIT_PHASES)

    def _phase_absorb(self, s: SearchState, phase: int, req: Request, batch: Individuals) -> SearchState:
        if phase == INIT:
            return self._absorb_init(s, req, batch)
        if phase == EXPLORE_PHASE:
            return self._absorb_generation(s, req, batch)
        return self.exploitation.absorb(self, s, phase - EXPLOIT_PHASES, req, batch)

    def _transition(self, s: SearchState) -> SearchState:
        """One phase that evaluates nothing (ask/tell only; `step` runs the same functions inline)."""
        ph = s.control.phase
        n_x = len(self.exploitation.phases)

        def step_start(s):
            s, arm = self.scheduler.start(self, s)
            return self._begin(s.replace(control=s.control.replace(position=jnp.int32(0))), arm)

        def chunk_end(s):
            position = s.control.position
            branches = [lambda s, i=i: self.scheduler.after(self, s, i) for i in range(len(self.scheduler.plan))]
            s, arm = jax.lax.switch(position, branches, s)  # every after() returns an int32 arm
            s = s.replace(control=s.control.replace(position=position + 1))
            last = position + 1 >= len(self.scheduler.plan)
            return jax.lax.cond(last, lambda s: s.replace(control=s.control.replace(phase=jnp.int32(STEP_START))),
                                lambda s: self._begin(s, arm), s)

        def empty_generation(s):  # nothing left in the chunk: a generation with nothing to evaluate
            req = self._request_generation(s)
            return self._absorb_generation(s, req, self.individuals(s.descriptor, req.key, req.genomes, self._zeros(req)))

        def exploit_transition(s):
            index = ph - EXPLOIT_PHASES - n_x
            branches = [lambda s, i=i: self.exploitation.transition(self, s, n_x + i)
                        for i in range(len(self.exploitation.transitions))]
            return jax.lax.switch(index, branches, s) if branches else s

        done = lambda s: s.replace(control=s.control.replace(phase=jnp.int32(DONE)))
        index = jnp.select([ph == STEP_START, ph == CHUNK_END, ph == EXPLORE_END, ph == EXPLOIT_END,
                            ph == EXPLORE_PHASE, ph >= EXPLOIT_PHASES + n_x], [0, 1, 2, 3, 4, 5], 6)
        return jax.lax.switch(index, [lambda s: jax.lax.cond(self.budget_left(s), step_start, done, s), chunk_end,
                                      self._end_explore, self._end_exploit, empty_generation, exploit_transition,
                                      lambda s: s], s)

    def _begin(self, s: SearchState, arm) -> SearchState:
        return jax.lax.switch(jnp.asarray(arm, jnp.int32), [self._begin_explore, self._begin_exploit,
                                    lambda s: s.replace(control=s.control.replace(phase=jnp.int32(CHUNK_END)))], s)

    def _zeros(self, req: Request) -> Outcome:
        n = int(np.prod(req.valid.shape))
        shapes = outcome_shapes(self.task, self.descriptor.needs())
        return jax.tree.map(lambda x: jnp.zeros((n,) + x.shape, x.dtype), shapes)

    def _is_waiting(self, s: SearchState):
        """Whether the phase is a batch to evaluate (or the end of the run)."""
        ph = s.control.phase
        n_x = len(self.exploitation.phases)
        exploring = (ph == EXPLORE_PHASE) & (s.control.left > 0)
        exploiting = (ph >= EXPLOIT_PHASES) & (ph < EXPLOIT_PHASES + n_x)
        return (ph == INIT) | (ph == DONE) | exploring | exploiting

    def _advance(self, s: SearchState) -> SearchState:
        return jax.lax.while_loop(lambda s: ~self._is_waiting(s), self._transition, s)

    @property
    def _evaluating_phases(self) -> list[int]:
        return [INIT, EXPLORE_PHASE] + [EXPLOIT_PHASES + i for i in range(len(self.exploitation.phases))]

    def _compiled_ask_tell(self):
        if self._ask_tell is None:
            def absorb(phase, s, outcome):
                req = self._phase_request(s, phase)
                n = int(np.prod(req.valid.shape))
                batch = self.individuals(s.descriptor, req.key, req.genomes.reshape(n, -1), outcome)
                batch = jax.tree.map(lambda x: x.reshape(req.valid.shape + x.shape[1:]), batch)
                return self._phase_absorb(s, phase, req, batch)

            self._ask_tell = {
                "request": {p: jax.jit(lambda s, p=p: self._phase_request(s, p)) for p in self._evaluating_phases},
                "absorb": {p: jax.jit(lambda s, o, p=p: absorb(p, s, o)) for p in self._evaluating_phases},
                "advance": jax.jit(self._advance),
                "metrics": jax.jit(self.metrics),
            }
        return self._ask_tell

    def done(self, s: SearchState) -> bool:
        """Whether the budget is spent (host side, one unbatched state)."""
        phase = int(s.control.phase)
        return phase == DONE or (phase == STEP_START and int(s.progress.evaluations) >= self.budget)

    def ask(self, s: SearchState):
        """(genomes (n, G) to evaluate next, state), for one unbatched state from `start(key)`
        (or `init`, or `step`): a simulator outside JAX evaluates the genomes and hands the
        outcome to `tell`. Asking again before telling returns the same genomes."""
        fns = self._compiled_ask_tell()
        s = fns["advance"](s)
        phase = int(s.control.phase)
        if phase == DONE:
            raise ValueError(f"ask: the search has spent its budget of {self.budget} evaluations")
        req = fns["request"][phase](s)
        valid = np.asarray(req.valid).reshape(-1)
        n = int(valid.sum())
        assert valid[:n].all(), "a request's valid genomes come first"
        return req.genomes.reshape(-1, req.genomes.shape[-1])[:n], s

    def tell(self, s: SearchState, outcome: Outcome) -> tuple[SearchState, Metrics]:
        """Hand over the evaluation of the genomes `ask` returned (an `Outcome` with one row per
        genome, in order); returns the state advanced to the next batch, and the metrics."""
        fns = self._compiled_ask_tell()
        phase = int(s.control.phase)
        if phase not in self._evaluating_phases:
            raise ValueError("tell: nothing was asked; call ask(state) first and tell with the state it returned")
        req = fns["request"][phase](s)
        size = int(np.prod(req.valid.shape))
        n = int(np.asarray(req.valid).sum())
        outcome = pad_outcome(check_outcome(self.task, self.descriptor.needs(), outcome, n), size)
        s = fns["advance"](fns["absorb"][phase](s, outcome))
        return s, fns["metrics"](s)
