"""Persistence peaks of a depth map: 0-dimensional persistent homology (paper section 3).

The berries of a ToF scan show as local peaks towards the camera (paper Fig. 6). We find
them with the persistence method the paper cites (Huber 2021, "imagepers"; the
``findpeaks`` topology method): a sub-level filtration of the depth map, i.e. a
super-level filtration of the *height* ``h = -depth``.

Algorithm (union-find over the pixels in filtration order, elder rule)
----------------------------------------------------------------------
* Only **valid** pixels take part (finite depth > 0); invalid pixels are holes.
* Neighbourhood: **8-connected**.
* Filtration order, a strict total order: depth ascending (nearest = highest first),
  ties broken by the row-major flat index ascending. Depths are compared as float32.
* Each pixel, in that order, looks at its already processed neighbours. With none it
  starts a new component: a **peak** is born at that pixel. Otherwise it joins the
  components of those neighbours; where it touches several, the **elder** (the one
  whose peak came first in the order) survives and every other one **dies** at this
  pixel (the saddle), with persistence ``depth(saddle) - depth(peak)``.
* A component that never dies (the global maximum, and the maximum of every island of
  valid pixels cut off by invalid ones) would have infinite persistence; we report its
  height range instead: ``depth(deepest pixel of its island) - depth(peak)``. This is
  finite, >= every persistence that died in that island, 0 for a constant island.

Persistences are in **millimetres** (float64, from the float32 metre values).

The sort key is the float32 bit pattern (positive floats order like their bits) with
the flat index in the low 32 bits: the same total order as a plain
``sorted(valid, key=lambda i: (depth[i], i))``. ``test/test_peaks.py`` holds a
plain-Python reference of this algorithm and checks equality, ties included.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

MM_PER_M = 1000.0


@dataclass
class PersistencePeaks:
    """All peaks of one depth map, strongest first.

    Arrays of length N, sorted by ``persistence_mm`` descending, ties by filtration order:

    * ``index``: int64 flat (row-major) index of the peak pixel in the depth map.
    * ``u``, ``v``: int32 column and row of the peak pixel (depth image pixels).
    * ``depth_m``: float32 depth of the peak pixel, metres.
    * ``persistence_mm``: float64, see the module docstring.
    * ``saddle_index``: int64 flat index of the pixel where the peak's component died,
      -1 for components that never die (island maxima).
    """

    index: np.ndarray
    u: np.ndarray
    v: np.ndarray
    depth_m: np.ndarray
    persistence_mm: np.ndarray
    saddle_index: np.ndarray

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @classmethod
    def empty(cls) -> "PersistencePeaks":
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, np.int32),
                   np.zeros(0, np.float32), np.zeros(0, np.float64), np.zeros(0, np.int64))

    def take(self, sel) -> "PersistencePeaks":
        """The peaks selected by a boolean mask or an index array (order kept)."""
        return PersistencePeaks(self.index[sel], self.u[sel], self.v[sel], self.depth_m[sel],
                                self.persistence_mm[sel], self.saddle_index[sel])

    def as_dict(self) -> dict[int, float]:
        """``{flat index: persistence_mm}``, for comparisons."""
        return {int(i): float(p) for i, p in zip(self.index, self.persistence_mm)}


# --------------------------------------------------------------------------- numba kernels


#: Neighbour offsets (dy, dx) of the 8-ring, bit k of a neighbour mask is ring position k.
_RING = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _ring_groups_tables() -> tuple[np.ndarray, np.ndarray]:
    """For each 8-bit set of ring positions: its number of 8-connected groups (uint8[256])
    and one ring position per group (int64[256, 4]; at most 4 groups fit in the ring)."""
    out = np.zeros(256, np.uint8)
    reps = np.zeros((256, 4), np.int64)
    for m in range(256):
        members = [k for k in range(8) if m >> k & 1]
        seen: set[int] = set()
        groups = 0
        for k in members:
            if k in seen:
                continue
            reps[m, groups] = k
            groups += 1
            stack = [k]
            seen.add(k)
            while stack:
                a = stack.pop()
                for b in members:
                    if b not in seen and max(abs(_RING[a][0] - _RING[b][0]), abs(_RING[a][1] - _RING[b][1])) == 1:
                        seen.add(b)
                        stack.append(b)
        out[m] = groups
    return out, reps


_RING_GROUPS, _RING_REPS = _ring_groups_tables()


def _first_bit_table() -> np.ndarray:
    """Index of the lowest set bit of each byte (0 for 0), int32[256]."""
    out = np.zeros(256, np.int32)
    for m in range(1, 256):
        out[m] = (m & -m).bit_length() - 1
    return out


_FIRST_BIT = _first_bit_table()


@numba.njit(cache=True, nogil=True)
def _pad(depth: np.ndarray, valid: np.ndarray, use_valid: bool):
    """(H, W) float32 depth -> (H+2, W+2) float32 with +inf at invalid pixels and the border.

    Valid: finite, > 0 and (``use_valid``) ``valid`` true. Also returns the padded index
    of the last valid pixel in filtration order (the deepest; -1 if none).
    """
    H, W = depth.shape
    out = np.full((H + 2, W + 2), np.inf, np.float32)
    deepest = -1
    dmax = -1.0
    for y in range(H):
        for x in range(W):
            v = depth[y, x]
            ok = v > 0 and v < np.inf
            if use_valid:
                ok = ok and valid[y, x]
            if ok:
                out[y + 1, x + 1] = v
                if v >= dmax:
                    dmax = v
                    deepest = (y + 1) * (W + 2) + x + 1
    return out, deepest


@numba.njit(cache=True, nogil=True)
def _lower_masks(dpad: np.ndarray) -> np.ndarray:
    """Pass 1 (vectorised sweep): per padded pixel, the 8-bit ring mask of its *lower* neighbours.

    Lower = earlier in the filtration: smaller depth, or equal depth and smaller flat
    index (the first four ring neighbours precede the pixel in flat order, so there a
    tie counts as lower). Invalid neighbours are +inf, never lower. 0 on the border.
    """
    Hp, Wp = dpad.shape
    d = dpad.ravel()
    m = np.zeros(Hp * Wp, np.uint8)
    for y in range(1, Hp - 1):
        row = y * Wp
        for x in range(1, Wp - 1):
            p = row + x
            dp = d[p]
            m[p] = (np.uint8(d[p - Wp - 1] <= dp) | (np.uint8(d[p - Wp] <= dp) << 1)
                    | (np.uint8(d[p - Wp + 1] <= dp) << 2) | (np.uint8(d[p - 1] <= dp) << 3)
                    | (np.uint8(d[p + 1] < dp) << 4) | (np.uint8(d[p + Wp - 1] < dp) << 5)
                    | (np.uint8(d[p + Wp] < dp) << 6) | (np.uint8(d[p + Wp + 1] < dp) << 7))
    return m


@numba.njit(cache=True, nogil=True)
def _classify(dpad: np.ndarray, m: np.ndarray, groups: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Pass 2 (branch-free sweep): the initial union-find array from the lower-neighbour masks.

    Returns ``par`` (int32 over the padded grid): -1 invalid; -2 a peak (no lower
    neighbour); ``-4 - mask`` a saddle candidate (lower neighbours in two or more
    8-connected groups; ``mask`` their ring bits); otherwise (a regular pixel, which
    never merges components: its lower neighbours are already connected) the padded
    index of its first lower neighbour.
    """
    Hp, Wp = dpad.shape
    d = dpad.ravel()
    par = np.empty(Hp * Wp, np.int32)
    offs = np.array([-Wp - 1, -Wp, -Wp + 1, -1, 1, Wp - 1, Wp, Wp + 1], np.int32)
    for p in range(Hp * Wp):
        mm = m[p]
        g = groups[mm]
        v = np.int32(p) + offs[first[mm]]
        v = np.int32(-2) if g == 0 else v
        v = np.int32(-4) - np.int32(mm) if g >= 2 else v
        v = np.int32(-1) if d[p] == np.inf else v
        par[p] = v
    return par


@numba.njit(cache=True, nogil=True)
def _find(par, q):
    """Root of padded pixel q (path splitting). Roots hold -2; chains never reach a pending saddle."""
    a = par[q]
    while a >= 0:
        b = par[a]
        if b < 0:
            return a
        par[q] = b
        q = a
        a = b
    return q


@numba.njit(cache=True, nogil=True)
def _merge_saddles(dpad: np.ndarray, par: np.ndarray, saddles: np.ndarray, death: np.ndarray,
                   groups: np.ndarray, reps: np.ndarray):
    """Union-find over the saddle candidates in filtration order (``saddles`` sorted).

    ``death[root] = saddle`` (padded indices) for every component that dies (elder
    rule: the component whose peak is earlier in the filtration survives).
    """
    Wp = dpad.shape[1]
    d = dpad.ravel()
    offs = np.array([-Wp - 1, -Wp, -Wp + 1, -1, 1, Wp - 1, Wp, Wp + 1], np.int64)
    roots = np.empty(4, np.int64)
    for i in range(saddles.shape[0]):
        p = saddles[i]
        m = -4 - par[p]
        nr = 0
        # one find per group of lower neighbours: a group's members are adjacent and
        # earlier than p, so already in one component
        for g in range(groups[m]):
            r = _find(par, p + offs[reps[m, g]])
            dup = False
            for j in range(nr):
                if roots[j] == r:
                    dup = True
            if not dup:
                roots[nr] = r
                nr += 1
        if nr == 1:
            par[p] = roots[0]
            continue
        elder = roots[0]
        for j in range(1, nr):
            r = roots[j]
            if d[r] < d[elder] or (d[r] == d[elder] and r < elder):
                elder = r
        par[p] = elder
        for j in range(nr):
            r = roots[j]
            if r != elder:
                death[r] = p
                par[r] = elder


@numba.njit(cache=True, nogil=True)
def _deepest_per_label(dpad: np.ndarray, labels: np.ndarray, nlab: int) -> np.ndarray:
    """Padded index of the last pixel in filtration order of each label (-1 if none)."""
    Hp, Wp = dpad.shape
    d = dpad.ravel()
    lab = labels.ravel()
    best = np.full(nlab, -1, np.int64)
    for p in range(Hp * Wp):
        lb = lab[p]
        if lb <= 0:
            continue
        b = best[lb]
        if b < 0 or d[p] >= d[b]:   # later flat index wins ties: it comes later in the filtration
            best[lb] = p
    return best


def _sort_by_key(dpad: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``idx`` (padded flat indices) sorted by (depth, index): the filtration order.

    Key: float32 bit pattern << 32 | index, unique, so numpy's (SIMD) uint64 sort gives
    the one total order (positive floats order like their bit patterns; padded indices
    order like the original flat ones).
    """
    keys = dpad.ravel()[idx].view(np.uint32).astype(np.uint64) << np.uint64(32)
    keys |= idx.astype(np.uint64)
    keys.sort()
    return (keys & np.uint64(0xFFFFFFFF)).astype(np.int64)


# --------------------------------------------------------------------------- public API


def persistence_peaks(depth_m: np.ndarray, valid: np.ndarray | None = None) -> PersistencePeaks:
    """Every persistence peak of ``depth_m`` (no threshold).

    ``depth_m``: (H, W) depth in metres (any float dtype; compared as float32), NaN, inf,
    0 or negative = invalid. ``valid``: optional (H, W) bool, ANDed with the depth's own
    validity. Returns :class:`PersistencePeaks` sorted strongest first; empty when no
    pixel is valid.
    """
    d = np.asarray(depth_m)
    if d.ndim != 2:
        raise ValueError(f"depth map must be 2-D (H, W), got shape {d.shape}")
    d = np.ascontiguousarray(d, dtype=np.float32)
    H, W = d.shape
    if valid is not None:
        vm = np.ascontiguousarray(valid, dtype=bool)
        if vm.shape != d.shape:
            raise ValueError(f"valid mask shape {vm.shape} differs from depth shape {d.shape}")
    else:
        vm = np.zeros((1, 1), bool)
    if d.size == 0:
        return PersistencePeaks.empty()
    if (H + 2) * (W + 2) >= (1 << 31):
        raise ValueError(f"depth map too large: {H}x{W}")
    dpad, deepest = _pad(d, vm, valid is not None)
    if deepest < 0:
        return PersistencePeaks.empty()
    par = _classify(dpad, _lower_masks(dpad), _RING_GROUPS, _FIRST_BIT)
    peaks = np.flatnonzero(par == -2)
    saddles = _sort_by_key(dpad, np.flatnonzero(par <= -4))
    death = np.empty(dpad.size, np.int32)
    death[peaks] = -1
    _merge_saddles(dpad, par, saddles, death, _RING_GROUPS, _RING_REPS)
    peaks = _sort_by_key(dpad, peaks)              # birth order (filtration order)
    sad = death[peaks].astype(np.int64)
    flat = dpad.ravel()
    birth = flat[peaks].astype(np.float64)
    pers = np.empty(peaks.size, np.float64)
    dead = sad >= 0
    pers[dead] = flat[sad[dead]].astype(np.float64) - birth[dead]
    alive = ~dead
    if alive.sum() == 1:
        # one component never dies: the valid pixels form one island
        pers[alive] = float(flat[deepest]) - birth[alive]
    else:
        # one survivor per island of valid pixels; report the island's depth range
        import cv2

        nlab, labels = cv2.connectedComponents((dpad < np.inf).view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
        deep = _deepest_per_label(dpad, labels, nlab)
        pers[alive] = flat[deep[labels.ravel()[peaks[alive]]]].astype(np.float64) - birth[alive]
    pers *= MM_PER_M
    # strongest first; ties keep birth (filtration) order
    o = np.argsort(-pers, kind="stable")
    peaks, sad, pers = peaks[o], sad[o], pers[o]

    def unpad(ip):
        yy, xx = np.divmod(ip, W + 2)
        return (yy - 1) * W + (xx - 1)

    idx = unpad(peaks)
    sad_idx = np.where(sad >= 0, unpad(sad), -1)
    return PersistencePeaks(idx.astype(np.int64), (idx % W).astype(np.int32), (idx // W).astype(np.int32),
                            flat[peaks].astype(np.float32), pers, sad_idx.astype(np.int64))


def significant_peaks(depth_m: np.ndarray, min_persistence_mm: float,
                      valid: np.ndarray | None = None) -> PersistencePeaks:
    """The peaks of ``depth_m`` whose persistence is at least ``min_persistence_mm``."""
    pk = persistence_peaks(depth_m, valid)
    return pk.take(pk.persistence_mm >= float(min_persistence_mm))


def warmup() -> None:
    """Compile the numba kernels (a few seconds on first use without a cache)."""
    persistence_peaks(np.array([[0.3, 0.31], [0.32, np.nan]], np.float32))
