"""Tests of the fused Curling and Billiard rollouts (envs/kernels_table.py) against the jnp
rollout (envs.base.evaluate), the reference. The kernel's step runs on plain arrays against
`envs.table._kinematic_step` on random states (the default table and one with every other
fidelity choice), and the whole kernel in Pallas interpret mode on the CPU over short episodes:
random genomes, and hand-steered ones whose arm certainly strikes the ball and pushes it; on
Billiard, both DMPs and a hole beside the ball, so that many episodes end early. Each comparison
has a negative control."""
from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import evaluate, kernels, make_env, table
from envs import kernels_table as kt
from envs.billiard import Billiard
from qdjax.genome import random_genomes

GENES = 94  # MLPController (6, 5, 5, 5, 2), one bias per layer: layer 3's at 82, layer 4's weights at 83..92
START = np.array([-0.5, 0.2])


def _steered(speed0: float, speed1: float) -> np.ndarray:
    """A genome whose joints turn at about squash(10 * speed) rad/s whatever it senses: layer 3
    saturates on its bias (squash(5) = 0.99) and layer 4 weighs that constant input."""
    g = np.zeros(GENES, np.float32)
    g[82] = 5.0
    for i in range(5):
        g[83 + 2 * i], g[84 + 2 * i] = 2.0 * speed0, 2.0 * speed1
    return g


def _genomes(seed: int, n: int) -> jax.Array:
    """n genomes as the searches draw them, then arms sweeping towards the ball (link 1 straight,
    bent one way and the other) and one sweeping away."""
    drawn = np.asarray(random_genomes(jax.random.PRNGKey(seed), n, GENES))
    steered = [_steered(1.0, 0.0), _steered(1.0, 0.5), _steered(1.0, -1.0), _steered(-1.0, 0.3)]
    return jnp.asarray(np.concatenate([drawn, steered]))


# --------------------------------------------------------------------------------------------
# The step, on arrays

FIELDS = kt._FIELDS


def _random_states(p: table.TableParams, n: int, seed: int = 0) -> dict:
    """States anywhere on the table (joints within their limits, speeds as a step leaves them)
    whose ball overlaps no shape by more than 0.05: the solver's projection keeps a real ball
    out of the shapes, and deeper (unreal) overlaps make the projection's direction depend on
    rounding."""
    rng = np.random.default_rng(seed)
    m = 3 * n
    s = {"bx": rng.uniform(-1.4, 1.4, m), "by": rng.uniform(-1.4, 1.4, m), "vx": rng.normal(0, 2, m),
         "vy": rng.normal(0, 2, m), "spin": rng.normal(0, 3, m), "q0": rng.uniform(-1.2, 1.2, m),
         "q1": rng.uniform(-2.7, 2.7, m), "qd0": rng.uniform(-1, 1, m), "qd1": rng.uniform(-1, 1, m)}
    s = {k: np.asarray(v, np.float32) for k, v in s.items()}

    def overlap(bx, by, q0, q1):
        arm = table.arm_pose(p, jnp.stack([q0, q1]), jnp.zeros(2))
        return jnp.max(p.ball_radius + p.skin_radius - table.shape_distances(p, jnp.stack([bx, by]), arm))

    ov = np.asarray(jax.jit(jax.vmap(overlap))(s["bx"], s["by"], s["q0"], s["q1"]))
    keep = np.flatnonzero(ov <= 0.05)[:n]
    assert keep.size == n
    return {k: v[keep] for k, v in s.items()}


@functools.lru_cache(maxsize=4)
def _reference_step(p: table.TableParams):
    def one(s, a):
        state = table.table_state(p, jnp.stack([s["bx"], s["by"]]), jnp.stack([s["vx"], s["vy"]]), s["spin"],
                                  jnp.stack([s["q0"], s["q1"]])).replace(joint_speeds=jnp.stack([s["qd0"], s["qd1"]]))
        o = table._kinematic_step(p, state, a)
        return dict(zip(FIELDS, (o.ball[0], o.ball[1], o.velocity[0], o.velocity[1], o.spin, o.joints[0],
                                 o.joints[1], o.joint_speeds[0], o.joint_speeds[1])))

    return jax.jit(jax.vmap(one))


def _steps(p_ref: table.TableParams, p_kernel: table.TableParams, n: int = 2048):
    s = _random_states(p_ref, n)
    actions = np.random.default_rng(1).uniform(-1.5, 1.5, (n, 2)).astype(np.float32)
    ref = _reference_step(p_ref)({k: jnp.asarray(v) for k, v in s.items()}, jnp.asarray(actions))
    got = jax.jit(lambda s, a: kt.kinematic_step(p_kernel, s, a[:, 0], a[:, 1]))(
        {k: jnp.asarray(v) for k, v in s.items()}, jnp.asarray(actions))
    return s, {k: np.asarray(v) for k, v in ref.items()}, {k: np.asarray(v) for k, v in got.items()}


VARIANT = dict(wall_material="wall_constants", link_geometry="segment", skin="none", link_impacts="rigid_arm")


@pytest.mark.parametrize("choices", [{}, VARIANT], ids=["default", "variant"])
def test_step_matches_the_kinematic_step_on_random_states(choices):
    """kt.kinematic_step equals table._kinematic_step to float rounding on every field, and the
    states are ones where the contacts matter: many balls touch a wall or a link, some arms
    stop, some links strike afresh."""
    p = dataclasses.replace(table.TableParams(), **choices)
    s, ref, got = _steps(p, p)
    for k in FIELDS:
        np.testing.assert_allclose(got[k], ref[k], atol=2e-5, rtol=1e-5, err_msg=k)
    moved_by_contact = np.hypot(ref["vx"] - s["vx"] / (1 + p.dt * p.linear_damping),
                                ref["vy"] - s["vy"] / (1 + p.dt * p.linear_damping)) > 1e-3
    assert moved_by_contact.mean() > 0.05
    assert (ref["q0"] == s["q0"]).mean() > 0.01  # arms held by a wall or a wedged ball


def test_the_step_comparison_sees_the_link_impacts():
    """Negative control: the kernel's step with rigid-arm impacts differs from the default
    (free-link) reference beyond the tolerance on some states."""
    p = table.TableParams()
    _, ref, got = _steps(p, dataclasses.replace(p, link_impacts="rigid_arm"))
    assert max(np.abs(got[k] - ref[k]).max() for k in FIELDS) > 1e-2


# --------------------------------------------------------------------------------------------
# The whole kernel, interpreted

SHORT = make_env("curling", episode_length=80)
SHORT_INDICES = (9, 40, 40, 61, 79)


@functools.lru_cache(maxsize=2)
def _reference(env, indices, with_render: bool = False):
    return jax.jit(lambda g: evaluate(env, g, indices=indices, with_render=with_render, fused=False))


def _assert_same(ref, out):
    np.testing.assert_allclose(np.asarray(out.descriptor), np.asarray(ref.descriptor), atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.points), np.asarray(ref.points), atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.reward), np.asarray(ref.reward), atol=1e-4)
    np.testing.assert_array_equal(np.asarray(out.area), np.asarray(ref.area))
    np.testing.assert_array_equal(np.asarray(out.steps), np.asarray(ref.steps))
    assert out.render_states.shape == ref.render_states.shape and out.signature is None
    np.testing.assert_allclose(np.asarray(out.render_states), np.asarray(ref.render_states), atol=1e-4)


@functools.lru_cache(maxsize=1)
def _rollouts():
    genomes = _genomes(0, 60)
    ref = _reference(SHORT, SHORT_INDICES, True)(genomes)
    out = jax.jit(lambda g: kt.table_rollout_pallas(SHORT, g, SHORT_INDICES, with_render=True,
                                                      interpret=True))(genomes)
    return ref, out


def test_fused_rollout_matches_evaluate():
    """The interpreted kernel gives evaluate's Rollout (descriptors, sampled points, rewards,
    areas, steps, render states: the ball and the joints), and the steered arms do strike and
    push the ball."""
    ref, out = _rollouts()
    _assert_same(ref, out)
    assert out.render_states.shape == (64, 5, 4)
    moved = np.linalg.norm(np.asarray(ref.descriptor) - START, axis=-1) > 0.05
    assert moved[-4:-1].all() and not moved[-1]  # the three sweeps towards the ball hit it
    assert moved[:-4].mean() > 0.2


def test_the_rollout_comparison_sees_a_contact_error(monkeypatch):
    """Negative control: a kernel whose links never touch the ball (their restitution and
    friction unused, the contact test off) gives different final positions."""
    real = kt._contacts

    def no_links(p, ball, arm):
        normals, dists, velocities = real(p, ball, arm)
        return normals, dists[:4] + [d + 10.0 for d in dists[4:]], velocities

    monkeypatch.setattr(kt, "_contacts", no_links)
    genomes = _genomes(0, 4)[-4:]
    ref = _reference(SHORT, SHORT_INDICES)(genomes)
    out = jax.jit(lambda g: kt.table_rollout_pallas(SHORT, g, SHORT_INDICES, interpret=True))(genomes)
    assert np.abs(np.asarray(out.descriptor) - np.asarray(ref.descriptor)).max() > 0.05


def test_evaluate_dispatches_curling_to_its_kernel(monkeypatch):
    """evaluate(fused=True) calls the table kernel with its samples and render flag, and the
    kernel is chosen only for what it implements."""
    calls, real = [], kt.table_rollout_pallas
    monkeypatch.setattr(kt, "table_rollout_pallas", lambda env, g, indices, **kw: calls.append((indices, kw)))
    evaluate(SHORT, jnp.zeros((2, GENES)), n_samples=3, rounding="floor", with_render=True, fused=True)
    assert calls == [((26, 52, 79), {"with_render": True, "interpret": jax.default_backend() != "gpu"})]
    genomes = _genomes(0, 4)
    assert kernels.supported(make_env("curling"))
    assert kernels.supported(make_env("curling", link_impacts="rigid_arm", wall_material="wall_constants"))
    assert not kernels.supported(make_env("curling", arm="dynamic"))
    assert kernels.supported(make_env("billiard")) and kernels.supported(make_env("billiard", controller_kind="taxons"))
    assert not kernels.supported(make_env("billiard", arm="dynamic"))

    class OwnEnd(Billiard):
        def done(self, state):
            return super().done(state)

    assert not kernels.supported(OwnEnd())
    with pytest.raises(ValueError, match="kinematic"):
        real(make_env("curling", arm="dynamic"), genomes, (0,))


@dataclasses.dataclass(frozen=True, eq=False)
class HoleBesideBall(Billiard):
    """Billiard with a hole 0.4 to the left of the ball's start: an arm sweeping that way pots it."""

    reward_centers: ClassVar[np.ndarray] = np.array([[-0.9, 0.2], [1.5, 1.5]], np.float32)
    reward_radii: ClassVar[np.ndarray] = np.array([0.3, 0.4], np.float32)


@pytest.mark.parametrize("kind", ["dmp", "taxons"])
def test_billiard_rollout_matches_evaluate(kind):
    """Both DMPs, 80 steps: the kernel gives evaluate's Rollout, and episodes end in the hole at
    many different steps (a finished episode stands still and stops counting) while others run
    to the end."""
    env = HoleBesideBall(episode_length=80, controller_kind=kind)
    assert kernels.supported(env)
    genomes = random_genomes(jax.random.PRNGKey(0), 32, env.controller.genome_size)
    if kind == "taxons":  # its scale genes start at 1, the action length in [0.5, 1)
        genomes = genomes.at[:, 6].set(1.0).at[:, 13].set(1.0).at[:, 14].set(0.8)
    indices = (9, 40, 79)
    ref = _reference(env, indices, True)(genomes)
    out = jax.jit(lambda g: kt.table_rollout_pallas(env, g, indices, with_render=True, interpret=True))(genomes)
    _assert_same(ref, out)
    steps = np.asarray(ref.steps)
    assert len(set(steps[steps < 80].tolist())) >= 4 and (steps == 80).sum() >= 4
    assert (np.asarray(ref.area) == 0).sum() >= 4  # potted in the hole beside the ball
