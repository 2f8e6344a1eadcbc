"""Crash-safe result files: every write goes to a temporary file in the same folder, is flushed
to disk, then atomically renamed over the target, so an interrupted run never leaves a
half-written file (a full disk leaves the previous version in place)."""
from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

#: The temporary files of writes in progress: a signal handler that must exit at once removes
#: them first (`discard_pending`), so that an interrupted write leaves no stray file.
PENDING: set[str] = set()


def discard_pending() -> None:
    """Remove the temporary files of the writes in progress (before an immediate exit)."""
    for tmp in list(PENDING):
        try:
            os.unlink(tmp)
        except OSError:
            pass
        PENDING.discard(tmp)


def _atomic_write(path: Path, write: Callable[[Any], None], mode: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    PENDING.add(tmp)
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
    finally:
        PENDING.discard(tmp)


def read_json(path) -> Any:
    """A JSON file's content; a file that does not parse is a ValueError naming it (a truncated
    file, a hand edit) rather than the parser's bare position."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path} is not valid JSON ({e}): it was cut short or edited; restore it, or start the "
                         "run again with --overwrite") from None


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
