"""The `qdjax` command's entry point: take SIGINT and SIGTERM before anything heavy is imported.

Importing JAX takes seconds, and a Ctrl-C then would end in a KeyboardInterrupt traceback from
deep inside an import (or be swallowed by a garbage-collection callback, the run going on). This
module installs a handler that exits at once with a one-line message, then imports the command
line, which installs its own handlers before it writes anything."""
from __future__ import annotations

import os
import signal
import sys


def _early(signum, frame) -> None:
    sys.stderr.write("\nqdjax: interrupted while starting: nothing was written\n")
    sys.stderr.flush()
    os._exit(128 + signum)


def main() -> int:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _early)
    from qdjax.cli import main as cli_main

    return cli_main()


if __name__ == "__main__":
    sys.exit(main())
