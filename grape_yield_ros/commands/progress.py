"""Progress reporting for long commands: a one-line bar on a terminal, log lines otherwise."""

from __future__ import annotations

import logging
import time


class Progress:
    """``step(note)`` after each item; ``close()`` at the end. ``total`` may be None (unknown)."""

    def __init__(self, total: int | None, unit: str = "items", stream=None, every_s: float = 5.0):
        self.total, self.unit, self.stream = total, unit, stream
        self.n = 0
        self.t0 = self.last = time.perf_counter()
        self.every_s = every_s
        self.tty = bool(stream is not None and hasattr(stream, "isatty") and stream.isatty())
        self.log = logging.getLogger("grape-yield.progress")

    def step(self, note: str = "") -> None:
        self.n += 1
        now = time.perf_counter()
        rate = self.n / max(now - self.t0, 1e-9)
        of = f"/{self.total}" if self.total else ""
        eta = f", eta {max(self.total - self.n, 0) / rate:.0f} s" if self.total else ""
        line = f"{self.n}{of} {self.unit} ({rate:.2f}/s{eta}) {note}"
        if self.tty:
            width = 30
            bar = ""
            if self.total:
                k = int(width * min(self.n / self.total, 1.0))
                bar = "[" + "#" * k + "." * (width - k) + "] "
            self.stream.write("\r" + bar + line + "\033[K")
            self.stream.flush()
        elif now - self.last >= self.every_s or self.n == 1 or (self.total and self.n == self.total):
            self.log.info("%s", line)
            self.last = now

    def close(self) -> None:
        if self.tty and self.n:
            self.stream.write("\n")
            self.stream.flush()
