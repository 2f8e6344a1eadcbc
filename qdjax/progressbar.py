"""A dependency-free progress bar for long runs (redrawn in place on a terminal, a line every
10% otherwise, e.g. in CI logs), and the line that reports a long compilation."""
from __future__ import annotations

import sys
import time


class ProgressBar:
    def __init__(self, total: int, label: str, unit: str = "evals", enabled: bool = True, stream=None,
                 initial: int = 0):
        """`initial`: what was done before this process (a resumed run): the ETA counts only the
        progress made since."""
        self.total, self.label, self.unit, self.enabled = max(int(total), 1), label, unit, enabled
        self.stream = stream or sys.stderr
        self.start = time.perf_counter()
        self.initial = int(initial)
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_decile = -1

    def update(self, done: int, info: str = "") -> None:
        if not self.enabled:
            return
        frac = min(max(done / self.total, 0.0), 1.0)
        elapsed = time.perf_counter() - self.start
        rate = (done - self.initial) / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("nan")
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


class CompileReport:
    """'compiling stax for curling... 41 s': redrawn on a terminal; otherwise a line when
    compiling starts and one every 30 s (a learned-space program compiles for minutes)."""

    def __init__(self, label: str, enabled: bool = True, stream=None):
        self.label, self.enabled = label, enabled
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._next = 0.0
        self._shown = False

    def __call__(self, seconds: float) -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write(f"\r{self.label}... {seconds:5.0f} s")
            self._shown = True
        elif seconds >= self._next:
            self.stream.write(f"{self.label}... {seconds:.0f} s\n")
            self._next = 30.0 * (1 + seconds // 30.0)
            self._shown = True
        self.stream.flush()

    def done(self, seconds: float) -> None:
        if self.enabled and (self._shown or seconds >= 30.0):
            self.stream.write(f"{chr(13) if self.tty else ''}{self.label}: done in {seconds:.0f} s\n")
            self.stream.flush()
