"""Log lines of one kind at a bounded rate, so a flood of bad input cannot fill a disk.

``RateLimitedLog(logger, "uav 3: rejected")`` logs the first `FIRST` lines in full; after that
at most one summary line per `INTERVAL_S`, with the count by reason of what it did not log
since the previous line; `flush` writes the last summary (a service calls it when it closes).
Whatever is logged, everything is counted (the caller's counters, `common.protocol.DecodeStats`).
Under a flood of 100 bad messages a second a log grows by ~FIRST lines, then ~15 bytes a second.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable

__all__ = ["FIRST", "INTERVAL_S", "RateLimitedLog"]

FIRST = 5  # lines logged in full
INTERVAL_S = 10.0  # then at most one summary line this often


class RateLimitedLog:
    """A bounded-rate logger of one kind of line (see the module doc). Thread-safe."""

    def __init__(self, logger: logging.Logger, prefix: str, *, first: int = FIRST, interval_s: float = INTERVAL_S,
                 level: int = logging.WARNING, clock: Callable[[], float] = time.monotonic) -> None:
        self.logger = logger
        self.prefix = prefix
        self.first = first
        self.interval_s = interval_s
        self.level = level
        self.clock = clock
        self.total = 0  # lines asked for
        self.logged = 0  # lines written (in full or as summaries)
        self._unlogged: Counter[str] = Counter()  # reason -> lines not written since the last line
        self._last = clock()
        self._lock = threading.Lock()

    def add(self, reason: str, message: str | Callable[[], str]) -> None:
        """One line of ``reason`` (``message``: its text, or a function that makes it only if it is logged)."""
        with self._lock:
            self.total += 1
            if self.total <= self.first:
                text = message() if callable(message) else message
                more = f" (from now on counted, and summed up every {self.interval_s:g} s)" \
                    if self.total == self.first else ""
                self._write(f"{self.prefix}: {text}{more}")
                return
            self._unlogged[reason] += 1
            if self.clock() - self._last >= self.interval_s:
                self._summary()

    def flush(self) -> None:
        """Write the summary of what is not logged yet, if anything."""
        with self._lock:
            if self._unlogged:
                self._summary()

    def _summary(self) -> None:
        n = sum(self._unlogged.values())
        by = ", ".join(f"{r} {c}" for r, c in self._unlogged.most_common())
        self._write(f"{self.prefix}: {n} more in {self.clock() - self._last:.0f} s ({by}); {self.total} in all")
        self._unlogged.clear()

    def _write(self, text: str) -> None:
        self.logged += 1
        self._last = self.clock()
        self.logger.log(self.level, "%s", text)
