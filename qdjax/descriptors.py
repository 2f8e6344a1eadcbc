"""Descriptor spaces: how an evaluation becomes the behaviour descriptor novelty is measured in.

ground_truth  the task's hand-designed descriptor of the final state (NS)
multi_point   the ground-truth descriptor at K = `points` times, concatenated (NS_multi)
genome        the genome itself (PNS)
random        a uniform [0, 1)^dim vector drawn at every evaluation (RNS; the ICRA code's
              random_bd.py): in the (mu + lambda) loop a genome is evaluated once, so it keeps
              its vector; in the ICRA loop every agent is re-evaluated each generation and gets
              a new one, unmutated or not
signature     the truncated signature of the trajectory, accumulated inside the rollout (SIGN, TIME-SIGN)
learned       autoencoder codes of rendered frames (TAXONS, STAX), trained during the search

A space says what it `needs` from an evaluation (`qdjax.task.Needs`), its `size`, and
`describe(task, state, key, genomes, outcome) -> (descriptors, surprise or None)`. Only the learned
space has a state (`qdjax.learned.Learner`) and reacts to the search: after each generation and
each exploration chunk (`unit`), its schedule may train the autoencoder on named sets of stored
genomes (`data`), after which the search re-describes everything it stores.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from envs.base import PathSignature
from qdjax import autoencoder as ae_lib
from qdjax import learned
from qdjax.config import Part, check_choice, check_int, check_number, fail, setting
from qdjax.metrics import Field
from qdjax.task import Needs, signature_terms


class DescriptorSpace(Part):
    KINDS = {}
    learned: ClassVar[bool] = False

    def needs(self) -> Needs:
        return Needs()

    def size(self, task) -> int:
        return len(task.descriptor_low)

    def init(self, key, task, search) -> Any:
        """The space's state (None for the fixed spaces)."""
        return None

    def describe(self, task, state, key, genomes, outcome):
        """Descriptors (B, d) and surprise (B,) or None, for a batch of evaluated genomes."""
        raise NotImplementedError

    def fields(self) -> tuple[Field, ...]:
        return ()

    def metrics(self, state, population) -> dict[str, jax.Array]:
        return {}


@dataclasses.dataclass(frozen=True)
class GroundTruth(DescriptorSpace):
    kind = "ground_truth"
    summary = "the task's descriptor of the final state (NS)"

    def describe(self, task, state, key, genomes, outcome):
        return outcome.descriptor, None


@dataclasses.dataclass(frozen=True)
class MultiPoint(DescriptorSpace):
    kind = "multi_point"
    summary = "the ground-truth descriptor at K times along the trajectory, concatenated (NS_multi)"
    points: int = setting(5, "K, sample times round(linspace(0, T-1, K+1)[1:]); the last is the final state")
    rounding: str = setting("floor", "floor (the authors' NS_multi) or ceil (STAX's frame times)")

    def validate(self, name: str) -> None:
        check_int(f"{name}.points", self.points, 1)
        check_choice(f"{name}.rounding", self.rounding, ("floor", "ceil"))

    def needs(self) -> Needs:
        return Needs(points=self.points, rounding=self.rounding)

    def size(self, task) -> int:
        return len(task.descriptor_low) * self.points

    def describe(self, task, state, key, genomes, outcome):
        return outcome.points.reshape(outcome.points.shape[0], -1), None


@dataclasses.dataclass(frozen=True)
class GenomeDescriptor(DescriptorSpace):
    kind = "genome"
    summary = "the genome itself (PNS)"

    def size(self, task) -> int:
        return task.genome_size

    def describe(self, task, state, key, genomes, outcome):
        return genomes, None


@dataclasses.dataclass(frozen=True)
class RandomDescriptor(DescriptorSpace):
    kind = "random"
    summary = "a uniform [0, 1)^dim vector drawn at every evaluation (RNS)"
    dim: int = setting(10, "descriptor size")

    def validate(self, name: str) -> None:
        check_int(f"{name}.dim", self.dim, 1)

    def size(self, task) -> int:
        return self.dim

    def describe(self, task, state, key, genomes, outcome):
        return jax.random.uniform(key, (genomes.shape[0], self.dim), jnp.float32), None


@dataclasses.dataclass(frozen=True)
class Signature(DescriptorSpace):
    kind = "signature"
    summary = "the truncated path signature of the ground-truth trajectory (SIGN, TIME-SIGN), online in the rollout"
    depth: int = setting(5, "K, the truncation depth (5 in the thesis; 2 for the _K2 variants)")
    time: bool = setting(False, "add the authors' time channel (TIME-SIGN)")
    log: bool = setting(False, "the log-signature in the Lyndon basis instead (the authors' logsign variants)")

    def validate(self, name: str) -> None:
        check_int(f"{name}.depth", self.depth, 1, 8)
        for flag in ("time", "log"):
            if not isinstance(getattr(self, flag), bool):
                fail(f"{name}.{flag}", getattr(self, flag), "must be true or false")

    def needs(self) -> Needs:
        return Needs(signature=PathSignature(self.depth, self.time, self.log))

    def size(self, task) -> int:
        return signature_terms(task, self.needs())

    def describe(self, task, state, key, genomes, outcome):
        return outcome.signature, None


#: The sets of stored genomes a learned space can train on.
TRAINING_SETS = ("recent", "archive", "reward_archive", "population", "offspring")


@dataclasses.dataclass(frozen=True)
class Learned(DescriptorSpace):
    kind = "learned"
    summary = "autoencoder codes of rendered frames (TAXONS, STAX); surprise = reconstruction error"
    learned = True
    autoencoder: str = setting("stax", "architecture: taxons (the ICRA code's, BatchNorm, no biases), taxons_text "
                                       "(the thesis text's reading, qdjax's earlier one) or stax")
    ae_init: str = setting("torch", "initialisation: torch (PyTorch's defaults, the authors' code) or flax "
                                 "(lecun_normal weights, zero biases: qdjax's earlier default)")
    frames: int = setting(1, "frames per evaluation: 1 = the final frame, 5 = STAX's samples")
    train: bool = setting(True, "false: an untrained, randomly initialised autoencoder (NT, STAX-NT)")
    reset: bool = setting(False, "re-initialise the autoencoder at each training time (the _reset ablations)")
    schedule: str = setting("every", "every `interval` units, or growing: after units 1, 3, 6, 10, ...")
    interval: int = setting(30, "units between trainings for schedule=every")
    unit: str = setting("generation", "what the schedule counts: generation, or chunk (exploration chunks)")
    epochs: int = setting(5, "epochs per training (at most, with validation)")
    validation: float = setting(0.0, "share held out for early stopping (STAX: 0.2)")
    data: tuple[str, ...] = setting(("recent", "archive"), "training set, from: " + ", ".join(TRAINING_SETS)
                                    + " (recent = the offspring of the last `interval` generations)")

    def validate(self, name: str) -> None:
        check_choice(f"{name}.autoencoder", self.autoencoder, ae_lib.KINDS)
        check_choice(f"{name}.ae_init", self.ae_init, ae_lib.INITS)
        check_int(f"{name}.frames", self.frames, 1)
        check_choice(f"{name}.schedule", self.schedule, ("every", "growing"))
        check_int(f"{name}.interval", self.interval, 1)
        check_choice(f"{name}.unit", self.unit, ("generation", "chunk"))
        check_int(f"{name}.epochs", self.epochs, 1)
        check_number(f"{name}.validation", self.validation, 0.0, 1.0, high_open=True)
        if not self.data or any(d not in TRAINING_SETS for d in self.data):
            fail(f"{name}.data", ",".join(self.data), f"must be a non-empty list of {', '.join(TRAINING_SETS)}")
        if "recent" in self.data and self.schedule != "every":
            fail(f"{name}.data", ",".join(self.data), "'recent' needs schedule=every (its buffer holds `interval` generations)")
        for flag in ("train", "reset"):
            if not isinstance(getattr(self, flag), bool):
                fail(f"{name}.{flag}", getattr(self, flag), "must be true or false")

    def check(self, search) -> None:
        available = set(TRAINING_SETS) - {"reward_archive"} | set(search.exploitation.training_sets_names)
        for name in self.data:
            if name not in available:
                fail("descriptor.data", ",".join(self.data),
                     f"'{name}' needs an exploitation that keeps one (exploitation=elitist)")

    def needs(self) -> Needs:
        return Needs(frames=self.frames)

    def space(self, task) -> learned.LearnedSpace:
        return learned.LearnedSpace(task, self.autoencoder, self.frames, self.ae_init)

    def size(self, task) -> int:
        return ae_lib.CODE_SIZE * self.frames

    def init(self, key, task, search) -> learned.Learner:
        buffer = self.interval * search.offspring_size if "recent" in self.data else 0
        return learned.init_learner(self.space(task), key, buffer, task.render_state_size)

    def describe(self, task, state, key, genomes, outcome):
        return self.space(task).describe(state.ae, outcome.render_states)

    def fields(self) -> tuple[Field, ...]:
        return (Field("mean_surprise", "mean surprise (reconstruction error) of the population"),
                Field("ae_trainings", "autoencoder trainings so far"),
                Field("ae_epochs", "epochs of the last training"),
                Field("ae_loss", "last training epoch's loss"),
                Field("ae_validation", "last validation error (0 without validation)"))

    def metrics(self, state, population) -> dict[str, jax.Array]:
        st = state.status
        return dict(mean_surprise=population.surprise.mean(), ae_trainings=st.trainings, ae_epochs=st.epochs,
                    ae_loss=st.loss, ae_validation=st.validation)
