"""Streaming nearest-stamp pairing of colour and depth (core.pairing)."""

import numpy as np

from grape_yield_ros.core.pairing import StampPairer

MS = 1_000_000


def _run(a_stamps, b_stamps, tol_ms=20, order=None):
    p = StampPairer(tol_ms * MS)
    events = [("a", t) for t in a_stamps] + [("b", t) for t in b_stamps]
    if order is None:
        events.sort(key=lambda e: e[1])
    else:
        events = [events[i] for i in order]
    pairs = []
    for s, t in events:
        pairs += p.push(s, t, t)
    pairs += p.flush()
    return [(pa, pb) for pa, _, pb, _ in pairs], p.stats


def test_pairs_nearest_within_tolerance_and_counts_unpaired():
    depth = [i * 200 * MS for i in range(10)]                    # 5 Hz
    color = [t + 7 * MS for i, t in enumerate(depth) if i != 4]  # colour 7 ms late, one missing
    color.append(depth[-1] + 100 * MS)                           # a stray colour frame, no partner
    pairs, stats = _run(depth, color)
    assert [a for a, _ in pairs] == [t for i, t in enumerate(depth) if i != 4]
    assert all(b - a == 7 * MS for a, b in pairs)
    assert (stats.paired, stats.unpaired_a, stats.unpaired_b) == (9, 1, 1)


def test_nearest_partner_wins_over_first_candidate():
    # b at 15 ms is within tolerance of a=0 but a=18 is nearer: it must go to a=18.
    pairs, stats = _run([0, 18 * MS], [15 * MS])
    assert pairs == [(18 * MS, 15 * MS)]
    assert stats.unpaired_a == 1


def test_arrival_interleaving_does_not_change_result():
    rng = np.random.default_rng(0)
    a = sorted(int(x) for x in rng.integers(0, 5000, 40) * MS)
    b = sorted(int(x) + int(rng.integers(-15, 15)) * MS for x in a[::2])
    ref, _ = _run(a, b)
    # all of a first, then all of b (a stream that lags far behind the other)
    lagged, _ = _run(a, b, order=list(range(len(a) + len(b))))
    assert ref == lagged
    assert all(abs(x - y) <= 20 * MS for x, y in ref)


def _greedy_reference(a, b, tol):
    """Brute force: repeatedly take the closest remaining (a, b) within tol (ties: older a, older b)."""
    edges = sorted((abs(x - y), x, y) for x in a for y in b if abs(x - y) <= tol)
    ua, ub, out = set(), set(), []
    for _, x, y in edges:
        if x not in ua and y not in ub:
            ua.add(x)
            ub.add(y)
            out.append((x, y))
    return sorted(out)


def test_matches_brute_force_greedy_matching_under_random_interleavings():
    rng = np.random.default_rng(1)
    for trial in range(40):
        a = sorted(set(int(x) * MS for x in rng.integers(0, 3000, 25)))
        b = sorted(set(int(x) * MS for x in rng.integers(0, 3000, 25)))
        # random merge that keeps each stream in order (a lagging or leading stream)
        picks = rng.permutation(["a"] * len(a) + ["b"] * len(b))
        ia = ib = 0
        p = StampPairer(20 * MS)
        got = []
        for s in picks:
            if s == "a":
                got += p.push("a", a[ia], None)
                ia += 1
            else:
                got += p.push("b", b[ib], None)
                ib += 1
        got += p.flush()
        assert [x for x, _, _, _ in got] == sorted(x for x, _, _, _ in got), "pairs out of stamp order"
        assert sorted((x, y) for x, _, y, _ in got) == _greedy_reference(a, b, 20 * MS), trial
        assert p.stats.paired + p.stats.unpaired_a == len(a)
        assert p.stats.paired + p.stats.unpaired_b == len(b)


def test_second_best_partner_is_used_when_the_best_is_taken_and_window_stays_small():
    p = StampPairer(20)
    out = []
    # colour (b) at 0, 33, 66 ...; depth (a) 17 is within 20 of 0 and 33, depth 30 is nearer to 33
    for kind, s in [("b", 0), ("a", 17), ("b", 33), ("a", 30), ("b", 66), ("a", 66), ("b", 99), ("a", 99),
                    ("b", 200), ("a", 200)]:
        out += p.push(kind, s, s)
        assert len(p.items["a"]) + len(p.items["b"]) <= 6  # a small window, not the whole stream
    out += p.flush()
    assert [(x, y) for x, _, y, _ in out] == [(17, 0), (30, 33), (66, 66), (99, 99), (200, 200)]
    assert p.stats.unpaired_a == 0 and p.stats.unpaired_b == 0
    q = StampPairer(5)
    assert q.push("a", 100, "d") == [] and q.push("b", 300, "c") == []
    assert q.flush() == [] and q.stats.unpaired_a == 1 and q.stats.unpaired_b == 1


def test_settle_commits_the_newest_pair_but_keeps_items_still_waiting_for_a_partner():
    p = StampPairer(20 * MS)
    assert p.push("a", 0, "d0") == []
    assert p.push("b", 5 * MS, "c0") == []       # a nearer depth could still come
    assert p.push("b", 200 * MS, "c1") == []     # its depth has not arrived yet
    assert [(x, y) for x, _, y, _ in p.settle()] == [(0, 5 * MS)]
    assert p.stats.unpaired_b == 0 and len(p.items["b"]) == 1
    assert [(x, y) for x, _, y, _ in p.push("a", 201 * MS, "d1") + p.flush()] == [(201 * MS, 200 * MS)]


def test_commit_ahead_pairs_a_steady_camera_without_waiting_for_the_next_frame():
    """5 Hz colour 3 ms before 5 Hz depth: once each stream has shown its period, a pair is final as
    soon as both are in (no item of either can come within half a period of the last)."""
    from grape_yield_ros.core.pairing import StampPairer

    p = StampPairer(20_000_000)
    period = 200_000_000
    got = []
    for k in range(6):
        t = 10**12 + k * period
        got += p.push("b", t - 3_000_000, f"c{k}")
        got += p.push("a", t, f"d{k}")
        ahead = p.commit_ahead()
        if k < 3:
            assert ahead == []        # three intervals of each stream first
        else:
            assert [x[1] for x in ahead] == [f"d{k}"]
        got += ahead
    assert [(x[1], x[3]) for x in got] == [(f"d{k}", f"c{k}") for k in range(6)]


def test_commit_ahead_waits_where_a_nearer_partner_could_still_come():
    """Depth at 5 Hz but colour at 50 Hz: the colour 15 ms after a depth image could be nearer than
    the one 12 ms before it, and half the colour period (10 ms) does not rule it out."""
    from grape_yield_ros.core.pairing import StampPairer

    p = StampPairer(20_000_000)
    for k in range(4):
        p.push("a", k * 200_000_000, k)
        for j in range(10):
            p.push("b", k * 200_000_000 - 12_000_000 + j * 20_000_000, (k, j))
    p.push("a", 800_000_000, 4)
    p.push("b", 800_000_000 - 12_000_000, (4, 0))
    assert [x for x in p.commit_ahead() if x[0] == 800_000_000] == []
