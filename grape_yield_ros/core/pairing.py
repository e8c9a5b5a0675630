"""Streaming pairing of two message streams by nearest header stamp.

Used for colour + depth both offline (bag reader) and live (nodes), so that both
paths pair the same messages. Items arrive per stream in (roughly) stamp order; a
pair is emitted as soon as no later arrival could give either side a nearer
partner. Items left without a partner within the tolerance are counted and dropped.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any


@dataclass
class PairStats:
    paired: int = 0
    unpaired_a: int = 0
    unpaired_b: int = 0


class StampPairer:
    """Pair stream ``a`` with stream ``b`` by nearest stamp within ``tolerance_ns``.

    Two items pair when each is the other's nearest (within the tolerance; ties go to
    the older item), which does not depend on how the two streams interleave.

    ``push(stream, stamp_ns, item)`` returns the list of pairs ``(stamp_a, item_a,
    stamp_b, item_b)`` that became final; ``flush()`` returns the rest at end of input.
    ``max_buffer`` bounds memory when one stream stops (oldest items are then dropped
    as unpaired).
    """

    def __init__(self, tolerance_ns: int, max_buffer: int = 64):
        self.tol = int(tolerance_ns)
        self.max_buffer = int(max_buffer)
        self.buf = {"a": deque(), "b": deque()}
        self.watermark = {"a": None, "b": None}
        self.history = {"a": deque(maxlen=16), "b": deque(maxlen=16)}
        self.stats = PairStats()

    def push(self, stream: str, stamp_ns: int, item: Any) -> list[tuple[int, Any, int, Any]]:
        if stream not in self.buf:
            raise ValueError(f"stream must be 'a' or 'b', got {stream!r}")
        stamp_ns = int(stamp_ns)
        self.buf[stream].append((stamp_ns, item))
        wm = self.watermark[stream]
        self.watermark[stream] = stamp_ns if wm is None else max(wm, stamp_ns)
        out = self._emit(final=False)
        for s in ("a", "b"):
            while len(self.buf[s]) > self.max_buffer:
                self._drop(s, paired=False)
        return out

    def flush(self) -> list[tuple[int, Any, int, Any]]:
        out = self._emit(final=True)
        for s in ("a", "b"):
            while self.buf[s]:
                self.buf[s].popleft()
                self._count_unpaired(s)
        return out

    def _count_unpaired(self, s: str) -> None:
        if s == "a":
            self.stats.unpaired_a += 1
        else:
            self.stats.unpaired_b += 1

    def _nearest(self, stream: str, stamp: int):
        """(distance, stamp) of the item of ``stream`` nearest ``stamp`` within tolerance, or None.

        Looks at buffered items and at recently removed ones, so that the choice is the
        same whatever order the two streams arrive in. Ties go to the older item.
        """
        best = None
        for t in list(self.history[stream]) + [t for t, _ in self.buf[stream]]:
            d = abs(t - stamp)
            if d <= self.tol and (best is None or (d, t) < best):
                best = (d, t)
        return best

    def _settled(self, stream: str, stamp: int, dist: int, final: bool) -> bool:
        """True when no future item of ``stream`` can come nearer to ``stamp`` than ``dist``."""
        wm = self.watermark[stream]
        return final or (wm is not None and wm >= stamp + dist)

    def _drop(self, s: str, paired: bool):
        t, item = self.buf[s].popleft()
        self.history[s].append(t)
        if not paired:
            self._count_unpaired(s)
        return t, item

    def _emit(self, final: bool) -> list[tuple[int, Any, int, Any]]:
        """Emit mutual-nearest pairs (each is the other's nearest within tolerance)."""
        out = []
        while self.buf["a"] or self.buf["b"]:
            heads = [(self.buf[s][0][0], s) for s in ("a", "b") if self.buf[s]]
            stamp, s = min(heads)  # the globally oldest buffered item
            other = "b" if s == "a" else "a"
            nn = self._nearest(other, stamp)
            if not self._settled(other, stamp, self.tol if nn is None else nn[0], final):
                break
            if nn is None or not any(t == nn[1] for t, _ in self.buf[other]):
                self._drop(s, paired=False)  # no partner, or its nearest is already taken
                continue
            back = self._nearest(s, nn[1])
            if not self._settled(s, nn[1], back[0], final):
                break
            if back[1] != stamp:
                self._drop(s, paired=False)  # its nearest partner prefers another item
                continue
            while self.buf[other][0][0] != nn[1]:
                self._drop(other, paired=False)  # older items of the other stream: no partner now
            x = self._drop(s, paired=True)
            y = self._drop(other, paired=True)
            self.stats.paired += 1
            out.append((x[0], x[1], y[0], y[1]) if s == "a" else (y[0], y[1], x[0], x[1]))
        return out
