"""The scaling curves (:mod:`.scaling`) as a PNG, drawn with OpenCV alone (``grape-yield bench --plot``).

Two panels, both axes logarithmic (a power law is a straight line, its slope the exponent given
in the legend): milliseconds against the berries in a frame, and milliseconds against the image
size in megapixels (the colour side; the depth stage against the depth image's megapixels).
Each point is a median, its bar the min..max of the repeats. Text is OpenCV's Hershey font
(no font files); the title names the machine.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

#: series colours (BGR), in legend order
PALETTE = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
           (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23))
FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX
INK, GRID, MINOR = (40, 40, 40), (205, 205, 205), (235, 235, 235)

#: panel -> (curves drawn in it, title, x axis label)
PANELS = (
    (("berries",), "cost against berries per frame", "berries in the frame"),
    (("pixels", "depth"), "cost against image size", "megapixels (colour image; depth stage: depth image)"),
)


def scaling_points(figs: list[dict]) -> dict[tuple[str, str], list[dict]]:
    """The curve points among ``figs``: ``{(curve, series): [figure, ...]}`` in x order."""
    out: dict[tuple[str, str], list[dict]] = {}
    for f in figs:
        if str(f.get("name", "")).startswith("scaling_") and "@" in f["name"] and "x" in f and "curve" in f:
            out.setdefault((f["curve"], f["series"]), []).append(f)
    for pts in out.values():
        pts.sort(key=lambda f: f["x"])
    return out


def _text(img, s: str, org, scale: float = 0.45, color=INK, thick: int = 1, anchor: str = "left"):
    """Text at ``org`` (baseline); ``anchor`` left, centre or right."""
    import cv2

    (w, _), _ = cv2.getTextSize(s, FONT, scale, thick)
    x = org[0] - (w // 2 if anchor == "centre" else w if anchor == "right" else 0)
    cv2.putText(img, s, (int(x), int(org[1])), FONT, scale, color, thick, cv2.LINE_AA)
    return w


def _text_vertical(img, s: str, centre, scale: float = 0.45):
    """Text rotated a quarter turn anticlockwise, centred at ``centre``."""
    import cv2

    (w, h), base = cv2.getTextSize(s, FONT, scale, 1)
    tile = np.full((h + base + 4, w + 4, 3), 255, np.uint8)
    cv2.putText(tile, s, (2, h + 2), FONT, scale, INK, 1, cv2.LINE_AA)
    tile = cv2.rotate(tile, cv2.ROTATE_90_COUNTERCLOCKWISE)
    th, tw = tile.shape[:2]
    x0, y0 = int(centre[0] - tw / 2), int(centre[1] - th / 2)
    x0, y0 = max(0, x0), max(0, y0)
    region = img[y0:y0 + th, x0:x0 + tw]
    np.minimum(region, tile[:region.shape[0], :region.shape[1]], out=region)


def _log_ticks(lo: float, hi: float) -> list[float]:
    """1-2-5 ticks between ``lo`` and ``hi`` (both > 0)."""
    out = []
    for k in range(math.floor(math.log10(lo)) - 1, math.ceil(math.log10(hi)) + 1):
        for m in (1, 2, 5):
            t = m * 10.0 ** k
            if lo <= t <= hi:
                out.append(t)
    return out


def _fmt(v: float) -> str:
    return f"{v:.3g}" if v < 1000 else f"{v:.0f}"


def _x_label(f: dict) -> list[str]:
    if "size" in f:
        return [f["size"], f"{f['x']:.2g} MP"]
    return [str(f["x"])]


def _panel(img, box, series: dict, title: str, xlabel: str, exponents: dict, colours: dict):
    """One panel in ``box`` (x0, y0, x1, y1): axes, grid, curves, legend."""
    import cv2

    x0, y0, x1, y1 = box
    left, right, top, bottom = x0 + 78, x1 - 14, y0 + 30, y1 - 70
    _text(img, title, ((x0 + x1) // 2, y0 + 18), 0.55, anchor="centre")
    xs = [f["x"] for pts in series.values() for f in pts]
    ys = [v for pts in series.values() for f in pts for v in (f.get("min_ms", f["value"]), f.get("max_ms", f["value"]),
                                                           f["value"]) if v and v > 0]
    if not xs or not ys:
        _text(img, "no points", ((left + right) // 2, (top + bottom) // 2), 0.6, anchor="centre")
        return
    lx = (math.log10(min(xs)), math.log10(max(xs)))
    ly = (math.log10(min(ys)), math.log10(max(ys)))
    px = 0.06 * max(lx[1] - lx[0], 0.3)
    py = 0.08 * max(ly[1] - ly[0], 0.5)
    lx = (lx[0] - px, lx[1] + px)
    ly = (ly[0] - py, ly[1] + 2.2 * py + 0.045 * len(series))   # head room for the legend

    def X(v):
        return int(round(left + (math.log10(v) - lx[0]) / (lx[1] - lx[0]) * (right - left)))

    def Y(v):
        return int(round(bottom - (math.log10(v) - ly[0]) / (ly[1] - ly[0]) * (bottom - top)))

    # grid and y ticks
    ticks = _log_ticks(10 ** ly[0], 10 ** ly[1])
    for k in range(math.floor(ly[0]), math.ceil(ly[1]) + 1):
        for m in range(2, 10):
            v = m * 10.0 ** k
            if 10 ** ly[0] <= v <= 10 ** ly[1]:
                cv2.line(img, (left, Y(v)), (right, Y(v)), MINOR, 1)
    for t in ticks:
        cv2.line(img, (left, Y(t)), (right, Y(t)), GRID, 1)
        cv2.line(img, (left - 5, Y(t)), (left, Y(t)), INK, 1)
        _text(img, _fmt(t), (left - 8, Y(t) + 5), 0.42, anchor="right")
    # x ticks at the measured x values
    seen: dict[float, list[str]] = {}
    for pts in series.values():
        for f in pts:
            seen.setdefault(f["x"], _x_label(f))
    last_right = -1e9
    for v in sorted(seen):
        cv2.line(img, (X(v), top), (X(v), bottom), GRID, 1)
        cv2.line(img, (X(v), bottom), (X(v), bottom + 5), INK, 1)
        lines = seen[v]
        w = max(cv2.getTextSize(s, FONT, 0.4, 1)[0][0] for s in lines)
        if X(v) - w / 2 > last_right + 4:                      # skip a label that would overlap
            for i, s in enumerate(lines):
                _text(img, s, (X(v), bottom + 20 + 15 * i), 0.4, anchor="centre")
            last_right = X(v) + w / 2
    cv2.rectangle(img, (left, top), (right, bottom), INK, 1)
    _text(img, xlabel, ((left + right) // 2, y1 - 12), 0.5, anchor="centre")
    _text_vertical(img, "ms per frame (median; bar: min..max)", (x0 + 16, (top + bottom) // 2), 0.5)
    # curves
    for key, pts in series.items():
        col = colours[key]
        p = [(X(f["x"]), Y(f["value"])) for f in pts if f["value"] > 0]
        if len(p) > 1:
            cv2.polylines(img, [np.array(p, np.int32)], False, col, 2, cv2.LINE_AA)
        for f, (u, v) in zip(pts, p):
            lo, hi = f.get("min_ms", f["value"]), f.get("max_ms", f["value"])
            if lo and hi and lo > 0 and hi > lo:
                cv2.line(img, (u, Y(lo)), (u, Y(hi)), col, 1, cv2.LINE_AA)
                cv2.line(img, (u - 4, Y(lo)), (u + 4, Y(lo)), col, 1, cv2.LINE_AA)
                cv2.line(img, (u - 4, Y(hi)), (u + 4, Y(hi)), col, 1, cv2.LINE_AA)
            cv2.circle(img, (u, v), 4, col, -1, cv2.LINE_AA)
    # legend, top left inside the axes
    from .scaling import LABELS

    entries = []
    for key in series:
        e = exponents.get(key)
        var = "N" if key[0] == "berries" else "MP"
        entries.append((colours[key], LABELS.get(key, "/".join(key))
                        + (f"   ~ {var}^{e:.2f}" if e is not None and math.isfinite(e) else "")))
    lw = max(cv2.getTextSize(s, FONT, 0.45, 1)[0][0] for _, s in entries) + 52
    lh = 20 * len(entries) + 10
    lx0, ly0 = left + 8, top + 8
    cv2.rectangle(img, (lx0, ly0), (lx0 + lw, ly0 + lh), (255, 255, 255), -1)
    cv2.rectangle(img, (lx0, ly0), (lx0 + lw, ly0 + lh), GRID, 1)
    for i, (col, s) in enumerate(entries):
        yy = ly0 + 18 + 20 * i
        cv2.line(img, (lx0 + 8, yy - 5), (lx0 + 36, yy - 5), col, 2, cv2.LINE_AA)
        cv2.circle(img, (lx0 + 22, yy - 5), 4, col, -1, cv2.LINE_AA)
        _text(img, s, (lx0 + 44, yy), 0.45)


def scaling_plot(figs: list[dict], machine: str | None = None, size: tuple[int, int] = (1600, 760)):
    """The scaling curves among ``figs`` as a BGR image, or None where there are none."""
    series = scaling_points(figs)
    if not series:
        return None
    if machine is None:
        machine = next((f["machine"] for pts in series.values() for f in pts if f.get("machine")), None)
        if machine is None:
            from . import machine as where

            machine = where()
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    _text(img, "grape-yield bench: scaling curves", (W // 2, 28), 0.75, thick=2, anchor="centre")
    _text(img, machine.encode("ascii", "replace").decode("ascii"), (W // 2, 52), 0.45, anchor="centre")
    exponents = {(f["curve"], f["series"]): f["value"] for f in figs
                 if str(f.get("name", "")).endswith("_exponent") and "curve" in f}
    colours = {key: PALETTE[i % len(PALETTE)] for i, key in enumerate(series)}
    w = W // len(PANELS)
    for i, (curves, title, xlabel) in enumerate(PANELS):
        sub = {k: v for k, v in series.items() if k[0] in curves}
        _panel(img, (i * w + 10, 66, (i + 1) * w - 10, H - 6), sub, title, xlabel, exponents, colours)
    return img


def write_scaling_plot(path, figs: list[dict], machine: str | None = None) -> bool:
    """Draw the scaling curves among ``figs`` into the PNG ``path`` (atomically); False where there are none."""
    from ..report import write_image_atomic

    img = scaling_plot(figs, machine)
    if img is None:
        return False
    write_image_atomic(Path(path), img)
    return True
