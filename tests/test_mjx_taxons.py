"""TAXONS, the method of its chapter, end to end on that chapter's two MJX environments (the Ant
and the Kuka push): frames rendered on the device feed the autoencoder, which trains on its
schedule with a falling loss, and the archive holds finite learned descriptors. Slow tests: each
search compiles for about 75 s on 2 cores (the whole test about 4 minutes)."""
from __future__ import annotations

import numpy as np
import pytest

import envs
import qdjax
from qdjax.run import run_search

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("env_name", ["ant", "kuka_push"])
def test_taxons_trains_its_autoencoder_on_the_env_frames(env_name):
    env = envs.make_env(env_name, episode_length=20)
    algo = qdjax.make("taxons", env, 80, generation={"population": 10}, descriptor={"epochs": 3, "interval": 2})
    state, history, _ = run_search(algo, (0,))
    h = history.arrays
    assert np.asarray(history.final("evaluations")).tolist() == [80]
    trainings, loss = h["ae_trainings"][0], h["ae_loss"][0]
    # 8 generations of 10, a training every 2nd generation from the 3rd: 3 trainings.
    assert trainings[-1] == 3
    after = loss[np.flatnonzero(np.diff(trainings, prepend=0))]  # the loss right after each training
    assert len(after) == 3 and np.all(np.isfinite(after)) and np.all(np.diff(after) < 0), after
    archive = next(iter(algo.archives(state).values()))  # the novelty archive (TAXONS has no other)
    count = int(np.asarray(archive.count)[0])
    descriptors = np.asarray(archive.data.descriptor)[0, :count]
    assert count > 0 and np.all(np.isfinite(descriptors))
    assert np.ptp(descriptors, axis=0).max() > 0  # the learned descriptors tell the frames apart
