"""Learned behaviour spaces: autoencoder codes of rendered frames as descriptors (TAXONS, STAX).

A rollout records the render states of K frames (the final one for TAXONS; K = 5 at
`ceil(linspace(0, T-1, 6)[1:])` for STAX); frames are rendered from them on demand, so stored
genomes cost a few numbers each. The descriptor is the code of the last frame, or the K codes
concatenated; the surprise is the reconstruction error, summed over the frames. This module owns
the encoding (`LearnedSpace`), the learner's state (the autoencoder, its training schedule and,
for TAXONS, a ring buffer of recent frames) and one training time (`update`); the
`descriptors.Learned` part decides when it runs and on what.

Schedule-driven work (training, and re-encoding everything stored afterwards) runs inside loops
whose trip count is zero when it is not due. The schedule is the same for every seed, so under
`vmap` over seeds those loops cost nothing between trainings, where a `lax.cond` on a batched
predicate would run both branches at every step.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from qdjax import autoencoder as ae_lib
from qdjax.config import per_backend


def frame_chunk() -> int:
    """Frames encoded together: small on a CPU (memory), large on an accelerator (parallelism)."""
    return per_backend(128, 2048)


@dataclasses.dataclass(frozen=True)
class LearnedSpace:
    task: Any  # renders frames: task.render(render_state) -> (64, 64, 3)
    kind: str  # autoencoder: ae_lib.KINDS
    n_frames: int  # frames recorded per rollout (1: the final frame, TAXONS and STAX_single)
    init: str = "torch"  # the autoencoder's initialisation: ae_lib.INITS

    @property
    def descriptor_size(self) -> int:
        return ae_lib.CODE_SIZE * self.n_frames

    def render(self, render_states):
        """Frames (..., 64, 64, 3) for render states (..., R)."""
        flat = render_states.reshape((-1, render_states.shape[-1]))
        frames = jax.vmap(self.task.render)(flat)
        return frames.reshape(render_states.shape[:-1] + frames.shape[1:])

    def describe(self, ae: ae_lib.AEState, render_states):
        """Descriptors (..., d) and surprise (...) from render states (..., K, R)."""
        lead = render_states.shape[:-2]
        k, r = render_states.shape[-2:]
        flat = render_states.reshape((-1, r))

        def encode_one(rs):
            z, e = ae_lib.encode(self.kind, ae, self.render(rs[None]))
            return z[0], e[0]

        # At most frame_chunk() frames are rendered and encoded at once: a generation of 200
        # genomes x 5 frames would otherwise hold GiBs of activations on a CPU.
        codes, errors = jax.lax.map(encode_one, flat, batch_size=frame_chunk())
        return codes.reshape(lead + (-1,)), errors.reshape(lead + (k,)).sum(-1)

    def _describe_masked(self, ae, render_states, mask):
        """`describe` of the masked-in entries of a large batch (N, K, R), a chunk at a
        time: padding costs nothing, and nothing runs when the mask is empty. Returns the
        descriptors and surprise (N, ...), zero where masked out."""
        n = render_states.shape[0]
        chunk = max(1, frame_chunk() // render_states.shape[1])  # entries per loop iteration: one encode batch
        order = jnp.concatenate([jnp.argsort(~mask, stable=True), jnp.full((chunk,), n, jnp.int32)])
        count = mask.sum(dtype=jnp.int32)
        desc = jnp.zeros((n, self.descriptor_size), jnp.float32)
        surprise = jnp.zeros((n,), jnp.float32)

        def body(i, carry):
            desc, surprise = carry
            idx = jax.lax.dynamic_slice_in_dim(order, i * chunk, chunk)
            idx = jnp.where(i * chunk + jnp.arange(chunk) < count, idx, n)  # n: dropped
            d, s = self.describe(ae, render_states[jnp.minimum(idx, n - 1)])
            return desc.at[idx].set(d, mode="drop"), surprise.at[idx].set(s, mode="drop")

        return jax.lax.fori_loop(0, (count + chunk - 1) // chunk, body, (desc, surprise))

    def reencode(self, ae: ae_lib.AEState, ind, mask, active):
        """Individuals (any leading shape) with the descriptor and surprise of the masked-in
        entries recomputed by `ae` when `active` (otherwise unchanged)."""
        lead = ind.render_states.shape[:-2]
        flat = ind.render_states.reshape((-1,) + ind.render_states.shape[-2:])
        m = jnp.broadcast_to(mask, lead).reshape(-1) & active
        d, s = self._describe_masked(ae, flat, m)
        return ind.replace(descriptor=jnp.where(m.reshape(lead + (1,)), d.reshape(lead + (-1,)), ind.descriptor),
                           surprise=jnp.where(m.reshape(lead), s.reshape(lead), ind.surprise))

    def train(self, ae: ae_lib.AEState, key, render_states, mask, cfg: ae_lib.TrainConfig, active):
        """Train on the frames of the masked render states (N, K, R) if `active`."""
        flat = render_states.reshape((-1, render_states.shape[-1]))
        fmask = jnp.repeat(mask, render_states.shape[1]) & active
        return ae_lib.train(self.kind, ae, key, flat, fmask, self.render, cfg)


@flax.struct.dataclass
class AEStatus:
    since: jax.Array  # schedule steps since the last training time
    interval: jax.Array  # the growing schedule's current interval (1, 2, 3, ...)
    trainings: jax.Array
    epochs: jax.Array  # of the last training
    loss: jax.Array
    validation: jax.Array


@flax.struct.dataclass
class Learner:
    """The autoencoder with its schedule and, for TAXONS, the render states of the offspring of
    the last generations (a ring buffer; empty when the training set does not use them)."""

    ae: ae_lib.AEState
    status: AEStatus
    frames: jax.Array  # (F, K, R)
    frames_mask: jax.Array  # (F,)
    cursor: jax.Array


def init_learner(space: LearnedSpace, key, buffer: int, render_state_size: int) -> Learner:
    status = AEStatus(since=jnp.int32(0), interval=jnp.int32(1), trainings=jnp.int32(0), epochs=jnp.int32(0),
                      loss=jnp.float32(0), validation=jnp.float32(0))
    return Learner(ae=ae_lib.init_ae(space.kind, key, space.init), status=status,
                   frames=jnp.zeros((buffer, space.n_frames, render_state_size), jnp.float32),
                   frames_mask=jnp.zeros((buffer,), bool), cursor=jnp.int32(0))


def remember(learner: Learner, render_states, valid) -> Learner:
    """Write a batch of render states (B, K, R) into the ring buffer (no-op without a buffer)."""
    cap = learner.frames.shape[0]
    if cap == 0:
        return learner
    b = render_states.shape[0]
    idx = (learner.cursor + jnp.arange(b)) % cap
    return learner.replace(frames=learner.frames.at[idx].set(render_states),
                           frames_mask=learner.frames_mask.at[idx].set(valid), cursor=(learner.cursor + b) % cap)


def update(space: LearnedSpace, part, learner: Learner, key, render_states, mask):
    """Advance the training schedule by one unit (a generation or an exploration chunk). When
    due: re-initialise the AE for the _reset variants and train it (unless untrained, NT) on the
    masked render states (N, K, R). `part` is the `descriptors.Learned` settings. Returns the
    learner and whether its autoencoder changed (then everything stored must be re-encoded)."""
    st = learner.status
    since = st.since + 1
    due = since >= (part.interval if part.schedule == "every" else st.interval)
    k_reset, k_train = jax.random.split(key)
    ae = learner.ae
    if part.reset:
        fresh = ae_lib.init_ae(space.kind, k_reset, space.init)
        ae = jax.tree.map(lambda a, b: jnp.where(due, a, b), fresh, ae)
    epochs, loss, val = st.epochs, st.loss, st.validation
    if part.train:
        train_cfg = ae_lib.TrainConfig(max_epochs=part.epochs, validation_fraction=part.validation)
        ae, n_epochs, new_loss, new_val = space.train(ae, k_train, render_states, mask, train_cfg, due)
        epochs, loss, val = (jnp.where(due, n_epochs, epochs), jnp.where(due, new_loss, loss),
                             jnp.where(due, new_val, val))
    changed = due & (part.train or part.reset)
    status = AEStatus(since=jnp.where(due, 0, since), interval=st.interval + due.astype(jnp.int32),
                      trainings=st.trainings + due.astype(jnp.int32), epochs=epochs, loss=loss, validation=val)
    return learner.replace(ae=ae, status=status), changed
