"""A dependency-free progress bar for long runs (redrawn in place on a terminal, a line every
10% otherwise, e.g. in CI logs)."""
from __future__ import annotations

import sys
import time


class ProgressBar:
    def __init__(self, total: int, label: str, unit: str = "evals", enabled: bool = True, stream=None):
        self.total, self.label, self.unit, self.enabled = max(int(total), 1), label, unit, enabled
        self.stream = stream or sys.stderr
        self.start = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_decile = -1

    def update(self, done: int, info: str = "") -> None:
        if not self.enabled:
            return
        frac = min(max(done / self.total, 0.0), 1.0)
        elapsed = time.perf_counter() - self.start
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        bar = "#" * int(frac * 30)
        line = (f"{self.label} [{bar:<30}] {100 * frac:5.1f}% {done}/{self.total} {self.unit}"
                f"  {elapsed:6.1f}s elapsed, ETA {eta:6.1f}s  {info}")
        if self.tty:
            self.stream.write("\r" + line)
            self.stream.flush()
        elif int(frac * 10) > self._last_decile:
            self._last_decile = int(frac * 10)
            self.stream.write(line + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
