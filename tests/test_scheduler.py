"""The meta-schedulers' rules: the random ones explore first and when there is nothing to
exploit; UCB's value updates; the time-based probability."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from qdjax import scheduler as sched


class _Search:
    """The little of a search that a scheduler reads."""

    budget = 100

    def __init__(self, work: bool):
        self.exploitation = type("X", (), {"has_work": lambda _, x: jnp.bool_(work), "n_work": lambda _, x: jnp.int32(0)})()

    def budget_left(self, s):
        return jnp.bool_(True)


def _state(sched_state, evaluations=0, seed=0):
    progress = type("P", (), {"evaluations": jnp.int32(evaluations)})()
    return _State(key=jax.random.key(seed), scheduler=sched_state, progress=progress, exploitation=None)


@dataclasses.dataclass
class _State:
    key: object
    scheduler: object
    progress: object
    exploitation: object

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)


def test_schedulers_explore_first_and_when_there_is_no_work():
    s = sched.init_scheduler()
    for part in (sched.Fixed(explore_prob=0.0), sched.TimeBased(), sched.UCB()):
        assert int(part.start(_Search(True), _state(s))[1]) == sched.EXPLORE  # the first chunk
    s = sched.bandit_update(s, sched.EXPLORE, -0.5)
    assert int(sched.Fixed(explore_prob=0.0).start(_Search(False), _state(s))[1]) == sched.EXPLORE  # nothing to do
    assert int(sched.Fixed(explore_prob=0.0).start(_Search(True), _state(s))[1]) == sched.EXPLOIT
    # UCB tries the unpulled arm, then follows Q + c sqrt(log t / n) with step 1/n.
    assert int(sched.UCB(c=1.0).choose(jax.random.key(0), s, 0, 100)) == sched.EXPLOIT
    s = sched.bandit_update(s, sched.EXPLOIT, 0.8)
    np.testing.assert_allclose(np.asarray(s.q), [-0.5, 0.8])
    s = sched.bandit_update(s, sched.EXPLOIT, 0.2)
    np.testing.assert_allclose(np.asarray(s.q), [-0.5, 0.5])
    # time: explores with probability (budget left) / budget
    picks = [int(sched.TimeBased().choose(jax.random.key(i), s, 75, 100)) for i in range(400)]
    assert 0.18 < 1 - np.mean(picks) < 0.32
