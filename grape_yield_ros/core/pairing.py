"""Streaming pairing of two message streams by nearest header stamp.

Used for colour + depth both offline (bag reader) and live (nodes), so that both
paths pair the same messages.

The pairing is the greedy nearest-first matching: over all (a, b) with
``|t_a - t_b| <= tolerance``, take the closest pair, remove both, repeat (ties: the
older ``a``, then the older ``b``). Every item is in at most one pair, each pair is as
close as the others allow, and the result does not depend on how the two streams
interleave in arrival. It is computed streaming: a candidate pair is committed as
soon as no message still to come could form a closer pair with either of its items
(items arrive per stream in stamp order), and pairs are released in stamp order of
stream ``a``. Items left without a partner are counted and dropped.
"""

from __future__ import annotations

import collections
import heapq
from dataclasses import dataclass
from typing import Any


@dataclass
class PairStats:
    paired: int = 0
    unpaired_a: int = 0
    unpaired_b: int = 0


class StampPairer:
    """Pair stream ``a`` with stream ``b`` by nearest stamp within ``tolerance_ns``.

    ``push(stream, stamp_ns, item)`` returns the pairs ``(stamp_a, item_a, stamp_b,
    item_b)`` that became final, in ``stamp_a`` order; ``flush()`` returns the rest at
    end of input. ``max_buffer`` bounds memory when one stream stops (the oldest items
    are then decided as if the input had ended).
    """

    def __init__(self, tolerance_ns: int, max_buffer: int = 64):
        self.tol = int(tolerance_ns)
        self.max_buffer = int(max_buffer)
        self.items: dict[str, list] = {"a": [], "b": []}  # [stamp, seq, item], stamp order, undecided
        self.watermark = {"a": None, "b": None}
        self.stats = PairStats()
        self._ready: list = []  # heap of committed pairs (stamp_a, seq_a, stamp_b, item_a, item_b)
        self._seq = 0
        #: recent stamp intervals of each stream (its frame period), for commit_ahead
        self.intervals = {"a": collections.deque(maxlen=16), "b": collections.deque(maxlen=16)}

    def push(self, stream: str, stamp_ns: int, item: Any) -> list[tuple[int, Any, int, Any]]:
        if stream not in self.items:
            raise ValueError(f"stream must be 'a' or 'b', got {stream!r}")
        t = int(stamp_ns)
        wm = self.watermark[stream]
        if wm is not None and t > wm:
            self.intervals[stream].append(t - wm)
        self.watermark[stream] = t if wm is None else max(wm, t)
        buf = self.items[stream]
        # keep stamp order (a late message is inserted at its place)
        i = len(buf)
        while i and buf[i - 1][0] > t:
            i -= 1
        buf.insert(i, [t, self._seq, item])
        self._seq += 1
        final = any(len(b) > self.max_buffer for b in self.items.values())
        return self._resolve(final)

    def flush(self) -> list[tuple[int, Any, int, Any]]:
        return self._resolve(final=True)

    def settle(self) -> list[tuple[int, Any, int, Any]]:
        """Commit the pairs the buffered items allow now, as if no closer item will come,
        but keep unmatched items (their partner may still arrive). For live input, after
        a quiet spell: without it the newest pair waits for the next frame."""
        return self._resolve(final=False, settle=True)

    def commit_ahead(self) -> list[tuple[int, Any, int, Any]]:
        """Live input: commit the pairs that no item can still beat if each stream's next item comes
        at least half its shortest recent interval (its frame period) after its newest; pairs need
        not wait for the next frame then. Exact for streams at a steady rate (every camera); offline
        input never calls it. Needs three intervals of each stream first."""
        if min(len(g) for g in self.intervals.values()) < 3:
            return []
        return self._resolve(final=False, ahead=True)

    # -- internals -------------------------------------------------------------------------
    def _future_far(self, stream: str, stamp: int, d: int, final: bool, ahead: bool = False) -> bool:
        """No future item of ``stream`` can come closer than ``d`` to ``stamp`` (``ahead``: nor
        before half the stream's shortest recent interval after its newest item)."""
        wm = self.watermark[stream]
        if ahead and wm is not None:
            wm += min(self.intervals[stream]) // 2
        return final or (wm is not None and wm - stamp >= d)

    def _resolve(self, final: bool, settle: bool = False, ahead: bool = False) -> list[tuple[int, Any, int, Any]]:
        A, B, tol = self.items["a"], self.items["b"], self.tol
        edges = []
        j0 = 0
        for ia, (ta, sa, _) in enumerate(A):
            while j0 < len(B) and B[j0][0] < ta - tol:
                j0 += 1
            j = j0
            while j < len(B) and B[j][0] <= ta + tol:
                edges.append((abs(B[j][0] - ta), ta, sa, B[j][0], B[j][1], ia, j))
                j += 1
        edges.sort()
        pairs: dict[int, int] = {}
        used_b: set[int] = set()
        blocked_a, blocked_b = set(), set()
        for d, ta, _, tb, _, ia, ib in edges:
            if ia in pairs or ib in used_b:
                continue
            if ia in blocked_a or ib in blocked_b or not (
                    self._future_far("b", ta, d, final or settle, ahead)
                    and self._future_far("a", tb, d, final or settle, ahead)):
                blocked_a.add(ia)  # a closer pair may still take one of them: wait
                blocked_b.add(ib)
                continue
            pairs[ia] = ib
            used_b.add(ib)
        for ia, ib in pairs.items():
            a, b = A[ia], B[ib]
            heapq.heappush(self._ready, (a[0], a[1], b[0], a[2], b[2]))
            self.stats.paired += 1
        # unpaired: no candidate left now, and none can come
        open_edges = [(ia, ib) for *_, ia, ib in edges if ia not in pairs and ib not in used_b]
        has_edge_a = {ia for ia, _ in open_edges}
        has_edge_b = {ib for _, ib in open_edges}
        drop_a = {ia for ia, (ta, _, _) in enumerate(A)
                  if ia not in pairs and ia not in has_edge_a and self._future_far("b", ta, tol + 1, final)}
        drop_b = {ib for ib, (tb, _, _) in enumerate(B)
                  if ib not in used_b and ib not in has_edge_b and self._future_far("a", tb, tol + 1, final)}
        self.stats.unpaired_a += len(drop_a)
        self.stats.unpaired_b += len(drop_b)
        self.items["a"] = [x for i, x in enumerate(A) if i not in pairs and i not in drop_a]
        self.items["b"] = [x for i, x in enumerate(B) if i not in used_b and i not in drop_b]
        # release committed pairs in stamp-a order, once no earlier pair can still appear
        horizon = None
        if not (final or settle):
            pend = [x[0] for x in self.items["a"]]
            wm = self.watermark["a"]
            horizon = min(pend) if pend else wm
            if horizon is None:
                return []
        out = []
        while self._ready and (horizon is None or self._ready[0][0] <= horizon):
            ta, _, tb, ia, ib = heapq.heappop(self._ready)
            out.append((ta, ia, tb, ib))
        return out
