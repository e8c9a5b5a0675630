"""FrameJoin: a stage's inputs put together by frame."""

from types import SimpleNamespace as NS

from grape_yield_ros.messages.join import FrameJoin


def _frame(stamp, colour=None):
    return NS(stamp=stamp, colour=colour if colour is not None else stamp - 3)


def test_a_frame_is_handed_over_once_all_its_pieces_are_in_whatever_the_order():
    j = FrameJoin({"depth": lambda f: f.stamp, "det": lambda f: f.colour}, key=lambda f: f.stamp)
    assert j.piece("depth", 100, "d100") == []
    assert j.frame(_frame(100)) == []
    out = j.piece("det", 97, "x97")
    assert [(f.stamp, p) for f, p in out] == [(100, {"depth": "d100", "det": "x97"})]
    assert j.dropped == 0 and not j.frames


def test_an_older_incomplete_frame_is_given_up_when_a_newer_completes():
    j = FrameJoin({"depth": lambda f: f.stamp}, key=lambda f: f.stamp)
    j.frame(_frame(100))
    j.frame(_frame(200))
    out = j.piece("depth", 200, "d200")          # 100's piece was lost upstream (keep last)
    assert [f.stamp for f, _ in out] == [200] and j.dropped == 1 and not j.frames
    assert j.piece("depth", 100, "late") == []   # and a late piece of it finds no frame
    assert j.dropped == 1


def test_waiting_frames_are_bounded():
    j = FrameJoin({"depth": lambda f: f.stamp}, key=lambda f: f.stamp, max_pending=3)
    for s in range(10):
        j.frame(_frame(s))
    assert len(j.frames) == 3 and j.dropped == 7
    assert [f.stamp for f, _ in j.piece("depth", 9, "d9")] == [9] and j.dropped == 9


def test_a_stage_with_no_other_inputs_gets_each_frame_at_once():
    j = FrameJoin({}, key=lambda f: f.stamp)
    assert [f.stamp for f, _ in j.frame(_frame(5))] == [5]
