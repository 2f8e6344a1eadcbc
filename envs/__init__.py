"""Environments re-written in jax.numpy, and their registry (name -> class)."""
from __future__ import annotations

import dataclasses
import sys
import types
import typing

from envs.base import Env, Rollout, evaluate, render_frames, sample_indices
from envs.billiard import Billiard
from envs.collectball import CollectBall
from envs.curling import Curling
from envs.hardmaze import HardMaze
from envs.mjx.ant import Ant  # imports mujoco only when an Ant is built
from envs.mjx.ant_maze import AntMaze  # imports mujoco only when an AntMaze is built
from envs.mjx.kuka_push import KukaPush  # imports mujoco only when a KukaPush is built
from envs.point2d import Point2D
from envs.redundant_arm import RedundantArm

ENVIRONMENTS = {cls.name: cls for cls in (HardMaze, Curling, Billiard, RedundantArm, CollectBall, Point2D, AntMaze, Ant, KukaPush)}


def describe(cls) -> str:
    """One line on an environment: the first line of its module's docstring."""
    doc = sys.modules[cls.__module__].__doc__ or cls.__name__
    return doc.strip().splitlines()[0].rstrip(".")


def _checked(name: str, value, annotation):
    """`value` for a parameter of this annotation (numpy scalars as Python numbers), or a
    ValueError naming the parameter: the right type, finite numbers, tuples of the right kind."""
    import math
    import numbers

    import numpy as np

    if isinstance(value, np.generic):
        value = value.item()
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        annotation = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    bad = lambda rule: ValueError(f"env.{name}={value!r} is invalid: {rule}")
    if annotation is bool:
        if not isinstance(value, bool):
            raise bad("must be true or false")
    elif annotation is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise bad("must be an integer")
        if not -(2**31) <= value < 2**31:
            raise bad("must fit in int32")
        value = int(value)
    elif annotation is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise bad("must be a finite number")
        if abs(value) > float(np.finfo(np.float32).max):
            raise bad("must be a float32 number")
        value = float(value)
    elif origin is tuple:
        if not isinstance(value, (tuple, list)):
            raise bad("must be a tuple")
        kinds = [a for a in args if a is not Ellipsis]
        if Ellipsis not in args and len(value) != len(args):
            raise bad(f"must have {len(args)} values")
        value = tuple(_checked(f"{name}[{i}]", v, kinds[min(i, len(kinds) - 1)]) for i, v in enumerate(value))
    elif annotation is str and not isinstance(value, str):
        raise bad("must be a string")
    return value


def make_env(name: str, **params) -> Env:
    """An environment by registry name, with optional parameter overrides (e.g. episode_length),
    each checked against the parameter's type before the environment checks its own rules."""
    if name not in ENVIRONMENTS:
        raise ValueError(f"unknown environment {name!r}; valid: {', '.join(sorted(ENVIRONMENTS))}")
    cls = ENVIRONMENTS[name]
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    for key in params:
        if key not in fields:
            raise ValueError(
                f"unknown parameter env.{key} for {name}; valid: {', '.join('env.' + k for k in sorted(fields))}"
            )
        params[key] = _checked(key, params[key], hints.get(key))
    if "episode_length" in params and params["episode_length"] < 1:
        raise ValueError(f"env.episode_length={params['episode_length']}: must be >= 1")
    return cls(**params)


__all__ = ["ENVIRONMENTS", "describe", "Ant", "AntMaze", "Billiard", "CollectBall", "Curling", "Env", "HardMaze", "KukaPush", "Point2D", "RedundantArm", "Rollout", "evaluate", "make_env", "render_frames", "sample_indices"]
