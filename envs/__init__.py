"""Environments re-written in jax.numpy, and their registry (name -> class)."""
from __future__ import annotations

import sys

from envs.base import Env, Rollout, evaluate, render_frames, sample_indices
from envs.billiard import Billiard
from envs.collectball import CollectBall
from envs.curling import Curling
from envs.hardmaze import HardMaze
from envs.point2d import Point2D
from envs.redundant_arm import RedundantArm

ENVIRONMENTS = {cls.name: cls for cls in (HardMaze, Curling, Billiard, RedundantArm, CollectBall, Point2D)}


def describe(cls) -> str:
    """One line on an environment: the first line of its module's docstring."""
    doc = sys.modules[cls.__module__].__doc__ or cls.__name__
    return doc.strip().splitlines()[0].rstrip(".")


def make_env(name: str, **params) -> Env:
    """An environment by registry name, with optional parameter overrides (e.g. episode_length)."""
    if name not in ENVIRONMENTS:
        raise ValueError(f"unknown environment {name!r}; valid: {', '.join(sorted(ENVIRONMENTS))}")
    cls = ENVIRONMENTS[name]
    import dataclasses

    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in params:
        if key not in fields:
            raise ValueError(
                f"unknown parameter env.{key} for {name}; valid: {', '.join('env.' + k for k in sorted(fields))}"
            )
    return cls(**params)


__all__ = ["ENVIRONMENTS", "describe", "Billiard", "CollectBall", "Curling", "Env", "HardMaze", "Point2D", "RedundantArm", "Rollout", "evaluate", "make_env", "render_frames", "sample_indices"]
