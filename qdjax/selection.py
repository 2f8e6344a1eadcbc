"""Exploration selection: who survives a generation, and who breeds the next one.

A selection part scores the candidates of a generation (parents and offspring) from their
novelty, surprise and reward (`Scores`) and picks the next population:

novelty    (mu + lambda) truncation on novelty (NS and its relatives)
surprise   truncation on surprise, the autoencoder's reconstruction error (TAXO-S)
alternate  TAXONS' coin flip between the two each generation, novelty only during a warm-up
nsga2      NSGA-II (non-dominated sorting, crowding distance) on named objectives (MOO-NR on
           novelty and reward, STAX on novelty and surprise)
offspring  the offspring replace the population (random search, with `genome.Resample`)
archive    parents drawn uniformly from the archive, no population of its own (MAP-Elites)
keep       the population never changes (the authors' STAX-NT, whose population update archives)
replace_worst  the ICRA TAXONS loop (GPaolo/taxons core/utils/optimizer.py and core/rnd_qd.py,
           commit 8d00ac5d): the whole population is re-evaluated every generation (one
           mutated copy per agent, `generation.offspring_per_parent = 1`), its novelty is
           measured against the re-evaluated population (self excluded) and the archive only,
           and copies of the `copies` best by the criterion replace the `copies` worst before
           the next mutation; the initial population is selected too (the code's generation 0)

`criterion` is the single score that truncation and `archive.Best` rank by. All objectives are
maximised. The multi-objective machinery works on padded arrays with a mask: masked-out entries
neither dominate nor are dominated, get the worst rank and are selected last. NSGA-II's crowding
distance is by default the authors' variant (`authors_crowding_distance`: it mixes sorted and
unsorted positions within a front and normalises by the whole population's range, as their STAX
code does); Deb et al.'s (2002) textbook one is `crowding=deb`.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import flax.struct
import jax
import jax.numpy as jnp

from qdjax.config import Part, check_choice, check_int, check_number, fail, setting


def dominance(objectives, mask):
    """(N, N) matrix: [i, j] is True when i dominates j (>= on all objectives, > on one)."""
    a, b = objectives[:, None, :], objectives[None, :, :]
    dom = jnp.all(a >= b, axis=-1) & jnp.any(a > b, axis=-1)
    return dom & mask[:, None] & mask[None, :]


def pareto_ranks(objectives, mask):
    """Front index of every point (0 = non-dominated); masked-out points get N."""
    n = objectives.shape[0]
    dom = dominance(objectives, mask)

    def body(carry):
        ranks, remaining, r = carry
        dominated = jnp.any(dom & remaining[:, None], axis=0)
        front = remaining & ~dominated
        return jnp.where(front, r, ranks), remaining & ~front, r + 1

    ranks, _, _ = jax.lax.while_loop(lambda c: jnp.any(c[1]), body,
                                     (jnp.full((n,), n, jnp.int32), mask, jnp.int32(0)))
    return ranks


def crowding_distance(objectives, ranks, mask):
    """Crowding distance (N,) of every point within its front; masked-out points get 0."""
    n, k = objectives.shape
    distance = jnp.zeros((n,), jnp.float32)
    for d in range(k):
        v = jnp.where(mask, objectives[:, d], 0.0)
        order = jnp.lexsort((v, ranks))  # by front, then by value
        sv, sr = v[order], ranks[order]
        same_prev = jnp.concatenate([jnp.array([False]), sr[1:] == sr[:-1]])
        same_next = jnp.concatenate([sr[1:] == sr[:-1], jnp.array([False])])
        lo = jax.ops.segment_min(sv, sr, num_segments=n + 1)[sr]
        hi = jax.ops.segment_max(sv, sr, num_segments=n + 1)[sr]
        prev = jnp.concatenate([sv[:1], sv[:-1]])
        nxt = jnp.concatenate([sv[1:], sv[-1:]])
        span = hi - lo
        gap = jnp.where(span > 0, (nxt - prev) / jnp.where(span > 0, span, 1.0), 0.0)
        contribution = jnp.where(same_prev & same_next, gap, jnp.inf)
        distance = distance.at[order].add(contribution)
    return jnp.where(mask, distance, 0.0)


def pareto_fronts(objectives, mask):
    """Front index of every point and its position within its front, in the order the
    authors' fast non-dominated sort lists a front: the first front by index; a later front
    in the order its members are reached, i.e. by (position of their last dominator in the
    front before, index). Masked-out points get rank and position N."""
    n = objectives.shape[0]
    dom = dominance(objectives, mask)
    index = jnp.arange(n)
    first = mask & ~jnp.any(dom, axis=0)
    ranks = jnp.where(first, 0, n).astype(jnp.int32)
    positions = jnp.where(first, jnp.cumsum(first) - 1, n).astype(jnp.int32)

    def body(carry):
        ranks, positions, r = carry
        remaining = mask & (ranks == n)
        front = remaining & ~jnp.any(dom & remaining[:, None], axis=0)
        last = jnp.max(jnp.where(dom & (ranks == r)[:, None], positions[:, None], -1), axis=0)
        order = jnp.argsort(jnp.where(front, last * n + index, n * n + index))
        within = jnp.zeros((n,), jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
        return (jnp.where(front, r + 1, ranks), jnp.where(front, within, positions), r + 1)

    ranks, positions, _ = jax.lax.while_loop(lambda c: jnp.any(mask & (c[0] == n)), body,
                                             (ranks, positions, jnp.int32(0)))
    return ranks, positions


def authors_crowding_distance(objectives, ranks, positions, mask):
    """The authors' crowding distance (STAX core/evolvers/utils.py): within a front, the
    distance of the member at position k (in front order) is the sum over objectives of the gap
    between the neighbours of the k-th member in *sorted* order (by value, then index),
    normalised by the objective's range over the whole (masked) population; the first and the
    last members in front order get +inf, and so does every member when a range is zero. It
    mixes sorted and unsorted positions; reproduced as written, since it made the figures."""
    n, k = objectives.shape
    index = jnp.arange(n)
    size = jax.ops.segment_sum(mask.astype(jnp.int32), jnp.where(mask, ranks, n), num_segments=n + 1)
    start = jnp.cumsum(size) - size  # first sorted slot of each front
    inner = mask & (positions > 0) & (positions < size[jnp.minimum(ranks, n)] - 1)
    distance = jnp.zeros((n,), jnp.float32)
    for d in range(k):
        v = objectives[:, d]
        span = jnp.max(jnp.where(mask, v, -jnp.inf)) - jnp.min(jnp.where(mask, v, jnp.inf))
        order = jnp.lexsort((index, jnp.where(mask, v, jnp.inf), ranks))  # front, value, index
        slot = start[jnp.minimum(ranks, n)] + positions
        ahead = v[order[jnp.clip(slot + 1, 0, n - 1)]]
        behind = v[order[jnp.clip(slot - 1, 0, n - 1)]]
        distance = distance + jnp.where(span > 0, (ahead - behind) / jnp.where(span > 0, span, 1.0), jnp.inf)
    return jnp.where(inner, distance, jnp.where(mask, jnp.inf, 0.0))


def nsga2_select(objectives, mask, n: int, crowding: str = "authors"):
    """Indices of the n survivors of NSGA-II: whole fronts in order, the first front that does
    not fit filled by decreasing crowding distance — the authors' variant (in their order:
    fronts in front order, the last one's picks by distance, ties to the later position) or
    Deb's (`crowding="deb"`). Returns (indices, valid)."""
    if crowding == "deb":
        ranks = pareto_ranks(objectives, mask)
        crowd = crowding_distance(objectives, ranks, mask)
        idx = jnp.lexsort((-crowd, ranks))[:n]
        return idx, mask[idx]
    ranks, positions = pareto_fronts(objectives, mask)
    crowd = authors_crowding_distance(objectives, ranks, positions, mask)
    size = jax.ops.segment_sum(mask.astype(jnp.int32), jnp.where(mask, ranks, n), num_segments=n + 1)
    partial = jnp.argmax(jnp.cumsum(size) > n)  # the first front that does not fit whole
    last = ranks == partial
    second = jnp.where(last, -crowd, positions.astype(jnp.float32))
    third = jnp.where(last, -positions, 0)
    idx = jnp.lexsort((third, second, ranks))[:n]
    return idx, mask[idx]


def top_indices(scores, mask, n: int):
    """Indices of the n best masked-in scores (masked-out entries last), and whether each is valid."""
    idx = jax.lax.top_k(jnp.where(mask, scores, -jnp.inf), n)[1]
    return idx, mask[idx]


@flax.struct.dataclass
class Scores:
    """What a generation's candidates (parents then offspring) are judged on."""

    novelty: jax.Array  # (N,) against parents, offspring and the archives (zeros when not needed)
    surprise: jax.Array | None  # (N,) reconstruction error (learned descriptors), else None
    reward: jax.Array  # (N,)


class Selection(Part):
    KINDS = {}
    needs_novelty: ClassVar[bool] = True
    needs_surprise: ClassVar[bool] = False
    keeps_population: ClassVar[bool] = True  # False: parents come from the archive (MAP-Elites)
    #: False: the parents are left out of the novelty reference (the ICRA loop's population is
    #: the re-evaluated offspring).
    parents_in_reference: ClassVar[bool] = True
    #: True: the evaluated initial population is selected and archived like a generation's
    #: offspring (generation 0) before the first generation breeds.
    selects_initial: ClassVar[bool] = False
    #: True: the survivor in slot j is offspring j unless replaced, so offspring j of the next
    #: generation descends from offspring j of this one (what `archive.Best(once=True)` needs).
    in_place: ClassVar[bool] = False

    def criterion(self, key, scores: Scores, generation):
        """The score of truncation and of the archive's `best` policy (novelty by default)."""
        return scores.novelty

    def survivors(self, scores: Scores, criterion, mask, n: int):
        """Indices into parents ++ offspring of the next population of n."""
        return top_indices(criterion, mask, n)[0]


@dataclasses.dataclass(frozen=True)
class Novelty(Selection):
    kind = "novelty"
    summary = "(mu + lambda) truncation on novelty"


@dataclasses.dataclass(frozen=True)
class Surprise(Selection):
    kind = "surprise"
    summary = "(mu + lambda) truncation on surprise (TAXO-S)"
    needs_surprise = True

    def criterion(self, key, scores: Scores, generation):
        return scores.surprise


@dataclasses.dataclass(frozen=True)
class Alternate(Selection):
    kind = "alternate"
    summary = "TAXONS: each generation truncation on novelty or on surprise, drawn at random"
    needs_surprise = True
    warmup: int = setting(30, "generations of novelty only before the draws start (the authors' TAXONS)")
    p_surprise: float = setting(0.5, "probability of selecting on surprise in a generation")

    def validate(self, name: str) -> None:
        check_int(f"{name}.warmup", self.warmup, 0)
        check_number(f"{name}.p_surprise", self.p_surprise, 0.0, 1.0)

    def criterion(self, key, scores: Scores, generation):
        use_surprise = (generation >= self.warmup) & (jax.random.uniform(key) < self.p_surprise)
        return jnp.where(use_surprise, scores.surprise, scores.novelty)


OBJECTIVES = ("novelty", "surprise", "reward")


@dataclasses.dataclass(frozen=True)
class NSGA2(Selection):
    kind = "nsga2"
    summary = "NSGA-II on named objectives (MOO-NR: novelty, reward; STAX: novelty, surprise)"
    objectives: tuple[str, ...] = setting(("novelty", "reward"), "objectives, maximised: " + ", ".join(OBJECTIVES))
    crowding: str = setting("authors", "crowding distance: authors (their variant, which made the figures) or deb")

    @property
    def needs_surprise(self) -> bool:  # type: ignore[override]
        return "surprise" in self.objectives

    def validate(self, name: str) -> None:
        if len(self.objectives) < 1 or any(o not in OBJECTIVES for o in self.objectives):
            fail(f"{name}.objectives", ",".join(self.objectives), f"must be a list of {', '.join(OBJECTIVES)}")
        check_choice(f"{name}.crowding", self.crowding, ("authors", "deb"))

    def survivors(self, scores: Scores, criterion, mask, n: int):
        objectives = jnp.stack([getattr(scores, o) for o in self.objectives], -1)
        return nsga2_select(objectives, mask, n, self.crowding)[0]


@dataclasses.dataclass(frozen=True)
class Offspring(Selection):
    kind = "offspring"
    summary = "the offspring replace the population (random search)"
    needs_novelty = False

    def check(self, search) -> None:
        if search.offspring_size != search.pop_size:
            fail("generation.offspring_per_parent", search.config.generation.offspring_per_parent,
                 "must be 1 with selection=offspring: the offspring replace the population")

    def survivors(self, scores: Scores, criterion, mask, n: int):
        return mask.shape[0] - n + jnp.arange(n)


@dataclasses.dataclass(frozen=True)
class FromArchive(Selection):
    kind = "archive"
    summary = "parents drawn uniformly from the archive; no population of its own (MAP-Elites)"
    needs_novelty = False
    keeps_population = False

    def survivors(self, scores: Scores, criterion, mask, n: int):
        return jnp.arange(n)  # the population is unused: it stays as it was


@dataclasses.dataclass(frozen=True)
class Keep(Selection):
    kind = "keep"
    summary = "nobody is replaced: every generation breeds from the initial population (the authors' STAX-NT)"
    needs_novelty = False

    def survivors(self, scores: Scores, criterion, mask, n: int):
        return jnp.arange(n)


CRITERIA = ("novelty", "surprise", "alternate")


def replace_worst(criterion, valid, copies: int):
    """Survivors (N,) into the evaluated batch: slot j keeps agent j, except that the `copies`
    lowest valid scores are replaced by copies of the `copies` highest, paired as the code zips
    them: in the descending sort (stable: ties in index order), `sorted[:Q]` replace
    `sorted[-Q:]` in order (the best replaces the Q-th lowest, ..., the Q-th best the lowest).
    Invalid slots keep index j and are never best nor worst."""
    n = criterion.shape[0]
    if copies == 0:
        return jnp.arange(n)
    best = jnp.argsort(jnp.where(valid, -criterion, jnp.inf), stable=True)[:copies]
    worst = jnp.argsort(jnp.where(valid, -criterion, -jnp.inf), stable=True)[n - copies:]
    ok = valid[best] & valid[worst] & (best != worst)
    return jnp.arange(n).at[jnp.where(ok, worst, n)].set(best, mode="drop")


@dataclasses.dataclass(frozen=True)
class ReplaceWorst(Selection):
    kind = "replace_worst"
    summary = "TAXONS' ICRA loop: all agents re-evaluated each generation, copies of the best replace the worst"
    parents_in_reference = False
    selects_initial = True
    in_place = True
    criterion_kind: str = setting("novelty", "the generation's criterion: novelty, surprise, or alternate "
                                             "(TAXONS' coin flip after a warm-up)")
    copies: int = setting(5, "Q, best agents copied over the Q worst each generation")
    warmup: int = setting(30, "alternate: generations of novelty only before the draws start (the ICRA code)")
    p_surprise: float = setting(0.5, "alternate: probability of selecting on surprise in a generation")

    @property
    def needs_surprise(self) -> bool:  # type: ignore[override]
        return self.criterion_kind != "novelty"

    def validate(self, name: str) -> None:
        check_choice(f"{name}.criterion_kind", self.criterion_kind, CRITERIA)
        check_int(f"{name}.copies", self.copies, 0)
        check_int(f"{name}.warmup", self.warmup, 0)
        check_number(f"{name}.p_surprise", self.p_surprise, 0.0, 1.0)

    def check(self, search) -> None:
        if search.offspring_size != search.pop_size:
            fail("generation.offspring_per_parent", search.config.generation.offspring_per_parent,
                 "must be 1 with selection=replace_worst: every agent is re-evaluated as its one offspring")
        if 2 * self.copies > search.pop_size:
            fail("selection.copies", self.copies, f"must be <= half the population ({search.pop_size})")

    def criterion(self, key, scores: Scores, generation):
        if self.criterion_kind == "novelty":
            return scores.novelty
        if self.criterion_kind == "surprise":
            return scores.surprise
        # The code: novelty while step_count < warmup, then np.random.uniform() <= 0.5 -> novelty.
        use_surprise = (generation >= self.warmup) & (jax.random.uniform(key) < self.p_surprise)
        return jnp.where(use_surprise, scores.surprise, scores.novelty)

    def survivors(self, scores: Scores, criterion, mask, n: int):
        m = mask.shape[0] - n  # parents, then the n re-evaluated agents
        return m + replace_worst(criterion[m:], mask[m:], self.copies)
