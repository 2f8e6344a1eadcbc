"""qdjax: quality-diversity search for sparse rewards, in JAX (Novelty Search, TAXONS, SERENE, STAX).

The names below load on first use, so that `import qdjax` (and the command line's start, which
must take a Ctrl-C cleanly from its first instant) does not import JAX."""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.2.0"
__all__ = ["Outcome", "Search", "SearchConfig", "functions", "make", "names", "__version__"]
_WHERE = {"functions": "qdjax.algorithms", "make": "qdjax.algorithms", "names": "qdjax.algorithms",
          "Search": "qdjax.search", "SearchConfig": "qdjax.search", "Outcome": "qdjax.task"}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        value = getattr(importlib.import_module(_WHERE[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'qdjax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
