"""Checkpoints: a run's state, metrics history and wall time in one atomically written npz.

Arrays are keyed by their path in the state pytree (`state/.population.genome`), never by
position, beside the package version and the run's configuration (`meta/config`, the JSON of
config.json). Loading checks all three against the run being resumed and refuses, naming the
difference: another configuration, another version, or a state whose fields or shapes differ
(a new field, a k=10 checkpoint resumed as k=15, ...). An unreadable file (truncated, empty,
not an npz) is refused with the same kind of message. Typed PRNG keys are stored as their raw
key data.

States sharded over devices are saved gathered, real seeds only (`Runner.gather`: the padding
slots are not part of the run), and restored re-sharded (`Runner.place` pads them again and
`jax.device_put`s them to the mesh's NamedSharding), so a checkpoint does not depend on the
device count it was written with: a 4-device run resumes on 1 device, or on 3.

npz rather than orbax-checkpoint: one file written atomically with the other results
(`qdjax.io`), readable with numpy alone, and no asynchronous machinery to wait for at exit.
Orbax's strength, each device writing its own shards of a huge array in parallel, buys nothing
here: a search state is megabytes, the seeds' rows are independent, and the file must hold only
the real seeds, whatever the padding of the run that wrote it.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from qdjax import io as qio

VERSION_KEY, CONFIG_KEY, WALL_KEY = "meta/version", "meta/config", "meta/wall_seconds"


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed (the message names why and what to do)."""


def _is_key(leaf) -> bool:
    return hasattr(leaf, "dtype") and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _paths(tree) -> list[tuple[str, Any]]:
    return [(jax.tree_util.keystr(path), leaf) for path, leaf in jax.tree_util.tree_leaves_with_path(tree)]


def save(path: Path, state, history: dict[str, np.ndarray], wall_seconds: float, config: dict, version: str) -> None:
    arrays = {f"state/{p}": np.asarray(jax.random.key_data(x) if _is_key(x) else x) for p, x in _paths(state)}
    arrays.update({f"history/{k}": np.asarray(v) for k, v in history.items()})
    arrays[VERSION_KEY] = np.asarray(version)
    arrays[CONFIG_KEY] = np.asarray(json.dumps(config, sort_keys=True, default=qio.jsonable))
    arrays[WALL_KEY] = np.float64(wall_seconds)
    qio.write_npz(path, **arrays)


def _differences(saved: dict, wanted: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(saved) | set(wanted)):
        a, b = saved.get(key, "<absent>"), wanted.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} in the checkpoint, {b!r} now")
    return out


def load(path: Path, template, config: dict, version: str):
    """(state, history arrays, wall seconds) from `path`, checked against the run described by
    `config` and the state shapes of `template`."""
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = dict(f)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise CheckpointError(f"{path} is not a readable checkpoint ({type(e).__name__}: {e}); "
                              "delete it to start again, or rerun with --overwrite") from None
    for key in (VERSION_KEY, CONFIG_KEY, WALL_KEY):
        if key not in arrays:
            raise CheckpointError(f"{path} is not a qdjax checkpoint of this version (no {key}); "
                                  "rerun with --overwrite")
    saved = json.loads(str(arrays[CONFIG_KEY]))
    wanted = json.loads(json.dumps(config, sort_keys=True, default=qio.jsonable))
    if saved != wanted:
        raise CheckpointError(f"{path} belongs to another run: " + "; ".join(_differences(saved, wanted)[:6])
                              + "; use a new --out, or --overwrite")
    if str(arrays[VERSION_KEY]) != version:
        raise CheckpointError(f"{path} was written by qdjax {arrays[VERSION_KEY]}, this is {version}: its state may "
                              "not mean the same; rerun with --overwrite")
    leaves, treedef = jax.tree.flatten(template)
    restored = []
    for (name, leaf), _ in zip(_paths(template), leaves):
        key = f"state/{name}"
        if key not in arrays:
            raise CheckpointError(f"{path} has no {name} (the state's fields differ); rerun with --overwrite")
        a = arrays[key]
        if _is_key(leaf):  # the search's keys are jax.random.key's: the default implementation
            restored.append(jax.random.wrap_key_data(jnp.asarray(a)))
            continue
        if a.shape != np.shape(leaf):
            raise CheckpointError(f"{path}: {name} has shape {a.shape}, this run's is {np.shape(leaf)}; "
                                  "rerun with --overwrite")
        restored.append(jnp.asarray(a, dtype=leaf.dtype))
    extra = {k for k in arrays if k.startswith("state/")} - {f"state/{n}" for n, _ in _paths(template)}
    if extra:
        raise CheckpointError(f"{path} holds fields this run's state has not ({', '.join(sorted(extra)[:4])}); "
                              "rerun with --overwrite")
    history = {k[len("history/"):]: v for k, v in arrays.items() if k.startswith("history/")}
    return jax.tree.unflatten(treedef, restored), history, float(arrays[WALL_KEY])
