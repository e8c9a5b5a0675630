"""Joining a stage node's inputs by frame, since message_filters is not on PyPI.

A stage node consumes the ingest node's Frame messages plus what earlier stages made of each
frame (the filtered depth, the peaks' berries, the detections), all of which carry the input's
stamp. :class:`FrameJoin` holds the frames and the pieces until a frame has all of its pieces,
then hands them over together.

Every publisher sends its frames in order, so once a newer frame is complete, a piece that an
older frame still lacks will not come (it was dropped upstream, keep-last): the older frame is
given up and counted. At most ``max_pending`` frames wait; the oldest goes first.
"""

from __future__ import annotations

import collections
from typing import Any, Callable


class FrameJoin:
    """``needs``: input name -> function of the frame message giving the stamp (ns) the piece
    carries (the depth stamp for most; the colour stamp for detections).

    :meth:`frame` and :meth:`piece` return the frames now complete, oldest first, as
    ``(frame_msg, {name: piece})``. ``dropped`` counts frames given up incomplete.
    """

    def __init__(self, needs: dict[str, Callable[[Any], int]], key: Callable[[Any], int], max_pending: int = 8):
        self.needs = dict(needs)
        self.key = key
        self.max_pending = max(1, int(max_pending))
        self.frames: collections.OrderedDict[int, Any] = collections.OrderedDict()
        self.pieces: dict[str, collections.OrderedDict[int, Any]] = {n: collections.OrderedDict() for n in needs}
        self.dropped = 0

    def frame(self, msg) -> list:
        k = self.key(msg)
        self.frames[k] = msg
        self.frames.move_to_end(k)
        while len(self.frames) > self.max_pending:
            self.frames.popitem(last=False)
            self.dropped += 1
        return self._complete()

    def piece(self, name: str, stamp_ns: int, msg) -> list:
        buf = self.pieces[name]
        buf[int(stamp_ns)] = msg
        while len(buf) > 4 * self.max_pending:
            buf.popitem(last=False)
        return self._complete()

    def _complete(self) -> list:
        done = []
        for k, fmsg in list(self.frames.items()):
            stamps = {n: int(f(fmsg)) for n, f in self.needs.items()}
            if all(s in self.pieces[n] for n, s in stamps.items()):
                done.append((k, fmsg, {n: self.pieces[n].pop(s) for n, s in stamps.items()}, stamps))
        if not done:
            return []
        newest, newest_stamps = done[-1][0], done[-1][3]
        order = list(self.frames)
        for k in order[: order.index(newest) + 1]:
            if k not in {d[0] for d in done}:
                self.dropped += 1
            del self.frames[k]
        # pieces older than the newest completed frame's belong to frames given up
        for n, buf in self.pieces.items():
            for s in [s for s in buf if s < newest_stamps[n]]:
                del buf[s]
        return [(fmsg, pieces) for _, fmsg, pieces, _ in done]
