"""Crash-safe result files: every write goes to a temporary file in the same folder, is flushed
to disk, then atomically renamed over the target, so an interrupted run never leaves a
half-written file. Also the (de)serialisation of search-state pytrees for checkpoints."""
from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np


def _atomic_write(path: Path, write: Callable[[Any], None], mode: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; results should be readable as usual
    try:
        with os.fdopen(fd, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path, obj) -> None:
    _atomic_write(path, lambda f: json.dump(obj, f, indent=2, default=jsonable), "w")


def write_csv(path, header: list[str], rows) -> None:
    def write(f):
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)

    _atomic_write(path, write, "w")


def write_npz(path, **arrays) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    _atomic_write(path, lambda f: f.write(buf.getvalue()), "wb")


def write_bytes(path, data: bytes) -> None:
    _atomic_write(path, lambda f: f.write(data), "wb")


def jsonable(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")


def _is_key(leaf) -> bool:
    return hasattr(leaf, "dtype") and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def state_to_arrays(state) -> dict[str, np.ndarray]:
    """Flat {'leaf_i': array} of a pytree; typed PRNG keys are stored as their raw key data."""
    out = {}
    for i, leaf in enumerate(jax.tree.leaves(state)):
        out[f"leaf_{i}"] = np.asarray(jax.random.key_data(leaf) if _is_key(leaf) else leaf)
    return out


def arrays_to_state(template, arrays) -> Any:
    """Inverse of `state_to_arrays`, given a template pytree of the same structure."""
    leaves, treedef = jax.tree.flatten(template)
    restored = []
    for i, leaf in enumerate(leaves):
        a = arrays[f"leaf_{i}"]
        if _is_key(leaf):
            restored.append(jax.random.wrap_key_data(jnp.asarray(a), impl=jax.random.key_impl(leaf)))
        else:
            if a.shape != np.shape(leaf):
                raise ValueError(f"checkpoint leaf {i} has shape {a.shape}, expected {np.shape(leaf)}")
            restored.append(jnp.asarray(a, dtype=leaf.dtype))
    return jax.tree.unflatten(treedef, restored)
